"""The experiment command: benchmark."""

from __future__ import annotations

import argparse
from pathlib import Path

from anytraj.cli.common import command_line, name_list, parse_params, positive_int


def cmd_benchmark(args: argparse.Namespace) -> int:
    from anytraj.benchmark.config import benchmark_config
    from anytraj.benchmark.pipeline import run_benchmark

    overrides = parse_params(args.set, "--set")
    tasks = name_list(args.tasks, "--tasks")
    flags = {
        "methods": name_list(args.methods, "--methods"),
        "results": str(args.results) if args.results else None,
        "env": args.env,
        "suite": args.suite,
        "tasks": ",".join(tasks) if tasks else None,
        "seeds": args.seeds,
        "workers": args.workers,
        "dataset": str(args.dataset) if args.dataset else None,
        "ablations": name_list(args.ablations, "--ablations"),
    }
    overrides.update({k: v for k, v in flags.items() if v is not None})
    if args.suite and not args.tasks:
        overrides["tasks"] = None  # a suite on the command line replaces the preset's task list
    cfg = benchmark_config(args.preset, **overrides)  # env from the dataset, the suite's horizon: as from Python
    cfg.task_list()  # an unknown task or suite fails here, before the run folder is made
    results = run_benchmark(
        cfg,
        args.out,
        command=command_line(args.argv),
        progress=not args.quiet,
        backend=args.backend,
        ray_address=args.ray_address,
        device=args.device,
    )
    _print_results(results, Path(args.out) / "report.html")
    return 0


def cmd_train_upstream(args: argparse.Namespace) -> int:
    import json

    from anytraj.benchmark.config import benchmark_config
    from anytraj.benchmark.pipeline import train_upstream

    overrides = parse_params(args.set, "--set")
    if not args.dataset.is_file():
        raise FileNotFoundError(f"dataset {args.dataset}: no such file (expected an anytraj HDF5 dataset)")
    tasks = name_list(args.tasks, "--tasks") or _dataset_tasks(args.dataset)
    cfg = benchmark_config(args.preset, **{**overrides, "dataset": str(args.dataset), "tasks": ",".join(tasks)})
    result = train_upstream(cfg, args.kind, args.out, resume=args.resume, progress=not args.quiet)
    print(f"trained {args.kind}: {result['checkpoint']}")
    if result["summary"]:
        print(json.dumps(result["summary"].get("metrics", result["summary"]), default=str))
    if result["evaluation"] is not None:
        split = result["evaluation_results"].get("split")
        print(f"{result['evaluation']} on split {split!r}: {Path(args.out) / (result['evaluation'] + '.json')}")
    return 0


def _dataset_tasks(dataset: Path) -> list[str]:
    from anytraj.data.format import Dataset

    with Dataset(dataset) as ds:
        return sorted({str(ds.attrs(d)["task"]) for d in ds.demo_names})


def _print_results(results: dict, report: Path) -> None:
    """The success table, the one-line reading of it, and where the report is."""
    from anytraj.benchmark.report import format_table, headline

    if results and results["methods"]:
        print(format_table(results))
        line = headline(results)
        if line:
            print(line)
    print(f"report: {report.resolve()}")


def cmd_cross_embodiment(args: argparse.Namespace) -> int:
    from anytraj.benchmark.cross_embodiment import CrossEmbodimentConfig, run_cross_embodiment

    cfg = CrossEmbodimentConfig(
        task=args.task,
        source=args.source,
        target=args.target,
        source_videos=args.source_videos,
        labeled=args.labeled,
        held_out_target=args.held_out_target,
        preset=args.preset,
        seeds=args.seeds,
        benchmark=parse_params(args.set, "--set"),
        baselines=str(args.baselines) if args.baselines else None,
    )
    results = run_cross_embodiment(
        cfg,
        args.out,
        results=args.results,
        workers=args.workers,
        command=command_line(args.argv),
        progress=not args.quiet,
        device=args.device,
    )
    _print_results(results, Path(args.out) / "benchmark" / "report.html")
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    """Re-render a results folder's report from its results.json, with today's report code and health checks."""
    rerender(Path(args.results))
    return 0


def cmd_supersede(args: argparse.Namespace) -> int:
    """Set aside a method's entries (its code changed: they can never match again), then re-render the report."""
    from datetime import date

    from anytraj.benchmark.store import ResultsStore

    folder = Path(args.results)
    results = read_results(folder)  # a folder without a readable results.json fails before anything moves
    target = ResultsStore(folder).supersede(args.method, args.reason, date.today().isoformat())
    print(f"moved the entries of {args.method} to {target}")
    rerender(folder, results)
    return 0


def cmd_carry(args: argparse.Namespace) -> int:
    """Copy a run folder's interrupted stages into a results folder, for a run on another machine to resume."""
    from anytraj.benchmark.carry import carry_out

    run_dir = Path(args.run)
    if not (run_dir / "stages").is_dir():
        raise FileNotFoundError(
            f"{run_dir} holds no stages/ folder: expected a benchmark run folder "
            "(for cross-embodiment: its --out folder's benchmark/)"
        )
    carried = carry_out(run_dir, args.results)
    print(f"carried {len(carried)} stage(s) to {Path(args.results) / 'in_progress'}: commit it with the results folder")
    return 0


def rerender(folder: Path, results: dict | None = None) -> None:
    """results.json (less superseded methods, with today's health checks) and the report, from the folder."""
    from anytraj.atomic import write_json_atomic
    from anytraj.benchmark.health import assemble_health
    from anytraj.benchmark.report import write_report
    from anytraj.benchmark.store import ResultsStore, without_superseded

    results = read_results(folder) if results is None else results
    store = ResultsStore(folder)
    without_superseded(results, store)
    results["health"] = assemble_health(results, store if (folder / "entries").is_dir() else None)
    write_report(results, folder)  # first: a report that cannot be built leaves results.json as it was
    write_json_atomic(folder / "results.json", results)
    _print_results(results, folder / "report.html")


def read_results(folder: Path) -> dict:
    """A results folder's results.json, checked to be a benchmark's."""
    import json

    path = folder / "results.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist: give a results folder that `anytraj benchmark` wrote")
    try:
        results = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path} is not valid JSON: {e}") from None
    if not isinstance(results, dict) or not isinstance(results.get("methods"), dict):
        raise ValueError(f"{path}: expected a benchmark results object with a 'methods' mapping")
    return results


def add_parsers(sub: argparse._SubParsersAction) -> None:
    from anytraj.envs import DEFAULT_ENV, available_envs
    from anytraj.policies.upstream import registered_upstream, upstream_stage

    kinds = registered_upstream()
    p = sub.add_parser(
        "train-upstream",
        help="train one upstream stage (a track transformer, an inverse dynamics model, ...) as the benchmark would",
        epilog="stages:\n" + "\n".join(f"  {k}: {upstream_stage(k).description}" for k in kinds),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("kind", metavar="KIND", choices=kinds, help=f"one of {', '.join(kinds)}")
    p.add_argument("dataset", type=Path, help="an anytraj dataset (annotated, for a stage that reads tracks)")
    p.add_argument("--out", type=Path, required=True, help="run folder: checkpoints, metrics.jsonl, stage.json")
    p.add_argument(
        "--preset", default="cpu", help="the benchmark scale whose budget it gets: cpu (default), tiny, paper"
    )
    p.add_argument(
        "--tasks",
        default=None,
        help="the evaluated tasks, for a stage on some tasks' videos only (default: every task of the dataset)",
    )
    p.add_argument(
        "--set",
        action="append",
        metavar="FIELD=VALUE",
        help="override a BenchmarkConfig field, e.g. budget=converge or tracks_epochs=20",
    )
    p.add_argument("--resume", action="store_true", help="continue an interrupted run in --out")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_train_upstream)

    p = sub.add_parser(
        "benchmark", help="the paper's experiment end to end: collect, annotate, train, evaluate the methods, report"
    )
    p.add_argument("--out", type=Path, required=True, help="run folder (stages are cached and resumed there)")
    p.add_argument(
        "--preset", default="cpu", help="scale: cpu (default, fits 2 cores), demo (4 tasks, ~10 min), tiny, paper"
    )
    p.add_argument(
        "--methods",
        default=None,
        metavar="A,B,...",
        help="comma-separated registered policies to compare: some of {policies} (default: {benchmark_methods})",
    )
    p.add_argument(
        "--results",
        type=Path,
        default=None,
        metavar="DIR",
        help="a results folder meant to be committed, e.g. docs/results/mw10: finished entries are reused and "
        "new ones added (default: the run folder)",
    )
    p.add_argument(
        "--env",
        default=None,
        help=f"simulator: one of {', '.join(available_envs())} (default: the one --dataset was recorded in, else the preset's, {DEFAULT_ENV})",
    )
    p.add_argument("--suite", default=None, help="a suite of the env, e.g. mw3, mw10 or mt50 (default: the preset's)")
    p.add_argument("--tasks", default=None, help="comma-separated tasks instead of a suite")
    p.add_argument("--seeds", type=positive_int, default=None, help="policy training + evaluation seeds")
    p.add_argument("--dataset", type=Path, default=None, help="use this (annotated) dataset instead of collecting")
    p.add_argument(
        "--ablations",
        default=None,
        help="comma-separated: labeled, track_length, masking, fusion, videos (ATM with its track transformer "
        "trained on the evaluated tasks' videos only / on the dataset's other tasks' videos only)",
    )
    p.add_argument(
        "--workers",
        type=positive_int,
        default=None,
        help="processes for collection, annotation and evaluation; with --backend ray, stage tasks in flight",
    )
    p.add_argument(
        "--backend",
        choices=("local", "ray"),
        default="local",
        help="local: every stage in this process, one after another; ray: the data here, then every upstream "
        "stage and (method, seed) branch as a Ray task once the stages it reads are made, on a local instance of "
        "--workers CPUs or the cluster at --ray-address (default: %(default)s)",
    )
    p.add_argument(
        "--ray-address",
        default=None,
        help="with --backend ray: the cluster ('auto': the one `ray start` runs on this machine; host:port; "
        "default: $RAY_ADDRESS, else a new local instance)",
    )
    p.add_argument(
        "--device",
        choices=("cpu", "cuda"),
        default=None,
        help="where the training stages run (not part of any fingerprint); with --backend ray, cuda makes each "
        "training task ask Ray for one GPU (default: CUDA where torch sees one, else CPU; Ray tasks: CPU)",
    )
    p.add_argument(
        "--set", action="append", metavar="FIELD=VALUE", help="override a BenchmarkConfig field (e.g. eval_episodes=10)"
    )
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_benchmark)

    p = sub.add_parser(
        "cross-embodiment",
        help="the paper's robot-to-robot experiment: one arm's action-free videos, another arm's few labeled "
        "demos, evaluated on the latter (BC; ATM on its own, the other's, both arms' videos)",
    )
    p.add_argument("--out", type=Path, required=True, help="run folder (collection and stages cached, resumed)")
    p.add_argument(
        "--results",
        type=Path,
        default=None,
        help="a results folder to commit, e.g. docs/results/cross_embodiment (default: the run folder)",
    )
    p.add_argument("--task", default="Lift", help="robosuite task with experts on both arms (default: Lift)")
    p.add_argument("--source", default="Panda", help="the arm of the action-free videos (default: Panda)")
    p.add_argument("--target", default="UR5e", help="the arm of the labeled demos and the evaluation (default: UR5e)")
    p.add_argument("--source-videos", type=positive_int, default=160, help="source-arm training videos (paper: 160)")
    p.add_argument("--labeled", type=positive_int, default=10, help="labeled target demonstrations (paper: 10)")
    p.add_argument(
        "--held-out-target",
        type=positive_int,
        default=1,
        metavar="N",
        help="held-out target episodes, never trained on: the track and action errors on the target arm "
        "are measured on them (default: 1; e.g. 20 to diagnose)",
    )
    p.add_argument("--preset", default="cpu", help="the benchmark scale: cpu (default), tiny, paper")
    p.add_argument("--seeds", type=positive_int, default=2)
    p.add_argument(
        "--baselines",
        type=Path,
        default=None,
        metavar="DIR",
        help="the results folder of this experiment with another source (e.g. docs/results/cross_embodiment): "
        "train only atm here and show its bc and atm_own_videos, which read no source videos",
    )
    p.add_argument("--workers", type=positive_int, default=1, help="processes for collection, annotation, evaluation")
    p.add_argument("--set", action="append", metavar="FIELD=VALUE", help="override a BenchmarkConfig field")
    p.add_argument(
        "--device",
        choices=("cpu", "cuda"),
        default=None,
        help="where the training stages run, not part of any fingerprint (default: CUDA where torch sees one)",
    )
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_cross_embodiment)

    p = sub.add_parser(
        "report",
        help="re-render a results folder's report (report.md, report.html, charts) and its baseline health checks "
        "from its results.json, without running anything",
    )
    p.add_argument("results", type=Path, help="a results folder, e.g. docs/results/mw10")
    p.set_defaults(func=cmd_report)

    p = sub.add_parser(
        "carry",
        help="copy a benchmark run folder's interrupted stages (a training run and its resume point) into a results "
        "folder's in_progress/, so that the same benchmark on another machine resumes them",
    )
    p.add_argument("run", type=Path, help="the run folder, e.g. runs/mw10 (cross-embodiment: <out>/benchmark)")
    p.add_argument("--results", type=Path, required=True, help="the results folder the benchmark stores into")
    p.set_defaults(func=cmd_carry)

    p = sub.add_parser(
        "supersede",
        help="set aside a method's entries in a results folder after its code changed (moved to superseded/, "
        "named in the report's notes, no longer shown), then re-render the report",
    )
    p.add_argument("results", type=Path, help="a results folder, e.g. docs/results/mw10")
    p.add_argument("method", help="the method whose entries are set aside, e.g. dp")
    p.add_argument("--reason", required=True, help="what changed, for the report's note")
    p.set_defaults(func=cmd_supersede)

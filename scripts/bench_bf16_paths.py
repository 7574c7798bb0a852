"""Compare the track transformer's inference paths on this CPU: fp32, plain bf16 autocast, and the bf16 fast path
(training/bf16_inference.py), optionally each compiled with torch.compile.

The candidates run round-robin (`interleaved_stats`), interleaved with a bf16 matmul probe (`PeakProbe`), so that the host's slow phases (these
machines slow down by up to 2x for seconds at a time) fall on every candidate alike; each candidate's fastest
round counts, against the fastest probe. Writes a markdown table (stdout, or --out).

    python scripts/bench_bf16_paths.py [--compile] [--int8] [--export] [--rounds 20] [--out FILE]
        [--checkpoint TRAINED_TT --dataset DATASET_WITH_TRACKS --split SPLIT]

With a trained track transformer and an annotated dataset, each path's track error on the dataset's split is
added (`evaluate_checkpoint`, as `anytraj eval-tracks` reports it), the same windows and points for every path.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import platform
import tempfile
import time
from datetime import date
from functools import partial
from pathlib import Path

import torch
from torch import nn

from anytraj.models.bench import PeakProbe, call_flops, cpu_description, interleaved_stats
from anytraj.models.configuration_track_transformer import config_from_preset
from anytraj.models.modeling_track_transformer import TrackTransformer
from anytraj.training.bf16_inference import FAST_PATH_ENV, inference_autocast

PROBE_SIZE = 2048  # PeakProbe's matmul (models/bench.py: matmul_peak)
VIEWS = 2  # one control step: both views in one batch


INT8 = "int8 dynamic"  # Linear weights int8, activations quantized per call (VNNI where the CPU has it), fp32 else


def int8_dynamic(model: nn.Module) -> nn.Module:
    """A copy of `model` with every Linear dynamically quantized to int8 (torch.ao's quantize_dynamic)."""
    import copy
    import warnings

    from torch.ao.quantization import quantize_dynamic

    with warnings.catch_warnings():  # torch.ao.quantization is deprecated in favour of torchao (not installed)
        warnings.simplefilter("ignore")
        return quantize_dynamic(copy.deepcopy(model), {nn.Linear}, dtype=torch.qint8)


EXPORTED = ("ONNX Runtime fp32", "OpenVINO fp32", "OpenVINO bf16")


class _Predict(nn.Module):
    """`predict` as a module's forward, for the ONNX exporter."""

    def __init__(self, model: TrackTransformer) -> None:
        super().__init__()
        self.model = model

    def forward(self, image: torch.Tensor, text: torch.Tensor, query: torch.Tensor) -> torch.Tensor:
        return self.model.predict(image, text, query)


class Exported:
    """The track transformer's `predict`, exported to ONNX (fixed batch `batch`) and run by ONNX Runtime or
    OpenVINO: callable on torch tensors of that batch; `predict` takes any batch, in chunks of it (the last one
    padded), so that `evaluate_track_model` can run it as it runs the model."""

    def __init__(self, model: TrackTransformer, inputs: tuple, runtime: str, folder: Path) -> None:
        import numpy as np

        self.config, self.batch = model.config, len(inputs[0])
        path = folder / f"track_transformer_{model.config.dim}_{self.batch}.onnx"
        if not path.exists():
            torch.onnx.export(_Predict(model.eval()), inputs, str(path), input_names=["image", "text", "query"],
                              output_names=["tracks"], dynamo=True, opset_version=18, verbose=False)  # fmt: skip
        threads = torch.get_num_threads()
        if runtime.startswith("ONNX Runtime"):
            import onnxruntime as ort

            options = ort.SessionOptions()
            options.intra_op_num_threads = threads
            session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
            self._run = lambda feed: session.run(None, feed)[0]
        else:
            from anytraj.training.openvino_runtime import openvino_core

            hint = "bf16" if runtime.endswith("bf16") else "f32"
            config = {"INFERENCE_PRECISION_HINT": hint, "INFERENCE_NUM_THREADS": threads}
            # the process's one Core: a Core made and dropped per compile is what crashed a later fork
            compiled = openvino_core().compile_model(str(path), "CPU", config)
            self._run = lambda feed: compiled(feed)[0]
        self._np = np

    def __call__(self, image: torch.Tensor, text: torch.Tensor, query: torch.Tensor) -> torch.Tensor:
        feed = {"image": image.numpy(), "text": text.numpy(), "query": query.numpy()}
        return torch.from_numpy(self._np.asarray(self._run(feed)))

    def eval(self) -> Exported:
        return self

    def predict(self, image: torch.Tensor, text: torch.Tensor, query: torch.Tensor) -> torch.Tensor:
        out, n = [], len(image)
        for start in range(0, n, self.batch):
            parts = [t[start : start + self.batch] for t in (image, text, query)]
            short = self.batch - len(parts[0])
            parts = [torch.cat([t, t[-1:].expand(short, *t.shape[1:])]) if short else t for t in parts]
            out.append(self(*parts)[: self.batch - short])
        return torch.cat(out)


def exported_available() -> bool:
    import importlib.util

    return all(importlib.util.find_spec(m) is not None for m in ("onnxruntime", "openvino", "onnxscript"))


def candidates(model: TrackTransformer, inputs: tuple, compile_too: bool, int8: bool, export: Path | None) -> dict:
    """name -> (precision, fast path on, callable)."""
    predict = model.predict
    paths = {"fp32": ("fp32", True), "bf16 autocast": ("bf16", False), "bf16 fast path": ("bf16", True)}
    out = {name: (precision, fast, predict) for name, (precision, fast) in paths.items()}
    if compile_too:
        compiled = torch.compile(model.predict, dynamic=False)
        out.update({f"{name}, compiled": (precision, fast, compiled) for name, (precision, fast) in paths.items()})
    if int8:
        out[INT8] = ("fp32", True, int8_dynamic(model).predict)
    if export is not None:
        out.update({name: ("fp32", True, Exported(model, inputs, name, export)) for name in EXPORTED})
    return out


def run_once(model: nn.Module, inputs: tuple, precision: str, fast: bool, fn) -> torch.Tensor:
    os.environ[FAST_PATH_ENV] = "1" if fast else "0"
    with inference_autocast(precision, model):
        return fn(*inputs)


def bench(preset: str, rounds: int, compile_too: bool, int8: bool = False, export: Path | None = None) -> list[dict]:
    torch.manual_seed(0)
    model = TrackTransformer(config_from_preset(preset)).eval()
    nn.init.normal_(model.track_head.weight, std=0.05)  # zero at init: every prediction would be the query point
    c = model.config
    inputs = (
        torch.rand(VIEWS, 3, c.image_size, c.image_size),
        torch.randn(VIEWS, c.text_dim),
        torch.rand(VIEWS, c.num_points, 2),
    )
    flops = call_flops(lambda: model.predict(*inputs))
    cands = candidates(model, inputs, compile_too, int8, export)
    with torch.no_grad():
        exact = run_once(model, inputs, "fp32", True, model.predict)
        compile_s, deviation = {}, {}
        for name, (precision, fast, fn) in cands.items():
            start = time.perf_counter()
            out = run_once(model, inputs, precision, fast, fn)  # the first call compiles
            compile_s[name] = time.perf_counter() - start
            deviation[name] = (out.float() - exact).abs().mean().item()
        probe = PeakProbe(("bf16",))
        timed = {name: partial(run_once, model, inputs, *cand) for name, cand in cands.items()}
        fastest = {name: stats[1] for name, stats in interleaved_stats(timed, rounds, probe).items()}
        peak = probe.peaks["bf16"]
    os.environ.pop(FAST_PATH_ENV, None)
    return [
        {
            "preset": preset,
            "path": name,
            "ms": 1e3 * fastest[name],
            "gflop": flops / 1e9,
            "share": flops / fastest[name] / peak,
            "probe": peak / 1e9,
            "deviation": deviation[name],
            "first_call_s": compile_s[name],
        }
        for name in cands
    ]


def track_errors(
    checkpoint: Path, dataset: Path, split: str, int8: bool = False, export: Path | None = None
) -> list[dict]:
    """The trained model's track error on `split` of `dataset` in each eager path (compilation changes only the
    reduction order)."""
    rows = []
    paths = {"fp32": ("fp32", True), "bf16 autocast": ("bf16", False), "bf16 fast path": ("bf16", True)}
    for name, (precision, fast) in paths.items():
        os.environ[FAST_PATH_ENV] = "1" if fast else "0"
        rows.append({"path": name, **_evaluate(checkpoint, dataset, split, precision)})
    os.environ.pop(FAST_PATH_ENV, None)
    if int8:
        rows.append({"path": INT8, **_evaluate(checkpoint, dataset, split, "fp32", convert=int8_dynamic)})
    for name in EXPORTED if export is not None else ():

        def exported(model, name=name):
            c = model.config
            inputs = (torch.rand(VIEWS, 3, c.image_size, c.image_size), torch.randn(VIEWS, c.text_dim),
                      torch.rand(VIEWS, c.num_points, 2))  # fmt: skip
            return Exported(model, inputs, name, export / "trained")

        (export / "trained").mkdir(exist_ok=True)
        rows.append({"path": name, **_evaluate(checkpoint, dataset, split, "fp32", convert=exported)})
    return rows


def _evaluate(checkpoint: Path, dataset: Path, split: str, precision: str, convert=None) -> dict:
    """`evaluate_checkpoint` with its model run in `precision`, as the policies run it (or `convert(model)`: an
    int8-quantized copy, an exported runtime)."""
    from anytraj.models import evaluation_track_transformer as evaluation

    inner = evaluation.evaluate_track_model

    def in_precision(model, *args, **kwargs):
        model = convert(model) if convert is not None else model
        with inference_autocast(precision, model if isinstance(model, nn.Module) else None):
            return inner(model, *args, **kwargs)

    evaluation.evaluate_track_model = in_precision
    try:
        out = evaluation.evaluate_checkpoint(checkpoint, dataset, split=split, progress=False)
    finally:
        evaluation.evaluate_track_model = inner
    overall = out["results"]["all"]
    return {"episodes": out["episodes"], "windows": overall["windows"], "ade_px": overall["ade_px"],
            "fde_px": overall["fde_px"], "stay_ade_px": overall["stay_ade_px"]}  # fmt: skip


def _runtime_versions() -> str:
    """ ", onnxruntime X, openvino Y" where they are installed."""
    from importlib.metadata import PackageNotFoundError, version

    found = []
    for name in ("onnxruntime", "openvino"):
        with contextlib.suppress(PackageNotFoundError):
            found.append(f"{name} {version(name)}")
    return "".join(f", {v}" for v in found)


def report(rows: list[dict], command: str, errors: list[dict] | None = None, source: str = "") -> str:
    lines = [
        "# bf16 inference paths of the track transformer",
        "",
        "Written by the command below (one section per run; rerun it on another CPU kind into another file). The "
        "paths: fp32; plain bf16 autocast (every weight cast on every call, SDPA's fused attention); the bf16 fast "
        "path that the policies and `anytraj bench policy` take (`training/bf16_inference.py`: weights cast once and "
        "cached, attention as two bf16 batched matmuls and a bf16 softmax; `ANYTRAJ_BF16_FAST_PATH=0` switches it "
        "off); each also through `torch.compile` (inductor), whose first call compiles ('first call': seconds with "
        "inductor's on-disk cache as this machine had it; 13-16 s for the paper preset from a cold cache). The "
        "policies use the fast path by default; compilation is opt-in (`ANYTRAJ_COMPILE_INFERENCE=1`: the track "
        "transformer's predictions), since its cost is paid per process and input shape. With --int8 also int8 "
        "dynamic quantization (torch.ao's `quantize_dynamic` on every Linear: int8 weights, activations quantized "
        "per call, VNNI kernels where the CPU has them), measured only: no policy runs it (the bar for adopting it is "
        "a held-out track error within 1 % of fp32's, and a speed-up where the CPU lacks native bf16). With --export "
        "also `predict` exported to ONNX (torch.onnx's dynamo exporter, opset 18, fixed batch) and run by ONNX "
        "Runtime (fp32, MLAS kernels) and OpenVINO (fp32, and bf16 by its INFERENCE_PRECISION_HINT), with as many "
        "threads as torch; measured only (the numpy round trip included), and not part of anytraj's install.",
        "",
        f"Command: `{command}`  ",
        f"Date: {date.today().isoformat()}  ",
        f"Machine: {platform.machine()}, {cpu_description()}, {torch.get_num_threads()} torch threads, torch {torch.__version__}"
        + (_runtime_versions() if any(r["path"] in EXPORTED for r in rows) else ""),
        "",
        f"The track transformer on {VIEWS} views (one control step), random weights with a non-zero track head. Fastest "
        f"of the rounds, against the fastest {PROBE_SIZE}x{PROBE_SIZE} bf16 matmul of the same rounds ('share'). "
        "'deviation' = mean |prediction - fp32 prediction| in normalized coordinates (x 128 for pixels).",
        "",
        "| preset | path | ms | GFLOP | share of bf16 peak | bf16 peak (GFLOP/s) | deviation from fp32 | first call (s) |",
        "|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    lines += [
        f"| {r['preset']} | {r['path']} | {r['ms']:.2f} | {r['gflop']:.3f} | {100 * r['share']:.0f} % | "
        f"{r['probe']:.0f} | {r['deviation']:.2e} | {r['first_call_s']:.1f} |"
        for r in rows
    ]
    if errors:
        fp32 = errors[0]["ade_px"]
        lines += ["", f"Held-out track error of {source}: {errors[0]['episodes']} episodes, {errors[0]['windows']} "
                  "windows, 32 points each, the same for every path (pixels at 128 px; 'stay' = every point stays "
                  "where it is).", "",
                  "| path | ADE (px) | FDE (px) | ADE vs fp32 | stay ADE (px) |", "|---|---:|---:|---:|---:|"]  # fmt: skip
        lines += [f"| {e['path']} | {e['ade_px']:.3f} | {e['fde_px']:.3f} | {100 * (e['ade_px'] / fp32 - 1):+.2f} % | "
                  f"{e['stay_ade_px']:.3f} |" for e in errors]  # fmt: skip
    return "\n".join(lines) + "\n"


def _collected_by(dataset: Path | None) -> str:
    """ ", collected with <its recorded collect config>" for an anytraj-collected dataset (so that the page says how
    to make it again), else ""."""
    from anytraj.data.format import Dataset

    if dataset is None:
        return ""
    with Dataset(dataset) as ds:
        recorded = ds.env_args.get("collect")
    if not isinstance(recorded, dict):
        return ""
    keys = ("env_name", "tasks", "episodes_per_task", "labeled_per_task", "valid_fraction", "image_size", "seed")
    return ", collected with " + ", ".join(f"{k}={recorded[k]}" for k in keys if k in recorded)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--presets", default="small,paper")
    parser.add_argument("--rounds", type=int, default=20)
    parser.add_argument("--compile", action="store_true", help="also each path through torch.compile")
    parser.add_argument("--int8", action="store_true", help="also int8 dynamic quantization of every Linear")
    parser.add_argument("--export", action="store_true",
                        help="also exported to ONNX, run by ONNX Runtime and OpenVINO (pip install onnxruntime "
                        "openvino onnxscript: not part of anytraj's install)")  # fmt: skip
    parser.add_argument("--out", type=Path)
    parser.add_argument("--checkpoint", type=Path, help="a trained track transformer, for the track error")
    parser.add_argument("--dataset", type=Path, help="an annotated dataset to measure the track error on")
    parser.add_argument("--split", default="valid")
    args = parser.parse_args()
    if (args.checkpoint is None) != (args.dataset is None):
        parser.error("--checkpoint and --dataset go together")
    if args.export and not exported_available():
        parser.error("--export needs onnxruntime, openvino and onnxscript: pip install onnxruntime openvino onnxscript")
    with tempfile.TemporaryDirectory() as tmp:
        export = Path(tmp) if args.export else None
        presets = args.presets.split(",")
        rows = [row for p in presets for row in bench(p, args.rounds, args.compile, args.int8, export)]
        errors = None
        if args.checkpoint:
            errors = track_errors(args.checkpoint, args.dataset, args.split, args.int8, export)
    command = "python scripts/bench_bf16_paths.py" + (" --compile" if args.compile else "")
    command += (" --int8" if args.int8 else "") + (" --export" if args.export else "")
    if args.checkpoint:
        command += f" --checkpoint {args.checkpoint} --dataset {args.dataset} --split {args.split}"
    source = f"the checkpoint {args.checkpoint} on {args.dataset} ({args.split}{_collected_by(args.dataset)})"
    text = report(rows, command, errors, source)
    if args.out:
        from anytraj.atomic import write_text_atomic

        write_text_atomic(args.out, text)
    print(text)


if __name__ == "__main__":
    main()

"""`--backend ray` gives what the local backend gives: the same dataset, tracks and eval results.

One Ray instance (2 CPUs, its files under the module's tmp folder) serves the in-process runs of
`anytraj collect / annotate / eval` (CLI `main()`), compared byte for byte with the session's
local runs (tests/conftest.py). One run in a subprocess starts its own instance, as the command
does without --ray-address, and is interrupted like Ctrl-C in a terminal: every Ray process it
started ends with it, and the rerun resumes from its part files to the same dataset.
"""

from __future__ import annotations

import hashlib
import importlib.util
import json
import logging
import operator
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from anytraj.cli import main
from anytraj.workers import BackendUnavailableError, check_backend, map_unordered, ray_worker_env

pytestmark = pytest.mark.e2e  # end to end: `make test-fast` leaves these out

os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")  # no network here
ray = pytest.importorskip("ray")

# The tiny_config of tests/conftest.py, as command-line options.
TINY_COLLECT = ["--tasks", "reach,button-press-topdown", "--episodes-per-task", "2", "--labeled-per-task", "1",
                "--image-size", "64", "--seed", "0", "--quiet"]  # fmt: skip
RAY = ["--backend", "ray", "--workers", "2"]


@pytest.fixture(scope="module")
def ray_session(tmp_path_factory):
    """A fresh local instance ("local": never one `ray start` left on this machine), shut down after."""
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False,
             logging_level=logging.WARNING, object_store_memory=80 * 2**20,
             _temp_dir=str(tmp_path_factory.mktemp("ray")))  # fmt: skip
    yield
    ray.shutdown()


def _h5_digest(path: str | Path) -> dict[str, tuple]:
    """Every group's and dataset's attributes, and every dataset's dtype, shape and bytes (hashed)."""
    out: dict[str, tuple] = {}

    def attrs(obj) -> tuple:
        return tuple(sorted((k, np.asarray(v).tobytes()) for k, v in obj.attrs.items()))

    def visit(name: str, obj) -> None:
        if isinstance(obj, h5py.Dataset):
            data = hashlib.sha256(np.ascontiguousarray(obj[()]).tobytes()).hexdigest()
            out[name] = (str(obj.dtype), obj.shape, data, attrs(obj))
        else:
            out[name] = ("group", attrs(obj))

    with h5py.File(path, "r") as f:
        out["/"] = ("group", attrs(f))
        f.visititems(visit)
    return out


# ----------------------------------------------------------------------------- same results


def test_annotate_on_ray_writes_the_local_sidecar(ray_session, tiny_dataset, tiny_tracks, tmp_path):
    out = tmp_path / "ray.tracks.h5"
    args = ["annotate", tiny_dataset, "--grid-size", "8", "--num-points", "48", "--quiet", *RAY, "--out", str(out)]
    assert main(args) == 0
    assert _h5_digest(out) == _h5_digest(tiny_tracks)


def test_eval_on_ray_gives_the_local_results_and_videos(ray_session, tiny_policies, tmp_path):
    """ATM (track transformer + policy): the predicted tracks drawn in the videos are the same too."""
    results = {}
    for name, backend in (("local", ["--workers", "1"]), ("ray", RAY)):
        out = tmp_path / name / "eval.json"
        args = ["eval", str(tiny_policies["atm"]), "--tasks", "reach", "--episodes", "2", "--horizon", "6",
                "--videos", "1", "--out", str(out), *backend]  # fmt: skip
        assert main(args) == 0
        results[name] = json.loads(out.read_text())
    videos = {}
    for name, result in results.items():
        result.pop("seconds")
        for episode in result["episodes"]:
            episode.pop("seconds")
            if episode["video"]:
                path = Path(episode.pop("video"))
                assert path.parent == tmp_path / name / "eval"
                videos.setdefault(name, {})[path.name] = path.read_bytes()
            else:
                episode.pop("video")
    assert results["ray"] == results["local"]
    assert list(videos["local"]) == ["reach_ep00_fail.mp4"]
    assert videos["ray"] == videos["local"]


def test_a_job_error_is_raised_as_itself_and_workers_get_the_env(ray_session, monkeypatch):
    with pytest.raises(ZeroDivisionError):
        list(map_unordered(operator.truediv, [(1, 1), (1, 0)], workers=2, backend="ray"))
    monkeypatch.setenv("ANYTRAJ_INFERENCE_PRECISION", "fp32")
    names = ["MUJOCO_GL", "HF_HUB_OFFLINE", "OMP_NUM_THREADS", "ANYTRAJ_INFERENCE_PRECISION"]
    seen = sorted(map_unordered(os.getenv, [(n,) for n in names], workers=2, backend="ray"))
    assert seen == sorted([os.environ["MUJOCO_GL"], os.environ["HF_HUB_OFFLINE"], "1", "fp32"])
    assert ray_worker_env()["ANYTRAJ_INFERENCE_PRECISION"] == "fp32"


def test_a_graph_of_jobs_starts_each_after_its_upstream_and_asks_for_its_resources(ray_session, tmp_path):
    """Job i starts only once after[i] have finished (each copies its upstream's file, which fails if that is
    not written yet), a job asking for more than the cluster has is refused rather than left waiting, and a
    cycle is refused before any task starts."""
    import shutil

    from anytraj.workers import map_graph

    (tmp_path / "raw").write_text("frames")
    names = ["data", "tt", "idm", "atm", "vpt"]
    sources = ["raw", "data", "data", "tt", "idm"]
    jobs = [(str(tmp_path / src), str(tmp_path / name)) for src, name in zip(sources, names, strict=True)]
    after = [[], [0], [0], [1], [2, 0]]
    done = list(map_graph(shutil.copyfile, jobs, after, workers=2))
    order = [i for i, _ in done]
    assert sorted(order) == [0, 1, 2, 3, 4] and order[0] == 0 and [r for _, r in done] == [jobs[i][1] for i in order]
    assert order.index(3) > order.index(1) and order.index(4) > order.index(2)
    assert all((tmp_path / name).read_text() == "frames" for name in names)
    with pytest.raises(FileNotFoundError):  # the job's own error, raised as itself
        list(map_graph(shutil.copyfile, [(str(tmp_path / "never"), str(tmp_path / "x"))], [[]], workers=1))
    with pytest.raises(ValueError, match="form a cycle"):
        list(map_graph(shutil.copyfile, jobs[:2], [[1], [0]], workers=2))
    with pytest.raises(ValueError, match="indices of other jobs"):
        list(map_graph(shutil.copyfile, jobs[:1], [[0]], workers=2))
    with pytest.raises(ValueError, match="num_gpus=1"):  # this instance has no GPU
        list(map_graph(shutil.copyfile, jobs[:1], [[]], workers=1, resources=[{"num_gpus": 1}]))


def test_bad_backend_options_fail_before_anything_is_written(tmp_path, monkeypatch, capsys):
    with pytest.raises(ValueError, match="--backend"):
        check_backend("dask")
    with pytest.raises(ValueError, match="needs --backend ray"):
        check_backend("local", 2, ray_address="auto")
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "ray" else real(name, *a))
    out = tmp_path / "data.h5"
    assert main(["collect", *TINY_COLLECT, *RAY, "--out", str(out)]) == 2
    assert "pip install 'ray==" in capsys.readouterr().err
    with pytest.raises(BackendUnavailableError) as error:
        check_backend("ray")
    assert isinstance(error.value, ImportError)
    assert not list(tmp_path.iterdir())


# ----------------------------------------------------------------------------- collect: Ctrl-C and resume


def _stat(pid: int) -> tuple[str, int] | None:
    """(state letter, ppid) of a process, None when it is gone."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()
    except (FileNotFoundError, ProcessLookupError):
        return None
    return fields[0], int(fields[1])


def _descendants(root: int) -> set[int]:
    children: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit() and (stat := _stat(int(entry.name))) is not None:
            children.setdefault(stat[1], []).append(int(entry.name))
    found, todo = set(), [root]
    while todo:
        for child in children.get(todo.pop(), []):
            found.add(child)
            todo.append(child)
    return found


def _alive(pid: int) -> bool:
    stat = _stat(pid)
    return stat is not None and stat[0] not in ("Z", "X")


def _is_task_worker(pid: int) -> bool:
    """A Ray worker process: Ray titles them "ray::IDLE" or "ray::<task>"."""
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().startswith(b"ray::")
    except (FileNotFoundError, ProcessLookupError):
        return False


def _hold_task_workers(root: int, seconds: float, held: set[int]) -> None:
    """SIGSTOP every Ray worker under `root`, again and again for `seconds` (one Ray starts meanwhile is
    held too), adding them to `held`: while they stand, no unit finishes, so the run cannot end first."""
    deadline = time.monotonic() + seconds
    while True:
        for pid in _descendants(root) - held:
            if _is_task_worker(pid):
                os.kill(pid, signal.SIGSTOP)
                held.add(pid)
        if time.monotonic() >= deadline:
            return
        time.sleep(0.02)


@pytest.mark.e2e
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def _interrupt_once(args: list[str], env: dict[str, str], ready, unfinished) -> None:
    """Run `anytraj ARGS` in a subprocess that starts its own Ray instance; once ready() (its first unit of
    work written), hold its Ray workers (SIGSTOP) so that it cannot finish first however fast the machine, check
    unfinished(), Ctrl-C it, release the workers: it exits 130 saying how to resume, and every Ray process it
    started ends with it."""
    # SIGINT back to its default in the child: a suite started in the background (`make test &`, nohup)
    # hands its children SIGINT ignored, and the command would then finish despite the Ctrl-C.
    proc = subprocess.Popen([sys.executable, "-m", "anytraj.cli", *args], env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, start_new_session=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))  # fmt: skip
    started: set[int] = set()  # the driver's Ray processes: head, raylet, agents, workers
    held: set[int] = set()
    try:
        # Generous: on a loaded 2-core machine (load 5) starting Ray and the first episode took ~150 s.
        deadline = time.monotonic() + 360
        while not ready():
            assert proc.poll() is None, proc.stderr.read().decode()[-3000:]
            assert time.monotonic() < deadline, "nothing written after 360 s"
            started |= _descendants(proc.pid)
            time.sleep(0.02)
        _hold_task_workers(proc.pid, 0.5, held)
        started |= _descendants(proc.pid)
        assert held and len(started) >= 4, (held, started)
        assert proc.poll() is None and unfinished(), "the run finished before it was held"
        os.killpg(proc.pid, signal.SIGINT)  # what Ctrl-C in a terminal does: the whole foreground group
        # held until the driver has seen the interrupt (it polls every RAY_WAIT_SECONDS = 1 s)
        _hold_task_workers(proc.pid, 3.0, held)
        for pid in held:  # their own SIGINT, pending while they stood, reaches them now
            if _alive(pid):
                os.kill(pid, signal.SIGCONT)
        assert proc.wait(timeout=120) == 130, proc.stderr.read().decode()[-3000:]
        assert "run the same command again to resume" in proc.stderr.read().decode()
        deadline = time.monotonic() + 30
        while [p for p in started if _alive(p)] and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not [p for p in started if _alive(p)], "Ray processes outlived the interrupted command"
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        for pid in started | held:  # never leave one behind, even when an assertion failed
            if _alive(pid):
                os.kill(pid, signal.SIGKILL)
        proc.stderr.close()


def test_collect_on_ray_ends_with_ctrl_c_and_resumes_to_the_local_dataset(
    ray_session, tiny_dataset, tmp_path, tmp_path_factory, capsys
):
    """The first run starts its own Ray instance and is interrupted once it wrote a part; the rerun
    (in this process, on the module's instance) finishes it. The run's Ray workers are held (SIGSTOP)
    from the first part until the interrupt has been noticed, so that it cannot finish first however
    fast the machine: a run that finished before its Ctrl-C would test nothing."""
    out, parts = tmp_path / "data.h5", tmp_path / "data.h5.parts"
    args = ["collect", *TINY_COLLECT, *RAY, "--out", str(out)]
    env = {**os.environ, "RAY_TMPDIR": str(tmp_path_factory.mktemp("ray_cli"))}
    # SIGINT back to its default in the child: a suite started in the background (`make test &`, nohup)
    # hands its children SIGINT ignored, and the command would then finish despite the Ctrl-C.
    _interrupt_once(args, env, lambda: list(parts.glob("*.h5")), lambda: len(list(parts.glob("*.h5"))) < 4)
    assert not out.exists()

    capsys.readouterr()
    assert main(args) == 0  # resumes, here on the module's Ray instance
    done = int(capsys.readouterr().out.split("(")[1].split()[0])
    assert 1 <= done <= 4, "the rerun resumed nothing"
    assert _h5_digest(out) == _h5_digest(tiny_dataset)
    assert not parts.exists()
    assert ray.is_initialized()  # the caller's session is used, not shut down


def test_the_benchmark_on_ray_ends_with_ctrl_c_and_resumes(ray_session, tiny_dataset, tiny_tracks, tmp_path,
                                                            tmp_path_factory, capsys):  # fmt: skip
    """The tiny benchmark's stage graph on its own Ray instance, interrupted while the track transformer trains in
    its task: every Ray process ends with the command, and the rerun (on the module's instance) takes the stage up
    again (its pending record) and makes every entry."""
    run, results = tmp_path / "run", tmp_path / "results"
    args = ["benchmark", "--preset", "tiny", "--methods", "atm,bc", "--seeds", "1", "--dataset", str(tiny_dataset),
            "--set", "labeled_per_task=1", *RAY, "--out", str(run), "--results", str(results), "--quiet"]  # fmt: skip
    env = {**os.environ, "RAY_TMPDIR": str(tmp_path_factory.mktemp("ray_bench"))}
    pending = run / "stages" / "track_transformer.pending.json"
    _interrupt_once(args, env, pending.exists, lambda: not (run / "stages" / "track_transformer.json").exists())
    assert pending.exists() and not (results / "entries" / "atm").exists()  # nothing finished is lost or made up

    capsys.readouterr()
    assert main(args) == 0
    report = json.loads((results / "results.json").read_text())
    assert set(report["methods"]) == {"atm", "bc"}
    assert (run / "stages" / "track_transformer.json").exists() and not pending.exists()
    assert ray.is_initialized()

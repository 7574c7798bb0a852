"""`anytraj bench tracks`: size, FLOPs and latency of the track transformer presets.

The matmul peak is measured in the same run (2048 x 2048 fp32 and bf16 matmuls), so the
achieved FLOP/s of the model can be read as a fraction of what this machine can do.
"""

from __future__ import annotations

import math
import os
import platform
import time
from collections.abc import Callable
from datetime import date
from pathlib import Path

import torch
from torch.utils.flop_counter import FlopCounterMode

from anytraj.atomic import write_text_atomic
from anytraj.training.bf16_inference import inference_autocast
from anytraj.training.rng import preserved_global_state

# Training samples per epoch of the mw10 `train` split (550 episodes x 2 views x every frame),
# as `anytraj train-tracks data/mw10.h5` reports it (1390 steps of 64).
MW10_TRAIN_SAMPLES = 1390 * 64


def matmul_peak(dtype: torch.dtype, n: int = 2048, repeats: int = 10) -> float:
    """FLOP/s of the fastest of `repeats` n x n matmuls in `dtype`, after two warm-up ones. The fastest, not
    the mean: these hosts slow down by up to 2x for seconds at a time (measured: 318-657 GFLOP/s bf16 within
    one minute), and a slow phase is the neighbours' load, not the CPU's peak."""
    a, b = torch.randn(n, n, dtype=dtype), torch.randn(n, n, dtype=dtype)
    for _ in range(2):
        a @ b
    fastest = math.inf
    for _ in range(repeats):
        start = time.perf_counter()
        a @ b
        fastest = min(fastest, time.perf_counter() - start)
    return 2 * n**3 / fastest


class PeakProbe:
    """The fastest matmul of each precision seen over a run, sampled between its timed measurements (`sample`),
    so that a share of the peak compares the model's fastest call with the peak of the same phases of the host."""

    def __init__(self, precisions: tuple[str, ...] = ("fp32", "bf16")) -> None:
        self.peaks = dict.fromkeys(precisions, 0.0)

    def sample(self) -> None:
        for p in self.peaks:
            dtype = torch.bfloat16 if p == "bf16" else torch.float32
            self.peaks[p] = max(self.peaks[p], matmul_peak(dtype, repeats=3))


def cpu_description() -> str:
    """The CPU model, its widest vector unit and whether it computes bf16 natively: what decides which
    precision is faster. The reports keep one section per description, so CPUs never share a table."""
    from anytraj import mkl_vendor
    from anytraj.training.precision import cpu_has_native_bf16, cpu_info

    model, flags = cpu_info()
    isa = "AVX-512" if "avx512f" in flags else "AVX2" if "avx2" in flags else "no AVX2"
    bf16 = "native bf16" if cpu_has_native_bf16() else "no native bf16"
    # MKL's AVX-512 kernels on an AMD CPU (anytraj/mkl_vendor.py) double its fp32 matmuls: their own section
    mkl = ", MKL's AVX-512 kernels" if mkl_vendor.status().startswith("on") else ""
    return f"{model or platform.processor() or 'unknown CPU'} ({isa}, {bf16}{mkl})"


SECTION_PREFIX = "## On "


def write_cpu_section(out: Path, title: str, body: str) -> str:
    """Write `body` as this CPU's section of the report `out` (`# title`, then one `## On <CPU>` section per
    CPU kind measured): a section of another CPU stays as it was, this CPU's is replaced. Returns the file."""
    heading = f"{SECTION_PREFIX}{cpu_description()}"
    sections: dict[str, str] = {}
    if Path(out).exists():
        current = None
        for line in Path(out).read_text().splitlines():
            if line.startswith(SECTION_PREFIX):
                current = line
                sections[current] = ""
            elif current is not None:
                sections[current] += line + "\n"
    sections[heading] = "\n" + body.strip() + "\n\n"
    parts = [
        f"# {title}",
        "",
        "One section per CPU kind it was measured on (the precision that wins depends on it).",
        "",
    ]
    for name, text in sections.items():
        parts.append(name + "\n" + text.rstrip() + "\n")
    text = "\n".join(parts)
    write_text_atomic(out, text)
    return text


def interleaved_stats(
    fns: dict[str, Callable[[], object]], repeats: int, probe: PeakProbe | None = None
) -> dict[str, tuple[float, float]]:
    """{name: (median, fastest) seconds} of each of `fns` over `repeats` rounds, one call of each per round (after
    3 warm-up rounds), the peak probe sampled every few rounds: the host's slow phases fall on every function
    alike, so their ratios (fp32 against bf16, model against peak) hold even when the absolute times drift."""
    for _ in range(3):
        for fn in fns.values():
            fn()
    times: dict[str, list[float]] = {name: [] for name in fns}
    for i in range(repeats):
        if probe is not None and i % 3 == 0:
            probe.sample()
        for name, fn in fns.items():
            start = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - start)
    return {name: (sorted(t)[len(t) // 2], min(t)) for name, t in times.items()}


def median_latency(fn, repeats: int) -> float:
    """Median seconds of `fn()` over `repeats` calls, after 3 warm-up calls."""
    return interleaved_stats({"fn": fn}, repeats)["fn"][0]


def median_ms(fn, repeats: int) -> float:
    """`median_latency` in milliseconds."""
    return 1e3 * median_latency(fn, repeats)


def call_flops(fn) -> float:
    """Floating-point operations of one call of `fn` (matmuls, convolutions, attention, as torch counts them).
    Attention runs on SDPA's math backend here: torch's counter has no formula for the fused CPU kernel, which
    would leave attention's matmuls (8 % of the paper track transformer) out of the count."""
    from torch.nn.attention import SDPBackend, sdpa_kernel

    with FlopCounterMode(display=False) as counter, sdpa_kernel([SDPBackend.MATH]):
        fn()
    return float(counter.get_total_flops())


@torch.inference_mode()
@preserved_global_state()  # seeds torch for the random weights; the caller's RNG is restored
def bench_track_transformer(presets: tuple[str, ...] = ("small", "paper"), repeats: int = 30) -> dict:
    from anytraj.models.configuration_track_transformer import config_from_preset
    from anytraj.models.modeling_track_transformer import TrackTransformer

    torch.manual_seed(0)
    probe = PeakProbe()
    probe.sample()
    rows = []
    for name in presets:
        cfg = config_from_preset(name)
        with torch.inference_mode(False):  # ordinary weights, as a loaded model has (bf16_weights caches their casts)
            model = TrackTransformer(cfg).eval()
        for views in (1, 2):
            image = torch.rand(views, 3, cfg.image_size, cfg.image_size)
            text = torch.randn(views, cfg.text_dim)
            points = torch.rand(views, cfg.num_points, 2)
            flops = call_flops(
                lambda model=model, image=image, text=text, points=points: model.predict(image, text, points)
            )

            def run(precision, image=image, text=text, points=points, model=model):
                with inference_autocast(precision, model):
                    return model.predict(image, text, points)

            precisions = ("fp32", "bf16")
            stats = interleaved_stats({p: lambda p=p: run(p) for p in precisions}, repeats, probe)
            for precision in precisions:
                seconds, fastest = stats[precision]
                rows.append(
                    {
                        "preset": name,
                        "params": sum(p.numel() for p in model.parameters()),
                        "views": views,
                        "precision": precision,
                        "gflops": flops / 1e9,
                        "latency_ms": seconds * 1e3,
                        "achieved_gflops_s": flops / seconds / 1e9,
                        "fastest_s": fastest,
                    }
                )
    training = [train_throughput(name, precision) for name in presets for precision in ("fp32", "bf16")]
    probe.sample()
    peaks = probe.peaks
    for row in rows:  # fastest call against the fastest matmul of the run
        row["fraction_of_peak"] = row["gflops"] * 1e9 / row.pop("fastest_s") / peaks[row["precision"]]
    return {
        "peaks_gflops_s": {k: v / 1e9 for k, v in peaks.items()},
        "rows": rows,
        "training": training,
        "threads": torch.get_num_threads(),
    }


@preserved_global_state()  # seeds torch for the random weights; the caller's RNG is restored
def train_throughput(preset: str, precision: str, batch_size: int = 64, steps: int = 4) -> dict:
    """Training samples/s (forward + backward + AdamW step, image masking on) at one batch size."""
    from anytraj.models.configuration_track_transformer import config_from_preset
    from anytraj.models.modeling_track_transformer import TrackTransformer

    with torch.inference_mode(False):
        torch.manual_seed(0)
        cfg = config_from_preset(preset)
        model = TrackTransformer(cfg).train()
        optimizer = torch.optim.AdamW(model.parameters(), lr=1e-4)
        B = batch_size
        batch = {
            "image": torch.rand(B, 3, cfg.image_size, cfg.image_size),
            "text_emb": torch.randn(B, cfg.text_dim),
            "tracks": torch.rand(B, cfg.num_points, cfg.horizon, 2),
            "vis": torch.ones(B, cfg.num_points, cfg.horizon, dtype=torch.bool),
        }
        times = []
        for _ in range(steps + 1):
            start = time.perf_counter()
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=precision == "bf16"):
                loss, _ = model(batch)
            loss.backward()
            optimizer.step()
            optimizer.zero_grad()
            times.append(time.perf_counter() - start)
    return {"preset": preset, "precision": precision, "batch_size": B, "samples_per_s": B / min(times[1:])}


def write_track_transformer_report(result: dict, out: Path, command: str) -> str:
    peaks = result["peaks_gflops_s"]
    lines = [
        f"Command: `{command}`  ",
        f"Date: {date.today().isoformat()}  ",
        f"Load average (1 min) when the report was written: {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores "
        "(other jobs on the machine slow the throughput numbers).  ",
        f"Machine: {platform.machine()}, {cpu_description()}, {result['threads']} torch threads, torch {torch.__version__}  ",
        f"Matmul peak measured in the same run (the fastest 2048x2048 matmul, sampled between the timings): fp32 {peaks['fp32']:.0f} "
        f"GFLOP/s, bf16 {peaks['bf16']:.0f} GFLOP/s.",
        "",
        "One generation = one `predict` call: images (one per view) + instruction + 32 query points -> 16 future steps. "
        "Batch 1 per view; two views are one batch of 2. FLOPs from `torch.utils.flop_counter` (attention's matmuls "
        "included); latency and achieved GFLOP/s are from the median call (fp32 and bf16 timed in interleaved rounds), 'of matmul peak' from the fastest call "
        "against the fastest matmul (the hosts slow down for seconds at a time: such a phase counts against neither). "
        "bf16 runs as the policies run it: weights cast once, attention as bf16 matmuls (training/bf16_inference.py).",
        "",
        "| preset | params | views | precision | GFLOPs | latency (ms) | achieved GFLOP/s | of matmul peak |",
        "|---|---:|---:|---|---:|---:|---:|---:|",
    ]
    for r in result["rows"]:
        lines.append(
            f"| {r['preset']} | {r['params'] / 1e6:.2f} M | {r['views']} | {r['precision']} | {r['gflops']:.3f} | "
            f"{r['latency_ms']:.2f} | {r['achieved_gflops_s']:.0f} | {r['fraction_of_peak']:.0%} |"
        )
    lines += [
        "",
        "Training throughput (forward + backward + AdamW, batch 64, image masking on; best of 4 steps). "
        f"An epoch of the mw10 training split is {MW10_TRAIN_SAMPLES:,} samples (550 episodes x 2 views x every frame):",
        "",
        "| preset | precision | samples/s | one mw10 epoch (min) |",
        "|---|---|---:|---:|",
    ]
    for r in result.get("training", []):
        lines.append(
            f"| {r['preset']} | {r['precision']} | {r['samples_per_s']:.0f} | {MW10_TRAIN_SAMPLES / r['samples_per_s'] / 60:.0f} |"
        )
    target = [r for r in result["rows"] if r["preset"] == "paper" and r["views"] == 2 and r["precision"] == "bf16"]
    if target:
        ms = target[0]["latency_ms"]
        lines += [
            "",
            f"Target (paper preset, two views, bf16, <= 15 ms): **{'met' if ms <= 15 else 'NOT met'}** ({ms:.1f} ms).",
        ]
    return write_cpu_section(out, "Track transformer compute", "\n".join(lines))

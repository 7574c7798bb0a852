"""`anytraj bench unipi`: the paper's computation table on this machine - FLOPs and latency of one generation
(and per episode) of ATM's track transformer, the UniPi plan and the UniPi-Replan prediction.

A generation is what each method computes to get its next guidance: ATM, the track transformer on the newest
frame of both views (one batch of 2, 32 grid points each), every control step; UniPi, the 7-frame plan (every
DDIM step of the video model over the stacked frames), once per episode; UniPi-Replan, the frame 8 steps ahead,
every 8 steps. Random weights (latency does not depend on training), the same precision rules for all (fp32,
and bf16 only where the CPU computes it natively unless asked for). FLOPs as torch's FlopCounterMode counts
them (matmuls, convolutions, attention).
"""

from __future__ import annotations

import argparse
import math
import os
import platform
from datetime import date
from pathlib import Path

import torch

from anytraj.argtypes import command_line, positive_int, positive_int_list
from anytraj.atomic import write_text_atomic
from anytraj.models.bench import call_flops, cpu_description, matmul_peak, median_ms
from anytraj.policies.bench_hooks import BenchCommand, bench_precisions
from anytraj.training.rng import preserved_global_state

# The paper's Table (appendix, V100): TFLOPs and seconds per generation.
PAPER_V100 = {"atm": (1.56, 0.015), "unipi_replan": (13.09, 4.51), "unipi": (39.29, 8.14)}
# Control steps of the episode the per-episode columns assume (mw10's expert episodes: 81 on average).
EPISODE_STEPS = 100


@torch.inference_mode()
@preserved_global_state()  # seeds torch for the random weights; the caller's RNG is restored
def bench_unipi(
    tt_presets: tuple[str, ...] = ("small", "paper"),
    video_presets: tuple[str, ...] = ("small",),
    repeats: int = 5,
    precisions: tuple[str, ...] = ("fp32",),
    episode_steps: int = EPISODE_STEPS,
    sample_steps: tuple[int, ...] = (),
) -> dict:
    """`sample_steps`: the DDIM step counts to measure the video models at (a row each; default the preset's).
    A trained UniPi policy samples with the count best on held-out videos (its config.json's sample_steps)."""
    from anytraj.models.configuration_track_transformer import config_from_preset
    from anytraj.models.modeling_track_transformer import TrackTransformer
    from anytraj.policies.unipi.configuration_unipi import video_model_config
    from anytraj.policies.unipi.modeling_unipi import VideoDiffusionModel

    torch.manual_seed(0)
    dtypes = {"fp32": torch.float32, "bf16": torch.bfloat16}
    peaks = {p: matmul_peak(dtypes[p]) for p in precisions}
    models = []  # (method, preset, description, generations per episode, fn, params, DDIM steps or None)
    for preset in tt_presets:
        tt = TrackTransformer(config_from_preset(preset)).eval()
        c = tt.config
        images, text = torch.rand(2, 3, c.image_size, c.image_size), torch.randn(2, c.text_dim)
        grid = torch.rand(2, 32, 2)
        models.append(
            (
                "atm",
                preset,
                f"track transformer, 2 views x 32 points, {c.image_size} px",
                episode_steps,
                lambda tt=tt, images=images, text=text, grid=grid: tt.predict(images, text, grid),
                tt.num_parameters(),
                None,
            )
        )
    for preset in video_presets:
        for method, kind in (("unipi", "plan"), ("unipi_replan", "replan")):
            for steps in sample_steps or (video_model_config(preset, kind).sample_steps,):
                model = VideoDiffusionModel(video_model_config(preset, kind, use_ema=False, sample_steps=steps)).eval()
                c = model.config
                cond, text = torch.rand(1, 3, c.image_size, c.image_size), torch.randn(1, c.text_dim)
                per_episode = 1 if kind == "plan" else math.ceil(episode_steps / c.frame_stride)
                what = f"{c.num_frames} frames" if kind == "plan" else f"1 frame {c.frame_stride} steps ahead"
                guidance = "" if c.guidance_scale == 1.0 else f", guidance {c.guidance_scale} (2 passes per step)"
                models.append(
                    (
                        method,
                        preset,
                        f"video UNet, {what}, {c.image_size} px, {c.sample_steps} DDIM steps{guidance}",
                        per_episode,
                        lambda m=model, cond=cond, text=text: m.sample(
                            cond, text, generator=torch.Generator().manual_seed(0)
                        ),
                        model.num_parameters(),
                        steps,
                    )
                )
    rows = []
    for method, preset, description, per_episode, fn, params, steps in models:
        flops = call_flops(fn)
        for precision in precisions:
            bf16 = precision == "bf16"

            def run(fn=fn, bf16=bf16) -> None:
                with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                    fn()

            ms = median_ms(run, repeats)
            rows.append(
                {
                    "method": method,
                    "preset": preset,
                    "precision": precision,
                    "what": description,
                    "params": params,
                    "flops": flops,
                    "ms": ms,
                    "per_episode": per_episode,
                    "sample_steps": steps,
                    "peak_share": flops / (ms / 1e3) / peaks[precision],
                }
            )
    return {"rows": rows, "peaks": peaks, "threads": torch.get_num_threads(), "episode_steps": episode_steps}


def write_unipi_report(result: dict, out: Path, command: str) -> str:
    names = {"atm": "ATM", "unipi_replan": "UniPi-Replan", "unipi": "UniPi"}
    lines = [
        "# Computation per generation: ATM, UniPi-Replan, UniPi",
        "",
        f"Command: `{command}`  ",
        f"Date: {date.today().isoformat()}  ",
        f"Load average (1 min) when the report was written: {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores "
        "(other jobs on the machine slow these numbers).  ",
        f"Machine: {platform.machine()}, {cpu_description()}, torch threads: {result['threads']}, torch {torch.__version__}",
        "",
        "A generation is what a method computes for its next guidance: ATM's track transformer on the newest frame "
        "of both views (every control step), UniPi's 7-frame plan (once per episode), UniPi-Replan's frame 8 steps "
        f"ahead (every 8 steps). Per episode: {result['episode_steps']} control steps. Random weights, medians; "
        "FLOPs as torch's FlopCounterMode counts them. Matmul peak measured in the same run (2048 x 2048): "
        + ", ".join(f"{p} {v / 1e9:.0f} GFLOP/s" for p, v in result["peaks"].items())
        + "; 'share' = the model's FLOP/s as a fraction of it.",
        "",
        "| method | preset | what | params | GFLOP / generation | ms / generation | share | generations / episode "
        "| GFLOP / episode | s / episode | paper (V100): TFLOPs, s / generation |",
        "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in result["rows"]:
        tflops, seconds = PAPER_V100[r["method"]]
        lines.append(
            f"| {names[r['method']]} | {r['preset']} ({r['precision']}) | {r['what']} | {r['params'] / 1e6:.2f} M | "
            f"{r['flops'] / 1e9:.2f} | {r['ms']:.1f} | {100 * r['peak_share']:.0f} % | {r['per_episode']} | "
            f"{r['flops'] * r['per_episode'] / 1e9:.1f} | {r['ms'] * r['per_episode'] / 1e3:.2f} | "
            f"{tflops} TFLOPs, {seconds} s |"
        )
    lines += [
        "",
        "The paper's row is its own models on a V100 (ATM's 12 M-parameter track transformer at 128 px; AVDC-sized "
        "video UNets at the paper's resolution), copied from its appendix table; ours are the models this project "
        "trains, on this CPU. The video models here are 32 px and ~1 M parameters (docs/methods/unipi.md, UniPi and "
        "UniPi-Replan), far smaller than the paper's, so the absolute gap to the paper is no statement about speed; "
        "the ratios between the methods are the comparable part.",
        "",
    ]
    atm_small = next((r for r in result["rows"] if r["method"] == "atm" and r["preset"] == "small"), None)
    if atm_small is not None:
        ratios = []
        video_rows = [r for r in result["rows"] if r["method"] != "atm" and r["precision"] == atm_small["precision"]]
        for r in sorted(video_rows, key=lambda r: r["method"] != "unipi_replan"):
            flops, ms = r["flops"] / atm_small["flops"], r["ms"] / atm_small["ms"]
            ratios.append(
                f"{names[r['method']]} at {r['sample_steps']} DDIM steps {flops:.1f}x the FLOPs and "
                f"{ms:.1f}x the latency of one ATM (small) generation"
            )
        paper = [
            f"{names[m]} {PAPER_V100[m][0] / PAPER_V100['atm'][0]:.1f}x / {PAPER_V100[m][1] / PAPER_V100['atm'][1]:.0f}x"
            for m in ("unipi_replan", "unipi")
        ]
        if ratios:
            lines += [f"Per generation here: {'; '.join(ratios)} (paper: {', '.join(paper)}).", ""]
    text = "\n".join(lines)
    write_text_atomic(out, text)
    return text


def add_bench_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--repeats", type=positive_int, default=5)
    p.add_argument(
        "--precisions", default=None, help="fp32,bf16 (default: bf16 too only where the CPU computes it natively)"
    )
    p.add_argument(
        "--sample-steps",
        type=positive_int_list,
        default=(),
        metavar="N,M,...",
        help="DDIM step counts to time the video models at, a row each (default: the preset's, 10); a trained "
        "UniPi policy's count is its config.json's sample_steps",
    )
    p.add_argument("--out", type=Path, default=Path("docs/benchmarks/unipi.md"))


def run_bench_command(args: argparse.Namespace) -> int:
    precisions = bench_precisions(args.precisions, "bench unipi")
    result = bench_unipi(repeats=args.repeats, precisions=precisions, sample_steps=args.sample_steps)
    print(write_unipi_report(result, args.out, command=command_line(args.argv)))
    return 0


BENCH_COMMAND = BenchCommand(
    name="unipi",
    help="FLOPs and latency per generation: ATM's track transformer vs UniPi vs UniPi-Replan",
    add_arguments=add_bench_arguments,
    run=run_bench_command,
)

"""`anytraj bench policy`: one closed-loop control step, split into track transformer, policy and env."""

from __future__ import annotations

import os
import platform
from datetime import date
from functools import partial
from pathlib import Path

import numpy as np
import torch

from anytraj.models.bench import (
    PeakProbe,
    call_flops,
    cpu_description,
    interleaved_stats,
    median_ms,
    write_cpu_section,
)
from anytraj.policies.bench_hooks import BenchContext, latency_benches
from anytraj.training.bf16_inference import inference_autocast
from anytraj.training.rng import preserved_global_state


@torch.inference_mode()
@preserved_global_state()  # seeds torch for the random weights; the caller's RNG is restored
def bench_policy(
    presets: tuple[str, ...] = ("small", "paper"),
    repeats: int = 10,
    task: str = "reach",
    precisions: tuple[str, ...] = ("fp32", "bf16"),
) -> dict:
    from anytraj.envs import DEFAULT_ENV, make

    torch.manual_seed(0)
    env = make(DEFAULT_ENV, task, image_size=128)
    obs, _ = env.reset(seed=0)
    action = np.zeros(env.action_dim, dtype=np.float32)

    def env_step():
        nonlocal obs
        obs, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            obs, _ = env.reset(seed=0)

    env_ms = median_ms(env_step, repeats * 3)
    env.close()
    probe = PeakProbe(precisions)
    timings = [row for name in presets for row in _bench_preset(name, repeats, env_ms, precisions, probe)]
    tt_ms = {(r["preset"], r["precision"]): r["track_transformer_ms"] for r in timings}
    context = BenchContext(presets, repeats, precisions, env_ms, tt_ms)
    sections = {name: bench(context) for name, bench in latency_benches().items()}  # each plug-in's own part
    peaks = dict(probe.peaks)  # the fastest matmul sampled between the timings
    rows = [_with_peak_shares(row, peaks) for row in timings]
    return {"rows": rows, "sections": sections, "threads": torch.get_num_threads(), "task": task, "peaks": peaks}


def _bench_preset(name: str, repeats: int, env_ms: float, precisions: tuple[str, ...], probe: PeakProbe) -> list[dict]:
    """One row per precision for the track transformer + policy presets `name`, random weights."""
    from anytraj.models.configuration_track_transformer import config_from_preset
    from anytraj.models.modeling_track_transformer import TrackTransformer
    from anytraj.policies.common.configuration_track_policy import policy_config_from_preset
    from anytraj.policies.common.modeling_track_policy import TrackPolicy

    with torch.inference_mode(False):  # ordinary weights, as a loaded policy has (bf16_weights caches their casts)
        tt = TrackTransformer(config_from_preset(name)).eval()
        policy = TrackPolicy(policy_config_from_preset(name)).eval()
    cfg = policy.config
    V, F, S, L = cfg.num_views, cfg.frame_history, cfg.image_size, cfg.track_length
    images = torch.rand(V, 3, S, S)
    text, grid = torch.randn(V, tt.config.text_dim), torch.rand(V, cfg.num_points, 2)
    batch = {
        "images": torch.rand(1, F, V, 3, S, S),
        "proprio": torch.randn(1, F, cfg.proprio_dim),
        "tracks": torch.rand(1, F, V, cfg.num_points, cfg.track_horizon, 2),
        "text_emb": torch.randn(1, cfg.text_dim),
    }
    frame_tracks = policy.encode_tracks(batch["tracks"][0, :1, ..., :L, :])  # (1, V, K, L, 2)
    window_tracks = frame_tracks[None].expand(1, F, -1, -1, -1, -1)  # (1, F, V, K, L, 2)
    encodings = torch.randn(1, F, cfg.temporal_dim)  # the window's cached frame encodings

    def track_transformer() -> None:
        tt.predict(images, text, grid)

    def policy_full() -> None:
        policy.predict_actions(batch)

    def policy_step() -> None:
        # what `ATMPolicy.select_action` runs: the newest frame through the spatial encoder, then the
        # temporal decoder over the window's cached encodings
        policy.encode_frames(batch["images"][0, :1], frame_tracks, None)  # ATM: no text token (BC has one)
        policy.decode_actions(encodings, batch["proprio"], window_tracks)

    flops = {
        "track_transformer": call_flops(track_transformer),
        "policy_full": call_flops(policy_full),
        "policy_incremental": call_flops(policy_step),
    }

    def as_run(fn, precision: str):
        def run() -> None:
            with inference_autocast(precision, tt, policy):  # as the policies run it
                fn()

        return run

    parts = {"tt": track_transformer, "full": policy_full, "step": policy_step}
    timed = {(part, p): as_run(fn, p) for p in precisions for part, fn in parts.items()}
    if openvino_available():  # ANYTRAJ_INFERENCE_RUNTIME=openvino: outside the bf16 weights swap, as ATM calls it
        from anytraj.training.openvino_runtime import openvino_function

        ov_tt = {p: openvino_function(tt, "predict", tt.predict, p) for p in precisions}
        timed.update({("tt_openvino", p): partial(ov_tt[p], images, text, grid) for p in precisions})

        def openvino_step(p: str) -> None:  # what ATMPolicy.select_action runs on OpenVINO
            frame = batch["images"][0, :1]
            openvino_function(policy, "encode", lambda i, t: policy.encode_frames(i, t, None), p)(frame, frame_tracks)
            openvino_function(policy, "decode_proprio", policy.decode_actions, p)(
                encodings, batch["proprio"], window_tracks.contiguous()
            )

        timed.update({("step_openvino", p): partial(openvino_step, p) for p in precisions})

        def openvino_atm_step(p: str) -> None:  # both back to back, as one select_action on OpenVINO runs them
            ov_tt[p](images, text, grid)
            openvino_step(p)

        timed.update({("atm_step_openvino", p): partial(openvino_atm_step, p) for p in precisions})
    stats = interleaved_stats(timed, repeats, probe)
    rows = []
    for precision in precisions:
        (tt_ms, tt_best), (full_ms, _), (step_ms, step_best) = [
            (1e3 * stats[part, precision][0], 1e3 * stats[part, precision][1]) for part in parts
        ]
        both = (tt, policy)
        profile = (
            _profile(lambda: (track_transformer(), policy_step()), precision, both, repeats) if name == "small" else []
        )
        rows.append(
            {
                "preset": name,
                "precision": precision,
                "track_transformer_ms": tt_ms,
                "profile": profile,
                "policy_full_ms": full_ms,
                "policy_ms": step_ms,
                "env_ms": env_ms,
                "step_ms": tt_ms + step_ms,
                "total_ms": tt_ms + step_ms + env_ms,
                "tt_fastest_ms": tt_best,
                **{
                    f"{part}_ms": 1e3 * stats[part, precision][0]
                    for part in ("tt_openvino", "step_openvino", "atm_step_openvino")
                    if (part, precision) in stats
                },
                **(
                    {"tt_openvino_fastest_ms": 1e3 * stats["tt_openvino", precision][1]}
                    if ("tt_openvino", precision) in stats
                    else {}
                ),
                "policy_fastest_ms": step_best,
                "flops": flops,
                "tt_params": tt.num_parameters(),
                "policy_params": policy.num_parameters(),
                "frames": F,
            }
        )
    return rows


def _with_peak_shares(row: dict, peaks: dict[str, float]) -> dict:
    """The row with the TT's and the policy step's FLOP/s as fractions of this run's matmul peak (fastest call
    against fastest matmul: a slow phase of the host counts against neither)."""
    peak, flops = peaks[row["precision"]], row["flops"]
    shares = {
        "tt_peak_share": flops["track_transformer"] / (row["tt_fastest_ms"] / 1e3) / peak,
        "policy_peak_share": flops["policy_incremental"] / (row["policy_fastest_ms"] / 1e3) / peak,
    }
    if "tt_openvino_fastest_ms" in row:
        shares["tt_openvino_peak_share"] = flops["track_transformer"] / (row["tt_openvino_fastest_ms"] / 1e3) / peak
    return {**row, **shares}


def _profile(step, precision: str, modules: tuple, repeats: int, top: int = 10) -> list[dict]:
    """The operators that take the most time in `step` (self CPU time per step), for a model too small to be
    compute-bound: where its time goes besides the matmuls."""
    from torch.profiler import ProfilerActivity, profile

    def run() -> None:
        with inference_autocast(precision, *modules):
            step()

    run()
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(repeats):
            run()
    events = sorted(prof.key_averages(), key=lambda e: e.self_cpu_time_total, reverse=True)
    total = sum(e.self_cpu_time_total for e in events)
    return [
        {
            "op": e.key,
            "ms": e.self_cpu_time_total / 1e3 / repeats,
            "share": e.self_cpu_time_total / total,
            "calls": e.count / repeats,
        }
        for e in events[:top]
    ]


def write_policy_report(result: dict, out: Path, command: str) -> str:
    lines = [
        f"Command: `{command}`  ",
        f"Date: {date.today().isoformat()}  ",
        f"Load average (1 min) when the report was written: {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores "
        "(other jobs on the machine slow these numbers).  ",
        f"Machine: {platform.machine()}, {cpu_description()}, {result['threads']} torch threads, torch {torch.__version__}",
        "",
        "One control step of an ATM policy = the track transformer on the newest frame of both views (one batch of 2, "
        "32 grid points each) + the policy + one env step with two 128 px cameras "
        f"(Meta-World {result['task']}). The policy runs incrementally, as `select_action` does: only the newest "
        "frame goes through its spatial encoder, the earlier frames' encodings are cached (the full recomputation of "
        "the window is shown beside it). Random weights (latency does not depend on training). Medians, the parts "
        "and precisions timed in interleaved rounds (so a slow phase of the host falls on all alike). "
        "Matmul peak measured in the same run (the fastest 2048x2048 matmul, sampled between the timings): "
        + ", ".join(f"{p} {v / 1e9:.0f} GFLOP/s" for p, v in result["peaks"].items())
        + "; 'share' = the model's FLOP/s in its fastest call as a fraction of it (the hosts slow down for seconds at "
        "a time; fastest against fastest counts such a phase against neither). bf16 runs as the policies run it: "
        "weights cast once, attention as bf16 matmuls (training/bf16_inference.py; ANYTRAJ_BF16_FAST_PATH=0 for plain "
        "autocast).",
        "",
        "| preset | precision | frames | TT (ms) | TT share | policy step (ms) | policy share | policy, full window (ms) "
        "| TT + policy (ms) | env (ms) | total (ms) | steps/s |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in result["rows"]:
        lines.append(
            f"| {r['preset']} | {r['precision']} | {r['frames']} | {r['track_transformer_ms']:.1f} | "
            f"{100 * r['tt_peak_share']:.0f} % | {r['policy_ms']:.1f} | {100 * r['policy_peak_share']:.0f} % | "
            f"{r['policy_full_ms']:.1f} | {r['step_ms']:.1f} | {r['env_ms']:.1f} | {r['total_ms']:.1f} | "
            f"{1e3 / r['total_ms']:.1f} |"
        )
    lines += [
        "",
        "Model sizes and FLOPs per call:",
        "",
        "| preset | TT params | policy params | TT GFLOP | policy step GFLOP | policy full window GFLOP |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for r in result["rows"]:
        if r["precision"] == result["rows"][0]["precision"]:  # one row per preset
            f = r["flops"]
            lines.append(
                f"| {r['preset']} | {r['tt_params'] / 1e6:.2f} M | {r['policy_params'] / 1e6:.2f} M | "
                f"{f['track_transformer'] / 1e9:.3f} | {f['policy_incremental'] / 1e9:.3f} | {f['policy_full'] / 1e9:.3f} |"
            )
    lines += ["", "A BC policy skips the track transformer column.", ""]
    for r in result["rows"]:
        if r.get("profile"):
            lines += [
                f"### Where the small step's time goes ({r['precision']})",
                "",
                "torch's profiler over the TT + policy step: the operators with the most self CPU time per step "
                "(profiled, so ~10-30 % slower than the medians above).",
                "",
                "| operator | ms per step | share | calls per step |",
                "|---|---:|---:|---:|",
            ]
            lines += [
                f"| `{e['op']}` | {e['ms']:.2f} | {100 * e['share']:.0f} % | {e['calls']:.0f} |" for e in r["profile"]
            ]
            lines.append("")
    lines += _openvino_lines(result)
    for section in result.get("sections", {}).values():
        lines += section.lines
    lines += _default_precision_lines(result)
    return write_cpu_section(out, "Closed-loop control step latency", "\n".join(lines))


def openvino_available() -> bool:
    import importlib.util

    return all(importlib.util.find_spec(m) is not None for m in ("openvino", "onnxscript"))


def _openvino_lines(result: dict) -> list[str]:
    """The ATM step on OpenVINO (ANYTRAJ_INFERENCE_RUNTIME=openvino), from the same rounds."""
    rows = [r for r in result["rows"] if r.get("tt_openvino_ms") is not None]
    if not rows:
        return []
    lines = [
        "### On OpenVINO",
        "",
        "`ANYTRAJ_INFERENCE_RUNTIME=openvino` (training/openvino_runtime.py): the track transformer and the policy "
        "step's two networks exported to ONNX and run by OpenVINO, timed in the same interleaved rounds as the "
        "table above (medians; the share as above, fastest call against fastest matmul). 'ATM step' = the two "
        "back to back in one timed call, as `select_action` runs them.",
        "",
        "| preset | precision | TT, torch (ms) | TT, OpenVINO (ms) | TT share, OpenVINO | policy step, torch (ms) "
        "| policy step, OpenVINO (ms) | ATM step, OpenVINO (ms) |",
        "|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r['preset']} | {r['precision']} | {r['track_transformer_ms']:.1f} | {r['tt_openvino_ms']:.1f} | "
            f"{100 * r['tt_openvino_peak_share']:.0f} % | {r['policy_ms']:.1f} | {r['step_openvino_ms']:.1f} | "
            f"{r['atm_step_openvino_ms']:.1f} |"
        )
    return [*lines, ""]


def _default_precision_lines(result: dict) -> list[str]:
    """What the default inference precision picks for each model here, by its rule, from this run's medians."""
    from anytraj.training.precision import BF16_MAX_TIME_RATIO, cpu_has_native_bf16

    timed: dict[tuple[str, str], dict[str, float]] = {}
    for r in result["rows"]:  # ATM measures its two models apart: each may keep its own precision
        timed.setdefault((r["preset"], "ATM: track transformer"), {})[r["precision"]] = r["track_transformer_ms"]
        timed.setdefault((r["preset"], "ATM: policy step"), {})[r["precision"]] = r["policy_ms"]
    for section in result.get("sections", {}).values():
        for model, times in section.step_ms.items():
            timed.setdefault(model, {}).update(times)
    lines = ["### Default inference precision", ""]
    if not cpu_has_native_bf16():
        return lines + ["This CPU has no native bf16 (it would be emulated, ~10x slower): every model runs fp32.", ""]
    if not all({"fp32", "bf16"} <= set(t) for t in timed.values()):
        return lines + ["Measure both precisions (--precisions fp32,bf16) to see the default's choice.", ""]
    lines += [
        f"A policy times its first step in both precisions and keeps bf16 only at <= {BF16_MAX_TIME_RATIO} x the "
        "fp32 time (`measured_precision`, cached per CPU kind and model in ~/.cache/anytraj/inference_precision.json; "
        "ANYTRAJ_INFERENCE_PRECISION forces one). ATM and ATM-DP measure their track transformer on its own, so the "
        "two models may run in different precisions. The same rule on this run's medians:",
        "",
        "| preset | model | fp32 (ms) | bf16 (ms) | bf16 / fp32 | default |",
        "|---|---|---:|---:|---:|---|",
    ]
    chosen: dict[tuple[str, str], tuple[str, float]] = {}
    for (preset, model), t in timed.items():
        ratio = t["bf16"] / t["fp32"]
        choice = "bf16" if ratio <= BF16_MAX_TIME_RATIO else "fp32"
        chosen[preset, model] = choice, t[choice]
        lines.append(f"| {preset} | {model} | {t['fp32']:.1f} | {t['bf16']:.1f} | {ratio:.2f} | {choice} |")
    lines.append("")
    for preset in dict.fromkeys(r["preset"] for r in result["rows"]):
        (tt_p, tt_ms), (pol_p, pol_ms) = chosen[preset, "ATM: track transformer"], chosen[preset, "ATM: policy step"]
        lines.append(
            f"ATM's {preset} step at the defaults: track transformer {tt_p} {tt_ms:.1f} ms + policy {pol_p} "
            f"{pol_ms:.1f} ms = {tt_ms + pol_ms:.1f} ms."
        )
    return lines + [""]

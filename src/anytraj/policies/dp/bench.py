"""Diffusion Policy's and ATM-DP's section of `anytraj bench policy`: the per-frame encoding, one inference (DDIM
over a chunk of actions) and what a control step costs when an inference runs every `action_steps` steps."""

from __future__ import annotations

import torch

from anytraj.models.bench import call_flops, interleaved_stats
from anytraj.policies.bench_hooks import BenchContext, BenchSection
from anytraj.training.bf16_inference import inference_autocast

# The methods this section times, as the report names them.
METHODS = {"dp": "Diffusion Policy", "atm_dp": "ATM-DP"}


def bench_diffusion(ctx: BenchContext) -> BenchSection:
    rows = [row for preset in ctx.presets for method in METHODS for row in _bench_method(method, preset, ctx)]
    step_ms: dict[tuple[str, str], dict[str, float]] = {}
    for r in rows:  # the step that runs the inference: what the default precision rule times
        step_ms.setdefault((r["preset"], f"{METHODS[r['method']]}: inference step"), {})[r["precision"]] = r["worst_ms"]
    return BenchSection(lines=_report_lines(rows), step_ms=step_ms, rows=rows)


def _bench_method(method: str, preset: str, ctx: BenchContext) -> list[dict]:
    from anytraj.policies import make_policy

    with torch.inference_mode(False):  # ordinary weights, as a loaded policy has
        policy = make_policy(method, preset).eval()
    net, cfg = policy.acting_net, policy.config
    V, S = cfg.num_views, cfg.image_size
    images = torch.rand(1, V, 3, S, S)
    tracks = torch.rand(1, V, cfg.num_points, cfg.track_length, 2)
    text = torch.randn(1, cfg.text_dim)
    frames = torch.randn(1, cfg.frame_history, cfg.frame_dim)  # the window's cached frame encodings
    proprio = torch.randn(1, cfg.frame_history, cfg.proprio_dim)

    def encode() -> None:
        net.encode_frames(images, tracks, text)

    def infer() -> None:
        policy.sample_chunk(net.condition(frames, proprio, tracks, text))

    def as_run(fn, precision: str):
        def run() -> None:
            with inference_autocast(precision, policy, net):  # as DiffusionPolicy.select_action runs it
                fn()

        return run

    flops = {"encode": call_flops(encode), "inference": call_flops(infer)}
    parts = {"encode": encode, "infer": infer}
    timed = {(part, p): as_run(fn, p) for p in ctx.precisions for part, fn in parts.items()}
    stats = interleaved_stats(timed, ctx.repeats)
    rows = []
    for precision in ctx.precisions:
        encode_ms, infer_ms = (1e3 * stats[part, precision][0] for part in parts)
        track_ms = (
            ctx.track_transformer_ms[(preset, precision)] if not cfg.bc_mode else 0.0
        )  # ATM-DP: the TT on every frame
        per_step = track_ms + encode_ms + infer_ms / cfg.action_steps
        rows.append(
            {
                "preset": preset,
                "precision": precision,
                "method": method,
                "track_transformer_ms": track_ms,
                "encode_ms": encode_ms,
                "inference_ms": infer_ms,
                "action_steps": cfg.action_steps,
                "inference_steps": cfg.inference_steps,
                "step_ms": per_step,
                "worst_ms": track_ms + encode_ms + infer_ms,
                "env_ms": ctx.env_ms,
                "total_ms": per_step + ctx.env_ms,
                "flops": flops,
                "params": sum(p.numel() for p in policy.net.parameters()),
            }
        )
    return rows


def _report_lines(rows: list[dict]) -> list[str]:
    first = rows[0]
    lines = [
        "### Diffusion Policy and ATM-DP",
        "",
        f"One inference = {first['inference_steps']} DDIM steps of the 1-D U-Net over a chunk of actions, of which "
        f"{first['action_steps']} are executed: the inference runs every {first['action_steps']} control steps. "
        "Every frame is still encoded as it arrives (ATM-DP: after the track transformer), so a control step "
        "costs TT + encoding + inference / actions per inference (amortized); the step that runs the inference "
        "costs TT + encoding + inference.",
        "",
        "| preset | precision | method | params | TT (ms) | frame encoding (ms) | one inference (ms) "
        "| per step, amortized (ms) | inference step (ms) | + env (ms) | steps/s |",
        "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r['preset']} | {r['precision']} | {r['method']} | {r['params'] / 1e6:.2f} M | "
            f"{r['track_transformer_ms']:.1f} | {r['encode_ms']:.1f} | {r['inference_ms']:.1f} | "
            f"{r['step_ms']:.1f} | {r['worst_ms']:.1f} | {r['total_ms']:.1f} | {1e3 / r['total_ms']:.1f} |"
        )
    return lines + [""]

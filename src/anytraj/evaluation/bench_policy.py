"""`anytraj bench policy`: one closed-loop control step, split into track transformer, policy and env."""

from __future__ import annotations

import os
import platform
from datetime import date
from pathlib import Path

import numpy as np
import torch

from anytraj.config_io import write_text_atomic
from anytraj.training.rng import preserved_global_state


def _median_ms(fn, repeats: int) -> float:
    from anytraj.models.bench import median_latency

    return 1e3 * median_latency(fn, repeats)


@torch.inference_mode()
@preserved_global_state()  # seeds torch for the random weights; the caller's RNG is restored
def bench_policy(presets: tuple[str, ...] = ("small", "paper"), repeats: int = 10, task: str = "reach") -> dict:
    from anytraj.envs import DEFAULT_ENV, make
    from anytraj.models.configuration_track_transformer import config_from_preset
    from anytraj.models.modeling_track_transformer import TrackTransformer
    from anytraj.policies.atm.configuration_atm import policy_config_from_preset
    from anytraj.policies.atm.modeling_atm import TrackPolicy

    torch.manual_seed(0)
    env = make(DEFAULT_ENV, task, image_size=128)
    obs, _ = env.reset(seed=0)
    action = np.zeros(env.action_dim, dtype=np.float32)

    def env_step():
        nonlocal obs
        obs, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            obs, _ = env.reset(seed=0)

    env_ms = _median_ms(env_step, repeats * 3)
    rows = []
    for name in presets:
        tt = TrackTransformer(config_from_preset(name)).eval()
        policy = TrackPolicy(policy_config_from_preset(name)).eval()
        cfg = policy.config
        V, F = cfg.num_views, cfg.frame_history
        images = torch.rand(V, 3, cfg.image_size, cfg.image_size)
        text, grid = torch.randn(V, tt.config.text_dim), torch.rand(V, cfg.num_points, 2)
        batch = {
            "images": torch.rand(1, F, V, 3, cfg.image_size, cfg.image_size),
            "proprio": torch.randn(1, F, cfg.proprio_dim),
            "tracks": torch.rand(1, F, V, cfg.num_points, cfg.track_horizon, 2),
            "text_emb": torch.randn(1, cfg.text_dim),
        }
        for precision in ("fp32", "bf16"):
            bf16 = precision == "bf16"

            def run_tt(tt=tt, bf16=bf16, images=images, text=text, grid=grid):
                with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                    tt.predict(images, text, grid)

            def run_policy(policy=policy, bf16=bf16, batch=batch):
                with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                    policy.predict_actions(batch)

            tt_ms, policy_ms = _median_ms(run_tt, repeats), _median_ms(run_policy, repeats)
            rows.append({"preset": name, "precision": precision, "track_transformer_ms": tt_ms, "policy_ms": policy_ms,
                         "env_ms": env_ms, "total_ms": tt_ms + policy_ms + env_ms,
                         "tt_params": tt.num_parameters(), "policy_params": policy.num_parameters(), "frames": F})  # fmt: skip
    env.close()
    return {"rows": rows, "threads": torch.get_num_threads(), "task": task}


def write_policy_report(result: dict, out: Path, command: str) -> str:
    lines = [
        "# Closed-loop control step latency",
        "",
        f"Command: `{command}`  ",
        f"Date: {date.today().isoformat()}  ",
        f"Load average (1 min) when the report was written: {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores "
        "(other jobs on the machine slow these numbers).  ",
        f"Machine: {platform.machine()}, {result['threads']} torch threads, torch {torch.__version__}",
        "",
        "One control step of an ATM policy = the track transformer on the newest frame of both views (one batch of 2, "
        "32 grid points each) + the policy on the frame history + one env step with two 128 px cameras "
        f"(Meta-World {result['task']}). Random weights (latency does not depend on training). Medians.",
        "",
        "| preset | precision | TT params | policy params | frames | track transformer (ms) | policy (ms) | env (ms) | total (ms) | steps/s |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in result["rows"]:
        lines.append(
            f"| {r['preset']} | {r['precision']} | {r['tt_params'] / 1e6:.2f} M | {r['policy_params'] / 1e6:.2f} M | {r['frames']} | "
            f"{r['track_transformer_ms']:.1f} | {r['policy_ms']:.1f} | {r['env_ms']:.1f} | {r['total_ms']:.1f} | {1e3 / r['total_ms']:.1f} |"
        )
    lines += ["", "A BC policy skips the track transformer column.", ""]
    text = "\n".join(lines)
    write_text_atomic(out, text)
    return text

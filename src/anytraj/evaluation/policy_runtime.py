"""A trained policy as an object that acts: `anytraj.load_policy(dir)`.

`Policy.select_action(obs)` keeps the frame history, runs the frozen track transformer on the
newest frame of every view (closed loop, as in the paper), reuses the predictions it already
made for earlier frames, and returns the action in the env's own range.
"""

from __future__ import annotations

from collections import deque
from pathlib import Path
from typing import Any

import numpy as np
import torch

from anytraj.data.policy_windows import Normalizer, predict_grid_tracks, proprio_of
from anytraj.text.encoder import TextEncoderConfig, embed_instructions


class Policy:
    """ATM or BC policy with everything it needs to run in an env."""

    def __init__(
        self, model: torch.nn.Module, meta: dict[str, Any], track_model: torch.nn.Module | None, path: Path
    ) -> None:
        self.model, self.meta, self.track_model, self.path = model, meta, track_model, path
        self.config = model.config
        self.method: str = meta.get("method", "atm")
        self.views: list[str] = meta["views"]
        norm = meta["normalization"]
        self.action_norm = Normalizer.from_dict(norm["actions"])
        self.proprio_norm = Normalizer.from_dict(norm["proprio"])
        self.text_cfg = TextEncoderConfig(**meta["text_encoder"])
        self.precision = "bf16"  # measured faster for inference on this CPU (docs/benchmarks/policy.md)
        self._history: deque = deque(maxlen=self.config.frame_history)
        self._text: np.ndarray | None = None
        self.last_tracks: np.ndarray | None = None  # (V, K, horizon, 2) predicted for the newest frame

    def reset(self, instruction: str) -> None:
        """Start an episode: clear the frame history; the instruction feeds the track transformer (ATM) or the policy (BC)."""
        self._history.clear()
        self._text = embed_instructions([instruction], self.text_cfg)[instruction]
        self.last_tracks = None

    def _frame_tracks(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        cfg = self.config
        if self.track_model is None:  # BC: the same network with tracks zeroed
            return np.zeros((len(self.views), cfg.num_points, cfg.track_horizon, 2), dtype=np.float32)
        frames = np.stack([obs[f"{v}_rgb"] for v in self.views])  # (V, H, W, 3): one batch of V
        # All views share the instruction; predict_grid_tracks runs them as one batch.
        return predict_grid_tracks(self.track_model, frames, self._text, cfg.num_points)  # (V, K, H, 2)

    @torch.no_grad()
    def select_action(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        if self._text is None:
            raise RuntimeError("call policy.reset(instruction) at the start of every episode")
        missing = [f"{v}_rgb" for v in self.views if f"{v}_rgb" not in obs]
        if missing:
            raise ValueError(f"observation lacks {missing}: the policy {self.path} was trained on views {self.views}")
        images = np.stack([obs[f"{v}_rgb"] for v in self.views]).astype(np.float32) / 255.0  # (V, H, W, 3)
        tracks = self._frame_tracks(obs)
        self.last_tracks = tracks
        self._history.append((images.transpose(0, 3, 1, 2), self.proprio_norm.normalize(proprio_of(obs)), tracks))
        batch = {
            "images": torch.from_numpy(np.stack([h[0] for h in self._history]))[None],  # (1, F, V, 3, H, W)
            "proprio": torch.from_numpy(np.stack([h[1] for h in self._history]))[None],  # (1, F, P)
            "tracks": torch.from_numpy(np.stack([h[2] for h in self._history]))[None],  # (1, F, V, K, H, 2)
            "text_emb": torch.from_numpy(self._text)[None],
        }
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=self.precision == "bf16"):
            actions = self.model.predict_actions(batch)  # (1, F, A)
        action = self.action_norm.unnormalize(actions[0, -1].float().numpy())
        return np.clip(action, -1.0, 1.0)


def load_policy(path: str | Path) -> Policy:
    """Rebuild a policy, its frozen track transformer, normalization and text encoder from a checkpoint folder."""
    from anytraj.training.checkpoint import load_checkpoint
    from anytraj.training.policy import MODEL_TYPE
    from anytraj.training.track_transformer import load_track_transformer

    path = Path(path)
    model, meta = load_checkpoint(path, expected_type=MODEL_TYPE)
    model.eval()
    track_model = None
    if meta.get("track_transformer"):
        track_dir = (path / meta["track_transformer"]).resolve()
        if not (track_dir / "model.safetensors").exists():
            raise FileNotFoundError(
                f"{path}: its track transformer {track_dir} is missing (the run folder should hold it)"
            )
        track_model, _ = load_track_transformer(track_dir)
    return Policy(model, meta, track_model, path)

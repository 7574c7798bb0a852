"""Training windows for visuomotor policies: frame histories of every view, proprio, actions.

One sample = one labeled episode and an end frame t: the `frame_history` frames t-F+1..t (the
start of an episode is padded by repeating frame 0, those steps masked out of the loss), every
view, proprio, actions and, for a policy that reads tracks, the tracks of each frame from a cache
that the policy computed beforehand (ATM: its frozen track transformer's predictions); RandomShift
moves a sample's images and its tracks by the same pixels.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from anytraj.data.augment import jitter_affine, planar_float, random_shift
from anytraj.data.format import Dataset
from anytraj.data.windows import H5WindowDataset

PROPRIO_KEYS = ("joint_states", "gripper_states")  # the official ATM policy's proprio: joints + gripper


@dataclass
class Normalizer:
    """Per-dimension (x - mean) / std, fitted on the training data and saved with the policy."""

    mean: np.ndarray
    std: np.ndarray

    @classmethod
    def fit(cls, values: np.ndarray) -> Normalizer:
        return cls(values.mean(axis=0).astype(np.float32), np.maximum(values.std(axis=0), 1e-3).astype(np.float32))

    def normalize(self, x: np.ndarray) -> np.ndarray:
        return ((x - self.mean) / self.std).astype(np.float32)

    def unnormalize(self, x: np.ndarray) -> np.ndarray:
        return (x * self.std + self.mean).astype(np.float32)

    def to_dict(self) -> dict[str, list[float]]:
        return {"mean": self.mean.tolist(), "std": self.std.tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> Normalizer:
        return cls(np.asarray(d["mean"], dtype=np.float32), np.asarray(d["std"], dtype=np.float32))


def proprio_of(obs: dict[str, np.ndarray], keys: tuple[str, ...] = PROPRIO_KEYS) -> np.ndarray:
    """(..., P) the policy's proprio vector from an observation dict (per frame or stacked)."""
    missing = [k for k in keys if k not in obs]
    if missing:
        raise ValueError(f"observation lacks proprio key(s) {missing}; the policy reads {list(keys)}")
    return np.concatenate([np.asarray(obs[k], dtype=np.float32) for k in keys], axis=-1)


@dataclass
class PolicyWindowConfig:
    frame_history: int = 10
    augment: bool = True
    shift_pad: int = 4
    color_jitter: bool = True
    seed: int = 0


class PolicyWindowDataset(H5WindowDataset):
    """Items: "images" (F, V, 3, H, W), "proprio" (F, P), "actions" (F, A), "action_mask" (F,),
    "text_emb" (D,), and "tracks" (F, V, K, horizon, 2) when a track cache is given."""

    def __init__(
        self,
        dataset: str | Path,
        demos: list[str],
        views: list[str],
        track_cache: dict[str, np.ndarray] | None,
        text_embeddings: dict[str, np.ndarray],
        action_norm: Normalizer,
        proprio_norm: Normalizer,
        cfg: PolicyWindowConfig,
        allow_action_free: bool = False,
        proprio_keys: tuple[str, ...] = PROPRIO_KEYS,
        actions_override: dict[str, np.ndarray] | None = None,
    ) -> None:
        """`track_cache`: demo -> (T, V, K, horizon, 2) tracks of every frame, or None for a policy that
        reads none. `allow_action_free`: also take episodes whose stored actions are for analysis only
        (offline scoring). `actions_override`: demo -> (T, A) actions in the env's range that replace the
        episode's own (e.g. an inverse dynamics model's pseudo-labels); an action-free episode given here
        trains on them, and its stored actions (if any) are never read."""
        super().__init__(dataset, cfg.seed)
        self.views, self.cfg = views, cfg
        self.tracks = track_cache
        override = actions_override or {}
        with Dataset(self.path) as ds:
            self.data = {}
            for demo in demos:
                if not allow_action_free and not ds.attrs(demo)["has_actions"] and demo not in override:
                    raise ValueError(f"{self.path} {demo}: action-free episode given to policy training")
                ep = ds.episode(demo, keys=list(proprio_keys))
                actions = override.get(demo, ep.actions)
                if actions is None or len(actions) != ds.length(demo):
                    found = "no actions" if actions is None else f"{len(actions)} actions"
                    raise ValueError(f"{self.path} {demo}: {found} for its {ds.length(demo)} frames")
                self.data[demo] = (
                    action_norm.normalize(np.asarray(actions, dtype=np.float32)),  # (T, A)
                    proprio_norm.normalize(proprio_of(ep.obs, proprio_keys)),  # (T, P)
                    np.asarray(text_embeddings[ep.instruction], dtype=np.float32),
                )
        self.samples = [(d, t) for d in demos for t in range(len(self.data[d][0]))]

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        demo, t = self.samples[index]
        rng = self.sample_rng(index)
        F = self.cfg.frame_history
        steps = np.arange(t - F + 1, t + 1)
        mask = steps >= 0
        steps = np.maximum(steps, 0)  # pad the episode start with frame 0
        actions, proprio, text = self.data[demo]
        tracks = None if self.tracks is None else self.tracks[demo][steps].copy()  # (F, V, K, H, 2)
        images = None
        for v, view in enumerate(self.views):
            frames = self.file[f"data/{demo}/obs/{view}_rgb"][steps[0] : steps[-1] + 1][
                steps - steps[0]
            ]  # (F, H, W, 3) uint8
            affine = None
            if self.cfg.augment:
                # One shift per view and sample: the whole history moves together, tracks with it.
                frames, dx, dy = random_shift(frames, self.cfg.shift_pad, rng)
                if tracks is not None:
                    tracks[:, v] += np.array([dx / frames.shape[2], dy / frames.shape[1]], dtype=np.float32)
                if self.cfg.color_jitter:
                    affine = jitter_affine(frames, rng, input_scale=1 / 255)
            view_images = planar_float(frames, affine)  # (F, 3, H, W)
            if images is None:
                images = np.empty((F, len(self.views), *view_images.shape[1:]), dtype=np.float32)
            images[:, v] = view_images
        item = {
            "images": torch.from_numpy(images),  # (F, V, 3, H, W)
            "proprio": torch.from_numpy(proprio[steps]),
            "actions": torch.from_numpy(actions[steps]),
            "action_mask": torch.from_numpy(mask),
            "text_emb": torch.from_numpy(text),
        }
        if tracks is not None:
            item["tracks"] = torch.from_numpy(tracks)
        return item

"""VPT (Baker et al. 2022; paper section 4.1): BC on the labeled episodes plus the action-free videos,
labeled by an inverse dynamics model.

The policy is BC: the same network, preset and training budget (`ATMPolicy` with `bc_mode`); only its
training set differs. Its upstream kind "inverse_dynamics" is the IDM checkpoint (trained on the
labeled episodes, idm.py); every action-free training episode joins the labeled ones with the IDM's
pseudo-labels as its actions. Held-out episodes are never labeled nor trained on. Action and proprio
normalization stay those of the labeled episodes (as BC's).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch

from anytraj.data.format import Dataset
from anytraj.data.policy_windows import PolicyWindowConfig, PolicyWindowDataset
from anytraj.data.splits import action_free_training_demos
from anytraj.policies.atm.policy import NUM_POINTS, ATMPolicy
from anytraj.policies.base import PolicyNeeds, TrainingData
from anytraj.policies.upstream import require_upstream
from anytraj.policies.vpt.configuration_vpt import VPTPolicyConfig
from anytraj.policies.vpt.idm import load_inverse_dynamics, pseudo_labels
from anytraj.text.encoder import embed_instructions

UPSTREAM_KIND = "inverse_dynamics"


class MixedWindowDataset(PolicyWindowDataset):
    """`PolicyWindowDataset` whose epoch is every labeled window once, then `round(pseudo_ratio * labeled)`
    pseudo-labeled windows (all of them at most): consecutive blocks of one seeded permutation, so that
    successive epochs cycle through every pseudo-labeled window. Index i < labeled is labeled window i."""

    def __init__(self, *args: Any, labeled: list[str], pseudo_ratio: float, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        is_labeled = set(labeled)
        self.labeled_index = [i for i, (d, _) in enumerate(self.samples) if d in is_labeled]
        self.pseudo_index = np.array([i for i, (d, _) in enumerate(self.samples) if d not in is_labeled])
        self.pseudo_per_epoch = min(len(self.pseudo_index), round(pseudo_ratio * len(self.labeled_index)))
        self.pseudo_order = np.random.default_rng([self.seed, 7]).permutation(len(self.pseudo_index))

    def __len__(self) -> int:
        return len(self.labeled_index) + self.pseudo_per_epoch

    def window(self, index: int) -> int:
        """The window (an index of `samples`) that position `index` of this epoch reads."""
        n = len(self.labeled_index)
        if index < n:
            return self.labeled_index[index]
        block = (self.epoch * self.pseudo_per_epoch + index - n) % len(self.pseudo_index)
        return int(self.pseudo_index[self.pseudo_order[block]])

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        if not 0 <= index < len(self):
            raise IndexError(f"window {index} of an epoch of {len(self)}")
        return super().__getitem__(self.window(index))


class VPTPolicy(ATMPolicy):
    """BC's network and runtime; trained on labeled + pseudo-labeled episodes (see the module docstring)."""

    config_class = VPTPolicyConfig

    @classmethod
    def needs(cls, config: VPTPolicyConfig) -> PolicyNeeds:
        return PolicyNeeds(upstream=(UPSTREAM_KIND,), frame_history=config.frame_history, text=True)

    @classmethod
    def build_training(
        cls, make_config: Callable[..., VPTPolicyConfig], data: TrainingData, upstream: dict[str, Path]
    ) -> tuple[VPTPolicy, torch.utils.data.Dataset, dict[str, Any]]:
        idm = require_upstream(upstream, UPSTREAM_KIND, "vpt")
        _, idm_meta = load_inverse_dynamics(idm)
        if idm_meta["dataset"]["views"] != data.views:
            raise ValueError(
                f"inverse dynamics model {idm} saw views {idm_meta['dataset']['views']}, the policy reads {data.views}"
            )
        with Dataset(data.dataset) as ds:
            free = action_free_training_demos(ds)
            instructions = sorted({str(ds.attrs(d)["instruction"]) for d in free} - set(data.embeddings))
        labels = pseudo_labels(idm, data.dataset, free, progress=data.progress)  # demo -> (T, A), env range
        embeddings = dict(data.embeddings)
        if instructions:  # tasks seen only in videos
            embeddings |= embed_instructions(instructions, data.text_cfg, cache_path=data.out_dir / "text_cache.json")
        config = make_config(num_points=NUM_POINTS, track_horizon=16)
        window_cfg = PolicyWindowConfig(frame_history=config.frame_history, seed=data.seed)
        windows = (
            data.dataset,
            data.demos + free,
            data.views,
            None,
            embeddings,
            data.action_norm,
            data.proprio_norm,
            window_cfg,
        )
        common = {"proprio_keys": data.proprio_keys, "actions_override": labels}
        if config.pseudo_ratio is None:
            train_set = PolicyWindowDataset(*windows, **common)
        else:
            train_set = MixedWindowDataset(*windows, **common, labeled=data.demos, pseudo_ratio=config.pseudo_ratio)
        torch.manual_seed(data.seed)  # same seed, same initial weights (the caller restores the RNG)
        policy = cls(config)
        extra = {
            "track_transformer": None,
            "window": asdict(window_cfg),
            "inverse_dynamics_source": str(idm),
            "pseudo_labeled": {
                "episodes": len(free),
                "frames": int(sum(len(a) for a in labels.values())),
                "mean_abs_action": float(np.mean([np.abs(a).mean() for a in labels.values()])) if labels else None,
                "windows_per_epoch": len(train_set),
            },
        }
        return policy, train_set, extra

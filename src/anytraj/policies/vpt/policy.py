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
from anytraj.policies.atm.configuration_atm import TrackPolicyConfig
from anytraj.policies.atm.policy import NUM_POINTS, ATMPolicy
from anytraj.policies.base import PolicyNeeds, TrainingData
from anytraj.policies.upstream import require_upstream
from anytraj.policies.vpt.idm import load_inverse_dynamics, pseudo_labels
from anytraj.text.encoder import embed_instructions

UPSTREAM_KIND = "inverse_dynamics"


class VPTPolicy(ATMPolicy):
    """BC's network and runtime; trained on labeled + pseudo-labeled episodes (see the module docstring)."""

    config_class = TrackPolicyConfig

    @classmethod
    def needs(cls, config: TrackPolicyConfig) -> PolicyNeeds:
        return PolicyNeeds(upstream=(UPSTREAM_KIND,), frame_history=config.frame_history, text=True)

    @classmethod
    def build_training(
        cls, make_config: Callable[..., TrackPolicyConfig], data: TrainingData, upstream: dict[str, Path]
    ) -> tuple[VPTPolicy, torch.utils.data.Dataset, dict[str, Any]]:
        idm = require_upstream(upstream, UPSTREAM_KIND, "vpt")
        _, idm_meta = load_inverse_dynamics(idm)
        if idm_meta["dataset"]["views"] != data.views:
            raise ValueError(f"inverse dynamics model {idm} saw views {idm_meta['dataset']['views']}, "
                             f"the policy reads {data.views}")  # fmt: skip
        with Dataset(data.dataset) as ds:
            free = action_free_training_demos(ds)
            instructions = sorted({str(ds.attrs(d)["instruction"]) for d in free} - set(data.embeddings))
        labels = pseudo_labels(idm, data.dataset, free, progress=data.progress)  # demo -> (T, A), env range
        embeddings = dict(data.embeddings)
        if instructions:  # tasks seen only in videos
            embeddings |= embed_instructions(instructions, data.text_cfg, cache_path=data.out_dir / "text_cache.json")
        config = make_config(num_points=NUM_POINTS, track_horizon=16)
        window_cfg = PolicyWindowConfig(frame_history=config.frame_history, seed=data.seed)
        train_set = PolicyWindowDataset(data.dataset, data.demos + free, data.views, None, embeddings,
                                        data.action_norm, data.proprio_norm, window_cfg,
                                        proprio_keys=data.proprio_keys, actions_override=labels)  # fmt: skip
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
            },
        }
        return policy, train_set, extra

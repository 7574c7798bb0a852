"""The paper's ablations of ATM (section 4.3; the videos one from section 4.2), as variants of ATM and BC."""

from __future__ import annotations

from typing import Any

from anytraj.policies.ablations import Variant


def labeled(cfg: Any) -> list[Variant]:
    """ATM and BC with fewer (or more) labeled demonstrations per task: `cfg.ablation_labeled`."""
    variants = []
    for n in cfg.ablation_labeled:
        variants.append(Variant(f"atm_labeled{n}", "atm", f"ATM with {n} labeled demos per task", labeled_per_task=n))
        variants.append(Variant(f"bc_labeled{n}", "bc", f"BC with {n} labeled demos per task", labeled_per_task=n))
    return variants


def track_length(cfg: Any) -> list[Variant]:
    """ATM given only the first steps of its 16-step tracks: `cfg.ablation_track_lengths`."""
    return [
        Variant(f"atm_track{n}", "atm", f"ATM given the first {n} of 16 track steps", overrides=(("track_length", n),))
        for n in cfg.ablation_track_lengths
    ]


def masking(cfg: Any) -> list[Variant]:
    return [
        Variant(
            "atm_nomask",
            "atm",
            "ATM whose track transformer was trained without image masking",
            upstream=(("track_transformer", "track_transformer_nomask"),),
        )
    ]


def fusion(cfg: Any) -> list[Variant]:
    return [
        Variant(
            "atm_early", "atm", "ATM, tracks only as spatial tokens (early fusion)", overrides=(("late_fusion", False),)
        ),
        Variant(
            "atm_late", "atm", "ATM, tracks only at the action head (late fusion)", overrides=(("early_fusion", False),)
        ),
    ]


def videos(cfg: Any) -> list[Variant]:
    """Which videos the track transformer learns from (paper section 4.2)."""
    return [
        Variant(
            "atm_own_videos",
            "atm",
            "ATM whose track transformer saw only the evaluated tasks' videos",
            upstream=(("track_transformer", "track_transformer_own_videos"),),
        ),
        Variant(
            "atm_other_videos",
            "atm",
            "ATM whose track transformer saw only the other tasks' videos (e.g. another arm's)",
            upstream=(("track_transformer", "track_transformer_other_videos"),),
        ),
    ]


# group -> its variants, in the order results.json lists them
ABLATION_GROUPS = {"labeled": labeled, "track_length": track_length, "masking": masking, "fusion": fusion,
                   "videos": videos}  # fmt: skip

"""Policies by name: register, make, train, load.

    register_policy("atm", ATMPolicy, presets=PRESETS)                 # in policies/atm/__init__.py
    register_policy("bc", ATMPolicy, presets=PRESETS, fixed={"bc_mode": True})
    policy = make_policy("bc", preset="small", frame_history=3)        # untrained
    result = train_policy("atm", "data/mw10.h5", policy_train_config("runs/atm"),
                          upstream={"track_transformer": "runs/tt/best"})
    policy = load_policy("runs/atm/last")                              # dispatches on config.json

A name is a policy class plus fixed config fields (BC is ATM's network with `bc_mode=True`, as
the paper defines it). Each class is also registered with the checkpoint registry under its
`model_type`, so a checkpoint folder rebuilds the right class from `config.json` alone.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from anytraj.data.format import Dataset, libero_import_hint
from anytraj.data.policy_windows import Normalizer, proprio_of
from anytraj.data.splits import split_demos
from anytraj.policies.base import Policy, PolicyNeeds, TrainingData
from anytraj.policies.health import HealthRule
from anytraj.text.encoder import TextEncoderConfig, embed_instructions
from anytraj.training.checkpoint import (
    CheckpointError,
    load_checkpoint,
    read_config,
    register_model,
    removed_on_failure,
)
from anytraj.training.config import TrainConfig
from anytraj.training.loop import TrainResult, train
from anytraj.training.rng import preserved_global_state

# Policy training defaults (paper appendix: AdamW, lr 5e-4, wd 1e-4, clip 100, no warm-up; the
# last checkpoint is kept; batch and epochs at CPU scale): `anytraj train-policy` and the benchmark
# (which sets its own length and batch) both start from these.
POLICY_TRAIN_DEFAULTS: dict[str, Any] = {
    "lr": 5e-4,
    "batch_size": 64,
    "epochs": 20,
    "warmup_epochs": 0.0,
    "grad_clip": 100.0,
    "weight_decay": 1e-4,
}


# What a method's own training recipe may set: the optimizer and its schedule, not the budget.
RECIPE_FIELDS = ("lr", "weight_decay", "betas", "warmup_epochs", "warmup_steps", "min_lr_ratio", "grad_clip")


@dataclass(frozen=True)
class PolicySpec:
    name: str
    policy_cls: type[Policy]
    model_type: str  # the checkpoint registry's name for the class
    presets: dict[str, dict[str, Any]] = field(default_factory=dict)  # preset -> config fields
    fixed: dict[str, Any] = field(default_factory=dict)  # config fields this name always sets
    description: str = ""
    # A baseline's health checks on held-out data (policies/health.py), run when results are assembled.
    health: HealthRule | None = None
    # The method's own optimizer recipe from its paper (RECIPE_FIELDS of TrainConfig) over POLICY_TRAIN_DEFAULTS;
    # the budget (epochs, batch) stays the caller's, one rule for every method.
    training: dict[str, Any] = field(default_factory=dict)
    # What `train-policy` trains without --policy (one registered policy says so: the paper's method).
    default: bool = False
    # A `train-policy` flag that means `--policy <name>` (e.g. "bc" for --bc), or None.
    shorthand: str | None = None


_POLICIES: dict[str, PolicySpec] = {}


def register_policy(
    name: str,
    policy_cls: type[Policy],
    *,
    model_type: str | None = None,
    presets: dict[str, dict[str, Any]] | None = None,
    fixed: dict[str, Any] | None = None,
    description: str = "",
    health: HealthRule | None = None,
    training: dict[str, Any] | None = None,
    default: bool = False,
    shorthand: str | None = None,
) -> PolicySpec:
    """Make `name` known to `make_policy`, `train_policy`, the benchmark and `load_policy`.

    `policy_cls.config_class` must be a dataclass with `from_dict`/`to_dict`. Registering the
    same spec again is a no-op; another spec under a taken name is an error. `health`: the checks that the
    method does what it is for on held-out data (see policies/health.py); None for a method without any.
    `training`: the method's optimizer recipe (fields of RECIPE_FIELDS), e.g. Diffusion Policy's lr and warm-up.
    `default`: what `train-policy` trains without --policy (at most one policy); `shorthand`: a `train-policy` flag
    meaning `--policy <name>` (BC's "bc": --bc)."""
    if not (isinstance(policy_cls, type) and issubclass(policy_cls, Policy)):
        raise TypeError(f"{policy_cls!r} is not a subclass of anytraj.policies.Policy")
    if not hasattr(policy_cls, "config_class"):
        raise TypeError(f"{policy_cls.__name__} has no config_class")
    unknown = sorted(set(training or {}) - set(RECIPE_FIELDS))
    if unknown:
        raise ValueError(f"policy {name!r}: training recipe fields {unknown} are not among {list(RECIPE_FIELDS)}")
    spec = PolicySpec(
        name,
        policy_cls,
        model_type or name,
        dict(presets or {}),
        dict(fixed or {}),
        description,
        health,
        dict(training or {}),
        default,
        shorthand,
    )
    known = _POLICIES.get(name)
    if known is not None and known != spec:
        raise ValueError(f"policy {name!r} is already registered to {known.policy_cls.__name__}")
    others = [other for other in _POLICIES.values() if other.name != name]
    if default and any(other.default for other in others):
        raise ValueError(f"policy {name!r}: {default_policy()!r} is already the default policy")
    if shorthand is not None and any(other.shorthand == shorthand for other in others):
        raise ValueError(f"policy {name!r}: the shorthand {shorthand!r} is already taken")
    register_model(spec.model_type, policy_cls.config_class, policy_cls)
    _POLICIES[name] = spec
    return spec


def unregister_policy(name: str) -> None:
    """Forget a policy name (for tests that register a toy policy); its model type stays loadable."""
    _POLICIES.pop(name, None)


def default_policy() -> str:
    """The policy `train-policy` trains without --policy: the one registered with default=True."""
    defaults = [spec.name for spec in _POLICIES.values() if spec.default]
    if not defaults:
        raise ValueError(f"no registered policy is the default; registered: {available_policies()}")
    return defaults[0]


def policy_shorthands() -> dict[str, str]:
    """{flag name: policy name} of the registered `train-policy` shorthands (e.g. {"bc": "bc"} for --bc)."""
    return {spec.shorthand: spec.name for spec in _POLICIES.values() if spec.shorthand is not None}


def available_policies() -> list[str]:
    return sorted(_POLICIES)


def policy_spec(name: str) -> PolicySpec:
    if name not in _POLICIES:
        raise ValueError(f"unknown policy {name!r}; registered: {available_policies()}")
    return _POLICIES[name]


def _config_fields(spec: PolicySpec, preset: str | None, overrides: dict[str, Any]) -> dict[str, Any]:
    """preset fields, then the name's fixed fields, then the caller's overrides (which may not undo the fixed ones)."""
    if preset is not None and spec.presets and preset not in spec.presets:
        raise ValueError(f"policy {spec.name!r} has no preset {preset!r}; presets: {sorted(spec.presets)}")
    clash = {k: v for k, v in overrides.items() if k in spec.fixed and spec.fixed[k] != v}
    if clash:
        raise ValueError(f"policy {spec.name!r} fixes {spec.fixed}; the override {clash} contradicts it")
    base = spec.presets.get(preset, {}) if preset is not None else {}
    return {**base, **spec.fixed, **overrides}


def policy_config(name: str, preset: str | None = None, **overrides: Any) -> Any:
    """The config of a policy name at a preset, before the dataset's shapes are known (for fingerprints)."""
    spec = policy_spec(name)
    return spec.policy_cls.config_class.from_dict(_config_fields(spec, preset, overrides))


def policy_needs(name: str, preset: str | None = None, **overrides: Any) -> PolicyNeeds:
    """What a policy name needs for training (upstream stages, frame history, inputs)."""
    return policy_spec(name).policy_cls.needs(policy_config(name, preset, **overrides))


def make_policy(name: str, preset: str | None = None, **overrides: Any) -> Policy:
    """An untrained policy (initialized from torch's global RNG, as any nn.Module)."""
    return policy_spec(name).policy_cls(policy_config(name, preset, **overrides))


def policy_train_config(out_dir: str | Path, policy: str | None = None, **values: Any) -> TrainConfig:
    """TrainConfig with the policy defaults, then `policy`'s own recipe (when named), then `values` (None = keep
    what is below)."""
    recipe = policy_spec(policy).training if policy is not None else {}
    given = {k: v for k, v in values.items() if v is not None}
    return TrainConfig(out_dir=str(out_dir), **{**POLICY_TRAIN_DEFAULTS, **recipe, **given})


def labeled_demos(ds: Dataset, labeled_per_task: int | None) -> list[str]:
    """The first `labeled_per_task` action-labeled episodes of every task, in dataset order."""
    if ds.libero_as_published:  # every demo would count as labeled, on upside-down frames
        raise ValueError(libero_import_hint(ds.path))
    if "labeled" in ds.splits():
        labeled = split_demos(ds, "labeled")  # refuses an empty split
    else:
        labeled = [d for d in ds.demo_names if ds.attrs(d)["has_actions"]]
        if not labeled:
            raise ValueError(f"{ds.path}: no action-labeled episode (has_actions) to train a policy on")
    per_task: dict[str, list[str]] = {}
    for demo in labeled:
        per_task.setdefault(str(ds.attrs(demo)["task"]), []).append(demo)
    if labeled_per_task is not None:
        short = {t: len(d) for t, d in per_task.items() if len(d) < labeled_per_task}
        if short:
            raise ValueError(f"{ds.path}: fewer than {labeled_per_task} labeled episodes for {short}")
    return [d for demos in per_task.values() for d in demos[:labeled_per_task]]


def training_data(
    dataset: str | Path,
    needs: PolicyNeeds,
    out_dir: Path,
    labeled_per_task: int | None = 10,
    text_cfg: TextEncoderConfig | None = None,
    progress: bool = True,
    seed: int = 0,
) -> TrainingData:
    """The labeled episodes of `dataset`, normalization fitted on them, and their instruction embeddings."""
    dataset = Path(dataset)
    text_cfg = text_cfg or TextEncoderConfig()
    with Dataset(dataset) as ds:
        demos = labeled_demos(ds, labeled_per_task)
        views = list(needs.views) if needs.views else ds.views()
        episodes = [ds.episode(d, keys=list(needs.proprio_keys)) for d in demos]  # actions + proprio, no images
        actions = np.concatenate([ep.actions for ep in episodes])
        proprio = np.concatenate([proprio_of(ep.obs, needs.proprio_keys) for ep in episodes])
        image_size = ds.image_size(views, demos)  # square frames of one size, or refused naming the episode
        instructions = sorted({ep.instruction for ep in episodes})
        tasks = sorted({ep.task for ep in episodes})
        env_args = json.loads(json.dumps(ds.env_args))
    out_dir.mkdir(parents=True, exist_ok=True)
    embeddings = embed_instructions(instructions, text_cfg, cache_path=out_dir / "text_cache.json")
    return TrainingData(
        dataset=dataset,
        demos=demos,
        views=views,
        tasks=tasks,
        image_size=image_size,
        action_dim=actions.shape[1],
        proprio_keys=tuple(needs.proprio_keys),
        proprio_dim=proprio.shape[1],
        action_norm=Normalizer.fit(actions),
        proprio_norm=Normalizer.fit(proprio),
        text_cfg=text_cfg,
        embeddings=embeddings,
        env_args=env_args,
        labeled_per_task=labeled_per_task,
        out_dir=out_dir,
        progress=progress,
        seed=seed,
    )


def train_policy(
    name: str,
    dataset: str | Path,
    train_cfg: TrainConfig,
    upstream: dict[str, str | Path] | None = None,
    preset: str | None = "small",
    labeled_per_task: int | None = 10,
    overrides: dict[str, Any] | None = None,
    text_cfg: TextEncoderConfig | None = None,
    resume: bool = False,
    on_step: Any = None,
    valid_split: str | None = None,
) -> TrainResult:
    """Train policy `name` on the labeled episodes of `dataset`; checkpoints land in `train_cfg.out_dir`.

    `upstream` maps the stages the policy needs (see `policy_needs`) to their checkpoints, e.g.
    {"track_transformer": "runs/tt/best"}. With `valid_split`, every due epoch is validated by the policy's
    held-out action error on that split's episodes (their stored actions; none may be a training episode),
    computed from the saved checkpoint by the code that evaluates it, and best/ is the epoch with the
    lowest; early stopping (train_cfg.early_stop_patience) goes by it too. The global RNGs and thread
    count are as before afterwards."""
    out = Path(train_cfg.out_dir)
    with removed_on_failure(out), preserved_global_state():  # a failed run leaves no half-made run folder
        policy, train_set, meta, validate = prepare_policy_training(
            name, dataset, train_cfg, upstream, preset, labeled_per_task, overrides, text_cfg, valid_split
        )
        return train(
            policy, train_set, None, train_cfg, checkpoint_extra=meta, resume=resume, on_step=on_step, validate=validate
        )


def prepare_policy_training(
    name: str,
    dataset: str | Path,
    train_cfg: TrainConfig,
    upstream: dict[str, str | Path] | None = None,
    preset: str | None = "small",
    labeled_per_task: int | None = 10,
    overrides: dict[str, Any] | None = None,
    text_cfg: TextEncoderConfig | None = None,
    valid_split: str | None = None,
) -> tuple[Policy, torch.utils.data.Dataset, dict[str, Any], Callable[[Path], dict[str, float]] | None]:
    """(the untrained policy, its training set, its config.json entries, its held-out validation) of
    `train_policy`, which trains them (and `anytraj bench training`, which times them). Writes the text
    cache into `train_cfg.out_dir`."""
    spec = policy_spec(name)
    fields = _config_fields(spec, preset, dict(overrides or {}))
    needs = spec.policy_cls.needs(spec.policy_cls.config_class.from_dict(fields))
    upstream = {k: Path(v) for k, v in (upstream or {}).items()}
    out = Path(train_cfg.out_dir)
    data = training_data(dataset, needs, out, labeled_per_task, text_cfg, train_cfg.progress, train_cfg.seed)
    validate = None if valid_split is None else held_out_validation(data, valid_split)
    shapes = spec.policy_cls.shape_overrides(data)

    def make_config(**derived: Any) -> Any:
        # dataset shapes, then what the policy derives (e.g. from its upstream), then the caller's fields
        try:
            return spec.policy_cls.config_class.from_dict({**shapes, **derived, **fields})
        except (TypeError, ValueError) as e:  # the fields alone were checked: the dataset's shapes do not fit
            key = f"obs/{data.views[0]}_rgb"
            raise ValueError(f"{data.dataset} {key} ({data.image_size} px frames): policy {name!r}: {e}") from e

    policy, train_set, extra = spec.policy_cls.build_training(make_config, data, upstream)
    meta = {
        "policy": name,
        "preset": preset,
        "normalization": {
            "actions": data.action_norm.to_dict(),
            "proprio": data.proprio_norm.to_dict(),
            "proprio_keys": list(data.proprio_keys),
        },
        "views": data.views,
        "env": data.env_args,
        "dataset": {
            "path": str(data.dataset),
            "tasks": data.tasks,
            "labeled_per_task": labeled_per_task,
            "episodes": len(data.demos),
        },
        "text_encoder": asdict(data.text_cfg),
        **extra,
    }
    if valid_split is not None:
        meta["validation"] = {"split": valid_split, "metric": "held-out action MSE (normalized units)"}
    return policy, train_set, meta, validate


def held_out_validation(data: TrainingData, split: str) -> Callable[[Path], dict[str, float]]:
    """The validation of a policy checkpoint on `split` of its dataset: {"loss": the action MSE over every
    frame of the split's episodes}, from `load_policy` + `offline_errors`, as the offline evaluation
    computes it. Refused here, before training, when the split is empty, has no stored actions or shares an
    episode with the training set."""
    with Dataset(data.dataset) as ds:
        demos = split_demos(ds, split)
        no_actions = [d for d in demos if (actions := ds.episode(d, keys=[]).actions) is None or len(actions) == 0]
    if no_actions:
        raise ValueError(
            f"{data.dataset}: mask/{split} episode data/{no_actions[0]} has no stored actions to validate a policy on"
        )
    shared = sorted(set(demos) & set(data.demos))
    if shared:
        raise ValueError(
            f"{data.dataset}: mask/{split} holds training episode data/{shared[0]}: a held-out split must not"
        )

    def validate(checkpoint: Path) -> dict[str, float]:
        errors, _ = load_policy(checkpoint).offline_errors(data.dataset, demos)
        return {"loss": float(errors["mse"].mean())}

    return validate


def load_policy(path: str | Path) -> Policy:
    """Rebuild a trained policy from its checkpoint folder: weights, normalization, text encoder and
    whatever its class attaches (ATM: its frozen track transformer). Eval mode."""
    import anytraj.policies  # noqa: F401 - the project's policies register on import

    path = Path(path)
    meta = read_config(path)
    name = meta.get("policy")
    if name not in _POLICIES:
        by_type = [s.name for s in _POLICIES.values() if s.model_type == meta.get("model_type")]
        if not by_type:
            raise CheckpointError(
                f"{path}: policy {name!r} (model_type {meta.get('model_type')!r}) is not registered; "
                f"registered: {available_policies()}"
            )
        name = by_type[0]
    spec = _POLICIES[name]
    policy, meta = load_checkpoint(path, expected_type=spec.model_type)
    meta["policy"] = name  # what it was registered as (found by model_type when config.json does not say)
    policy.eval()
    policy.setup_runtime(meta, path)
    return policy

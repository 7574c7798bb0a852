"""The one interface every policy of anytraj implements (ATM, BC and every baseline).

A policy is an `nn.Module` (the LeRobot pattern): the training loop calls `forward(batch) ->
(loss, metrics)`, an env loop calls `reset(instruction)` once per episode and `select_action(obs)`
once per step. What a policy needs is declared, not guessed: `needs(config)` names the upstream
stages it is built on (e.g. ATM: a trained track transformer) and the observations it reads, and
`build_training` turns the shared `TrainingData` (labeled episodes, normalization, instruction
embeddings) into the policy and its training set. Everything else a rollout or a report may show
(e.g. ATM's predicted tracks) comes from `extras()`, which a caller uses only when present.

Normalization lives outside the network and is saved in the checkpoint's config.json: actions and
proprio are normalized with statistics fitted on the training episodes, and `select_action`
returns actions in the env's own range.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch
from torch import nn

from anytraj.data.policy_windows import PROPRIO_KEYS, Normalizer, proprio_of
from anytraj.text.encoder import TextEncoder, TextEncoderConfig
from anytraj.training.openvino_runtime import inference_runtime
from anytraj.training.precision import forced_inference_precision, measured_precision, model_key

# nn.Module's own attributes: everything else a policy keeps in its __dict__ is episode state.
_MODULE_ATTRIBUTES = frozenset(vars(nn.Module()))


@dataclass(frozen=True)
class PolicyNeeds:
    """What a policy needs for training, declared by the policy for a given config."""

    # Upstream stages it is built on, by kind (e.g. ("track_transformer",)); the benchmark trains
    # them first and passes their checkpoints to `build_training` under the same names.
    upstream: tuple[str, ...] = ()
    # Frames of history one decision sees (1 = the newest frame only).
    frame_history: int = 1
    # Camera views it reads ("all" of the dataset's views when None).
    views: tuple[str, ...] | None = None
    # Low-dimensional observation keys it reads, concatenated into the proprio vector.
    proprio_keys: tuple[str, ...] = PROPRIO_KEYS
    # The instruction embedding as an input.
    text: bool = False


@dataclass
class TrainingData:
    """What every policy's training starts from, prepared once by `policies.factory.train_policy`."""

    dataset: Path
    demos: list[str]  # the action-labeled episodes used for training
    views: list[str]
    tasks: list[str]
    image_size: int
    action_dim: int
    proprio_keys: tuple[str, ...]
    proprio_dim: int
    action_norm: Normalizer
    proprio_norm: Normalizer
    text_cfg: TextEncoderConfig
    embeddings: dict[str, np.ndarray]  # instruction -> (D,) float32
    env_args: dict[str, Any]
    labeled_per_task: int | None
    out_dir: Path
    progress: bool = True
    seed: int = 0
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def text_dim(self) -> int:
        return len(next(iter(self.embeddings.values())))


class Policy(nn.Module):
    """Base class: subclasses define the network, `forward`, `select_action` and the class hooks."""

    # The registered config dataclass (set by `register_policy`).
    config_class: ClassVar[type]

    def __init__(self) -> None:
        super().__init__()
        # Runtime state set by `setup_runtime` (a plain dict: nothing in it is a parameter or buffer).
        self.runtime: dict[str, Any] = {}
        self._precision_set: str | None = None  # by hand (`policy.precision = ...`)
        self._precision_measured: str | None = None  # by `ensure_precision` on the first step
        self._precision_trial: str | None = None  # the one `ensure_precision` is timing

    # -- declared needs and training ---------------------------------------------------------
    @classmethod
    def needs(cls, config: Any) -> PolicyNeeds:
        """What this policy with this config needs (default: the newest frame, proprio, no upstream)."""
        return PolicyNeeds()

    @classmethod
    def build_training(
        cls, make_config: Callable[..., Any], data: TrainingData, upstream: dict[str, Path]
    ) -> tuple[Policy, torch.utils.data.Dataset, dict[str, Any]]:
        """(the untrained policy, its training set, extra config.json entries), as `train_policy` calls it.

        `make_config(**derived)` builds the policy's config: the dataset's shapes (`shape_overrides`), then
        the fields the policy derives itself (e.g. from an upstream checkpoint), then the user's preset and
        overrides, which win. `upstream` holds the checkpoints of the kinds `needs()` named. The policy is
        built under the caller's seed."""
        raise NotImplementedError(f"{cls.__name__} does not implement build_training")

    @classmethod
    def shape_overrides(cls, data: TrainingData) -> dict[str, Any]:
        """Config fields taken from the dataset (image size, widths): filled in before user overrides
        that are valid for this config class. The default fills the common ones when the config has them."""
        values = {
            "image_size": data.image_size,
            "num_views": len(data.views),
            "proprio_dim": data.proprio_dim,
            "action_dim": data.action_dim,
            "text_dim": data.text_dim,
        }
        fields = getattr(cls.config_class, "__dataclass_fields__", {})
        return {k: v for k, v in values.items() if k in fields}

    # -- runtime -----------------------------------------------------------------------------
    def setup_runtime(self, meta: dict[str, Any], path: Path) -> None:
        """Attach what acting needs besides the weights (normalization, text encoder), from config.json.

        Every field read here is checked first: a missing or malformed one raises CheckpointError
        naming the config.json and the field."""
        from anytraj.training.checkpoint import CONFIG_FILE, CheckpointError, config_entry

        where = Path(path) / CONFIG_FILE

        def normalizer(entry: str) -> Normalizer:  # equal-length lists: finite `mean`, positive `std`
            arrays = {}
            for key in ("mean", "std"):
                values = config_entry(meta, where, f"{entry}.{key}", list)
                numbers = all(isinstance(x, int | float) and not isinstance(x, bool) for x in values)
                if not values or not numbers or not np.isfinite(values).all():
                    raise CheckpointError(f"{where}: field '{entry}.{key}' must be a non-empty list of finite numbers")
                arrays[key] = np.asarray(values, dtype=np.float32)
            if arrays["mean"].shape != arrays["std"].shape:
                raise CheckpointError(
                    f"{where}: field {entry!r} has {arrays['mean'].size} means, {arrays['std'].size} stds"
                )
            if (arrays["std"] <= 0).any():
                raise CheckpointError(f"{where}: field '{entry}.std' must be positive, got {arrays['std'].tolist()}")
            return Normalizer(arrays["mean"], arrays["std"])

        views = config_entry(meta, where, "views", list)
        if not views or not all(isinstance(v, str) and v for v in views):
            raise CheckpointError(f"{where}: field 'views' must be a non-empty list of view names, got {views!r}")
        action_norm = normalizer("normalization.actions")
        proprio_norm = normalizer("normalization.proprio")
        proprio_keys = config_entry(meta, where, "normalization", dict).get("proprio_keys", list(PROPRIO_KEYS))
        if not isinstance(proprio_keys, list) or not all(isinstance(k, str) and k for k in proprio_keys):
            raise CheckpointError(
                f"{where}: field 'normalization.proprio_keys' must be a list of observation keys, got {proprio_keys!r}"
            )
        config_entry(meta, where, "env", dict)  # the env to act in (evaluation builds it from here)
        text = config_entry(meta, where, "text_encoder", dict)
        try:
            text_cfg = TextEncoderConfig(**text)
        except (TypeError, ValueError) as e:
            raise CheckpointError(f"{where}: field 'text_encoder' does not fit TextEncoderConfig: {e}") from e
        # The network's own widths (when its config has them) must match what config.json says.
        config = getattr(self, "config", None)
        widths = [
            ("normalization.actions", action_norm.mean.size, "action_dim"),
            ("normalization.proprio", proprio_norm.mean.size, "proprio_dim"),
            ("views", len(views), "num_views"),
        ]
        for entry, size, dim in widths:
            expected = getattr(config, dim, None)
            if isinstance(expected, int) and size != expected:
                raise CheckpointError(f"{where}: field {entry!r} has {size} entries, the model's {dim} is {expected}")
        self.runtime.update(
            meta=meta,
            path=path,
            views=list(views),
            action_norm=action_norm,
            proprio_norm=proprio_norm,
            proprio_keys=tuple(proprio_keys),
            text_cfg=text_cfg,
            text_encoder=None,  # loaded on first use, by `embed`
        )

    @property
    def meta(self) -> dict[str, Any]:
        return self.runtime["meta"]

    @property
    def path(self) -> Path:
        return self.runtime["path"]

    @property
    def views(self) -> list[str]:
        return self.runtime["views"]

    @property
    def policy_type(self) -> str:
        """The registered name this policy was trained as (e.g. "atm", "bc")."""
        return str(self.meta["policy"])

    @property
    def action_norm(self) -> Normalizer:
        return self.runtime["action_norm"]

    @property
    def proprio_norm(self) -> Normalizer:
        return self.runtime["proprio_norm"]

    @property
    def text_cfg(self) -> TextEncoderConfig:
        return self.runtime["text_cfg"]

    def embed(self, instruction: str) -> np.ndarray:
        """(D,) float32 embedding of an instruction with the text encoder the policy was trained with."""
        encoder = self.runtime.get("text_encoder")
        if encoder is None:  # loaded once per policy, not per episode (each load costs ~0.1 s)
            encoder = self.runtime["text_encoder"] = TextEncoder(self.text_cfg)
        return encoder.embed([instruction])[0]

    def proprio(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """(P,) normalized proprio vector of one observation."""
        return self.proprio_norm.normalize(proprio_of(obs, self.runtime["proprio_keys"]))

    def check_views(self, obs: dict[str, np.ndarray]) -> None:
        missing = [f"{v}_rgb" for v in self.views if f"{v}_rgb" not in obs]
        if missing:
            raise ValueError(f"observation lacks {missing}: the policy {self.path} was trained on views {self.views}")

    def reset(self, instruction: str) -> None:
        """Start an episode (clear any history); `instruction` is what the robot is told."""
        raise NotImplementedError

    # -- inference precision -----------------------------------------------------------------
    @property
    def precision(self) -> str:
        """ "fp32" or "bf16", what this policy acts in: set by hand, else `ANYTRAJ_INFERENCE_PRECISION`, else
        the one `ensure_precision` measured faster on this CPU (fp32 before it has)."""
        trial, measured = self._precision_trial, self._precision_measured
        return trial or self._precision_set or forced_inference_precision() or measured or "fp32"

    @property
    def precision_by_hand(self) -> str | None:
        """The precision set by hand (`policy.precision = ...`), else None. A policy with a second model (ATM's
        track transformer) lets that model follow it, and otherwise measures that model's own."""
        return self._precision_set

    @precision.setter
    def precision(self, value: str | None) -> None:
        if value not in (None, "fp32", "bf16"):
            raise ValueError(f"precision must be 'fp32', 'bf16' or None (measured), got {value!r}")
        self._precision_set = value

    def ensure_precision(self, obs: dict[str, np.ndarray]) -> None:
        """Called by `select_action` before it acts: unless the precision is set or forced, time this step
        in fp32 and in bf16 (from the same episode state, which is put back, as are the RNGs) and keep
        the faster, bf16 only when clearly so; once per CPU kind and model (`measured_precision`)."""
        if self._precision_trial or self._precision_set or self._precision_measured or forced_inference_precision():
            return
        state = {k: v for k, v in vars(self).items() if k not in _MODULE_ATTRIBUTES and k != "runtime"}
        saved = copy.deepcopy(state)

        def step(precision: str) -> None:  # each timed step on its own copy of the episode state
            vars(self).update(copy.deepcopy(saved), _precision_trial=precision)
            self.select_action(obs)

        modules = {
            k: getattr(v, "config", type(v).__name__) for k, v in self.runtime.items() if isinstance(v, nn.Module)
        }
        shapes = {k: np.shape(v) for k, v in sorted(obs.items())}
        runtime = inference_runtime()  # OpenVINO's choice is its own (the torch runtime's keys as they were)
        key = model_key(self.config, modules, shapes, *(() if runtime == "torch" else (runtime,)))
        try:
            choice = measured_precision(type(self).__name__, key, step)
        finally:
            vars(self).update(state)  # the untouched originals
        self._precision_measured = choice

    def select_action(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """One observation (the env's flat dict) -> one action (A,) float32 in the env's range."""
        raise NotImplementedError

    def action_chunk(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """(H, A) float32: the action for `obs` followed by those the policy has already planned after
        it, for a caller that executes them open loop without sending the observations in between
        (openpi's clients). The plan is then used up: the next call plans again. H = 1 (the default)
        for a policy that decides every step."""
        return np.asarray(self.select_action(obs), dtype=np.float32)[None]

    def extras(self) -> dict[str, np.ndarray]:
        """Optional things to display after `select_action`; empty by default. The documented key: "tracks"
        (V, K, H, 2) in [0, 1], the predicted tracks of the newest frame (drawn on rollout videos, sent by the
        policy server)."""
        return {}

    def video_frame(self, image: np.ndarray) -> np.ndarray:
        """The rollout video frame after `select_action`: the first view (S, S, 3) upscaled 4x with `extras()`'s
        "tracks" drawn on it. A policy with more to show (UniPi: its sub-goal and plan) overrides this."""
        from anytraj.viz.tracks import rollout_frame

        return rollout_frame(image, self.extras().get("tracks"))

    # -- offline diagnostics -----------------------------------------------------------------
    def offline_errors(
        self, dataset: Path, demos: list[str], progress: bool = False
    ) -> tuple[dict[str, np.ndarray], list[str]]:
        """Per-frame squared error (normalized action units) of the action chosen at every frame of
        `demos` against the stored one: ({variant: (N,)}, task of each frame). The default replays
        each episode's observations through `reset` + `select_action`; a policy may batch it."""
        from tqdm.auto import tqdm

        from anytraj.data.format import Dataset

        errors, tasks = [], []
        with Dataset(dataset) as ds:
            for demo in tqdm(demos, desc="offline", unit="ep", disable=not progress):
                ep = ds.episode(demo)
                self.reset(ep.instruction)
                target = self.action_norm.normalize(ep.actions)  # (T, A)
                for t in range(ep.length):
                    obs = {key: value[t] for key, value in ep.obs.items()}
                    action = self.action_norm.normalize(self.select_action(obs))
                    errors.append(float(np.mean((action - target[t]) ** 2)))
                    tasks.append(ep.task)
        return {"mse": np.asarray(errors)}, tasks

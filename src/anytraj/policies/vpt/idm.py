"""VPT's upstream stage: train the inverse dynamics model, pseudo-label the action-free videos, measure it.

    result = train_inverse_dynamics(dataset, train_cfg, labeled_per_task=10)   # on the labeled episodes
    labels = pseudo_label(result.last_path, dataset, demos)                   # demo -> (T, A), env range
    report = held_out_error(result.last_path, dataset)                        # vs "predict the mean action"

The IDM learns from the action-labeled training episodes only (the policies' own labeled set). Its
checkpoint folder also holds `pseudo_labels.npz`: the labels of every action-free training episode,
written once after training (the VPT policy reads them from there, and computes them itself for a
checkpoint without the file). The held-out check runs on the `valid` episodes: action-free for
training, their true actions kept for analysis (Meta-World). Under the benchmark's converge rule the
same held-out error validates every epoch, and the best checkpoint labels the videos.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from anytraj.atomic import atomic_file
from anytraj.data.augment import planar_float, random_shift
from anytraj.data.format import Dataset
from anytraj.data.policy_windows import PROPRIO_KEYS, Normalizer, proprio_of
from anytraj.data.splits import action_free_training_demos, held_out_videos
from anytraj.data.windows import H5WindowDataset
from anytraj.policies.factory import labeled_demos, policy_train_config
from anytraj.policies.upstream import StageBudget, UpstreamRun, chosen_checkpoint
from anytraj.policies.vpt.configuration_vpt import InverseDynamicsConfig, idm_config_from_preset
from anytraj.policies.vpt.modeling_vpt import InverseDynamicsModel
from anytraj.training.checkpoint import load_checkpoint, register_model
from anytraj.training.config import TrainConfig
from anytraj.training.loop import TrainResult, train
from anytraj.training.rng import preserved_global_state

MODEL_TYPE = "inverse_dynamics"
LABELS_FILE = "pseudo_labels.npz"
register_model(MODEL_TYPE, InverseDynamicsConfig, InverseDynamicsModel)


class IDMWindowDataset(H5WindowDataset):
    """One item per frame t of the labeled episodes: "images" (W + 2, V, 3, S, S) frames t - context - 1 ..
    t + context + 1 (clamped to the episode: its ends repeat), "proprio" (W, P), "actions" (A,) at t.
    RandomShift moves each view's whole window by the same pixels."""

    def __init__(
        self,
        dataset: Path,
        demos: list[str],
        views: list[str],
        context: int,
        action_norm: Normalizer,
        proprio_norm: Normalizer,
        proprio_keys: tuple[str, ...],
        shift_pad: int = 4,
        seed: int = 0,
    ) -> None:
        super().__init__(dataset, seed)
        self.views, self.context, self.shift_pad = views, context, shift_pad
        with Dataset(dataset) as ds:
            episodes = {d: ds.episode(d, keys=list(proprio_keys)) for d in demos}
        self.data = {
            d: (action_norm.normalize(ep.actions), proprio_norm.normalize(proprio_of(ep.obs, proprio_keys)))
            for d, ep in episodes.items()
        }
        self.samples = [(d, t) for d in demos for t in range(len(self.data[d][0]))]

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        demo, t = self.samples[index]
        rng = self.sample_rng(index)
        actions, proprio = self.data[demo]
        T, k = len(actions), self.context
        frames = np.clip(np.arange(t - k - 1, t + k + 2), 0, T - 1)  # (W + 2,)
        views = []
        for view in self.views:
            stored = self.file[f"data/{demo}/obs/{view}_rgb"]
            x = stored[frames[0] : frames[-1] + 1][frames - frames[0]]  # (W+2, S, S, 3) uint8
            shifted, _, _ = random_shift(x, self.shift_pad, rng)  # every frame of the view by the same pixels
            views.append(planar_float(shifted))  # (W+2, 3, S, S)
        return {
            "images": torch.from_numpy(np.stack(views, axis=1)),  # (W+2, V, 3, S, S)
            "proprio": torch.from_numpy(proprio[frames[1:-1]]),  # (W, P)
            "actions": torch.from_numpy(actions[t]),  # (A,)
        }


def train_inverse_dynamics(
    dataset: str | Path,
    train_cfg: TrainConfig,
    labeled_per_task: int | None = 10,
    preset: str = "small",
    model_overrides: dict[str, Any] | None = None,
    proprio_keys: tuple[str, ...] = PROPRIO_KEYS,
    resume: bool = False,
    validate: Callable[[Path], dict[str, float]] | None = None,
) -> TrainResult:
    """Fit the IDM on the labeled episodes; checkpoints land in `train_cfg.out_dir` (last/, and best/ with
    `validate`: see `held_out_validation`)."""
    dataset = Path(dataset)
    with Dataset(dataset) as ds:
        demos = labeled_demos(ds, labeled_per_task)
        views = ds.views()
        episodes = [ds.episode(d, keys=[*proprio_keys, f"{views[0]}_rgb"]) for d in demos]
        tasks = sorted({ep.task for ep in episodes})
    actions = np.concatenate([ep.actions for ep in episodes])
    proprio = np.concatenate([proprio_of(ep.obs, proprio_keys) for ep in episodes])
    action_norm, proprio_norm = Normalizer.fit(actions), Normalizer.fit(proprio)
    config = idm_config_from_preset(
        preset,
        image_size=episodes[0].obs[f"{views[0]}_rgb"].shape[1],
        num_views=len(views),
        proprio_dim=proprio.shape[1],
        action_dim=actions.shape[1],
        **(model_overrides or {}),
    )
    train_set = IDMWindowDataset(
        dataset, demos, views, config.context, action_norm, proprio_norm, proprio_keys, seed=train_cfg.seed
    )
    with preserved_global_state():
        torch.manual_seed(train_cfg.seed)  # same seed, same initial weights
        model = InverseDynamicsModel(config)
    extra = {
        "preset": preset,
        "normalization": {
            "actions": action_norm.to_dict(),
            "proprio": proprio_norm.to_dict(),
            "proprio_keys": list(proprio_keys),
        },
        "dataset": {
            "path": str(dataset),
            "views": views,
            "tasks": tasks,
            "labeled_per_task": labeled_per_task,
            "episodes": len(demos),
        },
    }
    return train(model, train_set, None, train_cfg, checkpoint_extra=extra, resume=resume, validate=validate)


def load_inverse_dynamics(checkpoint: str | Path) -> tuple[InverseDynamicsModel, dict[str, Any]]:
    model, meta = load_checkpoint(checkpoint, expected_type=MODEL_TYPE)
    model.eval()
    return model, meta


@torch.no_grad()
def label_demos(
    checkpoint: str | Path, dataset: str | Path, demos: list[str], progress: bool = False
) -> dict[str, np.ndarray]:
    """The IDM's action at every frame of `demos`: demo -> (T, A) float32 in the env's range (fp32, eval mode)."""
    from tqdm.auto import tqdm

    model, meta = load_inverse_dynamics(checkpoint)
    norm = meta["normalization"]
    action_norm, proprio_norm = Normalizer.from_dict(norm["actions"]), Normalizer.from_dict(norm["proprio"])
    keys, views, k = tuple(norm["proprio_keys"]), meta["dataset"]["views"], model.config.context
    labels = {}
    with Dataset(dataset) as ds:
        if ds.views() != views:
            raise ValueError(f"{checkpoint}: the IDM was trained on views {views}, {dataset} has {ds.views()}")
        for demo in tqdm(demos, desc="pseudo-label", unit="ep", disable=not progress):
            ep = ds.episode(demo, keys=[*keys, *(f"{v}_rgb" for v in views)])
            T = ep.length
            frames = np.clip(np.arange(-k - 1, T + k + 1), 0, T - 1)  # the episode, ends repeated
            images = np.stack([ep.obs[f"{v}_rgb"][frames] for v in views], axis=1)  # (T + 2k + 2, V, S, S, 3)
            images = torch.from_numpy(images).permute(0, 1, 4, 2, 3).float().div_(255.0)[None]
            proprio = torch.from_numpy(proprio_norm.normalize(proprio_of(ep.obs, keys))[frames[1:-1]])[None]
            chunks = range(0, proprio.shape[1], 64)  # 64 frames at a time (+ the stem's two neighbours)
            tokens = torch.cat([model.frame_tokens(images[:, i : i + 66], proprio[:, i : i + 64]) for i in chunks], 1)
            labels[demo] = action_norm.unnormalize(model.label_tokens(tokens[0]).numpy())  # (T, A)
    return labels


def write_pseudo_labels(checkpoint: Path, dataset: Path, progress: bool = False) -> Path:
    """Label every action-free training episode of `dataset` into `checkpoint`/pseudo_labels.npz (atomically)."""
    with Dataset(dataset) as ds:
        demos, fingerprint = action_free_training_demos(ds), ds.fingerprint()
    labels = label_demos(checkpoint, dataset, demos, progress)
    path = checkpoint / LABELS_FILE
    with atomic_file(path, keep_suffix=True) as tmp:  # keeps the .npz suffix, so np.savez adds none
        np.savez(tmp, __dataset__=np.array(fingerprint), **labels)
    return path


def pseudo_labels(
    checkpoint: str | Path, dataset: str | Path, demos: list[str], progress: bool = False
) -> dict[str, np.ndarray]:
    """demo -> (T, A) pseudo-labels: from the checkpoint's pseudo_labels.npz when it was written for this
    dataset and holds every demo, else computed with the IDM (nothing is written)."""
    path = Path(checkpoint) / LABELS_FILE
    if path.exists():
        with Dataset(dataset) as ds:
            fingerprint = ds.fingerprint()
        with np.load(path) as stored:
            if str(stored["__dataset__"]) == fingerprint and all(d in stored for d in demos):
                return {d: stored[d] for d in demos}
    return label_demos(checkpoint, dataset, demos, progress)


def held_out_error(checkpoint: str | Path, dataset: str | Path, progress: bool = False) -> dict[str, Any] | None:
    """MSE (normalized action units, the policies' offline error's) of the IDM's labels on the held-out
    episodes against their true actions, next to predicting the labeled episodes' mean action; per task
    and "all". None when the dataset holds no held-out episodes with actions."""
    with Dataset(dataset) as ds:
        demos = [d for d in held_out_videos(ds) if ds.episode(d, keys=[]).actions is not None]
        truth = {d: ds.episode(d, keys=[]) for d in demos}
    if not demos:
        return None
    _, meta = load_inverse_dynamics(checkpoint)
    action_norm = Normalizer.from_dict(meta["normalization"]["actions"])
    labels = label_demos(checkpoint, dataset, demos, progress)
    per_task: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {}
    for demo in demos:
        target = action_norm.normalize(truth[demo].actions)  # (T, A); the mean action is 0 here
        idm = (action_norm.normalize(labels[demo]) - target) ** 2
        per_task.setdefault(truth[demo].task, []).append((idm.mean(-1), (target**2).mean(-1)))
    per_task["all"] = [pair for pairs in per_task.values() for pair in pairs]

    def row(pairs: list[tuple[np.ndarray, np.ndarray]]) -> dict[str, float]:
        idm, mean = np.concatenate([p[0] for p in pairs]), np.concatenate([p[1] for p in pairs])
        return {
            "idm_mse": float(idm.mean()),
            "mean_action_mse": float(mean.mean()),
            "frames": int(idm.size),
            "episodes": len(pairs),
        }

    return {"split": "valid", "results": {task: row(pairs) for task, pairs in sorted(per_task.items())}}


# -- the benchmark stage (registered in vpt/__init__.py) ---------------------------------------------------


def stage_config(budget: StageBudget) -> dict[str, Any]:
    """The IDM gets the policies' budget: their steps (or, by the converge rule, their epoch cap with held-out
    selection: it trains on the labeled episodes as they do), batch and learning rate (seed 0); fp32, as R3M's."""
    rule = budget.converge
    length = {"max_steps": budget.policy_steps} if rule is None else rule.train_fields(rule.policy_epochs)
    train_cfg = policy_train_config(
        "", **length, batch_size=budget.policy_batch_size, lr=budget.policy_lr, precision="fp32", seed=0
    )
    config = {
        "preset": "small",
        "model": idm_config_from_preset("small").to_dict(),
        "labeled_per_task": budget.labeled_per_task,
        "train": {k: v for k, v in train_cfg.to_dict().items() if k not in ("out_dir", "progress")},
    }
    if rule is not None:
        config["validation"] = "held-out pseudo-label MSE (normalized actions) on the valid split's episodes"
    return config


def stage_checkpoint(run_dir: Path) -> Path:
    return chosen_checkpoint(run_dir)


def held_out_validation(dataset: Path, progress: bool = False) -> Callable[[Path], dict[str, float]]:
    """A checkpoint -> {"loss": its held-out pseudo-label MSE, ...}: the converge rule's validation of the IDM."""
    with Dataset(dataset) as ds:
        if not any(ds.episode(d, keys=[]).actions is not None for d in held_out_videos(ds)):
            raise ValueError(
                f"{dataset}: no held-out (valid) episode with actions to validate the inverse dynamics "
                "model on, which the converge budget rule needs"
            )

    def validate(checkpoint: Path) -> dict[str, float]:
        every = held_out_error(checkpoint, dataset, progress)["results"]["all"]
        return {"loss": every["idm_mse"], "mean_action_mse": every["mean_action_mse"]}

    return validate


def run_stage(run: UpstreamRun) -> dict[str, Any]:
    """Train (by the converge rule: validated on the held-out episodes, best/ kept), pseudo-label the action-free
    training episodes with the checkpoint handed on, measure it on the held-out ones."""
    train_cfg = TrainConfig.from_dict({**run.config["train"], "out_dir": str(run.run_dir), "progress": run.progress})
    resume = run.resume and (run.run_dir / "resume" / "training_state.pt").exists()
    validate = None if train_cfg.early_stop_patience is None else held_out_validation(run.dataset)
    result = train_inverse_dynamics(
        run.dataset, train_cfg, run.config["labeled_per_task"], run.config["preset"], resume=resume, validate=validate
    )
    chosen = chosen_checkpoint(run.run_dir)
    with np.load(write_pseudo_labels(chosen, run.dataset, run.progress)) as labels:
        frames = [len(labels[name]) for name in labels.files if name != "__dataset__"]
    check = held_out_error(chosen, run.dataset, run.progress)
    metrics: dict[str, Any] = {"pseudo-labeled episodes": len(frames), "pseudo-labeled frames": sum(frames)}
    if validate is not None:
        metrics |= {"epochs": result.epochs, "stopped early": result.stopped_early}
    if check is None:
        note = "No held-out episodes with true actions: the pseudo-label error is not measured."
    else:
        every = check["results"]["all"]
        metrics |= {
            "held-out action MSE, IDM": every["idm_mse"],
            "held-out action MSE, mean action": every["mean_action_mse"],
            "held-out frames": every["frames"],
        }
        note = (
            "Pseudo-label error of the inverse dynamics model on the held-out action-free episodes against "
            "their true actions (normalized action units), next to always predicting the labeled episodes' "
            "mean action."
        )
    return {"metrics": metrics, "note": note, "details": check}

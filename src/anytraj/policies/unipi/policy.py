"""UniPi (`unipi`) and UniPi-Replan (`unipi_replan`) behind the policy interface (paper appendix, DESIGN.md 8).

Training (labeled episodes only; the video model is not run): a sample is BC's window of the last
`frame_history` frames ending at t, plus a goal: the real frame g = min(t + d, T - 1) of the goal view at
the video model's resolution, d = 1 (the next frame) with probability `next_frame_prob`, else uniform in
1..t_max. The network (`GoalConditionedNet`) predicts every window step's action and done flag; done at
step s is 1 when g <= s + 1 (the goal is reached by that step's action). Loss: MSE on the actions plus
`done_weight` x MSE on done, over the window's real (unpadded) steps.

Acting. `unipi`: at the first step of an episode the video model (upstream kind "video_model", copied into
the run folder as `video_model/`) proposes N = 7 frames from the current third-person frame and the
instruction; the policy follows sub-goal i until it predicts done, then moves to i + 1 (the last one is
kept); open loop over the plan. `unipi_replan`: every H = 8 steps the video model ("video_model_replan")
predicts the frame H steps ahead of the current one, which is the goal until the next prediction. The
frames of the window are encoded once each with the current goal; when the goal changes, the window is
re-encoded with the new one (what training sees: one goal per window).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch

from anytraj.atomic import copy_folder
from anytraj.data.policy_windows import PolicyWindowConfig, PolicyWindowDataset
from anytraj.policies.base import Policy, PolicyNeeds, TrainingData
from anytraj.policies.unipi.configuration_unipi import UniPiPolicyConfig
from anytraj.policies.unipi.modeling_unipi import GoalConditionedNet, frames_to_unit
from anytraj.policies.unipi.video_model import (
    PLAN_KIND,
    REPLAN_KIND,
    choose_sample_steps,
    clip_indices,
    load_video,
    load_video_model,
    unit,
)
from anytraj.policies.upstream import require_upstream
from anytraj.training.bf16_inference import inference_autocast

VIDEO_MODEL_DIR = "video_model"


def sample_goal(t: int, length: int, rng: np.random.Generator, t_max: int, next_frame_prob: float) -> int:
    """The goal frame of a training sample ending at t: t + 1 with probability next_frame_prob, else t + d with
    d uniform in 1..t_max; clamped to the episode's last frame."""
    d = 1 if rng.random() < next_frame_prob else int(rng.integers(1, t_max + 1))
    return min(t + d, length - 1)


class GoalWindowDataset(PolicyWindowDataset):
    """`PolicyWindowDataset` items (no tracks) + "goal" (3, s, s) in [0, 1], the goal view's frame drawn by
    `sample_goal` from (seed, epoch, index), "goal_step" () its index, and "done" (F,) per window step. The goal
    frames are the video model's training frames (`load_video`: area-resized, uint8), kept per episode."""

    def __init__(
        self, *args: Any, goal_view: str, goal_size: int, t_max: int, next_frame_prob: float, **kwargs: Any
    ) -> None:
        super().__init__(*args, **kwargs)
        self.goal_view, self.goal_size, self.t_max, self.next_frame_prob = goal_view, goal_size, t_max, next_frame_prob
        self._goals: dict[str, torch.Tensor] = {}

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        item = super().__getitem__(index)
        demo, t = self.samples[index]
        T = len(self.data[demo][0])
        rng = np.random.default_rng([self.cfg.seed, self.epoch, index, 1])  # apart from the augmentation's draws
        goal = sample_goal(t, T, rng, self.t_max, self.next_frame_prob)
        steps = np.maximum(np.arange(t - self.cfg.frame_history + 1, t + 1), 0)  # the window's frames
        if demo not in self._goals:
            self._goals[demo] = load_video(self.file, demo, self.goal_view, self.goal_size)  # (T, 3, s, s) uint8
        item["goal"] = unit(self._goals[demo][goal])
        item["goal_step"] = torch.tensor(goal)
        item["done"] = torch.from_numpy((goal <= steps + 1).astype(np.float32))  # (F,)
        return item

    def __getstate__(self) -> dict:
        return {**super().__getstate__(), "_goals": {}}


class UniPiPolicy(Policy):
    """The goal-conditioned policy + the video model that makes its goals (see the module docstring)."""

    config_class = UniPiPolicyConfig

    def __init__(self, config: UniPiPolicyConfig) -> None:
        super().__init__()
        self.config = config
        self.net = GoalConditionedNet(config)
        self._history: deque = deque(maxlen=config.frame_history)  # (images (1, V, 3, S, S), proprio (1, P))
        self._encodings: deque = deque(maxlen=config.frame_history)  # (1, Dt) each, with the goal below
        self._text: np.ndarray | None = None
        self._generator = torch.Generator()
        self._oracle: torch.Tensor | None = None  # (T, 3, s, s) true frames used instead of generated ones
        self._reset_goals()

    def _reset_goals(self) -> None:
        self.plan: torch.Tensor | None = None  # (N, 3, s, s) the frames of the latest generation
        self.goal: torch.Tensor | None = None  # (3, s, s) the sub-goal followed
        self.goal_index = 0  # which frame of the plan (unipi)
        self.goal_changes = 0  # how often the goal changed this episode (re-encode the window then)
        self._encoded_with = -1  # goal_changes when the window's encodings were made
        self.step = 0
        self.last_done: float | None = None

    # -- declared needs and training ---------------------------------------------------------
    @classmethod
    def upstream_kind(cls, config: UniPiPolicyConfig) -> str:
        return REPLAN_KIND if config.replan else PLAN_KIND

    @classmethod
    def needs(cls, config: UniPiPolicyConfig) -> PolicyNeeds:
        return PolicyNeeds(upstream=(cls.upstream_kind(config),), frame_history=config.frame_history, text=True)

    @classmethod
    def build_training(
        cls, make_config: Callable[..., UniPiPolicyConfig], data: TrainingData, upstream: dict[str, Path]
    ) -> tuple[UniPiPolicy, torch.utils.data.Dataset, dict[str, Any]]:
        probe = make_config()
        kind = cls.upstream_kind(probe)
        source = require_upstream(upstream, kind, "unipi_replan" if probe.replan else "unipi")
        video, _ = load_video_model(source)
        vc = video.config
        if vc.view not in data.views:
            raise ValueError(f"video model {source} models view {vc.view!r}; the policy reads views {data.views}")
        if (vc.frame_stride is not None) != probe.replan:
            want = "a fixed-horizon (frame_stride) model" if probe.replan else "a plan model (frame_stride None)"
            raise ValueError(f"{kind} {source} predicts frame_stride={vc.frame_stride}; this policy needs {want}")
        derived = {"goal_size": vc.image_size, "goal_view": vc.view}
        if probe.replan:
            derived["replan_every"] = vc.frame_stride
        sweep: dict[int, float] = {}
        if probe.sample_steps is None:  # measured on held-out videos, once, before training
            derived["sample_steps"], sweep = choose_sample_steps(video, data.dataset, data.embeddings)
        config = make_config(**derived)
        for name, value in derived.items():
            if getattr(config, name) != value:
                raise ValueError(
                    f"{name} {getattr(config, name)!r} differs from the video model's {value!r} ({source})"
                )
        target = data.out_dir / VIDEO_MODEL_DIR
        if not target.exists():  # the run folder's own copy: a policy folder never depends on runs elsewhere
            copy_folder(source, target)
        window_cfg = PolicyWindowConfig(frame_history=config.frame_history, seed=data.seed)
        train_set = GoalWindowDataset(
            data.dataset,
            data.demos,
            data.views,
            None,
            data.embeddings,
            data.action_norm,
            data.proprio_norm,
            window_cfg,
            proprio_keys=data.proprio_keys,
            goal_view=config.goal_view,
            goal_size=config.goal_size,
            t_max=config.t_max,
            next_frame_prob=config.next_frame_prob,
        )
        torch.manual_seed(data.seed)  # same seed, same initial weights (the caller restores the RNG)
        policy = cls(config)
        extra = {
            "video_model": f"../{VIDEO_MODEL_DIR}",
            "video_model_source": str(source),
            "window": asdict(window_cfg),
            "sample_steps_held_out_mse": {str(k): v for k, v in sweep.items()},
        }
        return policy, train_set, extra

    # -- training ----------------------------------------------------------------------------
    def _check_batch(self, batch: dict[str, torch.Tensor], with_targets: bool) -> None:
        c = self.config
        images = batch.get("images")
        want = (c.num_views, 3, c.image_size, c.image_size)
        if images is None or images.ndim != 6 or tuple(images.shape[2:]) != want:
            found = None if images is None else tuple(images.shape)
            raise ValueError(f"batch 'images' must be (B, T, {', '.join(map(str, want))}), got {found}")
        B, T = images.shape[:2]
        if not 1 <= T <= c.frame_history:
            raise ValueError(f"images has {T} timesteps, the policy was built for 1 to {c.frame_history}")
        shapes = {"goal": (B, 3, c.goal_size, c.goal_size)}
        if c.use_proprio:
            shapes["proprio"] = (B, T, c.proprio_dim)
        if with_targets:
            shapes |= {"actions": (B, T, c.action_dim), "done": (B, T)}
        for key, shape in shapes.items():
            x = batch.get(key)
            if x is None or tuple(x.shape) != shape:
                raise ValueError(f"batch {key!r} must be {shape}, got {None if x is None else tuple(x.shape)}")

    def forward(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
        """batch: a `GoalWindowDataset` batch. Returns (action MSE + done_weight x done MSE, metrics)."""
        self._check_batch(batch, with_targets=True)
        c = self.config
        proprio = batch["proprio"] if c.use_proprio else None
        out = self.net(batch["images"], batch["goal"], proprio)  # (B, T, A + 1)
        action_sq = (out[..., : c.action_dim] - batch["actions"].float()).pow(2).mean(-1)  # (B, T)
        done_sq = (out[..., c.action_dim] - batch["done"].float()).pow(2)  # (B, T)
        mask = batch.get("action_mask")
        mask = torch.ones_like(done_sq) if mask is None else mask.to(done_sq.dtype)
        n = mask.sum().clamp(min=1)
        action_mse, done_mse = (action_sq * mask).sum() / n, (done_sq * mask).sum() / n
        loss = action_mse + c.done_weight * done_mse
        hits = (((out[..., c.action_dim] > c.done_threshold) == (batch["done"] > 0.5)).float() * mask).sum() / n
        return loss, {
            "loss": loss.item(),
            "action_mse": action_mse.item(),
            "done_mse": done_mse.item(),
            "done_acc": hits.item(),
        }

    # -- runtime -----------------------------------------------------------------------------
    def setup_runtime(self, meta: dict[str, Any], path: Path) -> None:
        super().setup_runtime(meta, path)
        self.runtime["video_model"] = _load_run_video_model(meta, Path(path))

    @property
    def video_model(self):
        return self.runtime["video_model"]

    def reset(self, instruction: str) -> None:
        """A new episode: no plan yet, the frame history cleared, the sampling noise reseeded."""
        self._history.clear()
        self._encodings.clear()
        self._text = self.embed(instruction)
        self._generator.manual_seed(self.config.sample_seed)
        self._reset_goals()

    def propose(self, obs: dict[str, np.ndarray]) -> torch.Tensor:
        """The video model's frames (N, 3, s, s) in [0, 1] from this observation's goal view and the instruction
        (or, in an oracle replay, the true frames it is asked for)."""
        video = self.video_model
        vc = video.config
        if self._oracle is not None:
            steps = clip_indices(
                len(self._oracle), min(self.step, len(self._oracle) - 1), vc.num_frames, vc.frame_stride
            )
            return self._oracle[torch.from_numpy(steps)]
        cond = frames_to_unit(obs[f"{self.config.goal_view}_rgb"])[None]  # (1, 3, H, W)
        text = torch.from_numpy(self._text)[None]
        steps = self.config.sample_steps  # None only in a policy built by hand: the video model's own
        return video.sample(cond, text, steps=steps, generator=self._generator)[0]  # (N, 3, s, s)

    def _set_goal(self, goal: torch.Tensor) -> None:
        self.goal = goal
        self.goal_changes += 1

    @torch.no_grad()
    def select_action(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """Make or move the goal (see the module docstring), encode, act; done moves a plan to its next frame."""
        if self._text is None:
            raise RuntimeError("call policy.reset(instruction) at the start of every episode")
        self.check_views(obs)
        self.ensure_precision(obs)  # the first step: fp32 or bf16, whichever is faster here
        c = self.config
        if c.replan and self.step % c.replan_every == 0:
            self.plan = self.propose(obs)
            self._set_goal(self.plan[0])
        elif not c.replan and self.plan is None:
            self.plan = self.propose(obs)
            self.goal_index = 0
            self._set_goal(self.plan[0])
        images = np.stack([obs[f"{v}_rgb"] for v in self.views]).astype(np.float32) / 255.0  # (V, H, W, 3)
        frame = torch.from_numpy(images.transpose(0, 3, 1, 2))[None]  # (1, V, 3, H, W)
        self._history.append((frame, torch.from_numpy(self.proprio(obs))[None]))
        was_training = self.training
        self.eval()
        try:
            with inference_autocast(self.precision, self):
                goal = self.goal[None]  # (1, 3, s, s)
                if self._encoded_with != self.goal_changes:  # a new goal: the whole window again
                    frames = torch.cat([f for f, _ in self._history])  # (T, V, 3, H, W)
                    self._encodings = deque(
                        self.net.encode(frames, goal.expand(len(frames), -1, -1, -1)).split(1), maxlen=c.frame_history
                    )
                    self._encoded_with = self.goal_changes
                else:
                    self._encodings.append(self.net.encode(frame, goal))
                window = torch.stack(list(self._encodings), dim=1)  # (1, T, Dt)
                proprio = torch.stack([p for _, p in self._history], dim=1) if c.use_proprio else None  # (1, T, P)
                out = self.net.decode(window, proprio)[0, -1].float()  # (A + 1,)
        finally:
            self.train(was_training)
        self.last_done = float(out[c.action_dim])
        if not c.replan and self.last_done > c.done_threshold and self.goal_index < len(self.plan) - 1:
            self.goal_index += 1  # followed from the next step on
            self._set_goal(self.plan[self.goal_index])
        self.step += 1
        action = self.action_norm.unnormalize(out[: c.action_dim].numpy())
        return np.clip(action, -1.0, 1.0)

    def extras(self) -> dict[str, np.ndarray]:
        """{"plan": (N, s, s, 3) uint8 the latest generated frames, "goal": (s, s, 3) uint8 the sub-goal followed
        next, "goal_index": () the plan frame it is (unipi), "done": () the done output of the last step};
        empty before the first step."""
        if self.plan is None:
            return {}

        def image(x: torch.Tensor) -> np.ndarray:
            return (x.float().clamp(0, 1) * 255).round().to(torch.uint8).movedim(-3, -1).numpy()

        return {
            "plan": image(self.plan),
            "goal": image(self.goal),
            "goal_index": np.asarray(self.goal_index),
            "done": np.asarray(self.last_done, dtype=np.float32),
        }

    def video_frame(self, image: np.ndarray) -> np.ndarray:
        """The first view upscaled 4x beside the sub-goal it follows, above the generated plan (unipi) with the
        followed frame outlined: (S + 2 S // N, 2 S, 3); the view alone before the first plan."""
        frame = super().video_frame(image)
        extras = self.extras()
        return frame if not extras else with_plan(frame, extras["plan"], extras["goal"], extras["goal_index"])

    # -- offline diagnostics -----------------------------------------------------------------
    def offline_errors(
        self, dataset: Path, demos: list[str], progress: bool = False
    ) -> tuple[dict[str, np.ndarray], list[str]]:
        """The closed loop replayed on each episode's stored observations (as the base class), twice: "mse" with
        the video model's frames as goals, "mse_true_frames" with the true frames it is asked for in their place
        (the episode's own frames: the plan's evenly spaced ones, or the frame H ahead) - how much of the error
        is the video model's."""
        import h5py
        from tqdm.auto import tqdm

        from anytraj.data.format import Dataset

        errors: dict[str, list[float]] = {"mse": [], "mse_true_frames": []}
        tasks: list[str] = []
        with Dataset(dataset) as ds, h5py.File(dataset, "r") as f:
            for demo in tqdm(demos, desc="offline", unit="ep", disable=not progress):
                ep = ds.episode(demo)
                target = self.action_norm.normalize(ep.actions)  # (T, A)
                for variant in errors:
                    oracle = None
                    if variant == "mse_true_frames":
                        oracle = unit(load_video(f, demo, self.config.goal_view, self.config.goal_size))
                    self.reset(ep.instruction)
                    self._oracle = oracle
                    try:
                        for t in range(ep.length):
                            action = self.action_norm.normalize(
                                self.select_action({k: v[t] for k, v in ep.obs.items()})
                            )
                            errors[variant].append(float(np.mean((action - target[t]) ** 2)))
                    finally:
                        self._oracle = None
                tasks += [ep.task] * ep.length
        return {k: np.asarray(v) for k, v in errors.items()}, tasks


def _load_run_video_model(meta: dict[str, Any], path: Path):
    """The video model a policy checkpoint at `path` names in its config.json (field "video_model", a path inside
    the policy's run folder: a config.json must not make loading read a model from anywhere else)."""
    from anytraj.training.checkpoint import CONFIG_FILE, WEIGHTS_FILE, CheckpointError

    where = path / CONFIG_FILE
    entry = meta.get("video_model")
    if not isinstance(entry, str) or not entry:
        raise CheckpointError(f"{where}: required field 'video_model' (a path inside the run folder) is missing")
    run_dir = path.parent.resolve()
    folder = (path / entry).resolve()
    if run_dir not in folder.parents:
        raise CheckpointError(
            f"{where}: field 'video_model' ({entry!r}) resolves to {folder}, outside the policy's "
            f"run folder {run_dir}; only a video model inside it is loaded"
        )
    if not (folder / WEIGHTS_FILE).exists():
        raise CheckpointError(f"{path}: its video model {folder} is missing (the run folder should hold it)")
    model, _ = load_video_model(folder)
    return model


def with_plan(frame: np.ndarray, plan: np.ndarray, goal: np.ndarray, goal_index: np.ndarray | None) -> np.ndarray:
    """The frame (S, S, 3) beside the sub-goal it follows (s, s, 3), above a strip of the generated plan
    (N, s, s, 3) with the followed frame outlined when it has more than one: (S + 2 S // N, 2 S, 3)."""
    import cv2

    size = frame.shape[0]
    goal_big = cv2.resize(np.ascontiguousarray(goal), (size, size), interpolation=cv2.INTER_NEAREST)
    cv2.putText(goal_big, "sub-goal", (8, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.7, (255, 255, 255), 2, cv2.LINE_AA)
    top = np.concatenate([frame, goal_big], axis=1)
    if len(plan) < 2:  # UniPi-Replan: the plan is the sub-goal
        return top
    cell = 2 * size // len(plan)
    strip = np.zeros((cell, 2 * size, 3), dtype=np.uint8)
    for i, planned in enumerate(plan):
        strip[:, i * cell : (i + 1) * cell] = cv2.resize(np.ascontiguousarray(planned), (cell, cell))
    if goal_index is not None and 0 <= int(goal_index) < len(plan):
        x = int(goal_index) * cell
        cv2.rectangle(strip, (x + 1, 1), (x + cell - 2, cell - 2), (255, 220, 0), 3)
    return np.concatenate([top, strip], axis=0)

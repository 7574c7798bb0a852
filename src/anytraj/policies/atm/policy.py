"""ATM (and BC, its tracks-zeroed preset) behind the policy interface: training data, acting, diagnostics.

The network is `TrackPolicy` (policies/common/modeling_track_policy.py, which the baselines build on too). Around it: ATM trains on windows whose tracks
come from the frozen track transformer's predictions, cached once per frame and view; in closed
loop it runs the track transformer on the newest frame of every view, keeps the frame history
and returns the action in the env's range. The run folder carries its own copy of the track
transformer under `track_transformer/`, so a policy folder never depends on runs elsewhere.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader

from anytraj.atomic import copy_folder
from anytraj.data.policy_windows import PolicyWindowConfig, PolicyWindowDataset
from anytraj.policies.atm.track_cache import build_track_cache, predict_grid_tracks
from anytraj.policies.base import Policy, PolicyNeeds, TrainingData
from anytraj.policies.common.configuration_track_policy import TrackPolicyConfig
from anytraj.policies.common.modeling_track_policy import TrackPolicy
from anytraj.training.bf16_inference import inference_autocast
from anytraj.training.openvino_runtime import inference_runtime, openvino_function

TRACK_MODEL_DIR = "track_transformer"
NUM_POINTS = 32  # the fixed grid per view (paper)


class ATMPolicy(TrackPolicy, Policy):
    """The track-guided policy as a `Policy`: see the module docstring."""

    config_class = TrackPolicyConfig

    def __init__(self, config: TrackPolicyConfig) -> None:
        super().__init__(config)
        self._history: deque = deque(maxlen=config.frame_history)
        self._text: np.ndarray | None = None
        self.last_tracks: np.ndarray | None = None  # (V, K, horizon, 2) predicted for the newest frame
        # The track transformer's precision by hand; None: the policy's by hand, else measured for the TT alone.
        self.track_precision: str | None = None

    # -- declared needs and training ---------------------------------------------------------
    @classmethod
    def needs(cls, config: TrackPolicyConfig) -> PolicyNeeds:
        return PolicyNeeds(
            upstream=() if config.bc_mode else ("track_transformer",),
            frame_history=config.frame_history,
            text=config.bc_mode,
        )

    @classmethod
    def build_training(
        cls, make_config: Callable[..., TrackPolicyConfig], data: TrainingData, upstream: dict[str, Path]
    ) -> tuple[ATMPolicy, torch.utils.data.Dataset, dict[str, Any]]:
        probe = make_config()
        cache, horizon, tracks_extra = frozen_track_predictions(
            upstream,
            data,
            needed=not probe.bc_mode,
            missing="an ATM policy needs --tracks-ckpt (a trained track transformer); use --bc for the baseline",
        )
        config = make_config(num_points=NUM_POINTS, track_horizon=horizon)
        window_cfg = PolicyWindowConfig(frame_history=config.frame_history, seed=data.seed)
        train_set = PolicyWindowDataset(
            data.dataset,
            data.demos,
            data.views,
            cache,
            data.embeddings,
            data.action_norm,
            data.proprio_norm,
            window_cfg,
            proprio_keys=data.proprio_keys,
        )
        torch.manual_seed(data.seed)  # same seed, same initial weights (the caller restores the RNG)
        policy = cls(config)
        return policy, train_set, {**tracks_extra, "window": asdict(window_cfg)}

    # -- runtime -----------------------------------------------------------------------------
    def setup_runtime(self, meta: dict[str, Any], path: Path) -> None:
        super().setup_runtime(meta, path)
        self.runtime["track_model"] = load_run_track_transformer(meta, Path(path), required=not self.config.bc_mode)

    @property
    def track_model(self) -> torch.nn.Module | None:
        return self.runtime.get("track_model")

    def reset(self, instruction: str) -> None:
        """Clear the frame history; the instruction feeds the track transformer (ATM) or the policy (BC)."""
        self._history.clear()
        self._text = self.embed(instruction)
        self.last_tracks = None

    def _frame_tracks(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        cfg = self.config
        if self.track_model is None:  # BC: the same network with tracks zeroed
            return np.zeros((len(self.views), cfg.num_points, cfg.track_horizon, 2), dtype=np.float32)
        frames = np.stack([obs[f"{v}_rgb"] for v in self.views])  # (V, H, W, 3): one batch of V
        # All views share the instruction; predict_grid_tracks runs them as one batch, in the precision set by
        # hand or forced, else in the one measured for the track transformer alone (it may differ from the
        # policy's: on an AVX-512 bf16 CPU the small TT runs 2x faster in bf16, the small policy slower).
        precision = self.track_precision or self.precision_by_hand
        return predict_grid_tracks(self.track_model, frames, self._text, cfg.num_points, precision=precision)

    @torch.no_grad()
    def select_action(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """Incremental: only the newest frame goes through the spatial encoder; the encodings of the
        earlier frames of the window are kept from their own steps (frames are encoded independently,
        so this equals recomputing the whole window: tests/test_incremental_inference.py)."""
        if self._text is None:
            raise RuntimeError("call policy.reset(instruction) at the start of every episode")
        self.check_views(obs)
        self.ensure_precision(obs)  # the first step: fp32 or bf16, whichever is faster here
        images = np.stack([obs[f"{v}_rgb"] for v in self.views]).astype(np.float32) / 255.0  # (V, H, W, 3)
        raw_tracks = self._frame_tracks(obs)  # (V, K, H_track, 2)
        self.last_tracks = raw_tracks
        was_training = self.training
        self.eval()
        openvino = inference_runtime() == "openvino"  # the two networks below on OpenVINO, the glue on torch
        try:
            with inference_autocast("fp32" if openvino else self.precision, self):
                frame = {
                    "images": torch.from_numpy(images.transpose(0, 3, 1, 2))[None, None],  # (1, 1, V, 3, H, W)
                    "tracks": torch.from_numpy(raw_tracks)[None, None],  # (1, 1, V, K, H_track, 2)
                }
                tracks = self._policy_tracks(frame)[:, 0]  # (1, V, K, L, 2)
                text = (
                    self.text_token(torch.from_numpy(self._text)[None]) if self.config.bc_mode else None
                )  # (1, 1, Ds)
                encode, decode = self.encode_frames, self.decode_actions
                if openvino:
                    encode, decode = self._openvino_step()
                encoding = encode(frame["images"][:, 0], tracks, text)  # (1, Dt)
                self._history.append((encoding, torch.from_numpy(self.proprio(obs))[None], tracks))
                window = [torch.stack(parts, dim=1) for parts in zip(*self._history, strict=True)]
                frames, proprio, window_tracks = window  # (1, T, Dt), (1, T, P), (1, T, V, K, L, 2)
                proprio = proprio if self.config.use_proprio else None
                actions = decode(frames, proprio, window_tracks)  # (1, T, A)
        finally:
            self.train(was_training)
        action = self.action_norm.unnormalize(actions[0, -1].float().numpy())
        return np.clip(action, -1.0, 1.0)

    def _openvino_step(self) -> tuple[Callable[..., torch.Tensor], Callable[..., torch.Tensor]]:
        """encode_frames and decode_actions as OpenVINO runs them (ANYTRAJ_INFERENCE_RUNTIME=openvino), in this
        policy's precision; the optional text and proprio inputs fixed by the config, as the exporter needs."""
        p = self.precision

        def encode(images: torch.Tensor, tracks: torch.Tensor, text: torch.Tensor | None) -> torch.Tensor:
            if text is None:
                return openvino_function(self, "encode", lambda i, t: self.encode_frames(i, t, None), p)(images, tracks)
            return openvino_function(self, "encode_text", self.encode_frames, p)(images, tracks, text)

        def decode(frames: torch.Tensor, proprio: torch.Tensor | None, tracks: torch.Tensor) -> torch.Tensor:
            if proprio is None:
                return openvino_function(self, "decode", lambda f, t: self.decode_actions(f, None, t), p)(
                    frames, tracks
                )
            return openvino_function(self, "decode_proprio", self.decode_actions, p)(frames, proprio, tracks)

        return encode, decode

    def extras(self) -> dict[str, np.ndarray]:
        """{"tracks": (V, K, horizon, 2)}: the future predicted for the newest frame's grid (ATM only)."""
        return {} if self.track_model is None or self.last_tracks is None else {"tracks": self.last_tracks}

    # -- offline diagnostics -----------------------------------------------------------------
    @torch.no_grad()
    def offline_errors(
        self, dataset: Path, demos: list[str], progress: bool = False, batch_size: int = 64
    ) -> tuple[dict[str, np.ndarray], list[str]]:
        """Batched over the training windows (no augmentation). ATM also reports "mse_static_tracks":
        the same policy given tracks in which every point stays where it is (how much it relies on motion)."""
        from anytraj.data.format import Dataset

        with Dataset(dataset) as ds:
            instructions = sorted({str(ds.attrs(d)["instruction"]) for d in demos})
            task_of = {d: str(ds.attrs(d)["task"]) for d in demos}
        embeddings = {text: self.embed(text) for text in instructions}
        cfg = self.config
        cache = None
        if self.track_model is not None:
            cache = build_track_cache(
                self.track_model, dataset, demos, self.views, embeddings, cfg.num_points, progress=progress
            )
        windows = PolicyWindowConfig(frame_history=cfg.frame_history, augment=False, color_jitter=False)
        data = PolicyWindowDataset(
            dataset,
            demos,
            self.views,
            cache,
            embeddings,
            self.action_norm,
            self.proprio_norm,
            windows,
            allow_action_free=True,
            proprio_keys=self.runtime["proprio_keys"],
        )
        variants = ["mse"] + ([] if cache is None else ["mse_static_tracks"])
        sq_err: dict[str, list[np.ndarray]] = {v: [] for v in variants}
        for batch in DataLoader(data, batch_size=batch_size, shuffle=False):
            for variant in variants:
                inputs = dict(batch)
                if variant == "mse_static_tracks":  # each point's track = its current position repeated
                    inputs["tracks"] = batch["tracks"][..., :1, :].expand_as(batch["tracks"])
                with inference_autocast(self.precision, self):
                    pred = self.predict_actions(inputs)  # (B, F, A)
                # the window's newest frame is the one the closed loop acts on
                sq_err[variant].append((pred[:, -1].float() - batch["actions"][:, -1]).pow(2).mean(-1).numpy())
        return {v: np.concatenate(chunks) for v, chunks in sq_err.items()}, [task_of[d] for d, _ in data.samples]


def load_run_track_transformer(meta: dict[str, Any], path: Path, required: bool) -> torch.nn.Module | None:
    """The frozen track transformer a policy checkpoint at `path` names in its config.json (field
    "track_transformer", a path inside the policy's run folder), or None when it names none and
    none is `required`. Shared by every policy that acts on predicted tracks (ATM, ATM-DP)."""
    from anytraj.models.training_track_transformer import load_track_transformer
    from anytraj.training.checkpoint import CONFIG_FILE, WEIGHTS_FILE, CheckpointError

    where = path / CONFIG_FILE
    entry = meta.get("track_transformer")
    if required and not entry:
        raise CheckpointError(f"{where}: required field 'track_transformer' is missing (an ATM policy needs one)")
    if not entry:
        return None
    if not isinstance(entry, str):
        raise CheckpointError(f"{where}: field 'track_transformer' must be a relative path, got {entry!r}")
    # Only ever inside the policy's own run folder (training puts its copy at ../track_transformer):
    # a config.json must not make loading read a model from anywhere else. resolve() follows
    # symlinks, so a link that leaves the run folder is refused too.
    run_dir = path.parent.resolve()
    track_dir = (path / entry).resolve()
    if run_dir not in track_dir.parents:
        raise CheckpointError(
            f"{where}: field 'track_transformer' ({entry!r}) resolves to {track_dir}, outside the "
            f"policy's run folder {run_dir}; only a track transformer inside it is loaded"
        )
    if not (track_dir / WEIGHTS_FILE).exists():
        raise CheckpointError(f"{path}: its track transformer {track_dir} is missing (the run folder should hold it)")
    track_model, _ = load_track_transformer(track_dir)
    return track_model


def frozen_track_predictions(
    upstream: dict[str, Path], data: TrainingData, needed: bool, missing: str
) -> tuple[dict | None, int, dict[str, str | None]]:
    """What a track-guided policy (ATM, ATM-DP) trains on: the upstream track transformer's
    predictions for every training frame and view (the cache of `build_track_cache`), its horizon,
    and the config.json fields that name the run folder's own copy of it. Without `needed` (the
    tracks-zeroed baselines): no cache, the default horizon 16 and no track transformer named.
    `missing` is the error when it is needed and upstream has none."""
    from anytraj.models.training_track_transformer import load_track_transformer

    if not needed:
        return None, 16, {"track_transformer": None, "track_transformer_source": None}
    tracks_ckpt = upstream.get("track_transformer")
    if tracks_ckpt is None:
        raise ValueError(missing)
    track_model, track_meta = load_track_transformer(tracks_ckpt)
    if track_meta["dataset"]["views"] != data.views:
        raise ValueError(
            f"track transformer {tracks_ckpt} was trained on views {track_meta['dataset']['views']}, "
            f"the dataset has {data.views}"
        )
    target = data.out_dir / TRACK_MODEL_DIR
    if not target.exists():  # the run folder's own copy, written once, atomically
        copy_folder(Path(tracks_ckpt), target)
    cache = build_track_cache(
        track_model, data.dataset, data.demos, data.views, data.embeddings, NUM_POINTS, progress=data.progress
    )
    names = {"track_transformer": f"../{TRACK_MODEL_DIR}", "track_transformer_source": str(tracks_ckpt)}
    return cache, track_model.config.horizon, names

"""CoTracker (Karaev et al. 2023, the paper's tracker) as an optional tracker.

CoTracker is not on PyPI and its weights come from the internet, so this adapter only works with
a local install (`pip install -e` a local clone of facebookresearch/co-tracker) and a checkpoint
file already on disk (the `checkpoint` argument, or the ANYTRAJ_COTRACKER_CHECKPOINT environment
variable). It never downloads anything: it does not use torch.hub.

The boundary is CoTracker's documented predictor API:

    CoTrackerPredictor(checkpoint=path)(video, queries, backward_tracking=True) -> tracks, vis
    video (B, T, 3, H, W) float in [0, 255]; queries (B, N, 3) as (t, x_px, y_px)
    tracks (B, T, N, 2) in pixels; vis (B, T, N)

CoTracker samples images with align_corners=True, i.e. pixel i's centre at coordinate i, so
normalized x maps to x * W - 0.5 pixels.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from anytraj.tracking.base import TrackContext, Tracker, check_track_inputs, register_tracker

if TYPE_CHECKING:
    import torch

CHECKPOINT_ENV = "ANYTRAJ_COTRACKER_CHECKPOINT"
INSTALL_HINT = (
    "CoTracker is not installed; it is not on PyPI: pip install it from a local clone "
    "(git clone https://github.com/facebookresearch/co-tracker && pip install -e co-tracker)"
)


@register_tracker("cotracker")
class CoTrackerTracker(Tracker):
    """CoTracker's offline predictor over a local checkpoint; the model loads on first use.

    Args:
        checkpoint: path to a CoTracker checkpoint (.pth); None = $ANYTRAJ_COTRACKER_CHECKPOINT.
        device: torch device to run on ("cpu", "cuda").
        backward_tracking: also track backward in time from each query frame (queries may lie
            on any frame; without it CoTracker only tracks forward).
    """

    def __init__(self, checkpoint: str | None = None, device: str = "cpu", backward_tracking: bool = True) -> None:
        path = checkpoint if checkpoint is not None else os.environ.get(CHECKPOINT_ENV)
        if not path:
            raise ValueError(
                f"CoTracker needs a local checkpoint: pass checkpoint=PATH or set {CHECKPOINT_ENV}"
                " (nothing is downloaded at run time)"
            )
        if not Path(path).is_file():
            raise FileNotFoundError(f"CoTracker checkpoint {path!r} does not exist")
        self.checkpoint = str(path)
        self.device = device
        self.backward_tracking = bool(backward_tracking)
        self._model: Any = None

    def params(self) -> dict[str, Any]:
        return {"checkpoint": self.checkpoint, "backward_tracking": self.backward_tracking}

    def track(
        self, video: np.ndarray, queries: np.ndarray, context: TrackContext | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """(T, H, W, 3) uint8 video, (N, 3) (t, x, y) queries -> (T, N, 2) tracks, (T, N) vis."""
        import torch

        video, queries = check_track_inputs(video, queries, where=context.source if context else "")
        model = self._load_model()
        video_t, queries_t = _to_model_inputs(video, queries)
        with torch.inference_mode():
            tracks, vis = model(
                video_t.to(self.device),
                queries=queries_t.to(self.device),
                backward_tracking=self.backward_tracking,
            )
        return _from_model_outputs(tracks, vis, video.shape[1], video.shape[2])

    def _load_model(self) -> Any:
        if self._model is None:
            try:
                from cotracker.predictor import CoTrackerPredictor
            except ImportError as err:
                raise ImportError(INSTALL_HINT) from err
            # Given a checkpoint path, the predictor builds the network and torch.load()s it.
            self._model = CoTrackerPredictor(checkpoint=self.checkpoint).to(self.device).eval()
        return self._model


def _to_model_inputs(video: np.ndarray, queries: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
    """(T, H, W, 3) uint8, (N, 3) normalized (t, x, y) -> (1, T, 3, H, W) float in [0, 255],
    (1, N, 3) float (t, x_px, y_px)."""
    import torch

    H, W = video.shape[1:3]
    video_t = torch.from_numpy(np.ascontiguousarray(video)).permute(0, 3, 1, 2).float()[None]
    px = np.asarray(queries[:, 1:], dtype=np.float64) * np.array([W, H]) - 0.5  # (N, 2)
    q = np.concatenate([np.asarray(queries[:, :1], dtype=np.float64), px], axis=1)  # (N, 3)
    return video_t, torch.from_numpy(q).float()[None]


def _from_model_outputs(tracks: Any, vis: Any, H: int, W: int) -> tuple[np.ndarray, np.ndarray]:
    """(1, T, N, 2) pixel tracks, (1, T, N) visibility (bool, or probabilities thresholded at
    0.5) -> (T, N, 2) float32 normalized tracks, (T, N) bool.

    Points outside the image are marked not visible and clipped to the border, so tracks stay
    in [0, 1] like every other tracker's.
    """
    tracks = _numpy(tracks)
    vis = _numpy(vis)
    if tracks.ndim != 4 or tracks.shape[0] != 1 or tracks.shape[-1] != 2:
        raise ValueError(f"CoTracker returned tracks of shape {tracks.shape}; expected (1, T, N, 2)")
    if vis.shape != tracks.shape[:3]:
        raise ValueError(f"CoTracker returned visibility of shape {vis.shape}; expected {tracks.shape[:3]}")
    xy = (tracks[0].astype(np.float64) + 0.5) / np.array([W, H])  # (T, N, 2)
    visible = vis[0] > 0.5 if vis.dtype.kind == "f" else vis[0].astype(bool)  # (T, N)
    inside = np.all((xy >= 0.0) & (xy <= 1.0), axis=-1)
    return np.clip(xy, 0.0, 1.0).astype(np.float32), visible & inside


def _numpy(x: Any) -> np.ndarray:
    """A torch tensor (any device) or array -> numpy array."""
    if hasattr(x, "detach"):
        x = x.detach().float().cpu() if x.dtype.is_floating_point else x.detach().cpu()
        return x.numpy()
    return np.asarray(x)

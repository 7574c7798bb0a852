"""The CoTracker adapter: its error messages, and the shape/coordinate round trip at the model
boundary.

CoTracker itself is not installed here (it is not on PyPI and needs downloaded weights), so the
boundary is exercised with a tiny fake `cotracker.predictor.CoTrackerPredictor` torch module
that follows CoTracker's documented predictor API. That fake is the only mock in this project's
tests; everything else (torch, the adapter's conversions) is real.
"""

from __future__ import annotations

import sys
import types

import numpy as np
import pytest
import torch

from anytraj.tracking.cotracker import (
    CHECKPOINT_ENV,
    CoTrackerTracker,
    _from_model_outputs,
    _to_model_inputs,
)
from anytraj.tracking.registry import TRACKERS

T, H, W = 5, 12, 16


class FakePredictor(torch.nn.Module):
    """CoTracker's predictor API: (B, T, 3, H, W) float [0, 255], (B, N, 3) (t, x_px, y_px) ->
    (B, T, N, 2) pixel tracks, (B, T, N) visibility. Points move 1 px right per frame from their
    query frame; visible from their query frame on."""

    def __init__(self, checkpoint: str) -> None:
        super().__init__()
        self.checkpoint = checkpoint
        self.calls: list[tuple[tuple[int, ...], tuple[int, ...], bool]] = []

    def forward(self, video, queries, backward_tracking=False):
        self.calls.append((tuple(video.shape), tuple(queries.shape), backward_tracking))
        T_ = video.shape[1]
        t = torch.arange(T_, dtype=torch.float32)[None, :, None]  # (1, T, 1)
        tracks = queries[:, None, :, 1:].repeat(1, T_, 1, 1)  # (B, T, N, 2)
        tracks[..., 0] += t - queries[:, None, :, 0]
        vis = t >= queries[:, None, :, 0]  # (B, T, N)
        return tracks, vis


@pytest.fixture
def checkpoint(tmp_path):
    path = tmp_path / "cotracker2.pth"
    path.write_bytes(b"not really weights")
    return str(path)


@pytest.fixture
def fake_cotracker(monkeypatch):
    """Install the fake `cotracker` package for one test."""
    package = types.ModuleType("cotracker")
    predictor = types.ModuleType("cotracker.predictor")
    predictor.CoTrackerPredictor = FakePredictor
    package.predictor = predictor
    monkeypatch.setitem(sys.modules, "cotracker", package)
    monkeypatch.setitem(sys.modules, "cotracker.predictor", predictor)


def video() -> np.ndarray:
    return np.random.default_rng(0).integers(0, 256, (T, H, W, 3), dtype=np.uint8)


def test_registered_and_params_recorded(checkpoint):
    tracker = TRACKERS["cotracker"](checkpoint=checkpoint)
    assert isinstance(tracker, CoTrackerTracker) and tracker.name == "cotracker"
    assert tracker.params() == {"checkpoint": checkpoint, "backward_tracking": True}


def test_missing_checkpoint_says_how_to_give_one(monkeypatch):
    monkeypatch.delenv(CHECKPOINT_ENV, raising=False)
    with pytest.raises(ValueError, match=CHECKPOINT_ENV):
        CoTrackerTracker()


def test_checkpoint_that_does_not_exist(monkeypatch, tmp_path):
    missing = str(tmp_path / "nope.pth")
    with pytest.raises(FileNotFoundError, match="does not exist"):
        CoTrackerTracker(checkpoint=missing)
    monkeypatch.setenv(CHECKPOINT_ENV, missing)
    with pytest.raises(FileNotFoundError, match=r"nope\.pth"):
        CoTrackerTracker()


def test_checkpoint_from_the_environment(monkeypatch, checkpoint):
    monkeypatch.setenv(CHECKPOINT_ENV, checkpoint)
    assert CoTrackerTracker().checkpoint == checkpoint


def test_absent_package_says_to_install_it_from_a_local_clone(monkeypatch, checkpoint):
    monkeypatch.setitem(sys.modules, "cotracker", None)  # makes `import cotracker` fail
    tracker = CoTrackerTracker(checkpoint=checkpoint)  # construction does not need it
    with pytest.raises(ImportError, match="pip install it from a local clone"):
        tracker.track(video(), np.array([[0, 0.5, 0.5]]))


def test_model_inputs_follow_the_predictor_api():
    queries = np.array([[0, 0.5 / W, 0.5 / H], [3, 1.0, 0.5]])  # a pixel centre; the right edge
    video_t, queries_t = _to_model_inputs(video(), queries)
    assert video_t.shape == (1, T, 3, H, W) and video_t.dtype == torch.float32
    assert torch.equal(video_t[0, 2, 1], torch.from_numpy(video()[2, :, :, 1]).float())  # channel 1
    assert queries_t.shape == (1, 2, 3) and queries_t.dtype == torch.float32
    # Pixel i's centre is at coordinate i for CoTracker (align_corners=True sampling).
    np.testing.assert_allclose(queries_t[0].numpy(), [[0, 0.0, 0.0], [3, W - 0.5, H / 2 - 0.5]])


def test_model_outputs_become_normalized_float32_and_bool():
    tracks = torch.tensor([[[[0.0, 0.0], [W - 0.5, H - 0.5]], [[W + 3.0, 2.0], [7.5, 5.5]]]])  # (1, 2, 2, 2)
    vis = torch.tensor([[[0.9, 0.2], [0.8, 0.7]]])  # probabilities
    xy, v = _from_model_outputs(tracks, vis, H, W)
    assert xy.shape == (2, 2, 2) and xy.dtype == np.float32 and v.dtype == bool
    np.testing.assert_allclose(xy[0], [[0.5 / W, 0.5 / H], [1.0, 1.0]], atol=1e-6)
    np.testing.assert_allclose(xy[1, 1], [0.5, 0.5])
    # Outside the image: not visible, clipped to the border.
    assert not v[1, 0] and xy[1, 0, 0] == 1.0
    np.testing.assert_array_equal(v, [[True, False], [False, True]])
    with pytest.raises(ValueError, match=r"\(1, T, N, 2\)"):
        _from_model_outputs(tracks[0], vis, H, W)


def test_track_round_trip_through_the_fake_model(fake_cotracker, checkpoint):
    tracker = CoTrackerTracker(checkpoint=checkpoint)
    queries = np.array([[0, 0.25, 0.5], [2, 0.5, 0.25]])
    tracks, vis = tracker.track(video(), queries)
    assert tracks.shape == (T, 2, 2) and tracks.dtype == np.float32
    assert vis.shape == (T, 2) and vis.dtype == bool
    # At its query frame every point is where it was asked for, then moves 1 px / frame.
    np.testing.assert_allclose(tracks[0, 0], [0.25, 0.5], atol=1e-6)
    np.testing.assert_allclose(tracks[2, 1], [0.5, 0.25], atol=1e-6)
    np.testing.assert_allclose(tracks[4, 0, 0] - tracks[0, 0, 0], 4 / W, atol=1e-6)
    np.testing.assert_array_equal(vis[:, 1], [False, False, True, True, True])
    model = tracker._model
    assert isinstance(model, FakePredictor) and model.checkpoint == checkpoint
    assert model.calls == [((1, T, 3, H, W), (1, 2, 3), True)]
    tracker.track(video(), queries)
    assert tracker._model is model  # loaded once

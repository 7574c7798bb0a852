"""OpenCV pyramidal Lucas-Kanade point tracker with a forward-backward consistency check.

For real videos where no simulator ground truth exists. Each query is tracked from its own
frame t_q forward to the last frame and backward to frame 0. One step from frame `prev` to
frame `k` (k = prev + 1 going forward, prev - 1 going backward):

1. chain: LK from `prev` to `k` with the full pyramid, starting at the point's position in
   `prev` (large motions are caught by the coarse pyramid levels);
2. forward-backward check: LK from `k` back to `prev`; the round trip must land within
   `fb_threshold_px` of where it started (Kalal et al. 2010);
3. anchor (strategy "anchor"): refine the chained estimate against the template at the query
   frame t_q (LK from t_q to k, initial flow = the chained estimate, a shallow pyramid), so
   errors do not accumulate step after step; the refinement must stay within
   `fb_threshold_px` of the chained estimate, otherwise the query-frame template no longer
   matches; optionally (`max_template_error`) the mean absolute gray-level difference between
   the query-frame template and the tracked patch must stay small too.

A point is lost, for the rest of that direction, where LK's status is 0, a check fails, or it
leaves the image; a lost point keeps its last tracked position with visibility False.

Measured on the synthetic test video (tests/test_lk.py: a smoothed-noise square moving
(0.75, 0.5) px/frame over a static smoothed-noise background, 128 px, gray-level noise), 49
points on the square, error over all frames but the query frame: over 24 frames, median / mean /
max 0.020 / 0.021 / 0.069 px anchored against 0.021 / 0.022 / 0.073 px chained; over 48 frames,
last-frame median 0.013 px anchored against 0.019 px chained (chaining drifts, anchoring does
not). Hence "anchor" by default. Anchoring without the chained step (template matched from
t_q to k, the previous estimate as initial flow) ended 17 px off after 23 frames at maxLevel=3
(OpenCV ignored the initial flow, see `refine_level`), and at maxLevel=0-1 it lost points on
fast motion (4.5 px/frame) that the chained guess keeps.
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np

from anytraj.tracking.base import TrackContext, Tracker, check_track_inputs, register_tracker

STRATEGIES = ("anchor", "chain")


@register_tracker("lk")
class LucasKanadeTracker(Tracker):
    """Pyramidal Lucas-Kanade (`cv2.calcOpticalFlowPyrLK`) with a forward-backward check.

    Args:
        win_size: LK window side in pixels (odd).
        max_level: pyramid levels above the full image for the chained step (0 = no pyramid).
        fb_threshold_px: largest forward-backward (and anchor-refinement) disagreement, in
            pixels of the input video, for a point to stay visible.
        strategy: "anchor" (chain, then refine against the query-frame template) or "chain"
            (frame-to-frame only; for videos whose appearance changes a lot over time).
        refine_level: pyramid levels for the anchored refinement. Kept shallow on purpose:
            OpenCV 5.1 ignores OPTFLOW_USE_INITIAL_FLOW when the top pyramid level is barely
            larger than the window (maxLevel=3 with a 15 px window at 128 px returned the same
            result with and without the initial flow), and the refinement only corrects a
            sub-pixel residual anyway.
        max_template_error: if set (strategy "anchor" only), also lose a point once the mean
            absolute gray-level difference between its query-frame template and its tracked
            window exceeds this. Off by default: the forward-backward check alone does not see
            a point being covered by a surface that moves coherently (the round trip agrees),
            but an absolute gray-level threshold depends on the video's contrast and lighting.
            On the synthetic test video matching windows stay below 2.3, and 6 catches a
            background point being covered by the moving square.
        max_iters, eps: LK termination criteria per pyramid level.
        min_eig_threshold: LK's texture test; windows flatter than this get status 0.
    """

    def __init__(
        self,
        win_size: int = 15,
        max_level: int = 3,
        fb_threshold_px: float = 1.0,
        strategy: str = "anchor",
        refine_level: int = 1,
        max_template_error: float | None = None,
        max_iters: int = 30,
        eps: float = 0.01,
        min_eig_threshold: float = 1e-4,
    ) -> None:
        if strategy not in STRATEGIES:
            raise ValueError(f"strategy must be one of {STRATEGIES}, got {strategy!r}")
        if win_size < 3 or win_size % 2 == 0:
            raise ValueError(f"win_size must be an odd integer >= 3, got {win_size}")
        if max_level < 0 or refine_level < 0:
            raise ValueError(f"pyramid levels must be >= 0, got {max_level}, {refine_level}")
        if fb_threshold_px <= 0:
            raise ValueError(f"fb_threshold_px must be positive, got {fb_threshold_px}")
        if max_template_error is not None and strategy != "anchor":
            raise ValueError("max_template_error needs strategy='anchor' (it checks the anchor)")
        self.win_size = int(win_size)
        self.max_level = int(max_level)
        self.fb_threshold_px = float(fb_threshold_px)
        self.strategy = strategy
        self.refine_level = int(refine_level)
        self.max_template_error = None if max_template_error is None else float(max_template_error)
        self.max_iters = int(max_iters)
        self.eps = float(eps)
        self.min_eig_threshold = float(min_eig_threshold)

    def params(self) -> dict[str, Any]:
        return {
            "win_size": self.win_size,
            "max_level": self.max_level,
            "fb_threshold_px": self.fb_threshold_px,
            "strategy": self.strategy,
            "refine_level": self.refine_level,
            "max_template_error": self.max_template_error,
            "max_iters": self.max_iters,
            "eps": self.eps,
            "min_eig_threshold": self.min_eig_threshold,
        }

    def track(
        self, video: np.ndarray, queries: np.ndarray, context: TrackContext | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """(T, H, W, 3) uint8 video, (N, 3) (t, x, y) queries -> (T, N, 2) tracks, (T, N) vis."""
        video, queries = check_track_inputs(video, queries, where=context.source if context else "")
        T, H, W, _ = video.shape
        N = queries.shape[0]
        gray = [cv2.cvtColor(frame, cv2.COLOR_RGB2GRAY) for frame in video]
        # Normalized -> OpenCV pixel coordinates, where pixel i's centre is at i (not i + 0.5).
        start_px = queries[:, 1:] * np.array([W, H]) - 0.5  # (N, 2)
        query_t = queries[:, 0].astype(int)  # (N,)

        tracks_px = np.zeros((T, N, 2), dtype=np.float32)
        vis = np.zeros((T, N), dtype=bool)
        for t0 in np.unique(query_t):
            idx = np.flatnonzero(query_t == t0)
            tracks_px[t0, idx] = start_px[idx]
            vis[t0, idx] = True  # a query is visible at its own frame by definition
            for frames in (list(range(t0 + 1, T)), list(range(t0 - 1, -1, -1))):  # forward, backward
                if not frames:
                    continue
                pos, alive = self._track_direction(gray, t0, frames, start_px[idx])
                tracks_px[np.ix_(frames, idx)] = pos
                vis[np.ix_(frames, idx)] = alive

        tracks = (tracks_px + 0.5) / np.array([W, H], dtype=np.float32)
        return tracks.astype(np.float32), vis

    def _track_direction(
        self, gray: list[np.ndarray], t0: int, frames: list[int], start: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Track (M, 2) pixel points from frame t0 through `frames` -> (F, M, 2), (F, M) alive."""
        H, W = gray[0].shape
        anchor = start.astype(np.float32)  # (M, 2) positions at the query frame
        pos = anchor.copy()  # (M, 2) last good position of every point
        alive = np.ones(len(start), dtype=bool)
        out_pos = np.empty((len(frames), len(start), 2), dtype=np.float32)
        out_alive = np.empty((len(frames), len(start)), dtype=bool)
        prev = t0
        for i, k in enumerate(frames):
            live = np.flatnonzero(alive)
            if live.size:
                new, ok = self._step(gray, t0, prev, k, anchor[live], pos[live])
                ok &= np.all((new >= -0.5) & (new <= np.array([W - 0.5, H - 0.5])), axis=1)
                pos[live[ok]] = new[ok]  # lost points keep their last good position
                alive[live[~ok]] = False
            out_pos[i], out_alive[i] = pos, alive
            prev = k
        return out_pos, out_alive

    def _step(
        self,
        gray: list[np.ndarray],
        t0: int,
        prev: int,
        k: int,
        anchor: np.ndarray,
        current: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray]:
        """One step prev -> k for (M, 2) points -> new (M, 2) positions, (M,) ok flags."""
        p_prev = np.ascontiguousarray(current, dtype=np.float32).reshape(-1, 1, 2)
        guess, st_fwd, _ = self._lk(gray[prev], gray[k], p_prev, None, self.max_level)
        back, st_bwd, _ = self._lk(gray[k], gray[prev], guess, None, self.max_level)
        fb_error = np.linalg.norm(back - p_prev, axis=-1).ravel()  # (M,)
        ok = (st_fwd.ravel() == 1) & (st_bwd.ravel() == 1) & (fb_error <= self.fb_threshold_px)
        new = guess.reshape(-1, 2)
        if self.strategy == "anchor":
            p_anchor = np.ascontiguousarray(anchor, dtype=np.float32).reshape(-1, 1, 2)
            refined, st_ref, err = self._lk(gray[t0], gray[k], p_anchor, guess, self.refine_level)
            refined = refined.reshape(-1, 2)
            shift = np.linalg.norm(refined - new, axis=-1)  # (M,) template vs chain disagreement
            ok &= (st_ref.ravel() == 1) & (shift <= self.fb_threshold_px)
            if self.max_template_error is not None:
                ok &= err.ravel() <= self.max_template_error  # mean |template - window|
            new = refined
        ok &= np.all(np.isfinite(new), axis=1)
        return new, ok

    def _lk(
        self,
        img0: np.ndarray,
        img1: np.ndarray,
        pts: np.ndarray,
        initial: np.ndarray | None,
        max_level: int,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """cv2.calcOpticalFlowPyrLK on (M, 1, 2) float32 points; `initial` is the start guess."""
        flags = 0
        next_pts = None
        if initial is not None:
            flags = cv2.OPTFLOW_USE_INITIAL_FLOW
            next_pts = initial.copy()  # OpenCV writes its result into this array
        return cv2.calcOpticalFlowPyrLK(
            img0,
            img1,
            pts,
            next_pts,
            winSize=(self.win_size, self.win_size),
            maxLevel=max_level,
            criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, self.max_iters, self.eps),
            flags=flags,
            minEigThreshold=self.min_eig_threshold,
        )

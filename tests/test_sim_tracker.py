"""The exact simulator tracker against analytic motion, an independent ray cast, and bad input."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from anytraj.data.format import Dataset
from anytraj.envs.mujoco_views import MujocoViews
from anytraj.tracking.base import TrackContext
from anytraj.tracking.registry import make_tracker
from anytraj.tracking.sim import track_in_scene

# A box slides along x under a fixed top-down camera; a floating roof hides it mid-way.
SCENE_XML = """
<mujoco>
  <visual><global offwidth="256" offheight="256"/></visual>
  <asset>
    <texture name="grid" type="2d" builtin="checker" width="64" height="64" rgb1=".2 .3 .4" rgb2=".6 .6 .6"/>
    <material name="grid" texture="grid" texrepeat="8 8"/>
  </asset>
  <worldbody>
    <camera name="top" pos="0 0 2" xyaxes="1 0 0 0 1 0" fovy="60"/>
    <geom name="floor" type="plane" size="1 1 .1" material="grid"/>
    <geom name="roof" type="box" pos="0 0 1.0" size=".06 .3 .01" rgba=".9 .9 .1 1"/>
    <body name="slider" pos="0 0 .1">
      <joint name="x" type="slide" axis="1 0 0"/>
      <geom type="box" size=".08 .08 .05" rgba=".8 .2 .2 1"/>
    </body>
  </worldbody>
</mujoco>
"""
SIZE = 128
FOVY = 60.0
CAM_HEIGHT = 2.0


def _scene_and_states(xs: np.ndarray) -> tuple[MujocoViews, np.ndarray]:
    model = mujoco.MjModel.from_xml_string(SCENE_XML)
    data = mujoco.MjData(model)
    scene = MujocoViews(model, data, {"top": "top"}, SIZE, SIZE)
    states = []
    for x in xs:
        data.qpos[0] = x
        mujoco.mj_forward(model, data)
        states.append(scene.get_state())
    return scene, np.stack(states)


def _analytic_pixels(points: np.ndarray) -> np.ndarray:
    """Top-down pinhole at height 2 m, image x = world x, image y = -world y."""
    f = 0.5 * SIZE / np.tan(np.deg2rad(FOVY) / 2)
    depth = CAM_HEIGHT - points[:, 2]
    return np.stack([SIZE / 2 + f * points[:, 0] / depth, SIZE / 2 - f * points[:, 1] / depth], axis=1)


def _pixel_queries(pixels: np.ndarray, t: int = 0) -> np.ndarray:
    return np.concatenate([np.full((len(pixels), 1), t), (pixels + 0.5) / SIZE], axis=1)


def test_box_points_follow_analytic_motion_and_background_stays_put():
    xs = np.linspace(-0.4, -0.2, 9)
    scene, states = _scene_and_states(xs)
    # Box top is at z = 0.15; at x = -0.4 it covers pixels around u ~ 64 + 110.85 * -0.4 / 1.85.
    top = np.array([[-0.4 + dx, dy, 0.15] for dx in (-0.04, 0.0, 0.04) for dy in (-0.04, 0.04)])
    box_px = np.floor(_analytic_pixels(top)).astype(int)
    floor_px = np.array([[10, 10], [120, 15], [100, 110]])
    queries = _pixel_queries(np.concatenate([box_px, floor_px]))
    tracks, vis = track_in_scene(scene, "top", states, queries)
    assert tracks.shape == (9, 9, 2) and vis.dtype == bool

    # Analytic: the lifted box point moves by exactly (x_t - x_0) along world x.
    f = 0.5 * SIZE / np.tan(np.deg2rad(FOVY) / 2)
    lifted = np.stack(
        [(box_px[:, 0] + 0.5 - 64) * 1.85 / f, -(box_px[:, 1] + 0.5 - 64) * 1.85 / f, np.full(6, 0.15)], 1
    )
    for t, x in enumerate(xs):
        expected = _analytic_pixels(lifted + [x - xs[0], 0, 0]) / SIZE
        np.testing.assert_allclose(tracks[t, :6], expected, atol=1e-6)
    assert vis[:, :6].all()
    np.testing.assert_array_equal(tracks[:, 6:], np.broadcast_to(tracks[0, 6:], tracks[:, 6:].shape))
    assert vis[:, 6:].all()


def test_visibility_turns_off_under_the_roof_and_back_on_after():
    xs = np.linspace(-0.3, 0.3, 25)
    scene, states = _scene_and_states(xs)
    centre_px = np.floor(_analytic_pixels(np.array([[-0.3, 0.0, 0.15]]))).astype(int)
    _, vis = track_in_scene(scene, "top", states, _pixel_queries(centre_px))
    # Seen from 2 m up, the roof (half-width 0.06 m, 0.99 m from the camera) hides the point
    # (1.85 m from the camera) while |x| < 0.06 * 1.85 / 0.99 = 0.112 m.
    assert not vis[np.abs(xs) < 0.105, 0].any()
    assert vis[np.abs(xs) > 0.12, 0].all()
    assert vis[0, 0] and vis[-1, 0]  # visible again after passing under


def test_metaworld_tracks_agree_with_independent_ray_casts(tiny_dataset):
    """Lift queries with mujoco.mj_ray (exact, sub-pixel) instead of rendered depth, move them
    with MuJoCo's body poses and project with MuJoCo's own camera: <= 0.5 px from `sim`."""
    with Dataset(tiny_dataset) as ds:
        episode = ds.episode(ds.demo_names[0])
    video = episode.obs["agentview_rgb"]
    T, H, W = video.shape[:3]
    grid = (np.stack(np.meshgrid(np.arange(4, W, 8), np.arange(4, H, 8)), -1).reshape(-1, 2) + 0.5) / [W, H]
    queries = np.concatenate([np.zeros((len(grid), 1)), grid], axis=1)
    tracker = make_tracker("sim")
    context = TrackContext(view="agentview", episode=episode, source="tiny demo_0")
    tracks, vis = tracker.track(video, queries, context)

    env = tracker._scene_for(context)
    model, data = env.model, env.data
    cam = model.camera("corner2").id
    f = 0.5 * H / np.tan(np.deg2rad(model.cam_fovy[cam]) / 2)
    geomgroup = np.array([1, 1, 1, 0, 0, 0], dtype=np.uint8)  # the groups MuJoCo renders by default

    def ray(u: float, v: float) -> tuple[np.ndarray, int]:
        # Upright image = MuJoCo image rotated by 180 degrees: mirror back into MuJoCo's camera.
        xm, ym = (W - u) - W / 2, (H - v) - H / 2
        direction = data.cam_xmat[cam].reshape(3, 3) @ np.array([xm / f, -ym / f, -1.0])
        geom = np.array([-1], dtype=np.int32)
        dist = mujoco.mj_ray(model, data, data.cam_xpos[cam], direction, geomgroup, 1, -1, geom)
        return data.cam_xpos[cam] + dist * direction, int(geom[0])

    def to_pixel(p: np.ndarray) -> np.ndarray:
        pc = data.cam_xmat[cam].reshape(3, 3).T @ (p - data.cam_xpos[cam])
        return np.array([W - (W / 2 + f * pc[0] / -pc[2]), H - (H / 2 - f * pc[1] / -pc[2])])

    env.set_state(episode.states[0])
    anchors = []
    for x, y in grid * [W, H]:
        point, geom = ray(x, y)
        body = model.geom_bodyid[geom] if geom >= 0 else 0
        R, p = data.xmat[body].reshape(3, 3).copy(), data.xpos[body].copy()
        anchors.append((body, R.T @ (point - p)))
    errors, seg_agree, seg_total = [], 0, 0
    for t in range(0, T, 5):
        env.set_state(episode.states[t])
        seg = env.render_segmentation("agentview")
        for n, (body, local) in enumerate(anchors):
            if not vis[t, n]:
                continue
            expected = to_pixel(data.xmat[body].reshape(3, 3) @ local + data.xpos[body])
            errors.append(np.abs(expected - tracks[t, n] * [W, H]).max())
            if body != 0:
                px = np.clip(np.floor(tracks[t, n] * [W, H]).astype(int), 0, [W - 1, H - 1])
                seg_total += 1
                seg_agree += seg[px[1], px[0]] == body
    errors = np.array(errors)
    assert len(errors) > 100
    assert np.quantile(errors, 0.99) <= 0.5, f"99th percentile {np.quantile(errors, 0.99):.3f} px"
    assert seg_total > 20 and seg_agree / seg_total >= 0.9


def test_bad_input_gives_clear_errors(tiny_dataset):
    with Dataset(tiny_dataset) as ds:
        episode = ds.episode(ds.demo_names[0])
    video = episode.obs["agentview_rgb"]
    tracker = make_tracker("sim")
    context = TrackContext(view="agentview", episode=episode, source="tiny demo_0")
    with pytest.raises(ValueError, match="outside the image"):
        tracker.track(video, np.array([[0, 1.5, 0.5]]), context)
    with pytest.raises(ValueError, match="video has 3 frames but the episode has"):
        tracker.track(video[:3], np.array([[0, 0.5, 0.5]]), context)
    with pytest.raises(ValueError, match="stored simulator state"):
        tracker.track(video, np.array([[0, 0.5, 0.5]]), TrackContext(view="agentview", source="plain.mp4"))
    episode.states = None
    with pytest.raises(ValueError, match="no states"):
        tracker.track(video, np.array([[0, 0.5, 0.5]]), context)


def test_episode_of_an_unregistered_simulator_names_the_registered_ones(tiny_dataset):
    with Dataset(tiny_dataset) as ds:
        episode = ds.episode(ds.demo_names[0])
    episode.sim_attrs = {**episode.sim_attrs, "simulator": "gazebo"}
    context = TrackContext(view="agentview", episode=episode, source="tiny demo_0")
    with pytest.raises(ValueError, match=r"unknown env 'gazebo'; registered envs: .*metaworld"):
        make_tracker("sim").track(episode.obs["agentview_rgb"], np.array([[0, 0.5, 0.5]]), context)

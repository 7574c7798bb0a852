"""The exact simulator tracker against analytic motion, silhouettes, occluder edges, sites, an
independent ray cast, the renders themselves, and bad input."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from anytraj.data.format import Dataset
from anytraj.envs.camera import unproject
from anytraj.envs.mujoco_views import MujocoViews
from anytraj.tracking.base import TrackContext
from anytraj.tracking.registry import make_tracker
from anytraj.tracking.sim import SimTrackerParams, track_in_scene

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


def _scene_and_states(xs: np.ndarray, xml: str = SCENE_XML) -> tuple[MujocoViews, np.ndarray]:
    model = mujoco.MjModel.from_xml_string(xml)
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


def _focal() -> float:
    return 0.5 * SIZE / np.tan(np.deg2rad(FOVY) / 2)


def test_queries_a_tenth_of_a_pixel_either_side_of_a_silhouette_land_on_the_surface_they_show():
    xs = np.array([-0.4, -0.2])
    scene, states = _scene_and_states(xs)
    # The box's left top edge (x = -0.48 at z = 0.15; its left face turns away from the camera)
    # is at u = 35.24, inside pixel 35, whose centre shows the box.
    edge_u = SIZE / 2 + _focal() * (xs[0] - 0.08) / 1.85
    assert 35.0 < edge_u < 35.5
    queries = np.array([[0, (edge_u - 0.1) / SIZE, 0.5], [0, (edge_u + 0.1) / SIZE, 0.5]])
    tracks, vis = track_in_scene(scene, "top", states, queries)
    moved = (tracks[1] - tracks[0])[:, 0] * SIZE  # px along u
    assert abs(moved[0]) < 1e-6  # the floor stays put
    np.testing.assert_allclose(moved[1], _focal() * (xs[1] - xs[0]) / 1.85, atol=1e-6)  # the box moves
    assert vis.all()
    # The pixel geometry puts both on the box: the pixel's centre shows it.
    pixel_tracks, _ = track_in_scene(scene, "top", states, queries, SimTrackerParams(geometry="pixel"))
    assert abs((pixel_tracks[1] - pixel_tracks[0])[0, 0] * SIZE) > 5


def test_a_point_a_fifth_of_a_pixel_behind_an_occluder_edge_is_hidden_and_one_outside_is_seen():
    # The box top's centre hides under the roof (top face 0.99 m from the camera, half-width 0.06 m)
    # while x < 0.06 * 1.85 / 0.99; 0.2 px in the image is 0.2 * 1.85 / f in x.
    threshold, margin = 0.06 * 1.85 / 0.99, 0.2 * 1.85 / _focal()
    xs = np.array([-0.3, threshold - margin, threshold + margin])
    scene, states = _scene_and_states(xs)
    query = np.concatenate([[[0.0]], _analytic_pixels(np.array([[-0.3, 0.0, 0.15]])) / SIZE], axis=1)
    _, vis = track_in_scene(scene, "top", states, query)
    assert vis[:, 0].tolist() == [True, False, True]
    _, pixel_vis = track_in_scene(scene, "top", states, query, SimTrackerParams(geometry="pixel"))
    assert pixel_vis[1, 0]  # the 4 pixel centres around it: some show the box, so it stays "visible"


SITE_XML = SCENE_XML.replace(
    '<geom type="box" size=".08 .08 .05" rgba=".8 .2 .2 1"/>',
    '<geom type="box" size=".08 .08 .05" rgba=".8 .2 .2 1"/>'
    '<site name="marker" pos=".04 0 .06" size=".015" rgba="0 1 0 1"/>'
    '<site name="hidden" pos="-.04 0 .06" size=".015" rgba="0 1 0 0"/>',
)


def test_a_visible_site_carries_its_points_and_a_transparent_one_lets_rays_through():
    xs = np.array([-0.5, -0.3])  # clear of the roof
    scene, states = _scene_and_states(xs, SITE_XML)
    # Marker top at z = 0.1 + 0.06 + 0.015 (1.825 m from the camera); without the site, the box top at 0.15 (1.85 m).
    tops = np.array([[-0.5 + 0.04, 0.0, 0.175], [-0.5 - 0.04, 0.0, 0.15]])
    queries = np.concatenate([np.zeros((2, 1)), _analytic_pixels(tops) / SIZE], axis=1)
    tracks, vis = track_in_scene(scene, "top", states, queries)
    moved = (tracks[1] - tracks[0])[:, 0] * SIZE
    np.testing.assert_allclose(moved, _focal() * 0.2 / np.array([1.825, 1.85]), atol=1e-6)
    assert vis.all()


def test_ray_casts_agree_with_the_rendered_depth_also_from_inside_a_geom():
    # A camera inside a hollow-looking sphere: the renderer culls the sphere's inside, so must the rays.
    xml = SCENE_XML.replace(
        '<camera name="top" pos="0 0 2" xyaxes="1 0 0 0 1 0" fovy="60"/>',
        '<camera name="top" pos="0 0 2" xyaxes="1 0 0 0 1 0" fovy="60"/>'
        '<geom name="shell" type="sphere" pos="0 0 2" size=".05" rgba=".1 .9 .1 1"/>',
    )
    xs = np.array([-0.3])
    scene, _ = _scene_and_states(xs, xml)
    uv = np.stack(np.meshgrid(np.arange(SIZE) + 0.5, np.arange(SIZE) + 0.5), -1).reshape(-1, 2)
    pose = scene.camera_extrinsics("top")
    dist, body = scene.cast_rays(
        "top", unproject(uv, np.ones(len(uv)), scene.camera_intrinsics("top"), pose) - pose[:3, 3]
    )
    depth = scene.render_depth("top").reshape(-1)
    dist = np.where(np.isfinite(dist), dist, scene.clip_depths()[1])  # past the floor's edge: the far plane
    assert np.mean(np.abs(dist - depth) < 1e-3 + 1e-4 * depth) > 0.995  # float32 depth at the far plane
    assert np.mean(body == scene.render_segmentation("top").reshape(-1)) > 0.995


def test_metaworld_ray_casts_agree_with_the_renders_in_both_views(tiny_dataset):
    """Geom groups, Meta-World's visible goal site and the wrist camera's near clipping plane as the
    renderer has them: the rays' depth and body at pixel centres match the renders' nearly everywhere
    (what differs: pixels right at a mesh's silhouette)."""
    with Dataset(tiny_dataset) as ds:
        episode = ds.episode(ds.demo_names[0])
    env = make_tracker("sim")._scene_for(TrackContext(view="agentview", episode=episode, source="tiny demo_0"))
    H, W = env.height, env.width
    uv = np.stack(np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5), -1).reshape(-1, 2)
    for view in ("agentview", "eye_in_hand"):
        for t in (0, len(episode.states) - 1):
            env.set_state(episode.states[t])
            pose = env.camera_extrinsics(view)
            directions = unproject(uv, np.ones(len(uv)), env.camera_intrinsics(view), pose) - pose[:3, 3]
            dist, body = env.cast_rays(view, directions)
            depth = env.render_depth(view).reshape(-1)
            agree = np.abs(np.where(np.isfinite(dist), dist, depth) - depth) < 1e-3
            assert agree.mean() > 0.995, f"{view} frame {t}: {agree.mean():.4f}"
            assert np.mean(body == env.render_segmentation(view).reshape(-1)) > 0.995


def test_unknown_geometry_is_named():
    with pytest.raises(ValueError, match=r"geometry must be one of \('ray', 'pixel'\), got 'mesh'"):
        make_tracker("sim", geometry="mesh")


def test_metaworld_tracks_agree_with_independent_ray_casts(tiny_dataset):
    """Lift random sub-pixel queries (silhouettes included) with mujoco.mj_ray, move them with MuJoCo's
    body poses, project them with MuJoCo's own camera and test their visibility with another mj_ray:
    `sim` agrees to 1e-4 px, and on visibility nearly everywhere."""
    with Dataset(tiny_dataset) as ds:
        episode = ds.episode(ds.demo_names[0])
    video = episode.obs["agentview_rgb"]
    T, H, W = video.shape[:3]
    grid = np.random.default_rng(0).uniform(0, 1, (300, 2))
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
        far = 50.0  # nothing there: a far background point
        return data.cam_xpos[cam] + (dist if dist >= 0 else far) * direction, int(geom[0])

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
    errors, vis_agree, seen = [], [], 0
    for t in range(0, T, 5):
        env.set_state(episode.states[t])
        for n, (body, local) in enumerate(anchors):
            world = data.xmat[body].reshape(3, 3) @ local + data.xpos[body]
            expected = to_pixel(world)
            geom = np.array([-1], dtype=np.int32)
            hit = mujoco.mj_ray(model, data, data.cam_xpos[cam], world - data.cam_xpos[cam], geomgroup, 1, -1, geom)
            inside = np.all((expected >= 0) & (expected <= [W, H]))
            expected_vis = bool(inside and (hit < 0 or hit >= 1 - 1e-6))
            vis_agree.append(expected_vis == vis[t, n])
            if expected_vis and vis[t, n]:
                seen += 1
                errors.append(np.abs(expected - tracks[t, n] * [W, H]).max())
    errors = np.array(errors)
    assert seen > 1000
    # The tracker also sees Meta-World's visible sites (the goal marker, the finger-tip markers), which
    # mj_ray does not: the few queries on them attach elsewhere here.
    print(f"sim vs independent ray casts: {seen} visible point-frames, error p99 {np.quantile(errors, 0.99):.2e} "
          f"max {errors.max():.2e} px, visibility agrees on {np.mean(vis_agree):.4f}")  # fmt: skip
    assert errors.max() <= 1e-4, f"max {errors.max():.2e} px"
    assert np.mean(vis_agree) >= 0.995, f"visibility agrees on {np.mean(vis_agree):.4f}"


def test_episodes_tracked_in_turn_never_share_poses_even_without_a_source(tiny_dataset):
    with Dataset(tiny_dataset) as ds:
        first, second = (ds.episode(name) for name in ds.demo_names[:2])
    queries = np.array([[0, 0.3, 0.6], [0, 0.7, 0.4]])
    reused = make_tracker("sim")
    for episode in (first, second, first):
        video = episode.obs["agentview_rgb"]
        got = reused.track(video, queries, TrackContext(view="agentview", episode=episode))  # source ""
        fresh = make_tracker("sim").track(video, queries, TrackContext(view="agentview", episode=episode))
        np.testing.assert_array_equal(got[0], fresh[0])
        np.testing.assert_array_equal(got[1], fresh[1])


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

"""The LIBERO env (envs/libero): registration, official initial states, determinism, re-render, and the
whole user path on LIBERO-format files that the test writes by stepping the env as LIBERO's
`scripts/create_dataset.py` does: import-libero, annotate --tracker sim (checked against ray casts),
the benchmark end to end on one task. Skipped when LIBERO is not installed (`make libero`)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import h5py
import mujoco
import numpy as np
import pytest

from anytraj.cli import main
from anytraj.data.format import Dataset
from anytraj.data.tracks_sidecar import TrackSidecar
from anytraj.envs import env_from_episode, env_spec, make, resolve_tasks
from anytraj.envs.collect import EVAL_STREAM, episode_seed
from anytraj.envs.libero.env import LiberoEnv, load_initial_states, relocate_asset_paths
from anytraj.envs.libero.package import LiberoNotInstalledError, assets_dir
from anytraj.interop.libero import LiberoImportConfig, import_libero
from anytraj.tracking.annotate import AnnotateConfig, annotate
from anytraj.tracking.base import TrackContext
from anytraj.tracking.registry import make_tracker
from anytraj.tracking.sampling import SamplingConfig

try:
    assets_dir()
except LiberoNotInstalledError as error:
    if os.environ.get("ANYTRAJ_REQUIRE_LIBERO"):  # `make test` installs LIBERO: there a skip would hide a failure
        raise
    pytest.skip(f"LIBERO is not installed: {error}", allow_module_level=True)

TASK = "open_the_middle_drawer_of_the_cabinet"  # libero_goal's first task
FAKE_ROOT = "/home/someone/LIBERO/libero/libero/assets"  # where the recording machine kept LIBERO's assets


@pytest.fixture(scope="module")
def env():
    env = make("libero", TASK)
    yield env
    env.close()


def test_registered_suites_tasks_and_budgets():
    spec = env_spec("libero")
    sizes = {suite: len(resolve_tasks(suite, env_name="libero")) for suite in spec.suites}
    assert sizes == {"libero_spatial": 10, "libero_object": 10, "libero_goal": 10, "libero_10": 10, "libero_90": 90}
    assert spec.default_suite == "libero_goal" and spec.instructions[TASK] == "open the middle layer of the drawer"
    # evaluation episode e starts from official initial state e, whatever the evaluation seed
    assert [episode_seed(s, TASK, e, stream=EVAL_STREAM, env_name="libero") for s in (0, 1) for e in (0, 7)] == [
        0, 7, 0, 7]  # fmt: skip


def test_reset_restores_the_official_initial_state_deterministically(env):
    init = load_initial_states(TASK)
    assert init.shape == (50, 1 + env.model.nq + env.model.nv)
    obs, info = env.reset(seed=53)
    assert info["init_state"] == 3 and env.max_steps == 300  # libero_goal's budget
    # objects start where the official state puts them (in the 5 settling steps some drop onto their
    # support: 7 cm for this task's state 3, which holds an object above the table)
    qpos = env.get_state()[1 : 1 + env.model.nq]
    robot = np.arange(9)  # the arm's 7 joints and the 2 fingers come first in LIBERO's qpos
    assert np.abs(np.delete(qpos, robot) - np.delete(init[3, 1 : 1 + env.model.nq], robot)).max() < 0.1
    again, _ = env.reset(seed=53)
    assert all(np.array_equal(obs[k], again[k]) for k in obs)
    other, _ = env.reset(seed=4)
    assert not np.array_equal(obs["agentview_rgb"], other["agentview_rgb"])
    assert {k: v.shape for k, v in obs.items()} == {
        "agentview_rgb": (128, 128, 3), "eye_in_hand_rgb": (128, 128, 3), "gripper_states": (2,),
        "joint_states": (7,), "ee_pos": (3,), "ee_ori": (3,), "ee_states": (6,), "robot_states": (9,)}  # fmt: skip
    assert env.observation_space.contains(obs)


def test_a_stored_state_rerenders_pixel_for_pixel_in_a_rebuilt_scene(env, tmp_path):
    path = tmp_path / f"{TASK}_demo.hdf5"
    frames = write_libero_task(env, path, demos=1, steps=6)
    out = tmp_path / "goal.h5"
    import_libero(tmp_path, out, LiberoImportConfig(labeled_per_task=1), progress=False)
    with Dataset(out) as ds:
        episode = ds.episode("demo_0")
    rebuilt = env_from_episode(episode)  # from the demo's model XML, its asset paths moved to this machine
    try:
        assert isinstance(rebuilt, LiberoEnv)
        for t in range(episode.length):
            rebuilt.set_state(episode.states[t])
            for view in ("agentview", "eye_in_hand"):
                np.testing.assert_array_equal(episode.obs[f"{view}_rgb"][t], frames[0][view][t + 1])
                # The XML holds the model rounded (MuJoCo's mj_saveLastXML, which LIBERO's recordings used
                # too; body poses differ by ~5e-7): measured here, up to 0.6 % of the pixels differ, at edges.
                differ = np.any(rebuilt.render(view) != episode.obs[f"{view}_rgb"][t], axis=-1)
                assert differ.mean() < 0.01, f"{view} t={t}: {differ.mean():.2%} of the pixels differ"
        # A scene saved by the env itself (scene arrays + state, what `collect` stores) comes back exactly
        # in a model built from the task's BDDL file, after another episode's reset.
        env.reset(seed=2)
        obs, *_ = env.step(np.full(7, 0.5))
        (arrays, _), state = env.scene(), env.get_state()
        env.reset(seed=9)
        env.restore_scene(arrays)
        env.set_state(state)
        for view in ("agentview", "eye_in_hand"):
            np.testing.assert_array_equal(env.render(view), obs[f"{view}_rgb"], err_msg=view)
    finally:
        rebuilt.close()


def test_relocating_asset_paths_names_files_that_exist():
    xml = (f'<mujoco><asset><mesh file="{FAKE_ROOT}/stable_scanned_objects/plate/visual/model_vis.msh"/>'
           '<texture file="/opt/conda/lib/python3.8/site-packages/robosuite/models/assets/textures/steel-brushed.png"/>'
           '</asset></mujoco>')  # fmt: skip
    files = [
        line.split('file="')[1].split('"')[0] for line in relocate_asset_paths(xml).split("<")[1:] if "file=" in line
    ]
    assert len(files) == 2 and all(Path(f).is_file() for f in files), files


def _pinhole(point: np.ndarray, K: np.ndarray, camera_to_world: np.ndarray) -> np.ndarray:
    cam = camera_to_world[:3, :3].T @ (point - camera_to_world[:3, 3])
    return np.array([K[0, 0] * cam[0] / cam[2] + K[0, 2], K[1, 1] * cam[1] / cam[2] + K[1, 2]])


@pytest.fixture(scope="module")
def imported(env, tmp_path_factory) -> Path:
    """4 demonstrations of one task, written by stepping the env, imported: 2 labeled, 2 action-free."""
    root = tmp_path_factory.mktemp("libero_goal")
    write_libero_task(env, root / f"{TASK}_demo.hdf5", demos=4, steps=14)
    out = root / "goal.h5"
    import_libero(root, out, LiberoImportConfig(suite=None, labeled_per_task=2, valid_fraction=0.5), progress=False)
    return out


@pytest.mark.e2e
def test_sim_tracks_of_an_imported_demo_agree_with_ray_casts(imported):
    """Query every pixel that shows the moving gripper at frame 0, lift it with mj_ray through the camera
    (no rendered depth), move it with the body's pose, project: the sim tracker's tracks within 1e-3 px."""
    with Dataset(imported) as ds:
        episode = ds.episode("demo_0")
    T, H, W = episode.obs["agentview_rgb"].shape[:3]
    tracker = make_tracker("sim")
    geomgroup = np.array([0, 1, 1, 0, 0, 0], dtype=np.uint8)  # what the env renders: group 0 hidden
    context = TrackContext(view="agentview", episode=episode, source="demo_0 agentview")
    env = tracker._scene_for(context)
    model, data = env.model, env.data
    env.set_state(episode.states[-1])
    end = data.xpos.copy()
    env.set_state(episode.states[0])
    seg = env.render_segmentation("agentview")
    moved = np.linalg.norm(end - data.xpos, axis=1) > 0.01
    shown = [(np.count_nonzero(seg == b), b) for b in np.unique(seg[seg >= 0]) if moved[b]]
    body = max(shown)[1]  # the moving body that covers the most pixels
    K, pose0 = env.camera_intrinsics("agentview"), env.camera_extrinsics("agentview")
    ys, xs = np.nonzero(seg == body)
    pixels, anchors = [], []
    for u, v in np.stack([xs, ys], axis=1) + 0.5:
        direction = pose0[:3, :3] @ np.array([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], 1.0])
        geom = np.array([-1], dtype=np.int32)
        dist = mujoco.mj_ray(model, data, pose0[:3, 3], direction, geomgroup, 1, -1, geom)
        if geom[0] >= 0 and model.geom_bodyid[geom[0]] == body:
            pixels.append((u, v))
            anchors.append(data.xmat[body].reshape(3, 3).T @ (pose0[:3, 3] + dist * direction - data.xpos[body]))
    assert len(pixels) >= 0.9 * len(xs) >= 10, f"rays through the pixels of body {model.body(body).name} hit it"
    queries = np.concatenate([np.zeros((len(pixels), 1)), np.asarray(pixels) / [W, H]], axis=1)
    tracks, vis = tracker.track(episode.obs["agentview_rgb"], queries, context)
    errors = []
    for t in range(T):
        env.set_state(episode.states[t])
        rotation, position = data.xmat[body].reshape(3, 3), data.xpos[body]
        pose = env.camera_extrinsics("agentview")
        expected = np.stack([_pinhole(rotation @ a + position, K, pose) for a in anchors])
        errors += list(np.abs(expected - tracks[t] * [W, H]).max(axis=1)[vis[t]])
    assert vis[0].all() and len(errors) >= T
    assert max(errors) <= 1e-3, f"max {max(errors):.2e} px"  # both ray-cast: equal up to round-off


@pytest.mark.e2e
def test_annotate_sim_gives_tracks_for_every_imported_demo(imported, tmp_path):
    cfg = AnnotateConfig(tracker="sim", sampling=SamplingConfig(grid_size=4, num_points=16))
    sidecar = annotate(imported, cfg, out=tmp_path / "goal.tracks.h5", progress=False)
    with Dataset(imported) as ds, TrackSidecar(sidecar, ds) as tracks:
        for demo in ds.demo_names:
            for view in ("agentview", "eye_in_hand"):
                points, vis = tracks.tracks(demo, view)
                assert points.shape == (ds.length(demo), 16, 2) and np.isfinite(points).all() and vis.any()


@pytest.mark.e2e
def test_the_tiny_benchmark_runs_end_to_end_on_imported_libero_data(imported, tmp_path, capsys):
    """`anytraj benchmark --dataset` on import-libero's output: the env comes from the dataset, tracks from
    the stored states (sim), ATM and BC train and are evaluated from LIBERO's initial states 0.."""
    out = tmp_path / "bench"
    args = ["benchmark", "--preset", "tiny", "--tasks", TASK, "--dataset", str(imported), "--out", str(out),
            "--methods", "atm,bc", "--seeds", "1", "--quiet"]  # fmt: skip
    assert main(args) == 0
    results = json.loads((out / "results.json").read_text())
    assert sorted(results["methods"]) == ["atm", "bc"] and results["config"]["env"] == "libero"
    evaluation = json.loads((out / "evals" / "seed0" / "atm.json").read_text())
    assert [e["seed"] for e in evaluation["episodes"]] == [0]  # episode 0 from official initial state 0
    assert "| open_the_middle_drawer_of_the_cabinet |" in capsys.readouterr().out


# -- a LIBERO demonstration file, written as LIBERO's scripts/create_dataset.py writes one --------------


def write_libero_task(env: LiberoEnv, path: Path, demos: int, steps: int) -> list[dict[str, np.ndarray]]:
    """Step the env from official initial states 0.. with smooth random actions and store what
    create_dataset.py stores: per demo `actions` (T, 7) float64, `states` (T, S) = the state *before*
    action j, `obs/*` = the observation *after* action j (images upside down, "opengl"), `robot_states`,
    `rewards`, `dones`, attrs `model_file` (the scene XML, as recorded on another machine) and
    `init_state`; data attrs `problem_info`, `env_args`, `bddl_file_name`, `macros_image_convention`.
    Returns each demo's upright frames per view, (T + 1, H, W, 3): the first is before any action."""
    rng = np.random.default_rng(0)
    recorded = []
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        problem = {"problem_name": "libero_tabletop_manipulation", "domain_name": "robosuite",
                   "language_instruction": env.instruction}  # fmt: skip
        data.attrs["problem_info"] = json.dumps(problem)
        data.attrs["env_name"] = "Libero_Tabletop_Manipulation"
        data.attrs["env_args"] = json.dumps({"type": 1, "env_name": "Libero_Tabletop_Manipulation",
                                             "problem_name": problem["problem_name"], "env_kwargs": {}})  # fmt: skip
        data.attrs["bddl_file_name"] = f"libero/libero/bddl_files/libero_goal/{TASK}.bddl"
        data.attrs["macros_image_convention"] = "opengl"
        data.attrs["tag"] = "libero-v1"
        total = 0
        for i in range(demos):
            obs, _ = env.reset(seed=i)
            xml = env._env.sim.model.get_xml().replace(str(assets_dir()), FAKE_ROOT)
            frames = {v: [obs[f"{v}_rgb"]] for v in env.views}
            states, actions, stored = [], [], []
            action = np.zeros(7)
            for _ in range(steps):
                action = np.clip(0.7 * action + 0.3 * rng.uniform(-1, 1, 7), -1, 1)
                states.append(env.get_state())
                actions.append(action.copy())
                obs, *_ = env.step(action)
                stored.append(obs)
                for v in env.views:
                    frames[v].append(obs[f"{v}_rgb"])
            recorded.append({v: np.stack(x) for v, x in frames.items()})
            demo = data.create_group(f"demo_{i}")
            grp = demo.create_group("obs")
            for view in env.views:
                grp.create_dataset(f"{view}_rgb", data=np.stack([o[f"{view}_rgb"][::-1] for o in stored]))
            for key in ("gripper_states", "joint_states", "ee_states", "ee_pos", "ee_ori"):
                grp.create_dataset(key, data=np.stack([o[key] for o in stored]).astype(np.float64))
            demo.create_dataset("actions", data=np.stack(actions))
            demo.create_dataset("states", data=np.stack(states))
            demo.create_dataset("robot_states", data=np.stack([o["robot_states"] for o in stored]).astype(np.float64))
            dones = np.zeros(steps, dtype=np.uint8)
            dones[-1] = 1
            demo.create_dataset("rewards", data=dones.copy())
            demo.create_dataset("dones", data=dones)
            demo.attrs["num_samples"] = steps
            demo.attrs["model_file"] = xml
            demo.attrs["init_state"] = states[0]
            total += steps
        data.attrs["num_demos"] = demos
        data.attrs["total"] = total
    return recorded

"""openpi-client, the real one, drives `anytraj serve`: a closed-loop Meta-World episode through
`WebsocketClientPolicy` + `ActionChunkBroker` equals `evaluate`; its episodes and API keys.

openpi-client 0.1.2 pins numpy < 2, which the project's venv cannot take: it is installed once into
its own venv (.venv-openpi at the repository root, or $ANYTRAJ_OPENPI_VENV), which later runs
reuse, and runs there as a subprocess (tests/openpi_driver.py) that the test feeds observations.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import shutil
import struct
import subprocess
import sys
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from websockets.sync.client import connect

from anytraj.client import PolicyClient, pack, unpack

pytestmark = pytest.mark.e2e  # end to end: `make test-fast` leaves these out

OPENPI_CLIENT = "openpi-client==0.1.2"
# what it imports without declaring it (typing_extensions' `override`)
OPENPI_PACKAGES = [OPENPI_CLIENT, "typing_extensions==4.16.0"]
ROOT = Path(__file__).resolve().parents[1]
DRIVER = Path(__file__).with_name("openpi_driver.py")
KEY = "s3cret-key-for-the-test"


def _pypi_reachable() -> bool:
    try:
        urllib.request.urlopen("https://pypi.org/simple/openpi-client/", timeout=10).close()
    except OSError:
        return False
    return True


@pytest.fixture(scope="session")
def openpi_python() -> Path:
    """The python of a venv holding openpi-client: made once (~30 s), then reused across runs."""
    venv = Path(os.environ.get("ANYTRAJ_OPENPI_VENV", ROOT / ".venv-openpi"))
    stamp = venv / (".installed-" + "+".join(OPENPI_PACKAGES))
    if not stamp.exists():
        building = venv.with_name(venv.name + f".building-{os.getpid()}")  # built aside, renamed when complete
        shutil.rmtree(building, ignore_errors=True)
        subprocess.run([sys.executable, "-m", "venv", str(building)], check=True)
        pip = subprocess.run([str(building / "bin" / "python"), "-m", "pip", "install", "-q", *OPENPI_PACKAGES],
                             capture_output=True, text=True)  # fmt: skip
        if pip.returncode != 0:
            shutil.rmtree(building, ignore_errors=True)
            if not _pypi_reachable():
                pytest.skip(f"PyPI is unreachable: cannot install {OPENPI_CLIENT} into {venv}")
            pytest.fail(f"pip install {' '.join(OPENPI_PACKAGES)} failed:\n{pip.stdout}\n{pip.stderr}")
        (building / stamp.name).touch()
        if venv.exists() and not stamp.exists():  # left by an interrupted or older install
            shutil.rmtree(venv, ignore_errors=True)
        try:
            building.rename(venv)  # venvs move: their scripts are not used here, only bin/python
        except OSError:  # another run finished first: use its venv
            shutil.rmtree(building, ignore_errors=True)
    return venv / "bin" / "python"


class Openpi:
    """openpi-client in its own venv, driven over pipes (see tests/openpi_driver.py)."""

    def __init__(self, python: Path) -> None:
        self.proc = subprocess.Popen([str(python), str(DRIVER)], stdin=subprocess.PIPE, stdout=subprocess.PIPE)

    def call(self, cmd: str, **fields) -> dict:
        data = pack({"cmd": cmd, **fields})
        try:
            self.proc.stdin.write(struct.pack(">I", len(data)) + data)
            self.proc.stdin.flush()
            head = self.proc.stdout.read(4)
        except BrokenPipeError:
            head = b""
        assert len(head) == 4, f"the openpi driver died (exit {self.proc.wait(30)}; its stderr is above)"
        return unpack(self.proc.stdout.read(struct.unpack(">I", head)[0]))

    def connect(self, port: int, api_key: str | None = None, action_horizon: int = 1) -> dict:
        return self.call("connect", host="127.0.0.1", port=port, api_key=api_key, action_horizon=action_horizon)

    def close(self) -> None:
        with contextlib.suppress(BrokenPipeError):
            self.proc.stdin.close()  # the driver's loop ends; its websocket closes with it
        self.proc.wait(30)


@pytest.fixture
def openpi(openpi_python):
    driver = Openpi(openpi_python)
    yield driver
    driver.close()


def _obs(metadata: dict, seed: int = 0) -> dict[str, np.ndarray]:
    """An observation that fits the served policy's spec."""
    rng = np.random.default_rng(seed)
    obs = {}
    for key, spec in metadata["observation"].items():
        shape = [d or 1 for d in spec["shape"]]
        obs[key] = rng.integers(0, 256, shape).astype(np.uint8) if spec["dtype"] == "uint8" else rng.normal(size=shape)
    return obs


@pytest.fixture(scope="module")
def bc_policy(tiny_policies):
    from anytraj.policies import load_policy

    return load_policy(tiny_policies["bc"])


# -- the openpi dialect, with raw frames (no openpi-client needed) ----------------------------------
def test_bare_observations_start_episodes_on_the_first_request_a_new_prompt_and_the_reset_flag(bc_policy):
    from anytraj.serving import serve_in_thread

    with serve_in_thread(bc_policy) as server, connect(f"ws://127.0.0.1:{server.port}", proxy=None) as ws:
        metadata = unpack(ws.recv())
        obs = _obs(metadata)
        ws.send(pack(obs))  # no prompt on a connection's first observation: no episode to act in
        error = json.loads(ws.recv())  # a text frame: openpi-client raises it, never returns it as actions
        assert error["error"] == "state" and "'prompt'" in error["message"]
        episodes = []
        for extra in [{"prompt": "reach"}, {}, {"prompt": "reach"}, {"prompt": "press"}, {"reset": True}, {}]:
            ws.send(pack({**obs, **extra}))
            reply = unpack(ws.recv())
            assert reply["actions"].shape == (1, 4) and reply["actions"].dtype == np.float32
            assert "action" not in reply  # every array of the reply has the chunk first (openpi's broker slices so)
            episodes.append((reply["episode"], reply["step"]))
        assert episodes == [(1, 0), (1, 1), (1, 2), (2, 0), (3, 0), (3, 1)]
        ws.send(pack({**obs, "reset": "yes"}))
        assert json.loads(ws.recv())["error"] == "request"


# -- the real openpi-client ------------------------------------------------------------------------
class OpenpiPolicy:
    """What `evaluation.rollout.rollout` drives, answered through openpi-client: the robot loop's
    `policy.reset()` + `obs["reset"] = True` on each episode's first observation."""

    def __init__(self, openpi: Openpi, metadata: dict) -> None:
        self.openpi, self.views, self.keys = openpi, metadata["views"], list(metadata["observation"])
        self.actions, self.replies, self.prompt, self.first = [], [], None, True

    def reset(self, instruction: str) -> None:
        self.openpi.call("reset")  # openpi's reset() reaches no server: the flag below does
        self.prompt, self.first = instruction, True

    def select_action(self, obs: dict) -> np.ndarray:
        sent = {k: obs[k] for k in self.keys} | {"prompt": self.prompt, "reset": self.first}
        answer = self.openpi.call("infer", obs=sent)
        assert answer["ok"], answer
        self.first = False
        self.replies.append(answer["result"])
        self.actions.append(answer["result"]["actions"])  # (A,): the broker's slice of the (1, A) chunk
        return self.actions[-1]

    def extras(self) -> dict:
        return {}


@pytest.mark.e2e
def test_a_closed_loop_episode_through_openpi_client_equals_evaluate(tiny_policies, openpi):
    from anytraj.envs import env_name_of, make
    from anytraj.envs.collect import EVAL_STREAM, episode_seed
    from anytraj.evaluation.rollout import EvalConfig, evaluate, rollout
    from anytraj.policies import load_policy
    from anytraj.serving import serve_in_thread
    from anytraj.training.rng import torch_threads

    cfg = EvalConfig(tasks=["reach"], episodes=1, horizon=25, seed=0)
    direct = evaluate(tiny_policies["atm"], cfg, progress=False)["episodes"][0]  # `anytraj eval`'s episode
    local = load_policy(tiny_policies["atm"])
    env_kwargs = dict(local.meta["env"]["env_kwargs"], views={v: local.meta["env"]["env_kwargs"]["views"][v]
                                                              for v in local.views}, max_steps=cfg.horizon)  # fmt: skip
    env = make(env_name_of(local.meta["env"]), "reach", **env_kwargs)
    seed = episode_seed(cfg.seed, "reach", 0, 0, stream=EVAL_STREAM, env_name=env.env_name)
    try:
        with torch_threads(1), serve_in_thread(load_policy(tiny_policies["atm"])) as server:  # as evaluate runs
            metadata = openpi.connect(server.port, action_horizon=1)["metadata"]
            assert metadata["policy"] == "atm" and metadata["action_dim"] == 4
            remote = OpenpiPolicy(openpi, metadata)
            runs = [rollout(remote, env, seed, cfg.horizon)[:2] for _ in range(2)]  # one connection, same prompt
            here = []
            for _ in range(2):
                recorded = _Recorded(local)
                here.append((rollout(recorded, env, seed, cfg.horizon)[:2], recorded.actions))
    finally:
        env.close()
    assert runs[0] == runs[1] == here[0][0] == (direct["success"], direct["steps"])
    steps = direct["steps"]
    assert len(remote.actions) == 2 * steps
    served = np.stack(remote.actions)
    assert np.array_equal(served[:steps], np.stack(here[0][1]))  # bitwise: one torch thread on both sides
    assert np.array_equal(served[steps:], served[:steps])  # the reset flag started a fresh episode
    assert [r["episode"] for r in remote.replies] == [1] * steps + [2] * steps
    assert [r["step"] for r in remote.replies[:3]] == [0, 1, 2]


class _Recorded:
    def __init__(self, policy) -> None:
        self.policy, self.views, self.actions = policy, policy.views, []

    def reset(self, instruction: str) -> None:
        self.policy.reset(instruction)

    def select_action(self, obs: dict) -> np.ndarray:
        self.actions.append(self.policy.select_action(obs))
        return self.actions[-1]

    def extras(self) -> dict:
        return {}


def test_an_api_key_lets_in_only_clients_that_send_it(bc_policy, openpi, openpi_python, caplog):
    from anytraj.serving import serve_in_thread

    caplog.set_level(logging.DEBUG)  # everything the server and websockets log, to look for the key
    with serve_in_thread(bc_policy, api_key=KEY) as server:
        metadata = openpi.connect(server.port, api_key=KEY)["metadata"]
        obs = _obs(metadata) | {"prompt": "reach the goal position"}
        answer = openpi.call("infer_chunk", obs=obs)
        assert answer["ok"] and answer["result"]["actions"].shape == (1, 4)
        for key in ("wrong-key", None):
            refused = Openpi(openpi_python)
            try:
                answer = refused.connect(server.port, api_key=key)
            finally:
                refused.close()
            assert not answer["ok"] and "401" in answer["error"], answer
        with PolicyClient("127.0.0.1", server.port, api_key=KEY) as client:
            client.reset("reach the goal position")
            assert client.infer(_obs(metadata))["action"].shape == (4,)
        for key, words in (("wrong-key", "wrong API key"), (None, "needs an API key")):
            with pytest.raises(PermissionError, match=words):
                PolicyClient("127.0.0.1", server.port, api_key=key)
        stats = dict(server.server.stats)
    # refused before the handshake: no connection handler, no session, no model work for them
    assert stats["refused"] == 4 and stats["connections"] == 2
    assert KEY not in caplog.text and "refused a connection" in caplog.text
    assert "Authorization: <redacted>" in caplog.text  # websockets logged the headers, without the key
    with serve_in_thread(bc_policy) as server, PolicyClient("127.0.0.1", server.port, api_key="any") as client:
        assert client.metadata["policy"] == "bc"  # a server without a key takes any client


def test_diffusion_policy_replies_with_its_executed_chunk(tiny_dataset, tiny_train_config, tmp_path):
    """H = action_steps: the chunk equals the actions the same policy acts locally over its next H steps."""
    from anytraj.policies import load_policy, train_policy
    from anytraj.serving import serve_in_thread
    from anytraj.training.rng import torch_threads

    tiny_dp = {"spatial_dim": 32, "spatial_depth": 1, "spatial_heads": 2, "temporal_dim": 32, "head_hidden": 64,
               "unet_width": 16, "step_embed_dim": 16, "dropout": 0.0, "action_steps": 4}  # fmt: skip
    run = train_policy("dp", tiny_dataset, tiny_train_config(tmp_path / "dp", 2), labeled_per_task=1, overrides=tiny_dp)
    with torch_threads(1):
        local = load_policy(run.last_path)
        served = serve_in_thread(load_policy(run.last_path))
        with served as server, connect(f"ws://127.0.0.1:{server.port}", proxy=None, max_size=None) as ws:
            metadata = unpack(ws.recv())
            replies = []
            for step in range(2):  # two chunks: the second is denoised from a fresh observation
                ws.send(pack(_obs(metadata, step) | {"prompt": "reach the goal position"}))
                replies.append(unpack(ws.recv()))
        local.reset("reach the goal position")
        # locally the policy sees every step's observation; the queued actions do not depend on them
        here = [local.select_action(_obs(metadata, 0)) for _ in range(4)]
    assert [r["actions"].shape for r in replies] == [(4, 4), (4, 4)]
    assert [(r["episode"], r["step"]) for r in replies] == [(1, 0), (1, 4)]
    assert np.array_equal(replies[0]["actions"], np.stack(here))
    assert np.all(np.abs(replies[1]["actions"]) <= 1)


def test_anytraj_serve_takes_its_key_from_the_environment_and_never_prints_it(tiny_policies, tmp_path):
    command = [sys.executable, "-m", "anytraj.cli", "serve", str(tiny_policies["bc"]), "--port", "0", "--threads", "1"]
    log = tmp_path / "stderr.txt"
    with open(log, "w") as err:
        proc = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=err, text=True,
                                env={**os.environ, "ANYTRAJ_API_KEY": KEY})  # fmt: skip
    try:
        lines = []
        for line in proc.stdout:
            lines.append(line)
            if line.startswith("Ctrl-C stops the server"):
                break
        assert lines and lines[-1].startswith("Ctrl-C"), "".join(lines) + log.read_text()
        port = int(lines[0].rsplit(":", 1)[1])
        with pytest.raises(PermissionError, match="needs an API key"):
            PolicyClient("127.0.0.1", port)
        with PolicyClient("127.0.0.1", port, api_key=KEY) as client:
            assert client.metadata["policy"] == "bc"
    finally:
        proc.kill()
        proc.wait()
    printed = "".join(lines) + log.read_text()
    assert KEY not in printed and "clients need the API key" in printed and "refused a connection" in printed

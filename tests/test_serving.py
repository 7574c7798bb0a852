"""The policy server (`anytraj serve`) and its client: codec, per-connection episodes, errors, load, closed loop.

The load test prints its latency and throughput (`pytest -s tests/test_serving.py -k load`); the
numbers in docs/benchmarks/serving.md come from it.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from anytraj.client import CodecError, PolicyClient, PolicyServerError, pack, unpack

pytestmark = pytest.mark.e2e  # end to end: `make test-fast` leaves these out

CLIENTS, REQUESTS = 4, 500  # the load test: each client runs two episodes of REQUESTS // 2 steps


# -- the codec -----------------------------------------------------------------------------------
def test_codec_round_trips_arrays_exactly():
    message = {
        "u8": np.arange(24, dtype=np.uint8).reshape(2, 3, 4),
        "f4": np.linspace(-1, 1, 7, dtype=np.float32),
        "f8_big_endian": np.arange(3, dtype=">f8"),
        "not_contiguous": np.arange(12, dtype=np.int64).reshape(3, 4)[:, ::2],
        "empty": np.zeros((0, 5), np.float32),
        "bool": np.array([True, False]),
        "scalar": np.float32(2.5),
        "nested": [{"x": np.int16(-3)}, "text", 1, None],
    }
    back = unpack(pack(message))
    for key in ("u8", "f4", "f8_big_endian", "not_contiguous", "empty", "bool"):
        assert back[key].dtype == message[key].dtype and np.array_equal(back[key], message[key]), key
    assert back["not_contiguous"].flags.writeable
    assert back["scalar"] == np.float32(2.5) and back["scalar"].dtype == np.float32
    assert back["nested"][0]["x"].dtype == np.int16 and back["nested"][1:] == ["text", 1, None]


def test_codec_reads_openpi_byte_keys_and_refuses_what_it_cannot_carry():
    import msgpack

    openpi_style = {
        b"__ndarray__": True,
        b"data": np.arange(4, dtype="<f4").tobytes(),
        b"dtype": "<f4",
        b"shape": [2, 2],
    }
    back = unpack(msgpack.packb({"a": openpi_style}))["a"]
    assert back.dtype == np.float32 and np.array_equal(back, np.arange(4, dtype=np.float32).reshape(2, 2))
    with pytest.raises(CodecError, match="does not travel"):
        pack({"a": np.array(["x"], dtype=object)})
    bad_maps = [
        {"__ndarray__": True, "data": b"abc", "dtype": "<f4", "shape": [2]},  # 3 bytes for 8
        {"__ndarray__": True, "data": b"", "dtype": "|O", "shape": [0]},  # object arrays never decode
        {"__ndarray__": True, "data": b"", "dtype": "<f4"},  # no shape
        {"__ndarray__": True, "data": b"\0" * 4, "dtype": "<f4", "shape": [-1]},
    ]
    for bad in bad_maps:
        with pytest.raises(CodecError):
            unpack(msgpack.packb(bad))
    for junk in (b"\xc1", b"\x93\x01", b"", "text"):
        with pytest.raises(CodecError):
            unpack(junk)


def test_the_client_imports_no_torch():
    code = "import sys, anytraj.client; assert 'torch' not in sys.modules, 'anytraj.client imported torch'"
    subprocess.run([sys.executable, "-c", code], check=True)


# -- per-connection episode state ------------------------------------------------------------------
def _obs_for(metadata: dict, client: int, step: int) -> dict[str, np.ndarray]:
    """A distinct observation per (client, step), matching the served policy's spec."""
    rng = np.random.default_rng([client, step])
    obs = {}
    for key, spec in metadata["observation"].items():
        if spec["dtype"] == "uint8":
            obs[key] = rng.integers(0, 256, spec["shape"], dtype=np.uint8)
        else:
            obs[key] = rng.normal(size=spec["shape"]).astype(np.float32)
    return obs


def _instruction(client: int, episode: int) -> str:
    return ["reach the goal position", "press the button from the top"][(client + episode) % 2] + f" ({client})"


@pytest.fixture(scope="module")
def bc_policy(tiny_policies):
    """The tiny BC policy, loaded here once (sessions copy their episode state from it; it never acts)."""
    from anytraj.policies import load_policy

    return load_policy(tiny_policies["bc"])


def test_episode_copies_share_the_network_but_not_the_history(bc_policy):
    from anytraj.serving import ObservationSpec, PolicySession, policy_metadata
    from anytraj.training.rng import torch_threads

    policy = bc_policy
    metadata = policy_metadata(policy, ObservationSpec.of_policy(policy))
    a, b = PolicySession(policy), PolicySession(policy)
    assert all(p is q for p, q in zip(a.policy.parameters(), policy.parameters(), strict=True))
    assert a.policy.runtime is policy.runtime and a.policy._history is not b.policy._history
    # One torch thread, as the load test's server: the shared text encoder memoizes each instruction's
    # embedding, and one computed on another thread count may differ in the last bit.
    with torch_threads(1):
        a.reset(_instruction(0, 0))
        b.reset(_instruction(1, 0))
    interleaved = {0: [], 1: []}
    for step in range(6):  # more steps than the frame history (3): the windows slide
        for client, session in ((0, a), (1, b)):
            interleaved[client].append(session.act(_obs_for(metadata, client, step))[0])
    for client in (0, 1):  # each alone, on a fresh session, gives the same actions
        alone = PolicySession(policy)
        alone.reset(_instruction(client, 0))
        expected = [alone.act(_obs_for(metadata, client, step))[0] for step in range(6)]
        assert np.array_equal(np.stack(interleaved[client]), np.stack(expected))
    assert not policy._history, "the served (template) policy itself never acts"


def test_observation_spec_without_the_dataset_bounds_the_proprio_width():
    from anytraj.serving import ObservationError, ObservationSpec

    spec = ObservationSpec.build(["agentview"], 64, ("joint_states", "gripper_states"), 8, dataset=None)
    assert spec.to_dict()["joint_states"] == {"shape": [None], "dtype": "float32"}
    image = np.zeros((64, 64, 3), np.uint8)
    spec.check({"agentview_rgb": image, "joint_states": np.zeros(7), "gripper_states": np.zeros(1)})
    with pytest.raises(ObservationError, match="hold 9 values together, the policy reads 8"):
        spec.check({"agentview_rgb": image, "joint_states": np.zeros(8), "gripper_states": np.zeros(1)})
    with pytest.raises(ObservationError, match="NaN") as error:
        spec.check({"agentview_rgb": image, "joint_states": np.full(7, np.nan), "gripper_states": np.zeros(1)})
    assert error.value.key == "joint_states"


# -- `anytraj serve` in a subprocess ---------------------------------------------------------------
@dataclass
class Served:
    proc: subprocess.Popen
    port: int
    metadata: dict  # as printed at start
    first_line: str
    log: Path  # its stderr


def start_server(policy: Path, log: Path) -> Served:
    """`anytraj serve` of `policy` on a free port, one torch thread, in a subprocess."""
    command = [sys.executable, "-m", "anytraj.cli", "serve", str(policy), "--port", "0", "--threads", "1"]
    with open(log, "w") as err:
        # SIGINT at its default (a shell may start background jobs with it ignored), so Ctrl-C can be sent
        proc = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=err, text=True,
                                preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))  # fmt: skip
    watchdog = threading.Timer(120, proc.kill)  # a server that never starts fails the tests, never hangs them
    watchdog.start()
    lines = []
    for line in proc.stdout:
        lines.append(line)
        if line.startswith("Ctrl-C stops the server"):
            break
    watchdog.cancel()
    assert lines and lines[-1].startswith("Ctrl-C"), f"the server did not start: {''.join(lines)}{log.read_text()}"
    port = int(lines[0].rsplit(":", 1)[1])
    printed = json.loads("".join(lines[1:-1]).removeprefix("metadata: "))
    return Served(proc, port, printed, lines[0], log)


def stop(served: Served) -> None:
    if served.proc.poll() is None:
        served.proc.kill()
        served.proc.wait()


@pytest.fixture(scope="module")
def served_bc(tiny_policies, tmp_path_factory):
    """`anytraj serve` of the tiny BC policy, shared by the tests that only talk to it."""
    served = start_server(tiny_policies["bc"], tmp_path_factory.mktemp("serve") / "stderr.txt")
    yield served
    stop(served)


def test_serve_prints_its_address_and_sends_the_metadata_first(served_bc, tiny_policies):
    port, printed = served_bc.port, served_bc.metadata
    assert served_bc.first_line.startswith(f"serving the bc policy {tiny_policies['bc']} at ws://127.0.0.1:")
    with PolicyClient("127.0.0.1", port) as client:
        metadata = client.metadata
    assert metadata == printed
    assert metadata["protocol"] == 1 and metadata["policy"] == "bc" and metadata["action_dim"] == 4
    assert metadata["views"] == ["agentview", "eye_in_hand"] and metadata["frame_history"] == 3
    assert metadata["observation"] == {
        "agentview_rgb": {"shape": [64, 64, 3], "dtype": "uint8"},
        "eye_in_hand_rgb": {"shape": [64, 64, 3], "dtype": "uint8"},
        "joint_states": {"shape": [7], "dtype": "float32"},
        "gripper_states": {"shape": [1], "dtype": "float32"},
    }
    assert metadata["tasks"] == {"button-press-topdown": "press the button from the top",
                                 "reach": "reach the goal position"}  # fmt: skip


def test_four_clients_at_once_get_their_own_episodes_actions(served_bc, bc_policy):
    """CLIENTS x REQUESTS concurrent requests: none dropped, none answered from another client's episode."""
    from anytraj.serving import PolicySession
    from anytraj.training.rng import torch_threads

    port, metadata = served_bc.port, served_bc.metadata
    clients = [PolicyClient("127.0.0.1", port) for _ in range(CLIENTS)]
    replies: dict[int, list[dict]] = {c: [] for c in range(CLIENTS)}
    latencies: dict[int, list[float]] = {c: [] for c in range(CLIENTS)}
    failures: list[BaseException] = []
    barrier = threading.Barrier(CLIENTS)

    def run(c: int) -> None:
        try:
            barrier.wait()
            for step in range(REQUESTS):
                if step % (REQUESTS // 2) == 0:  # two episodes: the second reset must clear the history
                    clients[c].reset(_instruction(c, step // (REQUESTS // 2)))
                obs = _obs_for(metadata, c, step)
                start = time.perf_counter()
                replies[c].append(clients[c].request({"type": "infer", "obs": obs, "id": [c, step]}))
                latencies[c].append(time.perf_counter() - start)
        except BaseException as e:
            failures.append(e)

    threads = [threading.Thread(target=run, args=(c,)) for c in range(CLIENTS)]
    start = time.perf_counter()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wall = time.perf_counter() - start
    for client in clients:
        client.close()
    assert not failures, failures

    ms = 1000 * np.concatenate([latencies[c] for c in range(CLIENTS)])

    def timing(name: str) -> list[float]:
        return [r["timing"][name] for c in replies for r in replies[c]]

    print(f"\nserve load: {CLIENTS} clients x {REQUESTS} requests, {CLIENTS * REQUESTS / wall:.1f} requests/s, "
          f"latency p50 {np.percentile(ms, 50):.2f} ms, p99 {np.percentile(ms, 99):.2f} ms, max {ms.max():.2f} ms, "
          f"wall {wall:.2f} s; on the server, p50 policy {np.median(timing('infer_ms')):.2f} ms, "
          f"p50 arrival to reply {np.median(timing('server_ms')):.2f} ms")  # fmt: skip

    # The same policy, here, one client at a time, on one torch thread as the server (bitwise equal then)
    start = time.perf_counter()
    with torch_threads(1):
        for c in range(CLIENTS):
            assert len(replies[c]) == REQUESTS
            session = PolicySession(bc_policy)
            for step, reply in enumerate(replies[c]):
                if step % (REQUESTS // 2) == 0:
                    session.reset(_instruction(c, step // (REQUESTS // 2)))
                expected = session.act(_obs_for(metadata, c, step))[0]
                assert reply["id"] == [c, step] and reply["step"] == step % (REQUESTS // 2)
                assert reply["episode"] == 1 + step // (REQUESTS // 2)
                assert reply["action"].dtype == np.float32 and np.array_equal(reply["action"], expected), (c, step)
    print(f"local check {time.perf_counter() - start:.2f} s")


def test_bad_requests_get_an_error_reply_and_the_server_goes_on(served_bc):
    from websockets.sync.client import connect

    port, metadata = served_bc.port, served_bc.metadata
    good = _obs_for(metadata, 9, 0)
    with PolicyClient("127.0.0.1", port) as client:
        with pytest.raises(PolicyServerError, match="no episode yet") as error:
            client.infer(good)
        assert error.value.kind == "state"
        assert client.reset("reach the goal position")["episode"] == 1

        wrong_shape = {**good, "eye_in_hand_rgb": np.zeros((32, 32, 3), np.uint8)}
        wrong_dtype = {**good, "agentview_rgb": good["agentview_rgb"].astype(np.float32) / 255}
        missing = {k: v for k, v in good.items() if k != "joint_states"}
        cases = [
            (wrong_shape, "eye_in_hand_rgb", "wrong shape", {"shape": [32, 32, 3], "dtype": "uint8"}),
            (wrong_dtype, "agentview_rgb", "wrong dtype", {"shape": [64, 64, 3], "dtype": "float32"}),
            (missing, "joint_states", "lacks 'joint_states'", None),
            ({**good, "gripper_states": np.zeros((1, 1), np.float32)}, "gripper_states", "wrong shape", None),
        ]
        for obs, key, words, got in cases:
            with pytest.raises(PolicyServerError, match=words) as error:
                client.infer(obs)
            assert error.value.kind == "observation" and error.value.key == key
            assert error.value.expected == metadata["observation"][key]
            if got is not None:
                assert error.value.got == got
            assert client.infer(good)["action"].shape == (4,)  # still serving, on the same connection
        with pytest.raises(PolicyServerError, match="unknown request type"):
            client.request({"type": "act"})
        with pytest.raises(PolicyServerError, match="needs an 'instruction'"):
            client.request({"type": "reset"})
        # errors do not advance the episode: 4 good steps so far
        assert client.infer(good)["step"] == 4

    with connect(f"ws://127.0.0.1:{port}", compression=None, proxy=None) as ws:  # raw frames
        unpack(ws.recv())  # the metadata
        for frame, kind in [(b"\xc1\x00junk", "malformed"), ("a text frame", "malformed"),
                            (pack([1, 2, 3]), "request"), (pack({"type": "act"}), "request")]:  # fmt: skip
            ws.send(frame)
            reply = unpack(ws.recv())
            assert reply["type"] == "error" and reply["error"] == kind, reply
        # a map without a "type" is an observation in openpi's dialect: its errors come as text frames
        ws.send(pack({"obs": good, "prompt": "reach the goal position"}))
        reply = json.loads(ws.recv())
        assert reply["error"] == "observation" and reply["key"] == "agentview_rgb", reply
        ws.send(pack({"type": "reset", "instruction": "reach the goal position"}))
        assert unpack(ws.recv())["type"] == "reset"
        ws.send(pack({"type": "infer", "obs": good, "id": "last"}))
        reply = unpack(ws.recv())
        assert reply["type"] == "action" and reply["id"] == "last"


def test_ctrl_c_stops_the_server_cleanly(tiny_policies, tmp_path):
    """Its own server (the shared one stays up for the other tests, whatever their order)."""
    served = start_server(tiny_policies["bc"], tmp_path / "stderr.txt")
    try:
        proc, port, log = served.proc, served.port, served.log
        with PolicyClient("127.0.0.1", port) as client:
            client.reset("reach the goal position")
            proc.send_signal(signal.SIGINT)
            assert proc.wait(30) == 0
        assert "server stopped:" in log.read_text()
        with pytest.raises(OSError):
            PolicyClient("127.0.0.1", port, timeout=5)
    finally:
        stop(served)


# -- closed loop in Meta-World, through the server -------------------------------------------------
class RemotePolicy:
    """What `evaluation.rollout.rollout` drives, answered by a served policy; records the actions."""

    def __init__(self, client: PolicyClient) -> None:
        self.client, self.views, self.actions = client, client.metadata["views"], []

    def reset(self, instruction: str) -> None:
        self.client.reset(instruction)

    def select_action(self, obs: dict) -> np.ndarray:
        self.actions.append(self.client.infer(obs)["action"])
        return self.actions[-1]

    def extras(self) -> dict:
        return {}


class Recorded:
    """A policy in this process whose actions are recorded."""

    def __init__(self, policy) -> None:
        self.policy, self.views, self.actions = policy, policy.views, []

    def reset(self, instruction: str) -> None:
        self.policy.reset(instruction)

    def select_action(self, obs: dict) -> np.ndarray:
        self.actions.append(self.policy.select_action(obs))
        return self.actions[-1]

    def extras(self) -> dict:
        return {}


@pytest.mark.e2e
def test_closed_loop_through_the_server_equals_evaluate(tiny_policies):
    from anytraj.envs import env_name_of, make
    from anytraj.envs.collect import EVAL_STREAM, episode_seed
    from anytraj.evaluation.rollout import EvalConfig, evaluate, rollout
    from anytraj.policies import load_policy
    from anytraj.serving import serve_in_thread
    from anytraj.training.rng import torch_threads

    cfg = EvalConfig(tasks=["reach"], episodes=1, horizon=25, seed=0)
    direct = evaluate(tiny_policies["atm"], cfg, progress=False)["episodes"][0]

    policy = load_policy(tiny_policies["atm"])  # ATM: the track transformer runs on the server too
    env_kwargs = dict(policy.meta["env"]["env_kwargs"], views={v: policy.meta["env"]["env_kwargs"]["views"][v]
                                                               for v in policy.views}, max_steps=cfg.horizon)  # fmt: skip
    env = make(env_name_of(policy.meta["env"]), "reach", **env_kwargs)
    seed = episode_seed(cfg.seed, "reach", 0, 0, stream=EVAL_STREAM, env_name=env.env_name)
    assert seed == direct["seed"]

    local = Recorded(policy)
    try:
        with torch_threads(1), serve_in_thread(load_policy(tiny_policies["atm"])) as server:  # as evaluate runs
            with PolicyClient("127.0.0.1", server.port) as client:
                remote = RemotePolicy(client)
                served = rollout(remote, env, seed, cfg.horizon)
                shown = client.infer(_obs_for(client.metadata, 0, 0), extras=True)["extras"]
                assert shown["tracks"].shape == (2, 32, 16, 2)  # ATM's predicted tracks, on request
            here = rollout(local, env, seed, cfg.horizon)
    finally:
        env.close()
    assert served[:2] == here[:2] == (direct["success"], direct["steps"])
    assert len(remote.actions) == len(local.actions) == direct["steps"]
    assert np.array_equal(np.stack(remote.actions), np.stack(local.actions))

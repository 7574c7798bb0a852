"""The default inference precision: measured per model, never slower than fp32, cached per CPU kind.

The CPU's bf16 flag is the one boundary replaced here (these tests must hold on CPUs with and without
native bf16); the timed work is real (sleeps of known length stand in for the two precisions' kernels
where the rule itself is tested, real policies where the episode state must survive the measurement).
"""

from __future__ import annotations

import json
import time

import numpy as np
import pytest
import torch

from anytraj import load_policy
from anytraj.envs import make
from anytraj.training import precision


def _sleeper(ms: dict[str, float], calls: list[str]):
    def run(p: str) -> None:
        calls.append(p)
        time.sleep(ms[p] / 1e3)

    return run


def test_bf16_is_kept_only_where_clearly_faster(native_bf16):
    calls: list[str] = []
    assert precision.measured_precision("fast_bf16", "k", _sleeper({"fp32": 30, "bf16": 5}, calls)) == "bf16"
    assert precision.measured_precision("slow_bf16", "k", _sleeper({"fp32": 5, "bf16": 30}, calls)) == "fp32"
    # 0.97 x fp32 is inside timing noise: not worth bf16's rounding
    assert precision.measured_precision("same", "k", _sleeper({"fp32": 30, "bf16": 29}, calls)) == "fp32"
    assert len(calls) == 3 * 2 * (1 + precision.INFERENCE_TIMED_REPEATS)  # a warm-up, then interleaved repeats
    entries = json.loads(native_bf16.read_text())
    assert {e["choice"] for e in entries.values()} == {"bf16", "fp32"} and len(entries) == 3
    fast = next(e for k, e in entries.items() if "fast_bf16" in k)
    assert fast["fp32_ms"] > 25 and fast["bf16_ms"] < 10 and precision.cpu_kind() in next(iter(entries))


def test_a_measured_choice_is_kept_per_cpu_and_model(native_bf16):
    calls: list[str] = []
    assert precision.measured_precision("m", "a", _sleeper({"fp32": 20, "bf16": 2}, calls)) == "bf16"
    measured = len(calls)
    precision._CHOSEN.clear()  # a new process: the choice comes from the cache file, nothing is timed
    assert precision.measured_precision("m", "a", _sleeper({"fp32": 2, "bf16": 20}, calls)) == "bf16"
    assert len(calls) == measured
    # another configuration of the same model is another model
    assert precision.measured_precision("m", "b", _sleeper({"fp32": 2, "bf16": 20}, calls)) == "fp32"
    native_bf16.write_text("{not json")  # a damaged cache is measured again and rewritten
    precision._CHOSEN.clear()
    assert precision.measured_precision("m", "a", _sleeper({"fp32": 2, "bf16": 20}, calls)) == "fp32"
    assert len(json.loads(native_bf16.read_text())) == 1


def test_forced_or_emulated_bf16_is_never_timed(native_bf16, monkeypatch):
    def never(p: str) -> None:
        raise AssertionError("timed although the precision was decided")

    monkeypatch.setenv(precision.INFERENCE_ENV, "bf16")
    assert precision.measured_precision("m", "k", never) == "bf16"
    monkeypatch.setenv(precision.INFERENCE_ENV, "fp32")
    assert precision.measured_precision("m", "k", never) == "fp32"
    monkeypatch.delenv(precision.INFERENCE_ENV)
    monkeypatch.setattr(precision, "cpu_has_native_bf16", lambda: False)
    assert precision.measured_precision("m", "k", never) == "fp32"
    assert precision.inference_precision() == "fp32" and not native_bf16.exists()


def _episode(policy, steps: int = 6) -> list[np.ndarray]:
    env = make("metaworld", "reach", image_size=64)
    policy.reset(env.instruction)
    obs, _ = env.reset(seed=4)
    actions = []
    for _ in range(steps):
        actions.append(policy.select_action(obs))
        obs, *_ = env.step(actions[-1])
    env.close()
    return actions


@pytest.mark.parametrize("kind", ["atm", "bc"])
def test_the_first_step_measures_and_leaves_the_episode_as_it_was(tiny_policies, native_bf16, kind):
    """The measurement runs the first step in both precisions from the same episode state: afterwards the
    episode goes on exactly as for a policy given the chosen precision by hand (same actions, bit for bit)."""
    torch.manual_seed(0)
    measured = load_policy(tiny_policies[kind])
    assert measured.precision == "fp32"  # nothing measured yet: the reference precision
    acted, rng_after = _episode(measured), torch.get_rng_state()
    chosen = measured.precision
    entries = json.loads(native_bf16.read_text())
    assert [e["choice"] for k, e in entries.items() if "ATMPolicy" in k] == [chosen]
    # ATM's track transformer was measured on its own (its choice may differ from the policy's); BC has none
    tt_choices = [e["choice"] for k, e in entries.items() if "track_transformer" in k]
    assert len(tt_choices) == (1 if kind == "atm" else 0)
    torch.manual_seed(0)
    by_hand = load_policy(tiny_policies[kind])
    by_hand.precision = chosen
    by_hand.track_precision = tt_choices[0] if tt_choices else None
    assert np.array_equal(np.stack(acted), np.stack(_episode(by_hand)))
    assert torch.equal(torch.get_rng_state(), rng_after)  # the timed steps drew nothing from the global RNG
    with pytest.raises(ValueError, match="precision must be"):
        by_hand.precision = "fp16"

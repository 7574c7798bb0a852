"""The plug-in contract: every registered policy trains, saves, loads in a fresh process and acts in a
real env; a toy policy registered here runs the tiny benchmark end to end without touching package code."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file
from torch import nn

from anytraj.benchmark.config import benchmark_config
from anytraj.benchmark.pipeline import run_benchmark
from anytraj.config_io import dataclass_from_dict
from anytraj.envs import make
from anytraj.policies import (
    Policy,
    PolicyNeeds,
    available_policies,
    labeled_demos,
    load_policy,
    make_policy,
    policy_config,
    policy_needs,
    policy_spec,
    register_policy,
    train_policy,
    unregister_policy,
)
from anytraj.policies.factory import training_data
from anytraj.policies.upstream import (
    StageBudget,
    StageEvaluation,
    UpstreamRun,
    UpstreamStage,
    chosen_checkpoint,
    register_upstream,
    unregister_upstream,
)
from anytraj.training.config import TrainConfig


def tiny_preset(name: str) -> str:
    """Each policy's own "tiny" preset (trains in seconds); a policy that has none trains at "small"."""
    return "tiny" if "tiny" in policy_spec(name).presets else "small"


def _cfg(out: Path, steps: int) -> TrainConfig:
    return TrainConfig(out_dir=str(out), max_steps=steps, batch_size=4, lr=1e-3, warmup_steps=1, precision="fp32",
                       progress=False, tensorboard=False, log_every=1)  # fmt: skip


@pytest.fixture(scope="module")
def upstream(tiny_dataset, tiny_tracks, tmp_path_factory) -> dict[str, Path]:
    """Every upstream kind a registered policy needs, made as its plug-in registered it (`register_upstream`), at
    the tiny benchmark's budget: no test code names a method's trainer."""
    from anytraj.benchmark.pipeline import stage_config
    from anytraj.policies.upstream import upstream_stage

    tiny = benchmark_config("tiny", labeled_per_task=1)  # the tiny dataset labels one episode per task
    kinds = sorted({kind for name in available_policies() for kind in policy_needs(name).upstream})
    made = {}
    for kind in kinds:
        spec, out = upstream_stage(kind), tmp_path_factory.mktemp(kind)
        spec.run(UpstreamRun(tiny_dataset, out, stage_config(tiny, spec), resume=False, progress=False))
        made[kind] = spec.checkpoint(out)
    return made


@pytest.mark.parametrize("name", available_policies())
def test_config_defaults_and_needs(name):
    spec = policy_spec(name)
    config = policy_config(name, "small")
    assert type(config) is spec.policy_cls.config_class
    assert type(config).from_dict(config.to_dict()) == config  # the dict a checkpoint stores round-trips
    for field, value in spec.fixed.items():
        assert getattr(config, field) == value
    needs = policy_needs(name, "small")
    assert isinstance(needs, PolicyNeeds) and needs.frame_history >= 1
    assert isinstance(make_policy(name, "small"), Policy)


@pytest.mark.e2e
@pytest.mark.parametrize("name", available_policies())
def test_policy_trains_reloads_in_a_fresh_process_and_acts(name, tiny_dataset, upstream, tmp_path):
    result = train_policy(name, tiny_dataset, _cfg(tmp_path / name, 3), upstream=upstream, labeled_per_task=1,
                          preset=tiny_preset(name))  # fmt: skip
    policy = load_policy(result.last_path)
    assert policy.policy_type == name and not policy.training
    env = make("metaworld", "reach", image_size=64)
    policy.reset(env.instruction)
    obs, _ = env.reset(seed=3)
    actions = []
    for _ in range(3):
        actions.append(policy.select_action(obs))
        obs, *_ = env.step(actions[-1])
    actions = np.stack(actions)
    assert actions.shape == (3, env.action_dim) and np.all(np.isfinite(actions))
    assert env.action_space.contains(actions[0].astype(env.action_space.dtype))

    # A fresh interpreter rebuilds the same policy from the folder alone and acts identically.
    script = (
        "from anytraj.training.checkpoint import load_checkpoint\n"  # before anything imports anytraj.policies
        f"model, _ = load_checkpoint({str(result.last_path)!r}); assert type(model).__name__ == {type(policy).__name__!r}\n"
        "import numpy as np, anytraj; from anytraj.envs import make\n"
        f"p = anytraj.load_policy({str(result.last_path)!r}); env = make('metaworld', 'reach', image_size=64)\n"
        "p.reset(env.instruction); obs, _ = env.reset(seed=3); out = []\n"
        "for _ in range(3):\n    out.append(p.select_action(obs).tolist()); obs, *_ = env.step(np.array(out[-1], np.float32))\n"
        "print(out)\n"
    )
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    np.testing.assert_allclose(np.array(json.loads(proc.stdout.strip().splitlines()[-1])), actions, atol=1e-6)


@pytest.mark.e2e
@pytest.mark.parametrize("name", available_policies())
def test_policy_overfits_a_tiny_batch(name, tiny_dataset, upstream, tmp_path):
    spec = policy_spec(name)
    fields = {**spec.presets.get(tiny_preset(name), {}), **spec.fixed}
    needs = spec.policy_cls.needs(spec.policy_cls.config_class.from_dict(fields))
    data = training_data(tiny_dataset, needs, tmp_path, labeled_per_task=1, progress=False)
    shapes = spec.policy_cls.shape_overrides(data)
    with torch.random.fork_rng():
        policy, train_set, _ = spec.policy_cls.build_training(
            lambda **derived: spec.policy_cls.config_class.from_dict({**shapes, **derived, **fields}), data, upstream
        )
    batch = torch.utils.data.default_collate([train_set[i] for i in range(4)])
    if hasattr(train_set, "cfg"):  # no augmentation: the same batch every step
        train_set.cfg.augment = False
        batch = torch.utils.data.default_collate([train_set[i] for i in range(4)])
    optimizer = torch.optim.Adam(policy.parameters(), lr=1e-3)
    policy.train()
    first = None
    with torch.random.fork_rng():  # the diffusion policies draw noise: the same draws in any test order
        torch.manual_seed(0)
        for _ in range(150):
            loss, _ = policy(batch)
            first = first if first is not None else loss.item()
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
    assert loss.item() < first / 5, (first, loss.item())


def test_fresh_process_loads_every_model_type(tmp_path):
    """Registration happens on import of the packages: `load_checkpoint` works in a new interpreter."""
    script = (
        "from anytraj.training.checkpoint import load_checkpoint\n"
        "model, meta = load_checkpoint('docs/results/mw10/upstream/track_transformer/checkpoint')\n"
        "print(meta['model_type'], type(model).__name__)\n"
    )
    root = Path(__file__).resolve().parents[1]
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120, cwd=root)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.split()[-2:] == ["track_transformer", "TrackTransformer"]


# -- a toy policy, registered by this test only ----------------------------------------------------


@dataclass
class ConstantConfig:
    """One learned action for every observation."""

    action_dim: int = 4
    from_upstream: bool = False  # start from the toy upstream stage's mean action

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> ConstantConfig:
        return dataclass_from_dict(cls, d)


class _Actions(torch.utils.data.Dataset):
    def __init__(self, actions: np.ndarray) -> None:
        self.actions = torch.from_numpy(actions)

    def __len__(self) -> int:
        return len(self.actions)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        return {"actions": self.actions[i]}


class ConstantPolicy(Policy):
    config_class = ConstantConfig

    def __init__(self, config: ConstantConfig) -> None:
        super().__init__()
        self.config = config
        self.action = nn.Parameter(torch.zeros(config.action_dim))  # (A,) normalized

    def forward(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
        loss = (self.action - batch["actions"]).pow(2).mean()
        return loss, {"loss": loss.item()}

    @classmethod
    def needs(cls, config: ConstantConfig) -> PolicyNeeds:
        return PolicyNeeds(upstream=(TOY_KIND,) if config.from_upstream else ())

    @classmethod
    def build_training(cls, make_config, data, upstream):
        from anytraj.data.format import Dataset

        with Dataset(data.dataset) as ds:
            actions = np.concatenate([data.action_norm.normalize(ds.episode(d, keys=[]).actions) for d in data.demos])
        policy = cls(make_config())
        if policy.config.from_upstream:  # the stage's mean action, normalized, as the starting point
            mean = load_file(str(upstream[TOY_KIND] / "model.safetensors"))["mean_action"].numpy()
            policy.action.data = torch.from_numpy(data.action_norm.normalize(mean).astype(np.float32))
        return policy, _Actions(actions), {}

    def reset(self, instruction: str) -> None:
        pass

    def select_action(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        self.check_views(obs)
        return np.clip(self.action_norm.unnormalize(self.action.detach().numpy()), -1.0, 1.0)


@pytest.fixture
def constant_policy():
    register_policy("constant", ConstantPolicy, description="one learned action, whatever the observation")
    yield "constant"
    unregister_policy("constant")


def test_the_default_policy_and_shorthands_are_declared_by_the_plugins(capsys):
    """`train-policy` without --policy trains the registered default; --bc is BC's declared shorthand; a second
    default or a taken shorthand is refused at registration."""
    from anytraj.cli import main
    from anytraj.policies import default_policy, policy_shorthands

    assert default_policy() == "atm" and policy_shorthands() == {"bc": "bc"}
    try:
        with pytest.raises(ValueError, match="already the default policy"):
            register_policy("constant", ConstantPolicy, default=True)
        with pytest.raises(ValueError, match="shorthand 'bc' is already taken"):
            register_policy("constant", ConstantPolicy, shorthand="bc")
        register_policy("constant", ConstantPolicy, shorthand="const", description="one learned action")
        with pytest.raises(SystemExit):
            main(["train-policy", "--help"])
        assert "--const" in capsys.readouterr().out
    finally:
        unregister_policy("constant")


# -- a toy upstream stage of the toy policy's, registered by this test only --------------------------

TOY_KIND = "toy_mean_action"


def _toy_stage_config(budget: StageBudget) -> dict:
    return {"labeled_per_task": budget.labeled_per_task}


def _toy_stage_run(run: UpstreamRun) -> dict:
    """The mean action of each task's first labeled episodes, saved as a checkpoint folder."""
    from anytraj.data.format import Dataset

    with Dataset(run.dataset) as ds:
        labeled = labeled_demos(ds, run.config["labeled_per_task"])
        actions = np.concatenate([ds.episode(d, keys=[]).actions for d in labeled])
    folder = run.run_dir / "last"
    folder.mkdir(parents=True, exist_ok=True)
    save_file({"mean_action": torch.from_numpy(actions.mean(0).astype(np.float32))}, str(folder / "model.safetensors"))
    (folder / "config.json").write_text(json.dumps({"model_type": TOY_KIND}))
    return {"metrics": {"labeled frames": len(actions)}, "note": "the toy stage"}


def _toy_evaluation_run(checkpoint: Path, dataset: Path, config: dict) -> dict:
    """The stored mean action's error on the held-out split's actions (none here: a finite number or None)."""
    mean = load_file(str(checkpoint / "model.safetensors"))["mean_action"].numpy()
    return {"split": config["split"], "results": {"mean action norm": float(np.linalg.norm(mean))}}


@pytest.fixture
def toy_upstream(constant_policy):
    register_upstream(UpstreamStage(
        kind=TOY_KIND, description="the labeled episodes' mean action (a test's toy stage)",
        config=_toy_stage_config, run=_toy_stage_run, checkpoint=chosen_checkpoint,
        evaluation=StageEvaluation(name="toy_eval", config=lambda budget, split: {"split": split},
                                   run=_toy_evaluation_run, results_key="toy_mean_action_eval"),
    ))  # fmt: skip
    register_policy("constant_from_mean", ConstantPolicy, model_type="constant", fixed={"from_upstream": True},
                    description="the toy policy started from the toy stage's mean action")  # fmt: skip
    yield TOY_KIND
    unregister_policy("constant_from_mean")
    unregister_upstream(TOY_KIND)


@pytest.mark.e2e
def test_a_toy_policy_runs_the_tiny_benchmark(constant_policy, tmp_path):
    cfg = benchmark_config("tiny", methods=["constant", "bc"], seeds=1)
    results = run_benchmark(cfg, tmp_path / "bench", progress=False)
    assert list(results["methods"]) == ["constant", "bc"]
    assert results["methods"]["constant"]["description"].startswith("one learned action")
    assert set(results["methods"]["constant"]["seeds"]["0"]["tasks"]) == {"reach", "button-press-topdown"}
    offline = results["offline_action_mse"]["constant"]["0"]["errors"]["all"]
    assert offline["frames"] > 0 and np.isfinite(offline["mse"])  # the default replay through select_action
    assert "track_transformer" not in {s["name"] for s in results["stages"]}  # neither method needs one
    assert "constant" in (tmp_path / "bench" / "report.md").read_text()
    policy = load_policy(tmp_path / "bench" / "policies" / "seed0" / "constant" / "last")
    assert isinstance(policy, ConstantPolicy)


@pytest.mark.e2e
def test_a_toy_policy_with_its_own_upstream_stage_runs_the_tiny_benchmark(toy_upstream, tmp_path):
    """A new policy with a stage of its own is one registration each: the benchmark trains the stage, hands its
    checkpoint to the policy, runs the evaluation it declares and reports both."""
    cfg = benchmark_config("tiny", methods=["constant_from_mean"], seeds=1)
    out = tmp_path / "bench"
    results = run_benchmark(cfg, out, progress=False)
    stages = {s["name"] for s in results["stages"]}
    assert {TOY_KIND, "toy_eval", "seed0/constant_from_mean/train"} <= stages
    assert "track_transformer" not in stages
    assert results["toy_mean_action_eval"]["mean action norm"] > 0  # the declared evaluation, under its key
    assert results["pretraining"][TOY_KIND]["summary"]["metrics"]["labeled frames"] > 0
    entry = json.loads((out / "upstream" / TOY_KIND / "entry.json").read_text())
    assert entry["checkpoint_dir"] == "last"
    # a second run folder with the same results folder restores the stage instead of training it
    again = run_benchmark(dataclasses.replace(cfg, results=str(out)), tmp_path / "again", progress=False)
    restored = {s["name"]: s for s in again["stages"]}
    # the held-out evaluation and the policy's results come back without the stage being trained again
    assert restored["toy_eval"]["source"] == "results"
    assert all(s["source"] == "results" for s in again["stages"]), again["stages"]
    assert again["toy_mean_action_eval"] == results["toy_mean_action_eval"]
    assert not (tmp_path / "again" / TOY_KIND / "metrics.jsonl").exists()  # nothing of the stage ran again
    # a new seed trains a policy, which needs the stage: restored from the results folder where it was chosen
    more = run_benchmark(dataclasses.replace(cfg, results=str(out), seeds=2), tmp_path / "more", progress=False)
    sources = {s["name"]: s["source"] for s in more["stages"]}
    assert sources[TOY_KIND] == "results" and sources["seed1/constant_from_mean/train"] != "results"
    assert (tmp_path / "more" / TOY_KIND / "last" / "model.safetensors").exists()

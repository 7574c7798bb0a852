"""The video pre-training baselines: VPT (inverse dynamics pseudo-labels) and R3M-finetune, their
upstream stages, and both in the tiny benchmark."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from anytraj.benchmark.config import benchmark_config, stage_budget
from anytraj.benchmark.pipeline import plan_benchmark, run_benchmark
from anytraj.data.format import Dataset
from anytraj.data.policy_windows import Normalizer, PolicyWindowConfig, PolicyWindowDataset
from anytraj.data.splits import action_free_training_demos, held_out_videos, training_videos
from anytraj.envs.collect import CollectConfig, collect
from anytraj.policies import load_policy, train_policy
from anytraj.policies.factory import policy_spec, training_data
from anytraj.policies.r3m import pretrain
from anytraj.policies.r3m.configuration_r3m import r3m_config_from_preset
from anytraj.policies.r3m.modeling_r3m import R3MModel, info_nce
from anytraj.policies.r3m.policy import R3MPolicy
from anytraj.policies.upstream import UpstreamRun
from anytraj.policies.vpt import idm
from anytraj.policies.vpt.configuration_vpt import idm_config_from_preset
from anytraj.policies.vpt.modeling_vpt import InverseDynamicsModel
from anytraj.policies.vpt.policy import VPTPolicy
from anytraj.training.config import TrainConfig

TASKS = ["reach", "button-press-topdown"]
TINY_POLICY = {"spatial_dim": 32, "spatial_depth": 1, "spatial_heads": 2, "temporal_dim": 32, "temporal_depth": 1,
               "temporal_heads": 2, "head_hidden": 64, "frame_history": 2, "dropout": 0.0}  # fmt: skip


def _train_cfg(out: Path, steps: int, batch: int = 4) -> TrainConfig:
    return TrainConfig(out_dir=str(out), max_steps=steps, batch_size=batch, lr=1e-3, warmup_steps=0, precision="fp32",
                       progress=False, tensorboard=False, log_every=1)  # fmt: skip


@pytest.fixture(scope="module")
def videos(tmp_path_factory) -> str:
    """2 tasks x 4 episodes at 64 px: per task 1 labeled, 2 action-free training videos, 1 held out (valid)."""
    path = tmp_path_factory.mktemp("videos") / "videos.h5"
    collect(path, CollectConfig(tasks=TASKS, episodes_per_task=4, labeled_per_task=1, image_size=64, seed=0),
            workers=1, progress=False)  # fmt: skip
    return str(path)


@pytest.fixture(scope="module")
def idm_stage(videos, tmp_path_factory) -> tuple[Path, dict]:
    """The VPT stage as the benchmark runs it, at the tiny scale: (checkpoint, summary)."""
    run_dir = tmp_path_factory.mktemp("idm")
    config = idm.stage_config(stage_budget(benchmark_config("tiny", labeled_per_task=1)))
    summary = idm.run_stage(UpstreamRun(Path(videos), run_dir, config, progress=False))
    return idm.stage_checkpoint(run_dir), summary


@pytest.fixture(scope="module")
def r3m_stage(videos, tmp_path_factory) -> tuple[Path, dict]:
    run_dir = tmp_path_factory.mktemp("r3m")
    config = pretrain.stage_config(stage_budget(benchmark_config("tiny")))
    summary = pretrain.run_stage(UpstreamRun(Path(videos), run_dir, config, progress=False))
    return pretrain.stage_checkpoint(run_dir), summary


# -- VPT ------------------------------------------------------------------------------------------


def test_the_inverse_dynamics_model_sees_the_frames_after_t():
    torch.manual_seed(0)
    cfg = idm_config_from_preset("tiny", image_size=32, num_views=2, proprio_dim=3, action_dim=4, context=2)
    model = InverseDynamicsModel(cfg).eval()
    images = torch.rand(1, cfg.window + 2, 2, 3, 32, 32)  # frames t-3 .. t+3; t is index 3
    proprio = torch.randn(1, cfg.window, 3)  # frames t-2 .. t+2
    base = model.predict({"images": images, "proprio": proprio})
    for index in (4, 5, 6):  # t+1, t+2 and the stem's neighbour t+3 all reach the action at t
        later = images.clone()
        later[:, index] = torch.rand_like(later[:, index])
        assert not torch.allclose(model.predict({"images": later, "proprio": proprio}), base), index
    moved = proprio.clone()
    moved[:, 3] += 1.0  # the proprio of t+1
    assert not torch.allclose(model.predict({"images": images, "proprio": moved}), base)

    # Labeling a whole episode (each frame encoded once) equals predicting each clamped window on its own.
    T, k = 7, cfg.context
    episode, ep_proprio = torch.rand(T, 2, 3, 32, 32), torch.randn(T, 3)
    frames = torch.arange(-k - 1, T + k + 1).clamp(0, T - 1)
    tokens = model.frame_tokens(episode[frames][None], ep_proprio[frames[1:-1]][None])[0]
    labels = model.label_tokens(tokens)  # (T, A)
    for t in range(T):
        window = torch.arange(t - k - 1, t + k + 2).clamp(0, T - 1)
        one = model.predict({"images": episode[window][None], "proprio": ep_proprio[window[1:-1]][None]})
        torch.testing.assert_close(labels[t], one[0], rtol=1e-4, atol=1e-5)


def test_the_idm_stage_labels_every_action_free_training_episode_and_no_held_out_one(videos, idm_stage):
    checkpoint, summary = idm_stage
    with Dataset(videos) as ds:
        free, held_out = action_free_training_demos(ds), held_out_videos(ds)
        lengths = {d: ds.length(d) for d in ds.demo_names}
        labeled = [d for d in ds.demo_names if ds.attrs(d)["has_actions"]]
    assert len(free) == 4 and len(held_out) == 2 and not set(free) & set(held_out)
    with np.load(checkpoint / idm.LABELS_FILE) as stored:
        names = sorted(n for n in stored.files if n != "__dataset__")
        assert names == sorted(free)  # every action-free training episode, no held-out or labeled one
        assert all(stored[d].shape == (lengths[d], 4) and np.isfinite(stored[d]).all() for d in free)
    metrics = summary["metrics"]
    assert metrics["pseudo-labeled episodes"] == 4 and metrics["pseudo-labeled frames"] == sum(lengths[d] for d in free)
    every = summary["details"]["results"]["all"]
    assert every["episodes"] == 2 and every["frames"] == sum(lengths[d] for d in held_out)
    assert metrics["held-out action MSE, IDM"] == every["idm_mse"] > 0
    # the mean-action baseline is the held-out actions' spread around the labeled mean, in normalized units
    with Dataset(videos) as ds:
        actions = np.concatenate([ds.episode(d, keys=[]).actions for d in labeled])
        truth = np.concatenate([ds.episode(d, keys=[]).actions for d in held_out])
    norm = Normalizer.fit(actions)
    assert math.isclose(every["mean_action_mse"], float((norm.normalize(truth) ** 2).mean()), rel_tol=1e-5)
    # the stored labels are what the IDM computes
    again = idm.label_demos(checkpoint, videos, free[:1])
    with np.load(checkpoint / idm.LABELS_FILE) as stored:
        np.testing.assert_array_equal(again[free[0]], stored[free[0]])


def test_vpt_trains_on_labeled_and_pseudo_labeled_episodes(videos, idm_stage, tmp_path):
    checkpoint, _ = idm_stage
    spec = policy_spec("vpt")
    fields = {**spec.presets["small"], **spec.fixed, **TINY_POLICY}
    data = training_data(videos, VPTPolicy.needs(VPTPolicy.config_class.from_dict(fields)), tmp_path, 1, progress=False)
    shapes = VPTPolicy.shape_overrides(data)
    with torch.random.fork_rng():
        _, train_set, extra = VPTPolicy.build_training(
            lambda **d: VPTPolicy.config_class.from_dict({**shapes, **d, **fields}), data,
            {"inverse_dynamics": checkpoint})  # fmt: skip
    with Dataset(videos) as ds:
        free = action_free_training_demos(ds)
        stored = {d: ds.episode(d, keys=[]).actions for d in free}
    assert sorted(train_set.data) == sorted(data.demos + free) and extra["pseudo_labeled"]["episodes"] == len(free)
    with np.load(checkpoint / idm.LABELS_FILE) as labels:
        for demo in free:  # trained on the IDM's labels, never on the actions kept for analysis
            np.testing.assert_allclose(train_set.data[demo][0], data.action_norm.normalize(labels[demo]), rtol=1e-6)
            assert not np.allclose(train_set.data[demo][0], data.action_norm.normalize(stored[demo]))

    # trained end to end, saved, loaded by name and acting
    result = train_policy("vpt", videos, _train_cfg(tmp_path / "vpt", 2), upstream={"inverse_dynamics": checkpoint},
                          labeled_per_task=1, overrides=TINY_POLICY)  # fmt: skip
    policy = load_policy(result.last_path)
    assert isinstance(policy, VPTPolicy) and policy.policy_type == "vpt" and policy.config.bc_mode
    with Dataset(videos) as ds:
        ep = ds.episode(free[0])
    policy.reset(ep.instruction)
    action = policy.select_action({k: v[0] for k, v in ep.obs.items()})
    assert action.shape == (4,) and np.isfinite(action).all()


def test_a_vpt_epoch_holds_every_labeled_window_once_and_cycles_through_the_pseudo_labeled(videos, idm_stage,
                                                                                            tmp_path):  # fmt: skip
    from anytraj.policies.vpt.configuration_vpt import VPTPolicyConfig
    from anytraj.policies.vpt.policy import MixedWindowDataset

    checkpoint, _ = idm_stage
    spec = policy_spec("vpt")
    fields = {**spec.presets["small"], **spec.fixed, **TINY_POLICY, "pseudo_ratio": 0.5}
    data = training_data(videos, VPTPolicy.needs(VPTPolicyConfig.from_dict(fields)), tmp_path, 1, progress=False)
    shapes = VPTPolicy.shape_overrides(data)
    with torch.random.fork_rng():
        _, train_set, extra = VPTPolicy.build_training(
            lambda **d: VPTPolicyConfig.from_dict({**shapes, **d, **fields}), data,
            {"inverse_dynamics": checkpoint})  # fmt: skip
    assert isinstance(train_set, MixedWindowDataset)
    labeled = [i for i, (d, _) in enumerate(train_set.samples) if d in data.demos]
    pseudo = len(train_set.samples) - len(labeled)
    per_epoch = round(0.5 * len(labeled))
    assert 0 < per_epoch < pseudo and len(train_set) == len(labeled) + per_epoch == extra["pseudo_labeled"][
        "windows_per_epoch"]  # fmt: skip
    seen: list[int] = []
    epochs = math.ceil(pseudo / per_epoch)
    for epoch in range(epochs):
        train_set.set_epoch(epoch)
        windows = [train_set.window(i) for i in range(len(train_set))]
        assert windows[: len(labeled)] == labeled  # every labeled window, once, each epoch (as in BC)
        assert not set(windows[len(labeled) :]) & set(labeled)
        seen += windows[len(labeled) :]
    assert set(seen) == set(range(len(train_set.samples))) - set(labeled)  # the epochs cycle through all of them
    train_set.set_epoch(1)
    item = train_set[len(labeled)]  # a pseudo-labeled window reads its pseudo-labels
    demo, t = train_set.samples[train_set.window(len(labeled))]
    torch.testing.assert_close(item["actions"][-1], torch.from_numpy(train_set.data[demo][0][t]))
    with pytest.raises(IndexError):
        train_set[len(train_set)]
    # no ratio: the first entries' mix (every window every epoch), and the config hashes as BC's class did
    assert "pseudo_ratio" not in VPTPolicyConfig.from_dict({**fields, "pseudo_ratio": None}).to_dict()
    with pytest.raises(ValueError, match="pseudo_ratio must be > 0"):
        VPTPolicyConfig(pseudo_ratio=0.0)


def test_actions_override_replaces_only_the_episodes_it_names(tiny_dataset):
    with Dataset(tiny_dataset) as ds:
        labeled = [d for d in ds.demo_names if ds.attrs(d)["has_actions"]]
        free = [d for d in ds.demo_names if not ds.attrs(d)["has_actions"]]
        length = ds.length(free[0])
    norm, proprio = Normalizer(np.zeros(4, np.float32), np.full(4, 2.0, np.float32)), Normalizer.fit(np.zeros((2, 8)))
    cfg = PolicyWindowConfig(frame_history=2)
    args = (tiny_dataset, labeled + free[:1], ["agentview"], None, _embeddings(tiny_dataset), norm, proprio, cfg)
    with pytest.raises(ValueError, match="action-free episode given to policy training"):
        PolicyWindowDataset(*args)
    override = {free[0]: np.full((length, 4), 0.5, np.float32)}
    data = PolicyWindowDataset(*args, actions_override=override)
    plain = PolicyWindowDataset(args[0], labeled, *args[2:])
    assert np.all(data.data[free[0]][0] == 0.25)  # normalized: (0.5 - 0) / 2
    for demo in labeled:  # the other episodes exactly as without an override
        np.testing.assert_array_equal(data.data[demo][0], plain.data[demo][0])
        torch.testing.assert_close(data[labeled.index(demo)], plain[labeled.index(demo)])
    with pytest.raises(ValueError, match="actions for its"):
        PolicyWindowDataset(*args, actions_override={free[0]: override[free[0]][:-1]})


def _embeddings(dataset: str) -> dict[str, np.ndarray]:
    with Dataset(dataset) as ds:
        return {str(ds.attrs(d)["instruction"]): np.zeros(384, np.float32) for d in ds.demo_names}


# -- R3M ------------------------------------------------------------------------------------------


def test_r3m_losses_by_hand():
    torch.manual_seed(0)
    model = R3MModel(r3m_config_from_preset("tiny", image_size=32, text_dim=3))
    # one video, embeddings on a line: first = s0 = 0, s1 = 1, s2 = 3 (no other videos: no cross negatives)
    z = torch.zeros(1, 4, model.config.embed_dim)
    z[0, :, 0] = torch.tensor([0.0, 0.0, 1.0, 3.0])  # (1, 4, E) on one axis
    text = torch.zeros(1, 3)
    parts = model.objective(z, text)
    # anchor s0: positive s1 at -1, negative s2 at -3; anchor s2: positive s1 at -2, negative s0 at -3
    expected = (math.log(1 + math.exp(-2)) + math.log(1 + math.exp(-1))) / 2
    assert math.isclose(parts["tcn"].item(), expected, rel_tol=1e-5)
    assert math.isclose(parts["l1"].item(), 4 / 4) and math.isclose(parts["l2"].item(), 4 / 4)  # |0|,|0|,|1|,|3|
    assert parts["tcn_acc"].item() == 1.0
    # s1 farther than s2 from s0 (wrong order): a higher time-contrastive loss
    wrong = z[:, [0, 1, 3, 2]]
    assert model.objective(wrong, text)["tcn"].item() > parts["tcn"].item()
    # the language term: the positive (first, s2) among (first, s0), (first, s1) (other videos of the same task
    # are no negatives)
    logits = torch.tensor([[2.0, 0.0, float("-inf")]])
    assert math.isclose(info_nce(logits).item(), math.log(1 + math.exp(-2)), rel_tol=1e-6)

    # two videos of different instructions: each one's (first, s2) is a negative for the other's instruction
    z2 = torch.randn(2, 4, model.config.embed_dim)
    two = torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    same = torch.tensor([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    assert model.objective(z2, two)["lang"].item() != model.objective(z2, same)["lang"].item()


def test_a_few_r3m_steps_lower_the_time_contrastive_loss_on_real_triplets(videos):
    with Dataset(videos) as ds:
        demos, views = training_videos(ds), ds.views()
        texts = {str(ds.attrs(d)["instruction"]) for d in demos}
    embeddings = {t: np.eye(384, dtype=np.float32)[i] for i, t in enumerate(sorted(texts))}
    data = pretrain.R3MVideoDataset(Path(videos), demos, views, embeddings, shift_pad=0)
    batch = torch.utils.data.default_collate([data[i] for i in range(len(data))])  # every video, one triplet each
    torch.manual_seed(0)
    model = R3MModel(r3m_config_from_preset("tiny", image_size=64, lang_weight=0.0))
    before = model.objective(model.embed(batch["frames"].flatten(0, 1)).view(len(data), 4, -1), batch["text_emb"])
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    for _ in range(15):
        loss, _ = model(batch)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    with torch.no_grad():
        after = model.objective(model.embed(batch["frames"].flatten(0, 1)).view(len(data), 4, -1), batch["text_emb"])
    assert after["tcn"].item() < before["tcn"].item()
    assert data[0]["frames"].shape == (4, 3, 64, 64) and torch.equal(data[0]["frames"], data[0]["frames"])


def test_the_r3m_stage_checks_its_encoder_on_held_out_videos(videos, r3m_stage):
    checkpoint, summary = r3m_stage
    metrics = summary["metrics"]
    with Dataset(videos) as ds:
        assert metrics["training videos"] == 2 * len(training_videos(ds))
        held_out = len(held_out_videos(ds))
    assert metrics["held-out triplets"] == held_out * 2 * 16  # 16 triplets per held-out (episode, view)
    for key in ("held-out time-contrastive accuracy", "held-out time-contrastive accuracy, untrained encoder"):
        assert 0.0 <= metrics[key] <= 1.0
    assert "Ego4D" in summary["note"]  # the report says the pre-training is in-domain
    assert (checkpoint / "model.safetensors").stat().st_size < 8 * 2**20


def test_r3m_policy_starts_from_the_pretrained_encoder_and_fine_tunes_it(videos, r3m_stage, tmp_path):
    checkpoint, _ = r3m_stage
    pretrained, _ = pretrain.load_r3m(checkpoint)
    spec = policy_spec("r3m")
    fields = {**spec.presets["small"], **spec.fixed, **TINY_POLICY}
    data = training_data(videos, R3MPolicy.needs(R3MPolicy.config_class.from_dict(fields)), tmp_path, 1, progress=False)
    shapes = R3MPolicy.shape_overrides(data)
    with torch.random.fork_rng():
        policy, train_set, extra = R3MPolicy.build_training(
            lambda **d: R3MPolicy.config_class.from_dict({**shapes, **d, **fields}), data, {"r3m_encoder": checkpoint}
        )
    assert extra["r3m_encoder_source"] == str(checkpoint)
    for name, value in pretrained.encoder.state_dict().items():
        torch.testing.assert_close(policy.trunk.state_dict()[name], value, rtol=0, atol=0)
    assert all(enc.trunk is policy.trunk for enc in policy.image_encoders)  # one trunk, every view
    assert policy.config.num_patches == (64 // 32) ** 2

    batch = torch.utils.data.default_collate([train_set[i] for i in range(4)])
    first = policy.trunk.stem[0].weight.detach().clone()
    before = policy.predict_actions(batch)
    optimizer = torch.optim.SGD(policy.parameters(), lr=0.1)
    loss, _ = policy(batch)
    loss.backward()
    optimizer.step()  # the BC loss reaches the encoder: it is fine-tuned end to end
    assert not torch.equal(policy.trunk.stem[0].weight, first)
    assert not torch.allclose(policy.predict_actions(batch), before)


def test_by_the_converge_rule_the_stages_are_validated_on_held_out_videos_and_hand_on_their_best(
    videos, tmp_path, monkeypatch
):
    import json

    from anytraj.policies.upstream import chosen_checkpoint

    monkeypatch.setattr(pretrain, "MAX_EPOCHS", 10)  # a cap the tiny test can reach: 2 validations of 5 epochs
    budget = stage_budget(benchmark_config("tiny", budget="converge", labeled_per_task=1, policy_epochs=3,
                                           early_stop_patience=1))  # fmt: skip
    steps_budget = stage_budget(benchmark_config("tiny", labeled_per_task=1))
    for stage, kind in ((idm, "idm"), (pretrain, "r3m")):
        config = stage.stage_config(budget)
        assert "validation" in config and "validation" not in stage.stage_config(steps_budget)
        assert config["train"]["max_steps"] is None and config["train"]["early_stop_patience"] == 1
        run_dir = tmp_path / kind
        summary = stage.run_stage(UpstreamRun(Path(videos), run_dir, config, progress=False))
        assert stage.stage_checkpoint(run_dir) == chosen_checkpoint(run_dir) == run_dir / "best"
        curve = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
        losses = [e["valid/loss"] for e in curve if "valid/loss" in e]
        assert len(losses) >= 2 and all(math.isfinite(v) for v in losses)
        assert 1 <= summary["metrics"]["epochs"] <= config["train"]["epochs"]
        assert summary["metrics"]["stopped early"] == (summary["metrics"]["epochs"] < config["train"]["epochs"])
    assert (tmp_path / "idm" / "best" / idm.LABELS_FILE).exists()  # the best IDM labels the videos
    assert [e for e in curve if "valid/accuracy" in e]  # R3M's held-out time-contrastive accuracy, every validation
    # the validation of one checkpoint is one number: fixed triplets, fixed batches
    validate = pretrain.held_out_validation(Path(videos))
    assert validate(tmp_path / "r3m" / "best") == validate(tmp_path / "r3m" / "best")


def test_missing_upstream_checkpoints_name_the_kind(videos, tmp_path):
    for name, kind in (("r3m", "r3m_encoder"), ("vpt", "inverse_dynamics")):
        with pytest.raises(ValueError, match=f"needs an upstream '{kind}' checkpoint"):
            train_policy(name, videos, _train_cfg(tmp_path / name, 1), labeled_per_task=1, overrides=TINY_POLICY)
        with pytest.raises(FileNotFoundError, match=r"no model\.safetensors"):
            train_policy(name, videos, _train_cfg(tmp_path / name, 1), upstream={kind: tmp_path}, labeled_per_task=1,
                         overrides=TINY_POLICY)  # fmt: skip


# -- the benchmark ----------------------------------------------------------------------------------


def test_stage_fingerprints_are_stable_and_follow_their_budget(tmp_path):
    def fps(out: str, **overrides) -> dict[str, str]:
        plan = plan_benchmark(
            benchmark_config("tiny", methods=["vpt", "r3m"], **overrides), tmp_path / out, progress=False
        )
        return {name: step.fp for name, step in plan.upstream.items()}

    base = fps("a")
    assert set(base) == {"inverse_dynamics", "r3m_encoder"} and fps("b") == base  # another machine: the same
    steps = fps("c", policy_max_steps=3)  # the IDM follows the policy budget, R3M the pre-training budget
    assert steps["inverse_dynamics"] != base["inverse_dynamics"] and steps["r3m_encoder"] == base["r3m_encoder"]
    longer = fps("d", tracks_max_steps=3)
    assert longer["r3m_encoder"] != base["r3m_encoder"] and longer["inverse_dynamics"] == base["inverse_dynamics"]
    cpu = pretrain.stage_config(stage_budget(benchmark_config("cpu")))["train"]
    assert cpu["max_steps"] == pretrain.MAX_STEPS  # mw10 trains the track transformer by epochs: R3M gets the cap


def test_one_methods_overrides_change_only_its_fingerprints(tmp_path):
    def train_fps(out: str, **overrides) -> dict[str, str]:
        plan = plan_benchmark(benchmark_config("tiny", methods=["vpt", "bc"], seeds=1, **overrides), tmp_path / out,
                              progress=False)  # fmt: skip
        return {method.name: train.fp for method, _, train, *_ in plan.runs}

    base = train_fps("a")
    mixed = train_fps("b", method_overrides={"vpt": {"pseudo_ratio": 1.0}})
    assert mixed["bc"] == base["bc"] and mixed["vpt"] != base["vpt"]
    with pytest.raises(ValueError, match=r"method_overrides names \['dp'\], which this benchmark does not run"):
        train_fps("c", method_overrides={"dp": {"unet_width": 32}})
    with pytest.raises(ValueError, match="pseudo_ratio"):  # a field the method's config lacks, before any output
        train_fps("d", method_overrides={"bc": {"pseudo_ratio": 1.0}})
    with pytest.raises(ValueError, match="must map method names to dicts"):
        benchmark_config("tiny", method_overrides={"vpt": 1.0})
    assert not (tmp_path / "c").exists() and not (tmp_path / "d").exists()


@pytest.mark.e2e
def test_tiny_benchmark_runs_vpt_and_r3m_and_restores_their_stages(videos, tmp_path):
    store = tmp_path / "results"
    cfg = benchmark_config("tiny", methods=["vpt", "r3m"], seeds=1, dataset=videos, labeled_per_task=1,
                           results=str(store))  # fmt: skip
    results = run_benchmark(cfg, tmp_path / "a", progress=False)
    assert list(results["methods"]) == ["vpt", "r3m"]
    for method in results["methods"].values():
        assert set(method["seeds"]["0"]["tasks"]) == set(TASKS)
    stages = {s["name"]: s for s in results["stages"]}
    assert "track_transformer" not in stages and not stages["inverse_dynamics"]["skipped"]
    pre = results["pretraining"]
    assert set(pre) == {"inverse_dynamics", "r3m_encoder"}
    assert "held-out action MSE, mean action" in pre["inverse_dynamics"]["summary"]["metrics"]
    assert "held-out time-contrastive accuracy" in pre["r3m_encoder"]["summary"]["metrics"]
    report = (store / "report.md").read_text()
    assert "## Pre-training stages" in report and "held-out action MSE, IDM" in report and "Ego4D" in report
    for kind in ("inverse_dynamics", "r3m_encoder"):
        assert (store / "upstream" / kind / "checkpoint" / "model.safetensors").exists()
    assert (store / "upstream" / "inverse_dynamics" / "checkpoint" / idm.LABELS_FILE).exists()
    for name, cls in (("vpt", VPTPolicy), ("r3m", R3MPolicy)):
        policy = load_policy(tmp_path / "a" / "policies" / "seed0" / name / "last")
        assert type(policy) is cls

    # another machine, one more seed: both stages come from the results folder, not retrained
    again = run_benchmark(benchmark_config("tiny", methods=["vpt", "r3m"], seeds=2, dataset=videos,
                                           labeled_per_task=1, results=str(store)), tmp_path / "b", progress=False)  # fmt: skip
    stages = {s["name"]: s for s in again["stages"]}
    assert stages["inverse_dynamics"]["source"] == "results" and stages["r3m_encoder"]["source"] == "results"
    assert not stages["seed1/vpt/train"]["skipped"] and "seed0/vpt/train" not in stages
    assert again["pretraining"] == results["pretraining"]

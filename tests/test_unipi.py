"""UniPi and UniPi-Replan: the video diffusion model (shapes, min-SNR v-prediction loss, DDIM sampling, EMA,
seeded training), its upstream stages and their held-out check, the goal-conditioned dataset, plan following
and replanning against a recomputation from scratch, and both policies in the tiny benchmark.

The plug-in contract (training, reloading in a fresh process, overfitting a batch) runs for both names in
tests/test_policy_plugins.py."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from anytraj.benchmark.config import benchmark_config, stage_budget
from anytraj.benchmark.pipeline import plan_benchmark, run_benchmark
from anytraj.data.format import Dataset
from anytraj.data.policy_windows import Normalizer, PolicyWindowConfig
from anytraj.data.splits import held_out_videos, training_videos
from anytraj.envs.collect import CollectConfig, collect
from anytraj.policies import load_policy, policy_config, train_policy
from anytraj.policies.factory import policy_spec, training_data
from anytraj.policies.unipi import video_model
from anytraj.policies.unipi.configuration_unipi import VideoModelConfig, video_model_config
from anytraj.policies.unipi.modeling_unipi import VideoDiffusionModel, ema_decay, resize_frames
from anytraj.policies.unipi.policy import GoalWindowDataset, UniPiPolicy, sample_goal
from anytraj.policies.unipi.video_model import SAMPLE_STEP_CANDIDATES
from anytraj.policies.upstream import UpstreamRun
from anytraj.training.config import TrainConfig

TASKS = ["reach", "button-press-topdown"]
TINY_POLICY = {"spatial_dim": 32, "spatial_depth": 1, "spatial_heads": 2, "temporal_dim": 32, "temporal_depth": 1,
               "temporal_heads": 2, "head_hidden": 64, "frame_history": 2, "dropout": 0.0}  # fmt: skip


def _train_cfg(out: Path, steps: int, batch: int = 4, seed: int = 0) -> TrainConfig:
    return TrainConfig(out_dir=str(out), max_steps=steps, batch_size=batch, lr=1e-3, warmup_steps=0, precision="fp32",
                       progress=False, tensorboard=False, log_every=1, seed=seed)  # fmt: skip


def _batch(config: VideoModelConfig, B: int = 4, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    s, N = config.image_size, config.num_frames
    return {"cond": torch.rand(B, 3, s, s, generator=g), "frames": torch.rand(B, N, 3, s, s, generator=g),
            "text_emb": torch.randn(B, config.text_dim, generator=g)}  # fmt: skip


def _small(frames: np.ndarray, size: int) -> torch.Tensor:
    """(T, H, W, 3) uint8 -> (T, 3, size, size) in [0, 1], area-resized and rounded to uint8 as the models see them."""
    x = torch.from_numpy(frames).permute(0, 3, 1, 2).float() / 255
    return (resize_frames(x, size) * 255).round() / 255


@pytest.fixture(scope="module")
def videos(tmp_path_factory) -> str:
    """2 tasks x 4 episodes at 64 px: per task 1 labeled, 2 action-free training videos, 1 held out (valid)."""
    path = tmp_path_factory.mktemp("videos") / "videos.h5"
    collect(path, CollectConfig(tasks=TASKS, episodes_per_task=4, labeled_per_task=1, image_size=64, seed=0),
            workers=1, progress=False)  # fmt: skip
    return str(path)


@pytest.fixture(scope="module")
def stages(videos, tmp_path_factory) -> dict[str, tuple[Path, dict]]:
    """Both video-model stages exactly as the tiny benchmark runs them (its 2-step budget, the stage's own
    "small" preset at 32 px): kind -> (checkpoint, summary)."""
    out = {}
    for kind in (video_model.PLAN_KIND, video_model.REPLAN_KIND):
        run_dir = tmp_path_factory.mktemp("run") / kind  # the benchmark's layout: out/<stage>/
        config = video_model.stage_config(kind, stage_budget(benchmark_config("tiny", labeled_per_task=1)))
        summary = video_model.run_stage(UpstreamRun(Path(videos), run_dir, config, progress=False))
        out[kind] = (video_model.stage_checkpoint(run_dir), summary)
    return out


@pytest.fixture(scope="module")
def policies(videos, stages, tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("unipi")
    upstream = {kind: checkpoint for kind, (checkpoint, _) in stages.items()}
    return {name: train_policy(name, videos, _train_cfg(root / name, 3), upstream=upstream, labeled_per_task=1,
                               overrides=TINY_POLICY).last_path for name in ("unipi", "unipi_replan")}  # fmt: skip


# -- the video model ------------------------------------------------------------------------------------


def test_the_video_model_stacks_the_frames_and_reads_its_condition_frame_text_and_step():
    torch.manual_seed(0)
    config = video_model_config("tiny", "plan")
    model = VideoDiffusionModel(config).eval()
    unet = model.net.unet
    assert unet.config.in_channels == 3 + 3 * 7 and unet.config.out_channels == 3 * 7
    assert unet.config.class_embed_type == "identity"  # the instruction is added to the timestep embedding
    batch = _batch(config, B=2)
    x = torch.cat([batch["cond"] * 2 - 1, batch["frames"].flatten(1, 2) * 2 - 1], dim=1)
    steps, text = torch.tensor([10, 60]), batch["text_emb"]
    with torch.no_grad():
        # GroupNorm and a zero-initialized output conv: perturb the last layer to see every input's effect
        torch.nn.init.normal_(unet.conv_out.weight, std=0.1)
        out = model.net(x, steps, text)
        assert out.shape == (2, 21, 16, 16)
        assert not torch.allclose(model.net(x, steps, text + 1.0), out)  # the instruction
        assert not torch.allclose(model.net(x, steps + 5, text), out)  # the diffusion step
        moved = x.clone()
        moved[:, :3] += 0.5  # the condition frame
        assert not torch.allclose(model.net(moved, steps, text), out)
        # samples are independent of their batch (GroupNorm, no batch statistics)
        torch.testing.assert_close(model.net(x[:1], steps[:1], text[:1]), out[:1], atol=1e-5, rtol=1e-4)
    replan = VideoDiffusionModel(video_model_config("tiny", "replan"))
    assert replan.net.unet.config.in_channels == 6 and replan.config.frame_stride == 8
    small = video_model_config("small", "plan")
    assert small.image_size == 32 and small.block_out_channels == (32, 64, 64) and small.train_timesteps == 100
    assert small.beta_schedule == "squaredcos_cap_v2" and small.text_drop_prob == 0.1
    with pytest.raises(ValueError, match="not multiples of norm_groups"):
        VideoModelConfig(width=12)
    with pytest.raises(ValueError, match="must be divisible by 2"):
        VideoModelConfig(image_size=30)
    with pytest.raises(ValueError, match="not a multiple of attention_head_dim"):
        VideoModelConfig(attention_head_dim=48)


def test_the_schedule_is_cosine_and_the_loss_is_min_snr_weighted_v_prediction():
    torch.manual_seed(0)
    config = video_model_config("tiny", "plan", text_drop_prob=0.5)
    model = VideoDiffusionModel(config)
    # the squaredcos_cap_v2 schedule (Nichol & Dhariwal): abar(t) = f(t) / f(0), f(t) = cos((t / T + 0.008) / 1.008
    # * pi / 2)^2, through betas capped at 0.999
    f = [math.cos((t / 100 + 0.008) / 1.008 * math.pi / 2) ** 2 for t in range(101)]
    betas = torch.tensor([min(1 - f[t + 1] / f[t], 0.999) for t in range(100)], dtype=torch.float64)
    torch.testing.assert_close(model.alphas_cumprod, torch.cumprod(1 - betas, 0).float())
    with torch.no_grad():  # every input matters: a non-zero output layer and null embedding
        torch.nn.init.normal_(model.net.unet.conv_out.weight, std=0.1)
        model.null_text.normal_()
    batch = _batch(config, B=8)
    terms = model.loss_terms(batch, generator=torch.Generator().manual_seed(1))
    # the same draws in the same order by hand: noise, steps, which instructions are replaced by the null one
    g = torch.Generator().manual_seed(1)
    x0 = batch["frames"].flatten(1, 2) * 2 - 1  # (B, 3N, s, s) in [-1, 1]
    noise = torch.randn(x0.shape, generator=g)
    steps = torch.randint(0, 100, (8,), generator=g)
    drop = torch.rand(8, generator=g) < 0.5
    assert drop.any() and not drop.all()
    abar = model.alphas_cumprod[steps].view(-1, 1, 1, 1)
    noisy = abar.sqrt() * x0 + (1 - abar).sqrt() * noise
    v = abar.sqrt() * noise - (1 - abar).sqrt() * x0  # the v-prediction target
    text = torch.where(drop[:, None], model.null_text.expand(8, -1), batch["text_emb"])
    with torch.no_grad():
        pred = model.net(torch.cat([batch["cond"] * 2 - 1, noisy], dim=1), steps, text)
    mse = (pred - v).pow(2).mean(dim=(1, 2, 3))  # (B,)
    snr = abar.flatten() / (1 - abar.flatten())
    torch.testing.assert_close(terms["loss"].detach(), (snr.clamp(max=5.0) / (snr + 1) * mse).mean())
    torch.testing.assert_close(terms["v_mse"].detach(), mse.mean())
    assert torch.equal(terms["steps"], steps)
    unweighted = VideoDiffusionModel(video_model_config("tiny", "plan", min_snr_gamma=0.0))
    with torch.no_grad():
        terms = unweighted.loss_terms(batch, generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(terms["loss"], terms["v_mse"])


def test_a_few_steps_lower_the_loss_on_frames_that_drift():
    torch.manual_seed(0)
    model = VideoDiffusionModel(video_model_config("tiny", "plan", text_drop_prob=0.0))
    # smooth frames that drift to the right: something a UNet can learn in a few steps
    g = torch.Generator().manual_seed(0)
    cond = torch.nn.functional.interpolate(torch.rand(4, 3, 4, 4, generator=g), size=16, mode="bilinear")
    batch = {"cond": cond, "frames": torch.stack([torch.roll(cond, k, dims=-1) for k in range(1, 8)], dim=1),
             "text_emb": torch.randn(4, 384, generator=g)}  # fmt: skip

    def fixed_loss() -> float:  # the same noise and steps every time
        with torch.no_grad():
            return model.loss_terms(batch, generator=torch.Generator().manual_seed(1))["loss"].item()

    before = fixed_loss()
    optimizer = torch.optim.Adam(model.net.parameters(), lr=3e-3)
    model.train()
    for _ in range(25):
        loss, metrics = model(batch)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        assert set(metrics) == {"loss", "v_mse"}
    assert fixed_loss() < 0.85 * before


def test_ddim_sampling_is_shaped_seeded_and_runs_the_configured_steps():
    torch.manual_seed(0)
    config = video_model_config("tiny", "plan", sample_steps=3)
    model = VideoDiffusionModel(config).eval()
    torch.nn.init.normal_(model.ema.unet.conv_out.weight, std=0.1)
    batch = _batch(config, B=2)
    calls = []
    handle = model.ema.register_forward_hook(lambda module, args, out: calls.append(args[0].shape[0]))
    out = model.sample(batch["cond"], batch["text_emb"], generator=torch.Generator().manual_seed(0))
    assert out.shape == (2, 7, 3, 16, 16) and out.min() >= 0.0 and out.max() <= 1.0
    assert calls == [2, 2, 2]  # three DDIM steps, one pass each without guidance
    again = model.sample(batch["cond"], batch["text_emb"], generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(again, out, rtol=0, atol=0)
    other = model.sample(batch["cond"], batch["text_emb"], generator=torch.Generator().manual_seed(1))
    assert not torch.allclose(other, out)
    calls.clear()
    guided = model.sample(batch["cond"], batch["text_emb"], steps=5, guidance_scale=3.0,
                          generator=torch.Generator().manual_seed(0))  # fmt: skip
    assert calls == [4] * 5 and guided.shape == out.shape  # the null-text pass rides in the same batch
    handle.remove()
    # a 64 px condition frame is area-resized to the model's 16 px
    big = torch.rand(1, 3, 64, 64)
    torch.testing.assert_close(resize_frames(big, 16), big.view(1, 3, 16, 4, 16, 4).mean(dim=(3, 5)))
    assert model.sample(big, batch["text_emb"][:1]).shape == (1, 7, 3, 16, 16)


def test_the_ema_follows_diffusers_decay_and_the_export_samples_with_it():
    from diffusers.training_utils import EMAModel

    config = video_model_config("tiny", "replan")
    reference = EMAModel([torch.nn.Parameter(torch.zeros(1))], power=0.75, inv_gamma=1.0, decay=0.999,
                         min_decay=0.0, use_ema_warmup=True)  # fmt: skip
    for step in (0, 1, 5, 100, 10**6):
        assert math.isclose(ema_decay(step, config), reference.get_decay(step + 1), rel_tol=1e-12, abs_tol=1e-15)
    torch.manual_seed(0)
    model = VideoDiffusionModel(config)
    optimizer = torch.optim.SGD(model.parameters(), lr=0.5)
    batch = _batch(config)
    model.train()
    for _ in range(3):
        loss, _ = model(batch)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    assert int(model.ema_step) == 3 and all(not p.requires_grad for p in model.ema.parameters())
    live = dict(model.net.named_parameters())
    assert any(not torch.equal(p, live[n]) for n, p in model.ema.named_parameters())
    sampler = model.sampler()
    assert sampler.ema is None and not sampler.config.use_ema
    for name, p in sampler.net.named_parameters():
        torch.testing.assert_close(p, dict(model.ema.named_parameters())[name], rtol=0, atol=0)
    generator = torch.Generator
    torch.testing.assert_close(sampler.sample(batch["cond"], batch["text_emb"], generator=generator().manual_seed(0)),
                               model.sample(batch["cond"], batch["text_emb"], generator=generator().manual_seed(0)))  # fmt: skip


@pytest.mark.e2e
def test_training_is_seeded(videos, tmp_path):
    """The same seed trains the same weights (initialization, clip starts, noise, steps, text dropout); another
    seed does not."""

    def trained(name: str, seed: int) -> dict[str, torch.Tensor]:
        result = video_model.train_video_model(videos, _train_cfg(tmp_path / name, 2, seed=seed), "replan", "tiny")
        model, _ = video_model.load_video_model(result.last_path)
        return model.state_dict()

    first, again, other = trained("a", 0), trained("b", 0), trained("c", 1)
    assert first.keys() == again.keys()
    assert all(torch.equal(first[k], again[k]) for k in first)
    assert any(not torch.equal(first[k], other[k]) for k in first)


def test_clips_are_spaced_to_the_episode_end_or_by_the_stride(videos):
    np.testing.assert_array_equal(video_model.clip_indices(50, 0, 7, None), [7, 14, 21, 28, 35, 42, 49])
    np.testing.assert_array_equal(video_model.clip_indices(40, 10, 7, None), [14, 18, 22, 26, 30, 34, 39])
    np.testing.assert_array_equal(video_model.clip_indices(50, 45, 3, 8), [49, 49, 49])
    np.testing.assert_array_equal(video_model.clip_indices(50, 8, 1, 8), [16])
    with Dataset(videos) as ds:
        demos = training_videos(ds)
        assert not set(demos) & set(held_out_videos(ds))
        texts = {str(ds.attrs(d)["instruction"]) for d in demos}
        ep = ds.episode(demos[0], keys=["agentview_rgb"])
    config = video_model_config("tiny", "plan", random_start=False)
    data = video_model.VideoClipDataset(Path(videos), demos, config, {t: np.zeros(384, np.float32) for t in texts})
    assert len(data) == len(demos)
    item = data[0]
    assert item["cond"].shape == (3, 16, 16) and item["frames"].shape == (7, 3, 16, 16)
    frames = torch.from_numpy(ep.obs["agentview_rgb"]).permute(0, 3, 1, 2).float() / 255  # (T, 3, 64, 64)
    small = (resize_frames(frames, 16) * 255).round() / 255  # area-resized, kept as uint8
    torch.testing.assert_close(item["frames"], small[video_model.clip_indices(ep.length, 0, 7, None)])
    torch.testing.assert_close(item["cond"], small[0])
    data.config = video_model_config("tiny", "plan")  # random start: drawn anew from (seed, epoch, index)
    conds = []
    for epoch in range(4):
        data.set_epoch(epoch)
        conds.append(data[0]["cond"])
        torch.testing.assert_close(data[0]["cond"], conds[-1])
    assert any(not torch.equal(conds[0], c) for c in conds[1:])


def test_the_stages_train_on_training_videos_and_check_held_out_plans(videos, stages):
    with Dataset(videos) as ds:
        n_train, held_out = len(training_videos(ds)), held_out_videos(ds)
        lengths = [ds.length(d) for d in held_out]
    for kind, (checkpoint, summary) in stages.items():
        metrics = summary["metrics"]
        assert metrics["training videos"] == n_train and metrics["resolution (px)"] == 32
        clips = len(held_out) if kind == "video_model" else sum(len(range(0, T - 1, 8)) for T in lengths)
        assert metrics["held-out clips"] == clips and summary["details"]["videos"] == len(held_out)
        for key in ("held-out generation MSE", "held-out MSE, copying the condition frame"):
            assert 0.0 < metrics[key] < 1.0
        per_frame = summary["details"]["copy_mse_per_frame"]
        assert len(per_frame) == (7 if kind == "video_model" else 1)
        # the exported checkpoint holds the EMA weights only, and the strips of generated next to real frames
        model, meta = video_model.load_video_model(checkpoint)
        assert model.ema is None and "EMA" in meta["weights"] and meta["dataset"]["videos"] == n_train
        assert (checkpoint / "model.safetensors").stat().st_size < 8 * 2**20
        from PIL import Image

        with Image.open(checkpoint / video_model.STRIP_PNG) as png:
            width, height = png.size
        if kind == "video_model":  # per held-out video: generated row above real row, 1 + 7 tiles of 2 x 32 px
            assert (width, height) == (8 * (64 + 2), 2 * len(held_out) * (64 + 2))
        assert (checkpoint / video_model.STRIP_MP4).stat().st_size > 0
        assert "copying the condition frame" in summary["note"]
        # the report (at the results folder's root) links the strips where the results folder stores them
        assert f"(upstream/{kind}/checkpoint/{video_model.STRIP_MP4})" in summary["note"]


def test_by_the_converge_rule_the_video_model_is_validated_on_held_out_clips_and_its_best_exported(
    videos, tmp_path, monkeypatch
):
    import json

    monkeypatch.setattr(video_model, "MAX_EPOCHS", 10)  # two validations of 5 epochs at the tiny scale
    budget = stage_budget(benchmark_config("tiny", budget="converge", labeled_per_task=1, early_stop_patience=1))
    config = video_model.stage_config(video_model.PLAN_KIND, budget)
    assert config["train"]["max_steps"] is None and config["train"]["eval_every_epochs"] == 5 and "validation" in config
    run_dir = tmp_path / video_model.PLAN_KIND
    summary = video_model.run_stage(UpstreamRun(Path(videos), run_dir, config, progress=False))
    losses = [e["valid/loss"] for e in map(json.loads, (run_dir / "metrics.jsonl").read_text().splitlines())
              if "valid/loss" in e]  # fmt: skip
    assert len(losses) == 2 and all(math.isfinite(v) for v in losses)
    exported = json.loads((video_model.stage_checkpoint(run_dir) / "config.json").read_text())
    assert exported["trained_checkpoint"] == str(run_dir / "best")  # the best epoch's EMA weights are handed on
    assert summary["metrics"]["epochs"] == 10 and summary["metrics"]["stopped early"] is False
    # one checkpoint, one number: fixed clips, noise, steps and instruction drops
    validate = video_model.held_out_validation(Path(videos))
    assert validate(run_dir / "best") == validate(run_dir / "best")
    assert validate(run_dir / "best")["loss"] == pytest.approx(min(losses), rel=1e-5)


def test_the_policy_samples_with_the_ddim_step_count_best_on_held_out_videos(videos, stages, policies, tmp_path):
    """Trained with sample_steps None, the policy stores the count whose generations are closest to the held-out
    videos' true frames; each candidate's error is the held-out check's at that count. Without held-out videos
    the video model's own count is kept; a count given explicitly is used as given."""
    model, _ = video_model.load_video_model(stages[video_model.PLAN_KIND][0])
    with Dataset(videos) as ds:
        held_out = held_out_videos(ds)
        texts = {str(ds.attrs(d)["instruction"]): np.full(384, i, np.float32) for i, d in enumerate(held_out)}
    best, errors = video_model.choose_sample_steps(model, videos, texts, candidates=(1, 3, 6))
    assert set(errors) == {1, 3, 6} and errors[best] == min(errors.values()) and len(set(errors.values())) == 3
    for steps in (1, 6):
        assert (
            errors[steps]
            == video_model.generation_check(model, videos, held_out, texts, sample_steps=steps)["generated_mse"]
        )
    assert video_model.choose_sample_steps(model, videos, {}) == (model.config.sample_steps, {})  # none embedded
    import json

    for name in ("unipi", "unipi_replan"):
        stored = json.loads((policies[name] / "config.json").read_text())
        sweep = {int(k): v for k, v in stored["sample_steps_held_out_mse"].items()}
        assert set(sweep) == set(SAMPLE_STEP_CANDIDATES)
        assert stored["model_config"]["sample_steps"] == min(sweep, key=sweep.__getitem__)
    with pytest.raises(ValueError, match="sample_steps must be > 0 or None"):
        policy_config("unipi", sample_steps=0)


def test_the_check_scores_the_generated_and_the_copied_frame_against_the_true_ones(videos, stages):
    model, _ = video_model.load_video_model(stages[video_model.PLAN_KIND][0])
    with Dataset(videos) as ds:
        held_out = held_out_videos(ds)
        episodes = {d: ds.episode(d, keys=["agentview_rgb"]) for d in held_out}
    texts = {ep.instruction: np.full(384, i, np.float32) for i, ep in enumerate(episodes.values())}
    check = video_model.generation_check(model, videos, held_out, texts, seed=3)
    clips = check["arrays"]
    assert [c.demo for c in clips] == held_out and check["clips"] == len(held_out)
    for clip in clips:  # the plan from frame 0: the condition frame and the 7 frames spaced to the episode's end
        ep = episodes[clip.demo]
        frames = _small(ep.obs["agentview_rgb"], 32)
        torch.testing.assert_close(clip.cond, frames[0])
        torch.testing.assert_close(clip.true, frames[video_model.clip_indices(ep.length, 0, 7, None)])
    # the generations are the model's own from the check's seed, in one batch
    cond = torch.stack([c.cond for c in clips])
    text = torch.from_numpy(np.stack([texts[episodes[c.demo].instruction] for c in clips]))
    generated = model.sample(cond, text, generator=torch.Generator().manual_seed(3))
    torch.testing.assert_close(torch.stack([c.generated for c in clips]), generated)
    true = torch.stack([c.true for c in clips])  # (n, 7, 3, s, s)
    per_frame = {"generated": (generated - true).pow(2).mean(dim=(0, 2, 3, 4)),
                 "copy": (cond[:, None] - true).pow(2).mean(dim=(0, 2, 3, 4))}  # fmt: skip
    for name, errors in per_frame.items():
        np.testing.assert_allclose(check[f"{name}_mse_per_frame"], errors.numpy(), rtol=1e-5)
        assert math.isclose(check[f"{name}_mse"], float(errors.mean()), rel_tol=1e-5)
    assert check["copy_mse_per_frame"][-1] > check["copy_mse_per_frame"][0]  # the scene changes over the episode


@pytest.mark.parametrize("kind", [video_model.PLAN_KIND, video_model.REPLAN_KIND])
def test_the_health_check_fails_a_video_model_that_outputs_noise(kind, videos, stages, monkeypatch):
    """The held-out check of a real trained video model whose sampler is replaced by uniform noise: its plans
    score worse than copying the condition frame, so UniPi's health check fails it (and passes the trained one
    when it beats copying)."""
    from anytraj.policies.health import HealthInputs
    from anytraj.policies.unipi.health import unipi_health

    model, _ = video_model.load_video_model(stages[kind][0])
    with Dataset(videos) as ds:
        held_out = held_out_videos(ds)
        texts = {str(ds.attrs(d)["instruction"]): np.full(384, i, np.float32) for i, d in enumerate(held_out)}

    def checked(m) -> tuple[bool | None, bool | None]:
        """(all pixels, moving pixels) checks."""
        check = video_model.generation_check(m, videos, held_out, texts, seed=3)
        metrics = {"held-out generation MSE": check["generated_mse"],
                   "held-out MSE, copying the condition frame": check["copy_mse"],
                   "held-out generation MSE, moving pixels": check["generated_mse_moving"],
                   "held-out MSE, copying, moving pixels": check["copy_mse_moving"]}  # fmt: skip
        checks = unipi_health(HealthInputs("unipi", 0, {}, {kind: {"metrics": metrics}}), kind=kind)
        return checks[0].passed, checks[1].passed

    trained = video_model.generation_check(model, videos, held_out, texts, seed=3)
    assert 0 < trained["moving_fraction"] < 1 and trained["copy_mse_moving"] > trained["copy_mse"]
    assert checked(model) == (trained["generated_mse"] < trained["copy_mse"],
                              trained["generated_mse_moving"] < trained["copy_mse_moving"])  # fmt: skip
    frames = model.config.num_frames

    def noise(cond, text_emb, steps=None, guidance_scale=None, generator=None):
        return torch.rand(cond.shape[0], frames, *cond.shape[1:], generator=generator)

    def copy(cond, text_emb, steps=None, guidance_scale=None, generator=None):
        return cond[:, None].expand(-1, frames, -1, -1, -1).clone()

    monkeypatch.setattr(model, "sample", noise)
    assert checked(model) == (False, False)
    monkeypatch.setattr(model, "sample", copy)  # a model that copies cannot pass either
    assert checked(model) == (False, False)


# -- the goal-conditioned policy ------------------------------------------------------------------------


def test_goals_are_drawn_within_t_max_and_the_next_frame_a_tenth_of_the_time():
    rng = np.random.default_rng(0)
    offsets = np.array([sample_goal(100, 1000, rng, 16, 0.1) - 100 for _ in range(20_000)])
    assert offsets.min() == 1 and offsets.max() == 16
    assert abs((offsets == 1).mean() - (0.1 + 0.9 / 16)) < 0.01  # the 10 % next frame + its share of the uniform
    assert abs((offsets == 9).mean() - 0.9 / 16) < 0.01
    assert all(sample_goal(47, 50, rng, 16, 0.1) <= 49 for _ in range(100))  # clamped to the last frame
    assert sample_goal(49, 50, rng, 16, 0.1) == 49


def test_the_goal_dataset_labels_done_where_the_goal_is_reached(videos):
    with Dataset(videos) as ds:
        demo = ds.mask("labeled")[0]
        ep = ds.episode(demo)
        views = ds.views()
    norm, proprio = Normalizer(np.zeros(4, np.float32), np.ones(4, np.float32)), Normalizer.fit(np.zeros((2, 8)))
    data = GoalWindowDataset(videos, [demo], views, None, {ep.instruction: np.zeros(384, np.float32)}, norm, proprio,
                             PolicyWindowConfig(frame_history=3, augment=False), goal_view="agentview", goal_size=16,
                             t_max=4, next_frame_prob=0.5)  # fmt: skip
    frames = _small(ep.obs["agentview_rgb"], 16)
    nexts = 0
    for t in range(ep.length):
        item = data[t]
        goal = int(item["goal_step"])
        assert t < goal <= min(t + 4, ep.length - 1) or goal == t == ep.length - 1
        nexts += goal == t + 1
        torch.testing.assert_close(item["goal"], frames[goal])
        window = np.maximum(np.arange(t - 2, t + 1), 0)
        np.testing.assert_array_equal(item["done"].numpy(), (goal <= window + 1).astype(np.float32))
        assert item["images"].shape == (3, 2, 3, 64, 64)
    assert nexts > ep.length * 0.5  # p = 0.5 + 0.5 / 4
    first = [int(data[t]["goal_step"]) for t in range(ep.length)]
    assert first == [int(data[t]["goal_step"]) for t in range(ep.length)]  # drawn from (seed, epoch, index)
    data.set_epoch(1)
    assert first != [int(data[t]["goal_step"]) for t in range(ep.length)]


def _set_done(policy: UniPiPolicy, value: float) -> None:
    """Make the network's done output `value` for every input: its row of the last layer zeroed, its bias set (the
    action outputs are untouched)."""
    head, A = policy.net.policy.action_head[-1], policy.config.action_dim
    with torch.no_grad():
        head.weight[A] = 0.0
        head.bias[A] = value


def _recompute(policy: UniPiPolicy, window: list[dict[str, np.ndarray]], goal: torch.Tensor) -> tuple:
    """The network run from scratch on the raw observations of `window` with `goal`: (every frame's encoding
    (T, Dt), the newest action in the env's range)."""
    images = [np.stack([obs[f"{v}_rgb"] for v in policy.views]).transpose(0, 3, 1, 2) / 255.0 for obs in window]
    images = torch.from_numpy(np.stack(images).astype(np.float32))  # (T, V, 3, H, W)
    proprio = torch.from_numpy(np.stack([policy.proprio(obs) for obs in window]))[None]  # (1, T, P)
    with torch.no_grad():
        encodings = policy.net.encode(images, goal.expand(len(window), -1, -1, -1))  # (T, Dt)
        out = policy.net.decode(encodings[None], proprio if policy.config.use_proprio else None)[0, -1]  # (A + 1,)
    action = np.clip(policy.action_norm.unnormalize(out[: policy.config.action_dim].numpy()), -1.0, 1.0)
    return encodings, action


def _cache_error(policy: UniPiPolicy, window: list[dict[str, np.ndarray]], goal: torch.Tensor,
                 action: np.ndarray) -> float:  # fmt: skip
    """Largest gap between what the policy kept and acted on and the recomputation with `goal` (a frame encoded
    with an earlier goal differs by ~0.1 here)."""
    encodings, expected = _recompute(policy, window, goal)
    kept = torch.cat(list(policy._encodings))  # (T, Dt) the window's encodings the policy decoded
    return max(float((kept - encodings).abs().max()), float(np.abs(action - expected).max()))


def _episode(videos: str) -> tuple[str, list[dict[str, np.ndarray]]]:
    with Dataset(videos) as ds:
        ep = ds.episode(ds.mask("labeled")[0])
    return ep.instruction, [{k: v[t] for k, v in ep.obs.items()} for t in range(ep.length)]


def test_unipi_plans_once_and_moves_to_the_next_sub_goal_when_done(policies, videos):
    policy = load_policy(policies["unipi"])
    policy.precision = "fp32"  # the recomputation below runs in fp32
    assert isinstance(policy, UniPiPolicy) and not policy.config.replan and policy.config.goal_size == 32
    instruction, steps = _episode(videos)
    F = policy.config.frame_history
    # the plan is the video model's from the first frame, with the noise of the policy's sample seed and the
    # DDIM step count chosen on held-out videos when it was trained
    assert policy.config.sample_steps in SAMPLE_STEP_CANDIDATES
    expected_plan = policy.video_model.sample(
        torch.from_numpy(steps[0]["agentview_rgb"]).permute(2, 0, 1)[None].float() / 255,
        torch.from_numpy(policy.embed(instruction))[None], steps=policy.config.sample_steps,
        generator=torch.Generator().manual_seed(policy.config.sample_seed),
    )[0]  # fmt: skip
    done_at = {2, 3, 6}
    policy.reset(instruction)
    indices, worst = [], 0.0
    for t in range(10):
        _set_done(policy, 1.0 if t in done_at else 0.0)
        goal = policy.goal  # what this step follows (None before the first step: the plan's first frame)
        action = policy.select_action(steps[t])
        if t == 0:
            plan, goal = policy.plan, policy.plan[0]
            torch.testing.assert_close(plan, expected_plan)
        assert policy.plan is plan  # one plan per episode, open loop
        assert action.shape == (4,) and np.isfinite(action).all()
        # the window's frames encoded once each, again when the goal changes: the same as recomputing them all
        worst = max(worst, _cache_error(policy, steps[max(0, t - F + 1) : t + 1], goal, action))
        indices.append(int(policy.extras()["goal_index"]))
        assert float(policy.extras()["done"]) == (1.0 if t in done_at else 0.0)
    assert indices == [0, 0, 1, 2, 2, 2, 3, 3, 3, 3]  # the sub-goal followed next: i + 1 after each done
    assert worst < 1e-5
    assert torch.equal(policy.goal, plan[3]) and policy.extras()["plan"].shape == (7, 32, 32, 3)
    # done at every step: the plan is walked through to its last frame, which stays the goal; a new episode
    # plans again, from the same frame with the same noise: the same plan
    _set_done(policy, 1.0)
    policy.reset(instruction)
    for t in range(12):
        policy.select_action(steps[t])
    assert policy.goal_index == 6 and torch.equal(policy.goal, policy.plan[6])
    assert policy.plan is not plan and torch.equal(policy.plan, plan)


def test_rollout_videos_show_the_sub_goal_and_the_plan(policies, videos):
    instruction, steps = _episode(videos)
    for name, height in (("unipi", 256 + 2 * 256 // 7), ("unipi_replan", 256)):
        policy = load_policy(policies[name])
        policy.reset(instruction)
        assert policy.video_frame(steps[0]["agentview_rgb"]).shape == (256, 256, 3)  # no plan yet: the view alone
        policy.select_action(steps[0])
        extras = policy.extras()
        frame = policy.video_frame(steps[0]["agentview_rgb"])  # 64 px upscaled 4x, the sub-goal beside it
        assert frame.shape == (height, 512, 3) and frame.dtype == np.uint8
        np.testing.assert_array_equal(frame[:256, :256], steps[0]["agentview_rgb"].repeat(4, 0).repeat(4, 1))
        goal = extras["goal"].repeat(8, 0).repeat(8, 1)  # 32 px sub-goal to 256 px
        np.testing.assert_array_equal(frame[40:256, 256:], goal[40:])  # below the label


def test_unipi_replan_predicts_the_frame_h_ahead_every_h_steps(policies, videos):
    policy = load_policy(policies["unipi_replan"])
    policy.precision = "fp32"
    assert policy.config.replan and policy.config.replan_every == 8 and policy.video_model.config.num_frames == 1
    instruction, steps = _episode(videos)
    F = policy.config.frame_history
    _set_done(policy, 1.0)  # done does not move a replanning policy's goal
    generator = torch.Generator().manual_seed(policy.config.sample_seed)
    text = torch.from_numpy(policy.embed(instruction))[None]
    policy.reset(instruction)
    plans, actions, worst = [], [], 0.0
    for t in range(18):
        actions.append(policy.select_action(steps[t]))
        if t % 8 == 0:  # from the current frame, the policy's noise stream continued
            frame = torch.from_numpy(steps[t]["agentview_rgb"]).permute(2, 0, 1)[None].float() / 255
            expected = policy.video_model.sample(frame, text, steps=policy.config.sample_steps, generator=generator)
            torch.testing.assert_close(policy.plan, expected[0])
            plans.append(policy.plan)
        assert policy.plan is plans[-1] and torch.equal(policy.goal, policy.plan[0])
        worst = max(worst, _cache_error(policy, steps[max(0, t - F + 1) : t + 1], policy.goal, actions[-1]))
    assert len(plans) == 3 and policy.plan.shape == (1, 3, 32, 32) and worst < 1e-5
    policy.reset(instruction)  # the sampling noise is reseeded: the same episode again gives the same actions
    np.testing.assert_array_equal(np.stack([policy.select_action(steps[t]) for t in range(18)]), np.stack(actions))


def test_the_policy_overfits_a_tiny_batch_and_checks_what_it_is_given(videos, stages, tmp_path):
    spec = policy_spec("unipi")
    fields = {**spec.presets["small"], **spec.fixed, **TINY_POLICY}
    needs = UniPiPolicy.needs(UniPiPolicy.config_class.from_dict(fields))
    assert needs.upstream == ("video_model",)
    data = training_data(videos, needs, tmp_path, labeled_per_task=1, progress=False)
    shapes = UniPiPolicy.shape_overrides(data)
    upstream = {kind: checkpoint for kind, (checkpoint, _) in stages.items()}
    with torch.random.fork_rng():
        policy, train_set, extra = UniPiPolicy.build_training(
            lambda **d: UniPiPolicy.config_class.from_dict({**shapes, **d, **fields}), data, upstream
        )
    assert extra["video_model"] == "../video_model" and policy.config.goal_view == "agentview"
    # BC's network family: BC's widths, one more view (the goal) and one more output (done)
    inner = policy.net.policy.config
    assert inner.num_views == len(data.views) + 1 and inner.action_dim == 4 + 1 and not inner.bc_mode
    train_set.cfg.augment = False
    batch = torch.utils.data.default_collate([train_set[i] for i in range(4)])
    optimizer = torch.optim.Adam(policy.parameters(), lr=1e-3)
    policy.train()
    first = None
    for _ in range(100):
        loss, metrics = policy(batch)
        first = first if first is not None else loss.item()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    assert loss.item() < first / 5 and set(metrics) == {"loss", "action_mse", "done_mse", "done_acc"}
    with pytest.raises(ValueError, match=r"'goal' must be \(4, 3, 32, 32\)"):
        policy({**batch, "goal": torch.zeros(4, 3, 16, 16)})
    # the wrong kind of video model, a missing one, and a config that contradicts the video model are refused
    wrong = {"video_model": upstream["video_model_replan"]}
    with pytest.raises(ValueError, match="needs a plan model"):
        UniPiPolicy.build_training(lambda **d: UniPiPolicy.config_class.from_dict({**shapes, **d, **fields}), data,
                                   wrong)  # fmt: skip
    with pytest.raises(ValueError, match="needs an upstream 'video_model_replan' checkpoint"):
        train_policy("unipi_replan", videos, _train_cfg(tmp_path / "x", 1), labeled_per_task=1, overrides=TINY_POLICY)
    with pytest.raises(ValueError, match="goal_size 16 differs from the video model's 32"):
        UniPiPolicy.build_training(lambda **d: UniPiPolicy.config_class.from_dict({**shapes, **d, **fields,
                                                                                   "goal_size": 16}), data, upstream)  # fmt: skip
    with pytest.raises(ValueError, match="no tracks"):
        policy_config("unipi", "small", late_fusion=True)


def test_offline_errors_replay_with_generated_and_with_true_frames(policies, videos):
    policy = load_policy(policies["unipi_replan"])
    with Dataset(videos) as ds:
        demos = held_out_videos(ds)
        frames = sum(ds.length(d) for d in demos)
    errors, tasks = policy.offline_errors(Path(videos), demos)
    assert set(errors) == {"mse", "mse_true_frames"} and len(tasks) == frames
    assert all(len(e) == frames and np.isfinite(e).all() for e in errors.values())
    assert not np.allclose(errors["mse"], errors["mse_true_frames"])


# -- the benchmark --------------------------------------------------------------------------------------


def test_stage_fingerprints_follow_the_pretraining_budget(tmp_path):
    def fps(out: str, **overrides) -> dict[str, str]:
        plan = plan_benchmark(benchmark_config("tiny", methods=["unipi", "unipi_replan"], **overrides), tmp_path / out,
                              progress=False)  # fmt: skip
        return {name: step.fp for name, step in plan.upstream.items()}

    base = fps("a")
    assert set(base) == {"video_model", "video_model_replan"} and fps("b") == base
    assert fps("c", policy_max_steps=3) == base
    assert all(fps("d", tracks_max_steps=3)[k] != base[k] for k in base)
    cpu = video_model.stage_config("video_model", stage_budget(benchmark_config("cpu")))
    assert cpu["train"]["max_steps"] == video_model.MAX_STEPS and cpu["train"]["batch_size"] == video_model.MAX_BATCH
    assert cpu["preset"] == "small" and cpu["model"]["image_size"] == 32 and cpu["kind"] == "plan"


@pytest.mark.e2e
def test_tiny_benchmark_runs_unipi_and_unipi_replan_and_restores_their_stages(videos, tmp_path):
    store = tmp_path / "results"
    methods = ["unipi", "unipi_replan"]
    cfg = benchmark_config("tiny", methods=methods, seeds=1, dataset=videos, labeled_per_task=1, results=str(store),
                           policy_overrides={"frame_history": 2})  # fmt: skip
    results = run_benchmark(cfg, tmp_path / "a", progress=False)
    assert list(results["methods"]) == methods
    for method in results["methods"].values():
        assert set(method["seeds"]["0"]["tasks"]) == set(TASKS)
    stages = {s["name"]: s for s in results["stages"]}
    assert "track_transformer" not in stages and not stages["video_model"]["skipped"]
    pre = results["pretraining"]
    assert set(pre) == {"video_model", "video_model_replan"}
    for kind in pre:
        assert "held-out generation MSE" in pre[kind]["summary"]["metrics"]
        stored = store / "upstream" / kind / "checkpoint"
        for name in ("model.safetensors", video_model.STRIP_PNG, video_model.STRIP_MP4):
            assert (stored / name).exists(), (kind, name)
    offline = results["offline_action_mse"]["unipi_replan"]["0"]["errors"]["all"]
    assert offline["frames"] > 0 and np.isfinite(offline["mse"]) and np.isfinite(offline["mse_true_frames"])
    for name in methods:
        policy = load_policy(tmp_path / "a" / "policies" / "seed0" / name / "last")
        assert type(policy) is UniPiPolicy and policy.config.replan == (name == "unipi_replan")
    report = (store / "report.md").read_text()
    assert "held-out generation MSE" in report
    assert f"(upstream/video_model/checkpoint/{video_model.STRIP_MP4})" in report  # resolves from the report
    assert (store / "upstream" / "video_model" / "checkpoint" / video_model.STRIP_MP4).exists()

    # another machine, one more seed: both video models come from the results folder, not retrained
    again = run_benchmark(benchmark_config("tiny", methods=methods, seeds=2, dataset=videos, labeled_per_task=1,
                                           results=str(store), policy_overrides={"frame_history": 2}),
                          tmp_path / "b", progress=False)  # fmt: skip
    stages = {s["name"]: s for s in again["stages"]}
    assert stages["video_model"]["source"] == "results" and stages["video_model_replan"]["source"] == "results"
    assert not stages["seed1/unipi/train"]["skipped"] and "seed0/unipi/train" not in stages
    assert again["pretraining"] == results["pretraining"]
    assert set(again["methods"]["unipi_replan"]["seeds"]) == {"0", "1"}


@pytest.mark.e2e
def test_the_computation_table_compares_atm_unipi_and_unipi_replan(tmp_path):
    from anytraj.policies.unipi.bench import PAPER_V100, bench_unipi, write_unipi_report

    result = bench_unipi(tt_presets=("small",), video_presets=("tiny",), repeats=1, episode_steps=20)
    rows = {r["method"]: r for r in result["rows"]}
    assert list(rows) == ["atm", "unipi", "unipi_replan"]
    assert rows["unipi"]["per_episode"] == 1 and rows["unipi_replan"]["per_episode"] == 3  # ceil(20 / 8)
    assert rows["atm"]["per_episode"] == 20 and all(r["flops"] > 0 and r["ms"] > 0 for r in rows.values())
    # a plan denoises 7 stacked frames in the same number of UNet passes as Replan's one frame
    assert rows["unipi"]["flops"] > rows["unipi_replan"]["flops"]
    text = write_unipi_report(result, tmp_path / "unipi.md", command="anytraj bench unipi")
    assert (tmp_path / "unipi.md").read_text() == text
    assert f"{PAPER_V100['unipi'][0]} TFLOPs, {PAPER_V100['unipi'][1]} s" in text and "UniPi-Replan" in text
    # a row per DDIM step count asked for: the FLOPs grow with the UNet passes
    counted = bench_unipi(
        tt_presets=("small",), video_presets=("tiny",), repeats=1, episode_steps=20, sample_steps=(1, 3)
    )
    plans = [r for r in counted["rows"] if r["method"] == "unipi"]
    assert ["1 DDIM steps" in plans[0]["what"], "3 DDIM steps" in plans[1]["what"]] == [True, True]
    assert plans[1]["flops"] == pytest.approx(3 * plans[0]["flops"], rel=0.01)
    assert "UniPi at 3 DDIM steps" in write_unipi_report(counted, tmp_path / "steps.md", command="anytraj bench unipi")

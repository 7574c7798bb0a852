"""Tests of the training loop, checkpoints, exact resume and DDP, on a tiny real-torch MLP.

The DDP test imports this module from a child process (torchrun), so the toy model and
dataset live at module level and the module must stay importable without pytest fixtures.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import pickle
import shutil
import subprocess
import sys
import textwrap
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import pytest
import safetensors
import safetensors.torch
import torch
import torch.nn.functional as F  # noqa: N812 (the PyTorch idiom)
from torch import nn
from torch.utils.data import Dataset

from anytraj.training import (
    CheckpointError,
    TrainConfig,
    load_checkpoint,
    load_training_state,
    lr_factor,
    make_scheduler,
    register_model,
    save_checkpoint,
    schedule_steps,
    train,
)
from anytraj.training.distributed import DistEnv, ShardedBatchSampler
from anytraj.training.precision import measure_step_times, resolve_precision

# ----------------------------------------------------------------------------- toy model and data


class _DictConfig:
    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]):
        unknown = sorted(set(d) - {f.name for f in fields(cls)})
        if unknown:
            raise ValueError(f"unknown {cls.__name__} fields {unknown}")
        return cls(**d)


@dataclass
class ToyConfig(_DictConfig):
    in_dim: int = 4
    hidden: int = 32
    out_dim: int = 2
    dropout: float = 0.1  # > 0 so that an exact resume has to restore torch's global RNG


class ToyMLP(nn.Module):
    def __init__(self, config: ToyConfig) -> None:
        super().__init__()
        self.config = config
        self.net = nn.Sequential(
            nn.Linear(config.in_dim, config.hidden),
            nn.GELU(),
            nn.Dropout(config.dropout),
            nn.Linear(config.hidden, config.out_dim),
        )

    def forward(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
        pred = self.net(batch["x"])  # (B, out_dim)
        loss = F.mse_loss(pred, batch["y"])
        return loss, {"mae": (pred - batch["y"]).abs().mean().item()}


@dataclass
class TiedConfig(_DictConfig):
    dim: int = 6


class ToyTied(nn.Module):
    """An autoencoder whose decoder reuses the encoder's weight (tied tensors)."""

    def __init__(self, config: TiedConfig) -> None:
        super().__init__()
        self.config = config
        self.encode = nn.Linear(config.dim, config.dim)
        self.decode = nn.Linear(config.dim, config.dim)
        self.decode.weight = self.encode.weight

    def forward(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
        loss = F.mse_loss(self.decode(torch.tanh(self.encode(batch["x"]))), batch["x"])
        return loss, {}


register_model("toy_mlp", ToyConfig, ToyMLP)
register_model("toy_tied", TiedConfig, ToyTied)


class ToyDataset(Dataset):
    """y = sin(x) W; x gets augmentation noise drawn from (seed, epoch, index), as the contract asks."""

    def __init__(self, n: int = 64, seed: int = 0, noise: float = 0.05) -> None:
        g = torch.Generator().manual_seed(1234 + seed)
        self.x = torch.randn(n, 4, generator=g)
        self.y = torch.sin(self.x) @ torch.randn(4, 2, generator=torch.Generator().manual_seed(99))
        self.seed, self.noise, self.epoch = seed, noise, 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return len(self.x)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        g = torch.Generator().manual_seed((self.seed * 1000 + self.epoch) * 100_000 + i)
        return {"x": self.x[i] + self.noise * torch.randn(4, generator=g), "y": self.y[i]}


def base_config(out_dir: str | Path, **overrides: Any) -> TrainConfig:
    """64 samples / batch 8 = 8 steps per epoch; everything slow or noisy switched off."""
    kw: dict[str, Any] = dict(
        out_dir=str(out_dir),
        epochs=3,
        batch_size=8,
        lr=1e-2,
        warmup_epochs=0.5,
        precision="fp32",
        log_every=1,
        save_every_steps=None,
        tensorboard=False,
        progress=False,
    )
    kw.update(overrides)
    return TrainConfig(**kw)


def fresh_model(seed: int = 0, **config: Any) -> ToyMLP:
    torch.manual_seed(seed)
    return ToyMLP(ToyConfig(**config))


def strict_json(text: str) -> Any:
    def reject(name: str) -> Any:
        raise ValueError(f"non-standard JSON constant {name}")

    return json.loads(text, parse_constant=reject)


# ----------------------------------------------------------------------------- schedule, config, sampler


def test_warmup_then_cosine_values():
    # 4 warm-up steps, 21 in total: the cosine runs over updates 4..20.
    assert [lr_factor(s, 4, 21) for s in range(4)] == [0.25, 0.5, 0.75, 1.0]
    assert lr_factor(4, 4, 21) == 1.0
    assert lr_factor(12, 4, 21) == pytest.approx(0.5)  # halfway down
    assert lr_factor(20, 4, 21) == pytest.approx(0.0, abs=1e-12)
    assert lr_factor(20, 4, 21, min_lr_ratio=0.1) == pytest.approx(0.1)
    assert lr_factor(0, 0, 10) == 1.0  # no warm-up

    # The LambdaLR gives update s exactly lr * lr_factor(s).
    opt = torch.optim.SGD([nn.Parameter(torch.zeros(1))], lr=2.0)
    sched = make_scheduler(opt, 4, 21)
    for s in range(21):
        assert opt.param_groups[0]["lr"] == pytest.approx(2.0 * lr_factor(s, 4, 21))
        opt.step()
        sched.step()


def test_schedule_steps_from_config():
    assert schedule_steps(TrainConfig(epochs=10, warmup_epochs=0.5), steps_per_epoch=8) == (4, 80)
    assert schedule_steps(TrainConfig(epochs=10, warmup_epochs=5), steps_per_epoch=8) == (40, 80)
    assert schedule_steps(TrainConfig(epochs=10, warmup_steps=3, max_steps=50), steps_per_epoch=8) == (3, 50)


def test_train_config_round_trip_and_validation():
    cfg = TrainConfig(lr=3e-4, betas=(0.8, 0.9), max_steps=7)
    d = json.loads(json.dumps(cfg.to_dict()))
    assert TrainConfig.from_dict(d) == cfg
    with pytest.raises(ValueError, match="bogus"):
        TrainConfig.from_dict({**d, "bogus": 1})
    with pytest.raises(ValueError, match="precision"):
        TrainConfig(precision="fp16")
    with pytest.raises(ValueError, match="batch_size"):
        TrainConfig(batch_size=0)
    assert "snapshot_epochs" not in cfg.to_dict()  # left out while off: stage fingerprints made before it stay
    snap = TrainConfig(snapshot_epochs=(2, 8))
    assert TrainConfig.from_dict(json.loads(json.dumps(snap.to_dict()))) == snap
    for bad in ((8, 2), (2, 2), (0,)):
        with pytest.raises(ValueError, match="snapshot_epochs must be increasing epoch numbers >= 1"):
            TrainConfig(snapshot_epochs=bad)


def test_sharded_sampler_splits_the_same_global_batches():
    single = ShardedBatchSampler(20, 4, seed=3)
    single.set_epoch(2)
    batches = list(single)
    perm = torch.randperm(20, generator=torch.Generator().manual_seed(3 + 2)).tolist()
    assert batches == [perm[i : i + 4] for i in range(0, 20, 4)]

    shards = [ShardedBatchSampler(20, 4, seed=3, rank=r, world_size=2) for r in range(2)]
    for s in shards:
        s.set_epoch(2, start_batch=1)  # a resumed epoch skips its first global batch
    for b, (a, c) in enumerate(zip(*shards, strict=True), start=1):
        assert a == batches[b][0::2] and c == batches[b][1::2]
    assert len(shards[0]) == 4

    with pytest.raises(ValueError, match="divisible"):
        ShardedBatchSampler(20, 4, world_size=3)
    # Evaluation keeps the last partial batch; a rank with an empty share of it skips it.
    evals = [ShardedBatchSampler(9, 4, rank=r, world_size=2, shuffle=False, drop_last=False) for r in range(2)]
    assert list(evals[0]) == [[0, 2], [4, 6], [8]] and list(evals[1]) == [[1, 3], [5, 7]]
    assert [len(e) for e in evals] == [3, 2]


# ----------------------------------------------------------------------------- training and checkpoints


def test_training_reduces_loss_and_writes_loadable_checkpoints(tmp_path):
    model = fresh_model()
    cfg = base_config(tmp_path / "run", epochs=6, tensorboard=True, precision="auto")
    result = train(model, ToyDataset(64), ToyDataset(24, seed=1), cfg, checkpoint_extra={"norm": {"mean": [0.5]}})

    train_loss = [h["train/loss"] for h in result.history if "train/loss" in h]
    valid_loss = [h["valid/loss"] for h in result.history if "valid/loss" in h]
    assert len(train_loss) == 48 and len(valid_loss) == 6
    assert sum(train_loss[-8:]) < 0.3 * sum(train_loss[:8])
    assert valid_loss[-1] < 0.5 * valid_loss[0]
    assert result.step == 48 and result.precision in ("fp32", "bf16")
    assert result.final_metrics["valid/loss"] == valid_loss[-1]
    # The logged lr is the one the next update uses: lr * lr_factor(step), 4 warm-up steps of 48.
    for h in result.history:
        if "train/lr" in h:
            assert h["train/lr"] == pytest.approx(1e-2 * lr_factor(h["step"], 4, 48))

    model.eval()
    x = torch.randn(5, 4)
    for folder in (result.best_path, result.last_path):
        assert sorted(os.listdir(folder)) == ["config.json", "model.safetensors"]
        loaded, config = load_checkpoint(folder, "toy_mlp")
        assert not loaded.training
        assert config["model_type"] == "toy_mlp" and config["model_config"] == asdict(model.config)
        assert config["norm"] == {"mean": [0.5]}  # the caller's extra
        assert config["training"]["config"] == cfg.to_dict()
        assert config["training"]["device"] == ("cuda" if torch.cuda.is_available() else "cpu")
        assert strict_json((folder / "config.json").read_text()) == config  # plain JSON
    best_config = load_checkpoint(result.best_path)[1]
    assert best_config["training"]["valid_metrics"]["loss"] == min(valid_loss)
    last_model = load_checkpoint(result.last_path)[0]
    with torch.no_grad():
        assert torch.equal(last_model.net(x), model.net(x))

    assert any(p.name.startswith("events.out.tfevents") for p in (tmp_path / "run" / "tb").iterdir())
    lines = (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(line) for line in lines] == result.history
    assert not [p for p in (tmp_path / "run").iterdir() if ".tmp-" in p.name or p.name.endswith(".old")]


def test_the_training_device_follows_the_config_then_the_environment(monkeypatch):
    from anytraj.training.distributed import DEVICE_ENV, pick_device, pinned_device

    monkeypatch.delenv(DEVICE_ENV, raising=False)
    with pinned_device("cpu"):
        assert os.environ[DEVICE_ENV] == "cpu" and pick_device(None, DistEnv()).type == "cpu"
    assert DEVICE_ENV not in os.environ  # given back
    with pytest.raises(ValueError, match="device must be one of"), pinned_device("tpu"):
        pass
    monkeypatch.setenv(DEVICE_ENV, "gpu")
    with pytest.raises(ValueError, match=f"{DEVICE_ENV}='gpu': not a torch device"):
        pick_device(None, DistEnv())
    assert pick_device("cpu", DistEnv()).type == "cpu"  # the config's own device wins
    if not torch.cuda.is_available():
        monkeypatch.setenv(DEVICE_ENV, "cuda")
        with pytest.raises(ValueError, match=f"{DEVICE_ENV}='cuda': torch sees no CUDA device"):
            pick_device(None, DistEnv())
        with pytest.raises(ValueError, match=r"TrainConfig\.device='cuda:1': torch sees no CUDA device"):
            pick_device("cuda:1", DistEnv())


def test_checkpoints_never_unpickle(tmp_path, monkeypatch):
    model = fresh_model()
    save_checkpoint(tmp_path / "ckpt", model, {"dataset": {"views": ["agentview"]}})
    assert sorted(os.listdir(tmp_path / "ckpt")) == ["config.json", "model.safetensors"]

    def no_unpickling(*args, **kwargs):
        raise AssertionError("a checkpoint must not need unpickling")

    monkeypatch.setattr(pickle, "load", no_unpickling)
    monkeypatch.setattr(pickle, "loads", no_unpickling)
    monkeypatch.setattr(pickle, "Unpickler", no_unpickling)
    monkeypatch.setattr(torch, "load", no_unpickling)
    loaded, config = load_checkpoint(tmp_path / "ckpt", "toy_mlp")
    for k, v in model.state_dict().items():
        assert torch.equal(loaded.state_dict()[k], v)
    assert config["dataset"] == {"views": ["agentview"]}


def test_the_same_weights_saved_twice_are_the_same_file(tmp_path):
    """Without tied weights a checkpoint's bytes depend on its weights only (safetensors orders its header's
    metadata by hash, differently from one save to the next, so the metadata has one key)."""
    model = fresh_model()
    files = {save_checkpoint(tmp_path / f"c{i}", model).joinpath("model.safetensors").read_bytes() for i in range(8)}
    assert len(files) == 1


def test_tied_weights_are_stored_once_and_stay_tied(tmp_path):
    torch.manual_seed(0)
    model = ToyTied(TiedConfig())
    save_checkpoint(tmp_path / "tied", model)
    with safetensors.safe_open(str(tmp_path / "tied" / "model.safetensors"), framework="pt") as f:
        keys = set(f.keys())
        aliases = json.loads(f.metadata()["aliases"])
    assert len(keys) == 3 and len(keys & {"decode.weight", "encode.weight"}) == 1  # the tied weight, once
    assert aliases in ({"encode.weight": "decode.weight"}, {"decode.weight": "encode.weight"})
    loaded, _ = load_checkpoint(tmp_path / "tied", "toy_tied")
    assert loaded.decode.weight is loaded.encode.weight
    assert torch.equal(loaded.encode.weight, model.encode.weight)


def _edit_config(folder: Path, edit) -> None:
    path = folder / "config.json"
    config = json.loads(path.read_text())
    edit(config)
    path.write_text(json.dumps(config))


def test_load_checkpoint_errors_name_the_folder(tmp_path):
    good = save_checkpoint(tmp_path / "good", fresh_model())

    with pytest.raises(CheckpointError, match=r"good.*'toy_mlp'.*expected 'toy_tied'"):
        load_checkpoint(good, expected_type="toy_tied")

    unknown = tmp_path / "unknown_field"
    shutil.copytree(good, unknown)
    _edit_config(unknown, lambda c: c["model_config"].update(bogus=1))
    with pytest.raises(CheckpointError, match=r"unknown_field.*bogus"):
        load_checkpoint(unknown)

    resized = tmp_path / "resized"
    shutil.copytree(good, resized)
    _edit_config(resized, lambda c: c["model_config"].update(hidden=16))
    with pytest.raises(CheckpointError, match=r"resized.*shape mismatches.*net\.0\.weight"):
        load_checkpoint(resized)

    unregistered = tmp_path / "unregistered"
    shutil.copytree(good, unregistered)
    _edit_config(unregistered, lambda c: c.update(model_type="no_such_model"))
    with pytest.raises(CheckpointError, match=r"unregistered.*'no_such_model' is not registered"):
        load_checkpoint(unregistered)

    no_weights = tmp_path / "no_weights"
    shutil.copytree(good, no_weights)
    (no_weights / "model.safetensors").unlink()
    with pytest.raises(FileNotFoundError, match=r"no_weights has no model\.safetensors"):
        load_checkpoint(no_weights)
    with pytest.raises(FileNotFoundError, match="nowhere"):
        load_checkpoint(tmp_path / "nowhere")

    with pytest.raises(ValueError, match="not a registered model"):
        save_checkpoint(tmp_path / "x", nn.Linear(2, 2))


# ----------------------------------------------------------------------------- exact resume


def _assert_same_weights(a: nn.Module, b: nn.Module) -> None:
    sa, sb = a.state_dict(), b.state_dict()
    assert sa.keys() == sb.keys()
    for k in sa:
        assert torch.equal(sa[k], sb[k]), k


class _StopAt:
    def __init__(self, step: int, error: type[BaseException]) -> None:
        self.step, self.error = step, error

    def __call__(self, step: int, metrics: dict[str, float]) -> None:
        if step == self.step:
            raise self.error(f"stop at {step}")


@pytest.mark.parametrize(
    ("error", "stop_at", "resumes_at"),
    [
        (KeyboardInterrupt, 11, 11),  # Ctrl-C mid-epoch: the state is saved on the way out
        (RuntimeError, 13, 10),  # a crash: the last periodic save (every 5 steps) is the resume point
    ],
)
def test_resume_is_bit_identical(tmp_path, error, stop_at, resumes_at):
    data, valid = ToyDataset(64), ToyDataset(24, seed=1)
    reference = fresh_model()
    full = train(reference, data, valid, base_config(tmp_path / "full", save_every_steps=5))

    cfg = base_config(tmp_path / "cut", save_every_steps=5)
    with pytest.raises(error):
        train(fresh_model(), data, valid, cfg, on_step=_StopAt(stop_at, error))
    state = load_training_state(tmp_path / "cut" / "resume" / "training_state.pt")
    assert (state.step, state.epoch, state.batch_in_epoch) == (resumes_at, 1, resumes_at - 8)
    torch.load(tmp_path / "cut" / "resume" / "training_state.pt", weights_only=True)  # no code inside

    resumed = fresh_model(seed=123)  # other initial weights: the resume point must overwrite them
    rest = train(resumed, data, valid, cfg, resume=True)
    assert rest.step == full.step == 24
    _assert_same_weights(resumed, reference)

    # The same losses, lrs and validation metrics after the resume point (timings aside).
    def after_resume(history):
        return [{k: v for k, v in h.items() if k != "train/samples_per_s"} for h in history if h["step"] > resumes_at]

    assert after_resume(rest.history) == after_resume(full.history)
    for name in ("best", "last"):
        a = safetensors.torch.load_file(str(tmp_path / "full" / name / "model.safetensors"))
        b = safetensors.torch.load_file(str(tmp_path / "cut" / name / "model.safetensors"))
        assert all(torch.equal(a[k], b[k]) for k in a)
    # metrics.jsonl: the steps logged past the resume point before the cut are not there twice.
    full_log, cut_log = _metrics(tmp_path / "full"), _metrics(tmp_path / "cut")
    kinds = [(h["step"], sorted(k.split("/")[0] for k in h if "/" in k)[0]) for h in cut_log]
    assert len(kinds) == len(set(kinds)) == 24 + 3  # each step's train entry once, a valid entry per epoch
    assert cut_log == full_log


def test_snapshot_epochs_keep_the_weights_at_those_epochs_also_across_a_resume(tmp_path):
    """epoch_0001/ and epoch_0003/ hold the weights at the end of epochs 1 and 3 (what last/ held then), also
    when the run was interrupted in between and resumed."""
    data, valid = ToyDataset(64), ToyDataset(24, seed=1)  # 8 steps per epoch

    def weights(folder: Path) -> dict[str, torch.Tensor]:
        return safetensors.torch.load_file(str(folder / "model.safetensors"))

    full = tmp_path / "full"
    train(fresh_model(), data, valid, base_config(full, epochs=4, snapshot_epochs=(1, 3)))
    assert sorted(p.name for p in full.glob("epoch_*")) == ["epoch_0001", "epoch_0003"]
    # last/ after epoch 3: the same run, stopped in the first step of epoch 4 (KeyboardInterrupt keeps last/)
    with pytest.raises(KeyboardInterrupt):
        train(
            fresh_model(), data, valid, base_config(tmp_path / "cut3", epochs=4), on_step=_StopAt(25, KeyboardInterrupt)
        )
    _assert_same(weights(full / "epoch_0003"), weights(tmp_path / "cut3" / "last"))
    assert not all(torch.equal(a, b) for a, b in zip(weights(full / "epoch_0001").values(),
                                                      weights(full / "epoch_0003").values(), strict=True))  # fmt: skip

    run = tmp_path / "run"
    cfg = base_config(run, epochs=4, snapshot_epochs=(1, 3), save_every_steps=5)
    with pytest.raises(KeyboardInterrupt):
        train(fresh_model(), data, valid, cfg, on_step=_StopAt(13, KeyboardInterrupt))  # in epoch 2
    assert (run / "epoch_0001").is_dir() and not (run / "epoch_0003").exists()
    train(fresh_model(seed=5), data, valid, cfg, resume=True)
    for name in ("epoch_0001", "epoch_0003", "last"):
        _assert_same(weights(full / name), weights(run / name))
    load_checkpoint(run / "epoch_0003")  # loads like last/


def _assert_same(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> None:
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


class _Unlearnable(ToyDataset):
    """Targets that no function of x predicts (a fixed random permutation): the validation loss stalls."""

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        item = super().__getitem__(i)
        return {**item, "y": self.y[(i * 7 + 3) % len(self)]}


def test_a_ctrl_c_inside_the_optimizer_update_waits_for_the_step_and_saves_it(tmp_path, monkeypatch):
    """A real SIGINT delivered inside step 11's update (after optimizer.step): handled once the step is complete,
    so the resume point is step 11 (it used to be the previous save: "kept the previous resume point")."""
    import signal
    import sys

    from anytraj.training import loop

    data, valid = ToyDataset(64), ToyDataset(24, seed=1)
    reference = fresh_model()
    train(reference, data, valid, base_config(tmp_path / "full"))
    real = loop.capture_rng_states

    def capture():
        caller = sys._getframe(1)
        if caller.f_code.co_name == "_train_step" and caller.f_locals["self"].step == 11:
            os.kill(os.getpid(), signal.SIGINT)  # Ctrl-C, half-way through the update's bookkeeping
        return real()

    monkeypatch.setattr(loop, "capture_rng_states", capture)
    cfg = base_config(tmp_path / "cut")
    # Ctrl-C's handler, as in a terminal: a suite started in the background (`make test &`) has SIGINT ignored
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with pytest.raises(KeyboardInterrupt):
            train(fresh_model(), data, valid, cfg)
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # given back
    finally:
        signal.signal(signal.SIGINT, previous)
    state = load_training_state(tmp_path / "cut" / "resume" / "training_state.pt")
    assert (state.step, state.epoch, state.batch_in_epoch) == (11, 1, 3)
    monkeypatch.setattr(loop, "capture_rng_states", real)
    resumed = fresh_model(seed=123)
    train(resumed, data, valid, cfg, resume=True)
    _assert_same_weights(resumed, reference)


def test_early_stopping_stops_on_a_stalled_validation_loss_and_resumes_exactly(tmp_path):
    """Patience 2 at 1 %: validation at epochs 0, 1, 2 without an improvement after the first ends the run
    after epoch 2 (of a cap of 10); best/ holds the lowest loss; a Ctrl-C and resume stop at the same step."""
    data, valid = ToyDataset(64), _Unlearnable(24, seed=1)
    cfg = base_config(tmp_path / "full", epochs=10, lr=1e-7, warmup_epochs=0.0, save_every_steps=5,
                      early_stop_patience=2)  # fmt: skip
    reference = fresh_model()
    full = train(reference, data, valid, cfg)
    valid_losses = [h["valid/loss"] for h in full.history if "valid/loss" in h]
    assert full.stopped_early and full.step == 24 and len(valid_losses) == 3
    assert full.epochs == 3.0 and full.best_metric == min(valid_losses)
    assert _metrics(tmp_path / "full")[-1]["early_stop"] == 1.0
    record = json.loads((tmp_path / "full" / "last" / "config.json").read_text())["training"]
    assert record["stopped_early"] is True

    cut = dataclasses.replace(cfg, out_dir=str(tmp_path / "cut"))
    with pytest.raises(KeyboardInterrupt):
        train(fresh_model(), data, valid, cut, on_step=_StopAt(19, KeyboardInterrupt))
    resumed = fresh_model(seed=5)
    rest = train(resumed, data, valid, cut, resume=True)
    assert rest.stopped_early and rest.step == 24
    _assert_same_weights(resumed, reference)
    again = train(fresh_model(seed=6), data, valid, cut, resume=True)  # a stopped run stays stopped
    assert again.stopped_early and again.step == 24

    # a loss that keeps falling by more than 1 % trains to the cap; no validation set, no early stopping
    learning = train(fresh_model(), data, ToyDataset(24, seed=1), base_config(tmp_path / "learn", epochs=3,
                                                                              early_stop_patience=2))  # fmt: skip
    assert not learning.stopped_early and learning.step == 24
    with pytest.raises(ValueError, match="early_stop_patience needs a validation set"):
        train(fresh_model(), data, None, base_config(tmp_path / "none", early_stop_patience=2))
    with pytest.raises(ValueError, match="early_stop_min_delta"):
        base_config(tmp_path, early_stop_min_delta=1.5)


def test_a_validate_function_selects_best_from_the_saved_weights_without_touching_the_run(tmp_path):
    """`validate` gets each epoch's last/ folder; best/ is the epoch of its lowest "loss"; what it draws from
    the global RNGs does not change the training (same weights as a run without validation)."""
    data = ToyDataset(64)
    scripted = iter([3.0, 1.0, 2.0])  # epoch 1 is the best
    seen = []

    def validate(checkpoint: Path) -> dict[str, float]:
        model, _ = load_checkpoint(checkpoint)
        seen.append(model.net[0].weight.detach().clone())
        torch.randn(1000)  # a validation that draws from the global RNG
        return {"loss": next(scripted), "action_mse": 0.0}

    reference = fresh_model()
    train(reference, data, None, base_config(tmp_path / "plain"))
    validated = fresh_model()
    result = train(validated, data, None, base_config(tmp_path / "validated"), validate=validate)
    _assert_same_weights(validated, reference)
    assert len(seen) == 3 and result.best_metric == 1.0
    best, _ = load_checkpoint(tmp_path / "validated" / "best")
    assert torch.equal(best.net[0].weight, seen[1])
    valid = [h for h in result.history if "valid/loss" in h]
    assert [h["valid/loss"] for h in valid] == [3.0, 1.0, 2.0] and "valid/action_mse" in valid[0]
    with pytest.raises(ValueError, match="not both"):
        train(fresh_model(), data, ToyDataset(8), base_config(tmp_path / "x"), validate=validate)
    with pytest.raises(ValueError, match="returned no 'loss'"):
        train(fresh_model(), data, None, base_config(tmp_path / "y"), validate=lambda path: {"mse": 1.0})


def test_select_on_picks_best_and_stops_by_the_named_metric_not_the_loss(tmp_path):
    """With select_on="track_loss", best/ is the epoch of the lowest track_loss while the loss rises, and early
    stopping counts stale track_loss validations; a metric the validation lacks fails by name."""
    data = ToyDataset(64)
    losses, tracks = iter([1.0, 2.0, 3.0, 4.0]), iter([3.0, 1.0, 1.5, 1.2])  # loss best at epoch 0, track at 1
    seen = []

    def validate(checkpoint: Path) -> dict[str, float]:
        model, _ = load_checkpoint(checkpoint)
        seen.append(model.net[0].weight.detach().clone())
        return {"loss": next(losses), "track_loss": next(tracks)}

    cfg = base_config(tmp_path / "run", epochs=5, select_on="track_loss", early_stop_patience=2)
    result = train(fresh_model(), data, None, cfg, validate=validate)
    assert len(seen) == 4 and result.best_metric == 1.0  # stopped after 4 of 5 epochs: two stale track_losses
    best, _ = load_checkpoint(tmp_path / "run" / "best")
    assert torch.equal(best.net[0].weight, seen[1])
    assert _metrics(tmp_path / "run")[-1] == {"step": 32, "epoch": 3, "early_stop": 1.0, "best/track_loss": 1.0}
    assert "select_on" in cfg.to_dict() and "select_on" not in base_config(tmp_path).to_dict()
    with pytest.raises(ValueError, match="select_on='track_loss' is not among the validation metrics"):
        train(
            fresh_model(),
            data,
            None,
            base_config(tmp_path / "z", select_on="track_loss"),
            validate=lambda p: {"loss": 1.0},
        )


@pytest.mark.e2e
@pytest.mark.parametrize("trial", range(3))
def test_sigkill_at_a_random_moment_resumes_bit_identically(tmp_path, trial):
    """The training process SIGKILLed at a random moment (seeded per trial) after its first resume point:
    `resume=True` ends with the weights, checkpoints and metrics log of an uninterrupted run."""
    import random
    import time

    cut = tmp_path / "cut"
    script = textwrap.dedent(f"""
        import sys, time
        sys.path.insert(0, {str(Path(__file__).parent)!r})
        import anytraj  # before torch (test_training imports it), as conftest does: the same MKL kernels
        from test_training import ToyDataset, base_config, fresh_model
        from anytraj.training import train
        cfg = base_config({str(cut)!r}, save_every_steps=5)
        train(fresh_model(), ToyDataset(64), ToyDataset(24, seed=1), cfg, on_step=lambda s, m: time.sleep(0.1))
    """)
    proc = subprocess.Popen([sys.executable, "-c", script], env={**os.environ, "PYTHONPATH": "src"})
    deadline = time.monotonic() + 120
    while not (cut / "resume" / "training_state.pt").exists() and proc.poll() is None:
        assert time.monotonic() < deadline, "no resume point appeared"
        time.sleep(0.02)
    time.sleep(random.Random(trial).uniform(0.0, 1.4))  # the other 19 steps take >= 1.9 s
    proc.kill()
    assert proc.wait() == -9, "the run ended before the kill: the trial tested nothing"

    data, valid = ToyDataset(64), ToyDataset(24, seed=1)
    reference = fresh_model()
    train(reference, data, valid, base_config(tmp_path / "full", save_every_steps=5))
    resumed = fresh_model(seed=123)
    train(resumed, data, valid, base_config(cut, save_every_steps=5), resume=True)
    _assert_same_weights(resumed, reference)
    assert _metrics(cut) == _metrics(tmp_path / "full")
    assert not [p.name for p in cut.iterdir() if ".tmp-" in p.name or p.name.endswith(".old")]


def _metrics(run: Path) -> list[dict[str, Any]]:
    """metrics.jsonl entries, timings aside."""
    lines = (run / "metrics.jsonl").read_text().splitlines()
    return [{k: v for k, v in json.loads(line).items() if k != "train/samples_per_s"} for line in lines]


def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def test_a_run_removes_what_killed_writes_left_and_keeps_live_ones(tmp_path):
    data, valid = ToyDataset(64), ToyDataset(24, seed=1)
    cfg = base_config(tmp_path / "run", save_every_steps=5)
    with pytest.raises(RuntimeError):
        train(fresh_model(), data, valid, cfg, on_step=_StopAt(13, RuntimeError))
    # What `kill -9` in the middle of atomic writes leaves beside best/last/resume and metrics.jsonl.
    run, dead = tmp_path / "run", _dead_pid()
    stale = [run / f".resume.tmp-{dead}-0badc0de", run / f".best.tmp-{dead}-12345678", run / ".last.old"]
    for folder in stale:
        folder.mkdir()
        (folder / "model.safetensors").write_bytes(b"half a file")
    (run / f".metrics.jsonl.tmp-{dead}-abcdef01").write_text('{"step": 1}\n')
    stale.append(run / f".metrics.jsonl.tmp-{dead}-abcdef01")
    live = run / f".resume.tmp-{os.getppid()}-11111111"  # a live process (pytest's parent) may still be writing
    live.mkdir()
    with (run / "metrics.jsonl").open("a") as f:
        f.write('{"step": 14, "epoch": 1, "train/lo')  # torn by the kill
    train(fresh_model(seed=5), data, valid, cfg, resume=True)
    assert [p for p in stale if p.exists()] == []
    assert live.is_dir()
    live.rmdir()
    assert not [p for p in run.iterdir() if ".tmp-" in p.name or p.name.endswith(".old")]
    full = train(fresh_model(), data, valid, base_config(tmp_path / "full", save_every_steps=5))
    assert _metrics(run) == _metrics(tmp_path / "full") and full.step == 24

    # A kill between atomic_folder's two renames leaves the previous resume point only as .resume.old:
    # it is put back, and a fresh start (no resume) cleans up as well.
    os.replace(run / "resume", run / ".resume.old")
    rest = train(fresh_model(seed=5), data, valid, cfg, resume=True)
    assert rest.step == 24 and not (run / ".resume.old").exists()
    (run / f".best.tmp-{dead}-87654321").mkdir()
    train(fresh_model(), data, valid, base_config(run, epochs=1))
    assert not [p for p in run.iterdir() if ".tmp-" in p.name or p.name.endswith(".old")]


def test_resume_refuses_what_cannot_be_replayed(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"training_state\.pt"):
        train(fresh_model(), ToyDataset(64), None, base_config(tmp_path / "empty"), resume=True)
    train(fresh_model(), ToyDataset(64), None, base_config(tmp_path / "run", epochs=1))
    with pytest.raises(ValueError, match="sample order"):
        train(fresh_model(), ToyDataset(64), None, base_config(tmp_path / "run", epochs=2, batch_size=16), resume=True)
    with pytest.raises(ValueError, match="another model config"):
        train(fresh_model(hidden=8), ToyDataset(64), None, base_config(tmp_path / "run", epochs=2), resume=True)


# ----------------------------------------------------------------------------- precision


class _WithBatchNorm(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(4, 16), nn.BatchNorm1d(16), nn.Dropout(0.5), nn.Linear(16, 2))

    def forward(self, batch):
        return F.mse_loss(self.net(batch["x"]), batch["y"]), {}


def test_auto_precision_measures_without_side_effects():
    torch.manual_seed(0)
    model = _WithBatchNorm()
    batch = {"x": torch.randn(32, 4), "y": torch.randn(32, 2)}
    rng, buffers = torch.get_rng_state(), [b.clone() for b in model.buffers()]
    times = measure_step_times(model, batch, torch.device("cpu"))
    assert set(times) == {"fp32", "bf16"} and all(t > 0 for t in times.values())
    assert torch.equal(torch.get_rng_state(), rng)
    assert all(torch.equal(a, b) for a, b in zip(model.buffers(), buffers, strict=True))
    assert all(p.grad is None for p in model.parameters())
    cpu, single = torch.device("cpu"), DistEnv()
    assert resolve_precision("auto", model, batch, cpu, single) in ("fp32", "bf16")
    assert resolve_precision("bf16", model, batch, cpu, single) == "bf16"


def test_auto_precision_skips_timing_where_bf16_is_emulated(monkeypatch):
    """The CPU's flags are the boundary replaced here: this test must hold on machines with and without bf16."""
    from anytraj.training import precision

    def no_timing(*args):
        raise AssertionError("bf16 was timed on a CPU without native bf16")

    monkeypatch.setattr(precision, "cpu_has_native_bf16", lambda: False)
    monkeypatch.setattr(precision, "measure_step_times", no_timing)
    model, batch = _WithBatchNorm(), {"x": torch.randn(8, 4), "y": torch.randn(8, 2)}
    assert resolve_precision("auto", model, batch, torch.device("cpu"), DistEnv()) == "fp32"


# ----------------------------------------------------------------------------- DDP

DDP_SCRIPT = """
import json, sys
import torch
import torch.distributed as dist
import safetensors.torch

sys.path.insert(0, {tests_dir!r})
from test_training import ToyDataset, base_config, fresh_model
from anytraj.training import train

out = sys.argv[1]
model = fresh_model(dropout=0.0)
result = train(model, ToyDataset(64), ToyDataset(21, seed=1), base_config(out, epochs=2))
rank = dist.get_rank()
assert dist.get_world_size() == 2
safetensors.torch.save_file(model.state_dict(), f"{{out}}/final_rank{{rank}}.safetensors")
with open(f"{{out}}/history_rank{{rank}}.json", "w") as f:
    json.dump(result.history, f)
"""


@pytest.mark.e2e
def test_ddp_on_two_cpu_processes_matches_one_process(tmp_path):
    # dropout=0: each rank draws its own dropout masks, so only a deterministic model can match
    # the single process; gradients are then the same up to the order of float sums.
    script = tmp_path / "ddp_train.py"
    script.write_text(textwrap.dedent(DDP_SCRIPT.format(tests_dir=str(Path(__file__).parent))))
    out = tmp_path / "ddp"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2"]
    proc = subprocess.run([*cmd, str(script), str(out)], env=env, capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]

    single = fresh_model(dropout=0.0)
    result = train(single, ToyDataset(64), ToyDataset(21, seed=1), base_config(tmp_path / "single", epochs=2))

    ranks = [safetensors.torch.load_file(str(out / f"final_rank{r}.safetensors")) for r in range(2)]
    for k, v in single.state_dict().items():
        assert torch.equal(ranks[0][k], ranks[1][k]), k  # DDP keeps the replicas identical
        torch.testing.assert_close(ranks[0][k], v, atol=1e-5, rtol=1e-5)
    # Validation metrics are averaged over both ranks' shares (3 + 2 samples in the last batch).
    ddp_history = json.loads((out / "history_rank0.json").read_text())
    ddp_valid = [h["valid/loss"] for h in ddp_history if "valid/loss" in h]
    single_valid = [h["valid/loss"] for h in result.history if "valid/loss" in h]
    assert ddp_valid == pytest.approx(single_valid, rel=1e-4)
    # Only rank 0 wrote checkpoints, and they load.
    _, config = load_checkpoint(out / "last", "toy_mlp")
    assert config["training"]["world_size"] == 2
    assert math.isclose(config["training"]["valid_metrics"]["loss"], ddp_valid[-1])

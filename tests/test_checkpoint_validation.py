"""A checkpoint is checked before it is used: config.json fields, finite weights, and where a policy's
track transformer may come from. Every refusal names the file (or folder) and the field or tensor."""

from __future__ import annotations

import json
import shutil
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import pytest
import safetensors.torch
import torch
from torch import nn

from anytraj.models.configuration_track_transformer import TrackTransformerConfig
from anytraj.models.modeling_track_transformer import TrackTransformer
from anytraj.policies import load_policy, policy_spec, train_policy
from anytraj.training.checkpoint import (
    RESERVED_KEYS,
    CheckpointError,
    load_checkpoint,
    load_weights,
    read_config,
    register_model,
    save_checkpoint,
)
from anytraj.training.config import TrainConfig

# ----------------------------------------------------------------------------- a tiny generic model


@dataclass
class _Config:
    width: int = 3

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> _Config:
        return cls(**d)


class _Tiny(nn.Module):
    def __init__(self, config: _Config) -> None:
        super().__init__()
        self.config = config
        self.linear = nn.Linear(config.width, 2)
        self.register_buffer("scale", torch.ones(2))
        self.register_buffer("count", torch.zeros((), dtype=torch.long))  # an integer buffer: never "non-finite"


register_model("checkpoint_validation_tiny", _Config, _Tiny)


def _edit(folder: Path, edit) -> None:
    path = folder / "config.json"
    config = json.loads(path.read_text())
    edit(config)
    path.write_text(json.dumps(config))


def _poison(folder: Path, name: str, value: float) -> None:
    """Rewrite one tensor of model.safetensors with a non-finite entry (as a diverged run would save)."""
    path = folder / "model.safetensors"
    with safetensors.safe_open(str(path), framework="pt") as f:
        metadata = f.metadata()
    state = safetensors.torch.load_file(str(path))
    state[name] = state[name].clone()
    state[name].view(-1)[1] = value
    safetensors.torch.save_file(state, str(path), metadata=metadata)


@pytest.mark.parametrize("value", [float("nan"), float("inf"), float("-inf")])
@pytest.mark.parametrize("tensor", ["linear.weight", "scale"])
def test_non_finite_weights_are_refused_naming_the_file_and_the_tensor(tmp_path, value, tensor):
    torch.manual_seed(0)
    folder = save_checkpoint(tmp_path / "ckpt", _Tiny(_Config()))
    load_checkpoint(folder)  # fine before
    _poison(folder, tensor, value)
    with pytest.raises(CheckpointError, match=rf"ckpt/model\.safetensors: tensor '{tensor}' .*1 non-finite"):
        load_checkpoint(folder)
    with pytest.raises(CheckpointError, match=rf"tensor '{tensor}'"):  # a resume point's weights too
        load_weights(folder, _Tiny(_Config()))


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda c: c.pop("model_type"), r"required field 'model_type' is missing"),
        (lambda c: c.update(model_type=3), r"field 'model_type' must be str, got int"),
        (lambda c: c.pop("model_config"), r"required field 'model_config' is missing"),
        (lambda c: c.update(model_config=[3]), r"field 'model_config' must be dict, got list"),
    ],
    ids=["no model_type", "model_type not a string", "no model_config", "model_config not an object"],
)
def test_every_checkpoint_field_is_checked_naming_the_folder_and_field(tmp_path, edit, message):
    folder = save_checkpoint(tmp_path / "ckpt", _Tiny(_Config()))
    _edit(folder, edit)
    with pytest.raises(CheckpointError, match=r"ckpt/config\.json: " + message):
        load_checkpoint(folder)


def test_a_config_that_is_no_json_object_is_refused(tmp_path):
    folder = save_checkpoint(tmp_path / "ckpt", _Tiny(_Config()))
    (folder / "config.json").write_text("[1, 2]")
    with pytest.raises(CheckpointError, match=r"ckpt/config\.json must hold a JSON object"):
        read_config(folder)


# ----------------------------------------------------------------------------- policy checkpoints

TINY_BC = {"spatial_dim": 32, "spatial_depth": 1, "spatial_heads": 2, "temporal_dim": 32, "temporal_depth": 1,
           "temporal_heads": 2, "head_hidden": 64, "frame_history": 2, "dropout": 0.0}  # fmt: skip


@pytest.fixture(scope="module")
def bc_checkpoint(tiny_dataset, tmp_path_factory) -> Path:
    """A one-step BC policy: run/last (with run/ as its run folder)."""
    out = tmp_path_factory.mktemp("bc") / "run"
    cfg = TrainConfig(out_dir=str(out), max_steps=1, batch_size=4, precision="fp32", progress=False,
                      tensorboard=False)  # fmt: skip
    result = train_policy("bc", tiny_dataset, cfg, labeled_per_task=1, overrides=TINY_BC)
    load_policy(result.last_path)  # loads as saved
    return result.last_path


def _copy(checkpoint: Path, tmp_path: Path) -> Path:
    """The checkpoint in a run folder of its own (tmp_path/run/last)."""
    target = tmp_path / "run" / checkpoint.name
    shutil.copytree(checkpoint, target)
    return target


def _set(path: str, value: Any):
    """An edit of config.json that sets (or, for value=DELETE, removes) the dotted `path`."""

    def edit(config: dict) -> None:
        *parents, last = path.split(".")
        for key in parents:
            config = config[key]
        if value is DELETE:
            del config[last]
        else:
            config[last] = value

    return edit


DELETE = object()
BAD_META = {
    "no normalization": ("normalization", DELETE, r"required field 'normalization' is missing"),
    "normalization not an object": ("normalization", [1.0], r"field 'normalization' must be an object, got list"),
    "no action stats": ("normalization.actions", DELETE, r"required field 'normalization.actions' is missing"),
    "no action mean": ("normalization.actions.mean", DELETE, r"'normalization.actions.mean' is missing"),
    "non-numeric mean": ("normalization.proprio.mean", ["a", "b"], r"'normalization.proprio.mean' must be a non-empty list of finite"),
    "NaN std": ("normalization.actions.std", [float("nan")] * 4, r"'normalization.actions.std' must be a non-empty list of finite"),
    "zero std": ("normalization.actions.std", [1.0, 0.0, 1.0, 1.0], r"'normalization.actions.std' must be positive"),
    "mean and std lengths differ": ("normalization.actions.mean", [0.0] * 3, r"'normalization.actions' has 3 means, 4 stds"),
    "stats of another width": ("normalization.actions", {"mean": [0.0] * 5, "std": [1.0] * 5}, r"'normalization.actions' has 5 entries, the model's action_dim is 4"),
    "proprio keys not a list": ("normalization.proprio_keys", "joint_states", r"'normalization.proprio_keys' must be a list"),
    "no views": ("views", DELETE, r"required field 'views' is missing"),
    "views not a list": ("views", "agentview", r"field 'views' must be list, got str"),
    "empty views": ("views", [], r"field 'views' must be a non-empty list of view names"),
    "one view too few": ("views", ["agentview"], r"field 'views' has 1 entries, the model's num_views is 2"),
    "no text encoder": ("text_encoder", DELETE, r"required field 'text_encoder' is missing"),
    "text encoder not an object": ("text_encoder", "minilm", r"field 'text_encoder' must be dict, got str"),
    "unknown text encoder field": ("text_encoder.bogus", 1, r"field 'text_encoder' does not fit TextEncoderConfig"),
    "bad text encoder value": ("text_encoder.pooling", "max", r"field 'text_encoder' does not fit TextEncoderConfig.*pooling"),
}  # fmt: skip


@pytest.mark.parametrize("case", list(BAD_META))
def test_a_policy_checkpoint_with_a_missing_or_malformed_field_names_it(bc_checkpoint, tmp_path, case):
    entry, value, message = BAD_META[case]
    folder = _copy(bc_checkpoint, tmp_path)
    _edit(folder, _set(entry, value))
    with pytest.raises(CheckpointError, match=r"run/last/config\.json: .*" + message):
        load_policy(folder)


def _tiny_track_transformer(folder: Path) -> Path:
    torch.manual_seed(0)
    config = TrackTransformerConfig(image_size=32, patch_size=8, num_points=4, horizon=8, track_patch_size=4, dim=32,
                                    depth=1, heads=2, text_dim=16)  # fmt: skip
    # the metadata every track transformer checkpoint carries (train-tracks writes it)
    extra = {"text_encoder": {}, "dataset": {"views": ["agentview", "eye_in_hand"]}}
    return save_checkpoint(folder, TrackTransformer(config), extra)


def test_the_track_transformer_loads_from_inside_the_run_folder_only(bc_checkpoint, tmp_path):
    folder = _copy(bc_checkpoint, tmp_path)
    run = folder.parent
    _tiny_track_transformer(run / "track_transformer")
    _edit(folder, _set("track_transformer", "../track_transformer"))  # what ATM training writes
    assert load_policy(folder).track_model is not None

    outside = _tiny_track_transformer(tmp_path / "elsewhere" / "track_transformer")  # loadable, but not ours
    for entry in ["../../elsewhere/track_transformer", str(outside), "..", "../.."]:
        _edit(folder, _set("track_transformer", entry))
        with pytest.raises(CheckpointError, match=r"run/last/config\.json: field 'track_transformer' .*outside"):
            load_policy(folder)

    # A symlink inside the run folder that leads out of it is refused as well.
    shutil.rmtree(run / "track_transformer")
    (run / "track_transformer").symlink_to(outside, target_is_directory=True)
    _edit(folder, _set("track_transformer", "../track_transformer"))
    with pytest.raises(CheckpointError, match=r"resolves to .*elsewhere/track_transformer, outside the policy's run"):
        load_policy(folder)

    (run / "track_transformer").unlink()
    with pytest.raises(FileNotFoundError, match=r"track transformer .* is missing"):
        load_policy(folder)
    _edit(folder, _set("track_transformer", 3))
    with pytest.raises(CheckpointError, match=r"field 'track_transformer' must be a relative path"):
        load_policy(folder)


def test_an_atm_policy_without_its_track_transformer_entry_is_refused(bc_checkpoint, tmp_path):
    """(Before, it silently acted as BC: with zeros for tracks.)"""
    meta = read_config(bc_checkpoint)
    spec = policy_spec("atm")
    atm = spec.policy_cls(spec.policy_cls.config_class.from_dict({**meta["model_config"], "bc_mode": False}))
    extra = {k: v for k, v in meta.items() if k not in RESERVED_KEYS}
    folder = save_checkpoint(tmp_path / "run" / "last", atm, {**extra, "policy": "atm", "method": "atm"})
    _tiny_track_transformer(tmp_path / "run" / "track_transformer")
    with pytest.raises(CheckpointError, match=r"run/last/config\.json: required field 'track_transformer'"):
        load_policy(folder)
    _edit(folder, _set("track_transformer", "../track_transformer"))
    assert load_policy(folder).track_model is not None


# ----------------------------------------------------------------------------- unusable folders


def test_checkpoint_error_is_a_value_error_and_a_file_not_found_error():
    error = CheckpointError("runs/tt/best has no config.json")
    assert isinstance(error, ValueError) and isinstance(error, FileNotFoundError)
    assert str(error) == "runs/tt/best has no config.json"


@pytest.mark.parametrize("remove", ["config.json", "model.safetensors", "both", "folder"])
def test_every_unusable_checkpoint_folder_raises_checkpoint_error(tmp_path, remove):
    folder = save_checkpoint(tmp_path / "ckpt", _Tiny(_Config()))
    if remove == "folder":
        shutil.rmtree(folder)
    for name in {"both": ["config.json", "model.safetensors"]}.get(remove, [remove]):
        (folder / name).unlink(missing_ok=True)
    expected = {"folder": "does not exist", "both": "no config.json and no model.safetensors"}.get(remove, remove)
    for load in (read_config, load_checkpoint):
        with pytest.raises(CheckpointError, match=expected):
            load(folder)


def test_a_file_given_as_checkpoint_folder_says_so(tmp_path):
    path = tmp_path / "tiny.h5"
    path.write_bytes(b"\x89HDF")
    with pytest.raises(CheckpointError, match=r"tiny\.h5 is a file, expected a checkpoint folder holding config\.json"):
        load_checkpoint(path)
    with pytest.raises(CheckpointError, match="is a file"):
        load_policy(path)


def test_weights_missing_when_loaded_raise_checkpoint_error(tmp_path):
    folder = save_checkpoint(tmp_path / "ckpt", _Tiny(_Config()))
    (folder / "model.safetensors").unlink()
    with pytest.raises(CheckpointError, match=r"has no model\.safetensors"):
        load_weights(folder, _Tiny(_Config()))

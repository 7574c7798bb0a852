"""`anytraj viz attention`: the captured weights are the model's own, capturing changes nothing, and
the command draws every view or refuses bad input before writing anything."""

from __future__ import annotations

import json
import re
import shutil

import imageio.v3 as iio
import numpy as np
import pytest
import torch

from anytraj.cli import main
from anytraj.data.format import Dataset
from anytraj.models.configuration_track_transformer import TrackTransformerConfig
from anytraj.models.modeling_track_transformer import TrackTransformer
from anytraj.viz.attention import (
    CAPTION_LINE,
    GAP,
    SCALE,
    attention_focus,
    attention_maps,
    capture_attention,
    focus_measures,
    render_attention,
    track_patch_attention,
)

TINY_TT = {"dim": 32, "depth": 1, "heads": 2}
SMALL = {"image_size": 32, "patch_size": 8, "num_points": 4, "horizon": 8, "track_patch_size": 4, "dim": 32,
         "depth": 2, "heads": 4, "text_dim": 16, "dropout": 0.1}  # fmt: skip


@pytest.fixture
def model() -> TrackTransformer:
    torch.manual_seed(0)
    return TrackTransformer(TrackTransformerConfig(**SMALL)).eval()


def _batch(B: int = 2, K: int = 5) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(1)
    image = torch.rand(B, 3, 32, 32, generator=g)
    text = torch.randn(B, 16, generator=g)
    query = torch.rand(B, K, 2, generator=g)
    return image, text, query


def test_capturing_changes_neither_outputs_nor_weights(model):
    image, text, query = _batch()
    state = {k: v.clone() for k, v in model.state_dict().items()}
    plain = model.predict(image, text, query)
    batch = {"image": image, "text_emb": text, "tracks": query[:, :, None].expand(-1, -1, 8, -1).contiguous()}
    model.train()
    torch.manual_seed(3)  # dropout draws from the global generator: the hook must draw nothing
    loss, _ = model(batch, generator=torch.Generator().manual_seed(4))
    with capture_attention(model) as weights:
        torch.manual_seed(3)
        loss_captured, _ = model(batch, generator=torch.Generator().manual_seed(4))
        captured = model.predict(image, text, query)
    assert torch.equal(plain, captured) and torch.equal(loss, loss_captured)  # bit for bit
    assert len(weights) == 2 * SMALL["depth"]  # one per block per forward
    assert model.state_dict().keys() == state.keys()
    assert all(torch.equal(v, state[k]) for k, v in model.state_dict().items())
    assert all(not block.attn._forward_hooks for block in model.blocks)  # removed on exit


def test_captured_weights_are_the_attention_the_model_applies(model):
    image, text, query = _batch()
    seen = []
    hooks = [b.attn.register_forward_hook(lambda m, args, out: seen.append((m, args[0], out))) for b in model.blocks]
    with capture_attention(model) as weights:
        model.predict(image, text, query)
    for h in hooks:
        h.remove()
    for A, (module, x, out) in zip(weights, seen, strict=True):
        B, N, D = x.shape
        assert A.shape == (B, SMALL["heads"], N, N)
        torch.testing.assert_close(A.sum(-1), torch.ones(B, SMALL["heads"], N))
        v = module.qkv(x)[..., 2 * D :].view(B, N, SMALL["heads"], -1).transpose(1, 2)  # (B, h, N, d)
        y = module.proj((A @ v).transpose(1, 2).reshape(B, N, D))  # attention applied by hand
        torch.testing.assert_close(y[:, N - out.shape[1] :], out, rtol=1e-5, atol=1e-5)  # the rows it computed
    assert seen[-1][2].shape[1] < seen[0][2].shape[1]  # predict's last block: the track tokens only


def test_maps_average_heads_steps_and_points(model):
    image, text, query = _batch(B=2, K=5)
    per_point = track_patch_attention(model, image, text, query)  # (L, B, K, P)
    assert per_point.shape == (2, 2, 5, 16) and (per_point >= 0).all() and (per_point.sum(-1) <= 1 + 1e-6).all()
    frames = (image.permute(0, 2, 3, 1) * 255).round().to(torch.uint8).numpy()  # (V, S, S, 3)
    mean = attention_maps(model, frames, text[0].numpy(), query.numpy())  # (L, V, 4, 4)
    assert mean.shape == (2, 2, 4, 4) and mean.dtype == np.float32
    points = [attention_maps(model, frames, text[0].numpy(), query.numpy(), point=k) for k in range(5)]
    np.testing.assert_allclose(np.mean(points, axis=0), mean, rtol=1e-5, atol=1e-7)
    # no per-point identity: shuffling the points leaves the mean and moves each point's map with it
    order = [3, 0, 4, 1, 2]
    np.testing.assert_allclose(attention_maps(model, frames, text[0].numpy(), query[:, order].numpy()), mean, atol=1e-6)
    shuffled = attention_maps(model, frames, text[0].numpy(), query[:, order].numpy(), point=1)
    np.testing.assert_allclose(shuffled, points[0], atol=1e-6)
    with pytest.raises(ValueError, match="point 5: there are 5 query points"):
        attention_maps(model, frames, text[0].numpy(), query.numpy(), point=5)


def test_the_heat_map_lies_over_its_patch():
    frame = np.full((32, 32, 3), 128, dtype=np.uint8)
    attn = np.zeros((4, 4), dtype=np.float32)
    attn[1, 3] = 0.2  # row 1, column 3: x in [24, 32), y in [8, 16)
    panel = render_attention(frame, attn, np.array([[0.1, 0.9]]), caption=("a", "b"))
    assert panel.shape == (2 * CAPTION_LINE + 32 * SCALE, 32 * SCALE, 3)
    image = panel[2 * CAPTION_LINE :].astype(int)
    hot, cold = image[12 * SCALE, 28 * SCALE], image[28 * SCALE, 4 * SCALE]
    assert hot[0] > hot[2] and cold[2] > cold[0]  # red over the patch, blue far from it


@pytest.fixture(scope="module")
def tt(tiny_dataset, tiny_tracks, tiny_train_config, tmp_path_factory):
    from anytraj.models.training_track_transformer import train_track_transformer

    out = tmp_path_factory.mktemp("tt_attention")
    return str(train_track_transformer(tiny_dataset, tiny_train_config(out, 2), model_overrides=TINY_TT).last_path)


def test_one_frame_both_views_side_by_side(tt, tiny_dataset, tmp_path, capsys):
    out = tmp_path / "a.png"
    assert main(["viz", "attention", tt, tiny_dataset, "--episode", "1", "--frame", "5", "--out", str(out)]) == 0
    assert re.search(r"layer 1/1, heads averaged, mean over \d+ annotated points\): .*a\.png", capsys.readouterr().out)
    image = iio.imread(out)
    assert image.shape == (3 * CAPTION_LINE + 64 * SCALE, 2 * 64 * SCALE + GAP, 3)  # agentview | eye_in_hand

    out = tmp_path / "b.png"
    assert main(["viz", "attention", tt, tiny_dataset, "--view", "eye_in_hand", "--layer", "1", "--point", "3",
                 "--grid", "--out", str(out)]) == 0  # fmt: skip
    assert "layer 1/1, heads averaged, point 3 of 32 policy grid points" in capsys.readouterr().out
    assert iio.imread(out).shape == (3 * CAPTION_LINE + 64 * SCALE, 64 * SCALE, 3)


def test_several_frames_a_row_each(tt, tiny_dataset, tmp_path, capsys):
    out = tmp_path / "a.png"
    assert main(["viz", "attention", tt, tiny_dataset, "--view", "agentview", "--frame", "2,5,9", "--out",
                 str(out)]) == 0  # fmt: skip
    assert iio.imread(out).shape == (3 * (3 * CAPTION_LINE + 64 * SCALE), 64 * SCALE, 3)
    single = tmp_path / "b.png"
    assert main(["viz", "attention", tt, tiny_dataset, "--view", "agentview", "--frame", "2", "--out",
                 str(single)]) == 0  # fmt: skip
    rows, row = iio.imread(out), 3 * CAPTION_LINE + 64 * SCALE
    np.testing.assert_array_equal(rows[:row], iio.imread(single))  # the points are chosen at the first frame shown
    assert not np.array_equal(rows[row : 2 * row], rows[:row])
    with pytest.raises(SystemExit):  # a usage error, from the parser
        main(["viz", "attention", tt, tiny_dataset, "--frame", "3,x", "--out", str(tmp_path / "c.png")])
    assert "expected a frame index >= 0, indices like 4,12,20, or 'all', got '3,x'" in capsys.readouterr().err


def test_focus_measures_tell_a_spread_map_from_a_peaked_one():
    uniform = np.full((4, 5), 0.5 / 20)  # half the attention on the image, spread evenly over 20 patches
    peaked = np.zeros((4, 5))
    peaked[1, 2] = 0.8
    m = focus_measures(np.stack([uniform, peaked]))
    np.testing.assert_allclose(m["image_share"], [0.5, 0.8])
    np.testing.assert_allclose(m["entropy"], [1.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(m["top10_share"], [2 / 20, 1.0])  # the top 10 % of 20 patches: 2 of them


def test_attention_focus_averages_every_nth_frame_of_the_episodes(tt, tiny_dataset, tmp_path):
    focus = attention_focus(tt, tiny_dataset, ["demo_0", "demo_1"], every=4)
    with Dataset(tiny_dataset) as ds:
        expected = sum(-(-ds.length(d) // 4) for d in ("demo_0", "demo_1"))
    assert focus["frames"] == expected and set(focus["views"]) == {"agentview", "eye_in_hand"}
    for measures in [*focus["views"].values(), focus["mean"]]:
        assert 0 < measures["image_share"] <= 1 and 0 < measures["entropy"] <= 1 and 0 < measures["top10_share"] <= 1
    one = attention_focus(tt, tiny_dataset, ["demo_0"], every=4)
    assert one["frames"] < focus["frames"] and one["views"] != focus["views"]
    with pytest.raises(ValueError, match="at least one episode"):
        attention_focus(tt, tiny_dataset, [], every=4)


def test_every_frame_as_a_video(tt, tiny_dataset, tmp_path):
    out = tmp_path / "a.mp4"
    assert main(["viz", "attention", tt, tiny_dataset, "--view", "agentview", "--frame", "all", "--point", "0",
                 "--out", str(out)]) == 0  # fmt: skip
    with Dataset(tiny_dataset) as ds:
        assert iio.imread(out).shape[0] == ds.length("demo_0")


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (["--episode", "99"], "no episode 'demo_99'"),
        (["--view", "topview"], "--view 'topview': "),
        (["--layer", "2"], "--layer 2: "),
        (["--point", "99"], "--point 99: there are "),
        (["--frame", "9999"], "--frame 9999: demo_0 has"),
        (["--frame", "3,9999"], "--frame 9999: demo_0 has"),
        (["--frame", "all"], "--frame all is a video"),
        (["--not-a-tt"], "expected 'track_transformer'"),
    ],
)
def test_bad_input_is_one_line_naming_it_and_writes_nothing(tt, tiny_dataset, tmp_path, capsys, flags, message):
    if flags == ["--not-a-tt"]:
        other = tmp_path / "policy"
        shutil.copytree(tt, other)
        config = json.loads((other / "config.json").read_text())
        (other / "config.json").write_text(json.dumps({**config, "model_type": "atm"}))
        tt, flags = str(other), []
    out = tmp_path / "a.png"
    assert main(["viz", "attention", tt, tiny_dataset, *flags, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1, err
    assert not out.exists() and not list(tmp_path.glob(".a.png*"))

"""The instruction encoder on the real bundled all-MiniLM-L6-v2 (offline)."""

from __future__ import annotations

import json
import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np
import pytest

from anytraj.text.encoder import TextEncoder, TextEncoderConfig, default_model_path, embed_instructions


@pytest.fixture(scope="module")
def encoder() -> TextEncoder:
    return TextEncoder(TextEncoderConfig())


def test_dim_dtype_and_determinism(encoder):
    assert encoder.dim == 384
    texts = ["open the drawer", "press the button"]
    a = encoder.embed(texts)
    assert a.shape == (2, 384) and a.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(a, axis=1), 1.0, atol=1e-5)
    fresh = TextEncoder(TextEncoderConfig())  # a new model instance, empty memo: recomputes
    b = fresh.embed(list(reversed(texts)))[::-1]
    np.testing.assert_array_equal(a, b)
    assert encoder.embed([]).shape == (0, 384)


def test_matches_sentence_transformers(encoder):
    from sentence_transformers import SentenceTransformer

    texts = ["open the top drawer of the cabinet", "put the bowl on the plate"]
    ref = SentenceTransformer(str(default_model_path()), device="cpu").encode(texts)
    np.testing.assert_allclose(encoder.embed(texts), ref, atol=1e-5)


def test_similar_instructions_are_closer(encoder):
    a, b, c = encoder.embed(["open the drawer", "open the drawer please", "press the button"])
    assert float(a @ b) > float(a @ c) + 0.2
    assert float(a @ b) > float(b @ c) + 0.2


def test_memo_and_cache_file_skip_recomputation(tmp_path):
    cache = tmp_path / "cache" / "text.json"
    enc = TextEncoder(TextEncoderConfig(), cache_path=cache)
    first = enc.embed(["open the drawer", "press the button", "open the drawer"])
    assert enc.num_computed == 2  # duplicates computed once
    enc.embed(["press the button", "open the drawer"])
    assert enc.num_computed == 2  # memo hit
    assert cache.is_file() and not list(cache.parent.glob("*.tmp"))
    raw = json.loads(cache.read_text())
    assert set(raw["models"][enc.model_id]) == {"open the drawer", "press the button"}

    again = TextEncoder(TextEncoderConfig(), cache_path=cache)  # a later run: served from the file
    second = again.embed(["open the drawer", "press the button", "open the drawer"])
    assert again.num_computed == 0
    np.testing.assert_array_equal(first, second)
    again.embed(["close the window"])
    assert again.num_computed == 1

    other = TextEncoder(TextEncoderConfig(pooling="cls"), cache_path=cache)  # another identity, same file
    assert other.model_id != enc.model_id
    cls_vec = other.embed(["open the drawer"])
    assert other.num_computed == 1
    assert not np.allclose(cls_vec, first[:1])
    raw = json.loads(cache.read_text())
    assert set(raw["models"]) == {enc.model_id, other.model_id}  # entries merged, none lost


def test_embed_instructions_helper(encoder):
    out = embed_instructions(["open the drawer", "press the button", "open the drawer"], encoder=encoder)
    assert list(out) == ["open the drawer", "press the button"]
    assert all(v.shape == (384,) and v.dtype == np.float32 for v in out.values())


def test_missing_or_wrong_folder_gives_clear_error(tmp_path):
    missing = tmp_path / "no_such_model"
    with pytest.raises(FileNotFoundError, match="no_such_model"):
        TextEncoder(TextEncoderConfig(model_path=str(missing)))
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="empty"):
        TextEncoder(TextEncoderConfig(model_path=str(tmp_path / "empty")))
    with pytest.raises(ValueError, match="pooling"):
        TextEncoderConfig(pooling="max")

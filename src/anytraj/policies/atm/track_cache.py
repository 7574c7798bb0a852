"""ATM's predicted tracks: the frozen track transformer on the fixed 32-point grid of every frame.

Training needs the predictions for every frame and view of the labeled episodes; they are
computed once (`build_track_cache`) and read from memory by the policy windows, so the track
transformer never runs inside the training loop.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from anytraj.data.format import Dataset
from anytraj.tracking.sampling import fixed_policy_grid
from anytraj.training.bf16_inference import compiled, inference_autocast
from anytraj.training.openvino_runtime import inference_runtime, openvino_function
from anytraj.training.precision import measured_precision, model_key


@torch.no_grad()
def predict_grid_tracks(
    model: torch.nn.Module,
    frames: np.ndarray,
    text_emb: np.ndarray,
    num_points: int = 32,
    batch_size: int = 64,
    precision: str | None = None,
) -> np.ndarray:
    """(T, H, W, 3) uint8 frames of one view -> (T, K, horizon, 2) predicted tracks of the fixed grid.

    `precision` None: the one measured faster for this model and batch size (`measured_precision`, on the
    first batch; the others follow it)."""
    grid = torch.from_numpy(fixed_policy_grid(num_points).astype(np.float32))  # (K, 2)
    text = torch.from_numpy(np.asarray(text_emb, dtype=np.float32))

    runtime = inference_runtime()  # "openvino": exported and run by OpenVINO (training/openvino_runtime.py)

    def predict(p: str, chunk: torch.Tensor) -> torch.Tensor:
        B = len(chunk)
        if runtime == "openvino":
            return openvino_function(model, "predict", model.predict, p)(
                chunk, text.expand(B, -1), grid.expand(B, -1, -1)
            )
        with inference_autocast(p, model):
            return compiled(model, "predict")(chunk, text.expand(B, -1), grid.expand(B, -1, -1))

    out = []
    for start in range(0, len(frames), batch_size):
        chunk = torch.from_numpy(frames[start : start + batch_size]).permute(0, 3, 1, 2).float() / 255.0
        if precision is None:
            on = () if runtime == "torch" else (runtime,)  # the torch runtime's keys as they were
            key = model_key(getattr(model, "config", None), tuple(chunk.shape), num_points, *on)
            precision = measured_precision("track_transformer", key, lambda p, chunk=chunk: predict(p, chunk))
        out.append(predict(precision, chunk).float().numpy())
    return np.concatenate(out).astype(np.float32)


def build_track_cache(
    model: torch.nn.Module,
    dataset: str | Path,
    demos: list[str],
    views: list[str],
    text_embeddings: dict[str, np.ndarray],
    num_points: int = 32,
    progress: bool = True,
) -> dict[str, np.ndarray]:
    """demo -> (T, V, K, horizon, 2) predicted grid tracks of every frame and view."""
    cache = {}
    with Dataset(dataset) as ds:
        for demo in tqdm(demos, desc="predict tracks", unit="ep", disable=not progress):
            ep = ds.episode(demo, keys=[f"{v}_rgb" for v in views])
            text = text_embeddings[str(ds.attrs(demo)["instruction"])]
            per_view = [predict_grid_tracks(model, ep.obs[f"{v}_rgb"], text, num_points) for v in views]
            cache[demo] = np.stack(per_view, axis=1)  # (T, V, K, H, 2)
    return cache

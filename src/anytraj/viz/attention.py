"""Where the track transformer looks: attention of the track tokens on the image patches (`anytraj viz attention`).

The paper's appendix (figure "Attention maps of Track Transformer trained with and without human
videos") shows, over the frame, how much the track tokens attend to each image patch: focused on
the arm and the objects for a model trained on many videos, dispersed over the background for one
trained on few. Here, per layer:

    weights   softmax(q k^T / sqrt(d)) of the block       (B, heads, N, N), N = P + 1 + K * H/tp
    heads     averaged                                    (B, N, N)
    rows      the track tokens, P + 1 onwards             (B, K, H/tp, N)
    columns   the image patches, 0 .. P - 1               (B, K, H/tp, P)
    steps     averaged over each point's H/tp tokens      (B, K, P)
    points    averaged over the K points, or one of them  (B, P) -> (B, S/p, S/p), row-major like patchify

The weights are the raw softmax values: a map sums to the share of the track tokens' attention
that went to image patches (the rest went to the instruction token and to the track tokens). The
figure spans each map's colours from its minimum to its maximum and prints both, with that share.

`attention_focus` turns the maps into numbers over many held-out frames, so that "focused" and
"dispersed" can be compared between models rather than read off one picture: per view, the share
of the attention on the image, the normalized entropy of its spread over the patches (1 = uniform,
0 = one patch) and the share of it on the top 10 % of the patches.

The model is not changed: a forward hook on each block's attention reads the block's input and
recomputes the weights from the same qkv projection, while the model's own fused
scaled_dot_product_attention runs as always, so predictions and the state_dict are those of a plain
call (tested bit for bit).
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from contextlib import contextmanager, nullcontext
from pathlib import Path

import cv2
import matplotlib
import numpy as np
import torch

from anytraj.atomic import write_bytes_atomic
from anytraj.models.modeling_track_transformer import SelfAttention, TrackTransformer
from anytraj.viz.tracks import point_colors, write_video

SCALE = 4  # frames are upscaled (nearest) so that 128 px panels are 512 px wide
ALPHA = 0.5  # weight of the heat map in the blend
CAPTION_LINE = 16  # px per caption line above each panel
GAP = 6  # px of white between the views


@contextmanager
def capture_attention(model: TrackTransformer) -> Iterator[list[torch.Tensor]]:
    """While open, every forward of `model` appends each block's attention weights (B, heads, N, N), fp32. In
    `predict` the last block computes only the track tokens' outputs: its other rows are the weights those tokens
    would have had (the maps read only the track tokens' rows)."""
    weights: list[torch.Tensor] = []

    def hook(module: SelfAttention, args: tuple[torch.Tensor, ...], _output: torch.Tensor) -> None:
        x = args[0]  # (B, N, D) the block's layer-normed input
        B, N, D = x.shape
        d = D // module.heads
        with torch.no_grad():
            q, k, _ = module.qkv(x).float().split(D, dim=2)  # 2 x (B, N, D)
            q = q.view(B, N, module.heads, d).transpose(1, 2)  # (B, h, N, d)
            k = k.view(B, N, module.heads, d).transpose(1, 2)  # (B, h, N, d)
            weights.append((q @ k.transpose(-2, -1) / math.sqrt(d)).softmax(-1))  # (B, h, N, N)

    handles = [block.attn.register_forward_hook(hook) for block in model.blocks]
    try:
        yield weights
    finally:
        for handle in handles:
            handle.remove()


@torch.no_grad()
def track_patch_attention(
    model: TrackTransformer, images: torch.Tensor, text_emb: torch.Tensor, query_points: torch.Tensor
) -> torch.Tensor:
    """images (B, C, S, S) in [0, 1], text_emb (B, text_dim), query_points (B, K, 2) normalized
    -> (L, B, K, P): per layer, each point's attention on the image patches (heads and its H/tp
    track tokens averaged), in eval mode (no dropout, no image masking), as `predict` runs."""
    c = model.config
    P, Hp = c.num_patches, c.num_track_patches
    B, K, _ = query_points.shape
    with capture_attention(model) as weights:
        model.predict(images, text_emb, query_points)
    attn = torch.stack(weights).mean(2)  # (L, B, N, N) heads averaged
    attn = attn[:, :, P + 1 :, :P]  # (L, B, K*Hp, P) rows: track tokens; columns: image patches
    return attn.reshape(len(weights), B, K, Hp, P).mean(3)  # (L, B, K, P)


def attention_maps(
    model: TrackTransformer,
    frames: np.ndarray,
    text_emb: np.ndarray,
    query_points: np.ndarray,
    point: int | None = None,
) -> np.ndarray:
    """frames (V, S, S, 3) uint8, one per view; text_emb (text_dim,); query_points (V, K, 2) normalized
    -> (L, V, S/p, S/p) float32: per layer and view, the track tokens' attention on the image patches,
    heads averaged, the mean over the K points (or point `point` alone). Raw softmax weights."""
    frames, query_points = np.asarray(frames), np.asarray(query_points, dtype=np.float32)
    if frames.ndim != 4 or query_points.ndim != 3 or len(query_points) != len(frames):
        raise ValueError(
            f"expected frames (V, S, S, 3) and query_points (V, K, 2), got {frames.shape}, {query_points.shape}"
        )
    K = query_points.shape[1]
    if point is not None and not 0 <= point < K:
        raise ValueError(f"point {point}: there are {K} query points (0..{K - 1})")
    images = torch.from_numpy(frames).permute(0, 3, 1, 2).float() / 255.0  # (V, 3, S, S)
    text = torch.from_numpy(np.asarray(text_emb, dtype=np.float32))[None].expand(len(frames), -1)  # (V, text_dim)
    attn = track_patch_attention(model, images, text, torch.from_numpy(query_points))  # (L, V, K, P)
    attn = attn.mean(2) if point is None else attn[:, :, point]  # (L, V, P)
    g = model.config.image_size // model.config.patch_size
    return attn.reshape(*attn.shape[:2], g, g).numpy().astype(np.float32)  # (L, V, g, g)


def render_attention(
    frame: np.ndarray,
    attn: np.ndarray,
    points: np.ndarray,
    highlight: int | None = None,
    caption: tuple[str, ...] = (),
    scale: int = SCALE,
) -> np.ndarray:
    """One panel: the frame (H, W, 3) uint8, the map (g, g) scaled to [min, max], upsampled (bicubic)
    and blended (`jet`), the query points (K, 2) normalized drawn on top (point `highlight` large and
    ringed in white), caption lines above -> (len(caption) * CAPTION_LINE + H * scale, W * scale, 3) uint8."""
    H, W = frame.shape[:2]
    canvas = frame.repeat(scale, axis=0).repeat(scale, axis=1)  # (H*s, W*s, 3)
    attn = np.asarray(attn, dtype=np.float32)
    heat = (attn - attn.min()) / max(float(attn.max() - attn.min()), 1e-12)  # (g, g) in [0, 1]: min-max, for contrast
    heat = cv2.resize(heat, (W * scale, H * scale), interpolation=cv2.INTER_CUBIC).clip(0.0, 1.0)
    colored = (matplotlib.colormaps["jet"](heat)[..., :3] * 255).round().astype(np.uint8)  # (H*s, W*s, 3)
    canvas = cv2.addWeighted(canvas, 1.0 - ALPHA, colored, ALPHA, 0.0)
    colors = point_colors(len(points))
    for k, (x, y) in enumerate(np.asarray(points) * (W * scale, H * scale)):
        centre, big = (round(x - 0.5), round(y - 0.5)), k == highlight  # cv2 puts pixel centres at integers
        color = tuple(int(v) for v in colors[k])
        cv2.circle(canvas, centre, scale + 2 if big else scale, (0, 0, 0), -1, cv2.LINE_AA)  # dark outline
        cv2.circle(canvas, centre, scale + 1 if big else scale - 1, color, -1, cv2.LINE_AA)
        if big:
            cv2.circle(canvas, centre, 2 * scale + 2, (255, 255, 255), 2, cv2.LINE_AA)
    strip = np.zeros((len(caption) * CAPTION_LINE, W * scale, 3), dtype=np.uint8)
    for i, line in enumerate(caption):
        font = 0.4  # shrunk until the line fits the panel
        while font > 0.25 and cv2.getTextSize(line, cv2.FONT_HERSHEY_SIMPLEX, font, 1)[0][0] > W * scale - 8:
            font -= 0.025
        cv2.putText(
            strip, line, (4, (i + 1) * CAPTION_LINE - 4), cv2.FONT_HERSHEY_SIMPLEX, font, (255,) * 3, 1, cv2.LINE_AA
        )
    return np.concatenate([strip, canvas])


def side_by_side(panels: list[np.ndarray]) -> np.ndarray:
    """Panels (h, w_i, 3) of equal height -> one image with a white gap between them."""
    gap = np.full((panels[0].shape[0], GAP, 3), 255, dtype=np.uint8)
    return np.concatenate([p for panel in panels for p in (gap, panel)][1:], axis=1)


def write_png(image: np.ndarray, path: str | Path) -> Path:
    """(H, W, 3) uint8 RGB -> PNG, written beside `path` and renamed into place."""
    path = Path(path)
    ok, data = cv2.imencode(".png", np.ascontiguousarray(image[..., ::-1]))  # cv2 wants BGR
    if not ok:
        raise ValueError(f"{path}: PNG encoding failed")
    return write_bytes_atomic(path, data.tobytes())


def attention_figure(
    checkpoint: str | Path,
    dataset: str | Path,
    episode: str,
    out: str | Path,
    view: str | None = None,
    frame: int | list[int] | None = 0,
    layer: int | None = None,
    point: int | None = None,
    num_points: int = 32,
    grid: bool = False,
    fps: int = 10,
) -> tuple[Path, str]:
    """`anytraj viz attention`: a track transformer checkpoint's attention maps on one frame of an
    episode (a PNG), on several (a list: a PNG with a row per frame) or on every frame (`frame=None`, an
    MP4); every view it was trained on side by side, or `view` alone. `layer` counts from 1 (default:
    the last). Query points: at most `num_points` annotated points, a fixed random subset of those visible at the first frame shown,
    followed along their annotated tracks; with `grid`, or when the dataset has no track sidecar,
    the policy's fixed grid. Everything is checked before anything is computed or written.
    Returns (the file, a one-line description of what it shows)."""
    from anytraj.data.format import Dataset
    from anytraj.data.tracks_sidecar import TrackSidecar, sidecar_path
    from anytraj.models.training_track_transformer import load_track_transformer
    from anytraj.text.encoder import TextEncoderConfig, embed_instructions

    out = Path(out)
    want = ".png" if frame is not None else ".mp4"
    if out.suffix.lower() != want:
        raise ValueError(
            f"--out {out}: {'one frame is a PNG' if frame is not None else '--frame all is a video'}, "
            f"give a {want} name"
        )
    model, meta = load_track_transformer(checkpoint)
    depth = model.config.depth
    layer = depth if layer is None else layer
    if not 1 <= layer <= depth:
        raise ValueError(f"--layer {layer}: {checkpoint} has {depth} layer{'s' * (depth > 1)} (1..{depth})")
    trained_views = meta["dataset"]["views"]
    if view is not None and view not in trained_views:
        raise ValueError(f"--view {view!r}: {checkpoint} was trained on views {trained_views}")
    views = [view] if view is not None else trained_views
    use_grid = grid or not sidecar_path(dataset).is_file()

    with Dataset(dataset) as ds:
        demo = ds.resolve_name(episode)
        missing = [v for v in views if v not in ds.views()]
        if missing:
            raise ValueError(f"{dataset} has no view {missing[0]!r} (it has {ds.views()})")
        ep = ds.episode(demo, keys=[f"{v}_rgb" for v in views])
        videos = np.stack([ep.obs[f"{v}_rgb"] for v in views], axis=1)  # (T, V, S, S, 3)
        instruction = str(ds.attrs(demo)["instruction"])
        if not use_grid:
            with TrackSidecar(sidecar_path(dataset), ds) as sidecar:
                annotated = [sidecar.tracks(demo, v) for v in views]  # V x ((T, N, 2), (T, N))
    T = len(videos)
    frames = list(range(T)) if frame is None else [frame] if isinstance(frame, int) else list(frame)
    bad = [t for t in frames if not 0 <= t < T]
    if bad or not frames:
        shown = ",".join(map(str, bad)) if bad else "(none)"
        raise ValueError(f"--frame {shown}: {demo} has {T} frames (0..{T - 1})")
    if videos.shape[2] != model.config.image_size:
        raise ValueError(f"{dataset}: frames are {videos.shape[2]} px, {checkpoint} takes {model.config.image_size} px")

    queries = query_points_along(None if use_grid else annotated, T, len(views), frames[0], num_points)
    K = queries.shape[2]
    if point is not None and not 0 <= point < K:
        raise ValueError(f"--point {point}: there are {K} query points (0..{K - 1})")

    text = embed_instructions([instruction], TextEncoderConfig(**meta["text_encoder"]))[instruction]
    source = "policy grid points" if use_grid else "annotated points"
    what = f"layer {layer}/{depth}, heads averaged, " + (
        f"point {point} of {K} {source}" if point is not None else f"mean over {K} {source}"
    )

    def image(t: int) -> np.ndarray:
        maps = attention_maps(model, videos[t], text, queries[t], point=point)[layer - 1]  # (V, g, g)
        panels = []
        for v, name in enumerate(views):
            caption = (
                f"{name}  {demo}  frame {t}",
                what,
                f"colours span {maps[v].min():.4f}..{maps[v].max():.4f}; {maps[v].sum():.0%} on the image",
            )
            panels.append(render_attention(videos[t, v], maps[v], queries[t, v], highlight=point, caption=caption))
        return side_by_side(panels)

    if frame is not None:
        return write_png(np.concatenate([image(t) for t in frames]), out), what  # a row per frame
    return write_video((image(t) for t in frames), out, fps=fps), what


def query_points_along(
    annotated: list[tuple[np.ndarray, np.ndarray]] | None, T: int, V: int, first: int, num_points: int
) -> np.ndarray:
    """(T, V, K, 2) normalized query points: per view at most `num_points` annotated points, a fixed random
    subset of those visible at frame `first`, followed along their tracks (annotated: V x ((T, N, 2), (T, N)));
    None: the policy's fixed grid of `num_points` at every frame."""
    from anytraj.data.track_windows import TRACK_RANGE, visible_candidates
    from anytraj.tracking.sampling import fixed_policy_grid

    if annotated is None:
        return np.broadcast_to(fixed_policy_grid(num_points), (T, V, num_points, 2))
    rng = np.random.default_rng(0)
    ids = [rng.permutation(visible_candidates(vis[first]))[:num_points] for _, vis in annotated]
    K = min(len(i) for i in ids)  # one (V, K, 2) batch: as many points in every view
    queries = np.stack([tr[:, i[:K]] for (tr, _), i in zip(annotated, ids, strict=True)], axis=1)  # (T, V, K, 2)
    return queries.clip(*TRACK_RANGE)  # an occluded point may project far off the image: as in training


def focus_measures(maps: np.ndarray) -> dict[str, np.ndarray]:
    """maps (..., g, g) raw patch attention -> per map: "image_share" (its sum: the share of the track tokens'
    attention on the image), "entropy" (of the spread over the patches, divided by log(patches): 1 = uniform,
    0 = one patch) and "top10_share" (the share of the map on its top 10 % of patches)."""
    flat = np.asarray(maps, dtype=np.float64).reshape(*maps.shape[:-2], -1)  # (..., P)
    P = flat.shape[-1]
    total = flat.sum(-1)
    spread = flat / np.maximum(total, 1e-30)[..., None]
    entropy = -(spread * np.log(np.maximum(spread, 1e-30))).sum(-1) / np.log(P)
    top = max(1, math.ceil(0.1 * P))
    top10 = np.sort(spread, axis=-1)[..., -top:].sum(-1)
    return {"image_share": total, "entropy": entropy, "top10_share": top10}


def attention_focus(
    checkpoint: str | Path, dataset: str | Path, episodes: list[str], every: int = 8, num_points: int = 32
) -> dict:
    """The last layer's attention of a track transformer checkpoint on every `every`-th frame of `episodes`
    (annotated query points as in `attention_figure`, chosen at each episode's first frame; the policy grid
    without a sidecar), as `focus_measures` averaged over the frames: {"frames", "views": {view: {measure:
    mean}}, "mean": {measure: mean over the views}}."""
    from anytraj.data.format import Dataset
    from anytraj.data.tracks_sidecar import TrackSidecar, sidecar_path
    from anytraj.models.training_track_transformer import load_track_transformer
    from anytraj.text.encoder import TextEncoderConfig, embed_instructions

    if not episodes or every < 1:
        raise ValueError(f"attention_focus: give at least one episode and every >= 1, got {episodes!r}, {every}")
    model, meta = load_track_transformer(checkpoint)
    views = meta["dataset"]["views"]
    has_tracks = sidecar_path(dataset).is_file()
    measures: list[dict[str, np.ndarray]] = []  # per frame: measure -> (V,)
    texts: dict[str, np.ndarray] = {}
    with Dataset(dataset) as ds, TrackSidecar(sidecar_path(dataset), ds) if has_tracks else nullcontext() as sidecar:
        for episode in episodes:
            demo = ds.resolve_name(episode)
            ep = ds.episode(demo, keys=[f"{v}_rgb" for v in views])
            videos = np.stack([ep.obs[f"{v}_rgb"] for v in views], axis=1)  # (T, V, S, S, 3)
            instruction = str(ds.attrs(demo)["instruction"])
            if instruction not in texts:  # one encoder load per instruction, not per episode
                texts.update(embed_instructions([instruction], TextEncoderConfig(**meta["text_encoder"])))
            text = texts[instruction]
            annotated = None if sidecar is None else [sidecar.tracks(demo, v) for v in views]
            queries = query_points_along(annotated, len(videos), len(views), 0, num_points)  # (T, V, K, 2)
            for t in range(0, len(videos), every):
                maps = attention_maps(model, videos[t], text, queries[t])[-1]  # (V, g, g)
                measures.append(focus_measures(maps))
    names = list(measures[0])
    per_view = {name: np.mean([m[name] for m in measures], axis=0) for name in names}  # measure -> (V,)
    return {
        "checkpoint": str(checkpoint),
        "episodes": list(episodes),
        "frames": len(measures),
        "every": every,
        "views": {v: {name: float(per_view[name][i]) for name in names} for i, v in enumerate(views)},
        "mean": {name: float(per_view[name].mean()) for name in names},
    }

"""Track transformer: image + instruction + query points -> the points' next H positions.

Paper section 3.1 ("Multimodal Track Modeling") and DESIGN.md section 6. One bidirectional
transformer reads, at the paper preset (B = batch, K = 32 points, H = 16 steps, D = 384):

    image tokens   (B, 64, D)   16 px patches of the 128 px image, 2-D sin-cos positions; during
                                training 50% of them are replaced by a learned mask token
    text token     (B, 1, D)    the instruction embedding, projected
    track tokens   (B, 128, D)  each point's track with every future step masked to its query
                                position, cut into H/4 patches of 4 steps (Conv1d), plus a shared
                                temporal embedding: no per-point identity, so the model is
                                permutation-equivariant over the points and takes any K

and decodes the track tokens into future positions (offsets from the query point, MSE weighted by
visibility) and the image tokens into their patches' pixels (MAE-style auxiliary loss on the
masked patches). Coordinates are normalized (x / W, y / H) in [0, 1].
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F  # noqa: N812 (the PyTorch idiom)
from torch import nn

from anytraj.models.configuration_track_transformer import TrackTransformerConfig
from anytraj.training.bf16_inference import attention

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def sincos_pos_embed_2d(dim: int, grid: int) -> torch.Tensor:
    """Fixed MAE-style 2-D sin-cos position embedding -> (grid * grid, dim), row-major (y, then x)."""
    assert dim % 4 == 0
    omega = 1.0 / 10000 ** (torch.arange(dim // 4, dtype=torch.float64) / (dim // 4))  # (D/4,)
    ys, xs = torch.meshgrid(
        torch.arange(grid, dtype=torch.float64), torch.arange(grid, dtype=torch.float64), indexing="ij"
    )
    out_y = ys.reshape(-1, 1) * omega  # (G*G, D/4)
    out_x = xs.reshape(-1, 1) * omega  # (G*G, D/4)
    emb = torch.cat([out_y.sin(), out_y.cos(), out_x.sin(), out_x.cos()], dim=1)  # (G*G, D)
    return emb.float()


def patchify(images: torch.Tensor, patch_size: int) -> torch.Tensor:
    """(B, C, S, S) -> (B, P, p*p*C), patches row-major like the Conv2d patch embedding, pixels (py, px, c)."""
    B, C, S, _ = images.shape
    g = S // patch_size
    x = images.reshape(B, C, g, patch_size, g, patch_size)  # (B, C, gy, py, gx, px)
    x = x.permute(0, 2, 4, 3, 5, 1)  # (B, gy, gx, py, px, C)
    return x.reshape(B, g * g, patch_size * patch_size * C)


def unpatchify(patches: torch.Tensor, patch_size: int, channels: int = 3) -> torch.Tensor:
    """Inverse of `patchify`: (B, P, p*p*C) -> (B, C, S, S)."""
    B, P, _ = patches.shape
    g = math.isqrt(P)
    x = patches.reshape(B, g, g, patch_size, patch_size, channels)  # (B, gy, gx, py, px, C)
    x = x.permute(0, 5, 1, 3, 2, 4)  # (B, C, gy, py, gx, px)
    return x.reshape(B, channels, g * patch_size, g * patch_size)


class SelfAttention(nn.Module):
    """Bidirectional multi-head self-attention (no mask)."""

    def __init__(self, dim: int, heads: int, dropout: float, attn_dropout: float = 0.0) -> None:
        super().__init__()
        self.heads = heads
        self.attn_dropout = attn_dropout
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)
        self.resid_dropout = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor, queries_from: int = 0) -> torch.Tensor:
        """x (B, N, D) -> (B, Nq, D) for the queries x[:, queries_from:] (Nq = N - queries_from)."""
        B, N, D = x.shape
        if queries_from == 0 or not isinstance(self.qkv, nn.Linear):  # e.g. int8-quantized: no weight to slice
            q, k, v = self.qkv(x).split(D, dim=2)  # 3 x (B, N, D)
            q = q[:, queries_from:]  # (B, Nq, D)
        else:  # the same projection, its query third only for the tokens asked for
            w, b = self.qkv.weight, self.qkv.bias
            q = F.linear(x[:, queries_from:], w[:D], b[:D])  # (B, Nq, D)
            k, v = F.linear(x, w[D:], b[D:]).split(D, dim=2)  # 2 x (B, N, D)
        Nq = q.shape[1]
        q = q.reshape(B, Nq, self.heads, D // self.heads).transpose(1, 2)  # (B, h, Nq, D/h)
        k = k.reshape(B, N, self.heads, D // self.heads).transpose(1, 2)  # (B, h, N, D/h)
        v = v.reshape(B, N, self.heads, D // self.heads).transpose(1, 2)  # (B, h, N, D/h)
        y = attention(q, k, v, dropout_p=self.attn_dropout if self.training else 0.0)  # (B, h, Nq, D/h)
        y = y.transpose(1, 2).reshape(B, Nq, D)  # (B, Nq, D)
        return self.resid_dropout(self.proj(y))


class MLP(nn.Module):
    def __init__(self, dim: int, mlp_ratio: int, dropout: float) -> None:
        super().__init__()
        self.fc = nn.Linear(dim, mlp_ratio * dim)
        self.proj = nn.Linear(mlp_ratio * dim, dim)
        self.dropout = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.dropout(self.proj(F.gelu(self.fc(x))))


class Block(nn.Module):
    """Pre-norm transformer block: x + attn(LN(x)), then x + mlp(LN(x))."""

    def __init__(self, dim: int, heads: int, mlp_ratio: int, dropout: float, attn_dropout: float = 0.0) -> None:
        super().__init__()
        self.ln_1 = nn.LayerNorm(dim)
        self.attn = SelfAttention(dim, heads, dropout, attn_dropout)
        self.ln_2 = nn.LayerNorm(dim)
        self.mlp = MLP(dim, mlp_ratio, dropout)

    def forward(self, x: torch.Tensor, queries_from: int = 0) -> torch.Tensor:
        """x (B, N, D) -> (B, N - queries_from, D): only tokens queries_from: are computed (they still attend
        to all N), for a last block whose other outputs nobody reads."""
        x = x[:, queries_from:] + self.attn(self.ln_1(x), queries_from)
        x = x + self.mlp(self.ln_2(x))
        return x


class TrackTransformer(nn.Module):
    """Predicts the next H positions of any set of query points from one image and an instruction."""

    def __init__(self, config: TrackTransformerConfig) -> None:
        super().__init__()
        self.config = c = config
        P, Hp, D = c.num_patches, c.num_track_patches, c.dim

        # image normalization (fixed, inside the model): ImageNet stats for RGB, else 0.5 / 0.5
        mean = IMAGENET_MEAN if c.in_channels == 3 else (0.5,) * c.in_channels
        std = IMAGENET_STD if c.in_channels == 3 else (0.5,) * c.in_channels
        self.register_buffer("pixel_mean", torch.tensor(mean).view(1, -1, 1, 1), persistent=False)  # (1, C, 1, 1)
        self.register_buffer("pixel_std", torch.tensor(std).view(1, -1, 1, 1), persistent=False)  # (1, C, 1, 1)

        # image tokens
        self.patch_embed = nn.Conv2d(c.in_channels, D, kernel_size=c.patch_size, stride=c.patch_size)
        self.register_buffer("image_pos", sincos_pos_embed_2d(D, c.image_size // c.patch_size)[None], persistent=False)
        self.mask_token = nn.Parameter(torch.zeros(1, 1, D))  # (1, 1, D)

        # instruction token
        self.text_proj = nn.Linear(c.text_dim, D)
        self.text_type = nn.Parameter(torch.zeros(1, 1, D))  # (1, 1, D)

        # track tokens: one per track patch of `track_patch_size` steps, shared over points
        self.track_embed = nn.Conv1d(2, D, kernel_size=c.track_patch_size, stride=c.track_patch_size)
        self.track_pos = nn.Parameter(torch.zeros(1, 1, Hp, D))  # (1, 1, H/tp, D) temporal, same for every point
        self.track_type = nn.Parameter(torch.zeros(1, 1, D))  # (1, 1, D)

        # transformer
        self.blocks = nn.ModuleList([Block(D, c.heads, c.mlp_ratio, c.dropout, c.attn_dropout) for _ in range(c.depth)])
        self.ln_f = nn.LayerNorm(D)

        # heads
        self.track_head = nn.Linear(D, c.track_patch_size * 2)  # per track token -> tp offsets (x, y)
        self.image_head = nn.Linear(D, c.patch_size * c.patch_size * c.in_channels)  # per image token -> its pixels

        self.apply(self._init_weights)
        for p in (self.mask_token, self.text_type, self.track_pos, self.track_type):
            nn.init.normal_(p, std=0.02)
        # zero offsets at init: the model starts from "every point stays where it is"
        nn.init.zeros_(self.track_head.weight)
        nn.init.zeros_(self.track_head.bias)
        assert self.image_pos.shape[1] == P

    @staticmethod
    def _init_weights(m: nn.Module) -> None:
        if isinstance(m, nn.Linear):
            nn.init.xavier_uniform_(m.weight)
            nn.init.zeros_(m.bias)
        elif isinstance(m, nn.Conv2d | nn.Conv1d):
            nn.init.xavier_uniform_(m.weight.view(m.weight.shape[0], -1))
            nn.init.zeros_(m.bias)
        elif isinstance(m, nn.LayerNorm):
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)

    def num_parameters(self, trainable_only: bool = False) -> int:
        return sum(p.numel() for p in self.parameters() if p.requires_grad or not trainable_only)

    def image_mask(
        self,
        batch_size: int,
        mask_images: bool | None = None,
        generator: torch.Generator | None = None,
        device: torch.device | str | None = None,
    ) -> torch.Tensor:
        """(B, P) bool, True = patch replaced by the mask token.

        Exactly round(mask_ratio * P) patches per sample when masking is on; none when it is off.
        `mask_images=None` means "mask while training" (`self.training`); True/False force it (e.g.
        True in eval mode with a seeded generator gives a reproducible masked validation loss).
        """
        c = self.config
        device = device if device is not None else self.image_pos.device
        on = self.training if mask_images is None else mask_images
        n_mask = round(c.mask_ratio * c.num_patches) if on else 0
        mask = torch.zeros(batch_size, c.num_patches, dtype=torch.bool, device=device)  # (B, P)
        if n_mask == 0:
            return mask
        noise_device = generator.device if generator is not None else device
        noise = torch.rand(batch_size, c.num_patches, generator=generator, device=noise_device).to(device)  # (B, P)
        ids = noise.argsort(dim=1)[:, :n_mask]  # (B, n_mask) a random subset per sample
        return mask.scatter_(1, ids, True)

    def normalize_image(self, image: torch.Tensor) -> torch.Tensor:
        """(B, C, S, S) float in [0, 1] -> (B, C, S, S) normalized with the fixed mean/std."""
        return (image - self.pixel_mean) / self.pixel_std

    def _predict(
        self,
        image: torch.Tensor,
        text_emb: torch.Tensor,
        query: torch.Tensor,
        mask: torch.Tensor,
        with_patches: bool = True,
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Normalized image (B, C, S, S), text (B, text_dim), query points (B, K, 2), mask (B, P)
        -> predicted tracks (B, K, H, 2), reconstructed normalized patches (B, P, p*p*C) or, without
        `with_patches` (inference), None: the last block then computes only the track tokens."""
        c = self.config
        B, K, _ = query.shape
        H, tp, Hp = c.horizon, c.track_patch_size, c.num_track_patches

        # image tokens, masked patches replaced before the positions are added (BERT-style)
        x_img = self.patch_embed(image).flatten(2).transpose(1, 2)  # (B, P, D)
        x_img = torch.where(mask.unsqueeze(-1), self.mask_token.to(x_img.dtype), x_img)  # (B, P, D)
        x_img = x_img + self.image_pos  # (B, P, D)

        # instruction token
        x_txt = self.text_proj(text_emb).unsqueeze(1) + self.text_type  # (B, 1, D)

        # track tokens: every step of the input track is the query position (the future is hidden)
        tracks_in = query.unsqueeze(2).expand(B, K, H, 2)  # (B, K, H, 2)
        x_trk = self.track_embed(tracks_in.reshape(B * K, H, 2).transpose(1, 2))  # (B*K, D, H/tp)
        x_trk = x_trk.transpose(1, 2).reshape(B, K, Hp, -1)  # (B, K, H/tp, D)
        x_trk = (x_trk + self.track_pos).reshape(B, K * Hp, -1) + self.track_type  # (B, K*H/tp, D)

        x = torch.cat([x_img, x_txt, x_trk], dim=1)  # (B, P + 1 + K*H/tp, D)
        P = c.num_patches
        for block in self.blocks[:-1]:
            x = block(x)
        x = self.blocks[-1](x, queries_from=0 if with_patches else P + 1)  # (B, N, D) or (B, K*H/tp, D)
        x = self.ln_f(x)

        offsets = self.track_head(x[:, -K * Hp :]).float()  # (B, K*H/tp, tp*2)
        tracks = query.unsqueeze(2).float() + offsets.reshape(B, K, Hp * tp, 2)  # (B, K, H, 2)
        patches = self.image_head(x[:, :P]).float() if with_patches else None  # (B, P, p*p*C)
        return tracks, patches

    def _check_batch(self, image: torch.Tensor, text_emb: torch.Tensor, tracks: torch.Tensor | None = None) -> None:
        c = self.config
        want = (c.in_channels, c.image_size, c.image_size)
        if image.ndim != 4 or tuple(image.shape[1:]) != want:
            raise ValueError(
                f"image must be (B, {', '.join(map(str, want))}) float in [0, 1], got {tuple(image.shape)}"
            )
        if text_emb.shape != (image.shape[0], c.text_dim):
            raise ValueError(f"text_emb must be (B, {c.text_dim}), got {tuple(text_emb.shape)}")
        if tracks is not None and (tracks.ndim != 4 or tracks.shape[2:] != (c.horizon, 2)):
            raise ValueError(f"tracks must be (B, K, {c.horizon}, 2), got {tuple(tracks.shape)}")

    def predict_tracks(
        self, batch: dict[str, torch.Tensor], mask_images: bool | None = None, generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """The tracks (B, K, H, 2) that `forward` predicts for this batch (only tracks[:, :, 0] is read)."""
        self._check_batch(batch["image"], batch["text_emb"], batch["tracks"])
        mask = self.image_mask(batch["image"].shape[0], mask_images, generator, batch["image"].device)
        tracks, _ = self._predict(
            self.normalize_image(batch["image"]), batch["text_emb"], batch["tracks"][:, :, 0], mask, False
        )
        return tracks

    @torch.no_grad()
    def predict(self, image: torch.Tensor, text_emb: torch.Tensor, query_points: torch.Tensor) -> torch.Tensor:
        """Inference: image (B, C, S, S) in [0, 1], text_emb (B, text_dim), query_points (B, K, 2) normalized
        -> tracks (B, K, H, 2) normalized, the first step being the query point (up to the model's output).

        Eval-mode semantics whatever the module's mode (no dropout, no image masking); no gradients.
        """
        self._check_batch(image, text_emb)
        was_training = self.training
        self.eval()
        try:
            mask = self.image_mask(image.shape[0], mask_images=False, device=image.device)
            tracks, _ = self._predict(self.normalize_image(image), text_emb, query_points, mask, with_patches=False)
        finally:
            self.train(was_training)
        return tracks

    def forward(
        self, batch: dict[str, torch.Tensor], mask_images: bool | None = None, generator: torch.Generator | None = None
    ) -> tuple[torch.Tensor, dict[str, float]]:
        """batch: "image" (B, C, S, S) float [0, 1], "text_emb" (B, text_dim), "tracks" (B, K, H, 2)
        normalized (tracks[:, :, 0] are the query points), "vis" (B, K, H) bool (optional: all visible).

        Returns (loss, metrics). loss = track_loss_weight * track + image_loss_weight * image, where
        track is the MSE (or L1, `track_loss`) over all H steps weighted 1 at visible steps and invisible_weight elsewhere
        (normalized by the number of steps, so an invisible step really counts less), and image is the
        MSE of the reconstructed normalized pixels on the masked patches (all patches when none are masked).
        """
        c = self.config
        image, text_emb, target = batch["image"], batch["text_emb"], batch["tracks"]
        self._check_batch(image, text_emb, target)
        B = image.shape[0]
        vis = batch.get("vis")
        vis = torch.ones(target.shape[:3], dtype=torch.bool, device=target.device) if vis is None else vis.bool()

        mask = self.image_mask(B, mask_images, generator, image.device)  # (B, P)
        image_n = self.normalize_image(image)  # (B, C, S, S)
        pred, patches = self._predict(image_n, text_emb, target[:, :, 0], mask)  # (B, K, H, 2), (B, P, p*p*C)

        # track loss: visibility-weighted MSE (or L1) over every step
        target = target.float()
        diff = pred - target  # (B, K, H, 2)
        err = (diff.abs() if c.track_loss == "l1" else diff.pow(2)).mean(-1)  # (B, K, H)
        weight = torch.where(vis, 1.0, c.invisible_weight)  # (B, K, H)
        track_loss = (weight * err).mean()

        # image loss: MSE on the masked patches (on all of them when nothing is masked)
        patch_err = (patches - patchify(image_n.float(), c.patch_size)).pow(2).mean(-1)  # (B, P)
        image_loss = (patch_err * mask).sum() / mask.sum() if mask.any() else patch_err.mean()

        loss = c.track_loss_weight * track_loss + c.image_loss_weight * image_loss

        with torch.no_grad():
            l2_px = (pred - target).norm(dim=-1) * c.image_size  # (B, K, H) pixels at image_size
            n_vis = vis.sum()
            track_l2_px = (l2_px * vis).sum() / n_vis.clamp(min=1)
        metrics = {
            "loss": loss.item(),
            "track_loss": track_loss.item(),
            "image_loss": image_loss.item(),
            "track_l2_px": track_l2_px.item(),
            "masked_patches": mask.sum(1).float().mean().item(),  # per sample
        }
        return loss, metrics

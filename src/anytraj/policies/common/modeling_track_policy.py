"""Track-guided policy: a history of multi-view frames + proprio + predicted tracks -> actions.

Paper section 3.2 and appendix "Policy Architecture" (the ViT-T policy of LIBERO / ViLT); DESIGN.md
section 7. B = batch, T = timesteps in the window, V = views, P = image patches per view, K = points
per view, L = track length used, Ds / Dt = spatial / temporal width.

    spatial encoder (per timestep, shared over time; B*T sequences)
      CLS token      (1, Ds)         learned
      image tokens   (V*P, Ds)       per-view conv patch encoder + learned 2-D patch position + view + image type
      track tokens   (V*K, Ds)       early_fusion: MLP of each point's flattened (L*2) track + view + track type;
                                     no per-point identity, so the encoder is permutation-invariant over points
      text token     (1, Ds)         bc_mode only: Linear(text_emb) + text type
      -> bidirectional transformer -> the CLS output, projected to Dt, represents the timestep
    temporal decoder (B sequences of T * 3 tokens, interleaved per step [action CLS, spatial CLS, proprio])
      + learned per-timestep position; causally masked at timestep granularity (a token of step t sees
      every token of steps <= t)
    action head (per timestep)
      MLP([action CLS output, the step's flattened tracks (V*K*L*2, late_fusion)]) -> action (A)

Loss: MSE on the actions at every unmasked step of the window. The BC baseline (bc_mode) is the same
network with every track input replaced by zeros (the batch's tracks are never read) and the instruction
embedding as one more spatial token. Track coordinates are normalized (x / W, y / H) in [0, 1].
"""

from __future__ import annotations

import itertools

import torch
import torch.nn.functional as F  # noqa: N812 (the PyTorch idiom)
from torch import nn

from anytraj.policies.common.configuration_track_policy import TrackPolicyConfig
from anytraj.training.bf16_inference import attention

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


# -- transformer blocks --------------------------------------------------------------------------------
# Written out here rather than imported: modeling_track_transformer.py has ~30 similar lines, but this
# one takes an attention mask and an attention width (heads * head_dim) other than the stream width, as
# the official LIBERO/ATM transformer does; keeping each model file self-contained is worth the duplication.


class SelfAttention(nn.Module):
    """Multi-head self-attention with inner width heads * head_dim and an optional boolean mask (True = attend)."""

    def __init__(self, dim: int, heads: int, head_dim: int, dropout: float) -> None:
        super().__init__()
        self.heads, self.head_dim, self.dropout = heads, head_dim, dropout
        self.qkv = nn.Linear(dim, 3 * heads * head_dim)
        self.proj = nn.Linear(heads * head_dim, dim)
        self.resid_dropout = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        B, N, _ = x.shape
        h, hd = self.heads, self.head_dim
        q, k, v = self.qkv(x).view(B, N, 3, h, hd).permute(2, 0, 3, 1, 4)  # 3 x (B, h, N, hd)
        # No dropout on the attention weights: any p > 0 sends SDPA down its slow unfused path on
        # CPU (a third of a training step in the track transformer); outputs keep their dropout.
        p = 0.0
        y = attention(q, k, v, mask, dropout_p=p)  # (B, h, N, hd)
        y = y.transpose(1, 2).reshape(B, N, h * hd)  # (B, N, h*hd)
        return self.resid_dropout(self.proj(y))  # (B, N, D)


class MLP(nn.Module):
    def __init__(self, dim: int, hidden: int, dropout: float) -> None:
        super().__init__()
        self.fc = nn.Linear(dim, hidden)
        self.proj = nn.Linear(hidden, dim)
        self.dropout = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.dropout(self.proj(F.gelu(self.fc(x))))


class Block(nn.Module):
    """Pre-norm transformer block: x + attn(LN(x), mask), then x + mlp(LN(x))."""

    def __init__(self, dim: int, heads: int, head_dim: int, mlp_hidden: int, dropout: float) -> None:
        super().__init__()
        self.ln_1 = nn.LayerNorm(dim)
        self.attn = SelfAttention(dim, heads, head_dim, dropout)
        self.ln_2 = nn.LayerNorm(dim)
        self.mlp = MLP(dim, mlp_hidden, dropout)

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        x = x + self.attn(self.ln_1(x), mask)
        x = x + self.mlp(self.ln_2(x))
        return x


class PatchEncoder(nn.Module):
    """(N, 3, S, S) normalized image -> (N, P, D) patch tokens, row-major (y, then x).

    With stem_channels > 0 (the official PatchEncoder): Conv2d 7 x 7 stride 2 -> GroupNorm -> ReLU, then
    patch_size / 2 patches of the half-resolution map (each token still covers patch_size input pixels).
    GroupNorm replaces the official BatchNorm so that a sample's output never depends on the rest of the batch.
    With stem_channels == 0: one Conv2d(3, D, patch_size, stride=patch_size) (ViT patchify).
    """

    def __init__(self, patch_size: int, stem_channels: int, dim: int) -> None:
        super().__init__()
        if stem_channels:
            self.stem = nn.Sequential(
                nn.Conv2d(3, stem_channels, kernel_size=7, stride=2, padding=3, bias=False),
                nn.GroupNorm(8, stem_channels),
                nn.ReLU(),
            )
            self.proj = nn.Conv2d(stem_channels, dim, kernel_size=patch_size // 2, stride=patch_size // 2)
        else:
            self.stem = nn.Identity()
            self.proj = nn.Conv2d(3, dim, kernel_size=patch_size, stride=patch_size)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.proj(self.stem(x))  # (N, D, S/p, S/p)
        return x.flatten(2).transpose(1, 2)  # (N, P, D)


# -- batches and track inputs (functions of the config: Diffusion Policy's encoders share them) ----------


def check_policy_batch(c: TrackPolicyConfig, batch: dict[str, torch.Tensor], with_actions: bool) -> None:
    """A clear error for a batch that does not fit a track policy of config `c` (images, proprio, tracks or
    text_emb, actions)."""
    V, S, K = c.num_views, c.image_size, c.num_points
    images = batch.get("images")
    if images is None:
        raise ValueError("batch has no 'images' (B, T, V, 3, H, W)")
    if images.ndim != 6:
        raise ValueError(f"images must be (B, T, {V}, 3, {S}, {S}) float in [0, 1], got {tuple(images.shape)}")
    B, T = images.shape[:2]
    if images.shape[2] != V:
        raise ValueError(f"images has {images.shape[2]} views, the policy was built for {V}")
    if tuple(images.shape[3:]) != (3, S, S):
        raise ValueError(f"images must be (B, T, {V}, 3, {S}, {S}), got {tuple(images.shape)}")
    if not images.is_floating_point():
        raise ValueError(f"images must be float in [0, 1], got {images.dtype}")
    if not 1 <= T <= c.frame_history:
        raise ValueError(f"images has {T} timesteps, the policy was built for 1 to {c.frame_history}")

    def need(key: str, shape: tuple[int, ...], what: str) -> None:
        x = batch.get(key)
        if x is None:
            raise ValueError(f"batch has no {key!r} {what}")
        if tuple(x.shape) != shape:
            raise ValueError(f"{key} must be {what} = {shape} for this batch and policy, got {tuple(x.shape)}")

    if c.use_proprio:
        need("proprio", (B, T, c.proprio_dim), "(B, T, proprio_dim)")
    if c.bc_mode:
        need("text_emb", (B, c.text_dim), "(B, text_dim)")
    elif c.early_fusion or c.late_fusion:
        tracks = batch.get("tracks")
        if tracks is None:
            raise ValueError(f"batch has no 'tracks' (B, T, {V}, {K}, H_track >= {c.track_length}, 2)")
        if tracks.ndim == 6 and tracks.shape[2] != V:
            raise ValueError(f"tracks has {tracks.shape[2]} views, the policy was built for {V}")
        if tracks.ndim != 6 or tuple(tracks.shape[:4]) != (B, T, V, K) or tracks.shape[5] != 2:
            raise ValueError(
                f"tracks must be (B, T, V, K, H_track, 2) = ({B}, {T}, {V}, {K}, H_track, 2), got {tuple(tracks.shape)}"
            )
        if tracks.shape[4] < c.track_length:
            raise ValueError(
                f"tracks has {tracks.shape[4]} steps per track, the policy uses the first {c.track_length}"
            )
    if with_actions:
        need("actions", (B, T, c.action_dim), "(B, T, action_dim)")
        if batch.get("action_mask") is not None:
            need("action_mask", (B, T), "(B, T) bool")


def encode_policy_tracks(c: TrackPolicyConfig, tracks: torch.Tensor) -> torch.Tensor:
    """(..., L, 2) normalized positions -> a track policy's track input (see `track_encoding`)."""
    if c.track_encoding == "absolute":
        return tracks
    start = tracks[..., :1, :]  # (..., 1, 2)
    motion = (tracks[..., 1:, :] - start) * c.track_motion_scale  # (..., L-1, 2)
    return torch.cat([start - 0.5, motion], dim=-2)  # (..., L, 2)


def policy_tracks(c: TrackPolicyConfig, batch: dict[str, torch.Tensor]) -> torch.Tensor:
    """The first L steps of the batch's tracks, encoded (B, T, V, K, L, 2); all zeros in BC mode (the batch's
    are not read)."""
    images = batch["images"]
    B, T, V = images.shape[:3]
    if c.bc_mode or not (c.early_fusion or c.late_fusion):
        return images.new_zeros(B, T, V, c.num_points, c.track_length, 2)
    return encode_policy_tracks(c, batch["tracks"][:, :, :, :, : c.track_length].to(images.dtype))


# -- the policy ----------------------------------------------------------------------------------------


class TrackPolicy(nn.Module):
    """ATM's track-guided policy (and, with bc_mode, the BC baseline): see the module docstring."""

    def __init__(self, config: TrackPolicyConfig) -> None:
        super().__init__()
        self.config = c = config
        V, P, Ds, Dt = c.num_views, c.num_patches, c.spatial_dim, c.temporal_dim

        # image normalization (fixed, inside the model)
        self.register_buffer("pixel_mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("pixel_std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

        # spatial tokens
        self.image_encoders = nn.ModuleList([PatchEncoder(c.patch_size, c.stem_channels, Ds) for _ in range(V)])
        self.image_pos = nn.Parameter(torch.zeros(1, 1, P, Ds))  # (1, 1, P, Ds) learned 2-D patch position
        self.view_embed = nn.Parameter(torch.zeros(1, V, 1, Ds))  # (1, V, 1, Ds) shared by image and track tokens
        self.image_type = nn.Parameter(torch.zeros(1, 1, 1, Ds))  # (1, 1, 1, Ds) image modality embedding
        self.spatial_cls = nn.Parameter(torch.zeros(1, 1, Ds))  # (1, 1, Ds)
        # (modules of a variant that does not use them are not built: every parameter gets a gradient)
        if c.early_fusion:
            L2 = c.track_length * 2
            self.track_mlp = nn.Sequential(nn.Linear(L2, Ds), nn.GELU(), nn.Linear(Ds, Ds))  # (.., L*2) -> (.., Ds)
            self.track_type = nn.Parameter(torch.zeros(1, 1, 1, Ds))  # (1, 1, 1, Ds) track modality embedding
        if c.bc_mode:
            self.text_proj = nn.Linear(c.text_dim, Ds)  # (B, D_text) -> (B, Ds)
            self.text_type = nn.Parameter(torch.zeros(1, 1, Ds))  # (1, 1, Ds) text modality embedding

        # spatial encoder
        s_head_dim = c.spatial_head_dim or Ds // c.spatial_heads
        s_hidden = round(c.spatial_mlp_ratio * Ds)
        self.spatial_blocks = nn.ModuleList(
            [Block(Ds, c.spatial_heads, s_head_dim, s_hidden, c.dropout) for _ in range(c.spatial_depth)]
        )
        self.spatial_ln = nn.LayerNorm(Ds)
        self.spatial_to_temporal = nn.Linear(Ds, Dt) if Ds != Dt else nn.Identity()

        # temporal tokens
        self.action_cls = nn.Parameter(torch.zeros(1, 1, 1, Dt))  # (1, 1, 1, Dt)
        if c.use_proprio:
            self.proprio_proj = nn.Linear(c.proprio_dim, Dt)  # (B, T, P) -> (B, T, Dt)
        self.temporal_pos = nn.Parameter(torch.zeros(1, c.frame_history, 1, Dt))  # (1, T_max, 1, Dt)

        # temporal decoder
        t_head_dim = c.temporal_head_dim or Dt // c.temporal_heads
        t_hidden = round(c.temporal_mlp_ratio * Dt)
        self.temporal_blocks = nn.ModuleList(
            [Block(Dt, c.temporal_heads, t_head_dim, t_hidden, c.dropout) for _ in range(c.temporal_depth)]
        )
        self.temporal_ln = nn.LayerNorm(Dt)

        # action head: head_layers x (Linear + ReLU), then Linear -> A (the official DeterministicHead)
        sizes = [Dt + c.late_fusion_dim] + [c.head_hidden] * c.head_layers
        layers: list[nn.Module] = []
        for d_in, d_out in itertools.pairwise(sizes):
            layers += [nn.Linear(d_in, d_out), nn.ReLU()]
        self.action_head = nn.Sequential(*layers, nn.Linear(sizes[-1], c.action_dim))

        self.apply(self._init_weights)
        for p in (self.image_pos, self.view_embed, self.image_type, self.spatial_cls):
            nn.init.normal_(p, std=0.02)
        for p in (self.action_cls, self.temporal_pos):
            nn.init.normal_(p, std=0.02)
        if c.early_fusion:
            nn.init.normal_(self.track_type, std=0.02)
        if c.bc_mode:
            nn.init.normal_(self.text_type, std=0.02)

    @staticmethod
    def _init_weights(m: nn.Module) -> None:
        if isinstance(m, nn.Linear):
            nn.init.normal_(m.weight, std=0.02)
            nn.init.zeros_(m.bias)
        elif isinstance(m, nn.LayerNorm):
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)
        # Conv2d / GroupNorm keep PyTorch's defaults (Kaiming-uniform convs, unit/zero norms)

    def num_parameters(self, trainable_only: bool = False) -> int:
        return sum(p.numel() for p in self.parameters() if p.requires_grad or not trainable_only)

    def temporal_mask(self, T: int, device: torch.device | str | None = None) -> torch.Tensor:
        """(T*n, T*n) bool, True = may attend: a token of step t sees every token of steps <= t (n tokens per step)."""
        n = self.config.tokens_per_step
        step = torch.arange(T, device=device).repeat_interleave(n)  # (T*n,) the step of each token
        return step.view(1, -1) <= step.view(-1, 1)  # [i, j] = step[j] <= step[i]

    # -- batch checks ---------------------------------------------------------------------------------

    def _check_batch(self, batch: dict[str, torch.Tensor], with_actions: bool) -> None:
        check_policy_batch(self.config, batch, with_actions)

    # -- the network ----------------------------------------------------------------------------------

    def encode_tracks(self, tracks: torch.Tensor) -> torch.Tensor:
        """(..., L, 2) normalized positions -> the network's track input (see `track_encoding`)."""
        return encode_policy_tracks(self.config, tracks)

    def _actions(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """A checked batch -> predicted actions (B, T, A) float32."""
        images = batch["images"]
        B, T = images.shape[:2]
        tracks = self._policy_tracks(batch)  # (B, T, V, K, L, 2)
        # the instruction token is projected once per window, then repeated for its frames (row b*T + t)
        text = self.text_token(batch["text_emb"]).repeat_interleave(T, dim=0) if self.config.bc_mode else None
        frames = self.encode_frames(images.flatten(0, 1), tracks.flatten(0, 1), text)  # (B*T, Dt)
        proprio = batch["proprio"].to(images.dtype) if self.config.use_proprio else None
        return self.decode_actions(frames.view(B, T, -1), proprio, tracks)

    def _policy_tracks(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        return policy_tracks(self.config, batch)

    def text_token(self, text_emb: torch.Tensor) -> torch.Tensor:
        """(B, D_text) instruction embeddings -> (B, 1, Ds) the spatial encoder's text token (bc_mode)."""
        return self.text_proj(text_emb).unsqueeze(1) + self.text_type

    def encode_frames(
        self, images: torch.Tensor, tracks: torch.Tensor, text_token: torch.Tensor | None
    ) -> torch.Tensor:
        """The spatial encoder, one frame at a time: images (N, V, 3, S, S) in [0, 1], encoded tracks (N, V, K, L, 2),
        text_token (N, 1, Ds) from `text_token` (bc_mode) -> (N, Dt) each frame's CLS output. Frames are independent: closed loop
        encodes only the newest one and keeps the rest (`ATMPolicy.select_action`)."""
        c = self.config
        N, V = images.shape[:2]
        K, L, P = c.num_points, c.track_length, c.num_patches
        x = (images - self.pixel_mean.unsqueeze(1)) / self.pixel_std.unsqueeze(1)  # (N, V, 3, S, S) normalized
        x_img = torch.stack([enc(x[:, v]) for v, enc in enumerate(self.image_encoders)], dim=1)  # (N, V, P, Ds)
        x_img = x_img + self.image_pos + self.view_embed + self.image_type  # (N, V, P, Ds)
        tokens = [self.spatial_cls.expand(N, -1, -1), x_img.reshape(N, V * P, -1)]  # (N, 1 | V*P, Ds)
        if c.early_fusion:
            x_trk = self.track_mlp(tracks.reshape(N, V, K, L * 2))  # (N, V, K, Ds)
            x_trk = x_trk + self.view_embed + self.track_type  # (N, V, K, Ds)
            tokens.append(x_trk.reshape(N, V * K, -1))  # (N, V*K, Ds)
        if c.bc_mode:
            tokens.append(text_token)  # (N, 1, Ds)
        x = torch.cat(tokens, dim=1)  # (N, N_s, Ds)
        for block in self.spatial_blocks:
            x = block(x)
        return self.spatial_to_temporal(self.spatial_ln(x[:, 0]))  # (N, Dt) the CLS output

    def decode_actions(self, frames: torch.Tensor, proprio: torch.Tensor | None, tracks: torch.Tensor) -> torch.Tensor:
        """The temporal decoder and action head: frames (B, T, Dt) from `encode_frames`, proprio (B, T, P)
        (use_proprio), encoded tracks (B, T, V, K, L, 2) -> actions (B, T, A) float32.

        Per step the tokens [action CLS, spatial CLS, proprio], causal over steps. Its positional embeddings
        are the window's (the oldest frame at position 0), so they shift as the window slides: this part is
        recomputed every step (it is small: T * 3 tokens)."""
        c = self.config
        B, T = frames.shape[:2]
        steps = [self.action_cls.expand(B, T, -1, -1), frames.unsqueeze(2)]  # 2 x (B, T, 1, Dt)
        if c.use_proprio:
            steps.append(self.proprio_proj(proprio).unsqueeze(2))  # (B, T, 1, Dt)
        y = torch.cat(steps, dim=2) + self.temporal_pos[:, :T]  # (B, T, n, Dt)
        n = y.shape[2]
        y = y.reshape(B, T * n, -1)  # (B, T*n, Dt) interleaved: step 0's n tokens, then step 1's, ...
        mask = self.temporal_mask(T, y.device)  # (T*n, T*n)
        for block in self.temporal_blocks:
            y = block(y, mask)
        act_tokens = self.temporal_ln(y.view(B, T, n, -1)[:, :, 0])  # (B, T, Dt) the action CLS outputs

        # late fusion: each step's action token with that step's tracks
        if c.late_fusion:
            act_tokens = torch.cat([act_tokens, tracks.reshape(B, T, -1)], dim=-1)  # (B, T, Dt + V*K*L*2)
        return self.action_head(act_tokens).float()  # (B, T, A)

    @torch.no_grad()
    def predict_actions(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """Inference: a batch without "actions" -> actions (B, T, A), one per timestep of the window (the last
        one is the current action in closed loop). Eval-mode semantics whatever the module's mode; no gradients.

        Reads "images", and "proprio" (use_proprio), "tracks" (early/late fusion, not bc_mode), "text_emb" (bc_mode).
        """
        self._check_batch(batch, with_actions=False)
        was_training = self.training
        self.eval()
        try:
            actions = self._actions(batch)
        finally:
            self.train(was_training)
        return actions

    def forward(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
        """batch: "images" (B, T, V, 3, H, W) float in [0, 1], "proprio" (B, T, P), "tracks" (B, T, V, K, H_track, 2)
        normalized, "text_emb" (B, D_text) (bc_mode only), "actions" (B, T, A), "action_mask" (B, T) bool
        (optional; False = padding step, excluded from the loss).

        Returns (loss, metrics): loss = MSE of the actions over every unmasked step (mean over steps and action dims).
        """
        self._check_batch(batch, with_actions=True)
        pred = self._actions(batch)  # (B, T, A)
        target = batch["actions"].float()  # (B, T, A)
        sq_err = (pred - target).pow(2).mean(-1)  # (B, T)
        step_mask = batch.get("action_mask")
        if step_mask is None:
            loss = sq_err.mean()
        else:
            step_mask = step_mask.bool()  # (B, T)
            loss = (sq_err * step_mask).sum() / step_mask.sum().clamp(min=1)
        metrics = {"loss": loss.item(), "action_mse": loss.item()}
        return loss, metrics

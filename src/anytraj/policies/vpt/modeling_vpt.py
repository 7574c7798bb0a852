"""VPT's inverse dynamics model: a window of frames around t (both sides) -> the action taken at t.

B = batch, W = 2 * context + 1 window frames, V = views, S = image side, C = stem channels,
D = token width, P = proprio width, A = action width.

    per view (its own encoder, shared over time)
      images (B, W + 2, 3, S, S)  the window plus one frame on each side for the temporal kernel
      -> Conv3d(3, C, kernel 3 x 4 x 4, stride 1 x 4 x 4, no temporal padding)   (B, C, W, S/4, S/4)
         each output frame mixes its neighbours (the 3-D conv stem of VPT's IDM)
      -> per frame: GroupNorm, ReLU, 2 x [Conv 3 x 3 stride 2, GroupNorm, ReLU]   (B*W, 4C, S/16, S/16)
      -> flatten -> Linear                                                        (B, W, D)
    frame token = sum over views + Linear(proprio) + learned offset embedding     (B, W, D)
    -> bidirectional transformer (no causal mask: step t sees t - context .. t + context)
    -> MLP on the token of step t (the window's centre)                           (B, A)

Every output frame of the stem depends on three input frames only, and the frame tokens of a whole
episode can be computed at once (`frame_tokens` on the episode's padded frames): labeling an episode
encodes each frame once and runs the transformer on every window (`label_tokens`).
Loss: MSE on the normalized action of step t.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F  # noqa: N812 (the PyTorch idiom)
from torch import nn

from anytraj.policies.common.modeling_track_policy import IMAGENET_MEAN, IMAGENET_STD, Block
from anytraj.policies.vpt.configuration_vpt import InverseDynamicsConfig


class FrameEncoder(nn.Module):
    """One view: (B, T + 2, 3, S, S) normalized frames -> (B, T, D) tokens, frame i from inputs i .. i + 2."""

    def __init__(self, config: InverseDynamicsConfig) -> None:
        super().__init__()
        C, S = config.channels, config.image_size
        self.stem = nn.Conv3d(3, C, kernel_size=(3, 4, 4), stride=(1, 4, 4))
        layers: list[nn.Module] = [nn.GroupNorm(8, C), nn.ReLU()]
        for c_in, c_out in ((C, 2 * C), (2 * C, 4 * C)):
            layers += [nn.Conv2d(c_in, c_out, 3, stride=2, padding=1), nn.GroupNorm(8, c_out), nn.ReLU()]
        self.frame = nn.Sequential(*layers)
        self.proj = nn.Linear(4 * C * (S // 16) ** 2, config.dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, T2 = x.shape[:2]
        x = self.stem(x.transpose(1, 2))  # (B, C, T, S/4, S/4)
        T = T2 - 2
        x = x.transpose(1, 2).flatten(0, 1)  # (B*T, C, S/4, S/4): the norms see one frame at a time
        x = self.frame(x)  # (B*T, 4C, S/16, S/16)
        return self.proj(x.flatten(1)).view(B, T, -1)  # (B, T, D)


class InverseDynamicsModel(nn.Module):
    """See the module docstring."""

    def __init__(self, config: InverseDynamicsConfig) -> None:
        super().__init__()
        self.config = c = config
        self.register_buffer("pixel_mean", torch.tensor(IMAGENET_MEAN).view(1, 1, 3, 1, 1), persistent=False)
        self.register_buffer("pixel_std", torch.tensor(IMAGENET_STD).view(1, 1, 3, 1, 1), persistent=False)
        self.encoders = nn.ModuleList([FrameEncoder(c) for _ in range(c.num_views)])
        if c.proprio_dim:
            self.proprio_proj = nn.Linear(c.proprio_dim, c.dim)  # (B, W, P) -> (B, W, D)
        self.offset_embed = nn.Parameter(torch.zeros(1, c.window, c.dim))  # (1, W, D): t - context .. t + context
        hidden = round(c.mlp_ratio * c.dim)
        self.blocks = nn.ModuleList(
            [Block(c.dim, c.heads, c.dim // c.heads, hidden, c.dropout) for _ in range(c.depth)]
        )
        self.ln = nn.LayerNorm(c.dim)
        self.head = nn.Sequential(nn.Linear(c.dim, c.head_hidden), nn.ReLU(), nn.Linear(c.head_hidden, c.action_dim))
        nn.init.normal_(self.offset_embed, std=0.02)

    def frame_tokens(self, images: torch.Tensor, proprio: torch.Tensor | None) -> torch.Tensor:
        """images (B, T + 2, V, 3, S, S) in [0, 1], proprio (B, T, P) normalized -> (B, T, D) per-frame tokens
        (frame i of the output is input frame i + 1, with its two neighbours)."""
        x = (images - self.pixel_mean.unsqueeze(2)) / self.pixel_std.unsqueeze(2)  # (B, T+2, V, 3, S, S)
        tokens = sum(enc(x[:, :, v]) for v, enc in enumerate(self.encoders))  # (B, T, D)
        if self.config.proprio_dim:
            tokens = tokens + self.proprio_proj(proprio)
        return tokens

    def decode(self, tokens: torch.Tensor) -> torch.Tensor:
        """(B, W, D) the tokens of one window -> (B, A) the normalized action at its centre."""
        x = tokens + self.offset_embed
        for block in self.blocks:
            x = block(x)  # no mask: every step sees the whole window, after t included
        return self.head(self.ln(x[:, self.config.context])).float()  # (B, A)

    def _check(self, batch: dict[str, torch.Tensor], with_actions: bool) -> None:
        c = self.config
        images = batch.get("images")
        shape = (c.window + 2, c.num_views, 3, c.image_size, c.image_size)
        if images is None or images.ndim != 6 or tuple(images.shape[1:]) != shape:
            got = None if images is None else tuple(images.shape)
            raise ValueError(f"images must be (B, {', '.join(map(str, shape))}) float in [0, 1], got {got}")
        B = images.shape[0]
        if c.proprio_dim and tuple(batch.get("proprio", torch.empty(0)).shape) != (B, c.window, c.proprio_dim):
            raise ValueError(f"proprio must be (B, {c.window}, {c.proprio_dim}) for this batch")
        if with_actions and tuple(batch.get("actions", torch.empty(0)).shape) != (B, c.action_dim):
            raise ValueError(f"actions must be (B, {c.action_dim}): the normalized action at each window's centre")

    def forward(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
        """batch: "images" (B, W + 2, V, 3, S, S), "proprio" (B, W, P), "actions" (B, A) normalized.
        Returns (MSE of the action at t, metrics)."""
        self._check(batch, with_actions=True)
        pred = self.decode(self.frame_tokens(batch["images"], batch.get("proprio")))  # (B, A)
        loss = F.mse_loss(pred, batch["actions"].float())
        return loss, {"loss": loss.item(), "action_mse": loss.item()}

    @torch.no_grad()
    def predict(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """A batch without "actions" -> (B, A) normalized actions (eval-mode semantics, no gradients)."""
        self._check(batch, with_actions=False)
        was_training = self.training
        self.eval()
        try:
            return self.decode(self.frame_tokens(batch["images"], batch.get("proprio")))
        finally:
            self.train(was_training)

    @torch.no_grad()
    def label_tokens(self, tokens: torch.Tensor, batch_size: int = 256) -> torch.Tensor:
        """(T + 2 * context, D) the tokens of one episode padded by `context` repeated frames on each side
        -> (T, A) normalized actions at every step (eval mode)."""
        W = self.config.window
        windows = tokens.unfold(0, W, 1).transpose(1, 2)  # (T, W, D): window t = tokens t .. t + W - 1
        was_training = self.training
        self.eval()
        try:
            return torch.cat([self.decode(windows[i : i + batch_size]) for i in range(0, len(windows), batch_size)])
        finally:
            self.train(was_training)

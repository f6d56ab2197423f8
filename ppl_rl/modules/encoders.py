"""Observation encoders producing condition tokens of width ``D`` for :class:`PromptDiT`.

- :class:`StateEncoder`: one token per observation step from the low-dimensional state.
- :class:`EntityStateEncoder`: one token per entity (gripper, each object, each articulation) and
  observation step, every entity read by the same encoder with an embedding of its type.
- :class:`ImageEncoder`: one token per observation step from a camera image (small conv stack with
  GroupNorm, spatial-softmax keypoints as in Diffusion Policy / robomimic, then a linear layer).
- :class:`TextProjection`: one token from a frozen text embedding.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = ["IMAGE_STEMS", "EntityStateEncoder", "ImageEncoder", "SpatialSoftmax", "StateEncoder", "TextProjection",
           "random_shift"]

#: Conv stacks of :class:`ImageEncoder` by name: ``(channels, strides)`` of the 3x3 layers.
#: ``dp``: the width of Diffusion Policy's small encoders, full resolution after the first layer;
#: ``small``: a stem sized for 64 px frames (16 x 16 feature maps before the keypoints), about 7x
#: fewer FLOPs per frame (``benchmarks/bench_train.py --roofline``).
IMAGE_STEMS: dict[str, tuple[tuple[int, ...], tuple[int, ...]]] = {
    "dp": ((32, 64, 64), (2, 1, 1)),
    "small": ((32, 32, 64), (2, 2, 1)),
}


def random_shift(images: Tensor, pad: int, generator: torch.Generator | None = None) -> Tensor:
    """Random-shift augmentation: each sample's frames padded by ``pad`` pixels (edge pixels
    repeated) and cropped back to ``H x W`` at an offset drawn uniformly in ``[0, 2 pad]`` per axis,
    the same offset for every frame of a sample (DrQ, Kostrikov et al., ICLR 2021; Diffusion Policy
    crops at random for the same purpose), so that the motion between a sample's frames is kept.

    Args:
        images: ``[B, n, C, H, W]`` float frames.
        pad: the largest shift in pixels (0: ``images`` unchanged).
        generator: the CPU generator of the offsets (default: torch's global one).

    Example:
        >>> x = torch.rand(4, 2, 3, 8, 8)
        >>> random_shift(x, 2).shape
        torch.Size([4, 2, 3, 8, 8])
    """
    if pad <= 0:
        return images
    b, n, c, h, w = images.shape
    padded = F.pad(images.flatten(0, 1), (pad, pad, pad, pad), mode="replicate").view(b, n, c, h + 2 * pad,
                                                                                      w + 2 * pad)
    off = torch.randint(0, 2 * pad + 1, (2, b), generator=generator).to(images.device)
    rows = (off[0, :, None] + torch.arange(h, device=images.device))[:, None, None, :, None]  # [b, 1, 1, h, 1]
    cols = (off[1, :, None] + torch.arange(w, device=images.device))[:, None, None, None, :]  # [b, 1, 1, 1, w]
    bi = torch.arange(b, device=images.device)[:, None, None, None, None]
    ni = torch.arange(n, device=images.device)[None, :, None, None, None]
    ci = torch.arange(c, device=images.device)[None, None, :, None, None]
    return padded[bi, ni, ci, rows, cols]


class StateEncoder(nn.Module):
    """Per-step MLP ``[B, n_obs, S] -> [B, n_obs, D]``.

    Args:
        state_dim: state width ``S``.
        embed_dim: token width ``D``.
        hidden_dim: hidden width. Defaults to ``2 * embed_dim``.

    Example:
        >>> StateEncoder(10, 32)(torch.randn(4, 2, 10)).shape
        torch.Size([4, 2, 32])
    """

    def __init__(self, state_dim: int, embed_dim: int, hidden_dim: int | None = None) -> None:
        super().__init__()
        hidden_dim = hidden_dim or 2 * embed_dim
        self.state_dim = state_dim
        self.net = nn.Sequential(
            nn.Linear(state_dim, hidden_dim), nn.Mish(), nn.Linear(hidden_dim, embed_dim)
        )

    def forward(self, state_history: Tensor) -> Tensor:
        if state_history.dim() != 3 or state_history.shape[-1] != self.state_dim:
            raise ValueError(
                f"state history must be [B, n_obs_steps, {self.state_dim}], got {tuple(state_history.shape)}"
            )
        return self.net(state_history)


class EntityStateEncoder(nn.Module):
    """Shared per-entity MLP ``[B, n_obs, S] -> [B, n_obs * E, D]``.

    The state is split into ``E`` entities (the gripper, each object's pose, each articulation),
    each a list of state dimensions. Every entity's dimensions, zero-padded to the widest entity's
    ``W``, go through one shared MLP whose first layer adds a learned embedding of the entity's
    index. An object that no pre-training skill acts on is then read by the weights that read the
    objects pre-training does use, instead of by input columns that no gradient shaped, and its
    token can be attended to apart from the others.

    Args:
        state_dim: state width ``S``.
        entities: the state dimensions of each entity, in token order.
        embed_dim: token width ``D``.
        hidden_dim: hidden width. Defaults to ``2 * embed_dim``.

    Example:
        >>> enc = EntityStateEncoder(6, [(0, 1, 2), (3, 4), (5,)], 32)
        >>> enc(torch.randn(4, 2, 6)).shape
        torch.Size([4, 6, 32])
    """

    def __init__(self, state_dim: int, entities, embed_dim: int, hidden_dim: int | None = None) -> None:
        super().__init__()
        entities = [tuple(int(i) for i in e) for e in entities]
        if not entities or any(not e for e in entities):
            raise ValueError(f"entities must be non-empty lists of state dimensions, got {entities}")
        flat = [i for e in entities for i in e]
        if min(flat) < 0 or max(flat) >= state_dim:
            raise ValueError(f"entity dimensions must lie in [0, {state_dim}), got {entities}")
        hidden_dim = hidden_dim or 2 * embed_dim
        self.state_dim = state_dim
        self.n_entities = len(entities)
        width = max(len(e) for e in entities)
        # Index state_dim is the zero column appended in forward (the padding).
        index = torch.full((len(entities), width), state_dim, dtype=torch.long)
        for k, e in enumerate(entities):
            index[k, : len(e)] = torch.tensor(e)
        self.register_buffer("index", index, persistent=False)
        self.inp = nn.Linear(width, hidden_dim)
        self.type_emb = nn.Parameter(torch.zeros(len(entities), hidden_dim))
        nn.init.normal_(self.type_emb, std=0.02)
        self.out = nn.Sequential(nn.Mish(), nn.Linear(hidden_dim, embed_dim))

    def forward(self, state_history: Tensor) -> Tensor:
        if state_history.dim() != 3 or state_history.shape[-1] != self.state_dim:
            raise ValueError(
                f"state history must be [B, n_obs_steps, {self.state_dim}], got {tuple(state_history.shape)}"
            )
        b, t, _ = state_history.shape
        padded = F.pad(state_history, (0, 1))  # [B, T, S + 1], the last column 0
        x = padded[..., self.index]  # [B, T, E, W]
        h = self.out(self.inp(x) + self.type_emb)  # [B, T, E, D]
        return h.reshape(b, t * self.n_entities, -1)


class SpatialSoftmax(nn.Module):
    """Spatial soft-argmax: ``[N, C, H, W] -> [N, C, 2]`` expected (x, y) in ``[-1, 1]``.

    Written by hand because neither torch nor torchrl ship it (robomimic and LeRobot each keep
    their own copy).

    Example:
        >>> SpatialSoftmax()(torch.randn(2, 8, 5, 5)).shape
        torch.Size([2, 8, 2])
    """

    def forward(self, features: Tensor) -> Tensor:
        n, c, h, w = features.shape
        ys = torch.linspace(-1.0, 1.0, h, device=features.device, dtype=features.dtype)
        xs = torch.linspace(-1.0, 1.0, w, device=features.device, dtype=features.dtype)
        attn = features.flatten(2).softmax(dim=-1).view(n, c, h, w)
        x = (attn.sum(dim=2) * xs).sum(dim=-1)
        y = (attn.sum(dim=3) * ys).sum(dim=-1)
        return torch.stack([x, y], dim=-1)


class ImageEncoder(nn.Module):
    """Small conv encoder ``[B, n_obs, C, H, W] -> [B, n_obs, D]``.

    Inputs may be uint8 in ``[0, 255]`` (scaled to ``[0, 1]``) or float already in ``[0, 1]``.
    With ``shift > 0`` every sample's frames are shifted at random (:func:`random_shift`) in
    training mode only; in eval mode (evaluation, cached features) the encoder reads the frames as
    they are.

    Args:
        embed_dim: token width ``D``.
        in_channels: image channels. Defaults to 3.
        channels: widths of the conv stack. Defaults to ``(32, 64, 64)``.
        strides: stride of each conv layer. Defaults to 2 for the first, 1 for the others.
        n_keypoints: spatial-softmax keypoints. Defaults to 32.
        groups: GroupNorm groups. Defaults to 8.
        shift: random-shift augmentation in training mode, in pixels (:func:`random_shift`).
            Defaults to 0: none.

    Example:
        >>> enc = ImageEncoder(32)
        >>> enc(torch.randint(0, 255, (2, 2, 3, 64, 64), dtype=torch.uint8)).shape
        torch.Size([2, 2, 32])
    """

    def __init__(
        self,
        embed_dim: int,
        in_channels: int = 3,
        channels: tuple[int, ...] = (32, 64, 64),
        n_keypoints: int = 32,
        groups: int = 8,
        strides: tuple[int, ...] | None = None,
        shift: int = 0,
    ) -> None:
        super().__init__()
        if int(shift) < 0:
            raise ValueError(f"shift must be >= 0 pixels, got {shift}")
        self.shift = int(shift)
        strides = tuple(strides) if strides is not None else (2,) + (1,) * (len(channels) - 1)
        if len(strides) != len(channels) or min(strides, default=1) < 1:
            raise ValueError(f"strides must be one integer >= 1 per conv layer {tuple(channels)}, got {strides}")
        layers: list[nn.Module] = []
        prev = in_channels
        for ch, stride in zip(channels, strides):
            layers += [
                nn.Conv2d(prev, ch, kernel_size=3, stride=stride, padding=1),
                nn.GroupNorm(min(groups, ch), ch),
                nn.Mish(),
            ]
            prev = ch
        layers.append(nn.Conv2d(prev, n_keypoints, kernel_size=1))
        self.in_channels = in_channels
        self.conv = nn.Sequential(*layers)
        self.keypoints = SpatialSoftmax()
        self.proj = nn.Linear(2 * n_keypoints, embed_dim)

    def forward(self, images: Tensor) -> Tensor:
        if images.dim() != 5 or images.shape[2] != self.in_channels:
            raise ValueError(
                f"images must be [B, n_obs_steps, {self.in_channels}, H, W], got {tuple(images.shape)}"
            )
        b, n = images.shape[:2]
        x = images.float() / 255.0 if not torch.is_floating_point(images) else images
        if self.training and self.shift:
            x = random_shift(x, self.shift)
        kp = self.keypoints(self.conv(x.flatten(0, 1))).flatten(1)
        return self.proj(kp).view(b, n, -1)


class TextProjection(nn.Module):
    """Linear projection of a text embedding to one token ``[B, Dt] -> [B, 1, D]``.

    Args:
        text_dim: text embedding width ``Dt``.
        embed_dim: token width ``D``.

    Example:
        >>> TextProjection(384, 32)(torch.randn(4, 384)).shape
        torch.Size([4, 1, 32])
    """

    def __init__(self, text_dim: int, embed_dim: int) -> None:
        super().__init__()
        self.text_dim = text_dim
        self.proj = nn.Linear(text_dim, embed_dim)

    def forward(self, text_embedding: Tensor) -> Tensor:
        if text_embedding.dim() != 2 or text_embedding.shape[-1] != self.text_dim:
            raise ValueError(
                f"text embedding must be [B, {self.text_dim}], got {tuple(text_embedding.shape)}"
            )
        # Parameter-free LayerNorm: text encoders differ widely in output scale (CLIP vs MiniLM),
        # normalising keeps the text token on the scale of the other condition tokens.
        return F.layer_norm(self.proj(text_embedding), (self.proj.out_features,))[:, None]

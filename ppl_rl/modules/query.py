"""Motion-aware prompt query ``q = f_prompt(concat(E_text, Phi(flow)))``."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torchrl.modules import MLP

from ppl_rl.keys import FLOW, PROMPT_QUERY, TEXT_EMBEDDING

QUERY_TYPES = ("text_flow", "text")


class FlowEncoder(nn.Module):
    """``Phi``: a small conv net over a flow field, pooled to a vector.

    Strided 3x3 convolutions, each followed by GroupNorm and ReLU, then a global average pool and
    a linear projection. The flow (pixels) is divided by ``flow_scale`` first so typical motions
    are of order one whatever the image size.

    Args:
        in_channels: flow channels. Default 2.
        out_dim: size of the output vector. Default 64.
        channels: widths of the strided convolutions. Default ``(16, 32, 64)``.
        flow_scale: pixels mapped to 1. Default 2.0.

    Example:
        >>> import torch
        >>> FlowEncoder()(torch.zeros(5, 2, 64, 64)).shape
        torch.Size([5, 64])
    """

    def __init__(
        self,
        in_channels: int = 2,
        out_dim: int = 64,
        channels: Sequence[int] = (16, 32, 64),
        flow_scale: float = 2.0,
    ) -> None:
        super().__init__()
        if flow_scale <= 0:
            raise ValueError(f"FlowEncoder: flow_scale must be > 0, got {flow_scale}")
        self.flow_scale = float(flow_scale)
        layers: list[nn.Module] = []
        prev = in_channels
        for c in channels:
            # GroupNorm (not BatchNorm): batch-size independent, same in training and at batch 1.
            layers += [nn.Conv2d(prev, c, 3, stride=2, padding=1), nn.GroupNorm(min(8, c), c), nn.ReLU()]
            prev = c
        self.convs = nn.Sequential(*layers)
        self.proj = nn.Linear(prev, out_dim)
        self.out_dim = out_dim

    def forward(self, flow: torch.Tensor) -> torch.Tensor:
        """``[B, C, H, W]`` -> ``[B, out_dim]``."""
        h = self.convs(flow / self.flow_scale)
        return self.proj(h.mean(dim=(-2, -1)))


class MotionAwareQuery(TensorDictModuleBase):
    """Prompt query from the instruction embedding and the optical flow.

    ``q = f_prompt(concat(E_text, Phi(F)))`` with ``Phi`` a :class:`FlowEncoder` and ``f_prompt``
    an MLP. With ``query="text"`` the flow branch does not exist (no ``Phi`` parameters) and
    ``q = f_prompt(E_text)`` (the paper's text-only ablation).

    Call it on a TensorDict (reads ``TEXT_EMBEDDING`` ``[..., Dt]`` and ``FLOW``
    ``[..., C, H, W]``, writes ``PROMPT_QUERY`` ``[..., Dq]``) or on tensors
    (``query(text_embedding, flow)``).

    Args:
        text_dim: ``Dt``.
        query_dim: ``Dq``.
        flow_channels: channels of the flow field. Default 2.
        query: ``"text_flow"`` (default) or ``"text"``.
        flow_feature_dim: size of ``Phi``'s output. Default 64.
        hidden_dim: hidden width of ``f_prompt``. Default 256.
        conv_channels: widths of ``Phi``'s convolutions. Default ``(16, 32, 64)``.
        flow_scale: flow pixels mapped to 1 before ``Phi``. Default 2.0.

    Example:
        >>> from tensordict import TensorDict
        >>> qnet = MotionAwareQuery(text_dim=384, query_dim=64)
        >>> td = TensorDict({TEXT_EMBEDDING: torch.randn(3, 384), FLOW: torch.randn(3, 2, 64, 64)}, [3])
        >>> qnet(td)[PROMPT_QUERY].shape
        torch.Size([3, 64])
    """

    def __init__(
        self,
        text_dim: int,
        query_dim: int,
        flow_channels: int = 2,
        query: str = "text_flow",
        flow_feature_dim: int = 64,
        hidden_dim: int = 256,
        conv_channels: Sequence[int] = (16, 32, 64),
        flow_scale: float = 2.0,
    ) -> None:
        super().__init__()
        if query not in QUERY_TYPES:
            raise ValueError(f"MotionAwareQuery: unknown query {query!r}; valid: {QUERY_TYPES}")
        if text_dim < 1 or query_dim < 1:
            raise ValueError(
                f"MotionAwareQuery: text_dim and query_dim must be >= 1, got {text_dim}, {query_dim}"
            )
        self.text_dim, self.query_dim = int(text_dim), int(query_dim)
        self.flow_channels = int(flow_channels)
        self.query_type = query
        self.uses_flow = query == "text_flow"
        self.phi = (
            FlowEncoder(flow_channels, flow_feature_dim, conv_channels, flow_scale)
            if self.uses_flow
            else None
        )
        in_features = text_dim + (flow_feature_dim if self.uses_flow else 0)
        self.f_prompt = MLP(
            in_features=in_features, out_features=query_dim, num_cells=[hidden_dim], activation_class=nn.GELU
        )
        self.in_keys = [TEXT_EMBEDDING] + ([FLOW] if self.uses_flow else [])
        self.out_keys = [PROMPT_QUERY]

    def query(self, text_embedding: torch.Tensor, flow: torch.Tensor | None = None) -> torch.Tensor:
        """``[..., Dt]`` (and ``[..., C, H, W]``) -> ``[..., Dq]``."""
        if text_embedding.ndim < 1 or text_embedding.shape[-1] != self.text_dim:
            raise ValueError(
                f"MotionAwareQuery: {TEXT_EMBEDDING!r} must be [..., {self.text_dim}], "
                f"got {tuple(text_embedding.shape)}"
            )
        lead = text_embedding.shape[:-1]
        feats = [text_embedding.reshape(-1, self.text_dim)]
        if self.uses_flow:
            if flow is None:
                raise ValueError(f"MotionAwareQuery(query='text_flow') needs {FLOW!r}")
            if flow.ndim < 3 or flow.shape[-3] != self.flow_channels or flow.shape[:-3] != lead:
                raise ValueError(
                    f"MotionAwareQuery: {FLOW!r} must be [{', '.join(map(str, lead)) + ', ' if lead else ''}"
                    f"{self.flow_channels}, H, W] (leading dims of {TEXT_EMBEDDING!r}), got {tuple(flow.shape)}"
                )
            feats.append(self.phi(flow.reshape(-1, *flow.shape[-3:]).to(text_embedding.dtype)))
        q = self.f_prompt(torch.cat(feats, dim=-1))
        return q.reshape(*lead, self.query_dim)

    def forward(
        self, tensordict: TensorDictBase | torch.Tensor, flow: torch.Tensor | None = None
    ) -> TensorDictBase | torch.Tensor:
        """TensorDict in, TensorDict out; or tensors in, the query tensor out."""
        if isinstance(tensordict, torch.Tensor):
            return self.query(tensordict, flow)
        for key in self.in_keys:
            if tensordict.get(key, None) is None:
                raise KeyError(f"MotionAwareQuery: {key!r} not found in {tensordict}")
        flow = tensordict.get(FLOW) if self.uses_flow else None
        tensordict.set(PROMPT_QUERY, self.query(tensordict.get(TEXT_EMBEDDING), flow))
        return tensordict

    def extra_repr(self) -> str:
        return f"text_dim={self.text_dim}, query_dim={self.query_dim}, query={self.query_type!r}"

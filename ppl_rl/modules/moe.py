"""Feed-forward blocks of the diffusion transformer: dense MLP and a sparse mixture of experts.

The mixture of experts follows Sparse Diffusion Policy (Wang et al., 2024) and the Switch /
GShard transformers: a linear router scores ``E`` experts per token, the ``top_k`` best are kept,
their logits are renormalised with a softmax over the kept ones, and the token's output is the
weighted sum of the kept experts' outputs. A load-balancing auxiliary loss (Switch Transformer,
Fedus et al. 2021: ``E * sum_e f_e * P_e``) is stored after every forward pass in
:attr:`MoEFeedForward.aux_loss` so the training loss can add it as ``loss_moe_balance``.
PyTorch ships no mixture-of-experts layer, hence this small hand-written one.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = ["FeedForward", "MoEFeedForward"]


class FeedForward(nn.Module):
    """Position-wise MLP ``Linear -> GELU -> Dropout -> Linear``.

    Args:
        embed_dim: model width ``D``.
        hidden_dim: hidden width (``4 * D`` in the transformer).
        dropout: dropout after the activation. Defaults to 0.

    Example:
        >>> FeedForward(32, 128)(torch.randn(2, 5, 32)).shape
        torch.Size([2, 5, 32])
    """

    def __init__(self, embed_dim: int, hidden_dim: int, dropout: float = 0.0) -> None:
        super().__init__()
        self.fc1 = nn.Linear(embed_dim, hidden_dim)
        self.fc2 = nn.Linear(hidden_dim, embed_dim)
        self.dropout = nn.Dropout(dropout)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(self.dropout(F.gelu(self.fc1(x))))


class MoEFeedForward(nn.Module):
    """Top-k routed mixture of :class:`FeedForward` experts.

    Args:
        embed_dim: model width ``D``.
        hidden_dim: hidden width of every expert.
        n_experts: number of experts ``E``. Defaults to 8.
        top_k: experts per token. Defaults to 2.
        dropout: dropout inside the experts. Defaults to 0.

    Attributes:
        aux_loss: load-balancing loss of the last forward pass (scalar tensor, 1.0 when the
            routing is perfectly uniform), ``None`` before the first pass.
        expert_load: fraction of routing assignments per expert ``[E]`` of the last pass
            (detached, for logging).

    Example:
        >>> moe = MoEFeedForward(32, 64, n_experts=4, top_k=2)
        >>> moe(torch.randn(2, 5, 32)).shape, moe.aux_loss.shape
        (torch.Size([2, 5, 32]), torch.Size([]))
    """

    def __init__(
        self, embed_dim: int, hidden_dim: int, n_experts: int = 8, top_k: int = 2, dropout: float = 0.0
    ) -> None:
        super().__init__()
        if not 1 <= top_k <= n_experts:
            raise ValueError(f"need 1 <= top_k <= n_experts, got top_k={top_k}, n_experts={n_experts}")
        self.embed_dim = embed_dim
        self.n_experts = n_experts
        self.top_k = top_k
        self.router = nn.Linear(embed_dim, n_experts, bias=False)
        self.experts = nn.ModuleList(FeedForward(embed_dim, hidden_dim, dropout) for _ in range(n_experts))
        self.aux_loss: Tensor | None = None
        self.expert_load: Tensor | None = None

    def route(self, tokens: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Route flat tokens ``[N, D]``.

        Returns:
            ``(indices [N, k], weights [N, k], router_probs [N, E])``; the weights are a softmax
            over the kept logits, so each row sums to one.
        """
        logits = self.router(tokens)
        top_logits, indices = logits.topk(self.top_k, dim=-1)
        return indices, top_logits.softmax(dim=-1), logits.softmax(dim=-1)

    def forward(self, x: Tensor) -> Tensor:
        shape = x.shape
        tokens = x.reshape(-1, shape[-1])
        indices, weights, probs = self.route(tokens)
        out = torch.zeros_like(tokens)
        # Loop over experts (E is small) and gather only the tokens routed to each one.
        for e, expert in enumerate(self.experts):
            token_idx, slot = (indices == e).nonzero(as_tuple=True)
            if token_idx.numel() == 0:
                continue
            y = expert(tokens[token_idx]) * weights[token_idx, slot].unsqueeze(-1)
            out.index_add_(0, token_idx, y)
        # Switch-Transformer balance loss: f_e = share of assignments, P_e = mean router prob.
        load = F.one_hot(indices, self.n_experts).to(probs.dtype).sum(dim=1).mean(dim=0) / self.top_k
        self.aux_loss = self.n_experts * (load * probs.mean(dim=0)).sum()
        self.expert_load = load.detach()
        return out.view(shape)

"""Attention blocks of the diffusion transformer: prefix-prompt self-attention and cross-attention.

Prefix prompts follow ``MSA(h_Q, [p_K; h_K], [p_V; h_V])`` (the PPL paper's equation, after
DualPrompt / CODA-Prompt), with ``MSA(h_Q, h_K, h_V) = Concat(head_i) W^O`` and
``head_i = Attention(h_Q W_i^Q, h_K W_i^K, h_V W_i^V)``. The paper does not fix where the prompt
joins; :data:`PROMPT_PLACEMENTS` offers both readings, each at the scale of what it joins:

- ``pre_proj``: the prompt halves are prepended to the *inputs* of the key and value projections,
  as the equation reads, after a LayerNorm of their own (the action tokens are layer-normed
  before the projections too), so they go through ``W^K`` and ``W^V`` like the tokens do (and
  through a LoRA adapter on those projections, when one is active);
- ``post_proj``: the prompt halves are the per-head keys and values themselves, prepended after
  the projections, as prefix tuning (Li & Liang, 2021, ``past_key_values``) and the prompt-pool
  reference code (DualPrompt, CODA-Prompt: ``k = torch.cat([key_prefix, k], dim=2)``) do; the
  pool then initialises them at the RMS of the projected tokens (:func:`projection_rms`);
- ``pre_proj_raw``: as ``pre_proj`` without the LayerNorm (the earlier behaviour: a prompt at
  std 0.02 beside tokens of unit scale).

Queries are not extended, so the output length equals the input length.

Because the prompt depends on the observation only, its projected keys/values can be computed
once per action chunk (:meth:`PrefixSelfAttention.project_prompt`) and reused at every denoising
step; the same holds for the condition tokens of :class:`CrossAttention`
(:meth:`CrossAttention.project_memory`).

All projections are ``nn.Linear`` modules named ``q_proj``, ``k_proj``, ``v_proj`` and ``out_proj``
so that ``peft`` LoRA adapters can target them by name.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = ["PROMPT_PLACEMENTS", "CrossAttention", "LayerDelta", "PrefixSelfAttention", "prefix_causal_mask",
           "prepend_prefix", "project", "projection_rms"]

#: Where a prefix prompt joins the attention (module docstring).
PROMPT_PLACEMENTS = ("pre_proj", "post_proj", "pre_proj_raw")


def projection_rms(*linears: nn.Linear) -> float:
    """RMS of ``linear(x)`` over inputs ``x`` of unit variance per entry: ``||W||_F / sqrt(out)``
    (the bias added in quadrature), averaged over ``linears``. The scale of the projected keys and
    values of layer-normed tokens, at which ``post_proj`` prompts start."""
    sq = []
    for lin in linears:
        w = lin.weight.detach().double()
        b = 0.0 if lin.bias is None else lin.bias.detach().double().square().mean().item()
        sq.append(w.square().sum(1).mean().item() + b)
    return float(sum(sq) / len(sq)) ** 0.5


def prefix_causal_mask(
    n_tokens: int, n_prefix: int = 0, causal: bool = True, device: torch.device | str | None = None
) -> Tensor:
    """Boolean attention mask ``[n_tokens, n_prefix + n_tokens]`` (``True`` = may attend).

    Every token sees all ``n_prefix`` prefix columns; over the token columns the mask is
    lower-triangular (token ``i`` sees tokens ``0..i``) when ``causal`` and full otherwise.

    Args:
        n_tokens: number of query (action) tokens ``T``.
        n_prefix: number of prefix key/value tokens (``Lp / 2``). Defaults to 0.
        causal: causal over the action tokens. Defaults to ``True``.
        device: device of the mask.

    Returns:
        A bool tensor of shape ``[n_tokens, n_prefix + n_tokens]``.

    Example:
        >>> prefix_causal_mask(3, 2).int()
        tensor([[1, 1, 1, 0, 0],
                [1, 1, 1, 1, 0],
                [1, 1, 1, 1, 1]], dtype=torch.int32)
    """
    if n_tokens < 1 or n_prefix < 0:
        raise ValueError(f"need n_tokens >= 1 and n_prefix >= 0, got {n_tokens=} {n_prefix=}")
    mask = torch.ones(n_tokens, n_prefix + n_tokens, dtype=torch.bool, device=device)
    if causal:
        # Column j is visible from row i iff j <= i + n_prefix: all prefix columns, then causal.
        mask = mask.tril(diagonal=n_prefix)
    return mask


def _split_heads(x: Tensor, n_heads: int) -> Tensor:
    """``[B, L, D] -> [B, H, L, D / H]``."""
    b, n, d = x.shape
    return x.view(b, n, n_heads, d // n_heads).transpose(1, 2)


def _merge_heads(x: Tensor) -> Tensor:
    """``[B, H, L, Dh] -> [B, L, H * Dh]``."""
    b, h, n, dh = x.shape
    return x.transpose(1, 2).reshape(b, n, h * dh)


#: A layer's weight delta: ``(down [B, 4, D, K], up [B, 4, K, D])`` for the query, key, value and
#: output projections (:data:`~ppl_rl.modules.prompt_pool.DELTA_TARGETS`), or ``None``.
LayerDelta = tuple[Tensor, Tensor] | None


def project(linear: nn.Linear, x: Tensor, delta: LayerDelta = None, target: int = 0) -> Tensor:
    """``linear(x)`` for ``x [B, N, D]``, plus ``up_t (down_t x)`` of a per-sample weight delta
    (projection ``target`` of ``delta``). Per-sample batched products: a sample's result does not
    depend on the factors of the others."""
    out = linear(x)
    if delta is None:
        return out
    down, up = delta
    if x.shape[0] != down.shape[0]:
        x = x.expand(down.shape[0], *x.shape[1:])
        out = out.expand(down.shape[0], *out.shape[1:])
    return out + torch.bmm(torch.bmm(x, down[:, target]), up[:, target])


def _prefix_kv(attn: nn.Module, prompt: Tensor | None, delta: LayerDelta = None) -> tuple[Tensor, Tensor] | None:
    """Per-head prefix keys and values ``([B, H, Lp/2, Dh], [B, H, Lp/2, Dh])`` of a layer prompt
    ``[B, Lp, D]`` for ``attn`` (its projections, with their weight delta, norm and placement), or
    ``None`` without one."""
    if prompt is None or prompt.shape[-2] == 0:
        return None
    if prompt.dim() != 3 or prompt.shape[-1] != attn.embed_dim:
        raise ValueError(f"layer prompt must be [B, Lp, {attn.embed_dim}], got {tuple(prompt.shape)}")
    lp = prompt.shape[1]
    if lp % 2 != 0:
        raise ValueError(f"prompt length Lp must be even (Lp/2 keys + Lp/2 values), got Lp={lp}")
    half = lp // 2
    if attn.prompt_placement == "post_proj":
        return _split_heads(prompt[:, :half], attn.n_heads), _split_heads(prompt[:, half:], attn.n_heads)
    if attn.prompt_norm is not None:
        prompt = attn.prompt_norm(prompt)
    # Contiguous halves: for a strided input torch's matmul picks its kernel by whether the
    # weight requires grad (even under no_grad), so a skill learned with a trainable backbone
    # would act on other bits once a later stage froze it.
    return (_split_heads(project(attn.k_proj, prompt[:, :half].contiguous(), delta, 1), attn.n_heads),
            _split_heads(project(attn.v_proj, prompt[:, half:].contiguous(), delta, 2), attn.n_heads))


def prepend_prefix(k: Tensor, v: Tensor, prefix_kv: tuple[Tensor, Tensor] | None) -> tuple[Tensor, Tensor, int]:
    """``k``, ``v`` ``[B, H, L, Dh]`` with the prefix prepended (broadcast from batch 1), and the
    prefix length."""
    if prefix_kv is None:
        return k, v, 0
    p_k, p_v = prefix_kv
    b = k.shape[0]
    if p_k.shape[0] != b:
        if p_k.shape[0] != 1:
            raise ValueError(f"prompt batch {p_k.shape[0]} does not match token batch {b}")
        p_k, p_v = p_k.expand(b, -1, -1, -1), p_v.expand(b, -1, -1, -1)
    return torch.cat([p_k, k], dim=2), torch.cat([p_v, v], dim=2), p_k.shape[2]


class PrefixSelfAttention(nn.Module):
    """Multi-head self-attention over action tokens with an optional prefix prompt.

    The prompt of one layer is ``[B, Lp, D]``: rows ``0 .. Lp/2-1`` prefix the key inputs,
    rows ``Lp/2 .. Lp-1`` the value inputs (see the module docstring). ``prompt=None`` or
    ``Lp = 0`` gives plain (causal) self-attention.

    Args:
        embed_dim: model width ``D``.
        n_heads: number of heads (must divide ``embed_dim``).
        dropout: attention-probability dropout in training. Defaults to 0.
        bias: bias of the projections. Defaults to ``True``.
        causal: causal mask over the action tokens. Defaults to ``True``.
        prompt_placement: one of :data:`PROMPT_PLACEMENTS` (module docstring). Defaults to
            ``pre_proj``.

    Example:
        >>> attn = PrefixSelfAttention(32, 4)
        >>> x, prompt = torch.randn(2, 16, 32), torch.randn(2, 8, 32)
        >>> attn(x, prompt).shape
        torch.Size([2, 16, 32])
    """

    def __init__(
        self, embed_dim: int, n_heads: int, dropout: float = 0.0, bias: bool = True, causal: bool = True,
        prompt_placement: str = "pre_proj",
    ) -> None:
        super().__init__()
        if embed_dim % n_heads != 0:
            raise ValueError(f"embed_dim ({embed_dim}) must be divisible by n_heads ({n_heads})")
        if prompt_placement not in PROMPT_PLACEMENTS:
            raise ValueError(f"unknown prompt_placement {prompt_placement!r}; valid: {PROMPT_PLACEMENTS}")
        self.embed_dim = embed_dim
        self.n_heads = n_heads
        self.dropout = dropout
        self.causal = causal
        self.prompt_placement = prompt_placement
        self.q_proj = nn.Linear(embed_dim, embed_dim, bias=bias)
        self.k_proj = nn.Linear(embed_dim, embed_dim, bias=bias)
        self.v_proj = nn.Linear(embed_dim, embed_dim, bias=bias)
        self.out_proj = nn.Linear(embed_dim, embed_dim, bias=bias)
        #: LayerNorm of the prompt before the projections (``pre_proj``), as the tokens have.
        self.prompt_norm = nn.LayerNorm(embed_dim) if prompt_placement == "pre_proj" else None
        self._mask_cache: dict[tuple, Tensor] = {}

    def _mask(self, n_tokens: int, n_prefix: int, dtype: torch.dtype, device: torch.device) -> Tensor:
        # Memoised: the sampler asks for the same mask at every denoising step of every layer.
        # Additive (0 / -inf) rather than boolean: SDPA on CPU converts a boolean mask on every
        # call (measured 33 us vs 44 us per call at batch 1).
        key = (n_tokens, n_prefix, dtype, str(device))
        mask = self._mask_cache.get(key)
        if mask is None:
            allowed = prefix_causal_mask(n_tokens, n_prefix, self.causal, device=device)
            mask = torch.zeros(allowed.shape, dtype=dtype, device=device).masked_fill(~allowed, float("-inf"))
            self._mask_cache[key] = mask
        return mask

    def project_prompt(self, prompt: Tensor | None, delta: LayerDelta = None) -> tuple[Tensor, Tensor] | None:
        """Project a layer prompt ``[B, Lp, D]`` into per-head prefix keys and values (for
        ``post_proj``, split the prompt into them: it is already keys and values).

        Args:
            prompt: the layer's prompt, or ``None`` / ``Lp = 0`` for no prompt.
            delta: the layer's weight delta (:data:`LayerDelta`), applied with the key and value
                projections, or ``None``.

        Returns:
            ``(p_k, p_v)``, each ``[B, H, Lp/2, D/H]``, or ``None`` when there is no prompt.
        """
        return _prefix_kv(self, prompt, delta)

    def forward(
        self,
        x: Tensor,
        prompt: Tensor | None = None,
        prompt_kv: tuple[Tensor, Tensor] | None = None,
        delta: LayerDelta = None,
    ) -> Tensor:
        """Attend action tokens to ``[prefix; tokens]``.

        Args:
            x: action tokens ``[B, T, D]``.
            prompt: the layer's raw prompt ``[B, Lp, D]`` (projected here), or ``None``.
            prompt_kv: already projected prefix ``(p_k, p_v)`` from :meth:`project_prompt`
                (the per-chunk cache); takes precedence over ``prompt``.
            delta: per-sample weight delta of the four projections (:data:`LayerDelta`), or
                ``None``.

        Returns:
            ``[B, T, D]``.
        """
        if x.dim() != 3 or x.shape[-1] != self.embed_dim:
            raise ValueError(f"x must be [B, T, {self.embed_dim}], got {tuple(x.shape)}")
        b, t, _ = x.shape
        if prompt_kv is None:
            prompt_kv = self.project_prompt(prompt, delta)
        q = _split_heads(project(self.q_proj, x, delta, 0), self.n_heads)
        k = _split_heads(project(self.k_proj, x, delta, 1), self.n_heads)
        v = _split_heads(project(self.v_proj, x, delta, 2), self.n_heads)
        k, v, n_prefix = prepend_prefix(k, v, prompt_kv)
        dropout_p = self.dropout if self.training else 0.0
        if n_prefix == 0 and self.causal:
            out = F.scaled_dot_product_attention(q, k, v, dropout_p=dropout_p, is_causal=True)
        elif n_prefix == 0:
            out = F.scaled_dot_product_attention(q, k, v, dropout_p=dropout_p)
        else:
            # `is_causal` would align the triangle to the top-left corner and hide the prefix
            # from early tokens, so the prefix-aware mask is built explicitly.
            mask = self._mask(t, n_prefix, q.dtype, x.device)
            out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, dropout_p=dropout_p)
        return project(self.out_proj, _merge_heads(out), delta, 3)


class CrossAttention(nn.Module):
    """Multi-head cross-attention from action tokens to condition tokens, with an optional prefix
    prompt on the condition tokens (keys and values, as :class:`PrefixSelfAttention`'s).

    Args:
        embed_dim: model width ``D``.
        n_heads: number of heads (must divide ``embed_dim``).
        dropout: attention-probability dropout in training. Defaults to 0.
        bias: bias of the projections. Defaults to ``True``.
        prompt_placement: one of :data:`PROMPT_PLACEMENTS`. Defaults to ``pre_proj``.

    Example:
        >>> attn = CrossAttention(32, 4)
        >>> attn(torch.randn(2, 16, 32), torch.randn(2, 4, 32)).shape
        torch.Size([2, 16, 32])
    """

    def __init__(self, embed_dim: int, n_heads: int, dropout: float = 0.0, bias: bool = True,
                 prompt_placement: str = "pre_proj", with_prompt: bool = False) -> None:
        super().__init__()
        if embed_dim % n_heads != 0:
            raise ValueError(f"embed_dim ({embed_dim}) must be divisible by n_heads ({n_heads})")
        if prompt_placement not in PROMPT_PLACEMENTS:
            raise ValueError(f"unknown prompt_placement {prompt_placement!r}; valid: {PROMPT_PLACEMENTS}")
        self.embed_dim = embed_dim
        self.n_heads = n_heads
        self.dropout = dropout
        self.prompt_placement = prompt_placement
        self.q_proj = nn.Linear(embed_dim, embed_dim, bias=bias)
        self.k_proj = nn.Linear(embed_dim, embed_dim, bias=bias)
        self.v_proj = nn.Linear(embed_dim, embed_dim, bias=bias)
        self.out_proj = nn.Linear(embed_dim, embed_dim, bias=bias)
        # Only built when prompts reach the condition tokens (the `ppl_xattn` variant): the other
        # models keep the parameters (and the state dict) they always had.
        self.with_prompt = with_prompt
        self.prompt_norm = nn.LayerNorm(embed_dim) if with_prompt and prompt_placement == "pre_proj" else None

    def project_memory(self, memory: Tensor) -> tuple[Tensor, Tensor]:
        """Per-head keys and values ``([B, H, Tc, Dh], [B, H, Tc, Dh])`` of condition tokens."""
        if memory.dim() != 3 or memory.shape[-1] != self.embed_dim:
            raise ValueError(f"memory must be [B, Tc, {self.embed_dim}], got {tuple(memory.shape)}")
        return _split_heads(self.k_proj(memory), self.n_heads), _split_heads(
            self.v_proj(memory), self.n_heads
        )

    def project_prompt(self, prompt: Tensor | None) -> tuple[Tensor, Tensor] | None:
        """Prefix keys and values of a layer prompt ``[B, Lp, D]`` for the condition tokens
        (:meth:`PrefixSelfAttention.project_prompt`), or ``None`` without one."""
        if prompt is not None and prompt.shape[-2] and not self.with_prompt:
            raise ValueError("this CrossAttention was built without prompts (with_prompt=False)")
        return _prefix_kv(self, prompt)

    def forward(
        self, x: Tensor, memory: Tensor | None = None, memory_kv: tuple[Tensor, Tensor] | None = None,
        prompt_kv: tuple[Tensor, Tensor] | None = None,
    ) -> Tensor:
        """Attend ``x [B, T, D]`` to condition tokens (after a prefix, if given).

        Args:
            x: action tokens ``[B, T, D]``.
            memory: condition tokens ``[B, Tc, D]`` (projected here).
            memory_kv: already projected ``(k, v)`` from :meth:`project_memory`; takes precedence.
            prompt_kv: projected prefix from :meth:`project_prompt`, or ``None``.

        Returns:
            ``[B, T, D]``.
        """
        if memory_kv is None:
            if memory is None:
                raise ValueError("CrossAttention needs `memory` or `memory_kv`")
            memory_kv = self.project_memory(memory)
        k, v, _ = prepend_prefix(*memory_kv, prompt_kv)
        q = _split_heads(self.q_proj(x), self.n_heads)
        out = F.scaled_dot_product_attention(q, k, v, dropout_p=self.dropout if self.training else 0.0)
        return self.out_proj(_merge_heads(out))

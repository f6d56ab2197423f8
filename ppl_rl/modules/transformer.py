"""Diffusion transformer with prefix prompts (``PromptDiT``).

Shaped after Diffusion Policy's ``TransformerForDiffusion`` (Chi et al., 2023) in its
"time and observation as condition" form: noisy action tokens are embedded with a linear layer and
a learned position embedding; the condition tokens are ``[diffusion-step embedding, observation
tokens..., text token]`` with their own learned position embedding and a per-token MLP; a stack of
pre-LN decoder layers applies causal self-attention over the action tokens (with the layer's
prefix prompt), cross-attention to the condition tokens, and a feed-forward block (dense, or a
mixture of experts for the MoE baseline). Unlike Diffusion Policy no memory mask is used: every
action token sees every condition token.

Cost: everything about the condition except the diffusion-step token depends only on the
observation, so :meth:`PromptDiT.encode_condition` computes once per action chunk the
observation/text condition tokens, every layer's cross-attention keys/values for them, and every
layer's projected prompt, and :meth:`PromptDiT.denoise` reuses them at each denoising step; the
diffusion-step token's keys/values for all sampler steps come from one batched pass
(:meth:`PromptDiT.precompute_steps`). :meth:`PromptDiT.forward` is the uncached path
(used in training, one denoising step per sample) and gives the same result.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from ppl_rl.modules.attention import CrossAttention, LayerDelta, PrefixSelfAttention, prepend_prefix
from ppl_rl.modules.moe import FeedForward, MoEFeedForward

#: What a layer's prompt prefixes: the self-attention only, or the self- and cross-attention.
PROMPT_TARGETS = ("self", "self_cross")

__all__ = ["ConditionCache", "DiTDecoderLayer", "PromptDiT", "SinusoidalPosEmb"]


class SinusoidalPosEmb(nn.Module):
    """Sinusoidal embedding of the diffusion step (as in Diffusion Policy / DDPM).

    Args:
        dim: embedding width (even).

    Example:
        >>> SinusoidalPosEmb(16)(torch.tensor([0, 10])).shape
        torch.Size([2, 16])
    """

    def __init__(self, dim: int) -> None:
        super().__init__()
        if dim % 2 != 0:
            raise ValueError(f"SinusoidalPosEmb needs an even dim, got {dim}")
        half = dim // 2
        freqs = torch.exp(torch.arange(half, dtype=torch.float32) * -(math.log(10000.0) / (half - 1)))
        self.register_buffer("freqs", freqs, persistent=False)

    def forward(self, t: Tensor) -> Tensor:
        arg = t.to(self.freqs.dtype)[:, None] * self.freqs[None, :]
        return torch.cat([arg.sin(), arg.cos()], dim=-1)


class DiTDecoderLayer(nn.Module):
    """Pre-LN decoder layer: prefix self-attention -> cross-attention -> feed-forward.

    Args:
        embed_dim: model width ``D``.
        n_heads: attention heads.
        dropout: dropout of attention probabilities and residual branches.
        causal: causal self-attention over the action tokens.
        ffn: ``"mlp"`` (dense) or ``"moe"`` (:class:`~ppl_rl.modules.moe.MoEFeedForward`).
        ffn_mult: hidden width of the feed-forward block in multiples of ``D``.
        n_experts: experts of the MoE feed-forward.
        moe_top_k: experts per token of the MoE feed-forward.
        prompt_placement: where prompts join the attention
            (:data:`~ppl_rl.modules.attention.PROMPT_PLACEMENTS`).
        cross_prompt: the cross-attention takes a prefix prompt too.

    Example:
        >>> layer = DiTDecoderLayer(32, 4)
        >>> mem = layer.cross_attn.project_memory(torch.randn(2, 3, 32))
        >>> layer(torch.randn(2, 16, 32), memory_kv=mem).shape
        torch.Size([2, 16, 32])
    """

    def __init__(
        self,
        embed_dim: int,
        n_heads: int,
        dropout: float = 0.0,
        causal: bool = True,
        ffn: str = "mlp",
        ffn_mult: int = 4,
        n_experts: int = 8,
        moe_top_k: int = 2,
        prompt_placement: str = "pre_proj",
        cross_prompt: bool = False,
    ) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(embed_dim)
        self.self_attn = PrefixSelfAttention(embed_dim, n_heads, dropout=dropout, causal=causal,
                                             prompt_placement=prompt_placement)
        self.norm2 = nn.LayerNorm(embed_dim)
        self.cross_attn = CrossAttention(embed_dim, n_heads, dropout=dropout, prompt_placement=prompt_placement,
                                         with_prompt=cross_prompt)
        self.norm3 = nn.LayerNorm(embed_dim)
        if ffn == "mlp":
            self.ffn: nn.Module = FeedForward(embed_dim, ffn_mult * embed_dim, dropout)
        elif ffn == "moe":
            self.ffn = MoEFeedForward(embed_dim, ffn_mult * embed_dim, n_experts, moe_top_k, dropout)
        else:
            raise ValueError(f"unknown ffn {ffn!r}; valid: 'mlp', 'moe'")
        self.dropout = nn.Dropout(dropout)

    def forward(
        self,
        x: Tensor,
        memory_kv: tuple[Tensor, Tensor],
        prompt: Tensor | None = None,
        prompt_kv: tuple[Tensor, Tensor] | None = None,
        delta: LayerDelta = None,
    ) -> Tensor:
        """One layer over action tokens ``x [B, T, D]``.

        Args:
            x: action tokens.
            memory_kv: projected condition keys/values of this layer's cross-attention.
            prompt: this layer's raw prompt ``[B, Lp, D]`` or ``None``.
            prompt_kv: this layer's projected prompt (takes precedence over ``prompt``).
            delta: weight delta of the self-attention's projections
                (:data:`~ppl_rl.modules.attention.LayerDelta`) or ``None``.
        """
        x = x + self._drop(self.self_attn(self.norm1(x), prompt=prompt, prompt_kv=prompt_kv, delta=delta))
        x = x + self._drop(self.cross_attn(self.norm2(x), memory_kv=memory_kv))
        return x + self._drop(self.ffn(self.norm3(x)))

    def _drop(self, x: Tensor) -> Tensor:
        # Skipping the module call in eval saves per-step overhead in the 10-step sampling loop.
        return self.dropout(x) if self.training and self.dropout.p > 0 else x


class ConditionEncoderLayer(nn.Module):
    """Pre-LN encoder layer over the condition tokens: prefix self-attention -> feed-forward.

    Diffusion Policy's transformer encodes its condition tokens with an MLP or, with
    ``n_cond_layers > 0``, with transformer encoder layers; this is such a layer whose
    self-attention takes a prefix prompt like the decoder's. A prompt here changes what the
    observation tokens mean to every decoder layer's cross-attention, in a way that depends on the
    tokens themselves (a prompt of the decoder's self-attention reaches the action tokens only).

    Args:
        embed_dim: model width ``D``.
        n_heads: attention heads.
        dropout: dropout of attention probabilities and residual branches.
        ffn_mult: hidden width of the feed-forward block in multiples of ``D``.
        prompt_placement: where prompts join the attention
            (:data:`~ppl_rl.modules.attention.PROMPT_PLACEMENTS`).

    Example:
        >>> layer = ConditionEncoderLayer(32, 4)
        >>> layer(torch.randn(2, 5, 32), prompt=torch.randn(2, 8, 32)).shape
        torch.Size([2, 5, 32])
    """

    def __init__(self, embed_dim: int, n_heads: int, dropout: float = 0.0, ffn_mult: int = 4,
                 prompt_placement: str = "pre_proj") -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(embed_dim)
        self.self_attn = PrefixSelfAttention(embed_dim, n_heads, dropout=dropout, causal=False,
                                             prompt_placement=prompt_placement)
        self.norm2 = nn.LayerNorm(embed_dim)
        self.ffn = FeedForward(embed_dim, ffn_mult * embed_dim, dropout)
        self.dropout = nn.Dropout(dropout)

    def forward(self, x: Tensor, prompt: Tensor | None = None) -> Tensor:
        """Condition tokens ``x [B, Tc, D]`` with this layer's raw prompt ``[B, Lp, D]`` (or ``None``)."""
        x = x + self._drop(self.self_attn(self.norm1(x), prompt=prompt))
        return x + self._drop(self.ffn(self.norm2(x)))

    def _drop(self, x: Tensor) -> Tensor:
        return self.dropout(x) if self.training and self.dropout.p > 0 else x


@dataclass
class ConditionCache:
    """Per-chunk cache of everything that depends on the observation only.

    Attributes:
        memory_kv: per layer, the cross-attention keys/values ``[B, H, Tc, Dh]`` of the
            observation/text condition tokens, after their prefix prompt if any (the
            diffusion-step token is added per step).
        prompt_kv: per layer, the projected prefix keys/values ``[B, H, Lp/2, Dh]`` or ``None``.
        batch_size: ``B``.
        deltas: per decoder layer, the self-attention's weight delta or ``None``.
        step_kv: optional table ``{diffusion step: per-layer (k, v) [1, H, 1, Dh]}`` of the
            diffusion-step token, filled by :meth:`PromptDiT.precompute_steps` for the sampler's
            steps (one batched pass instead of one small pass per step).
    """

    memory_kv: list[tuple[Tensor, Tensor]]
    prompt_kv: list[tuple[Tensor, Tensor] | None]
    batch_size: int
    step_kv: dict[int, list[tuple[Tensor, Tensor]]] | None = None
    deltas: list[LayerDelta] | None = None


class PromptDiT(nn.Module):
    """Diffusion transformer over action chunks with per-layer prefix prompts.

    Args:
        action_dim: action width ``A``.
        horizon: action tokens per chunk ``T``.
        n_cond_tokens: observation/text condition tokens ``Tc`` (the diffusion-step token is
            added internally).
        embed_dim: model width ``D``. Defaults to 128.
        n_layers: decoder layers. Defaults to 4.
        n_heads: attention heads. Defaults to 4.
        dropout: attention/residual dropout. Defaults to 0.1.
        emb_dropout: dropout on the input embeddings. Defaults to 0.
        causal: causal self-attention over action tokens. Defaults to ``True``.
        ffn: ``"mlp"`` or ``"moe"``. Defaults to ``"mlp"``.
        ffn_mult: feed-forward hidden width in multiples of ``D``. Defaults to 4.
        n_experts: experts per MoE layer. Defaults to 8.
        moe_top_k: experts per token. Defaults to 2.
        prompt_placement: where prompts join the attention, one of
            :data:`~ppl_rl.modules.attention.PROMPT_PLACEMENTS`. Defaults to ``pre_proj``.
        prompt_targets: ``"self"`` (default): a layer's prompt prefixes its self-attention over
            the action tokens; ``"self_cross"``: its first half does, its second half prefixes
            the cross-attention's condition tokens (``Lp`` then a multiple of 4).
        n_cond_layers: :class:`ConditionEncoderLayer` s over the observation/text tokens after the
            condition MLP (Diffusion Policy's ``n_cond_layers``; the diffusion-step token is not
            among them, so that the observation tokens stay encoded once per chunk). Each takes a
            prompt too: prompts are then ``[B, n_cond_layers + n_layers, Lp, D]``, the condition
            layers' first. Defaults to 0 (the MLP only).

    Example:
        >>> dit = PromptDiT(action_dim=4, horizon=16, n_cond_tokens=3, embed_dim=32, n_layers=2)
        >>> x, t, cond = torch.randn(2, 16, 4), torch.tensor([3, 7]), torch.randn(2, 3, 32)
        >>> prompt = torch.randn(2, 2, 8, 32)  # [B, n_layers, Lp, D]
        >>> dit(x, t, cond, prompt).shape
        torch.Size([2, 16, 4])
        >>> cache = dit.encode_condition(cond, prompt)  # once per chunk
        >>> dit.denoise(x, t, cache).shape  # at every denoising step
        torch.Size([2, 16, 4])
    """

    def __init__(
        self,
        action_dim: int,
        horizon: int,
        n_cond_tokens: int,
        embed_dim: int = 128,
        n_layers: int = 4,
        n_heads: int = 4,
        dropout: float = 0.1,
        emb_dropout: float = 0.0,
        causal: bool = True,
        ffn: str = "mlp",
        ffn_mult: int = 4,
        n_experts: int = 8,
        moe_top_k: int = 2,
        prompt_placement: str = "pre_proj",
        prompt_targets: str = "self",
        n_cond_layers: int = 0,
    ) -> None:
        super().__init__()
        if n_cond_layers < 0:
            raise ValueError(f"n_cond_layers must be >= 0, got {n_cond_layers}")
        if n_cond_layers and prompt_targets != "self":
            # A condition layer has no cross-attention for the second half of a self_cross prompt.
            raise ValueError(f"n_cond_layers={n_cond_layers} needs prompt_targets='self', got {prompt_targets!r}")
        if n_cond_tokens < 0:
            raise ValueError(f"n_cond_tokens must be >= 0, got {n_cond_tokens}")
        if prompt_targets not in PROMPT_TARGETS:
            raise ValueError(f"unknown prompt_targets {prompt_targets!r}; valid: {PROMPT_TARGETS}")
        self.prompt_placement = prompt_placement
        self.prompt_targets = prompt_targets
        self.action_dim = action_dim
        self.horizon = horizon
        self.n_cond_tokens = n_cond_tokens
        self.embed_dim = embed_dim
        self.n_layers = n_layers
        self.n_cond_layers = int(n_cond_layers)
        #: Layers that take a prompt: the condition layers, then the decoder layers.
        self.n_prompt_layers = self.n_cond_layers + n_layers
        self.n_heads = n_heads
        self.ffn_type = ffn

        self.input_emb = nn.Linear(action_dim, embed_dim)
        self.pos_emb = nn.Parameter(torch.zeros(1, horizon, embed_dim))
        self.time_emb = SinusoidalPosEmb(embed_dim)
        self.cond_pos_emb = nn.Parameter(torch.zeros(1, 1 + n_cond_tokens, embed_dim))
        # Per-token condition MLP (Diffusion Policy's n_cond_layers=0 encoder): token-wise, so the
        # observation tokens can be encoded once per chunk and the step token once per step.
        self.cond_encoder = nn.Sequential(
            nn.Linear(embed_dim, 4 * embed_dim), nn.Mish(), nn.Linear(4 * embed_dim, embed_dim)
        )
        self.cond_layers = nn.ModuleList(
            ConditionEncoderLayer(embed_dim, n_heads, dropout, ffn_mult, prompt_placement=prompt_placement)
            for _ in range(self.n_cond_layers)
        )
        self.drop = nn.Dropout(emb_dropout)
        self.layers = nn.ModuleList(
            DiTDecoderLayer(embed_dim, n_heads, dropout, causal, ffn, ffn_mult, n_experts, moe_top_k,
                            prompt_placement=prompt_placement, cross_prompt=prompt_targets == "self_cross")
            for _ in range(n_layers)
        )
        self.ln_f = nn.LayerNorm(embed_dim)
        self.head = nn.Linear(embed_dim, action_dim)
        self.apply(self._init_weights)
        nn.init.normal_(self.pos_emb, std=0.02)
        nn.init.normal_(self.cond_pos_emb, std=0.02)

    @staticmethod
    def _init_weights(module: nn.Module) -> None:
        # Same initialisation as Diffusion Policy's transformer.
        if isinstance(module, nn.Linear):
            nn.init.normal_(module.weight, mean=0.0, std=0.02)
            if module.bias is not None:
                nn.init.zeros_(module.bias)
        elif isinstance(module, nn.LayerNorm):
            nn.init.ones_(module.weight)
            nn.init.zeros_(module.bias)

    # ------------------------------------------------------------------ checks
    def _check_cond(self, cond: Tensor) -> None:
        if cond.dim() != 3 or cond.shape[1:] != (self.n_cond_tokens, self.embed_dim):
            raise ValueError(
                f"cond must be [B, {self.n_cond_tokens}, {self.embed_dim}], got {tuple(cond.shape)}"
            )

    def _layer_prompts(self, prompt: Tensor | None, batch: int) -> tuple[list[Tensor | None], list[Tensor | None]]:
        """The condition layers' prompts and the decoder layers' prompts (``None`` each without one)."""
        if prompt is None or prompt.shape[-2] == 0:
            return [None] * self.n_cond_layers, [None] * self.n_layers
        n = self.n_prompt_layers
        if prompt.dim() != 4 or prompt.shape[1] != n or prompt.shape[3] != self.embed_dim:
            layers = (f"n_cond_layers + n_layers={n}" if self.n_cond_layers else f"n_layers={n}")
            raise ValueError(f"prompt must be [B, {layers}, Lp, D={self.embed_dim}], got {tuple(prompt.shape)}")
        if prompt.shape[0] not in (1, batch):
            raise ValueError(f"prompt batch {prompt.shape[0]} does not match batch {batch}")
        if self.prompt_targets == "self_cross" and prompt.shape[2] % 4:
            raise ValueError(f"prompt_targets='self_cross' needs Lp divisible by 4 (self half, cross half; "
                             f"keys and values each), got Lp={prompt.shape[2]}")
        prompts = list(prompt.unbind(dim=1))
        return prompts[: self.n_cond_layers], prompts[self.n_cond_layers :]

    def _layer_deltas(self, delta: tuple[Tensor, Tensor] | None, batch: int) -> list[LayerDelta]:
        """Per decoder layer, ``(down [B, 4, D, K], up [B, 4, K, D])`` of a weight delta
        ``(down [B, n_layers, 4, D, K], up [B, n_layers, 4, K, D])``; ``None`` each without one
        (or with ``K = 0``)."""
        if delta is None or delta[0].shape[-1] == 0:
            return [None] * self.n_layers
        down, up = delta
        d, n = self.embed_dim, self.n_layers
        k = down.shape[-1]
        if (down.dim() != 5 or down.shape[1:4] != (n, 4, d) or down.shape[0] != batch
                or tuple(up.shape) != (batch, n, 4, k, d)):
            raise ValueError(f"weight delta must be ([B={batch}, {n}, 4, {d}, K], [B, {n}, 4, K, {d}]), "
                             f"got {tuple(down.shape)} and {tuple(up.shape)}")
        return [(down[:, i], up[:, i]) for i in range(n)]

    def _encode_tokens(self, memory: Tensor, prompts: list[Tensor | None]) -> Tensor:
        """The condition layers over the (MLP-encoded) observation/text tokens."""
        for layer, p in zip(self.cond_layers, prompts):
            memory = layer(memory, prompt=p)
        return memory

    def _split_targets(self, prompts: list[Tensor | None]) -> tuple[list[Tensor | None], list[Tensor | None]]:
        """Per layer, the self-attention prompt and the cross-attention prompt (``None``)."""
        if self.prompt_targets == "self" or prompts[0] is None:
            return prompts, [None] * len(prompts)
        half = prompts[0].shape[1] // 2
        return [p[:, :half] for p in prompts], [p[:, half:] for p in prompts]

    def _prefixed_memory(self, memory_kv, cross_prompts):
        """Cross-attention keys/values with each layer's condition prefix prepended."""
        return [prepend_prefix(k, v, layer.cross_attn.project_prompt(p))[:2]
                for layer, (k, v), p in zip(self.layers, memory_kv, cross_prompts)]

    def _timesteps(self, timestep: Tensor | int, batch: int, device: torch.device) -> Tensor:
        if not torch.is_tensor(timestep):
            timestep = torch.tensor([timestep], device=device)
        if timestep.dim() == 0:
            timestep = timestep[None]
        if timestep.dim() != 1 or timestep.shape[0] not in (1, batch):
            raise ValueError(f"timestep must be a scalar or [B={batch}], got {tuple(timestep.shape)}")
        return timestep.to(device).expand(batch)

    def _embed_actions(self, sample: Tensor) -> Tensor:
        if sample.dim() != 3 or sample.shape[1:] != (self.horizon, self.action_dim):
            raise ValueError(
                f"noisy action must be [B, {self.horizon}, {self.action_dim}], got {tuple(sample.shape)}"
            )
        return self._drop(self.input_emb(sample) + self.pos_emb)

    def _drop(self, x: Tensor) -> Tensor:
        return self.drop(x) if self.training and self.drop.p > 0 else x

    def _step_token(self, timestep: Tensor) -> Tensor:
        return self.cond_encoder(self._drop(self.time_emb(timestep)[:, None] + self.cond_pos_emb[:, :1]))

    def _decode(self, x: Tensor, memory_kv, prompts=None, prompt_kv=None, deltas=None) -> Tensor:
        for i, layer in enumerate(self.layers):
            x = layer(
                x,
                memory_kv=memory_kv[i],
                prompt=None if prompts is None else prompts[i],
                prompt_kv=None if prompt_kv is None else prompt_kv[i],
                delta=None if deltas is None else deltas[i],
            )
        return self.head(self.ln_f(x))

    # ------------------------------------------------------------------ API
    def forward(
        self, sample: Tensor, timestep: Tensor | int, cond: Tensor, prompt: Tensor | None = None,
        delta: tuple[Tensor, Tensor] | None = None,
    ) -> Tensor:
        """Predict the noise of ``sample`` (uncached path).

        Args:
            sample: noisy normalised action chunk ``[B, T, A]``.
            timestep: diffusion step, scalar or ``[B]``.
            cond: observation/text condition tokens ``[B, Tc, D]``.
            prompt: prefix prompts ``[B, n_prompt_layers, Lp, D]`` (or batch 1, broadcast), or ``None``.
            delta: weight deltas of the decoder layers' self-attention projections,
                ``(down [B, n_layers, 4, D, K], up [B, n_layers, 4, K, D])``
                (:data:`~ppl_rl.keys.PROMPT_DELTA_DOWN`), or ``None``.

        Returns:
            Predicted noise ``[B, T, A]``.
        """
        b = sample.shape[0]
        self._check_cond(cond)
        t = self._timesteps(timestep, b, sample.device)
        tokens = torch.cat([self.time_emb(t)[:, None], cond], dim=1)
        memory = self.cond_encoder(self._drop(tokens + self.cond_pos_emb))
        cond_prompts, prompts = self._layer_prompts(prompt, b)
        if self.n_cond_layers:
            memory = torch.cat([memory[:, :1], self._encode_tokens(memory[:, 1:], cond_prompts)], dim=1)
        memory_kv = [layer.cross_attn.project_memory(memory) for layer in self.layers]
        prompts, cross = self._split_targets(prompts)
        memory_kv = self._prefixed_memory(memory_kv, cross)
        return self._decode(self._embed_actions(sample), memory_kv, prompts=prompts,
                            deltas=self._layer_deltas(delta, b))

    def encode_condition(self, cond: Tensor, prompt: Tensor | None = None,
                         delta: tuple[Tensor, Tensor] | None = None) -> ConditionCache:
        """Encode what depends on the observation only, once per action chunk.

        Args:
            cond: observation/text condition tokens ``[B, Tc, D]``.
            prompt: prefix prompts ``[B, n_prompt_layers, Lp, D]`` or ``None``.
            delta: weight deltas (:meth:`forward`) or ``None``.

        Returns:
            A :class:`ConditionCache` for :meth:`denoise`.
        """
        self._check_cond(cond)
        b = cond.shape[0]
        memory = self.cond_encoder(self._drop(cond + self.cond_pos_emb[:, 1:]))
        cond_prompts, prompts = self._layer_prompts(prompt, b)
        memory = self._encode_tokens(memory, cond_prompts)
        memory_kv = [layer.cross_attn.project_memory(memory) for layer in self.layers]
        prompts, cross = self._split_targets(prompts)
        memory_kv = self._prefixed_memory(memory_kv, cross)
        deltas = self._layer_deltas(delta, b)
        prompt_kv = [layer.self_attn.project_prompt(p, d) for layer, p, d in zip(self.layers, prompts, deltas)]
        return ConditionCache(memory_kv=memory_kv, prompt_kv=prompt_kv, batch_size=b, deltas=deltas)

    def denoise(self, sample: Tensor, timestep: Tensor | int, cache: ConditionCache) -> Tensor:
        """Predict the noise of ``sample`` reusing a per-chunk :class:`ConditionCache`.

        Args:
            sample: noisy normalised action chunk ``[B, T, A]``.
            timestep: diffusion step, scalar or ``[B]``.
            cache: from :meth:`encode_condition` on the same batch.

        Returns:
            Predicted noise ``[B, T, A]``.
        """
        b = sample.shape[0]
        if cache.batch_size != b:
            raise ValueError(f"cache was built for batch {cache.batch_size}, sample has batch {b}")
        step_kv = None
        if cache.step_kv is not None and (not torch.is_tensor(timestep) or timestep.numel() == 1):
            step_kv = cache.step_kv.get(int(timestep))
        if step_kv is None:
            step = self._step_token(self._timesteps(timestep, b, sample.device))
            step_kv = [layer.cross_attn.project_memory(step) for layer in self.layers]
        memory_kv = []
        for (k_t, v_t), (k, v) in zip(step_kv, cache.memory_kv):
            if k_t.shape[0] != b:
                k_t, v_t = k_t.expand(b, -1, -1, -1), v_t.expand(b, -1, -1, -1)
            memory_kv.append((torch.cat([k_t, k], dim=2), torch.cat([v_t, v], dim=2)))
        return self._decode(self._embed_actions(sample), memory_kv, prompt_kv=cache.prompt_kv, deltas=cache.deltas)

    def precompute_steps(self, cache: ConditionCache, timesteps: Tensor) -> ConditionCache:
        """Fill ``cache.step_kv`` for the scalar diffusion steps ``timesteps`` (e.g. the DDIM steps).

        The diffusion-step token depends on the step only, so its cross-attention keys/values for
        all sampler steps are computed in one batched pass; :meth:`denoise` then looks them up.

        Args:
            cache: from :meth:`encode_condition`.
            timesteps: 1-D integer tensor of diffusion steps.

        Returns:
            ``cache`` (modified in place).
        """
        t = torch.as_tensor(timesteps, device=self.pos_emb.device).reshape(-1)
        tokens = self._step_token(t)  # [S, 1, D]
        per_layer = [layer.cross_attn.project_memory(tokens) for layer in self.layers]
        cache.step_kv = {
            int(step): [(k[i : i + 1], v[i : i + 1]) for k, v in per_layer]
            for i, step in enumerate(t.tolist())
        }
        return cache

    def moe_balance_loss(self) -> Tensor | None:
        """Mean over layers of the MoE load-balancing losses of the last pass (``None`` if dense)."""
        losses = [layer.ffn.aux_loss for layer in self.layers if isinstance(layer.ffn, MoEFeedForward)]
        losses = [loss for loss in losses if loss is not None]
        return torch.stack(losses).mean() if losses else None

"""Pool of primitive prompts, combined by a motion-aware query (PPL's prompt pool).

Components ``P in R^{M x n_layers x Lp x D}``, keys ``K in R^{M x Dq}`` and attention vectors
``A in R^{M x Dq}``. For a query ``q`` the weights are ``alpha_m = cos(q * A_m, K_m)``
(elementwise product, raw cosine, no softmax) and the prompt is ``p = sum_m alpha_m P_m``.

The pool grows by stages: each :meth:`PrimitivePromptPool.expand` appends a chunk of components
initialised orthogonal to the existing ones (as CODA-Prompt does) and
:meth:`PrimitivePromptPool.freeze_old` leaves only the newest chunk trainable.

With ``state_dim > 0`` every component also carries a map of the normalised state
``O_m in R^{S x S}`` (zero at creation), mixed by the same weights: ``W = sum_m alpha_m O_m``, and
the policy reads ``s + W s`` (:data:`~ppl_rl.keys.PROMPT_STATE_MAP`). A new skill's components can
then re-read the observation (route an object that no earlier skill used to the inputs the frozen
encoder reads) while an old skill's map, built from its own components, stays the same.

With ``token_dim > 0`` every component also carries a map of the condition tokens
``T_m in R^{D x D}`` (zero at creation), mixed the same way: the transformer's condition MLP reads
``c + (sum alpha_m T_m) c`` of every observation and text token ``c``
(:data:`~ppl_rl.keys.PROMPT_TOKEN_MAP`). A new skill's components can then change what a token
means to the frozen condition MLP and cross-attention, which a state map (before the encoder) and a
prompt (on the action tokens) cannot.

With ``delta_rank = r > 0`` every component that :meth:`PrimitivePromptPool.expand` adds also
carries a low-rank change of the decoder layers' self-attention projections: for each layer ``l``
and each projection ``t`` (query, key, value, output) factors ``DA_m in R^{r x D}`` (random) and
``DB_m in R^{D x r}`` (zero at creation). A sample's change of ``W_t^l`` is
``Delta W = sum_m alpha_m DB_m DA_m`` over the components of its own stage (the newest chunk in its
scope): a prefix only adds keys and values to attend to, a weight change alters what the layer
computes from a token, which the decomposition of docs/PPL.md (section 5) found a new skill needs.
The pool writes it in factored form, ``PROMPT_DELTA_DOWN`` ``[..., L, 4, D, K]`` (the ``DA_m^T``
scaled by ``alpha_m``) and ``PROMPT_DELTA_UP`` ``[..., L, 4, K, D]`` (the ``DB_m^T``), ``K = n r``
for a stage of ``n`` components (``K = 0`` when no sample of the batch has one): the projection of
``x`` becomes ``W x + DB (alpha DA x)``. The first chunk (pre-training) carries none, and an old
skill's change is built from its own chunk's frozen factors only, so scoped BWT stays exactly 0.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from typing import Any

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn

from ppl_rl.keys import (
    PROMPT,
    PROMPT_DELTA_DOWN,
    PROMPT_DELTA_UP,
    PROMPT_QUERY,
    PROMPT_STATE_MAP,
    PROMPT_TOKEN_MAP,
    PROMPT_WEIGHTS,
    SKILL_ID,
)
from ppl_rl.seeds import POOL_SEED_FACTOR

POOL_MODES = ("open", "scoped")
#: How a sample's state map (and token map) is mixed: ``pool`` from every component in its scope
#: (``sum alpha_m O_m``), ``own`` from the newest chunk in its scope only (the components its own
#: stage added).
STATE_MAP_MIXES = ("pool", "own")
#: How a stage's weight deltas are weighted (:class:`PrimitivePromptPool`, ``delta_mix``): by the
#: components' weights ``alpha`` (the query's mixing, as for the prompts), or every component of
#: the stage by ``1 / n`` (a fixed change per stage, the same at every planning step).
DELTA_MIXES = ("alpha", "mean")
#: Initialisations of an expansion's components (:meth:`PrimitivePromptPool.expand`).
NEW_COMPONENT_INITS = ("random", "query")
#: The projections of a self-attention that a component's weight delta changes, in the order of
#: dimension 2 of ``PROMPT_DELTA_DOWN`` / ``PROMPT_DELTA_UP``.
DELTA_TARGETS = ("q_proj", "k_proj", "v_proj", "out_proj")
#: Offset of the weight deltas' random stream from the prompts' (the prompts' draws stay those of
#: a pool without deltas).
_DELTA_SEED_OFFSET = 1_000_003


def split_prompt(prompt: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Splits a prefix prompt ``[..., Lp, D]`` into key and value halves ``[..., Lp/2, D]`` each.

    The first half is prepended to the attention keys, the second to the values.
    """
    lp = prompt.shape[-2]
    if lp % 2:
        raise ValueError(f"split_prompt: prompt length (dim -2) must be even, got {lp}")
    return prompt[..., : lp // 2, :], prompt[..., lp // 2 :, :]


def orthogonal_rows(
    n_rows: int, dim: int, existing: torch.Tensor | None = None, generator: torch.Generator | None = None
) -> torch.Tensor:
    """``n_rows`` orthonormal vectors of size ``dim``, orthogonal to the rows of ``existing``.

    Gram-Schmidt by QR: random Gaussian rows are projected off the span of ``existing`` and then
    orthonormalised among themselves (the CODA-Prompt initialisation). Where
    ``len(existing) + n_rows > dim`` full orthogonality is impossible: the rows are then only
    orthonormal among themselves (or unit-norm random if ``n_rows > dim``), with a warning.

    Args:
        n_rows: number of new vectors.
        dim: their size.
        existing: ``[n, dim]`` rows to be orthogonal to, or ``None``.
        generator: random generator for reproducible draws.

    Returns:
        float32 ``[n_rows, dim]`` with unit-norm rows.
    """
    x = torch.randn(n_rows, dim, generator=generator, dtype=torch.float64)
    n_old = 0 if existing is None else existing.shape[0]
    if n_old + n_rows > dim:
        warnings.warn(
            f"orthogonal_rows: {n_old} existing + {n_rows} new vectors exceed dimension {dim}; "
            "the new vectors cannot all be orthogonal to the old ones",
            stacklevel=2,
        )
        if n_rows > dim:
            return F.normalize(x, dim=-1).float()
        q, _ = torch.linalg.qr(x.T)
        return q.T.contiguous().float()
    if n_old:
        basis, _ = torch.linalg.qr(existing.detach().to(torch.float64).T)  # [dim, n_old]
        for _ in range(2):  # twice: classical Gram-Schmidt loses orthogonality once
            x = x - (x @ basis) @ basis.T
    q, _ = torch.linalg.qr(x.T)  # [dim, n_rows], orthonormal columns
    return q.T.contiguous().float()


class PrimitivePromptPool(TensorDictModuleBase):
    """Expandable pool of primitive prompts with query-dependent weights.

    Call it on a TensorDict (reads ``PROMPT_QUERY`` and, in ``"scoped"`` mode, ``SKILL_ID``;
    writes ``PROMPT`` ``[..., n_layers, Lp, D]``, ``PROMPT_WEIGHTS`` ``[..., M]`` and, with
    ``state_dim``, ``PROMPT_STATE_MAP`` ``[..., S, S]``, with ``token_dim``, ``PROMPT_TOKEN_MAP``
    ``[..., D, D]``) or on a tensor query ``[..., Dq]`` (returns ``(prompt, weights)``;
    :meth:`compute_outputs` returns every output).

    Components are stored as one chunk per stage (``nn.ParameterList`` ``P``, ``K``, ``A``) so
    that a stage's components can be frozen as a whole. In ``"open"`` mode every component takes
    part; in ``"scoped"`` mode a sample of a registered skill uses only the components that
    existed when the skill was registered (:meth:`register_skill`), which reproduces the skill's
    prompts bit for bit after later expansions, whatever else is in the batch (scoped mode sums
    the components elementwise; open mode, used for training, uses a faster matmul). Weights of
    components out of scope are reported as 0. The trainable flags are not saved in the
    ``state_dict``: call :meth:`freeze_old` again after loading.

    Args:
        n_components: components of the first chunk (``M_pre``).
        n_layers: transformer layers that receive a prompt.
        prompt_length: ``Lp`` (even: first half keys, second half values).
        embed_dim: transformer width ``D``.
        query_dim: query size ``Dq``.
        prompt_init_std: per-entry standard deviation of the initial prompts. Default 0.02.
        mode: ``"open"`` (default) or ``"scoped"``.
        scope_key: key holding the skill of each sample in ``"scoped"`` mode (int ids, or
            strings registered by :meth:`register_skill`). Default ``SKILL_ID``.
        seed: seed of the initialisation (and of later expansions). Default 0.
        state_dim: ``S > 0`` gives every component a state map ``O_m [S, S]``, zero at creation
            (``O``, one entry per chunk like ``P``). Default 0: none.
        state_map_mix: how a sample's map is mixed (:data:`STATE_MAP_MIXES`): ``"pool"``
            (default) from every component in its scope, ``"own"`` from the newest chunk in its
            scope only, i.e. the components its own stage added (in ``"open"`` mode, the newest
            chunk of the pool). With ``"own"``, later skills' maps never act on an old skill's
            state and earlier skills' maps never act on a new one's.
        token_dim: ``D > 0`` gives every component a map of the condition tokens ``T_m [D, D]``,
            zero at creation (``T``, one entry per chunk), mixed as the state maps are
            (``state_map_mix``). Default 0: none.
        delta_rank: ``r > 0`` gives every component added by :meth:`expand` a rank-``r`` change
            of the self-attention projections of ``delta_layers`` decoder layers of width
            ``embed_dim`` (module docstring; ``DA`` and ``DB``, keyed by chunk index). Mixed over
            the components of a sample's own stage, whatever ``state_map_mix``. Default 0: none.
        delta_layers: decoder layers the weight deltas change (required with ``delta_rank``).
        delta_mix: weights of a stage's components in its weight delta (:data:`DELTA_MIXES`):
            ``"alpha"`` (default), the components' weights as for the prompts; ``"mean"``,
            ``1 / n`` for each of the stage's ``n`` components, so the change does not move with
            the query along an episode.

    Example:
        >>> import torch
        >>> pool = PrimitivePromptPool(20, n_layers=4, prompt_length=8, embed_dim=128, query_dim=64)
        >>> prompt, alpha = pool(torch.randn(3, 64))
        >>> prompt.shape, alpha.shape
        (torch.Size([3, 4, 8, 128]), torch.Size([3, 20]))
        >>> pool.register_skill(0)  # skill 0 is learned with the first 20 components
        20
        >>> pool.expand(5); pool.freeze_old()
        >>> pool.num_components, pool.num_trainable_parameters()
        (25, 21120)
    """

    def __init__(
        self,
        n_components: int,
        n_layers: int,
        prompt_length: int,
        embed_dim: int,
        query_dim: int,
        prompt_init_std: float = 0.02,
        mode: str = "open",
        scope_key: NestedKey = SKILL_ID,
        seed: int = 0,
        state_dim: int = 0,
        state_map_mix: str = "pool",
        token_dim: int = 0,
        delta_rank: int = 0,
        delta_layers: int = 0,
        delta_mix: str = "alpha",
    ) -> None:
        super().__init__()
        if delta_mix not in DELTA_MIXES:
            raise ValueError(f"PrimitivePromptPool: delta_mix must be one of {DELTA_MIXES}, got {delta_mix!r}")
        self.delta_mix = delta_mix
        if int(delta_rank) < 0 or int(delta_layers) < 0 or (int(delta_rank) > 0) != (int(delta_layers) > 0):
            raise ValueError("PrimitivePromptPool: delta_rank and delta_layers must both be > 0 (weight deltas) "
                             f"or both 0, got delta_rank={delta_rank}, delta_layers={delta_layers}")
        self.delta_rank, self.delta_layers = int(delta_rank), int(delta_layers)
        if int(token_dim) < 0:
            raise ValueError(f"PrimitivePromptPool: token_dim must be >= 0, got {token_dim}")
        self.token_dim = int(token_dim)
        if int(state_dim) < 0:
            raise ValueError(f"PrimitivePromptPool: state_dim must be >= 0, got {state_dim}")
        if state_map_mix not in STATE_MAP_MIXES:
            raise ValueError(f"PrimitivePromptPool: state_map_mix must be one of {STATE_MAP_MIXES}, got {state_map_mix!r}")
        self.state_dim = int(state_dim)
        self.state_map_mix = state_map_mix
        for name, value in {
            "n_components": n_components,
            "n_layers": n_layers,
            "prompt_length": prompt_length,
            "embed_dim": embed_dim,
            "query_dim": query_dim,
        }.items():
            if int(value) < 1:
                raise ValueError(f"PrimitivePromptPool: {name} must be >= 1, got {value}")
        if prompt_length % 2:
            raise ValueError(
                f"PrimitivePromptPool: prompt_length must be even (key half + value half), got {prompt_length}"
            )
        self.n_layers, self.prompt_length = int(n_layers), int(prompt_length)
        self.embed_dim, self.query_dim = int(embed_dim), int(query_dim)
        self.prompt_init_std = float(prompt_init_std)
        self.scope_key = scope_key
        self.in_keys = [PROMPT_QUERY]
        self.out_keys = ([PROMPT, PROMPT_WEIGHTS] + ([PROMPT_STATE_MAP] if self.state_dim else [])
                         + ([PROMPT_TOKEN_MAP] if self.token_dim else [])
                         + ([PROMPT_DELTA_DOWN, PROMPT_DELTA_UP] if self.delta_rank else []))
        self.seed = int(seed)
        self.P = nn.ParameterList()
        self.K = nn.ParameterList()
        self.A = nn.ParameterList()
        #: State maps per chunk (empty without ``state_dim``).
        self.O = nn.ParameterList()
        #: Condition-token maps per chunk (empty without ``token_dim``).
        self.T = nn.ParameterList()
        #: Weight-delta factors by chunk index (``str(i)``), only for the chunks that carry them:
        #: ``DA[i]`` ``[n, L, 4, r, D]``, ``DB[i]`` ``[n, L, 4, D, r]``.
        self.DA = nn.ParameterDict()
        self.DB = nn.ParameterDict()
        #: skill (int id or instruction string) -> number of components when it was registered.
        self.skills: dict[int | str, int] = {}
        self.mode = mode
        self.expand(n_components, weight_delta=False)

    # ------------------------------------------------------------------ structure
    @property
    def mode(self) -> str:
        return self._mode

    @mode.setter
    def mode(self, value: str) -> None:
        if value not in POOL_MODES:
            raise ValueError(f"PrimitivePromptPool: unknown mode {value!r}; valid: {POOL_MODES}")
        self._mode = value
        # The scope key is read only in scoped mode; advertise it for TensorDictSequential.
        self.in_keys = [PROMPT_QUERY] + ([self.scope_key] if value == "scoped" else [])

    @property
    def num_components(self) -> int:
        return sum(p.shape[0] for p in self.P)

    @property
    def chunk_sizes(self) -> list[int]:
        return [p.shape[0] for p in self.P]

    @property
    def prompt_dim(self) -> int:
        return self.n_layers * self.prompt_length * self.embed_dim

    def _new_chunk(self, n: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        def existing(plist: nn.ParameterList) -> torch.Tensor | None:
            return (
                torch.cat([p.detach().reshape(p.shape[0], -1).cpu() for p in plist]) if len(plist) else None
            )

        # Seeded by the stage (number of existing components) so that expanding a reloaded
        # pool draws the same components as expanding the original one.
        g = torch.Generator().manual_seed(self.seed * POOL_SEED_FACTOR + self.num_components)
        # Unit rows of size prompt_dim have entries of std 1/sqrt(prompt_dim): rescale to the
        # requested per-entry std (scaling keeps them orthogonal).
        p = orthogonal_rows(n, self.prompt_dim, existing(self.P), g) * (
            self.prompt_init_std * self.prompt_dim**0.5
        )
        k = orthogonal_rows(n, self.query_dim, existing(self.K), g)
        a = orthogonal_rows(n, self.query_dim, existing(self.A), g)
        return p.reshape(n, self.n_layers, self.prompt_length, self.embed_dim), k, a

    def expand(self, n: int, prompt_init_std: float | None = None, query: torch.Tensor | None = None,
               weight_delta: bool = True) -> None:
        """Appends a chunk of ``n`` components.

        By default (``query=None``) P, K and A are random and orthogonal to the existing ones
        (CODA-Prompt), P at per-entry std ``prompt_init_std`` (default: the pool's). A random new
        component starts with a weight ``cos(q * A_new, K_new)`` near 0 (about
        ``1/sqrt(query_dim)``) against trained ones far from it. Given the mean ``query`` ``[Dq]``
        of the skill the chunk is for, each new ``K_m`` starts at ``query * A_m`` (A still random
        orthogonal), so that ``alpha_m = 1`` at that query, and each ``P_m`` at zero, so that the
        mixed prompt, hence the policy, is at first the one before the expansion.

        With ``delta_rank`` and ``weight_delta`` (default) the chunk carries weight-delta
        factors (``DA`` random at std ``1/sqrt(D)``, ``DB`` zero: the policy is at first the one
        before the expansion); every chunk that carries them has the same size.

        New parameters are trainable; call :meth:`freeze_old` to freeze the others. Build the
        optimiser after expanding (new parameters are not in an existing optimiser).
        """
        if int(n) < 1:
            raise ValueError(f"PrimitivePromptPool.expand: n must be >= 1, got {n}")
        p, k, a = self._new_chunk(int(n))
        if prompt_init_std is not None:
            if not prompt_init_std > 0:
                raise ValueError(f"PrimitivePromptPool.expand: prompt_init_std must be > 0, got {prompt_init_std}")
            p = p * (float(prompt_init_std) / self.prompt_init_std)
        if query is not None:
            query = query.detach().to("cpu", torch.float32).reshape(-1)
            if query.shape != (self.query_dim,):
                raise ValueError(f"PrimitivePromptPool.expand: query must be [{self.query_dim}], "
                                 f"got {tuple(query.shape)}")
            k = F.normalize(query * a, dim=-1)
            p = torch.zeros_like(p)
        device = self.P[0].device if len(self.P) else torch.device("cpu")
        self.P.append(nn.Parameter(p.to(device)))
        self.K.append(nn.Parameter(k.to(device)))
        self.A.append(nn.Parameter(a.to(device)))
        if self.state_dim:
            self.O.append(nn.Parameter(torch.zeros(int(n), self.state_dim, self.state_dim, device=device)))
        if self.token_dim:
            self.T.append(nn.Parameter(torch.zeros(int(n), self.token_dim, self.token_dim, device=device)))
        if self.delta_rank and weight_delta:
            sizes = {self.DA[k].shape[0] for k in self.DA}
            if sizes and sizes != {int(n)}:
                raise ValueError(f"PrimitivePromptPool.expand: chunks with weight deltas must all have the same "
                                 f"size, got {int(n)} after {sorted(sizes)}")
            chunk = len(self.P) - 1
            g = torch.Generator().manual_seed(self.seed * POOL_SEED_FACTOR + _DELTA_SEED_OFFSET + chunk)
            shape = (int(n), self.delta_layers, len(DELTA_TARGETS))
            da = torch.randn(*shape, self.delta_rank, self.embed_dim, generator=g) / self.embed_dim**0.5
            self.DA[str(chunk)] = nn.Parameter(da.to(device))
            self.DB[str(chunk)] = nn.Parameter(torch.zeros(*shape, self.embed_dim, self.delta_rank, device=device))

    @property
    def map_names(self) -> tuple[str, ...]:
        """The per-chunk map lists this pool has: ``O`` (with ``state_dim``), ``T`` (with
        ``token_dim``)."""
        return (("O",) if self.state_dim else ()) + (("T",) if self.token_dim else ())

    @property
    def chunk_lists(self) -> tuple[nn.ParameterList, ...]:
        """The per-chunk parameter lists: ``P``, ``K``, ``A``, then the maps (:attr:`map_names`)."""
        return (self.P, self.K, self.A) + tuple(getattr(self, n) for n in self.map_names)

    def map_parameters(self) -> list[nn.Parameter]:
        """Every chunk's map parameters (``O`` and ``T``): what lifelong components add, 0 in
        pre-training."""
        return [p for n in self.map_names for p in getattr(self, n)]

    def delta_parameters(self) -> list[nn.Parameter]:
        """Every chunk's weight-delta factors (``DA``, ``DB``)."""
        return list(self.DA.values()) + list(self.DB.values())

    @property
    def delta_chunks(self) -> list[int]:
        """Indices of the chunks that carry weight deltas."""
        return sorted(int(k) for k in self.DA)

    def freeze_old(self) -> None:
        """Freezes every chunk but the newest (its P, K, A, maps and weight deltas stay trainable)."""
        last = len(self.P) - 1
        for plist in self.chunk_lists:
            for i, param in enumerate(plist):
                param.requires_grad_(i == last)
        for pdict in (self.DA, self.DB):
            for key, param in pdict.items():
                param.requires_grad_(int(key) == last)

    def unfreeze_all(self) -> None:
        """Makes every component trainable again (joint pre-training)."""
        for param in self.parameters():
            param.requires_grad_(True)

    def num_trainable_parameters(self) -> int:
        """Number of scalar parameters with ``requires_grad=True``."""
        return sum(p.numel() for p in self.parameters() if p.requires_grad)

    def register_skill(self, skill: int | str) -> int:
        """Records that ``skill`` (int id or instruction) is learned with the current components.

        Call it at the stage where the skill is learned, after :meth:`expand`. Registering again
        keeps the first record (a skill's scope never grows).

        Returns:
            The number of components in the skill's scope.
        """
        key = skill if isinstance(skill, str) else int(skill)
        return self.skills.setdefault(key, self.num_components)

    def scope(self, skill: int | str) -> int:
        """Number of components used by ``skill`` in ``"scoped"`` mode."""
        key = skill if isinstance(skill, str) else int(skill)
        if key not in self.skills:
            raise KeyError(
                f"PrimitivePromptPool: skill {skill!r} is not registered (registered: "
                f"{sorted(self.skills, key=str)}); call register_skill at the stage it is learned"
            )
        return self.skills[key]

    def chunks_in_scope(self, skill: int | str) -> int:
        """How many chunks (``P[i]``, ``K[i]``, ``A[i]``, ``O[i]``, in order) ``skill``'s scoped
        prompt reads: the entries of the state dict that can change its prompt, maps and weight
        deltas are ``P.<i>``, ``K.<i>``, ``A.<i>``, ``O.<i>``, ``T.<i>``, ``DA.<i>`` and ``DB.<i>``
        for ``i`` below this number."""
        return self._chunks_of(self.scope(skill))

    def _chunks_of(self, n: int) -> int:
        """How many chunks hold the first ``n`` components (the last of them a skill's own stage)."""
        total, n_chunks = 0, 0
        for size in self.chunk_sizes:
            if total >= n:
                break
            total, n_chunks = total + size, n_chunks + 1
        return n_chunks

    # ------------------------------------------------------------------ computation
    def _combine(
        self, q: torch.Tensor, n: int, exact: bool
    ) -> tuple[torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]:
        # Uses exactly the first n components: slicing (not masking) keeps a scoped skill's
        # arithmetic identical whatever was appended later, hence bit-for-bit equal outputs.
        chunks, count = [], 0
        for i, size in enumerate(self.chunk_sizes):
            if count >= n:
                break
            take = min(size, n - count)
            chunks.append(tuple(plist[i][:take] for plist in self.chunk_lists))
            count += take
        P, K, A = (torch.cat([c[j] for c in chunks]) for j in range(3))
        alpha = F.cosine_similarity(q.unsqueeze(-2) * A, K, dim=-1)  # [B, n]
        prompt = _mix(alpha, P.reshape(P.shape[0], -1), exact).reshape(q.shape[0], *P.shape[1:])
        maps = {}
        for j, name in enumerate(self.map_names, start=3):
            if self.state_map_mix == "own":  # the newest chunk in scope: the skill's own stage
                M, a = chunks[-1][j], alpha[:, alpha.shape[1] - chunks[-1][j].shape[0]:]
            else:
                M, a = torch.cat([c[j] for c in chunks]), alpha
            maps[name] = _mix(a, M.reshape(M.shape[0], -1), exact).reshape(q.shape[0], *M.shape[1:])
        return prompt, alpha, maps

    def compute(
        self, query: torch.Tensor, skill: torch.Tensor | Sequence[int | str] | None = None, mode: str | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Prompt and weights for a tensor query (:meth:`compute_outputs` without the maps)."""
        out = self.compute_outputs(query, skill, mode)
        return out[PROMPT], out[PROMPT_WEIGHTS]

    def compute_all(
        self, query: torch.Tensor, skill: torch.Tensor | Sequence[int | str] | None = None, mode: str | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """Prompt, weights and state map (``None`` without ``state_dim``) for a tensor query
        (:meth:`compute_outputs`, which also gives the token map)."""
        out = self.compute_outputs(query, skill, mode)
        return out[PROMPT], out[PROMPT_WEIGHTS], out.get(PROMPT_STATE_MAP)

    def compute_outputs(
        self, query: torch.Tensor, skill: torch.Tensor | Sequence[int | str] | None = None, mode: str | None = None
    ) -> dict[str, torch.Tensor]:
        """Every output of the pool for a tensor query, by key (:attr:`out_keys`).

        Args:
            query: float ``[..., Dq]``.
            skill: per-sample skills for ``"scoped"`` mode: int tensor ``[...]`` or ``[..., 1]``,
                or a sequence of ids/instructions (flat batch). Ignored in ``"open"`` mode.
            mode: ``"open"`` or ``"scoped"`` for this call; ``None`` (default) uses :attr:`mode`.

        Returns:
            ``PROMPT`` ``[..., n_layers, Lp, D]``, ``PROMPT_WEIGHTS`` ``[..., M]`` (0 out of
            scope), and where the pool has them ``PROMPT_STATE_MAP`` ``[..., S, S]`` and
            ``PROMPT_TOKEN_MAP`` ``[..., D, D]``.
        """
        if query.ndim < 1 or query.shape[-1] != self.query_dim:
            raise ValueError(
                f"PrimitivePromptPool: {PROMPT_QUERY!r} must be [..., {self.query_dim}], got {tuple(query.shape)}"
            )
        mode = self._check_mode(mode)
        lead = query.shape[:-1]
        q = query.reshape(-1, self.query_dim)
        m = self.num_components
        shapes = {"O": (self.state_dim,) * 2, "T": (self.token_dim,) * 2}
        scopes = [m] * q.shape[0] if mode == "open" else self._scopes(skill, q.shape[0])
        if mode == "open":
            prompt, alpha, maps = self._combine(q, m, exact=False)
        else:
            prompt = q.new_zeros(q.shape[0], self.n_layers, self.prompt_length, self.embed_dim)
            alpha = q.new_zeros(q.shape[0], m)
            maps = {name: q.new_zeros(q.shape[0], *shapes[name]) for name in self.map_names}
            for n in sorted(set(scopes)):
                idx = torch.tensor([i for i, sc in enumerate(scopes) if sc == n], device=q.device)
                p_n, a_n, maps_n = self._combine(q[idx], n, exact=True)
                prompt = prompt.index_copy(0, idx, p_n)
                alpha = alpha.index_copy(0, idx, F.pad(a_n, (0, m - n)))
                maps = {name: maps[name].index_copy(0, idx, maps_n[name]) for name in maps}
        out = {PROMPT: prompt.reshape(*lead, self.n_layers, self.prompt_length, self.embed_dim),
               PROMPT_WEIGHTS: alpha.reshape(*lead, m)}
        if self.delta_rank:
            down, up = self._deltas(alpha, [self._chunks_of(n) - 1 for n in scopes])
            out[PROMPT_DELTA_DOWN] = down.reshape(*lead, *down.shape[1:])
            out[PROMPT_DELTA_UP] = up.reshape(*lead, *up.shape[1:])
        for name, key in (("O", PROMPT_STATE_MAP), ("T", PROMPT_TOKEN_MAP)):
            if name in maps:
                out[key] = maps[name].reshape(*lead, *shapes[name])
        return out

    def _deltas(self, alpha: torch.Tensor, own: list[int]) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-sample weight-delta factors (``[B, L, 4, D, K]``, ``[B, L, 4, K, D]``) of each
        sample's own chunk ``own[b]``, its components' factors scaled by its weights ``alpha``
        (``delta_mix="mean"``: by ``1 / n``; elementwise, so a sample's factors are the same bits
        in any batch); zero for a sample
        whose own chunk carries none, ``K = 0`` when no sample's does."""
        b, lt = alpha.shape[0], (self.delta_layers, len(DELTA_TARGETS))
        sizes = [self.DA[k].shape[0] for k in self.DA]
        kk = (sizes[0] * self.delta_rank) if sizes and any(str(c) in self.DA for c in own) else 0
        starts = [0]
        for size in self.chunk_sizes:
            starts.append(starts[-1] + size)

        def factors(c: int, rows: torch.Tensor | slice, n_rows: int) -> tuple[torch.Tensor, torch.Tensor]:
            da, db = self.DA[str(c)], self.DB[str(c)]  # [n, L, 4, r, D], [n, L, 4, D, r]
            a = alpha[rows, starts[c]: starts[c] + da.shape[0]]  # [b_c, n]
            if self.delta_mix == "mean":
                a = torch.full_like(a, 1.0 / da.shape[0])
            # [b_c, n, L, 4, r, D] -> [b_c, L, 4, D, n, r] -> [b_c, L, 4, D, n r]
            d = (a[:, :, None, None, None, None] * da).permute(0, 2, 3, 5, 1, 4).reshape(n_rows, *lt,
                                                                                         self.embed_dim, kk)
            u = db.permute(1, 2, 0, 4, 3).reshape(*lt, kk, self.embed_dim)  # [L, 4, n r, D]
            return d, u.unsqueeze(0).expand(n_rows, *u.shape).contiguous()

        if kk and len(set(own)) == 1:  # one stage's samples (a training batch, one skill's episodes)
            return factors(own[0], slice(None), b)
        down = alpha.new_zeros(b, *lt, self.embed_dim, kk)
        up = alpha.new_zeros(b, *lt, kk, self.embed_dim)
        for c in sorted(set(own)) if kk else ():
            if str(c) not in self.DA:
                continue
            idx = torch.tensor([i for i, o in enumerate(own) if o == c], device=alpha.device)
            d, u = factors(c, idx, len(idx))
            down, up = down.index_copy(0, idx, d), up.index_copy(0, idx, u)
        return down, up

    def _scopes(self, skill: Any, batch: int) -> list[int]:
        if skill is None:
            raise ValueError(
                f"PrimitivePromptPool: mode 'scoped' needs the skill of each sample ({self.scope_key!r})"
            )
        if isinstance(skill, torch.Tensor):
            values = skill.reshape(-1).tolist()
        elif isinstance(skill, (str, int)):
            values = [skill]
        else:
            values = list(skill)
        if len(values) == 1 and batch > 1:
            values = values * batch
        if len(values) != batch:
            raise ValueError(
                f"PrimitivePromptPool: {self.scope_key!r} has {len(values)} entries for a batch of {batch}"
            )
        return [self.scope(v) for v in values]

    def _check_mode(self, mode: str | None) -> str:
        if mode is None:
            return self.mode
        if mode not in POOL_MODES:
            raise ValueError(f"PrimitivePromptPool: unknown mode {mode!r}; valid: {POOL_MODES}")
        return mode

    def forward(
        self, tensordict: TensorDictBase | torch.Tensor, skill: Any = None, mode: str | None = None
    ) -> TensorDictBase | tuple[torch.Tensor, torch.Tensor]:
        """TensorDict in, TensorDict out; or a tensor query in, ``(prompt, weights)`` out.

        ``mode`` overrides :attr:`mode` for this call (several policies may share one pool).
        """
        mode = self._check_mode(mode)
        if isinstance(tensordict, torch.Tensor):
            return self.compute(tensordict, skill, mode)
        query = tensordict.get(PROMPT_QUERY, None)
        if query is None:
            raise KeyError(f"PrimitivePromptPool: {PROMPT_QUERY!r} not found in {tensordict}")
        if mode == "scoped":
            skill = tensordict.get(self.scope_key, None)
            if skill is None:
                raise KeyError(
                    f"PrimitivePromptPool: mode 'scoped' needs {self.scope_key!r} in the tensordict"
                )
            if not isinstance(skill, torch.Tensor):
                # Instructions (NonTensorData / NonTensorStack) as skills.
                from ppl_rl.modules.text import _flatten_strings

                skill, _ = _flatten_strings(skill, self.scope_key)
        for key, value in self.compute_outputs(query, skill, mode).items():
            tensordict.set(key, value)
        return tensordict

    # ------------------------------------------------------------------ persistence
    def get_extra_state(self) -> dict[str, Any]:
        return {"skills": dict(self.skills), "mode": self.mode, "chunk_sizes": self.chunk_sizes}

    def set_extra_state(self, state: dict[str, Any]) -> None:
        self.skills = dict(state.get("skills", {}))
        self.mode = state.get("mode", self.mode)

    def _load_from_state_dict(
        self, state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs
    ):
        # A checkpoint taken after more expansions holds more chunks: rebuild the chunk list with
        # the saved sizes before the ParameterLists (loaded after this method) read them.
        sizes = []
        while f"{prefix}P.{len(sizes)}" in state_dict:
            sizes.append(state_dict[f"{prefix}P.{len(sizes)}"].shape[0])
        # A pool saved without maps (a pre-training made without them) loads with zero maps: the
        # function it computed, since ``s + 0 s = s``.
        for name, dim in (("O", self.state_dim), ("T", self.token_dim)):
            if dim:
                for i, size in enumerate(sizes):
                    state_dict.setdefault(f"{prefix}{name}.{i}", torch.zeros(size, dim, dim))
        if sizes and sizes != self.chunk_sizes:
            device = self.P[0].device
            for name in ("P", "K", "A") + self.map_names:
                plist = nn.ParameterList(
                    nn.Parameter(torch.empty_like(state_dict[f"{prefix}{name}.{i}"], device=device))
                    for i in range(len(sizes))
                )
                setattr(self, name, plist)
        for name in ("DA", "DB"):
            saved = sorted(int(k[len(f"{prefix}{name}."):]) for k in state_dict
                           if k.startswith(f"{prefix}{name}.") and k[len(f"{prefix}{name}."):].isdigit())
            if self.delta_rank and saved != sorted(int(k) for k in getattr(self, name)):
                device = self.P[0].device
                setattr(self, name, nn.ParameterDict({
                    str(i): nn.Parameter(torch.empty_like(state_dict[f"{prefix}{name}.{i}"], device=device))
                    for i in saved}))
        super()._load_from_state_dict(
            state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs
        )

    def extra_repr(self) -> str:
        return (
            f"chunks={self.chunk_sizes}, n_layers={self.n_layers}, prompt_length={self.prompt_length}, "
            f"embed_dim={self.embed_dim}, query_dim={self.query_dim}, mode={self.mode!r}, "
            f"skills={len(self.skills)}"
            + (f", state_dim={self.state_dim}" if self.state_dim else "")
            + (f", token_dim={self.token_dim}" if self.token_dim else "")
            + (f", delta_rank={self.delta_rank}, delta_mix={self.delta_mix!r}, delta_chunks={self.delta_chunks}"
               if self.delta_rank else "")
        )


def _mix(alpha: torch.Tensor, flat: torch.Tensor, exact: bool) -> torch.Tensor:
    """``alpha [B, n] @ flat [n, F]``; with ``exact``, a running sum of elementwise products."""
    if not exact:
        return alpha @ flat
    # A GEMM's rounding depends on the batch size (blocking), elementwise arithmetic does not, so
    # a sample's prompt is the same bits in any batch. About 6x slower than the matmul at batch 64
    # and 45 components, hence only in scoped mode (evaluation of old skills).
    out = alpha[:, :1] * flat[0]
    for m in range(1, flat.shape[0]):
        out = out + alpha[:, m : m + 1] * flat[m]
    return out

"""Windowed demonstration datasets served by TorchRL replay buffers.

How a window is drawn
---------------------
A window of ``slice_len = n_obs_steps + horizon - 1`` steps covers the observation history
(its first ``n_obs_steps`` steps) and the action chunk (its last ``horizon`` steps, starting at
the last observation step). Every stored step can be the last observation step:

* the padding is **index arithmetic**, not stored data: for an episode of length ``L`` the
  dataset builds a small table of ``(n_obs_steps - 1) + L + (horizon - 1)`` row pointers into
  the memory-mapped storage (``clamp(t, 0, L - 1)`` for ``t`` from ``-(n_obs_steps - 1)``),
  so the first observation repeats before the start and the last step repeats after the end;
  actions past the end are then replaced by a *hold* action (zero motion on every dimension but
  the last, the gripper command, which keeps its last value), and flagged in ``ACTION_IS_PAD``.
  The folder on disk is unpadded, so one collection serves any ``n_obs_steps``/``horizon``.
* the table sits in a TorchRL :class:`~torchrl.data.ReplayBuffer` with a
  :class:`~torchrl.data.SliceSampler` (``slice_len``, ``traj_key=EPISODE``,
  ``strict_length=True``; every padded episode is at least ``slice_len`` long), which draws an
  episode uniformly, then a start uniformly inside it. The buffer's transform gathers only the
  rows each key needs (state history, flow at the last observation step, the action chunk) from
  the memory map, with one vectorised index per key.

Seeding: the buffer gets its own ``torch.Generator`` (TorchRL's ``generator=`` argument, which the
slice sampler uses for both draws); :meth:`DemoDataset.state_dict` saves its state so a resumed
run draws the same batches as an uninterrupted one.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import ReplayBuffer, SliceSampler, TensorStorage

from ppl_rl.data.storage import DemoDatasetError, open_demo_folder, skill_dir
from ppl_rl.keys import (
    ACTION,
    ACTION_IS_PAD,
    EPISODE,
    EXPERT_ACTION,
    FLOW,
    IMAGE,
    IMAGE_FEATURES,
    IMAGE_HISTORY,
    SKILL_ID,
    STATE,
    STATE_HISTORY,
    STEP,
    TEXT_EMBEDDING,
)

_SRC = "src_index"  # row pointer into the step storage
_PAD_AFTER = "pad_after"  # window step lies past the episode end
_STAT_KEYS = (STATE, ACTION)
PAD_ACTIONS = ("hold", "repeat")
#: Which stored action a window's ``ACTION`` chunk holds: the executed (noisy) one, or the expert's
#: intended one (``EXPERT_ACTION``, DART-style labels).
ACTION_LABELS = {"executed": ACTION, "clean": EXPERT_ACTION}


def _plain(t: torch.Tensor) -> torch.Tensor:
    # A MemoryMappedTensor is a Tensor subclass; indexing it keeps the subclass, which costs
    # dispatch time in every batch. Plain copies for the small columns.
    return torch.Tensor(t).clone() if type(t) is not torch.Tensor else t.clone()


def _view(t: torch.Tensor) -> torch.Tensor:
    return t.as_subclass(torch.Tensor) if type(t) is not torch.Tensor else t


def _episode_bounds(episode_ids: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Start row and length of each run of equal episode ids (episodes are stored contiguously)."""
    _, lengths = torch.unique_consecutive(episode_ids, return_counts=True)
    starts = torch.cumsum(lengths, 0) - lengths
    return starts, lengths


def _window_table(starts: torch.Tensor, lengths: torch.Tensor, n_before: int, n_after: int) -> TensorDict:
    # One padded run per episode, built without a Python loop over steps.
    padded = lengths + n_before + n_after
    ep = torch.repeat_interleave(torch.arange(lengths.numel()), padded)
    offsets = torch.cumsum(padded, 0) - padded
    t = torch.arange(int(padded.sum())) - torch.repeat_interleave(offsets, padded) - n_before
    length = torch.repeat_interleave(lengths, padded)
    src = torch.repeat_interleave(starts, padded) + t.clamp(min=0).minimum(length - 1)
    return TensorDict({EPISODE: ep, _SRC: src, _PAD_AFTER: t >= length}, batch_size=[ep.numel()])


def _moments(x: torch.Tensor) -> dict[str, torch.Tensor]:
    x = x.to(torch.float64)
    return {"count": torch.tensor(x.shape[0], dtype=torch.float64), "sum": x.sum(0),
            "sumsq": (x * x).sum(0), "min": x.amin(0), "max": x.amax(0)}


def _stats_from_moments(moments: Sequence[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    n = sum(m["count"] for m in moments)
    mean = sum(m["sum"] for m in moments) / n
    var = (sum(m["sumsq"] for m in moments) / n - mean * mean).clamp(min=0)
    return {
        "min": torch.stack([m["min"] for m in moments]).amin(0).float(),
        "max": torch.stack([m["max"] for m in moments]).amax(0).float(),
        "mean": mean.float(),
        "std": var.sqrt().float(),
    }


class DemoDataset:
    """Windows of one skill's demonstrations, sampled through a TorchRL replay buffer.

    Args:
        root: demo root (the ``out`` of :func:`~ppl_rl.data.collect.collect_demos`).
        skill: skill name; the folder is ``<root>/<suite>/<skill>``.
        n_obs_steps: observation history length. Defaults to 2.
        horizon: action chunk length. Defaults to 16.
        text_encoder: optional object with ``.embed(list[str]) -> Tensor[N, Dt]``; the
            instruction is embedded once here and attached to every sample as ``TEXT_EMBEDDING``.
        device: device of the samples. Defaults to ``"cpu"``.
        suite: suite name (the folder level above the skill). Defaults to ``"tabletop"``.
        seed: seed of the sampling generator; ``None`` draws one from torch's global generator
            (so a globally seeded program stays reproducible).
        with_image: also return ``IMAGE_HISTORY`` ``[B, n_obs_steps, 3, H, W]`` (uint8). Defaults
            to False.
        verify: check the arrays' sha256 against ``meta.json`` when opening. Defaults to True.
        pad_action: ``"hold"`` (zero motion, gripper kept; default) or ``"repeat"`` (repeat the
            last action) for action steps past the end of an episode.
        with_flow: return ``FLOW`` (read from the memory map per batch). Defaults to True;
            False for policies that do not read it.
        action_label: ``"executed"`` (default; the noisy actions the expert executed) or
            ``"clean"`` (its intended actions before the noise, DART-style; the demos must store
            ``EXPERT_ACTION``). Statistics are computed over the chosen labels.
        state_dims: the stored state's dimensions to keep, in order (e.g. the suite's
            ``proprio_dims`` for a policy without privileged object state); ``STATE``,
            ``STATE_HISTORY`` and the statistics then hold only those. ``None`` (default): all.

    Raises:
        DemoDatasetError: the folder is missing, incomplete, corrupted or of another format.

    Example:
        >>> ds = DemoDataset("runs/demos", "grasp_cube", n_obs_steps=2, horizon=16, seed=0)  # doctest: +SKIP
        >>> batch = ds.sample(64)  # doctest: +SKIP
        >>> batch[STATE_HISTORY].shape, batch[ACTION].shape  # doctest: +SKIP
        (torch.Size([64, 2, S]), torch.Size([64, 16, 4]))
    """

    def __init__(
        self,
        root: str | os.PathLike,
        skill: str,
        n_obs_steps: int = 2,
        horizon: int = 16,
        text_encoder: Any = None,
        device: str | torch.device = "cpu",
        suite: str = "tabletop",
        seed: int | None = None,
        with_image: bool = False,
        verify: bool = True,
        pad_action: str = "hold",
        with_flow: bool = True,
        action_label: str = "executed",
        state_dims: Sequence[int] | None = None,
    ):
        data, meta = open_demo_folder(skill_dir(root, suite, skill), verify=verify)
        self.path: Path | None = skill_dir(root, suite, skill)
        self._setup(data, meta, n_obs_steps, horizon, text_encoder, device, seed, with_image, pad_action,
                    with_flow=with_flow, action_label=action_label, state_dims=state_dims)

    @classmethod
    def from_folder(cls, path: str | os.PathLike, **kwargs) -> DemoDataset:
        """Open a skill folder given by its path (same keyword arguments as the constructor)."""
        verify = kwargs.pop("verify", True)
        data, meta = open_demo_folder(path, verify=verify)
        self = cls.__new__(cls)
        self.path = Path(path)
        self._setup(data, meta, **_setup_kwargs(kwargs))
        return self

    @classmethod
    def from_tensordict(cls, data: TensorDictBase, meta: dict[str, Any], **kwargs) -> DemoDataset:
        """Build a dataset over steps already in memory (laid out as in a skill folder)."""
        self = cls.__new__(cls)
        self.path = None
        self._setup(data, dict(meta), **_setup_kwargs(kwargs))
        return self

    def _setup(self, data, meta, n_obs_steps=2, horizon=16, text_encoder=None, device="cpu", seed=None,
               with_image=False, pad_action="hold", text_embedding=None, with_flow=True, action_label="executed",
               state_dims=None):
        if n_obs_steps < 1 or horizon < 1:
            raise ValueError(f"DemoDataset: n_obs_steps and horizon must be >= 1, got {n_obs_steps}, {horizon}")
        if pad_action not in PAD_ACTIONS:
            raise ValueError(f"DemoDataset: unknown pad_action {pad_action!r}; valid: {PAD_ACTIONS}")
        if action_label not in ACTION_LABELS:
            raise ValueError(f"DemoDataset: unknown action_label {action_label!r}; valid: {list(ACTION_LABELS)}")
        label_key = ACTION_LABELS[action_label]
        if label_key not in data.keys(True, True):
            where = getattr(self, "path", None) or "the given data"
            raise DemoDatasetError(f"DemoDataset: action_label={action_label!r} needs {label_key!r}, which the demos "
                                   f"at {where} do not store (collected before it existed); collect them again")
        if (with_flow or with_image) and IMAGE not in data.keys(True, True):
            where = getattr(self, "path", None) or "the given data"
            wanted = " and ".join(n for n, on in (("the flow", with_flow), ("images", with_image)) if on)
            raise DemoDatasetError(f"DemoDataset: the demos at {where} are state-only (no images, no flow; e.g. "
                                   f"imported from a low-dim HDF5 file) and {wanted} were asked for; train a "
                                   f"policy that reads the state only (e.g. method=ppl_text, policy.use_image=false)")
        self.action_label = action_label
        self.data = data
        self.meta = meta
        self.skill: str = meta.get("skill", "")
        self.instruction: str = meta.get("instruction", "")
        self.n_obs_steps = int(n_obs_steps)
        self.horizon = int(horizon)
        self.slice_len = self.n_obs_steps + self.horizon - 1
        self.device = torch.device(device)
        self.with_image = with_image
        self.with_flow = bool(with_flow)
        self.pad_action = pad_action
        # Small columns are read into memory once: every batch touches them. Images and flow
        # stay memory-mapped and are read per batch.
        self._state = _plain(data.get(STATE))
        self.state_dims = None if state_dims is None else [int(i) for i in state_dims]
        if self.state_dims is not None:
            full = self._state.shape[-1]
            if not self.state_dims or min(self.state_dims) < 0 or max(self.state_dims) >= full:
                raise ValueError(f"DemoDataset: state_dims must index the stored state [{full}], "
                                 f"got {self.state_dims}")
            self._state = self._state[:, self.state_dims].contiguous()
        self._action = _plain(data.get(label_key))
        self._skill_id = _plain(data.get(SKILL_ID))
        self._step = _plain(data.get(STEP))
        self._episode = _plain(data.get(EPISODE))
        # Plain-Tensor views (no copy) of the large memory-mapped columns: indexing the
        # MemoryMappedTensor subclass goes through its Python __getitem__ on every batch.
        self._flow = _view(data.get(FLOW)) if FLOW in data.keys(True, True) else None
        self._image = _view(data.get(IMAGE)) if IMAGE in data.keys(True, True) else None
        #: Every stored frame through a frozen image encoder (:meth:`cache_image_features`).
        self._image_features: torch.Tensor | None = None
        starts, lengths = _episode_bounds(self._episode)
        self.episode_starts, self.episode_lengths = starts, lengths
        self._stats: dict | None = None
        if text_embedding is not None:
            self.text_embedding = text_embedding
        elif text_encoder is not None:
            with torch.no_grad():
                emb = text_encoder.embed([self.instruction])
            if emb.ndim != 2 or emb.shape[0] != 1:
                raise ValueError(f"text_encoder.embed([str]) must return [1, Dt], got {tuple(emb.shape)}")
            self.text_embedding = emb[0].detach().float().cpu()
        else:
            self.text_embedding = None
        if seed is None:
            seed = int(torch.randint(0, 2**62, (1,)).item())
        self.seed = int(seed)
        self.generator = torch.Generator().manual_seed(self.seed)
        table = _window_table(starts, lengths, self.n_obs_steps - 1, self.horizon - 1)
        self.replay_buffer = ReplayBuffer(
            storage=TensorStorage(table),
            sampler=SliceSampler(
                slice_len=self.slice_len, traj_key=EPISODE, cache_values=True, strict_length=True,
                truncated_key=None, init_key=None,
            ),
            transform=self._gather,
            generator=self.generator,
        )

    # ---------------------------------------------------------------- properties
    @property
    def n_episodes(self) -> int:
        return int(self.episode_lengths.numel())

    @property
    def n_steps(self) -> int:
        return int(self._state.shape[0])

    @property
    def state_dim(self) -> int:
        return int(self._state.shape[-1])

    @property
    def action_dim(self) -> int:
        return int(self._action.shape[-1])

    @property
    def image_size(self) -> int | None:
        """Side of the stored images; ``None`` for a state-only folder."""
        return None if self._image is None else int(self._image.shape[-1])

    def __len__(self) -> int:
        # One window per stored step (every step can be the last observation step).
        return self.n_steps

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(skill={self.skill!r}, episodes={self.n_episodes}, steps={self.n_steps}, "
                f"n_obs_steps={self.n_obs_steps}, horizon={self.horizon})")

    # ---------------------------------------------------------------- sampling
    def sample(self, batch_size: int) -> TensorDict:
        """Draw ``batch_size`` windows.

        Returns:
            TensorDict ``[B]`` with ``STATE_HISTORY`` ``[B, n_obs, S]``, ``STATE`` ``[B, S]``,
            ``FLOW`` float32 ``[B, 2, H, W]`` (last observation step), ``ACTION``
            ``[B, horizon, A]``, ``ACTION_IS_PAD`` bool ``[B, horizon]``, ``SKILL_ID`` ``[B]``,
            ``EPISODE``/``STEP`` ``[B]`` (of the last observation step), optional ``IMAGE_HISTORY``
            ``[B, n_obs, 3, H, W]`` and ``TEXT_EMBEDDING`` ``[B, Dt]``.
        """
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        return self.replay_buffer.sample(batch_size * self.slice_len)

    def _gather(self, rows: TensorDictBase) -> TensorDict:
        # rows: flat [B * slice_len] pointers, contiguous per window (SliceSampler's layout).
        src = rows.get(_SRC).reshape(-1, self.slice_len)
        pad_after = rows.get(_PAD_AFTER).reshape(-1, self.slice_len)
        b, n = src.shape[0], self.n_obs_steps
        obs_idx = src[:, :n]
        last = src[:, n - 1]
        act_idx = src[:, n - 1:]
        action = self._action[act_idx]
        is_pad = pad_after[:, n - 1:]
        # "repeat" needs nothing: the clamped pointers already repeat the last action.
        if self.pad_action == "hold" and is_pad.any():
            hold = torch.zeros_like(action)
            hold[..., -1] = action[..., -1]
            action = torch.where(is_pad.unsqueeze(-1), hold, action)
        out = {
            STATE_HISTORY: self._state[obs_idx],
            STATE: self._state[last],
            ACTION: action,
            ACTION_IS_PAD: is_pad,
            SKILL_ID: self._skill_id[last],
            EPISODE: self._episode[last],
            STEP: self._step[last],
        }
        if self.with_flow:
            # Memory-mapped and 16 kB a window at 64 px: read only for policies that use it.
            out[FLOW] = self._flow[last].float()
        if self.with_image and self._image_features is not None:
            out[IMAGE_FEATURES] = self._image_features[obs_idx]
        elif self.with_image:
            out[IMAGE_HISTORY] = self._image[obs_idx]
        if self.text_embedding is not None:
            out[TEXT_EMBEDDING] = self.text_embedding.expand(b, -1)
        td = TensorDict(out, batch_size=[b])
        return td if self.device.type == "cpu" else td.to(self.device)

    @torch.no_grad()
    def cache_image_features(self, encoder: torch.nn.Module, batch_size: int = 256, progress: bool = False) -> int:
        """Runs every stored frame through ``encoder`` once; batches then hold
        :data:`~ppl_rl.keys.IMAGE_FEATURES` ``[B, n_obs, D]`` in place of ``IMAGE_HISTORY``.

        For a training stage that trains nothing of the image encoder (its parameters frozen, and
        the encoder a per-frame function with no dropout, as
        :class:`~ppl_rl.modules.encoders.ImageEncoder` is; it runs in eval mode here, so a
        training-mode augmentation is not applied): each window's features are then what the
        encoder computes on its frames in eval mode, but every frame is encoded once instead of once
        per batch that draws it. The sampled windows (the generator's draws) are unchanged.

        Returns:
            The number of frames encoded.

        Raises:
            ValueError: the dataset reads no images, or the encoder has trainable parameters.
        """
        if not self.with_image or self._image is None:
            raise ValueError(f"DemoDataset({self.skill!r}): no images read (with_image=False or none stored) "
                             "to encode")
        if any(p.requires_grad for p in encoder.parameters()):
            raise ValueError("cache_image_features: the encoder has trainable parameters; cached features "
                             "would go stale as it trains")
        device = next(encoder.parameters()).device
        was_training = encoder.training
        encoder.eval()  # the frames as stored (an encoder's training-mode augmentation off)
        chunks = []
        starts = range(0, self._image.shape[0], batch_size)
        if progress:
            from tqdm.auto import tqdm

            starts = tqdm(starts, desc=f"image features {self.skill}", leave=False)
        for i in starts:
            frames = self._image[i : i + batch_size].to(device)
            chunks.append(encoder(frames[:, None])[:, 0].float())
        encoder.train(was_training)
        self._image_features = torch.cat(chunks).to(self.device)
        return int(self._image.shape[0])

    def clear_image_features(self) -> None:
        """Back to images in every batch (:meth:`cache_image_features` undone)."""
        self._image_features = None

    def state_dict(self) -> dict[str, Any]:
        """Sampling state (the generator's), to resume a run with the same batches."""
        return {"seed": self.seed, "generator": self.generator.get_state()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict`: the next batches are those the saved run would have drawn."""
        self.generator.set_state(state["generator"])

    def reseed(self, seed: int) -> None:
        """Restart the sampling generator from ``seed``."""
        self.seed = int(seed)
        self.generator.manual_seed(self.seed)

    # ---------------------------------------------------------------- data access
    def episode(self, i: int) -> TensorDict:
        """The stored steps of episode ``i`` (in storage order), as an in-memory TensorDict."""
        if not 0 <= i < self.n_episodes:
            raise IndexError(f"episode {i} out of range [0, {self.n_episodes})")
        s, n = int(self.episode_starts[i]), int(self.episode_lengths[i])
        return self.data[s: s + n].clone()

    def moments(self) -> dict[str, dict[str, torch.Tensor]]:
        """Count, sum, sum of squares, min and max of STATE and ACTION (float64), for merging."""
        return {STATE: _moments(self._state), ACTION: _moments(self._action)}

    def stats(self) -> dict[Any, dict[str, torch.Tensor]]:
        """min/max/mean/std (population) of STATE and ACTION over the stored steps (cached)."""
        if self._stats is None:
            m = self.moments()
            self._stats = {k: _stats_from_moments([m[k]]) for k in _STAT_KEYS}
        return self._stats

    def nbytes(self) -> int:
        """Bytes held by the stored steps (on disk for a memory-mapped dataset, in RAM otherwise)."""
        return int(sum(t.numel() * t.element_size() for t in self.data.values(True, True)))


def _setup_kwargs(kwargs: dict) -> dict:
    allowed = {"n_obs_steps", "horizon", "text_encoder", "device", "seed", "with_image", "pad_action",
               "text_embedding", "with_flow", "action_label", "state_dims"}
    bad = set(kwargs) - allowed
    if bad:
        raise TypeError(f"unexpected keyword arguments {sorted(bad)}; valid: {sorted(allowed)}")
    return kwargs


def compute_stats(datasets: Sequence[DemoDataset]) -> dict[Any, dict[str, torch.Tensor]]:
    """STATE/ACTION statistics merged over several datasets (exact pooled mean and std).

    Args:
        datasets: the per-skill datasets (same state and action dims).

    Returns:
        ``{STATE: {"min", "max", "mean", "std"}, ACTION: {...}}``, as over the union of the steps.
    """
    if not datasets:
        raise ValueError("compute_stats: no dataset given")
    moments = [d.moments() for d in datasets]
    return {k: _stats_from_moments([m[k] for m in moments]) for k in _STAT_KEYS}


class MultiSkillDataset:
    """Several skills' :class:`DemoDataset`, sampled evenly (or with ``weights``) per batch.

    Used for multi-task pre-training and for experience replay (mixing the current skill with
    bounded buffers of earlier ones: pass the datasets with :meth:`from_datasets`).

    Each sample's skill is drawn with ``torch.multinomial`` from its own seeded generator, then
    each skill's windows come from that skill's dataset (seeded from the same ``seed``).

    Args:
        root: demo root.
        skills: skill names.
        weights: sampling weight per skill (normalised); ``None`` samples skills evenly.
        seed: seed for the skill draw and the per-skill samplers.
        **kwargs: passed to every :class:`DemoDataset` (``n_obs_steps``, ``horizon``,
            ``text_encoder``, ``device``, ``suite``, ``with_image``, ``verify``, ``pad_action``).

    Example:
        >>> ds = MultiSkillDataset("runs/demos", ["grasp_cube", "open_drawer"], seed=0)  # doctest: +SKIP
        >>> ds.sample(64)[SKILL_ID].bincount()  # doctest: +SKIP
    """

    def __init__(self, root: str | os.PathLike, skills: Sequence[str], weights: Sequence[float] | None = None,
                 seed: int | None = None, **kwargs):
        if not skills:
            raise ValueError("MultiSkillDataset: no skill given")
        seeds = self._seeds(seed, len(skills))
        datasets = [DemoDataset(root, s, seed=int(sd), **kwargs) for s, sd in zip(skills, seeds[1:])]
        self._init(datasets, weights, int(seeds[0]))

    @classmethod
    def from_datasets(cls, datasets: Sequence[DemoDataset], weights: Sequence[float] | None = None,
                      seed: int | None = None, reseed_datasets: bool = False) -> MultiSkillDataset:
        """Mix existing datasets (e.g. replay subsets and the current skill's dataset).

        With ``reseed_datasets``, every dataset's sampling generator is reseeded from ``seed``
        (as the constructor seeds the datasets it builds): the mix then draws the same batches
        whatever the datasets were used for before. Replay buffers shared by several phases need
        it, or a phase's batches depend on how far the previous phases advanced their generators
        (which a resumed run cannot know when it restarts at a phase boundary).
        """
        self = cls.__new__(cls)
        seeds = cls._seeds(seed, len(datasets))
        if reseed_datasets:
            if seed is None:
                raise ValueError("MultiSkillDataset.from_datasets: reseed_datasets needs a seed")
            for d, sd in zip(datasets, seeds[1:]):
                d.reseed(int(sd))
        self._init(list(datasets), weights, int(seeds[0]))
        return self

    @staticmethod
    def _seeds(seed: int | None, n: int) -> np.ndarray:
        if seed is None:
            seed = int(torch.randint(0, 2**62, (1,)).item())
        return np.random.SeedSequence(seed).generate_state(n + 1, dtype=np.uint64) >> np.uint64(1)

    def _init(self, datasets, weights, seed):
        if not datasets:
            raise ValueError("MultiSkillDataset: no dataset given")
        ref = datasets[0]
        for d in datasets[1:]:
            for attr in ("n_obs_steps", "horizon", "state_dim", "action_dim", "image_size", "with_image"):
                if getattr(d, attr) != getattr(ref, attr):
                    raise ValueError(
                        f"MultiSkillDataset: {attr} differs between skills {ref.skill!r} "
                        f"({getattr(ref, attr)}) and {d.skill!r} ({getattr(d, attr)})"
                    )
            if (d.text_embedding is None) != (ref.text_embedding is None):
                raise ValueError("MultiSkillDataset: give a text encoder to every skill or to none")
        if weights is None:
            weights = [1.0] * len(datasets)
        w = torch.as_tensor(weights, dtype=torch.float64)
        if w.shape != (len(datasets),) or (w < 0).any() or w.sum() <= 0:
            raise ValueError(f"MultiSkillDataset: weights must be {len(datasets)} non-negative numbers "
                             f"with a positive sum, got {list(weights)}")
        self.datasets = datasets
        self.weights = (w / w.sum()).float()
        self.generator = torch.Generator().manual_seed(seed)

    @property
    def skills(self) -> list[str]:
        return [d.skill for d in self.datasets]

    def __len__(self) -> int:
        return sum(len(d) for d in self.datasets)

    def sample(self, batch_size: int) -> TensorDict:
        """Draw ``batch_size`` windows across skills (same keys as :meth:`DemoDataset.sample`)."""
        choice = torch.multinomial(self.weights, batch_size, replacement=True, generator=self.generator)
        counts = torch.bincount(choice, minlength=len(self.datasets))
        parts = [d.sample(int(c)) for d, c in zip(self.datasets, counts) if c > 0]
        return torch.cat(parts, 0)

    def stats(self) -> dict[Any, dict[str, torch.Tensor]]:
        """STATE/ACTION statistics over the union of the skills' steps."""
        return compute_stats(self.datasets)

    def state_dict(self) -> dict[str, Any]:
        return {"generator": self.generator.get_state(), "datasets": [d.state_dict() for d in self.datasets]}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if len(state["datasets"]) != len(self.datasets):
            raise ValueError(f"state holds {len(state['datasets'])} datasets, this mix has {len(self.datasets)}")
        self.generator.set_state(state["generator"])
        for d, s in zip(self.datasets, state["datasets"]):
            d.load_state_dict(s)

    def nbytes(self) -> int:
        return sum(d.nbytes() for d in self.datasets)


def make_replay_subset(dataset: DemoDataset, max_episodes: int, seed: int = 0) -> DemoDataset:
    """A bounded, in-memory copy of at most ``max_episodes`` episodes of ``dataset`` (for ER).

    The episodes are chosen at random (seeded) and copied out of the memory map, so the buffer
    does not depend on the demo folder afterwards. Windows, padding, text embedding and
    ``n_obs_steps``/``horizon`` are those of ``dataset``; :meth:`DemoDataset.nbytes` reports the
    memory the copy holds.

    Args:
        dataset: the skill's dataset.
        max_episodes: episode budget of the buffer (>= 1).
        seed: seed of the episode choice and of the buffer's sampler.

    Returns:
        A :class:`DemoDataset` over the chosen episodes.
    """
    if max_episodes < 1:
        raise ValueError(f"make_replay_subset: max_episodes must be >= 1, got {max_episodes}")
    g = torch.Generator().manual_seed(seed)
    n = dataset.n_episodes
    chosen = torch.randperm(n, generator=g)[: min(max_episodes, n)].sort().values
    rows = torch.cat([torch.arange(int(dataset.episode_starts[i]),
                                   int(dataset.episode_starts[i] + dataset.episode_lengths[i])) for i in chosen])
    data = dataset.data[rows].clone()
    if isinstance(data, TensorDict):
        data = data.apply(lambda t: torch.as_tensor(t).clone())
    meta = dict(dataset.meta, n_episodes=int(chosen.numel()), n_steps=int(rows.numel()),
                replay_subset_of=str(dataset.path) if dataset.path else None,
                episodes=[int(i) for i in chosen])
    return DemoDataset.from_tensordict(
        data, meta, n_obs_steps=dataset.n_obs_steps, horizon=dataset.horizon, device=dataset.device,
        seed=int(torch.randint(0, 2**62, (1,), generator=g)), with_image=dataset.with_image,
        with_flow=dataset.with_flow, action_label=dataset.action_label, pad_action=dataset.pad_action,
        text_embedding=dataset.text_embedding, state_dims=dataset.state_dims,
    )


__all__ = [
    "DemoDataset",
    "DemoDatasetError",
    "MultiSkillDataset",
    "compute_stats",
    "make_replay_subset",
]

"""Optical flow between consecutive camera frames.

Two entry points:

* :func:`compute_flow` – a stateless function over pairs of uint8 frames (OpenCV DIS or
  Farneback), used when a demo dataset is built.
* :class:`OpticalFlowTransform` – a TorchRL :class:`~torchrl.envs.Transform` that keeps the
  previous frame of every batch element during a rollout (zero flow on reset) and, on replay-buffer
  samples, computes the flow between consecutive frames along a time dimension. With
  ``deferred=True`` it only hands the frame pair on, and :class:`DeferredFlow`, run by the actor on
  the rows that re-plan, computes the flow where a policy reads it (once per action chunk instead
  of every env step).

The RAFT backend (:class:`RaftFlow`) needs the optional ``torchvision`` dependency
(``pip install ppl_rl[raft]``); it is imported when the estimator is built, never at import time.
"""

from __future__ import annotations

import concurrent.futures
import functools
import os
import threading
from collections.abc import Callable, Sequence
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Binary, Composite, Unbounded
from torchrl.envs import Transform
from torchrl.envs.transforms.utils import _get_reset

from ppl_rl.keys import FLOW, IMAGE

FLOW_BACKENDS = ("dis", "farneback", "raft")
#: Backends :func:`compute_flow` runs without a model object.
_STATELESS_BACKENDS = ("dis", "farneback")

# DIS objects are cheap to build (about 15 us) but keep internal buffers; one per process is enough.
_DIS_CACHE = threading.local()
#: Frame pairs from which a batch is split over threads (OpenCV releases the GIL in ``calc``).
_PARALLEL_PAIRS = 8
_POOL: concurrent.futures.ThreadPoolExecutor | None = None


def _dis() -> cv2.DISOpticalFlow:
    # The ultrafast preset recovers a 3 px shift on a 64x64 textured square to 1e-3 px at about
    # 1600 pairs/s on one core; the "medium" preset was less accurate at this resolution.
    # One instance per thread: a DIS object holds its working buffers.
    if not hasattr(_DIS_CACHE, "dis"):
        _DIS_CACHE.dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST)
    return _DIS_CACHE.dis


def _pool() -> concurrent.futures.ThreadPoolExecutor:
    global _POOL
    if _POOL is None:
        _POOL = concurrent.futures.ThreadPoolExecutor(max_workers=max(1, min(os.cpu_count() or 1, 4)),
                                                      thread_name_prefix="ppl_rl_flow")
    return _POOL


def _to_gray(frames: np.ndarray) -> np.ndarray:
    """uint8 ``[N, 3, H, W]`` RGB -> uint8 ``[N, H, W]`` luma (ITU-R 601 weights, as OpenCV).

    Integer arithmetic over the whole batch at once: about 4x faster per frame than
    ``cv2.cvtColor`` on channel-first frames, which needs a transposed copy of each one.
    """
    x = frames.astype(np.uint16)
    return ((x[:, 0] * 77 + x[:, 1] * 150 + x[:, 2] * 29 + 128) >> 8).astype(np.uint8)


def _check_pair(prev: torch.Tensor, cur: torch.Tensor, who: str) -> None:
    if (
        prev.shape != cur.shape
        or prev.ndim < 3
        or prev.shape[-3] != 3
        or prev.dtype != torch.uint8
        or cur.dtype != torch.uint8
    ):
        raise ValueError(
            f"{who} expects two uint8 tensors [..., 3, H, W] of one shape, "
            f"got {tuple(prev.shape)} {prev.dtype} and {tuple(cur.shape)} {cur.dtype}"
        )


def compute_flow(prev: torch.Tensor, cur: torch.Tensor, backend: str = "dis") -> torch.Tensor:
    """Dense optical flow from ``prev`` to ``cur``.

    Args:
        prev: uint8 frames ``[..., 3, H, W]``.
        cur: uint8 frames of the same shape.
        backend: ``"dis"`` (OpenCV DIS, default) or ``"farneback"``. RAFT needs a model
            object: use :class:`RaftFlow` (or ``OpticalFlowTransform(backend="raft")``).

    Returns:
        float32 flow ``[..., 2, H, W]`` (dx, dy in pixels), on the device of ``prev``.

    Example:
        >>> import torch
        >>> a = torch.zeros(3, 64, 64, dtype=torch.uint8)
        >>> compute_flow(a, a).shape
        torch.Size([2, 64, 64])
    """
    if backend == "raft":
        raise ValueError(
            "compute_flow: the 'raft' backend needs a model; build RaftFlow(weights=...) and call it "
            "on the frames, or use OpticalFlowTransform(backend='raft')"
        )
    if backend not in _STATELESS_BACKENDS:
        raise ValueError(f"compute_flow: unknown backend {backend!r}; valid: {FLOW_BACKENDS}")
    _check_pair(prev, cur, "compute_flow")
    lead = prev.shape[:-3]
    h, w = prev.shape[-2:]
    p = _to_gray(prev.reshape(-1, 3, h, w).cpu().numpy())
    c = _to_gray(cur.reshape(-1, 3, h, w).cpu().numpy())
    out = np.empty((p.shape[0], 2, h, w), dtype=np.float32)

    def pairs(rows: range) -> None:
        dis = _dis() if backend == "dis" else None
        for i in rows:
            if dis is not None:
                f = dis.calc(p[i], c[i], None)
            else:
                f = cv2.calcOpticalFlowFarneback(p[i], c[i], None, 0.5, 3, 9, 3, 5, 1.1, 0)
            out[i] = f.transpose(2, 0, 1)

    n = p.shape[0]
    workers = _pool()._max_workers if n >= _PARALLEL_PAIRS else 1
    if workers > 1:
        # Each pair is computed alone, so the split changes no result (batched evaluation).
        bounds = np.linspace(0, n, workers + 1).astype(int)
        list(_pool().map(pairs, [range(a, b) for a, b in zip(bounds[:-1], bounds[1:])]))
    else:
        pairs(range(n))
    return torch.from_numpy(out).reshape(*lead, 2, h, w).to(prev.device)


class RaftFlow(torch.nn.Module):
    """Optical flow with torchvision's RAFT (``raft_small``).

    RAFT refuses inputs below 128x128, so frames are bilinearly upsampled to at least
    ``min_size`` (rounded up to a multiple of 8) and the predicted flow is resized back and
    scaled by the resize factors, so it is expressed in pixels of the original frames.

    Args:
        weights: path to a local ``state_dict`` file for ``raft_small``, or ``None`` for random
            weights (tests only: torchvision's pretrained weights download at run time, which
            offline machines cannot do). Default ``None``.
        num_flow_updates: RAFT refinement iterations. Default 6.
        min_size: smallest side fed to RAFT. Default 128.

    Raises:
        ImportError: torchvision is not installed (``pip install ppl_rl[raft]``).

    Example:
        >>> raft = RaftFlow(weights=None)  # doctest: +SKIP
        >>> raft(prev_uint8, cur_uint8).shape  # doctest: +SKIP
    """

    def __init__(
        self, weights: str | Path | None = None, num_flow_updates: int = 6, min_size: int = 128
    ) -> None:
        super().__init__()
        try:
            from torchvision.models.optical_flow import raft_small
        except Exception as err:  # torchvision missing, or built for another torch
            raise ImportError(
                "The 'raft' flow backend needs torchvision (a build matching your torch): "
                "pip install ppl_rl[raft]"
            ) from err
        self.model = raft_small(weights=None, progress=False)
        if weights is not None:
            path = Path(weights)
            if not path.is_file():
                raise FileNotFoundError(f"RaftFlow: weights file {str(path)!r} does not exist")
            self.model.load_state_dict(torch.load(path, map_location="cpu", weights_only=True))
        self.model.eval()
        for p in self.model.parameters():
            p.requires_grad_(False)
        self.num_flow_updates = int(num_flow_updates)
        self.min_size = int(min_size)

    def train(self, mode: bool = True) -> RaftFlow:
        # A frozen flow estimator: keep eval mode whatever the surrounding module does.
        super().train(False)
        return self

    @torch.no_grad()
    def forward(self, prev: torch.Tensor, cur: torch.Tensor) -> torch.Tensor:
        """Flow from ``prev`` to ``cur`` (uint8 ``[..., 3, H, W]``) -> float32 ``[..., 2, H, W]``."""
        _check_pair(prev, cur, "RaftFlow")
        lead, (h, w) = prev.shape[:-3], prev.shape[-2:]
        # RAFT needs both sides >= 128 and divisible by 8.
        th = max(self.min_size, -(-h // 8) * 8)
        tw = max(self.min_size, -(-w // 8) * 8)
        device = next(self.model.parameters()).device

        def prep(x: torch.Tensor) -> torch.Tensor:
            x = x.reshape(-1, 3, h, w).to(device=device, dtype=torch.float32) / 127.5 - 1.0
            if (th, tw) != (h, w):
                x = F.interpolate(x, size=(th, tw), mode="bilinear", align_corners=False)
            return x

        flow = self.model(prep(prev), prep(cur), num_flow_updates=self.num_flow_updates)[-1]
        if (th, tw) != (h, w):
            flow = F.interpolate(flow, size=(h, w), mode="bilinear", align_corners=False)
            scale = torch.tensor([w / tw, h / th], dtype=flow.dtype, device=flow.device)
            flow = flow * scale.view(1, 2, 1, 1)
        return flow.reshape(*lead, 2, h, w).to(prev.device)


def make_flow_estimator(
    backend: str = "dis", raft_weights: str | Path | None = None, **raft_kwargs
) -> Callable[[torch.Tensor, torch.Tensor], torch.Tensor]:
    """A callable ``(prev, cur) -> flow`` for ``backend`` (see :data:`FLOW_BACKENDS`).

    Args:
        backend: ``"dis"``, ``"farneback"`` or ``"raft"``.
        raft_weights: local weights file for RAFT (``None``: random weights).
        **raft_kwargs: passed to :class:`RaftFlow`.

    Returns:
        A function of two uint8 ``[..., 3, H, W]`` tensors returning float32 ``[..., 2, H, W]``.
    """
    if backend not in FLOW_BACKENDS:
        raise ValueError(f"unknown flow backend {backend!r}; valid: {FLOW_BACKENDS}")
    if backend == "raft":
        return RaftFlow(weights=raft_weights, **raft_kwargs)
    # A partial, not a lambda, so the transform pickles (ParallelEnv workers).
    return functools.partial(compute_flow, backend=backend)


def deferred_flow_keys(flow_key: NestedKey) -> tuple[NestedKey, NestedKey]:
    """The keys a deferred :class:`OpticalFlowTransform` writes in place of ``flow_key``.

    ``(<flow_key>_prev_frame, <flow_key>_is_zero)``: the frame the flow starts from (uint8
    ``[..., 3, H, W]``) and whether the flow is zero there (bool ``[..., 1]``: an episode's first
    step, or a step taken without a reset).
    """
    key = (flow_key,) if isinstance(flow_key, str) else tuple(flow_key)
    return (*key[:-1], f"{key[-1]}_prev_frame"), (*key[:-1], f"{key[-1]}_is_zero")


class OpticalFlowTransform(Transform):
    """Optical flow from the previous camera frame to the current one.

    In an environment (``TransformedEnv``) the transform keeps the previous frame of every batch
    element: on reset the flow is zero (and the reset frame becomes the previous frame, for the
    elements being reset only); on each step the flow is computed from the stored frame to the
    new one. On data that already holds whole sequences (replay-buffer samples, stored
    trajectories) use :meth:`forward`: there the image entry must carry a time dimension,
    ``[..., T, 3, H, W]``, and the flow at step ``t`` is from frame ``t-1`` to frame ``t``, with
    zeros at ``t = 0`` (as after a reset). If ``episode_key`` is given and present with the same
    leading shape ``[..., T]``, the flow is also zero where the episode changes between ``t-1``
    and ``t``. A :class:`~torchrl.data.SliceSampler` returns windows flattened to
    ``[n_slices * slice_len]``: reshape such a sample to ``[n_slices, slice_len]`` first.

    Args:
        in_keys: image keys, uint8 ``[..., 3, H, W]``. Default ``[IMAGE]``.
        out_keys: flow keys, float32 ``[..., 2, H, W]``. Default ``[FLOW]``.
        backend: ``"dis"`` (default), ``"farneback"`` or ``"raft"``.
        raft_weights: local weights file for RAFT; ``None`` gives random weights (tests).
        episode_key: optional key of episode ids used by :meth:`forward`. Default ``None``.
        reset_key: reset key of the parent env; inferred from the parent when ``None``.
        deferred: in an env, write the flow's frame pair instead of the flow: the previous frame
            and a zero-flow flag under :func:`deferred_flow_keys` of each out key (the current
            frame is the in key itself). :class:`DeferredFlow` then computes the same flow, bit for
            bit, where a policy reads it. A policy that plans a chunk of actions reads it once per
            chunk, so the env step no longer pays for the flow of the steps in between. The
            offline path (:meth:`forward`) is unchanged. Defaults to False.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> t = OpticalFlowTransform()
        >>> td = TensorDict({IMAGE: torch.zeros(5, 3, 64, 64, dtype=torch.uint8)})  # [T=5]
        >>> t(td)[FLOW].shape
        torch.Size([5, 2, 64, 64])
    """

    def __init__(
        self,
        in_keys: Sequence[NestedKey] | None = None,
        out_keys: Sequence[NestedKey] | None = None,
        backend: str = "dis",
        raft_weights: str | Path | None = None,
        episode_key: NestedKey | None = None,
        reset_key: NestedKey | None = None,
        deferred: bool = False,
    ) -> None:
        in_keys = [IMAGE] if in_keys is None else list(in_keys)
        out_keys = [FLOW] if out_keys is None else list(out_keys)
        if len(in_keys) != len(out_keys):
            raise ValueError(
                f"OpticalFlowTransform: in_keys {in_keys} and out_keys {out_keys} differ in length"
            )
        #: The flow's keys, one per in key (the out keys, unless deferred: then TorchRL's out keys
        #: are the pairs' keys, what the env writes).
        self.flow_keys = list(out_keys)
        if deferred:
            out_keys = [k for flow_key in out_keys for k in deferred_flow_keys(flow_key)]
        super().__init__(in_keys=in_keys, out_keys=out_keys)
        self.backend = backend
        self.estimator = make_flow_estimator(backend, raft_weights=raft_weights)
        self.episode_key = episode_key
        self._reset_key = reset_key
        self.deferred = bool(deferred)
        # Per in_key: last frame and last flow, shaped like the env batch (not buffers: they are
        # rollout state, not model state, and must not land in checkpoints). Deferred, the last
        # flow is its frame pair: (previous frame, zero flag) of the last step.
        self._prev: dict[NestedKey, torch.Tensor] = {}
        self._last_flow: dict[NestedKey, torch.Tensor | tuple[torch.Tensor, torch.Tensor]] = {}

    def _write(self, td: TensorDictBase, out_key: NestedKey, flow) -> None:
        if self.deferred:
            prev_key, zero_key = deferred_flow_keys(out_key)
            td.set(prev_key, flow[0].clone())
            td.set(zero_key, flow[1].clone())
        else:
            td.set(out_key, flow.clone())

    def _zero_flow(self, image: torch.Tensor):
        if self.deferred:  # the pair (frame, frame) flagged zero
            return image.clone(), torch.ones(*image.shape[:-3], 1, dtype=torch.bool, device=image.device)
        return torch.zeros(*image.shape[:-3], 2, *image.shape[-2:], device=image.device)

    # ------------------------------------------------------------------ env path
    @property
    def reset_key(self) -> NestedKey:
        if self._reset_key is not None:
            return self._reset_key
        parent = self.parent
        if parent is not None and len(parent.reset_keys) == 1:
            return parent.reset_keys[0]
        return "_reset"

    def _flow(self, prev: torch.Tensor, cur: torch.Tensor) -> torch.Tensor:
        return self.estimator(prev, cur)

    def _check_image(self, key: NestedKey, image: torch.Tensor) -> None:
        if image.dtype != torch.uint8 or image.ndim < 3 or image.shape[-3] != 3:
            raise ValueError(
                f"OpticalFlowTransform: {key!r} must be uint8 [..., 3, H, W], "
                f"got {tuple(image.shape)} {image.dtype}"
            )

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        if tensordict is None:
            tensordict = tensordict_reset.empty()
        reset = _get_reset(self.reset_key, tensordict)
        for in_key, out_key in zip(self.in_keys, self.flow_keys, strict=True):
            image = tensordict_reset.get(in_key, None)
            if image is None:
                if self.missing_tolerance:
                    continue
                raise KeyError(f"{type(self).__name__}: {in_key!r} not found in the reset tensordict")
            self._check_image(in_key, image)
            prev, last = self._prev.get(in_key), self._last_flow.get(in_key)
            if prev is None or prev.shape != image.shape or bool(reset.all()):
                self._prev[in_key] = image.clone()
                flow = self._zero_flow(image)
            else:
                # Partial reset of a batched env: only the reset elements restart.
                prev = prev.clone()
                prev[reset] = image[reset]
                self._prev[in_key] = prev
                if self.deferred:  # the others keep their last pair (so the same flow)
                    frame, zero = last[0].clone(), last[1].clone()
                    frame[reset], zero[reset] = image[reset], True
                    flow = (frame, zero)
                else:
                    flow = last.clone()
                    flow[reset] = 0.0
            self._last_flow[in_key] = flow
            self._write(tensordict_reset, out_key, flow)
        return tensordict_reset

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        for in_key, out_key in zip(self.in_keys, self.flow_keys, strict=True):
            image = next_tensordict.get(in_key, None)
            if image is None:
                if self.missing_tolerance:
                    continue
                raise KeyError(f"{type(self).__name__}: {in_key!r} not found in {next_tensordict}")
            self._check_image(in_key, image)
            prev = self._prev.get(in_key)
            if prev is None or prev.shape != image.shape:
                # Stepped without a reset (or the batch changed): nothing to compare with yet.
                flow = self._zero_flow(image)
            elif self.deferred:
                flow = (prev, torch.zeros(*image.shape[:-3], 1, dtype=torch.bool, device=image.device))
            else:
                flow = self._flow(prev, image)
            self._prev[in_key] = image.clone()
            self._last_flow[in_key] = flow
            self._write(next_tensordict, out_key, flow)
        return next_tensordict

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        for in_key, out_key in zip(self.in_keys, self.flow_keys, strict=True):
            try:
                spec = observation_spec[in_key]
            except KeyError as err:
                raise KeyError(
                    f"{type(self).__name__}: {in_key!r} is not in the observation spec "
                    f"(keys: {list(observation_spec.keys(True, True))})"
                ) from err
            shape = spec.shape
            if len(shape) < 3 or shape[-3] != 3:
                raise ValueError(
                    f"{type(self).__name__}: spec of {in_key!r} must be [..., 3, H, W], got {tuple(shape)}"
                )
            if self.deferred:
                prev_key, zero_key = deferred_flow_keys(out_key)
                observation_spec[prev_key] = spec.clone()
                observation_spec[zero_key] = Binary(n=1, shape=torch.Size([*shape[:-3], 1]), dtype=torch.bool,
                                                    device=spec.device)
            else:
                observation_spec[out_key] = Unbounded(
                    shape=torch.Size([*shape[:-3], 2, *shape[-2:]]), dtype=torch.float32, device=spec.device
                )
        return observation_spec

    # ------------------------------------------------------------------ offline path
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Flow along the time dimension of sequence data (see the class docstring).

        Args:
            tensordict: holds each in_key as uint8 ``[..., T, 3, H, W]`` (``T >= 1``).

        Returns:
            The same tensordict with each out_key set to float32 ``[..., T, 2, H, W]``.
        """
        for in_key, out_key in zip(self.in_keys, self.flow_keys, strict=True):
            frames = tensordict.get(in_key, None)
            if frames is None:
                if self.missing_tolerance:
                    continue
                raise KeyError(f"{type(self).__name__}: {in_key!r} not found in {tensordict}")
            self._check_image(in_key, frames)
            if frames.ndim < 4:
                raise ValueError(
                    f"{type(self).__name__}.forward: {in_key!r} needs a time dimension "
                    f"[..., T, 3, H, W], got {tuple(frames.shape)}; inside an env the transform "
                    "tracks the previous frame itself"
                )
            flow = torch.zeros(*frames.shape[:-3], 2, *frames.shape[-2:], device=frames.device)
            if frames.shape[-4] > 1:
                flow[..., 1:, :, :, :] = self._flow(frames[..., :-1, :, :, :], frames[..., 1:, :, :, :])
            if self.episode_key is not None and self.episode_key in tensordict.keys(True):
                episode = tensordict.get(self.episode_key)
                episode = (
                    episode.reshape(frames.shape[:-3])
                    if episode.numel() == frames[..., 0, 0, 0].numel()
                    else None
                )
                if episode is None:
                    raise ValueError(
                        f"{type(self).__name__}.forward: {self.episode_key!r} must have shape "
                        f"{tuple(frames.shape[:-3])} (one id per frame)"
                    )
                boundary = torch.zeros_like(episode, dtype=torch.bool)
                boundary[..., 1:] = episode[..., 1:] != episode[..., :-1]
                flow[boundary] = 0.0
            tensordict.set(out_key, flow)
        return tensordict

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(backend={self.backend!r}, in_keys={self.in_keys}, "
            f"out_keys={self.flow_keys}{', deferred=True' if self.deferred else ''})"
        )


class DeferredFlow(TensorDictModuleBase):
    """The flow of a deferred :class:`OpticalFlowTransform`, computed where it is read.

    Reads the current frame (``image_key``) and the pair keys of :func:`deferred_flow_keys`
    (``flow_key``); writes ``flow_key``, float32 ``[..., 2, H, W]``: zero where the flag is set,
    the estimator's flow from the previous frame elsewhere. With the ``dis`` and ``farneback``
    backends each pair is computed alone, so the result is the eager transform's to the bit. A
    tensordict that already holds ``flow_key`` (an eager env, demonstration windows) or lacks the
    pair (nothing to compute from) passes through unchanged.

    :class:`~ppl_rl.modules.actor.ChunkDiffusionActor` runs it (``observation_module``) on the rows
    that re-plan, before the prompt module reads the flow.

    Args:
        backend: ``"dis"`` (default), ``"farneback"`` or ``"raft"`` (the env transform's).
        raft_weights: local weights file for RAFT (``None``: random weights).
        image_key: the frame key. Default :data:`~ppl_rl.keys.IMAGE`.
        flow_key: the flow key. Default :data:`~ppl_rl.keys.FLOW`.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> prev_key, zero_key = deferred_flow_keys(FLOW)
        >>> td = TensorDict({IMAGE: torch.zeros(2, 3, 8, 8, dtype=torch.uint8),
        ...                  prev_key: torch.zeros(2, 3, 8, 8, dtype=torch.uint8),
        ...                  zero_key: torch.tensor([[True], [False]])}, [2])
        >>> DeferredFlow()(td)[FLOW].shape
        torch.Size([2, 2, 8, 8])
    """

    def __init__(self, backend: str = "dis", raft_weights: str | Path | None = None,
                 image_key: NestedKey = IMAGE, flow_key: NestedKey = FLOW) -> None:
        super().__init__()
        self.backend = backend
        self.estimator = make_flow_estimator(backend, raft_weights=raft_weights)
        self.image_key, self.flow_key = image_key, flow_key
        self.prev_key, self.zero_key = deferred_flow_keys(flow_key)
        self.in_keys = [image_key, self.prev_key, self.zero_key]
        self.out_keys = [flow_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        keys = tensordict.keys(True, True)
        if self.flow_key in keys or self.prev_key not in keys:
            return tensordict
        cur, prev = tensordict.get(self.image_key), tensordict.get(self.prev_key)
        zero = tensordict.get(self.zero_key).reshape(cur.shape[:-3])
        flow = torch.zeros(*cur.shape[:-3], 2, *cur.shape[-2:], device=cur.device)
        rows = ~zero
        if bool(rows.any()):
            flow[rows] = self.estimator(prev[rows], cur[rows])
        tensordict.set(self.flow_key, flow)
        return tensordict

    def __repr__(self) -> str:
        return f"{type(self).__name__}(backend={self.backend!r}, flow_key={self.flow_key})"

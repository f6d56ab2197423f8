"""Per-key normalisation held as buffers, so the statistics travel with every checkpoint.

As in Diffusion Policy, ``min_max`` maps ``[min, max]`` affinely to ``[-1, 1]`` (dimensions whose
range is below ``range_eps`` are mapped to 0 instead of being blown up), ``mean_std`` standardises,
``identity`` leaves the data untouched. Each key stores an affine ``scale`` and ``offset``
(``y = x * scale + offset``); until :meth:`Normalizer.set_stats` is called they are NaN and any use
raises a clear error.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping, Sequence

import torch
from torch import Tensor, nn

__all__ = ["Normalizer"]

_MODES = ("min_max", "mean_std", "identity")


class Normalizer(nn.Module):
    """Normalise / unnormalise named tensors with statistics stored as buffers.

    Args:
        modes: ``{name: "min_max" | "mean_std" | "identity"}``.
        shapes: ``{name: feature shape}`` (e.g. ``{"action": [4]}``), needed to create the buffers
            before the statistics are known, so that ``load_state_dict`` works on a fresh module.
        stats: optional ``{name: dict(min=, max=, mean=, std=)}`` passed to :meth:`set_stats`.
        range_eps: ``min_max`` ranges below this are treated as constant. Defaults to 1e-4.
        std_eps: floor on the standard deviation. Defaults to 1e-6.

    Example:
        >>> norm = Normalizer({"action": "min_max"}, {"action": [2]})
        >>> norm.set_stats({"action": {"min": torch.tensor([0., -1.]), "max": torch.tensor([2., 1.])}})
        >>> norm.normalize("action", torch.tensor([[2., 0.]]))
        tensor([[1., 0.]])
    """

    def __init__(
        self,
        modes: Mapping[str, str],
        shapes: Mapping[str, Sequence[int]],
        stats: Mapping[str, Mapping[str, Tensor]] | None = None,
        range_eps: float = 1e-4,
        std_eps: float = 1e-6,
    ) -> None:
        super().__init__()
        for name, mode in modes.items():
            if mode not in _MODES:
                raise ValueError(f"unknown normalisation mode {mode!r} for {name!r}; valid: {_MODES}")
            if name not in shapes:
                raise ValueError(f"no shape given for normalised key {name!r}")
        self.modes = dict(modes)
        self.range_eps = range_eps
        self.std_eps = std_eps
        for name in self.modes:
            shape = tuple(shapes[name])
            self.register_buffer(f"{name}_scale", torch.full(shape, float("nan")))
            self.register_buffer(f"{name}_offset", torch.full(shape, float("nan")))
        if stats is not None:
            self.set_stats(stats)

    def set_stats(self, stats: Mapping[str, Mapping[str, Tensor]]) -> None:
        """Set statistics for every key of :attr:`modes` found in ``stats``.

        Args:
            stats: ``{name: dict(min=, max=, mean=, std=)}``; ``min_max`` needs ``min``/``max``,
                ``mean_std`` needs ``mean``/``std``. Extra names are ignored.
        """
        for name, mode in self.modes.items():
            if name not in stats:
                continue
            scale_buf: Tensor = getattr(self, f"{name}_scale")
            offset_buf: Tensor = getattr(self, f"{name}_offset")
            get = functools.partial(self._stat, name, stats[name], scale_buf)
            if mode == "min_max":
                lo, hi = get("min"), get("max")
                rng = hi - lo
                const = rng < self.range_eps
                scale = torch.where(const, torch.ones_like(rng), 2.0 / rng.clamp_min(self.range_eps))
                # Constant dimensions map to 0 (the centre of [-1, 1]).
                offset = torch.where(const, -lo, -1.0 - lo * scale)
            elif mode == "mean_std":
                mean, std = get("mean"), get("std")
                scale = 1.0 / std.clamp_min(self.std_eps)
                offset = -mean * scale
            else:
                scale, offset = torch.ones_like(scale_buf), torch.zeros_like(offset_buf)
            scale_buf.copy_(scale)
            offset_buf.copy_(offset)

    def _stat(self, name: str, stats: Mapping[str, Tensor], like: Tensor, field: str) -> Tensor:
        if field not in stats:
            raise KeyError(f"stats for {name!r} ({self.modes[name]}) need {field!r}, got {list(stats)}")
        value = torch.as_tensor(stats[field], dtype=like.dtype, device=like.device)
        if value.shape != like.shape:
            raise ValueError(
                f"stats[{name!r}][{field!r}] has shape {tuple(value.shape)}, expected {tuple(like.shape)}"
            )
        return value

    def is_set(self, name: str) -> bool:
        """Whether statistics for ``name`` have been set."""
        self._check_name(name)
        return not bool(torch.isnan(getattr(self, f"{name}_scale")).any())

    def _check_name(self, name: str) -> None:
        if name not in self.modes:
            raise KeyError(f"unknown normalised key {name!r}; known: {list(self.modes)}")

    def _affine(self, name: str) -> tuple[Tensor, Tensor]:
        if not self.is_set(name):
            raise RuntimeError(
                f"normalisation statistics for {name!r} are not set: call set_stats() with the "
                "dataset statistics (or load a checkpoint) before using the policy"
            )
        return getattr(self, f"{name}_scale"), getattr(self, f"{name}_offset")

    def normalize(self, name: str, x: Tensor) -> Tensor:
        """``x * scale + offset`` over the trailing feature dims of ``x``."""
        scale, offset = self._affine(name)
        return x * scale + offset

    def unnormalize(self, name: str, y: Tensor) -> Tensor:
        """Inverse of :meth:`normalize`."""
        scale, offset = self._affine(name)
        return (y - offset) / scale

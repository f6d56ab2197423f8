"""Lifelong-learning metrics over a success matrix: FWT, BWT, NBT and AUC.

One definition of every metric lives here, so that every method of the comparison is scored the
same way.

Notation (1-based in the formulas, 0-based in the code): ``K`` lifelong stages, stage ``k`` learns
skill ``k``. ``R[i][j]`` is the success rate on skill ``j`` of the model kept after stage ``i``
(the best checkpoint of stage ``i``, see below). ``c_{k,k,e}`` is the success on skill ``k`` of the
``e``-th checkpoint evaluated while learning it (``checkpoint_success``).

* **FWT** (forward transfer), two variants:

  - ``"max"`` (the PPL paper, Sec. 4 "Evaluation Metrics", following TAIL, Liu et al. 2023):
    ``F_k = max_e c_{k,k,e}``, "the maximum success rate our policy can achieve when adapting to
    a new task". Without checkpoint curves ``F_k = R[k][k]`` (the kept checkpoint is the best
    one). This is the default everywhere.
  - ``"mean"`` (LIBERO, Liu et al. 2023, "LIBERO: Benchmarking Knowledge Transfer for Lifelong
    Robot Learning", Sec. 5): ``FWT_k = 1/(L+1) sum_e c_{k,k,e}``, the mean over the ``L + 1``
    evaluated checkpoints, so that fast learning scores higher. Needs ``checkpoint_success``.

  ``FWT = 1/K sum_k F_k``.
* **BWT** (PPL paper, Eq. in Sec. 4): at stage ``k >= 2``,
  ``B_k = 1/(k-1) sum_{i<k} (S_i - F_i)`` with ``S_i = R[k][i]`` the success of the stage-``k``
  model on the earlier skill ``i`` and ``F_i`` its FWT (``"max"`` variant). ``BWT`` is the mean of
  ``B_k`` over ``k = 2..K``; with one stage it is undefined and returned as ``NaN``.
  Higher is better (``0`` means no forgetting).
* **NBT** (LIBERO, negative backward transfer):
  ``NBT_k = 1/(K-k) sum_{tau=k+1}^{K} (c_{k,k} - c_{tau,k})`` with ``c_{k,k}`` the best success on
  skill ``k`` while learning it (the ``"max"`` FWT) and ``c_{tau,k} = R[tau][k]``. ``NBT_K`` has an
  empty sum and is undefined (``NaN``); ``NBT`` is the mean over ``k = 1..K-1`` (``NaN`` for
  ``K = 1``). Lower is better (``0`` means no forgetting).
* **AUC** (LIBERO): ``AUC_k = 1/(K-k+1) (FWT_k + sum_{tau=k+1}^{K} c_{tau,k})`` and
  ``AUC = 1/K sum_k AUC_k``. LIBERO uses its ``"mean"`` FWT here; we default to the ``"max"`` FWT so
  that AUC agrees with the FWT that is reported, and take ``fwt_variant="mean"`` for LIBERO's exact
  figure.

Entries above the diagonal (skills not learned yet) are optional and may be ``NaN``; every entry on
or below the diagonal must be present, or a ``ValueError`` names the missing ``(stage, skill)``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any, Literal

import numpy as np

__all__ = ["FwtVariant", "SuccessMatrix"]

FwtVariant = Literal["max", "mean"]


def _nan_to_none(x: float) -> float | None:
    return None if x is None or (isinstance(x, float) and math.isnan(x)) else float(x)


class SuccessMatrix:
    """Success rates of a lifelong run: ``R[i][j]`` on skill ``j`` after stage ``i``.

    Args:
        skills: names of the lifelong skills in learning order; stage ``i`` learns ``skills[i]``.
        matrix: ``K x K`` success rates in ``[0, 1]`` (nested lists or an array); ``NaN``/``None``
            where not evaluated. Entries with ``i >= j`` are required.
        checkpoint_success: optional ``{skill: [c_{k,k,0}, c_{k,k,1}, ...]}``, the success on a
            skill of every checkpoint evaluated while learning it (for the FWT variants).

    Raises:
        ValueError: on a non-square matrix, a length mismatch with ``skills``, duplicate skill
            names, values outside ``[0, 1]``, missing required entries (named), or unknown skills
            in ``checkpoint_success``.

    Example:
        >>> m = SuccessMatrix(["a", "b"], [[0.8, None], [0.6, 0.9]])
        >>> round(m.fwt(), 3), round(m.bwt(), 3)
        (0.85, -0.2)
    """

    def __init__(
        self,
        skills: Sequence[str],
        matrix: Any,
        checkpoint_success: Mapping[str, Sequence[float]] | None = None,
    ) -> None:
        self.skills = [str(s) for s in skills]
        if len(set(self.skills)) != len(self.skills):
            raise ValueError(f"Duplicate skill names in {self.skills}.")
        arr = (
            np.array([[np.nan if v is None else v for v in row] for row in matrix], dtype=np.float64)
            if not isinstance(matrix, np.ndarray)
            else matrix.astype(np.float64)
        )
        k = len(self.skills)
        if arr.ndim != 2 or arr.shape != (k, k):
            raise ValueError(
                f"Success matrix must be square with one row and one column per skill: expected "
                f"shape ({k}, {k}) for skills {self.skills}, got {tuple(arr.shape)}."
            )
        if k == 0:
            raise ValueError("A success matrix needs at least one skill.")
        finite = arr[~np.isnan(arr)]
        if finite.size and (finite.min() < 0.0 or finite.max() > 1.0):
            raise ValueError(f"Success rates must lie in [0, 1]; got min {finite.min()}, max {finite.max()}.")
        missing = [
            f"(stage {i + 1} '{self.skills[i]}', skill '{self.skills[j]}')"
            for i in range(k)
            for j in range(i + 1)
            if np.isnan(arr[i, j])
        ]
        if missing:
            raise ValueError(
                "Success matrix is missing required entries (every skill must be evaluated after "
                f"its own stage and every later stage): {', '.join(missing)}."
            )
        self.matrix = arr
        self.checkpoint_success: dict[str, list[float]] = {}
        for name, values in (checkpoint_success or {}).items():
            if name not in self.skills:
                raise ValueError(f"checkpoint_success has unknown skill '{name}'; valid: {self.skills}.")
            vals = [float(v) for v in values]
            if not vals:
                raise ValueError(f"checkpoint_success['{name}'] is empty.")
            if min(vals) < 0.0 or max(vals) > 1.0:
                raise ValueError(f"checkpoint_success['{name}'] has values outside [0, 1]: {vals}.")
            self.checkpoint_success[name] = vals

    @property
    def n_stages(self) -> int:
        """Number of lifelong stages ``K``."""
        return len(self.skills)

    # --- FWT ---------------------------------------------------------------------------------
    def fwt_per_skill(self, variant: FwtVariant = "max") -> dict[str, float]:
        """Forward transfer of every skill.

        Args:
            variant: ``"max"`` (PPL/TAIL: best checkpoint, default) or ``"mean"`` (LIBERO: mean
                over the evaluated checkpoints; needs ``checkpoint_success`` for every skill).

        Returns:
            ``{skill: F_k}``.
        """
        out: dict[str, float] = {}
        for k, name in enumerate(self.skills):
            curve = self.checkpoint_success.get(name)
            if variant == "max":
                out[name] = float(max(curve)) if curve else float(self.matrix[k, k])
            elif variant == "mean":
                if not curve:
                    raise ValueError(
                        f"FWT variant 'mean' (LIBERO) needs checkpoint_success for skill '{name}'."
                    )
                out[name] = float(np.mean(curve))
            else:
                raise ValueError(f"Unknown FWT variant '{variant}'; valid: 'max', 'mean'.")
        return out

    def fwt(self, variant: FwtVariant = "max") -> float:
        """Mean forward transfer ``1/K sum_k F_k`` (see :meth:`fwt_per_skill`)."""
        return float(np.mean(list(self.fwt_per_skill(variant).values())))

    # --- BWT (paper) -------------------------------------------------------------------------
    def bwt_per_stage(self) -> dict[str, float]:
        """The paper's backward transfer ``B_k = 1/(k-1) sum_{i<k} (R[k][i] - F_i)`` for ``k >= 2``.

        Returns:
            ``{skill learned at stage k: B_k}`` for stages ``2..K`` (empty for one stage).
        """
        fwt = self.fwt_per_skill("max")
        out: dict[str, float] = {}
        for k in range(1, self.n_stages):
            diffs = [self.matrix[k, i] - fwt[self.skills[i]] for i in range(k)]
            out[self.skills[k]] = float(np.mean(diffs))
        return out

    def bwt(self) -> float:
        """Mean of :meth:`bwt_per_stage` over stages ``2..K``; ``NaN`` with a single stage."""
        per = list(self.bwt_per_stage().values())
        return float(np.mean(per)) if per else float("nan")

    # --- NBT / AUC (LIBERO) ------------------------------------------------------------------
    def nbt_per_skill(self) -> dict[str, float]:
        """LIBERO's ``NBT_k = 1/(K-k) sum_{tau>k} (c_{k,k} - R[tau][k])``; ``NaN`` for the last skill."""
        fwt = self.fwt_per_skill("max")
        big_k = self.n_stages
        out: dict[str, float] = {}
        for k, name in enumerate(self.skills):
            later = [fwt[name] - self.matrix[tau, k] for tau in range(k + 1, big_k)]
            out[name] = float(np.mean(later)) if later else float("nan")
        return out

    def nbt(self) -> float:
        """Mean of :meth:`nbt_per_skill` over skills ``1..K-1``; ``NaN`` with a single stage."""
        per = [v for v in self.nbt_per_skill().values() if not math.isnan(v)]
        return float(np.mean(per)) if per else float("nan")

    def auc_per_skill(self, fwt_variant: FwtVariant = "max") -> dict[str, float]:
        """LIBERO's ``AUC_k = 1/(K-k+1) (FWT_k + sum_{tau>k} R[tau][k])``.

        Args:
            fwt_variant: which FWT enters ``AUC_k``: ``"max"`` (default, consistent with the
                reported FWT) or ``"mean"`` (LIBERO's exact definition).
        """
        fwt = self.fwt_per_skill(fwt_variant)
        big_k = self.n_stages
        out: dict[str, float] = {}
        for k, name in enumerate(self.skills):
            later = [self.matrix[tau, k] for tau in range(k + 1, big_k)]
            out[name] = float((fwt[name] + sum(later)) / (big_k - k))
        return out

    def auc(self, fwt_variant: FwtVariant = "max") -> float:
        """Mean of :meth:`auc_per_skill` over all ``K`` skills."""
        return float(np.mean(list(self.auc_per_skill(fwt_variant).values())))

    # --- (de)serialisation -------------------------------------------------------------------
    def summary(self) -> dict[str, Any]:
        """All metrics as a JSON-ready dict (``NaN`` written as ``None``)."""
        return {
            "fwt": {"per_skill": self.fwt_per_skill("max"), "mean": self.fwt("max"), "variant": "max"},
            "bwt": {"per_stage": self.bwt_per_stage(), "mean": _nan_to_none(self.bwt())},
            "nbt": {
                "per_skill": {k: _nan_to_none(v) for k, v in self.nbt_per_skill().items()},
                "mean": _nan_to_none(self.nbt()),
            },
            "auc": {"per_skill": self.auc_per_skill("max"), "mean": self.auc("max"), "fwt_variant": "max"},
        }

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict: ``skills``, ``matrix`` (``None`` where not evaluated), ``checkpoint_success``."""
        return {
            "skills": list(self.skills),
            "matrix": [[_nan_to_none(float(v)) for v in row] for row in self.matrix],
            "checkpoint_success": {k: list(v) for k, v in self.checkpoint_success.items()},
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> SuccessMatrix:
        """Inverse of :meth:`to_dict`."""
        for key in ("skills", "matrix"):
            if key not in d:
                raise ValueError(f"SuccessMatrix dict lacks '{key}'; has {sorted(d)}.")
        return cls(d["skills"], d["matrix"], d.get("checkpoint_success") or None)

    def __repr__(self) -> str:
        return f"SuccessMatrix(skills={self.skills}, matrix={self.matrix.tolist()})"

"""Figures of a run: success-matrix heat map, FWT/BWT bars, prompt-weight heat maps, learning curves.

Every function renders with matplotlib's Agg backend (no display needed), writes a PNG
atomically (temporary file + ``os.replace``) and returns its path.
"""

from __future__ import annotations

import io
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # headless; must precede pyplot
import matplotlib.pyplot as plt
import numpy as np

from ppl_rl.fileio import atomic_write_bytes
from ppl_rl.metrics import SuccessMatrix

__all__ = [
    "plot_learning_curves",
    "plot_prompt_weights",
    "plot_study_bars",
    "plot_success_matrix",
    "plot_transfer_bars",
]


def _save(fig, path: str | os.PathLike, dpi: int = 120) -> Path:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight")
    plt.close(fig)
    return atomic_write_bytes(path, buf.getvalue())


def plot_success_matrix(
    values: SuccessMatrix | Mapping[str, Any] | Sequence[Sequence[float | None]] | np.ndarray,
    rows: Sequence[str] | None = None,
    cols: Sequence[str] | None = None,
    path: str | os.PathLike | None = None,
    title: str | None = None,
) -> Path:
    """Annotated heat map of a success matrix (rows: after a stage; columns: evaluated skill).

    Args:
        values: a ``[rows x cols]`` matrix (``None``/``NaN`` = not evaluated), a
            :class:`SuccessMatrix`, or a results entry (``success_matrix``: ``skills`` +
            ``matrix``; ``full_matrix``: ``rows``, ``cols``, ``values``).
        rows: row labels (taken from ``values`` when it carries them).
        cols: column labels (idem).
        path: PNG to write (required).
        title: figure title.

    Returns:
        The PNG's path.

    Example:
        >>> plot_success_matrix([[0.8, None], [0.6, 0.9]], ["after a", "after b"], ["a", "b"],
        ...                     "/tmp/m.png")  # doctest: +SKIP
    """
    if path is None:
        raise ValueError("plot_success_matrix needs a path.")
    if isinstance(values, SuccessMatrix):
        rows = rows or [f"after {s}" for s in values.skills]
        cols = cols or values.skills
        values = values.matrix
    elif isinstance(values, Mapping):
        if "values" in values:
            rows, cols, values = rows or values["rows"], cols or values["cols"], values["values"]
        else:
            rows = rows or [f"after {s}" for s in values["skills"]]
            cols, values = cols or values["skills"], values["matrix"]
    arr = np.array([[np.nan if v is None else v for v in row] for row in values], dtype=float)
    if rows is None or cols is None:
        raise ValueError("plot_success_matrix needs rows and cols labels for a plain matrix.")
    rows, cols = list(rows), list(cols)
    if arr.ndim != 2 or arr.shape != (len(rows), len(cols)):
        raise ValueError(f"matrix shape {arr.shape} does not match {len(rows)} rows x {len(cols)} cols.")
    fig, ax = plt.subplots(figsize=(1.6 + 0.8 * len(cols), 1.2 + 0.55 * len(rows)))
    im = ax.imshow(np.ma.masked_invalid(arr), vmin=0.0, vmax=1.0, cmap="viridis")
    for i in range(arr.shape[0]):
        for j in range(arr.shape[1]):
            v = arr[i, j]
            if math.isnan(v):
                ax.text(j, i, "–", ha="center", va="center", color="gray", fontsize=8)
            else:
                ax.text(
                    j,
                    i,
                    f"{v:.2f}",
                    ha="center",
                    va="center",
                    color="black" if v > 0.6 else "white",
                    fontsize=8,
                )
    ax.set_xticks(range(len(cols)), cols, rotation=45, ha="right", fontsize=8)
    ax.set_yticks(range(len(rows)), rows, fontsize=8)
    ax.set_xlabel("evaluated skill")
    fig.colorbar(im, ax=ax, fraction=0.046, pad=0.04, label="success")
    if title:
        ax.set_title(title)
    return _save(fig, path)


def plot_transfer_bars(results_list: Sequence[Mapping[str, Any]], path: str | os.PathLike) -> Path:
    """Grouped bars of mean FWT and BWT per method and mode (from ``results.json`` dicts).

    Runs without lifelong stages (multi-task baselines) are left out; each prompt mode of a run
    is its own group, labelled ``method (mode)``.

    Returns:
        The PNG's path.

    Raises:
        ValueError: no result has an FWT.
    """
    from ppl_rl.results import result_rows

    names, fwt, bwt = [], [], []
    for r in results_list:
        for label, lr in result_rows(r):
            f = ((lr or {}).get("fwt") or {}).get("mean")
            if f is None:
                continue
            b = ((lr or {}).get("bwt") or {}).get("mean")
            names.append(label)
            fwt.append(f)
            bwt.append(np.nan if b is None else b)
    if not names:
        raise ValueError("No result with an FWT (lifelong stages) to plot.")
    x = np.arange(len(names))
    fig, ax = plt.subplots(figsize=(1.5 + 1.1 * len(names), 3.5))
    ax.bar(x - 0.2, fwt, 0.4, label="FWT")
    ax.bar(x + 0.2, np.nan_to_num(bwt), 0.4, label="BWT")
    for xi, f, b in zip(x, fwt, bwt):
        ax.text(xi - 0.2, f, f"{f:.2f}", ha="center", va="bottom", fontsize=7)
        ax.text(
            xi + 0.2,
            0 if math.isnan(b) else b,
            "n/a" if math.isnan(b) else f"{b:.2f}",
            ha="center",
            va="bottom" if (math.isnan(b) or b >= 0) else "top",
            fontsize=7,
        )
    ax.axhline(0.0, color="black", linewidth=0.8)
    ax.set_xticks(x, names, rotation=30, ha="right")
    finite = [b for b in bwt if not math.isnan(b)]
    ax.set_ylim(min([-0.1, *[b - 0.1 for b in finite]]), 1.1)
    ax.set_ylabel("success-rate transfer")
    ax.legend()
    return _save(fig, path)


def plot_study_bars(rows: Mapping[str, tuple[Sequence[float], Sequence[float]]], path: str | os.PathLike) -> Path:
    """Mean FWT and BWT per row over seeds, with the seeds as dots and the standard deviation as bars.

    Args:
        rows: ``{label: (fwt per seed, bwt per seed)}``, e.g. ``{"ppl (scoped)": ([.2, .3], [0, 0])}``.
        path: where to write the PNG.

    Raises:
        ValueError: no rows, or a row without values.
    """
    if not rows:
        raise ValueError("plot_study_bars needs at least one row.")
    names = list(rows)
    x = np.arange(len(names))
    fig, ax = plt.subplots(figsize=(1.5 + 1.2 * len(names), 3.8))
    for offset, idx, label in ((-0.2, 0, "FWT"), (0.2, 1, "BWT")):
        for xi, name in zip(x, names):
            vals = np.asarray(rows[name][idx], dtype=float)
            if vals.size == 0:
                raise ValueError(f"plot_study_bars: row {name!r} has no {label} values.")
            mean = float(vals.mean())
            err = float(vals.std(ddof=1)) if vals.size > 1 else 0.0
            ax.bar(xi + offset, mean, 0.4, yerr=err, capsize=3, color=f"C{idx}",
                   label=label if xi == 0 else None)
            ax.plot(np.full(vals.size, xi + offset), vals, "k.", markersize=4)
            ax.text(xi + offset, mean + err + 0.01 if mean >= 0 else mean - err - 0.01, f"{mean:.2f}",
                    ha="center", va="bottom" if mean >= 0 else "top", fontsize=7)
    ax.axhline(0.0, color="black", linewidth=0.8)
    ax.set_xticks(x, [f"{n}\n({len(rows[n][0])} seed{'s' if len(rows[n][0]) > 1 else ''})" for n in names],
                  rotation=30, ha="right", fontsize=8)
    low = min(min(rows[n][1]) for n in names)
    ax.set_ylim(min(-0.1, low - 0.15), 1.1)
    ax.set_ylabel("success-rate transfer")
    ax.legend()
    return _save(fig, path)


def _check_weights(name: str, weights: Mapping[str, Any]) -> dict[str, np.ndarray]:
    out = {}
    for skill, w in weights.items():
        arr = np.asarray(w.detach().cpu() if hasattr(w, "detach") else w, dtype=float)
        if arr.ndim == 1:
            arr = arr[None]
        if arr.ndim != 2:
            raise ValueError(f"{name}['{skill}'] must be [T, M] prompt weights, got shape {arr.shape}.")
        out[skill] = arr
    if not out:
        raise ValueError(f"{name} is empty.")
    m = {a.shape[1] for a in out.values()}
    if len(m) != 1:
        raise ValueError(f"{name}: skills have different numbers of components {sorted(m)}.")
    return out


def plot_prompt_weights(
    weights_a: Mapping[str, Any],
    weights_b: Mapping[str, Any] | None,
    path: str | os.PathLike,
    labels: tuple[str, str] = ("text + flow query", "text-only query"),
    time_skill: str | None = None,
) -> Path:
    """The weight-response figure: prompt weights ``alpha`` per skill for two query variants.

    Top row: one heat map per variant, rows = skills, columns = pool components, each cell the
    weight averaged over the episode's time steps. Bottom row: for one skill (``time_skill``,
    default the first), the time x component map of each variant.

    Args:
        weights_a: ``{skill: weights [T, M]}`` for the first query variant (``T`` time steps of
            an episode, ``M`` components).
        weights_b: the same for the second variant, or ``None`` for a single-variant figure.
        path: PNG to write.
        labels: titles of the two variants.
        time_skill: the skill of the time x component panels.

    Returns:
        The PNG's path.
    """
    variants = [(labels[0], _check_weights("weights_a", weights_a))]
    if weights_b is not None:
        variants.append((labels[1], _check_weights("weights_b", weights_b)))
    skills = list(variants[0][1])
    time_skill = time_skill or skills[0]
    for label, w in variants:
        if list(w) != skills:
            raise ValueError(f"Both variants need the same skills in the same order: {skills} vs {list(w)}.")
        if time_skill not in w:
            raise ValueError(f"time_skill '{time_skill}' not among the skills {skills}.")
    n_comp = variants[0][1][skills[0]].shape[1]
    means = [np.stack([w[s].mean(axis=0) for s in skills]) for _, w in variants]
    # Each row gets its own symmetric colour scale: time-averaged weights are much smaller
    # than per-step ones and would look blank on the per-step scale.
    vmax_mean = max(float(np.abs(m).max()) for m in means) or 1.0
    vmax_time = max(float(np.abs(w[time_skill]).max()) for _, w in variants) or 1.0
    ncols = len(variants)
    fig, axes = plt.subplots(
        2,
        ncols,
        figsize=(1.0 + ncols * (2.0 + 0.18 * n_comp), 3.0 + 0.3 * len(skills)),
        squeeze=False,
        layout="constrained",
    )
    for c, ((label, w), mean) in enumerate(zip(variants, means)):
        ax = axes[0, c]
        im_mean = ax.imshow(
            mean, aspect="auto", cmap="coolwarm", vmin=-vmax_mean, vmax=vmax_mean, interpolation="nearest"
        )
        ax.set_title(f"{label}: mean over time", fontsize=9)
        ax.set_yticks(range(len(skills)), skills if c == 0 else [""] * len(skills), fontsize=7)
        ax.set_xlabel("component", fontsize=8)
        ax = axes[1, c]
        im_time = ax.imshow(
            w[time_skill],
            aspect="auto",
            cmap="coolwarm",
            vmin=-vmax_time,
            vmax=vmax_time,
            interpolation="nearest",
        )
        ax.set_title(f"{label}: {time_skill}", fontsize=9)
        ax.set_xlabel("component", fontsize=8)
        ax.set_ylabel("time step", fontsize=8)
    fig.colorbar(im_mean, ax=axes[0, :].tolist(), label="mean alpha")
    fig.colorbar(im_time, ax=axes[1, :].tolist(), label="alpha")
    return _save(fig, path)


def plot_learning_curves(
    curves: Mapping[str, tuple[Sequence[float], Sequence[float]] | Mapping[str, Sequence[float]]],
    path: str | os.PathLike,
    title: str | None = None,
) -> Path:
    """Evaluation success against training step, one line per stage (or method).

    Args:
        curves: ``{label: (steps, success)}`` or ``{label: {"steps": [...], "success": [...]}}``.
        path: PNG to write.
        title: figure title.

    Returns:
        The PNG's path.
    """
    if not curves:
        raise ValueError("plot_learning_curves needs at least one curve.")
    fig, ax = plt.subplots(figsize=(5, 3.2))
    for label, c in curves.items():
        steps, succ = (c["steps"], c["success"]) if isinstance(c, Mapping) else c
        if len(steps) != len(succ):
            raise ValueError(f"curve '{label}': {len(steps)} steps but {len(succ)} success values.")
        ax.plot(steps, succ, marker="o", markersize=3, label=str(label))
    ax.set_xlabel("training step")
    ax.set_ylabel("eval success")
    ax.set_ylim(-0.05, 1.05)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    if title:
        ax.set_title(title)
    return _save(fig, path)

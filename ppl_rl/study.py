"""Aggregation of several runs (methods x seeds) into the study's tables and figures."""

from __future__ import annotations

import json
import statistics
from collections import defaultdict
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any


def _fmt(values: Sequence[float | None]) -> str:
    vals = [v for v in values if v is not None]
    if not vals:
        return "n/a"
    if len(vals) == 1:
        return f"{vals[0]:.2f}"
    return f"{statistics.mean(vals):.2f} ± {statistics.stdev(vals):.2f}"


def _group(runs: Sequence[Mapping[str, Any]]) -> dict[str, list[Mapping[str, Any]]]:
    """Runs by row label: ``run["label"]`` when a caller set one (a variant), else the method."""
    groups: dict[str, list] = defaultdict(list)
    for r in runs:
        groups[r.get("label") or r["method"]].append(r)
    return groups


def pretrain_table(runs: Sequence[Mapping[str, Any]]) -> str:
    """Success per pre-training skill and average (mean ± std over seeds)."""
    groups = _group(runs)
    skills = runs[0]["skills"]["pretrain"]
    lines = ["| method | seeds | " + " | ".join(skills) + " | avg |", "|---|---:|" + "---:|" * (len(skills) + 1)]
    for method, rs in groups.items():
        cells = [_fmt([r["pretrain"]["success"][s] for r in rs]) for s in skills]
        lines.append(f"| {method} | {len(rs)} | " + " | ".join(cells) + f" | {_fmt([r['pretrain']['mean'] for r in rs])} |")
    return "\n".join(lines)


def lifelong_table(runs: Sequence[Mapping[str, Any]]) -> str:
    """FWT per lifelong skill and average, BWT, NBT, AUC per (method, mode)."""
    groups = _group(runs)
    skills = runs[0]["skills"]["lifelong"]
    head = ["method", "seeds", *[f"FWT {s}" for s in skills], "FWT avg", "BWT", "NBT", "AUC", "BWT pretrain"]
    lines = ["| " + " | ".join(head) + " |", "|---|---:|" + "---:|" * (len(head) - 2)]
    for method, rs in groups.items():
        modes = _modes(rs)
        for mode in modes:
            # A mode may have been evaluated for some seeds only (``prompt.modes``).
            lr = [r["lifelong"][mode] for r in rs if mode in r["lifelong"]]
            cells = [_fmt([x["fwt"]["per_skill"][s] for x in lr]) for s in skills]
            cells += [_fmt([x["fwt"]["mean"] for x in lr]), _fmt([x["bwt"]["mean"] for x in lr]),
                      _fmt([x["nbt"]["mean"] for x in lr]), _fmt([x["auc"]["mean"] for x in lr]),
                      _fmt([x["bwt_pretrain"] for x in lr])]
            label = method if len(modes) == 1 else f"{method} ({mode})"
            lines.append(f"| {label} | {len(lr)} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _modes(rs: Sequence[Mapping[str, Any]]) -> list[str]:
    modes: list[str] = []
    for r in rs:
        modes += [m for m in r["lifelong"] if m not in modes]
    return modes


def transfer_rows(runs: Sequence[Mapping[str, Any]]) -> dict[str, tuple[list[float], list[float]]]:
    """``{row label: (FWT per seed, BWT per seed)}`` of the lifelong runs, one row per mode."""
    out = {}
    for method, rs in _group([r for r in runs if r["lifelong"]]).items():
        modes = _modes(rs)
        for mode in modes:
            lr = [r["lifelong"][mode] for r in rs if mode in r["lifelong"]]
            label = method if len(modes) == 1 else f"{method} ({mode})"
            out[label] = ([x["fwt"]["mean"] for x in lr], [x["bwt"]["mean"] for x in lr])
    return out


def cost_table(runs: Sequence[Mapping[str, Any]]) -> str:
    """Training time per stage, trainable parameters per new skill, ER buffer memory."""
    groups = _group(runs)
    lines = ["| method | pre-training s | s per lifelong stage | trainable params (pre-training) "
             "| trainable params per new skill | replay buffer MB |", "|---|---:|---:|---:|---:|---:|"]
    for method, rs in groups.items():
        pre_s = _fmt([r["stages"][0]["train_s"] for r in rs])
        life = [st for r in rs for st in r["stages"][1:]]
        life_s = _fmt([st["train_s"] for st in life]) if life else "n/a"
        p_pre = rs[0]["stages"][0]["trainable_parameters"]
        p_new = f"{life[0]['trainable_parameters']:,}" if life else "n/a"
        mb = [st["replay_bytes"] / 2**20 for st in life if "replay_bytes" in st]
        lines.append(f"| {method} | {pre_s} | {life_s} | {p_pre:,} | {p_new} | {_fmt(mb[-1:]) if mb else 'n/a'} |")
    return "\n".join(lines)


def write_study_report(runs: Sequence[Mapping[str, Any]], out: str | Path, command: str = "") -> Path:
    """Writes ``<out>/RESULTS.md`` and the study figures; returns the markdown path."""
    from ppl_rl import plotting
    from ppl_rl.fileio import atomic_write_text

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cfg = runs[0]["config"]
    parts = [
        "# Study results",
        "",
        f"Command: `{command}`" if command else "",
        "",
        f"Profile `{cfg['profile']}`; {cfg['eval']['episodes']} evaluation episodes per skill and checkpoint; "
        f"pre-training {cfg['train']['pretrain_steps']} steps, {cfg['train']['lifelong_steps']} steps per "
        f"lifelong skill, batch {cfg['train']['batch_size']}; text encoder "
        f"`{runs[0]['text_encoder'].get('encoder')}`. Entries are mean ± sample standard deviation over seeds.",
        "",
        "## Multi-skill pre-training (success rate)",
        "",
        pretrain_table(runs),
    ]
    lifelong = [r for r in runs if r["lifelong"]]
    if lifelong:
        parts += ["", "## Lifelong learning", "", lifelong_table(lifelong)]
    parts += ["", "## Cost", "", cost_table(runs)]
    if lifelong:
        bars = plotting.plot_study_bars(transfer_rows(lifelong), out / "transfer_bars.png")
        parts += ["", f"![FWT and BWT per method]({bars.name})"]
    weights = {}
    for method in ("ppl", "ppl_text"):
        for r in runs:
            folder = Path(r["config"].get("run_dir") or out / f"{method}_seed{r['config']['seed']}")
            if r["method"] == method and (folder / "prompt_weights.json").exists():
                weights[method] = json.loads((folder / "prompt_weights.json").read_text())
                break
    if weights:
        fig = plotting.plot_prompt_weights(weights.get("ppl", weights.get("ppl_text")),
                                           weights.get("ppl_text") if "ppl" in weights else None,
                                           out / "prompt_weights.png",
                                           labels=("text + flow query", "text-only query"))
        parts += ["", "## Prompt weights (one seeded episode per skill, open mode)", "",
                  f"![prompt weights]({fig.name})"]
    return atomic_write_text(out / "RESULTS.md", "\n".join(parts) + "\n")

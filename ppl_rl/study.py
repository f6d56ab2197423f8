"""Aggregation of several runs (methods x seeds) into the study's tables and figures."""

from __future__ import annotations

import json
import statistics
from collections import defaultdict
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np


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
    head = ["method", "seeds", *[f"FWT {s}" for s in skills], "FWT avg", "FWT test avg", "BWT", "NBT", "AUC",
            "BWT pretrain"]
    lines = ["| " + " | ".join(head) + " |", "|---|---:|" + "---:|" * (len(head) - 2)]
    for method, rs in groups.items():
        modes = _modes(rs)
        for mode in modes:
            # A mode may have been evaluated for some seeds only (``prompt.modes``).
            lr = [r["lifelong"][mode] for r in rs if mode in r["lifelong"]]
            cells = [_fmt([x["fwt"]["per_skill"][s] for x in lr]) for s in skills]
            tests = [r["fwt_test"]["mean"] for r in rs if mode in r["lifelong"] and "fwt_test" in r]
            cells += [_fmt([x["fwt"]["mean"] for x in lr]), _fmt(tests), _fmt([x["bwt"]["mean"] for x in lr]),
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


#: Quantities whose differences between methods the report bootstraps: per-episode successes of
#: the kept FWT checkpoints (on the episodes that chose them, and on the test episodes), and of
#: the pre-trained policy on the pre-training skills.
#: ``auc`` and ``final`` are per-episode successes too: a lifelong skill's kept checkpoint and
#: its evaluations after every later stage, averaged per episode (LIBERO's AUC), and every skill
#: after the last stage (the final success over all skills).
QUANTITIES = ("fwt", "fwt_test", "auc", "final", "pretrain")
#: Comparisons of the report, ``(row, against, quantities)``, made where both rows ran: the
#: paper's goals (PPL against LoRA and sequential on new skills; PPL >= MoE >= DiT in
#: pre-training; the text-flow query against the text-only one; pre-trained prompts against none).
_LIFELONG = ("fwt", "fwt_test", "auc", "final")
COMPARISONS = (("ppl", "lora", _LIFELONG), ("ppl", "sequential", _LIFELONG), ("ppl", "er", _LIFELONG),
               ("lora", "sequential", _LIFELONG), ("ppl", "ppl_text", (*_LIFELONG, "pretrain")),
               ("ppl", "ppl_no_pretrain_prompts", (*_LIFELONG, "pretrain")),
               ("ppl", "moe", ("pretrain",)), ("moe", "multitask", ("pretrain",)), ("ppl", "multitask", ("pretrain",)))


def episode_successes(run: Mapping[str, Any], quantity: str) -> tuple[np.ndarray, list[list[int]]] | None:
    """Per-episode successes ``[skills, episodes]`` of one run and their initial-state seeds.

    Args:
        run: a ``results.json``.
        quantity: ``fwt`` (each lifelong skill's kept checkpoint, on the episodes that chose it),
            ``fwt_test`` (the same checkpoint on the test episodes) or ``pretrain`` (the
            pre-trained policy on the pre-training skills).

    Returns:
        ``(successes, seeds)``, or ``None`` when the run has no such episodes.
    """
    if quantity == "pretrain":
        entries = [run["pretrain"]["per_skill"][sk] for sk in run["skills"]["pretrain"]]
    elif quantity in ("auc", "final"):
        return _transfer_successes(run, quantity)
    elif quantity in ("fwt", "fwt_test"):
        stages = run["stages"][1:]
        if not stages or not run["lifelong"]:
            return None
        if quantity == "fwt":
            entries = [st["checkpoints"][st["best_segment"]] for st in stages]
        elif all("test" in st for st in stages):
            entries = [st["test"] for st in stages]
        else:
            return None
    else:
        raise ValueError(f"unknown quantity {quantity!r}; valid: {QUANTITIES}")
    return _stack(run, entries, [list(e["seeds"]) for e in entries])


def _checkpoint_mode(run: Mapping[str, Any]) -> str:
    """The mode the FWT checkpoints were evaluated in (PPL: the first of ``prompt.modes``)."""
    first = run["stages"][1]["checkpoints"][0]
    return first.get("mode") or next(iter(run["lifelong"]))


def _transfer_successes(run: Mapping[str, Any], quantity: str) -> tuple[np.ndarray, list[list[int]]] | None:
    # ``per_stage[i]``: stage i+1's evaluations of the skills before it; a stage's own skill is its
    # kept checkpoint. Both in the mode of the FWT checkpoints, so every quantity reads one policy.
    stages = run["stages"][1:]
    if not stages or not run["lifelong"]:
        return None
    lr = run["lifelong"].get(_checkpoint_mode(run))
    if not lr or "per_stage" not in lr:
        return None
    kept = [st["checkpoints"][st["best_segment"]] for st in stages]
    per_stage = lr["per_stage"]
    if quantity == "final":
        skills = [*run["skills"]["pretrain"], *[st["skills"][0] for st in stages[:-1]]]
        rows = [per_stage[-1][sk] for sk in skills] + [kept[-1]]
        return _stack(run, rows, [list(e["seeds"]) for e in rows])
    rows, seeds = [], []
    for k, st in enumerate(stages):
        later = [per_stage[tau][st["skills"][0]] for tau in range(k + 1, len(stages))]
        entries = [kept[k], *later]
        if any(list(e["seeds"]) != list(kept[k]["seeds"]) for e in later):
            raise ValueError(f"{run['method']}: {st['skills'][0]}'s evaluations start from different states")
        rows.append({"successes": np.mean([e["successes"] for e in entries], axis=0)})
        seeds.append(list(kept[k]["seeds"]))
    return _stack(run, rows, seeds)


def _stack(run: Mapping[str, Any], entries: Sequence[Mapping[str, Any]], seeds: list[list[int]]):
    if len({len(e["successes"]) for e in entries}) != 1:
        raise ValueError(f"{run['method']}: skills with different episode counts cannot be bootstrapped together")
    return np.array([e["successes"] for e in entries], dtype=np.float64), seeds


def paired_bootstrap(a: Sequence[np.ndarray], b: Sequence[np.ndarray], n_boot: int = 10000, seed: int = 0,
                     level: float = 0.95) -> dict[str, float]:
    """Bootstrap interval of ``mean(a) - mean(b)`` over training seeds and episodes, paired.

    ``a[i]`` and ``b[i]`` are the per-episode successes ``[skills, episodes]`` of the two methods
    at training seed ``i``, on the same initial states (episode ``e`` of a skill starts from the
    same state for every method). Each bootstrap draw resamples the training seeds with
    replacement (when there are several), then, within each drawn seed and skill, the episodes
    with replacement, the same draws for both methods: the two-level resampling carries the
    seed-to-seed and the episode-to-episode variation, and the pairing removes the variation of
    the initial states that both methods share.

    Returns:
        ``{"diff", "low", "high", "p_gt_0", "seeds", "episodes"}``: the observed difference, the
        percentile interval at ``level``, the fraction of draws with a positive difference, and
        the numbers of seeds and episodes per skill.
    """
    a_, b_ = np.stack(a), np.stack(b)
    if a_.shape != b_.shape:
        raise ValueError(f"paired_bootstrap needs equal shapes, got {a_.shape} and {b_.shape}")
    n_seeds, n_skills, n_eps = a_.shape
    rng = np.random.default_rng(seed)
    diffs = np.empty(n_boot)
    d = a_ - b_
    for i in range(n_boot):
        s_idx = rng.integers(0, n_seeds, n_seeds) if n_seeds > 1 else np.zeros(1, dtype=int)
        e_idx = rng.integers(0, n_eps, (len(s_idx), n_skills, n_eps))
        diffs[i] = np.take_along_axis(d[s_idx], e_idx, axis=2).mean()
    tail = (1 - level) / 2
    low, high = np.quantile(diffs, [tail, 1 - tail])
    return {"diff": float(d.mean()), "low": float(low), "high": float(high), "p_gt_0": float((diffs > 0).mean()),
            "seeds": n_seeds, "episodes": n_eps}


def variant_comparisons(runs: Sequence[Mapping[str, Any]]) -> list[tuple]:
    """``(method, variant label, quantities)`` for each labelled row of one method whose plain row ran too.

    A variant (``"ppl (m_pre=5)"``: runs of ``ppl`` under other settings, labelled by the caller) is
    compared with its method's default row as the ablations are: default minus variant, on every
    quantity both have episodes of.
    """
    groups = _group(runs)
    out = []
    for label, rs in groups.items():
        methods = {r["method"] for r in rs}
        if label in methods or len(methods) != 1:
            continue
        method = methods.pop()
        if method in groups:
            out.append((method, label, (*_LIFELONG, "pretrain")))
    return out


def difference_table(runs: Sequence[Mapping[str, Any]], comparisons: Sequence[tuple] | None = None,
                     n_boot: int = 10000) -> str:
    """Differences between rows (method or label) with paired bootstrap intervals.

    ``comparisons``: ``(row, other, quantities)`` triples; by default :data:`COMPARISONS` and then
    each labelled variant against its method's row (:func:`variant_comparisons`). Only training seeds
    both rows have are compared, and only where their episodes start from the same initial states
    (checked through the stored episode seeds).
    """
    if comparisons is None:
        comparisons = [*COMPARISONS, *variant_comparisons(runs)]
    groups = _group(runs)
    lines = ["| comparison | quantity | seeds | episodes per skill | difference | 95% interval | P(difference > 0) |",
             "|---|---|---:|---:|---:|---:|---:|"]
    for row, other, quantities in comparisons:
        if row not in groups or other not in groups:
            continue
        by_seed = {k: {r["config"]["seed"]: r for r in groups[k]} for k in (row, other)}
        seeds = sorted(set(by_seed[row]) & set(by_seed[other]))
        for q in quantities:
            pairs = [(episode_successes(by_seed[row][s], q), episode_successes(by_seed[other][s], q)) for s in seeds]
            pairs = [(x, y) for x, y in pairs if x is not None and y is not None]
            if not pairs or any(x[1] != y[1] for x, y in pairs):
                continue
            res = paired_bootstrap([x[0] for x, _ in pairs], [y[0] for _, y in pairs], n_boot=n_boot)
            lines.append(f"| {row} - {other} | {q} | {res['seeds']} | {res['episodes']} | {res['diff']:+.3f} | "
                         f"[{res['low']:+.3f}, {res['high']:+.3f}] | {res['p_gt_0']:.2f} |")
    return "\n".join(lines) if len(lines) > 2 else ""


LIGHTING_NAMES = {"warm": "L1 warm", "warm->cold": "L2 warm->cold", "warm->cold->dark": "L3 warm->cold->dark",
                  "cold": "static cold", "dark": "static dark"}


def _lighting_successes(result: Mapping[str, Any], lighting: str) -> tuple[np.ndarray, list[list[int]]]:
    """Per-episode successes ``[skills, episodes]`` of one lighting file at one lighting."""
    by_skill = result["results"][next(iter(result["results"]))][lighting]
    skills = sorted(by_skill)
    return (np.array([by_skill[k]["successes"] for k in skills], dtype=np.float64),
            [list(by_skill[k]["seeds"]) for k in skills])


def lighting_table(rows: Mapping[str, Sequence[Mapping[str, Any]]], reference: str = "warm",
                   n_boot: int = 10000) -> str:
    """Success under each lighting, and each lighting's difference from ``reference``.

    Args:
        rows: ``{row label: [lighting file, one per training seed]}``, each file as
            ``recipes/eval_lighting.py`` writes it (its first prompt mode is read).
        reference: the lighting the others are compared with (the training light).
        n_boot: bootstrap draws (:func:`paired_bootstrap`, paired over the episodes' initial
            states, which are the same under every lighting).

    Returns:
        Two markdown tables (mean ± spread over seeds of the mean over skills; differences with
        95% intervals), or ``""`` when ``rows`` is empty.

    Raises:
        ValueError: the files of a row do not hold the same lightings, skills and episode
            counts, or lack ``reference``.
    """
    if not rows:
        return ""
    lights = None
    for label, files in rows.items():
        for f in files:
            if lights is None:
                lights = list(f["lightings"])
            if list(f["lightings"]) != lights:
                raise ValueError(f"lighting table: row {label!r} has lightings {f['lightings']}, others {lights}")
    if reference not in lights:
        raise ValueError(f"lighting table: reference lighting {reference!r} is not among {lights}")
    others = [li for li in lights if li != reference]
    head = "| policy | seeds | " + " | ".join(LIGHTING_NAMES.get(li, li) for li in lights) + " |"
    means = [head, "|---|---:|" + "---:|" * len(lights)]
    diffs = ["| policy | seeds | episodes per skill | " + " | ".join(
        f"{LIGHTING_NAMES.get(li, li)} - {LIGHTING_NAMES.get(reference, reference)}" for li in others) + " |",
        "|---|---:|---:|" + "---:|" * len(others)]
    for label, files in rows.items():
        per_light = {li: [_lighting_successes(f, li) for f in files] for li in lights}
        shapes = {x.shape for li in lights for x, _ in per_light[li]}
        if len(shapes) != 1:
            raise ValueError(f"lighting table: row {label!r} mixes files of other skills or episode counts "
                             f"(successes [skills, episodes]: {sorted(shapes)})")
        means.append(f"| {label} | {len(files)} | " + " | ".join(
            _fmt([float(x.mean()) for x, _ in per_light[li]]) for li in lights) + " |")
        cells = []
        for li in others:
            if any(a[1] != b[1] for a, b in zip(per_light[li], per_light[reference])):
                raise ValueError(f"lighting table: row {label!r}, {li!r} and {reference!r} start from other "
                                 "initial states")
            res = paired_bootstrap([x for x, _ in per_light[li]], [x for x, _ in per_light[reference]], n_boot=n_boot)
            cells.append(f"{res['diff']:+.3f} [{res['low']:+.3f}, {res['high']:+.3f}]")
        n_eps = per_light[reference][0][0].shape[1]
        diffs.append(f"| {label} | {len(files)} | {n_eps} | " + " | ".join(cells) + " |")
    return "\n".join(means) + "\n\n" + "\n".join(diffs)


def prompt_weight_files(runs: Sequence[Mapping[str, Any]], out: str | Path) -> dict[str, Path]:
    """``{"ppl": file, "ppl_text": file}``: the ``prompt_weights.json`` the study figure shows.

    Both queries come from one seed (the first that has both files, else the first that has one).
    A method's plain rows come first; its labelled variants stand in only where it has none. A
    run's file is looked for in its ``run_dir`` and in ``<out>/<method>_seed<seed>``.
    """
    by_seed: dict[str, dict[int, Path]] = {"ppl": {}, "ppl_text": {}}
    plain = {r["method"] for r in runs if not r.get("label")}
    for r in runs:
        if r["method"] not in by_seed or (r.get("label") and r["method"] in plain):
            continue
        seed = r["config"]["seed"]
        folders = [Path(r["config"]["run_dir"])] if r["config"].get("run_dir") else []
        folders.append(Path(out) / f"{r['method']}_seed{seed}")  # a run read from the report's own folder
        found = next((f / "prompt_weights.json" for f in folders if (f / "prompt_weights.json").exists()), None)
        if found is not None:
            by_seed[r["method"]].setdefault(seed, found)
    common = sorted(set(by_seed["ppl"]) & set(by_seed["ppl_text"]))
    return {m: files[common[0] if common else min(files)] for m, files in by_seed.items() if files}


def write_study_report(runs: Sequence[Mapping[str, Any]], out: str | Path, command: str = "",
                       lighting: Mapping[str, Sequence[Mapping[str, Any]]] | None = None,
                       compare: Sequence[tuple[str, str]] = ()) -> Path:
    """Writes ``<out>/RESULTS.md`` and the study figures; returns the markdown path.

    ``lighting`` (``{row label: [lighting file per seed]}``) adds the lighting tables
    (:func:`lighting_table`). ``compare``: ``(row, other)`` pairs of row labels compared on every
    quantity (:data:`QUANTITIES`) besides :data:`COMPARISONS` and the variants, for rows those do
    not name (``ppl_text`` as the study's PPL row, a labelled baseline).
    """
    from ppl_rl import plotting
    from ppl_rl.fileio import atomic_write_text

    groups = _group(runs)
    for row, other in compare:
        for label in (row, other):
            if label not in groups:
                raise ValueError(f"compare: no row labelled {label!r}; rows: {sorted(groups)}")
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
    extra = [(row, other, QUANTITIES) for row, other in compare]
    diffs = difference_table(runs, [*COMPARISONS, *variant_comparisons(runs), *extra])
    if diffs:
        parts += ["", "## Differences between methods (paired bootstrap over seeds and episodes)", "",
                  "`fwt`: each lifelong skill's kept checkpoint on the episodes that chose it (the paper's "
                  "FWT, biased upwards); `fwt_test`: the same checkpoints on separate test episodes; "
                  "`pretrain`: the pre-trained policy on the pre-training skills. Means over skills, "
                  "episodes and seeds.", "", diffs]
    if lighting:
        parts += ["", "## Lighting (success rate, mean over the skills evaluated; one lighting file per run)", "",
                  "Differences: paired bootstrap over seeds and episodes (the same initial states under every "
                  "lighting).", "", lighting_table(lighting)]
    parts += ["", "## Cost", "", cost_table(runs)]
    if lifelong:
        bars = plotting.plot_study_bars(transfer_rows(lifelong), out / "transfer_bars.png")
        parts += ["", f"![FWT and BWT per method]({bars.name})"]
    weights = {m: json.loads(f.read_text()) for m, f in prompt_weight_files(runs, out).items()}
    if weights:
        fig = plotting.plot_prompt_weights(weights.get("ppl", weights.get("ppl_text")),
                                           weights.get("ppl_text") if "ppl" in weights else None,
                                           out / "prompt_weights.png",
                                           labels=("text + flow query", "text-only query"))
        parts += ["", "## Prompt weights (one seeded episode per skill, open mode)", "",
                  f"![prompt weights]({fig.name})"]
    return atomic_write_text(out / "RESULTS.md", "\n".join(parts) + "\n")

"""The plasticity decomposition table and curves (docs/PPL.md, section 5) from the run folders of
``docs/ppl/run_decomposition.sh`` (``<root>/<probe>``, or ``<root>/decomp_<probe>`` for the set on
today's defaults).

    python docs/ppl/decomposition.py runs/decomp [--out docs/ppl/decomposition.md] [--figure docs/ppl/decomposition.png]
    python docs/ppl/decomposition.py docs/results/decomp      (the same from the committed raw files)
    python docs/ppl/decomposition.py docs/results/decomp_defaults --set defaults   (the second table)

One row per finished probe: what the lifelong stages train (``prompt.unfreeze`` and the other
settings that differ from ``base``), the parameters a stage trains, the success of each skill at each
of the stage's checkpoints (50 episodes each; the curve), the FWT (best checkpoint), its score on the
test episodes, and the scoped BWT (0 for PPL by construction; what unfreezing a shared part costs the
skills learned before). The figure draws each skill's checkpoint curve for every probe.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

#: Per set of rows (``run_decomposition.sh --set``): its lifelong skills and its probes in order.
SETS = {
    "flat": (["grasp_banana", "place_cube_on_plate", "put_mug_in_drawer"],
             ["base", "+state_encoder", "+cross_attn", "+text_proj", "+cond_encoder", "+final", "+backbone",
              "+self_attn", "+ffn", "m_new20", "steps8000", "lr1e-2", "lr1e-1", "entity", "state_map",
              "entity+state_map"]),
    "defaults": (["place_cube_on_plate", "close_drawer", "put_mug_in_drawer"],
                 ["base", "token_map", "+cond_encoder", "+cross_attn", "+ffn", "+self_attn", "+state_encoder",
                  "+final", "+backbone", "m_new20", "lr1e-2", "lr1e-1", "lr3e-3", "token_map_lr3e-3",
                  "steps4000", "delta_r2", "delta_r2_lr1e-3", "delta_r1", "delta_r2_query"]),
}
SKILLS, ORDER = SETS["flat"]


def load(run: Path) -> dict | None:
    """A probe's results: ``<root>/<probe>/results.json`` (a run folder) or ``<root>/<probe>.json``
    (the raw files committed under docs/results/decomp)."""
    for path in (run / "results.json", run.with_name(f"decomp_{run.name}") / "results.json",
                 run.with_name(run.name + ".json")):
        if path.exists():
            return json.loads(path.read_text())
    return None


def curves(r: dict) -> dict[str, list[tuple[int, float]]]:
    """``{skill: [(step, success), ...]}`` of every lifelong stage's checkpoints."""
    steps = r["config"]["train"]["lifelong_steps"]
    out = {}
    for stage in r["stages"][1:]:
        cks = stage["checkpoints"]
        k = len(cks)
        out[stage["skills"][0]] = [(steps * (i + 1) // k, c["success_rate"]) for i, c in enumerate(cks)]
    return out


def row(name: str, r: dict) -> str:
    scoped = r["lifelong"]["scoped"]
    c = curves(r)
    cells = []
    for s in SKILLS:
        pts = c.get(s)
        cells.append("–" if pts is None else " / ".join(f"{v:.2f}" for _, v in pts))
    fwt = scoped["fwt"]["mean"]
    test = (r.get("fwt_test") or {}).get("mean")
    bwt = scoped["bwt"]["mean"]
    bwt_pre = scoped.get("bwt_pretrain")
    params = sorted({st["trainable_parameters"] for st in r["stages"][1:]})
    pre = r["pretrain"]["mean"]
    flag = "" if SKILLS == SETS["flat"][0] else "--set defaults "
    cmd = f"`bash docs/ppl/run_decomposition.sh {flag}{name}`"
    fmt = lambda x: "–" if x is None else f"{x:+.2f}" if x < 0 else f"{x:.2f}"  # noqa: E731
    return (f"| {name} | {pre:.2f} | {'/'.join(map(str, params))} | " + " | ".join(cells)
            + f" | {fwt:.2f} | {fmt(test)} | {fmt(bwt)} | {fmt(bwt_pre)} | {cmd} |")


def table(root: Path) -> str:
    lines = ["| probe | pre-training | trained per stage | " + " | ".join(f"{s} (checkpoints)" for s in SKILLS)
             + " | FWT | FWT test | BWT | BWT pre-training | command |",
             "|---|---:|---:|" + "---|" * len(SKILLS) + "---:|---:|---:|---:|---|"]
    names = [n for n in ORDER if any((root / f).exists() for f in (n, f"decomp_{n}", f"{n}.json"))]
    for name in names:
        r = load(root / name)
        lines.append(row(name, r) if r else f"| {name} | (not finished) |")
    return "\n".join(lines) + "\n"


def figure(root: Path, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(SKILLS), figsize=(4.2 * len(SKILLS), 3.6), sharey=True)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    drawn = 0
    for name in ORDER:
        r = load(root / name)
        if r is None:
            continue
        c = curves(r)
        # Diagnostics (a shared part trainable, BWT < 0) dashed, the rest solid; colours repeat
        # after ten rows, so the marker changes with them.
        style = ({"lw": 2.5, "color": "k"} if name == "base" else
                 {"lw": 1.3, "color": colors[drawn % len(colors)], "ls": "--" if name.startswith("+") else "-",
                  "marker": "os^"[drawn // len(colors) % 3]})
        drawn += name != "base"
        for ax, s in zip(axes, SKILLS):
            if s in c:
                x, y = zip(*c[s])
                ax.plot(x, y, **{"marker": "o", **style}, ms=3, label=name)
    for ax, s in zip(axes, SKILLS):
        ax.set_title(s)
        ax.set_xlabel("lifelong steps")
        ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("success (50 episodes)")
    axes[-1].legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    fig.savefig(out, dpi=110)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("root", type=Path)
    p.add_argument("--out", type=Path, default=None)
    p.add_argument("--figure", type=Path, default=None)
    p.add_argument("--set", choices=sorted(SETS), default="flat", help="which table (run_decomposition.sh --set)")
    a = p.parse_args()
    global SKILLS, ORDER
    SKILLS, ORDER = SETS[a.set]
    text = table(a.root)
    if a.out:
        a.out.write_text(text)
    print(text)
    if a.figure:
        figure(a.root, a.figure)


if __name__ == "__main__":
    main()

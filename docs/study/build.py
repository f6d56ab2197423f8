"""Regenerates docs/RESULTS.md and docs/results/ from the study's run folders: python docs/study/build.py (repo root)."""
import json
import shutil
import sys
from pathlib import Path

sys.path.insert(0, "recipes")
from ppl_rl import plotting
from ppl_rl.results import load_results
from ppl_rl.study import cost_table, lifelong_table, pretrain_table, transfer_rows

DOCS = Path("docs/results")
DOCS.mkdir(parents=True, exist_ok=True)

def runs(label, folders):
    out = []
    for f in folders:
        p = Path(f) / "results.json"
        if p.exists():
            r = load_results(p)
            r["label"] = label
            r["_folder"] = f
            out.append(r)
    return out

seq = runs("sequential", ["runs/study/sequential_seed0", "runs/study_main/sequential_seed1", "runs/study_main/sequential_seed2"])
er = runs("er", ["runs/study_main/er_seed0", "runs/study_main/er_seed1", "runs/study_main/er_seed2"])
lora = runs("lora (lr 1e-2)", ["runs/study_lrl1e-2/lora_seed0", "runs/study_main/lora_seed1", "runs/study_main/lora_seed2"])
def first_of(*folders):
    """The first folder that has finished (the open-mode reruns of seeds 1-2 also hold their scoped evaluations)."""
    return next((f for f in folders if (Path(f) / "results.json").exists()), folders[-1])

ppl_folders = ["runs/study_lrl3e-2/ppl_seed0"] + [first_of(f"runs/study_open/ppl_seed{s}", f"runs/study_main/ppl_seed{s}") for s in (1, 2)]
ppl = runs("ppl (lr 3e-2)", ppl_folders)
moe = runs("moe", ["runs/study/moe_seed0", "runs/study_main/moe_seed1", "runs/study_main/moe_seed2"])
ppl_pre = runs("ppl (text-flow query)", ["runs/study/ppl_seed0", "runs/study_main/ppl_seed1", "runs/study_main/ppl_seed2"])
ppl_text_folders = ["runs/study_lrl3e-2/ppl_text_seed0", "runs/study_main/ppl_text_seed1", "runs/study_main/ppl_text_seed2"]
# seed 0's pre-training is that of the first pass (the lr 3e-2 run copies it)
ppl_text_pre = runs("ppl_text (text-only query)", ["runs/study/ppl_text_seed0"] + ppl_text_folders[1:])
dit = [dict(r, label="diffusion transformer (multitask)") for r in seq]

abl = (runs("text-flow query, lr 1e-3", ["runs/study/ppl_seed0"]) + runs("text-only query, lr 1e-3", ["runs/study/ppl_text_seed0"])
       + runs("text-flow query, lr 3e-2", ppl_folders)
       + runs("text-only query, lr 3e-2", ppl_text_folders))
for r in abl:
    r["lifelong"].pop("open", None)
grid = (runs("ppl, lr 1e-3", ["runs/study/ppl_seed0"]) + runs("ppl, lr 1e-2", ["runs/study_lrl1e-2/ppl_seed0"])
        + runs("ppl, lr 3e-2", ["runs/study_lrl3e-2/ppl_seed0"]) + runs("lora, lr 1e-3", ["runs/study/lora_seed0"])
        + runs("lora, lr 1e-2", ["runs/study_lrl1e-2/lora_seed0"]) + runs("lora, lr 3e-2", ["runs/study_lrl3e-2/lora_seed0"]))

pool = []
for m in (5, 20, 40):
    pool += runs(f"ppl, m_pre {m}", [f"runs/study_pool{m}/ppl_seed0"])
pool += runs("ppl_no_pretrain_prompts", ["runs/study_nopre/ppl_no_pretrain_prompts_seed0"])
main = seq + er + lora + ppl
T = {}
T["pretrain"] = pretrain_table(dit + moe + ppl_pre + ppl_text_pre)
T["lifelong"] = lifelong_table(main)
T["grid"] = lifelong_table(grid)
T["ablation"] = lifelong_table(abl)
def pool_table(rows):
    if not rows:
        return "(not run)"
    sk = rows[0]["skills"]["lifelong"]
    lines = ["| pool | components after pre-training | pre-training avg | " + " | ".join(f"FWT {x}" for x in sk) + " | FWT avg |",
             "|---|---:|---:|" + "---:|" * (len(sk) + 1)]
    for r in rows:
        L = r["lifelong"]["scoped"]
        lines.append(f"| {r['label']} | {r['config']['prompt']['m_pre'] if r['method'] == 'ppl' else 0} | {r['pretrain']['mean']:.2f} | "
                     + " | ".join(f"{L['fwt']['per_skill'][x]:.2f}" for x in sk) + f" | {L['fwt']['mean']:.2f} |")
    return "\n".join(lines)


T["pool"] = pool_table(pool)
pool_full = (runs("ppl, m_pre 5, seed 0", ["runs/study_pool5_full/ppl_seed0"])
             + runs("ppl, m_pre 20, seed 0", ["runs/study_lrl3e-2/ppl_seed0"])
             + runs("ppl, m_pre 40, seed 0", ["runs/study_pool40_full/ppl_seed0"])
             + runs("ppl_no_pretrain_prompts, seed 0", ["runs/study_nopre_full/ppl_no_pretrain_prompts_seed0"])
             + runs("ppl, m_pre 5, seed 1", ["runs/study_pool5_full/ppl_seed1"])
             + runs("ppl, m_pre 20, seed 1", [ppl_folders[1]])
             + runs("ppl_no_pretrain_prompts, seed 1", ["runs/study_nopre_full/ppl_no_pretrain_prompts_seed1"])
             + runs("ppl, m_pre 20, seed 2", [ppl_folders[2]])
             + runs("ppl_no_pretrain_prompts, seed 2", ["runs/study_nopre_full/ppl_no_pretrain_prompts_seed2"]))
T["pool_full"] = pool_table(pool_full)
T["cost"] = cost_table(seq + er + lora + ppl + moe)
plotting.plot_study_bars(transfer_rows(main), DOCS / "study_transfer_bars.png")

# lighting: the pre-trained policy of each seed (the diffusion transformer of seed 1 is read from the
# lora run, whose stage-0 policy is the same copied checkpoint: the sequential folder of seed 1 was made
# before train.lr_lifelong was resolved at load time and does not reopen)
import statistics as _st

light_rows = []
for label, folders in [("diffusion transformer (multitask)", ["runs/study/sequential_seed0", "runs/study_main/lora_seed1"]),
                       ("PPL, text-flow query", ["runs/study/ppl_seed0", "runs/study_main/ppl_seed1"]),
                       ("PPL, text-only query", ["runs/study/ppl_text_seed0", "runs/study_main/ppl_text_seed1"])]:
    per_seed, lights = [], None
    for f in folders:
        fp = Path(f) / "lighting_pretrain.json"
        if not fp.exists():
            continue
        d = json.loads(fp.read_text())
        shutil.copy(fp, DOCS / f"{Path(f).parent.name.replace('study_', '').replace('study', 'first')}_{Path(f).name}_lighting_pretrain.json")
        by = d["results"][next(iter(d["results"]))]
        lights = d["lightings"]
        per_seed.append([sum(r["success_rate"] for r in by[li].values()) / len(by[li]) for li in lights])
    if per_seed:
        light_rows.append((label, lights, per_seed))
if light_rows:
    names = {"warm": "L1 warm", "warm->cold": "L2 warm->cold", "warm->cold->dark": "L3 warm->cold->dark",
             "cold": "static cold", "dark": "static dark"}
    lights = light_rows[0][1]
    lines = ["| policy (pre-trained) | seeds | " + " | ".join(names.get(l, l) for l in lights) + " |",
             "|---|---:|" + "---:|" * len(lights)]
    for label, _, per_seed in light_rows:
        cells = []
        for j in range(len(lights)):
            v = [c[j] for c in per_seed]
            cells.append(f"{_st.mean(v):.2f}" + (f" ± {_st.stdev(v):.2f}" if len(v) > 1 else ""))
        lines.append(f"| {label} | {len(per_seed)} | " + " | ".join(cells) + " |")
    T["lighting"] = "\n".join(lines)

# raw results
for group in (seq, er, lora, ppl, moe, ppl_pre, ppl_text_pre, grid, abl, pool, pool_full):
    for r in group:
        f = Path(r["_folder"])
        name = f"{f.parent.name.replace('study_', '').replace('study', 'first')}_{f.name}"
        shutil.copy(f / "results.json", DOCS / f"{name}.json")
        for png in f.glob("success_matrix_*.png"):
            shutil.copy(png, DOCS / f"{name}_{png.name}")
for k, v in T.items():
    print(f"## {k}\n{v}\n")

import subprocess

T["grid_loss"] = subprocess.run([sys.executable, "docs/study/grid.py"], capture_output=True, text=True, check=True).stdout.strip()
T.setdefault("lighting", "(pending)")

# success after the last stage over every skill learned (the last row of the full matrix)
import statistics

lines = ["| method | seeds | mean success on all 9 skills after the last stage | pre-training skills | lifelong skills |",
         "|---|---:|---:|---:|---:|"]
from collections import defaultdict

acc = defaultdict(list)
for r in main:
    for mode, L in r["lifelong"].items():
        last = L["full_matrix"]["values"][-1]
        npre = len(r["skills"]["pretrain"])
        label = r["label"] + (f" ({mode})" if len(r["lifelong"]) > 1 or mode == "scoped" else "")
        acc[label].append((sum(last) / len(last), sum(last[:npre]) / npre, sum(last[npre:]) / (len(last) - npre)))
def f(v):
    return f"{statistics.mean(v):.2f}" + (f" ± {statistics.stdev(v):.2f}" if len(v) > 1 else "")
for label, v in acc.items():
    lines.append(f"| {label} | {len(v)} | " + " | ".join(f([x[i] for x in v]) for i in range(3)) + " |")
T["final"] = "\n".join(lines)
print(T["final"])
def ms(vals):
    return f"{statistics.mean(vals):.2f}" + (f" ± {statistics.stdev(vals):.2f}" if len(vals) > 1 else "")
def fwt(group, mode=None):
    return ms([r["lifelong"][mode or next(iter(r["lifelong"]))]["fwt"]["mean"] for r in group])
sc = lambda g: [r for r in g if "scoped" in r["lifelong"]]
T["fwt_ppl"] = fwt(ppl, "scoped") + f" over {len(ppl)} seeds"
T["fwt_lora"] = fwt(lora); T["fwt_er"] = fwt(er); T["fwt_seq"] = fwt(seq)
for key, lab in (("final_ppl", "ppl (lr 3e-2) (scoped)"), ("final_lora", "lora (lr 1e-2)"), ("final_er", "er"), ("final_seq", "sequential")):
    T[key] = ms([x[0] for x in acc[lab]])
def abl_fwt(label):
    g = [r for r in abl if r["label"] == label]
    return f"{fwt(g, 'scoped')} ({len(g)} seed{'s' if len(g) > 1 else ''})"
T["text_note"] = (f"FWT of the text-only against the text-flow query: {abl_fwt('text-only query, lr 1e-3')} vs "
                  f"{abl_fwt('text-flow query, lr 1e-3')} at 1e-3, {abl_fwt('text-only query, lr 3e-2')} vs "
                  f"{abl_fwt('text-flow query, lr 3e-2')} at 3e-2")
T["pre_table_note"] = "averages " + ", ".join(
    f"{name} {ms([r['pretrain']['mean'] for r in g])}" for name, g in
    (("diffusion transformer", dit), ("MoE", moe), ("PPL", ppl_pre), ("PPL text-only", ppl_text_pre)))
tpl = Path("docs/study/RESULTS.template.md").read_text()
for k in ("lighting_note", "reading", "prompt_share", "pool_full_note"):
    fp = Path(f"docs/study/{k}.md")
    T[k] = fp.read_text().strip() if fp.exists() else "(pending)"
for _ in range(2):
    for k, v in T.items():
        tpl = tpl.replace("{{" + k + "}}", v)
assert "{{" not in tpl, tpl[tpl.index("{{"):][:40]
Path("docs/RESULTS.md").write_text(tpl)
print("wrote docs/RESULTS.md")

"""Learning-rate search table of docs/RESULTS.md (seed 0): FWT per skill and the last-batch loss per stage."""
import json
from pathlib import Path

rows = [("ppl", "1e-3 (= lr_prompt, first pass)", "runs/study/ppl_seed0"), ("ppl", "1e-2", "runs/study_lrl1e-2/ppl_seed0"),
        ("ppl", "3e-2", "runs/study_lrl3e-2/ppl_seed0"), ("lora", "1e-3 (= lr_prompt, first pass)", "runs/study/lora_seed0"),
        ("lora", "1e-2", "runs/study_lrl1e-2/lora_seed0"), ("lora", "3e-2", "runs/study_lrl3e-2/lora_seed0")]
print("| method | lifelong lr | " + " | ".join(["FWT grasp_banana", "FWT place_cube_on_plate", "FWT close_drawer", "FWT press_button", "FWT put_mug_in_drawer"]) + " | FWT avg | last-batch loss per stage |")
print("|---|---|---:|---:|---:|---:|---:|---:|---|")
for m, lr, f in rows:
    try:
        r = json.loads(Path(f, "results.json").read_text())
    except FileNotFoundError:
        print(f"| {m} | {lr} | (running) |"); continue
    mode = "scoped" if "scoped" in r["lifelong"] else "open"
    L = r["lifelong"][mode]
    st = json.loads(Path(f, "state.json").read_text())["done"]
    losses = [st[f"stage{k}/train"]["payload"]["history"][-1]["loss"] for k in range(1, 6)]
    print(f"| {m} | {lr} | " + " | ".join(f"{L['fwt']['per_skill'][s]:.2f}" for s in r["skills"]["lifelong"]) + f" | {L['fwt']['mean']:.2f} | " + " / ".join(f"{x:.3f}" for x in losses) + " |")

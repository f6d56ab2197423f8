"""How much of a new skill's prompt its own components carry, per lifelong stage of PPL runs.

    python docs/study/prompt_share.py runs/study_pool5/ppl_seed0 runs/study_pool20/ppl_seed0 ...

For stage k the policy after that stage is restored, the prompt query is computed on 512 seeded
samples of skill k's demonstrations, and the prompt ``p = sum_m alpha_m P_m`` is split into the part
of the frozen components (pre-training and earlier skills) and that of the skill's own new ones.
Run folders whose stored config no longer reopens (made before ``train.lr_lifelong`` was resolved
at load time) are refused by the run-folder guard, with the differing key.
Printed per stage: number of components, mean |alpha| of old and new components, the mean norm of
the two parts, and the new part's share ``|p_new| / (|p_old| + |p_new|)``.
"""
import json
import sys
from pathlib import Path

import torch

from ppl_rl import keys
from ppl_rl.config import load_config
from ppl_rl.lifelong.loop import LifelongExperiment


def stage_shares(folder: Path, n_samples: int = 512) -> list[dict]:
    stored = json.loads((folder / "config.json").read_text())
    cfg = load_config(**stored)
    exp = LifelongExperiment(cfg, resume=True, progress=False)
    out = []
    for k, skill in enumerate(exp.lifelong_skills, start=1):
        if not exp.run.has_checkpoint(f"stage{k}_final"):
            break
        s, _ = exp.restore(upto_stage=k)
        torch.manual_seed(0)
        batch = exp._dataset(skill).sample(n_samples)
        with torch.no_grad():
            q = s.query(batch)[keys.PROMPT_QUERY].reshape(n_samples, -1)
            pool = s.pool
            pool.mode = "open"  # the new skill's scope is every component: the same weights
            _, alpha = pool.compute(q)
            P = torch.cat(list(pool.P))
            new = pool.chunk_sizes[-1]
            flat = P.reshape(P.shape[0], -1)
            p_old = alpha[:, :-new] @ flat[:-new]
            p_new = alpha[:, -new:] @ flat[-new:]
        n_old, n_new = p_old.norm(dim=-1), p_new.norm(dim=-1)
        out.append({"stage": k, "skill": skill, "components": int(P.shape[0]),
                    "alpha_old": float(alpha[:, :-new].abs().mean()) if P.shape[0] > new else None, "alpha_new": float(alpha[:, -new:].abs().mean()),
                    "norm_old": float(n_old.mean()), "norm_new": float(n_new.mean()),
                    "share_new": float((n_new / (n_old + n_new)).mean())})
    return out


if __name__ == "__main__":
    print("| run | stage | skill | components | mean abs alpha old / new | norm old part | norm new part | new share |")
    print("|---|---:|---|---:|---|---:|---:|---:|")
    for f in sys.argv[1:]:
        for r in stage_shares(Path(f)):
            a_old = "-" if r["alpha_old"] is None else f"{r['alpha_old']:.3f}"
            print(f"| {f} | {r['stage']} | {r['skill']} | {r['components']} | {a_old} / {r['alpha_new']:.3f} | "
                  f"{r['norm_old']:.3f} | {r['norm_new']:.3f} | {r['share_new']:.2f} |")

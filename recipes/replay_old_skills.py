"""Re-runs a finished run's old skills without the evaluation cache, against what it reported.

After the last stage, the loop evaluates every earlier skill; where the policy of a skill is
provably the one already evaluated (same fingerprint: scoped PPL, LoRA adapters), it reuses that
evaluation (``reused_from`` in ``results.json``). This recipe restores the final policy from the
run folder's checkpoints and evaluates every skill learned before the last stage afresh (new
policy objects, new envs, no cache), in every prompt mode, and compares episode by episode
(successes and executed-action digests) with the last stage's entries and with the skill's
evaluation when it was learned.

Usage::

    python recipes/replay_old_skills.py run_dir=runs/study/ppl_seed0 [episodes=50]

Prints a table and writes ``<run_dir>/replay_old_skills.json`` (refusing to replace one unless
``overwrite_replay=true``). Exit status 1 when a skill whose entry was reused acts differently.
"""

from __future__ import annotations

import sys
from pathlib import Path

import _common  # first: sets MUJOCO_GL before mujoco is imported


def main(argv: list[str] | None = None) -> int:
    from omegaconf import OmegaConf

    from ppl_rl.cli import user_errors
    from ppl_rl.config import config_error, load_run_config
    from ppl_rl.fileio import atomic_write_json
    from ppl_rl.lifelong.loop import LifelongExperiment
    from ppl_rl.preflight import check_demos
    from ppl_rl.results import entries_when_learned, load_results

    argv = list(sys.argv[1:] if argv is None else argv)
    with user_errors():
        args = OmegaConf.from_dotlist(argv)
        unknown = set(args) - {"run_dir", "overwrite_replay", "quiet"}
        if unknown:
            raise config_error(sorted(unknown)[0], args[sorted(unknown)[0]],
                               "not an option of this recipe (run_dir, overwrite_replay, quiet)")
        if "run_dir" not in args:
            raise config_error("run_dir", None, "required: the finished run folder")
        path = Path(str(args.run_dir))
        if not (path / "results.json").exists():
            raise config_error("run_dir", path, "not a finished run (no results.json)")
        cfg = load_run_config(path)
        check_demos(cfg)  # the demos the evaluation reads (probe windows), against the env
    target = path / "replay_old_skills.json"
    if target.exists() and not args.get("overwrite_replay", False):
        raise SystemExit(f"{target} exists; pass overwrite_replay=true to replace it")
    results = load_results(path / "results.json")
    if not results["lifelong"]:
        raise SystemExit(f"{path}: method {cfg.method!r} has no lifelong stage, hence no old skills")
    exp = LifelongExperiment(cfg, resume=True, progress=not args.get("quiet", False))
    strategy, learned = exp.restore()
    then = entries_when_learned(results)
    last = results["skills"]["lifelong"][-1]
    rows, acted_otherwise = [], []
    for mode in strategy.eval_modes():
        stored = results["lifelong"][mode]["per_stage"][-1]
        for skill in [sk for sk in learned if sk != last]:
            now = exp.evaluator.evaluate(skill, mode, tag="replay").to_dict()
            old = stored[skill]
            same = now["successes"] == old["successes"] and now["action_digests"] == old["action_digests"]
            as_learned = (now["successes"] == then[skill]["successes"]
                          and now["action_digests"] == then[skill]["action_digests"])
            rows.append({"skill": skill, "mode": mode, "reported": old["success_rate"],
                         "reused_from": old.get("reused_from"), "afresh": now["success_rate"],
                         "same_episodes_as_reported": same, "same_episodes_as_learned": as_learned})
            if old.get("reused_from") and not same:
                acted_otherwise.append(f"{skill} ({mode})")
    atomic_write_json(target, {"run_dir": str(path), "method": cfg.method, "episodes": cfg.eval.episodes,
                               "rows": rows})
    print(f"{cfg.method}, {path}: the old skills after the last stage, evaluated afresh "
          f"({cfg.eval.episodes} episodes each)\n")
    print("| skill | mode | reported | reused from | afresh | same episodes as reported | same as when learned |")
    print("|---|---|---:|---|---:|---|---|")
    for r in rows:
        print(f"| {r['skill']} | {r['mode']} | {r['reported']:.2f} | {r['reused_from'] or '-'} | {r['afresh']:.2f} "
              f"| {'yes' if r['same_episodes_as_reported'] else 'no'} | {'yes' if r['same_episodes_as_learned'] else 'no'} |")
    print(f"\nwritten: {target}")
    if acted_otherwise:
        print(f"reused entries that the policy no longer reproduces: {', '.join(acted_otherwise)}")
        return 1
    return 0


if __name__ == "__main__":
    from ppl_rl.cli import run_cli

    run_cli(main)

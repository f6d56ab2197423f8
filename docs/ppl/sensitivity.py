"""Where a new object's pose is lost in a pre-trained policy: the gain of each state entity through
the frozen observation pathway.

    python docs/ppl/sensitivity.py <run folder> [--skills grasp_banana,...] [--n 256]

For the run's pre-trained policy (``restore(upto_stage=0)``: the weights every lifelong stage of PPL
and LoRA starts from and keeps frozen), on ``--n`` demonstration windows of each skill, the
root-mean-square Jacobian (per input dimension) of three quantities with respect to the normalised
state dimensions of each entity (:mod:`ppl_rl.envs.entities`):

  tokens   the state's condition tokens (the state encoder's output)
  values   the cross-attention values of every layer (what the action tokens can read)
  actions  the predicted clean action chunk of the pre-trained policy (its first denoising step from
           a fixed noise, prompts of the skill's query in ``open`` mode where the method has them)

An entity whose gain is small at ``values`` cannot be read by anything a frozen backbone lets a
lifelong stage change; one whose gain is small only at ``actions`` is readable but unused.
"""

from __future__ import annotations

import argparse
import os
import sys

os.environ.setdefault("MUJOCO_GL", "egl")

import torch

from ppl_rl import keys
from ppl_rl.config import load_run_config
from ppl_rl.envs.entities import state_entities
from ppl_rl.envs.scene import OBJECTS
from ppl_rl.lifelong.loop import LifelongExperiment


def entity_names(suite: str) -> list[str]:
    if suite == "tabletop":
        return ["gripper", *OBJECTS, "drawer", "button"]
    return [f"entity{i}" for i in range(len(state_entities(suite)))]


def gains(strategy, batch, entities) -> dict[str, list[float]]:
    policy = strategy.policy
    state = policy.normalizer.normalize("state", batch[keys.STATE_HISTORY].float())

    def tokens(x):
        return policy.state_encoder(x)

    others = [t.detach() for t in _other_tokens(policy, batch)]  # image and text tokens: fixed

    def condition(x):
        return torch.cat([policy.state_encoder(x), *others], dim=1)

    def values(x):
        memory = policy.model.cond_encoder(condition(x) + policy.model.cond_pos_emb[:, 1:])
        return torch.cat([layer.cross_attn.project_memory(memory)[1] for layer in policy.model.layers], dim=-1)

    prompt = None
    if getattr(strategy, "pool_active", False):
        prompt = strategy.pool(strategy.query(batch.clone()), mode="open").get(keys.PROMPT).detach()

    def actions(x):
        cond = condition(x)
        g = torch.Generator().manual_seed(0)
        noise = torch.randn(x.shape[0], policy.config.horizon, policy.config.action_dim, generator=g)
        t = torch.full((x.shape[0],), policy.config.num_train_timesteps - 1)
        return policy.model(noise, t, cond, prompt)

    out = {}
    for name, fn in (("tokens", tokens), ("values", values), ("actions", actions)):
        x = state.clone().requires_grad_(True)
        y = fn(x)
        # E over the batch of the squared Jacobian, by random projections (Hutchinson).
        sq = torch.zeros_like(x)
        for k in range(8):
            v = torch.randn(y.shape, generator=torch.Generator().manual_seed(k))
            (g,) = torch.autograd.grad(y, x, v, retain_graph=True)
            sq += g.pow(2) / 8
        per_dim = sq.mean(dim=(0, 1)).sqrt()
        out[name] = [float(per_dim[list(e)].pow(2).mean().sqrt()) for e in entities]
    return out


def _other_tokens(policy, obs):
    toks = []
    if policy.image_encoder is not None:
        toks.append(policy.image_encoder(obs[keys.IMAGE_HISTORY]))
    if policy.text_proj is not None:
        toks.append(policy.text_proj(obs[keys.TEXT_EMBEDDING].float()))
    return toks


def main(argv: list[str]) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--skills", default="grasp_cube,grasp_banana,place_cube_on_plate,put_mug_in_drawer")
    p.add_argument("--n", type=int, default=256)
    p.add_argument("run_dir")
    a = p.parse_args(argv)
    cfg = load_run_config(a.run_dir)
    exp = LifelongExperiment(cfg, resume=True, progress=False)
    strategy, _ = exp.restore(upto_stage=0)
    entities = state_entities(cfg.env.suite)
    names = entity_names(cfg.env.suite)
    print(f"{cfg.run_dir}: state encoder {cfg.policy.state_encoder}; RMS gain per input dimension")
    print(f"{'skill':>20} {'at':>8} " + " ".join(f"{n:>8}" for n in names))
    for skill in a.skills.split(","):
        ds = exp.data.dataset(skill)
        batch = ds.sample(a.n)
        for at, row in gains(strategy, batch, entities).items():
            print(f"{skill:>20} {at:>8} " + " ".join(f"{v:8.3f}" for v in row))


if __name__ == "__main__":
    main(sys.argv[1:])

"""PPL's modules in your own TorchRL agent, on a dm_control suite task.

The env is TorchRL's dm_control wrapper with stock transforms around it plus PPL's flow
transform; the agent is the instruction embedded once, the motion-aware query, the primitive
prompt pool and the prompted diffusion actor. It rolls out a few steps, then takes one
training step of the diffusion loss on the rollout's action chunks, which reaches the pool.

Usage::

    python recipes/compose_dm_control.py [--domain cartpole] [--task swingup] [--steps 16] [--size 32]
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering; must precede any mujoco import

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.envs import (CatFrames, CatTensors, Compose, DMControlWrapper, DoubleToFloat, InitTracker,
                          PermuteTransform, TransformedEnv, UnsqueezeTransform)

from ppl_rl import keys
from ppl_rl.cli import run_cli, user_errors
from ppl_rl.config import check_choice, check_int
from ppl_rl.modules.actor import ChunkDiffusionActor, DiffusionPolicy
from ppl_rl.modules.flow import OpticalFlowTransform
from ppl_rl.modules.prompt_pool import PrimitivePromptPool
from ppl_rl.modules.query import MotionAwareQuery
from ppl_rl.modules.text import TextEmbedding
from ppl_rl.objectives import DiffusionLoss

N_OBS, HORIZON, D = 2, 8, 32
_STEP = (keys.OBSERVATION, "_state_step")


def make_env(domain: str, task: str, size: int, seed: int = 0) -> TransformedEnv:
    """dm_control task -> ``STATE`` (proprio keys concatenated), ``STATE_HISTORY``, ``FLOW``."""
    from dm_control import suite

    # DMControlEnv(domain, task, from_pixels=True) renders 240x320 and passes any other keyword
    # (render_kwargs too) to the task's constructor; the wrapper takes the render size.
    base = DMControlWrapper(suite.load(domain, task, task_kwargs={"random": seed}), from_pixels=True,
                            pixels_only=False, render_kwargs={"height": size, "width": size})
    proprio = [k for k in base.observation_spec.keys() if k != "pixels"]
    return TransformedEnv(base, Compose(
        InitTracker(),  # "is_init": the actor re-plans at a reset
        DoubleToFloat(),
        PermuteTransform([-1, -3, -2], in_keys=["pixels"]),  # [H, W, 3] -> [3, H, W], still uint8
        OpticalFlowTransform(in_keys=["pixels"], out_keys=[keys.FLOW]),
        CatTensors(in_keys=proprio, out_key=keys.STATE, del_keys=False),
        UnsqueezeTransform(dim=-2, in_keys=[keys.STATE], out_keys=[_STEP]),
        CatFrames(N=N_OBS, dim=-2, in_keys=[_STEP], out_keys=[keys.STATE_HISTORY]),
    ))


def make_agent(env: TransformedEnv, instruction: str, stats: dict):
    """(agent, policy, prompt module): constant text embedding -> query -> pool -> diffusion actor."""
    text = TextEmbedding("tiny-clip")
    embedding = text.embed([instruction])[0]  # once: the instruction never changes in an episode
    constant_text = TensorDictModule(lambda h: embedding.expand(*h.shape[:-2], -1),
                                     in_keys=[keys.STATE_HISTORY], out_keys=[keys.TEXT_EMBEDDING])
    query = MotionAwareQuery(text.embed_dim, query_dim=16, hidden_dim=64, conv_channels=(8, 16),
                             flow_feature_dim=32)
    pool = PrimitivePromptPool(4, n_layers=2, prompt_length=4, embed_dim=D, query_dim=16)
    policy = DiffusionPolicy(state_dim=env.observation_spec[keys.STATE].shape[-1],
                             action_dim=env.action_spec.shape[-1], text_dim=text.embed_dim, n_obs_steps=N_OBS,
                             horizon=HORIZON, n_action_steps=4, d_model=D, n_layers=2, n_heads=2,
                             num_inference_steps=4)
    policy.set_normalization_stats(stats)
    prompt = TensorDictSequential(query, pool)  # reads TEXT_EMBEDDING and FLOW, writes PROMPT
    agent = TensorDictSequential(constant_text, ChunkDiffusionActor(policy, prompt_module=prompt, seed=0))
    return agent, policy, prompt


def chunks(rollout: TensorDict) -> TensorDict:
    """Training windows: each step's inputs and its next ``HORIZON`` executed actions (last repeated)."""
    t = rollout.shape[0]
    idx = (torch.arange(t)[:, None] + torch.arange(HORIZON)).clamp(max=t - 1)
    batch = rollout.select(keys.STATE_HISTORY, keys.TEXT_EMBEDDING, keys.FLOW).clone()
    return batch.set(keys.ACTION, rollout[keys.ACTION][idx])


def main(argv: list[str] | None = None) -> dict:
    """Runs the example; returns the rollout, the loss and the modules (for the test)."""
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--domain", default="cartpole")
    parser.add_argument("--task", default="swingup")
    parser.add_argument("--steps", type=int, default=16, help="rollout steps")
    parser.add_argument("--size", type=int, default=32, help="rendered image side (pixels)")
    args = parser.parse_args(argv)
    from dm_control import suite

    with user_errors():
        domains = sorted({d for d, _ in suite.ALL_TASKS})
        check_choice("--domain", args.domain, domains, what="dm_control domain")
        check_choice("--task", args.task, [t for d, t in suite.ALL_TASKS if d == args.domain], what="task")
        check_int("--steps", args.steps, 1)
        check_int("--size", args.size, 16)
    torch.manual_seed(0)
    env = make_env(args.domain, args.task, args.size)
    # Normalisation statistics from random steps, as a dataset's statistics come from its demos.
    state = env.rollout(args.steps, break_when_any_done=False)[keys.STATE]
    low, high = env.action_spec.space.low, env.action_spec.space.high
    stats = {keys.STATE: {"min": state.amin(0), "max": state.amax(0)}, keys.ACTION: {"min": low, "max": high}}
    agent, policy, prompt = make_agent(env, f"{args.task} the {args.domain}", stats)

    rollout = env.rollout(args.steps, agent, break_when_any_done=False)
    # The actor computes prompts only when it plans, on its own copy: recompute them to show them.
    with torch.no_grad():
        prompted = prompt(rollout.select(keys.TEXT_EMBEDDING, keys.FLOW).clone())
    shown = [(rollout, k) for k in (keys.STATE_HISTORY, keys.FLOW, keys.TEXT_EMBEDDING, keys.ACTION_CHUNK,
                                    keys.ACTION)]
    shown += [(prompted, k) for k in (keys.PROMPT, keys.PROMPT_WEIGHTS)]
    for td, key in shown:
        print(f"{str(key):34s} {tuple(td[key].shape)}")

    loss_module = DiffusionLoss(policy, prompt_module=prompt)
    optim = torch.optim.Adam(loss_module.parameters(), lr=1e-3)
    loss = loss_module(chunks(rollout))["loss_diffusion"]
    optim.zero_grad()
    loss.backward()
    pool = prompt[-1]
    grad = sum(float(p.grad.norm()) for p in pool.parameters() if p.grad is not None)
    optim.step()
    print(f"loss_diffusion {loss.item():.4f}; gradient norm on the prompt pool {grad:.3g}")
    env.close()
    return {"rollout": rollout, "loss": loss.item(), "pool": pool, "policy": policy}


if __name__ == "__main__":
    run_cli(main)

"""Training-step time, inference latency and per-skill parameter cost of the policy variants.

Side by side in one process, with interleaved repeats and medians:

- training step (loss + backward + AdamW step) at batch 64 for (a) the plain transformer,
  (b) PPL prompts from a prompt pool (M=20), (c) a LoRA adapter (rank 8, backbone frozen),
  (d) the MoE feed-forward; ratio to (a);
- latency of one action chunk at batch 1 with DDIM-10: without prompt, with the PPL prompt
  computed once per chunk (the cached path), and with prompt and condition recomputed at every
  denoising step (what the cache avoids);
- trainable parameters per new skill: PPL (5 components), LoRA (rank 8), full fine-tuning.

Run: ``python benchmarks/bench_policy.py [--repeats 5] [--threads 1]``.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential

from ppl_rl.keys import ACTION, PROMPT, PROMPT_QUERY, STATE, STATE_HISTORY, TEXT_EMBEDDING
from ppl_rl.modules.actor import DiffusionPolicy
from ppl_rl.modules.lora import TaskLoRA
from ppl_rl.objectives import DiffusionLoss

S, A, DT, DQ, LP, M_PRE, M_NEW = 23, 4, 384, 64, 8, 20, 5


class _WeightedSumPool(torch.nn.Module):
    """Stand-in for the prompt pool: ``p = sum_m cos(q * A_m, K_m) P_m``."""

    def __init__(self, m: int, n_layers: int, d: int) -> None:
        super().__init__()
        self.P = torch.nn.Parameter(torch.randn(m, n_layers, LP, d) * 0.02)
        self.K = torch.nn.Parameter(torch.randn(m, DQ))
        self.A = torch.nn.Parameter(torch.randn(m, DQ))

    def forward(self, q: torch.Tensor) -> torch.Tensor:
        alpha = torch.nn.functional.cosine_similarity(q[:, None] * self.A[None], self.K[None], dim=-1)
        return torch.einsum("bm,mlpd->blpd", alpha, self.P)


def make_pool(n_layers: int, d: int):
    """The package's PrimitivePromptPool when available, else the stand-in (returns module, name)."""
    try:
        from ppl_rl.modules.prompt_pool import PrimitivePromptPool

        return PrimitivePromptPool(M_PRE, n_layers, LP, d, DQ), "PrimitivePromptPool"
    except ImportError:
        return TensorDictModule(_WeightedSumPool(M_PRE, n_layers, d), [PROMPT_QUERY], [PROMPT]), "stand-in"


def make_policy(**kw) -> DiffusionPolicy:
    policy = DiffusionPolicy(state_dim=S, action_dim=A, text_dim=DT, **kw)
    policy.set_normalization_stats(
        {
            STATE: {"min": -torch.ones(S), "max": torch.ones(S)},
            ACTION: {"min": -torch.ones(A), "max": torch.ones(A)},
        }
    )
    return policy


def make_prompt_module(policy: DiffusionPolicy):
    pool, name = make_pool(policy.config.n_layers, policy.config.d_model)
    # A linear text -> query map stands in for the motion-aware query network.
    query = TensorDictModule(torch.nn.Linear(DT, DQ), [TEXT_EMBEDDING], [PROMPT_QUERY])
    return TensorDictSequential(query, pool), pool, name


def batch(b: int) -> TensorDict:
    return TensorDict(
        {
            STATE_HISTORY: torch.rand(b, 2, S) * 2 - 1,
            TEXT_EMBEDDING: torch.randn(b, DT),
            ACTION: torch.rand(b, 16, A) * 2 - 1,
        },
        [b],
    )


def train_step_fn(loss: DiffusionLoss, td: TensorDict):
    opt = torch.optim.AdamW([p for p in loss.parameters() if p.requires_grad], lr=1e-4)

    def step() -> None:
        opt.zero_grad(set_to_none=True)
        out = loss(td)
        sum(v for k, v in out.items() if k.startswith("loss")).backward()
        opt.step()

    return step


def time_it(fn, n: int) -> tuple[float, float]:
    """Mean (wall, CPU) seconds per call. On a shared machine the wall time includes waiting for
    a core; the process CPU time (one thread) is what the call itself costs."""
    w0, c0 = time.perf_counter(), time.process_time()
    for _ in range(n):
        fn()
    return (time.perf_counter() - w0) / n, (time.process_time() - c0) / n


def interleaved(fns: dict, n: int, repeats: int, warmup: int = 2) -> dict[str, tuple[float, float]]:
    """Median (wall, CPU) per call of every function, repeats interleaved across functions."""
    for fn in fns.values():
        for _ in range(warmup):
            fn()
    times: dict[str, list[tuple[float, float]]] = {k: [] for k in fns}
    for _ in range(repeats):
        for k, fn in fns.items():
            times[k].append(time_it(fn, n))
    return {
        k: (statistics.median(t[0] for t in v), statistics.median(t[1] for t in v)) for k, v in times.items()
    }


def print_table(title: str, rows: dict[str, tuple[float, float]], base_key: str) -> None:
    print(title)
    print(f"{'variant':<30}{'wall ms':>10}{'cpu ms':>10}{'ratio (cpu)':>13}")
    base = rows[base_key][1]
    for k, (wall, cpu) in rows.items():
        print(f"{k:<30}{1e3 * wall:>10.2f}{1e3 * cpu:>10.2f}{cpu / base:>13.2f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--train-iters", type=int, default=5)
    parser.add_argument("--infer-iters", type=int, default=20)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--batch", type=int, default=64)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)

    # ---------------------------------------------------------------- training
    td = batch(args.batch)
    plain = make_policy()
    ppl = make_policy()
    ppl_prompts, _, pool_name = make_prompt_module(ppl)
    lora_policy = make_policy()
    lora = TaskLoRA(lora_policy, rank=8)
    lora.add_adapter("new_skill")
    moe = make_policy(ffn="moe")
    steps = {
        "(a) transformer": train_step_fn(DiffusionLoss(plain), td),
        "(b) PPL prompts": train_step_fn(DiffusionLoss(ppl, prompt_module=ppl_prompts), td),
        "(c) LoRA r=8": train_step_fn(DiffusionLoss(lora_policy), td),
        "(d) MoE": train_step_fn(DiffusionLoss(moe), td),
    }
    train = interleaved(steps, args.train_iters, args.repeats)

    # ---------------------------------------------------------------- inference
    for m in (plain, ppl):
        m.eval()
    ppl_prompts.eval()
    obs = batch(1).exclude(ACTION)

    def chunk_plain() -> None:
        plain.predict_chunk(obs)

    @torch.no_grad()
    def chunk_ppl_cached() -> None:
        prompt = ppl_prompts(obs.clone(False)).get(PROMPT)  # once per chunk
        ppl.predict_chunk(obs, prompt)

    @torch.no_grad()
    def chunk_ppl_uncached() -> None:
        sched = ppl.inference_scheduler
        x = torch.randn(1, 16, A)
        for t in sched.timesteps:
            prompt = ppl_prompts(obs.clone(False)).get(PROMPT)
            eps = ppl.model(x, t, ppl.encode_obs(obs), prompt)
            x = sched.step(eps, t, x, return_dict=False)[0]

    infer = interleaved(
        {
            "no prompt": chunk_plain,
            "PPL, prompt once per chunk": chunk_ppl_cached,
            "PPL, recomputed every step": chunk_ppl_uncached,
        },
        args.infer_iters,
        args.repeats,
    )

    # ---------------------------------------------------------------- parameters per skill
    ft_params = sum(p.numel() for p in plain.parameters())
    pool_for_count, _ = make_pool(plain.config.n_layers, plain.config.d_model)
    if hasattr(pool_for_count, "expand"):
        pool_for_count.expand(M_NEW)
        pool_for_count.freeze_old()
        ppl_new = pool_for_count.num_trainable_parameters()
    else:
        per = plain.config.n_layers * LP * plain.config.d_model + 2 * DQ
        ppl_new = M_NEW * per

    # ---------------------------------------------------------------- report
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"load average {load:.1f} on {os.cpu_count()} cores")
    print(
        f"policy: {ft_params / 1e6:.2f}M parameters, d_model={plain.config.d_model}, "
        f"layers={plain.config.n_layers}, heads={plain.config.n_heads}, horizon=16, "
        f"threads={args.threads}, pool={pool_name} (M={M_PRE}, Lp={LP})"
    )
    print_table(
        f"\ntraining step, batch {args.batch} (median of {args.repeats} x {args.train_iters})",
        train,
        "(a) transformer",
    )
    print_table(
        f"\none action chunk, batch 1, DDIM-{plain.config.num_inference_steps} "
        f"(median of {args.repeats} x {args.infer_iters})",
        infer,
        "no prompt",
    )
    print("\ntrainable parameters per new skill")
    print(f"{'method':<30}{'params':>12}{'% of policy':>14}")
    for k, v in (
        ("PPL (5 components)", ppl_new),
        ("LoRA (rank 8)", lora.num_parameters("new_skill")),
        ("full fine-tuning", ft_params),
    ):
        print(f"{k:<30}{v:>12,}{100 * v / ft_params:>13.2f}%")


if __name__ == "__main__":
    main()

"""One training step split into its parts, on real demonstration windows.

Prints, per method (plain diffusion transformer and PPL by default), the median time of each part
of a training step of the stage loop (``ppl_rl.lifelong.loop``) at ``--batch``:

  data      ``DemoDataset.sample`` (TorchRL replay buffer: slice sampler + gather transform)
  forward   the diffusion loss (text, prompt query and pool for PPL, transformer)
  backward  ``loss.backward()``
  optimizer gradient clipping + AdamW step + LR schedule
  ema       the EMA update of the weights

and samples/s of the whole step. ``--flow always`` makes every method read the optical flow of
its windows (what the dataset did before it skipped the flow for methods that do not read it), so
the two settings side by side show what that costs. ``--obs state,image`` also times each method
with the paper's observation (``policy.use_image=true policy.state=proprio``: the agent-view
image history through the conv encoder, proprioception only), the cost of image observations.
``--phase stage`` times a lifelong stage's step instead of pre-training's (what the method trains
in a stage: PPL's new components, LoRA's adapter, everything for sequential); there
``--obs image_cached`` is the image policy with the frozen encoder's features of the stage's frames
computed once before the stage (``DemoDataset.cache_image_features``, what the stage loop does
when a stage trains nothing of the encoder), against ``image``, the encoder run on every batch.
``--obs image_small`` (and ``image_small_cached``) is the image policy with the stem sized for
64 px frames (``policy.image_encoder=small``).

``--roofline`` prints, per method and observation, the floating-point operations of a training
step's forward and backward pass (counted with ``torch.utils.flop_counter.FlopCounterMode``) split
into its parts (observation encoders, prompt query and pool, transformer, the rest: loss,
normalisation, noise), each part's time when its recorded calls are replayed alone (forward and
backward, the inputs it got in the step), the GFLOP/s achieved, and their fraction of this machine's
matmul peak measured at the same thread count (a 1024 x 1024 x 1024 float32 ``torch.mm``). A part far
below the peak is bound by overhead (many small kernels, Python), not by arithmetic.

Demonstrations: ``--demos <root>`` (a demo root with ``tabletop/<skill>`` folders), else a few are
collected into a temporary folder first (about a minute).

Usage::

    python benchmarks/bench_train.py [--batch 64] [--repeats 30] [--methods multitask,ppl] [--flow both|auto|always]
        [--optim for-loop,fused] [--obs state,image,image_cached,image_small,entity,flat] [--phase pretrain|stage]
        [--demos runs/demos/<tag> --skill grasp_cube] [--roofline]
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import torch

from ppl_rl.builders import OPTIMIZER_IMPLS, make_optimizer, make_text_encoder
from ppl_rl.config import load_config, policy_state_dims
from ppl_rl.data.dataset import DemoDataset, compute_stats
from ppl_rl.lifelong.strategies import make_strategy
from ppl_rl.modules.actor import EMA

def _demos(root: str | None, skill: str) -> Path:
    if root:
        return Path(root)
    from ppl_rl.data.collect import collect_demos

    out = Path(tempfile.mkdtemp(prefix="bench_train_demos_"))
    collect_demos(suite="tabletop", skills=[skill], episodes=10, image_size=64, seed=0, out=out, progress=False)
    return out


#: ``--obs`` choices: the policy's observation settings.
OBSERVATIONS = {"state": [], "image": ["policy.use_image=true", "policy.state=proprio"],
                "image_cached": ["policy.use_image=true", "policy.state=proprio"],
                "image_small": ["policy.use_image=true", "policy.state=proprio", "policy.image_encoder=small"],
                "image_small_cached": ["policy.use_image=true", "policy.state=proprio", "policy.image_encoder=small"],
                "entity": ["policy.state_encoder=entity"], "flat": ["policy.state_encoder=flat"]}

#: ``--roofline`` parts: a label and the strategy's submodules (by attribute path) that make it.
PARTS = {"encoders": ("policy.state_encoder", "policy.image_encoder", "policy.text_proj"),
         "prompt": ("query", "pool"), "transformer": ("policy.model",)}


def matmul_peak(n: int = 1024, repeats: int = 10) -> float:
    """Best GFLOP/s of an ``n``-cubed float32 matmul at the current thread count."""
    a, b = torch.randn(n, n), torch.randn(n, n)
    for _ in range(3):
        a @ b
    best = min(_timed(lambda: a @ b) for _ in range(repeats))
    return 2 * n ** 3 / best / 1e9


def _timed(fn) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def _module(strategy, path: str):
    obj = strategy
    for name in path.split("."):
        obj = getattr(obj, name, None)
        if obj is None:
            return None
    return obj


def _replay(calls) -> None:
    """Forward and backward of every recorded ``(module, args, kwargs)`` call, inputs detached
    (those that required a gradient in the step still do: their backward is part of the cost)."""
    from torch.utils._pytree import tree_flatten, tree_map

    def fresh(x):
        if isinstance(x, torch.Tensor) and x.is_floating_point():
            return x.detach().requires_grad_(x.requires_grad)
        return x

    for module, args, kwargs in calls:
        out = module(*tree_map(fresh, args), **tree_map(fresh, kwargs))
        leaves = [t for t in tree_flatten(out)[0] if isinstance(t, torch.Tensor) and t.requires_grad]
        torch.autograd.backward(leaves, [torch.ones_like(t) for t in leaves])


def _roofline(method: str, root: Path, skill: str, batch: int, repeats: int, obs: str) -> list[tuple]:
    """``[(part, GFLOP per step, ms, GFLOP/s)]`` of one training step's forward and backward."""
    cfg, strategy, ds, _ = _setup(method, root, skill, batch, "auto", obs)
    strategy.setup_pretrain()
    strategy.modules.train()
    b = ds.sample(batch)

    def step():
        out = strategy.loss(b)
        sum(v for k, v in out.items() if k.startswith("loss_")).backward()

    calls: dict[str, list] = {part: [] for part in PARTS}
    hooks = []
    for part, paths in PARTS.items():
        for path in paths:
            m = _module(strategy, path)
            if m is not None:
                hooks.append(m.register_forward_pre_hook(
                    lambda mod, args, kwargs, part=part: calls[part].append((mod, args, kwargs)), with_kwargs=True))
    step()
    for h in hooks:
        h.remove()
    rows = []
    total_flops, total_ms = _flops(step), _median_ms(step, repeats)
    rest_flops, rest_ms = total_flops, total_ms
    for part, c in calls.items():
        if not c:
            continue
        flops, ms = _flops(lambda c=c: _replay(c)), _median_ms(lambda c=c: _replay(c), repeats)
        rows.append((part, flops / 1e9, ms, flops / 1e9 / (ms / 1e3)))
        rest_flops, rest_ms = rest_flops - flops, rest_ms - ms
    rows.append(("rest", rest_flops / 1e9, rest_ms, rest_flops / 1e9 / max(rest_ms / 1e3, 1e-9)))
    rows.append(("step", total_flops / 1e9, total_ms, total_flops / 1e9 / (total_ms / 1e3)))
    return rows


def _flops(fn) -> int:
    from torch.utils.flop_counter import FlopCounterMode

    counter = FlopCounterMode(display=False)
    with counter:
        fn()
    return counter.get_total_flops()


def _median_ms(fn, repeats: int) -> float:
    for _ in range(2):
        fn()
    return statistics.median(_timed(fn) for _ in range(repeats)) * 1e3


def _setup(method: str, root: Path, skill: str, batch: int, flow: str, obs: str):
    """The run configuration, the method's strategy (initial weights) and a seeded dataset of
    ``skill``'s windows (with the flow where the method reads it, or ``flow == "always"``)."""
    cfg = load_config([f"method={method}", f"train.batch_size={batch}", *OBSERVATIONS[obs]])
    torch.manual_seed(0)
    text = make_text_encoder(cfg)
    view = {"with_image": cfg.policy.use_image, "state_dims": policy_state_dims(cfg)}
    probe = DemoDataset(root, skill, text_encoder=text, seed=0, **view)
    strategy = make_strategy(cfg, probe.state_dim, probe.action_dim, text.embed_dim, compute_stats([probe]))
    with_flow = flow == "always" or bool(getattr(getattr(strategy, "query", None), "uses_flow", False))
    return cfg, strategy, DemoDataset(root, skill, text_encoder=text, seed=0, with_flow=with_flow, **view), with_flow


def _bench(method: str, root: Path, skill: str, batch: int, repeats: int, flow: str, impl: str,
           obs: str = "state", phase: str = "pretrain") -> dict[str, float]:
    cfg, strategy, ds, with_flow = _setup(method, root, skill, batch, flow, obs)
    groups = strategy.setup_pretrain()
    if phase == "stage":
        if not strategy.lifelong:
            raise SystemExit(f"--phase stage: method {method} has no lifelong stages")
        strategy.register_skill(skill, 0)
        groups = strategy.setup_stage(1, skill, 0, data=ds)
    if obs.endswith("_cached"):
        encoder = strategy.policy.image_encoder
        if phase != "stage" or any(p.requires_grad for p in encoder.parameters()):
            raise SystemExit(f"--obs {obs}: {method}'s {phase} trains the image encoder; "
                             "only a stage that freezes it (ppl, lora) can cache its features")
        t = time.perf_counter()
        n = ds.cache_image_features(encoder)
        print(f"  ({method}: {n} frames of {skill} encoded once in {time.perf_counter() - t:.1f} s before the stage)")
    optimizer, scheduler = make_optimizer(groups, cfg, total_steps=10_000, impl=impl)
    ema = EMA(strategy.modules, decay=cfg.policy.ema_decay)
    params = [p for g in optimizer.param_groups for p in g["params"]]
    parts: dict[str, list[float]] = {k: [] for k in ("data", "forward", "backward", "optimizer", "ema")}
    strategy.modules.train()
    for i in range(repeats + 3):
        t = [time.perf_counter()]
        b = ds.sample(batch)
        t.append(time.perf_counter())
        out = strategy.loss(b)
        loss = sum(v for k, v in out.items() if k.startswith("loss_"))
        t.append(time.perf_counter())
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        t.append(time.perf_counter())
        torch.nn.utils.clip_grad_norm_(params, cfg.train.grad_clip)
        optimizer.step()
        scheduler.step()
        t.append(time.perf_counter())
        ema.update()
        t.append(time.perf_counter())
        if i >= 3:  # warm-up steps are not counted
            for k, a, z in zip(parts, t[:-1], t[1:]):
                parts[k].append(z - a)
    med = {k: statistics.median(v) * 1e3 for k, v in parts.items()}
    med["step"] = sum(med.values())
    med["samples/s"] = batch / (med["step"] / 1e3)
    med["flow read"] = float(with_flow)
    return med


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--methods", default="multitask,ppl")
    parser.add_argument("--flow", choices=("auto", "always", "both"), default="both")
    parser.add_argument("--demos", default=None)
    parser.add_argument("--skill", default="grasp_cube")
    parser.add_argument("--optim", default="for-loop,fused", help=f"AdamW implementations: {list(OPTIMIZER_IMPLS)}")
    parser.add_argument("--obs", default="state", help=f"policy observations: {list(OBSERVATIONS)}")
    parser.add_argument("--roofline", action="store_true", help="FLOPs, time and GFLOP/s per part of a step")
    parser.add_argument("--phase", choices=("pretrain", "stage"), default="pretrain",
                        help="time a pre-training step or a lifelong stage's step")
    args = parser.parse_args()
    bad = [o for o in args.obs.split(",") if o not in OBSERVATIONS]
    if bad:
        parser.error(f"--obs {args.obs}: unknown {bad}; valid: {list(OBSERVATIONS)}")
    root = _demos(args.demos, args.skill)
    if args.roofline:
        peak = matmul_peak()
        print(f"batch {args.batch}, {torch.get_num_threads()} threads; matmul peak {peak:.1f} GFLOP/s "
              f"(1024^3 float32); forward + backward, median over {args.repeats} (ms)")
        print(f"{'method':>10} {'obs':>6} {'part':>12} {'GFLOP':>8} {'ms':>8} {'GFLOP/s':>8} {'of peak':>8}")
        for method in args.methods.split(","):
            for obs in args.obs.split(","):
                for part, gflop, ms, rate in _roofline(method, root, args.skill, args.batch, args.repeats, obs):
                    print(f"{method:>10} {obs:>6} {part:>12} {gflop:8.3f} {ms:8.2f} {rate:8.1f} {rate / peak:8.1%}")
        return
    flows = ("always", "auto") if args.flow == "both" else (args.flow,)
    print(f"batch {args.batch}, {torch.get_num_threads()} threads, {args.phase} steps, "
          f"median over {args.repeats} steps (ms)")
    print(f"{'method':>10} {'obs':>12} {'flow':>7} {'AdamW':>8} {'data':>7} {'forward':>8} {'backward':>9} {'optim':>7} {'ema':>6} "
          f"{'step':>7} {'samples/s':>10}")
    for method in args.methods.split(","):
        for obs, flow, impl in [(o, f, i) for o in args.obs.split(",") for f in flows for i in args.optim.split(",")]:
            m = _bench(method, root, args.skill, args.batch, args.repeats, flow, impl, obs, args.phase)
            print(f"{method:>10} {obs:>12} {('read' if m['flow read'] else 'skipped'):>7} {impl:>8} {m['data']:7.2f} {m['forward']:8.2f} "
                  f"{m['backward']:9.2f} {m['optimizer']:7.2f} {m['ema']:6.2f} {m['step']:7.2f} "
                  f"{m['samples/s']:10.0f}")


if __name__ == "__main__":
    main()

"""Optical-flow throughput, and the flow transform's cost inside an env step loop.

Prints pairs/s at 64x64 for each OpenCV backend (one pair per call, as in an env step, and a
batch of pairs per call, as when a dataset is built), then, when ``ppl_rl.envs.make_env``
exists, the time per env step with and without :class:`OpticalFlowTransform`.

Usage:
    python benchmarks/bench_flow.py [--size 64] [--pairs 2000] [--steps 200]
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import cv2
import torch

from ppl_rl.keys import IMAGE
from ppl_rl.modules.flow import OpticalFlowTransform, compute_flow


def moving_frames(n: int, size: int) -> torch.Tensor:
    """``n + 1`` uint8 frames of a textured square drifting one pixel per frame."""
    g = torch.Generator().manual_seed(0)
    background = torch.randint(0, 60, (3, size, size), generator=g, dtype=torch.uint8)
    texture = torch.randint(120, 255, (3, size // 4, size // 4), generator=g, dtype=torch.uint8)
    frames = background.repeat(n + 1, 1, 1, 1)
    s = size // 4
    for i in range(n + 1):
        x = i % (size - s)
        frames[i, :, size // 3 : size // 3 + s, x : x + s] = texture
    return frames


def bench_backend(backend: str, size: int, pairs: int, repeats: int = 3) -> tuple[float, float]:
    """Best of ``repeats`` runs (the machine may be shared: the best run is the least disturbed)."""
    frames = moving_frames(pairs, size)
    compute_flow(frames[0], frames[1], backend)  # warm-up
    single, batched = 0.0, 0.0
    for _ in range(repeats):
        t0 = time.perf_counter()
        for i in range(pairs):
            compute_flow(frames[i], frames[i + 1], backend)
        single = max(single, pairs / (time.perf_counter() - t0))
        t0 = time.perf_counter()
        compute_flow(frames[:-1], frames[1:], backend)
        batched = max(batched, pairs / (time.perf_counter() - t0))
    return single, batched


def bench_env(size: int, steps: int) -> None:
    try:
        from ppl_rl.envs import make_env
    except ImportError:
        print("env loop: ppl_rl.envs.make_env not available, skipped")
        return
    from torchrl.envs import TransformedEnv

    def per_step(env) -> float:
        env.set_seed(0)
        env.rollout(5, break_when_any_done=False)  # warm-up (renderer, caches)
        t0 = time.perf_counter()
        env.rollout(steps, break_when_any_done=False)
        return (time.perf_counter() - t0) / steps * 1e3

    from torchrl.envs import Compose

    plain = per_step(make_env(image_size=size, seed=0))
    # TransformedEnv itself costs something; measure the flow against an empty one.
    base = per_step(TransformedEnv(make_env(image_size=size, seed=0), Compose()))
    print(
        f"env loop {size}x{size}: {plain:.2f} ms/step bare env, {base:.2f} ms/step in an empty TransformedEnv"
    )
    for backend in ("dis", "farneback"):
        env = TransformedEnv(make_env(image_size=size, seed=0), OpticalFlowTransform(backend=backend))
        with_flow = per_step(env)
        print(
            f"env loop {size}x{size}: {with_flow:.2f} ms/step with {backend} flow "
            f"(+{with_flow - base:.2f} ms, {100 * (with_flow - base) / base:.0f}%)"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=int, default=64)
    parser.add_argument("--pairs", type=int, default=1000)
    parser.add_argument("--steps", type=int, default=200)
    args = parser.parse_args()
    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    print(f"flow pairs/s at {args.size}x{args.size} (one thread, best of 3)")
    for backend in ("dis", "farneback"):
        single, batched = bench_backend(backend, args.size, args.pairs)
        goal = (
            "  (goal >= 1000: " + ("met" if single >= 1000 else "NOT met") + ")" if backend == "dis" else ""
        )
        print(f"  {backend:9s}: {single:7.0f} pairs/s one per call, {batched:7.0f} pairs/s batched{goal}")
    # Offline path: a replay-buffer sample of 64 windows of 3 frames.
    t = OpticalFlowTransform()
    from tensordict import TensorDict

    frames = moving_frames(2, args.size).expand(64, 3, 3, args.size, args.size).clone()
    td = TensorDict({IMAGE: frames}, batch_size=[64, 3])
    t0 = time.perf_counter()
    t(td)
    print(f"  transform.forward on [64, 3] frames: {(time.perf_counter() - t0) * 1e3:.1f} ms")
    bench_env(args.size, args.steps)


if __name__ == "__main__":
    main()

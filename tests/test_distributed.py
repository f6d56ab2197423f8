"""Data-parallel training (DDP over gloo, 2 CPU processes) against one process at the same global batch.

Each case trains PPL's pre-training and one lifelong stage through :class:`PhaseTrainer` in spawned
processes: once alone (``WORLD_SIZE`` 1: no process group), once as 2 ranks. Every step's logged
loss (the ranks' average), every rank's parameters after every step, and the parameters DDP's
buckets all-reduce (seen by a communication hook) are recorded and compared here.
"""

from __future__ import annotations

import hashlib
import os
import socket
from pathlib import Path

import pytest
import torch
import torch.multiprocessing as mp

from ppl_rl.config import load_config

SKILLS = {"pretrain": ["press_button", "close_drawer"], "lifelong": ["push_pot_handle"]}
STEPS = {"pretrain": 12, "stage1": 8}
OVERRIDES = [
    "profile=smoke",
    f"data.pretrain_skills=[{','.join(SKILLS['pretrain'])}]",
    f"data.lifelong_skills=[{','.join(SKILLS['lifelong'])}]",
    "data.pretrain_episodes=3",
    "data.lifelong_episodes=3",
    "train.batch_size=8",
    "train.warmup_steps=2",
    "eval.checkpoints_per_stage=2",
    "text_encoder=tiny-clip",
    "method=ppl",
]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _checksum(modules: torch.nn.Module) -> str:
    h = hashlib.sha256()
    for name, p in sorted(modules.named_parameters()):
        h.update(name.encode())
        h.update(p.detach().contiguous().view(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


class _Recorder:
    """A logger that records each logged loss with a checksum of the parameters at that step."""

    def __init__(self, modules: torch.nn.Module) -> None:
        self.modules = modules
        self.steps: list[dict] = []

    def log_scalar(self, name: str, value: float, step: int | None = None) -> None:
        if name.startswith("train/"):
            self.steps.append({"name": name, "step": step, "loss": value, "params": _checksum(self.modules)})


def _worker(rank: int, world: int, port: int, out: str, run_dir: str, demos: str) -> None:
    os.environ.update(RANK=str(rank), WORLD_SIZE=str(world), LOCAL_RANK=str(rank),
                      MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), MUJOCO_GL="egl", HF_HUB_OFFLINE="1")
    torch.set_num_threads(1)
    from ppl_rl import distributed
    from ppl_rl.data.dataset import MultiSkillDataset
    from ppl_rl.lifelong.loop import LifelongExperiment
    from ppl_rl.lifelong.trainer import PhaseTrainer

    ctx = distributed.init_from_env("cpu")
    reduced: dict[str, set] = {}
    wrap = distributed.wrap_trainable

    def wrap_and_watch(modules, loss, trainable, ctx_, device, find_unused=False):
        ddp = wrap(modules, loss, trainable, ctx_, device, find_unused)
        names = {id(p): n.removeprefix("modules_.") for n, p in ddp.module.named_parameters()}
        seen = reduced.setdefault(phase_name[0], set())

        def hook(state, bucket):
            seen.update(names[id(p)] for p in bucket.parameters())
            from torch.distributed.algorithms.ddp_comm_hooks.default_hooks import allreduce_hook
            return allreduce_hook(state, bucket)

        ddp.register_comm_hook(None, hook)
        return ddp

    distributed.wrap_trainable = wrap_and_watch
    phase_name = ["pretrain"]
    cfg = load_config([*OVERRIDES, f"run_dir={run_dir}", f"data.root={demos}"])
    exp = LifelongExperiment(cfg, progress=False)
    s = exp._open()
    rec = _Recorder(s.modules)
    trainer = PhaseTrainer(cfg, exp.run, rec, progress=False, log_every=1, ctx=ctx)
    pre = [exp.data.dataset(sk) for sk in SKILLS["pretrain"]]
    torch.manual_seed(1)
    groups = s.setup_pretrain()
    trainer.train("pretrain", s, groups, MultiSkillDataset.from_datasets(pre, seed=0), STEPS["pretrain"])
    for sk in SKILLS["pretrain"]:
        s.register_skill(sk, exp.skill_ids[sk])
    s.learned(pre)
    skill = SKILLS["lifelong"][0]
    torch.manual_seed(2)
    current = exp.data.dataset(skill)
    groups = s.setup_stage(1, skill, exp.skill_ids[skill], data=current)
    s.register_skill(skill, exp.skill_ids[skill])
    trainable = sorted(n for n, p in s.modules.named_parameters() if p.requires_grad)
    phase_name[0] = "stage1"
    trainer.train("stage1", s, groups, s.train_data(1, skill, current), STEPS["stage1"])
    torch.save({"steps": rec.steps, "reduced": {k: sorted(v) for k, v in reduced.items()},
                "stage1_trainable": trainable, "all_params": sorted(n for n, _ in s.modules.named_parameters()),
                "state": {k: p.detach().clone() for k, p in s.modules.named_parameters()}},
               Path(out) / f"world{world}_rank{rank}.pt")
    distributed.shutdown()


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    from ppl_rl.data.collect import collect_demos

    root = tmp_path_factory.mktemp("ddp")
    cfg = load_config(OVERRIDES)
    collect_demos(suite="tabletop", skills=SKILLS["pretrain"] + SKILLS["lifelong"], episodes=3,
                  image_size=cfg.env.image_size, seed=cfg.data.seed, out=root / "demos", progress=False)
    for world in (1, 2):
        mp.start_processes(_worker, args=(world, _free_port(), str(root), str(root / f"run{world}"),
                                          str(root / "demos")), nprocs=world, start_method="spawn")
    return {(w, r): torch.load(root / f"world{w}_rank{r}.pt", weights_only=False)
            for w, r in [(1, 0), (2, 0), (2, 1)]}


def test_two_processes_keep_equal_parameters_after_every_step(runs):
    a, b = runs[2, 0]["steps"], runs[2, 1]["steps"]
    assert len(a) == sum(STEPS.values()) and [s["step"] for s in a] == [s["step"] for s in b]
    assert [s["params"] for s in a] == [s["params"] for s in b]
    assert [s["loss"] for s in a] == [s["loss"] for s in b]  # the averaged loss, the same on both ranks
    for k, v in runs[2, 0]["state"].items():
        assert torch.equal(v, runs[2, 1]["state"][k]), k


def test_two_processes_match_one_at_equal_global_batch(runs):
    one, two = runs[1, 0], runs[2, 0]
    losses1 = torch.tensor([s["loss"] for s in one["steps"]])
    losses2 = torch.tensor([s["loss"] for s in two["steps"]])
    assert losses1.shape == losses2.shape
    # Same windows, same noise, same averaged gradient: only the summation order differs.
    torch.testing.assert_close(losses2, losses1, rtol=1e-4, atol=1e-6)
    for k, v in one["state"].items():
        torch.testing.assert_close(two["state"][k], v, rtol=1e-3, atol=1e-5, msg=k)
    # ...and training moved the parameters (the comparison is not between two untouched models).
    assert one["steps"][0]["params"] != one["steps"][-1]["params"]


def test_only_what_a_stage_trains_is_all_reduced(runs):
    rec = runs[2, 0]
    trainable = set(rec["stage1_trainable"])
    assert rec["reduced"]["stage1"] == sorted(trainable)
    frozen = set(rec["all_params"]) - trainable
    assert any(n.startswith("policy.") for n in frozen)  # the backbone is frozen in a PPL stage
    assert not frozen & set(rec["reduced"]["stage1"])
    # Pre-training trains (and all-reduces) the backbone.
    assert any(n.startswith("policy.") for n in rec["reduced"]["pretrain"])
    assert "stage1" not in runs[1, 0]["reduced"]  # one process: no DDP at all


def test_batch_not_divisible_by_processes_is_refused():
    from ppl_rl.distributed import DistContext

    with pytest.raises(ValueError, match="train.batch_size=9 must be a multiple of the number of processes"):
        DistContext(rank=0, world_size=2).shard(9)
    assert DistContext(rank=1, world_size=2).shard(8) == slice(4, 8)


def test_single_process_initialises_nothing(monkeypatch):
    from ppl_rl import distributed

    monkeypatch.delenv("WORLD_SIZE", raising=False)
    ctx = distributed.init_from_env("cpu")
    assert not ctx.enabled and ctx.is_main and not torch.distributed.is_initialized()
    assert ctx.broadcast({"x": 1}) == {"x": 1} and ctx.on_main(lambda: 3) == 3


class _Draws:
    """A seeded sampler of row ids (the interface of the replay-buffer datasets)."""

    def __init__(self, seed: int) -> None:
        self.generator = torch.Generator().manual_seed(seed)

    def sample(self, batch_size: int):
        from tensordict import TensorDict

        return TensorDict({"row": torch.randint(0, 10**6, (batch_size,), generator=self.generator)}, [batch_size])

    def state_dict(self) -> dict:
        return {"generator": self.generator.get_state()}

    def load_state_dict(self, state: dict) -> None:
        self.generator.set_state(state["generator"])


def test_shards_of_the_ranks_make_up_the_one_process_batch():
    from ppl_rl.distributed import DistContext, ShardedSampler

    one = _Draws(0)
    ranks = [ShardedSampler(_Draws(0), DistContext(rank=r, world_size=3)) for r in range(3)]
    for _ in range(3):
        full = one.sample(12)["row"]
        parts = [r.sample(12)["row"] for r in ranks]
        assert [len(p) for p in parts] == [4, 4, 4]
        assert torch.equal(torch.cat(parts), full)
    # The sampling state is the same on every rank: rank 0's checkpoint resumes all of them.
    states = [r.state_dict()["generator"] for r in ranks]
    assert all(torch.equal(s, one.state_dict()["generator"]) for s in states)


def test_diffusion_noise_shards_are_the_one_process_draw():
    from tensordict import TensorDict

    from ppl_rl import keys
    from ppl_rl.distributed import DistContext, draw_diffusion_noise

    torch.manual_seed(5)
    x0 = torch.zeros(6, 4, 3)
    noise, t = torch.randn_like(x0), torch.randint(0, 100, (6,))  # what the one-process loss draws
    got = []
    for r in range(2):
        torch.manual_seed(5)
        td = draw_diffusion_noise(TensorDict({}, [3]), 4, 3, 100, 6, DistContext(rank=r, world_size=2))
        got.append((td[keys.DIFFUSION_NOISE], td[keys.DIFFUSION_TIMESTEP]))
    assert torch.equal(torch.cat([g[0] for g in got]), noise)
    assert torch.equal(torch.cat([g[1] for g in got]), t)

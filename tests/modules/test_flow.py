"""Tests for ppl_rl.modules.flow: compute_flow, RaftFlow and OpticalFlowTransform."""

from __future__ import annotations

import sys
import types

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Binary, Bounded, Composite, LazyTensorStorage, ReplayBuffer, Unbounded
from torchrl.envs import Compose, EnvBase, TransformedEnv
from torchrl.envs.utils import check_env_specs

from ppl_rl import envs
from ppl_rl.keys import FLOW, IMAGE
from ppl_rl.modules.flow import (
    FLOW_BACKENDS,
    DeferredFlow,
    OpticalFlowTransform,
    RaftFlow,
    compute_flow,
    deferred_flow_keys,
)

H = W = 32


def square_frame(x: int, y: int, size: int = 10, h: int = H, w: int = W) -> torch.Tensor:
    """uint8 [3, h, w] frame with a textured square whose top-left corner is at (x, y)."""
    g = torch.Generator().manual_seed(1)
    texture = torch.randint(120, 255, (size, size), generator=g, dtype=torch.uint8)
    frame = torch.zeros(3, h, w, dtype=torch.uint8)
    frame[:, y : y + size, x : x + size] = texture
    return frame


class MovingSquareEnv(EnvBase):
    """Tiny env whose camera shows a square moving one pixel right per step."""

    def __init__(self, batch_size=()):
        super().__init__(batch_size=torch.Size(batch_size))
        bs = self.batch_size
        self.observation_spec = Composite(
            {IMAGE: Bounded(0, 255, shape=(*bs, 3, H, W), dtype=torch.uint8)}, shape=bs
        )
        self.action_spec = Bounded(-1.0, 1.0, shape=(*bs, 1))
        self.reward_spec = Unbounded(shape=(*bs, 1))
        self.pos = torch.zeros(bs, dtype=torch.long)

    def _frames(self) -> torch.Tensor:
        frames = [square_frame(4 + int(p), 8) for p in self.pos.reshape(-1)]
        return torch.stack(frames).reshape(*self.batch_size, 3, H, W)

    def _reset(self, tensordict):
        mask = None if tensordict is None else tensordict.get("_reset", None)
        if mask is None:
            self.pos.zero_()
        else:
            self.pos[mask.reshape(self.batch_size)] = 0
        return TensorDict({IMAGE: self._frames()}, batch_size=self.batch_size)

    def _step(self, tensordict):
        self.pos += 1
        done = torch.zeros(*self.batch_size, 1, dtype=torch.bool)
        return TensorDict(
            {
                IMAGE: self._frames(),
                "reward": torch.zeros(*self.batch_size, 1),
                "done": done,
                "terminated": done.clone(),
            },
            batch_size=self.batch_size,
        )

    def _set_seed(self, seed):
        return seed


def inner_mean(flow: torch.Tensor) -> torch.Tensor:
    """Mean (dx, dy) over the square's interior (frame square at x in [5, 13], y in [8, 18])."""
    return flow[..., :, 10:16, 7:13].mean(dim=(-2, -1))


@pytest.mark.parametrize("backend", ["dis", "farneback"])
def test_compute_flow_recovers_shift(backend):
    prev = square_frame(10, 10)
    cur = square_frame(13, 12)  # moved (dx, dy) = (3, 2)
    flow = compute_flow(prev, cur, backend)
    assert flow.shape == (2, H, W) and flow.dtype == torch.float32
    dx, dy = flow[:, 13:19, 14:20].mean(dim=(-2, -1)).tolist()
    assert abs(dx - 3.0) < 0.5 and abs(dy - 2.0) < 0.5, (dx, dy)
    # Far from the square nothing moves.
    assert flow[:, :4, :4].abs().max() < 0.5


def test_compute_flow_batch_dims_and_errors():
    prev = torch.stack([square_frame(10, 10), square_frame(5, 5)]).expand(3, 2, 3, H, W)
    cur = torch.stack([square_frame(12, 10), square_frame(5, 7)]).expand(3, 2, 3, H, W)
    flow = compute_flow(prev, cur)
    assert flow.shape == (3, 2, 2, H, W)
    assert torch.equal(flow[0], flow[2])
    assert flow[0, 0, 0, 12:18, 13:19].mean() > 1.5  # element 0 moved in x
    assert flow[0, 1, 1, 8:13, 6:13].mean() > 1.5  # element 1 moved in y
    with pytest.raises(ValueError, match="unknown backend 'nope'"):
        compute_flow(prev, cur, "nope")
    with pytest.raises(ValueError, match="uint8"):
        compute_flow(prev.float(), cur.float())
    with pytest.raises(ValueError, match="needs a model"):
        compute_flow(prev, cur, "raft")


def test_unknown_backend_lists_valid():
    with pytest.raises(ValueError) as err:
        OpticalFlowTransform(backend="lucas")
    for name in FLOW_BACKENDS:
        assert name in str(err.value)


def test_transform_alone_on_sequence():
    t = OpticalFlowTransform()
    frames = torch.stack([square_frame(4 + i, 8) for i in range(4)])  # [T=4], 1 px/step in x
    td = TensorDict({IMAGE: frames.unsqueeze(0).expand(2, 4, 3, H, W)}, batch_size=[2, 4])
    out = t(td)
    flow = out[FLOW]
    assert flow.shape == (2, 4, 2, H, W) and flow.dtype == torch.float32
    assert torch.count_nonzero(flow[:, 0]) == 0  # zeros at t = 0
    assert inner_mean(flow[0, 1:])[:, 0].sub(1.0).abs().max() < 0.3


def test_transform_forward_episode_boundary_and_errors():
    t = OpticalFlowTransform(episode_key="episode")
    frames = torch.stack([square_frame(4 + i, 8) for i in range(4)])
    td = TensorDict({IMAGE: frames, "episode": torch.tensor([0, 0, 1, 1])}, batch_size=[4])
    flow = t(td)[FLOW]
    assert torch.count_nonzero(flow[0]) == 0 and torch.count_nonzero(flow[2]) == 0
    assert torch.count_nonzero(flow[1]) > 0 and torch.count_nonzero(flow[3]) > 0
    with pytest.raises(ValueError, match="time dimension"):
        OpticalFlowTransform()(TensorDict({IMAGE: frames[0]}, batch_size=[]))
    with pytest.raises(KeyError, match="not found"):
        OpticalFlowTransform()(TensorDict({"other": frames}, batch_size=[4]))
    with pytest.raises(ValueError, match="uint8"):
        OpticalFlowTransform()(TensorDict({IMAGE: frames.float()}, batch_size=[4]))


def test_transform_in_compose_on_sequence():
    t = Compose(OpticalFlowTransform())
    frames = torch.stack([square_frame(4 + i, 8) for i in range(3)])
    flow = t(TensorDict({IMAGE: frames}, batch_size=[3]))[FLOW]
    assert flow.shape == (3, 2, H, W)
    assert torch.equal(flow, OpticalFlowTransform()(TensorDict({IMAGE: frames}, batch_size=[3]))[FLOW])


def test_transformed_env_specs_reset_and_steps():
    env = TransformedEnv(MovingSquareEnv(), OpticalFlowTransform())
    spec = env.observation_spec[FLOW]
    assert isinstance(spec, Unbounded) and spec.shape == (2, H, W) and spec.dtype == torch.float32
    check_env_specs(env)
    td = env.reset()
    assert torch.count_nonzero(td[FLOW]) == 0  # zero flow on reset
    roll = env.rollout(3, break_when_any_done=False)
    flows = roll["next", FLOW]
    assert flows.shape == (3, 2, H, W)
    assert inner_mean(flows)[:, 0].sub(1.0).abs().max() < 0.3  # 1 px/step to the right
    # A fresh reset forgets the last frame: zero flow again, and the first step is again 1 px
    # (not the 4 px jump back to the start position).
    td = env.reset()
    assert torch.count_nonzero(td[FLOW]) == 0
    td = env.step(td.set("action", torch.zeros(1)))
    assert abs(inner_mean(td["next", FLOW])[0].item() - 1.0) < 0.3


def test_transformed_env_in_compose_and_batched_partial_reset():
    env = TransformedEnv(MovingSquareEnv(batch_size=[2]), Compose(OpticalFlowTransform()))
    check_env_specs(env)
    assert env.observation_spec[FLOW].shape == (2, 2, H, W)
    td = env.reset()
    td = env.step(td.set("action", torch.zeros(2, 1)))["next"]
    moved = td[FLOW].clone()
    assert (inner_mean(moved)[:, 0] > 0.7).all()
    # Reset element 0 only, passing the last observation as a collector does (TorchRL keeps the
    # non-reset elements' entries from it): element 0 gets zero flow, element 1 keeps its flow
    # and, inside the transform, its previous frame.
    td_reset = env.reset(td.clone().set("_reset", torch.tensor([[True], [False]])))
    assert torch.count_nonzero(td_reset[FLOW][0]) == 0
    assert torch.equal(td_reset[FLOW][1], moved[1])
    nxt = env.step(td_reset.set("action", torch.zeros(2, 1)))["next"]
    assert (inner_mean(nxt[FLOW])[:, 0].sub(1.0).abs() < 0.3).all()


PREV, ZERO = deferred_flow_keys(FLOW)


def _eager_and_deferred(batch_size):
    eager = TransformedEnv(MovingSquareEnv(batch_size=batch_size), OpticalFlowTransform())
    deferred = TransformedEnv(MovingSquareEnv(batch_size=batch_size), OpticalFlowTransform(deferred=True))
    return eager, deferred


def test_deferred_specs_and_keys():
    _, env = _eager_and_deferred([2])
    check_env_specs(env)
    spec = env.observation_spec
    assert FLOW not in spec.keys()  # nothing computed by the env
    assert spec[PREV].shape == (2, 3, H, W) and spec[PREV].dtype == torch.uint8
    assert isinstance(spec[ZERO], Binary) and spec[ZERO].shape == (2, 1) and spec[ZERO].dtype == torch.bool
    assert deferred_flow_keys(("next", "flow")) == (("next", "flow_prev_frame"), ("next", "flow_is_zero"))


def test_deferred_flow_equals_eager_through_resets():
    # The same flow, bit for bit, at every step of a batched env with a partial reset.
    eager, deferred = _eager_and_deferred([2])
    compute = DeferredFlow()
    a, b = eager.reset(), deferred.reset()
    assert torch.equal(compute(b.clone())[FLOW], a[FLOW])
    assert b[ZERO].all()
    for step in range(4):
        a = eager.step(a.set("action", torch.zeros(2, 1)))["next"]
        b = deferred.step(b.set("action", torch.zeros(2, 1)))["next"]
        assert not b[ZERO].any()
        assert torch.equal(compute(b.clone())[FLOW], a[FLOW]), step
        assert (inner_mean(a[FLOW])[:, 0] > 0.7).all()  # a real flow, not zeros on both sides
    reset = torch.tensor([[True], [False]])
    a = eager.reset(a.clone().set("_reset", reset))
    b = deferred.reset(b.clone().set("_reset", reset))
    assert b[ZERO].reshape(-1).tolist() == [True, False]
    assert torch.equal(compute(b.clone())[FLOW], a[FLOW])
    a = eager.step(a.set("action", torch.zeros(2, 1)))["next"]
    b = deferred.step(b.set("action", torch.zeros(2, 1)))["next"]
    assert torch.equal(compute(b.clone())[FLOW], a[FLOW])


def test_deferred_flow_passes_what_it_cannot_or_need_not_compute():
    compute = DeferredFlow()
    frames = torch.stack([square_frame(4, 8), square_frame(5, 8)])
    given = TensorDict({IMAGE: frames, FLOW: torch.ones(2, 2, H, W)}, [2])
    assert torch.equal(compute(given)[FLOW], torch.ones(2, 2, H, W))  # an eager env's flow stays
    bare = TensorDict({IMAGE: frames}, [2])
    assert FLOW not in compute(bare).keys()  # no frame pair: nothing to compute from
    pair = TensorDict({IMAGE: frames[1:], PREV: frames[:1], ZERO: torch.tensor([[False]])}, [1])
    assert torch.equal(compute(pair)[FLOW], compute_flow(frames[:1], frames[1:]))


def test_with_package_env():
    env = TransformedEnv(envs.make_env(image_size=64, seed=0), OpticalFlowTransform())
    check_env_specs(env)
    td = env.reset()
    assert torch.count_nonzero(td[FLOW]) == 0
    roll = env.rollout(6, policy=envs.make_expert(env.base_env, seed=0), break_when_any_done=False)
    flows = roll["next", FLOW]
    assert flows.shape == (6, 2, 64, 64)
    # The gripper moves under the expert: the camera sees motion, the static table does not.
    assert flows.abs().amax() > 0.5
    assert (flows.norm(dim=-3) > 0.5).float().mean() < 0.5


def test_on_replay_buffer_sample():
    rb = ReplayBuffer(storage=LazyTensorStorage(10), batch_size=2, transform=OpticalFlowTransform())
    frames = torch.stack([square_frame(4 + i, 8) for i in range(5)])
    # Store sequences [N, T]: each sample is a trajectory window of T=5 frames.
    rb.extend(TensorDict({IMAGE: frames.expand(3, 5, 3, H, W).clone()}, batch_size=[3]))
    sample = rb.sample()
    assert sample[FLOW].shape == (2, 5, 2, H, W)
    assert torch.count_nonzero(sample[FLOW][:, 0]) == 0
    assert inner_mean(sample[FLOW][:, 1:])[..., 0].sub(1.0).abs().max() < 0.3
    assert FLOW not in rb.storage[:].keys(True)  # computed on sampling, not stored


def test_raft_missing_torchvision_names_extra(monkeypatch):
    # A None entry in sys.modules makes the import fail as if torchvision were not installed.
    monkeypatch.setitem(sys.modules, "torchvision", None)
    monkeypatch.setitem(sys.modules, "torchvision.models", None)
    monkeypatch.setitem(sys.modules, "torchvision.models.optical_flow", None)
    with pytest.raises(ImportError, match=r"pip install ppl_rl\[raft\]"):
        OpticalFlowTransform(backend="raft")


class _ConstantRaft(torch.nn.Module):
    """Stands in for raft_small: predicts a constant flow (4, -2) px at the size it is fed."""

    def __init__(self):
        super().__init__()
        self.w = torch.nn.Parameter(torch.zeros(1))
        self.seen = []

    def forward(self, a, b, num_flow_updates=12):
        self.seen.append(tuple(a.shape))
        assert a.min() >= -1.0 and a.max() <= 1.0
        flow = torch.zeros(a.shape[0], 2, *a.shape[-2:])
        flow[:, 0], flow[:, 1] = 4.0, -2.0
        return [flow * 0.5, flow]


def test_raft_resizes_and_rescales(monkeypatch, tmp_path):
    fake = types.ModuleType("torchvision.models.optical_flow")
    made = []
    fake.raft_small = lambda weights=None, progress=False: made.append(_ConstantRaft()) or made[-1]
    monkeypatch.setitem(sys.modules, "torchvision", types.ModuleType("torchvision"))
    monkeypatch.setitem(sys.modules, "torchvision.models", types.ModuleType("torchvision.models"))
    monkeypatch.setitem(sys.modules, "torchvision.models.optical_flow", fake)
    raft = RaftFlow(weights=None)
    prev = torch.zeros(2, 3, 32, 64, dtype=torch.uint8)
    flow = raft(prev, prev)
    assert made[0].seen == [(2, 3, 128, 128)]  # upsampled to RAFT's minimum size
    assert flow.shape == (2, 2, 32, 64)
    # Flow predicted at 128x128 is expressed back in pixels of the 32x64 frame.
    assert torch.allclose(flow[:, 0], torch.full((2, 32, 64), 4.0 * 64 / 128))
    assert torch.allclose(flow[:, 1], torch.full((2, 32, 64), -2.0 * 32 / 128))
    raft.train()
    assert not raft.model.training and not any(p.requires_grad for p in raft.parameters())
    # Local weights file round trip, and a clear error for a missing one.
    path = tmp_path / "raft.pt"
    torch.save({"w": torch.ones(1)}, path)
    assert RaftFlow(weights=path).model.w.item() == 1.0
    with pytest.raises(FileNotFoundError, match="does not exist"):
        RaftFlow(weights=tmp_path / "missing.pt")
    t = OpticalFlowTransform(backend="raft")
    seq = torch.zeros(3, 3, 32, 32, dtype=torch.uint8)
    out = t(TensorDict({IMAGE: seq}, batch_size=[3]))[FLOW]
    assert torch.count_nonzero(out[0]) == 0 and torch.allclose(out[1:, 0], torch.tensor(1.0))


def test_transform_pickles_for_worker_processes():
    import pickle

    t = pickle.loads(pickle.dumps(OpticalFlowTransform(backend="farneback")))
    frames = torch.stack([square_frame(4 + i, 8) for i in range(2)])
    flow = t(TensorDict({IMAGE: frames}, batch_size=[2]))[FLOW]
    assert abs(inner_mean(flow[1])[0].item() - 1.0) < 0.3


def test_batch_split_over_threads_changes_nothing(monkeypatch):
    import ppl_rl.modules.flow as flow_mod

    g = torch.Generator().manual_seed(0)
    a = torch.randint(0, 255, (12, 3, 32, 32), dtype=torch.uint8, generator=g)
    b = torch.roll(a, 2, dims=-1)
    threaded = flow_mod.compute_flow(a, b)  # 12 pairs >= _PARALLEL_PAIRS: split over threads
    one_by_one = torch.stack([flow_mod.compute_flow(a[i], b[i]) for i in range(12)])
    assert torch.equal(threaded, one_by_one)

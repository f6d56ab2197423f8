"""DiffusionPolicy, DiffusionChunkPlanner, ChunkDiffusionActor (TorchRL's MultiStepActorWrapper), Normalizer,
encoders and EMA."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from ppl_rl.config import ConfigError
from ppl_rl.keys import (
    ACTION,
    ACTION_CHUNK,
    EPISODE_SEED,
    EPISODE_STEP,
    IMAGE_HISTORY,
    IS_INIT,
    PROMPT,
    STATE,
    STATE_HISTORY,
    TEXT_EMBEDDING,
)
from ppl_rl.modules.actor import (
    EMA,
    ChunkDiffusionActor,
    DiffusionChunkPlanner,
    DiffusionPolicy,
    DiffusionPolicyConfig,
)
from ppl_rl.modules.encoders import ImageEncoder, StateEncoder, TextProjection
from ppl_rl.modules.normalize import Normalizer

S, A, DT = 6, 4, 16
STATS = {
    STATE: {
        "min": -2 * torch.ones(S),
        "max": 2 * torch.ones(S),
        "mean": torch.zeros(S),
        "std": torch.ones(S),
    },
    ACTION: {"min": -torch.ones(A), "max": torch.ones(A), "mean": torch.zeros(A), "std": torch.ones(A)},
}


def _policy(**kw) -> DiffusionPolicy:
    cfg = {"state_dim": S, "action_dim": A, "text_dim": DT, "d_model": 32, "n_layers": 2, "n_heads": 4}
    policy = DiffusionPolicy(**{**cfg, **kw})
    policy.set_normalization_stats(STATS)
    return policy.eval()


def _obs(b: int) -> TensorDict:
    return TensorDict({STATE_HISTORY: torch.randn(b, 2, S), TEXT_EMBEDDING: torch.randn(b, DT)}, [b])


# ---------------------------------------------------------------- normaliser
@pytest.mark.parametrize("mode", ["min_max", "mean_std"])
def test_normalizer_round_trip(mode):
    stats = {
        "x": {
            "min": torch.tensor([0.0, -3.0, 5.0]),
            "max": torch.tensor([2.0, 3.0, 5.0]),
            "mean": torch.tensor([1.0, 0.0, 5.0]),
            "std": torch.tensor([0.5, 2.0, 0.0]),
        }
    }
    norm = Normalizer({"x": mode}, {"x": [3]}, stats=stats)
    x = torch.randn(7, 3) + torch.tensor([1.0, 0.0, 5.0])
    assert torch.allclose(norm.unnormalize("x", norm.normalize("x", x)), x, atol=1e-4)
    if mode == "min_max":
        y = norm.normalize("x", torch.tensor([[0.0, -3.0, 5.0], [2.0, 3.0, 5.0]]))
        assert torch.allclose(y, torch.tensor([[-1.0, -1.0, 0.0], [1.0, 1.0, 0.0]]))  # constant dim -> 0


def test_normalizer_errors_and_state_dict():
    norm = Normalizer({"x": "min_max"}, {"x": [2]})
    with pytest.raises(RuntimeError, match="not set"):
        norm.normalize("x", torch.zeros(2))
    with pytest.raises(KeyError, match="unknown normalised key"):
        norm.normalize("y", torch.zeros(2))
    with pytest.raises(ValueError, match="shape"):
        norm.set_stats({"x": {"min": torch.zeros(3), "max": torch.ones(3)}})
    with pytest.raises(KeyError, match="'max'"):
        norm.set_stats({"x": {"min": torch.zeros(2)}})
    norm.set_stats({"x": {"min": torch.zeros(2), "max": torch.ones(2)}})
    fresh = Normalizer({"x": "min_max"}, {"x": [2]})
    fresh.load_state_dict(norm.state_dict())
    assert torch.equal(fresh.normalize("x", torch.ones(2)), torch.ones(2))


def test_encoders_shapes():
    assert StateEncoder(S, 32)(torch.randn(3, 2, S)).shape == (3, 2, 32)
    assert ImageEncoder(32, groups=4, channels=(8, 8))(
        torch.randint(0, 255, (3, 2, 3, 32, 32), dtype=torch.uint8)
    ).shape == (3, 2, 32)
    assert TextProjection(DT, 32)(torch.randn(3, DT)).shape == (3, 1, 32)
    with pytest.raises(ValueError, match="state history"):
        StateEncoder(S, 32)(torch.randn(3, S))


def test_the_small_image_stem_reads_16_by_16_maps_with_fewer_flops():
    from torch.utils.flop_counter import FlopCounterMode

    from ppl_rl.modules.encoders import IMAGE_STEMS

    frames = torch.randint(0, 255, (2, 2, 3, 64, 64), dtype=torch.uint8)
    flops = {}
    for name, (channels, strides) in IMAGE_STEMS.items():
        enc = ImageEncoder(32, channels=channels, strides=strides)
        assert enc.conv(frames.flatten(0, 1).float()).shape[-2:] == ((32, 32) if name == "dp" else (16, 16))
        with FlopCounterMode(display=False) as counter:
            assert enc(frames).shape == (2, 2, 32)
        flops[name] = counter.get_total_flops()
    assert flops["dp"] > 5 * flops["small"]
    policy = _policy(image_shape=(3, 64, 64), image_encoder="small")
    assert [m.stride for m in policy.image_encoder.conv if isinstance(m, torch.nn.Conv2d)][:3] == [(2, 2), (2, 2), (1, 1)]
    with pytest.raises(ValueError, match="image_encoder"):
        _policy(image_shape=(3, 64, 64), image_encoder="resnet")
    with pytest.raises(ValueError, match="strides"):
        ImageEncoder(32, channels=(8, 8), strides=(2,))


def test_random_shift_moves_every_frame_of_a_sample_by_one_offset_within_the_padding():
    from ppl_rl.modules.encoders import random_shift

    torch.manual_seed(0)
    x = torch.rand(64, 2, 3, 12, 12)
    assert random_shift(x, 0) is x
    y = random_shift(x, 3, generator=torch.Generator().manual_seed(1))
    assert y.shape == x.shape
    padded = torch.nn.functional.pad(x.flatten(0, 1), (3, 3, 3, 3), mode="replicate").view(64, 2, 3, 18, 18)
    offsets = set()
    for b in range(64):  # each sample is one crop of its padded frames, the same for both frames
        hits = [(i, j) for i in range(7) for j in range(7) if torch.equal(padded[b, :, :, i:i + 12, j:j + 12], y[b])]
        assert hits, f"sample {b} is no crop of its padded frames"
        offsets.add(hits[0])
    assert len(offsets) > 10  # offsets drawn per sample, over the whole range
    assert {i for i, _ in offsets} >= {0, 6} and {j for _, j in offsets} >= {0, 6}
    assert torch.equal(y, random_shift(x, 3, generator=torch.Generator().manual_seed(1)))


def test_image_shift_applies_in_training_mode_only():
    frames = torch.randint(0, 255, (4, 2, 3, 32, 32), dtype=torch.uint8)
    policy = _policy(image_shape=(3, 32, 32), image_shift=4)
    enc = policy.image_encoder
    assert enc.shift == 4
    plain = ImageEncoder(32, shift=0)
    plain.load_state_dict(ImageEncoder(32, shift=4).state_dict())  # same parameters, no shift
    shifted = ImageEncoder(32, shift=4)
    shifted.load_state_dict(plain.state_dict())
    shifted.eval(), plain.eval()
    assert torch.equal(shifted(frames), plain(frames))  # eval mode: the frames as they are
    shifted.train()
    torch.manual_seed(0)
    assert not torch.allclose(shifted(frames), plain(frames))
    with pytest.raises(ValueError, match="image_shift"):
        _policy(image_shape=(3, 32, 32), image_shift=-1)
    with pytest.raises(ValueError, match="shift"):
        ImageEncoder(32, shift=-2)


# ---------------------------------------------------------------- policy
def test_config_validation():
    with pytest.raises(ValueError, match="n_action_steps"):
        DiffusionPolicyConfig(state_dim=S, action_dim=A, n_action_steps=17)
    with pytest.raises(ValueError, match="ffn"):
        DiffusionPolicyConfig(state_dim=S, action_dim=A, ffn="dense")
    with pytest.raises(ValueError) as info:
        DiffusionPolicyConfig(state_dim=S, action_dim=A, d_model=30, n_heads=4)
    # The experiment's checks, named without the "policy." prefix; a plain ValueError (a caller's
    # bug keeps its traceback in the recipes), not a ConfigError.
    assert str(info.value) == "DiffusionPolicyConfig: d_model=30: must be divisible by n_heads=4"
    assert not isinstance(info.value, ConfigError)
    with pytest.raises(ValueError, match=r"^DiffusionPolicyConfig: prediction_type=v: .*: sample, epsilon$"):
        DiffusionPolicyConfig(state_dim=S, action_dim=A, prediction_type="v")
    with pytest.raises(ValueError, match=r"^DiffusionPolicyConfig: state_dim=0: must be an integer >= 1$"):
        DiffusionPolicyConfig(state_dim=0, action_dim=A)
    assert (
        DiffusionPolicyConfig(state_dim=S, action_dim=A, text_dim=DT, image_shape=(3, 32, 32)).n_cond_tokens
        == 5
    )


def test_predict_chunk_shapes_and_seeded_determinism():
    policy = _policy()
    obs, prompt = _obs(3), torch.randn(3, 2, 8, 32)
    a = policy.predict_chunk(obs, prompt, generator=torch.Generator().manual_seed(0))
    b = policy.predict_chunk(obs, prompt, generator=torch.Generator().manual_seed(0))
    c = policy.predict_chunk(obs, prompt, generator=torch.Generator().manual_seed(1))
    assert a.shape == (3, 16, A)
    assert torch.equal(a, b) and not torch.allclose(a, c)
    assert (a.abs() <= 1.0 + 1e-5).all()  # clip_sample keeps actions in the data range


def test_policy_with_images_and_missing_keys():
    policy = _policy(image_shape=(3, 32, 32))
    obs = _obs(2)
    with pytest.raises(KeyError, match="image"):
        policy.predict_chunk(obs)
    obs[IMAGE_HISTORY] = torch.randint(0, 255, (2, 2, 3, 32, 32), dtype=torch.uint8)
    assert policy.predict_chunk(obs).shape == (2, 16, A)
    with pytest.raises(KeyError, match="text_embedding"):
        _policy().predict_chunk(TensorDict({STATE_HISTORY: torch.randn(2, 2, S)}, [2]))


def test_unset_stats_raise():
    policy = DiffusionPolicy(state_dim=S, action_dim=A, d_model=32, n_layers=1)
    with pytest.raises(RuntimeError, match="not set"):
        policy.predict_chunk({STATE_HISTORY: torch.randn(1, 2, S)})


def test_save_load_round_trip(tmp_path):
    policy = _policy()
    path = tmp_path / "policy.pt"
    torch.save({"config": policy.config.to_dict(), "state_dict": policy.state_dict()}, path)
    ckpt = torch.load(path)
    loaded = DiffusionPolicy(DiffusionPolicyConfig(**ckpt["config"])).eval()
    loaded.load_state_dict(ckpt["state_dict"])  # stats come back from the buffers
    obs = _obs(2)
    g = lambda: torch.Generator().manual_seed(3)
    assert torch.equal(loaded.predict_chunk(obs, generator=g()), policy.predict_chunk(obs, generator=g()))


# ---------------------------------------------------------------- actor
class _CountingPolicy:
    """Wraps predict_chunk to count planning calls and remember the batch sizes."""

    def __init__(self, policy):
        self.calls = []
        self.inner = policy.predict_chunk

        def predict(obs, prompt=None, generator=None, noise=None, state_map=None, token_map=None):
            self.calls.append((obs.batch_size[0], None if prompt is None else prompt.shape))
            return self.inner(obs, prompt, generator, noise, state_map, token_map)

        policy.predict_chunk = predict


def _first_step(td: TensorDict) -> TensorDict:
    td[IS_INIT] = torch.ones(*td.batch_size, 1, dtype=torch.bool)
    return td


def _next_step(out: TensorDict) -> TensorDict:
    """The actor's output as the next step's input (as a rollout keeps it): not a first step."""
    out[IS_INIT] = torch.zeros(*out.batch_size, 1, dtype=torch.bool)
    return out


def test_actor_is_torchrl_multistep_wrapper_and_does_not_shadow_torchrl_names():
    import torchrl.modules
    import torchrl.objectives

    import ppl_rl.modules
    import ppl_rl.objectives

    actor = ChunkDiffusionActor(_policy())
    assert isinstance(actor, torchrl.modules.MultiStepActorWrapper)
    assert isinstance(actor.planner, DiffusionChunkPlanner) and actor.planner.out_keys == [ACTION_CHUNK]
    ours = set(ppl_rl.modules.__all__) | set(ppl_rl.objectives.__all__)
    assert not ours & (set(dir(torchrl.modules)) | set(dir(torchrl.objectives)))


def test_actor_queue_executes_n_action_steps_then_replans():
    policy = _policy()
    counter = _CountingPolicy(policy)
    actor = ChunkDiffusionActor(policy, seed=0, min_plan_rows=1)
    assert ACTION in actor.out_keys and ACTION_CHUNK in actor.out_keys
    td = _first_step(TensorDict({STATE_HISTORY: torch.randn(2, S), TEXT_EMBEDDING: torch.randn(DT)}, []))
    actions, chunks = [], []
    for _ in range(9):
        td = actor(td)
        actions.append(td[ACTION])
        chunks.append(td[ACTION_CHUNK])
        td = _next_step(td)
    assert td[ACTION].shape == (A,) and td[ACTION_CHUNK].shape == (16, A)
    assert len(counter.calls) == 2  # planned at step 0 and step 8
    for i in range(8):
        assert torch.equal(actions[i], chunks[0][i])  # executes chunk[0:n_action_steps]
    assert torch.equal(actions[8], chunks[8][0]) and not torch.equal(chunks[8], chunks[0])


def test_actor_is_init_replans_only_flagged_rows():
    policy = _policy()
    counter = _CountingPolicy(policy)
    actor = ChunkDiffusionActor(policy, n_action_steps=4, seed=0, min_plan_rows=1)
    td = actor(_first_step(_obs(3)))
    td[IS_INIT] = torch.tensor([[False], [True], [False]])
    out = actor(td)
    assert counter.calls[-1][0] == 1 and len(counter.calls) == 2
    assert torch.equal(out[ACTION][1], out[ACTION_CHUNK][1, 0])  # row 1 restarted its chunk
    assert torch.equal(out[ACTION][0], out[ACTION_CHUNK][0, 1])  # row 0 went on
    td = actor(_next_step(out))
    td = actor(_next_step(td))
    assert len(counter.calls) == 2
    actor(_next_step(td))  # rows 0 and 2 have executed n_action_steps=4 actions
    assert counter.calls[-1][0] == 2


def test_one_actor_serves_two_envs():
    # The queue lives in each env's TensorDict: interleaving two streams changes neither.
    policy = _policy()
    actor = ChunkDiffusionActor(policy, min_plan_rows=1)
    seeded = lambda td, s: td.update({EPISODE_SEED: torch.full((td.shape[0], 1), s),
                                      EPISODE_STEP: torch.zeros(td.shape[0], 1, dtype=torch.long)})
    a, b = _first_step(seeded(_obs(2), 1)), _first_step(seeded(_obs(5), 2))
    alone = []
    x = a.clone()
    for t in range(10):
        x = actor(x)
        alone.append(x[ACTION].clone())
        x = _next_step(x)
        x[EPISODE_STEP] += 1
    for t in range(10):
        a, b = actor(a), actor(b)
        assert torch.equal(a[ACTION], alone[t])
        a, b = _next_step(a), _next_step(b)
        a[EPISODE_STEP] += 1
        b[EPISODE_STEP] += 1


def test_actor_prompt_module_runs_once_per_chunk():
    policy = _policy()
    counter = _CountingPolicy(policy)
    runs = []

    class FakePromptModule(torch.nn.Module):
        in_keys = (TEXT_EMBEDDING,)
        out_keys = (PROMPT,)

        def forward(self, td):
            runs.append(td.batch_size[0])
            td[PROMPT] = td[TEXT_EMBEDDING][:, None, None, :].expand(-1, 2, 8, -1).repeat(1, 1, 1, 2)
            return td

    actor = ChunkDiffusionActor(policy, prompt_module=FakePromptModule(), seed=0, min_plan_rows=1)
    td = _first_step(_obs(2))
    for _ in range(8):
        td = _next_step(actor(td))
    assert runs == [2] and counter.calls[0][1] == (2, 2, 8, 32)
    assert PROMPT not in td.keys()  # the planner's intermediate outputs stay in the planner


def test_actor_seeded_sampling_is_reproducible():
    policy = _policy()
    td = _obs(2)
    a = DiffusionChunkPlanner(policy, seed=7)(td.clone())[ACTION_CHUNK]
    b = DiffusionChunkPlanner(policy, seed=7)(td.clone())[ACTION_CHUNK]
    assert torch.equal(a, b)


# ---------------------------------------------------------------- EMA
def test_ema_update_copy_and_context():
    net = torch.nn.Linear(3, 2)
    ema = EMA(net, decay=0.5)
    start = net.weight.detach().clone()
    with torch.no_grad():
        net.weight.add_(1.0)
    ema.update()  # first update copies
    with torch.no_grad():
        net.weight.add_(1.0)
    ema.update()
    expected = start + 1.5
    with ema.average_parameters():
        assert torch.allclose(net.weight, expected)
    assert torch.allclose(net.weight, start + 2.0)  # restored
    state = ema.state_dict()
    other = EMA(torch.nn.Linear(3, 2), decay=0.5)
    other.load_state_dict(state)
    target = torch.nn.Linear(3, 2)
    other.copy_to(target)
    assert torch.allclose(target.weight, expected)
    with pytest.raises(RuntimeError, match="build a new EMA"):
        ema.copy_to(torch.nn.Sequential(torch.nn.Linear(3, 2), torch.nn.Linear(2, 2)))


def test_actor_with_scoped_prompt_pool_pipeline():
    from tensordict.nn import TensorDictModule, TensorDictSequential

    from ppl_rl.keys import PROMPT_QUERY, SKILL_ID
    from ppl_rl.modules.prompt_pool import PrimitivePromptPool

    policy = _policy()
    pool = PrimitivePromptPool(4, n_layers=2, prompt_length=8, embed_dim=32, query_dim=8)
    pool.register_skill(0)
    pipeline = TensorDictSequential(
        TensorDictModule(torch.nn.Linear(DT, 8), [TEXT_EMBEDDING], [PROMPT_QUERY]), pool
    )
    actor = ChunkDiffusionActor(policy, prompt_module=pipeline, seed=0)
    pool.mode = "scoped"  # switched after the actor was built: the skill id must still reach it
    td = _obs(2)
    td[SKILL_ID] = torch.zeros(2, 1, dtype=torch.long)
    out = actor(_first_step(td.clone()))
    assert out[ACTION].shape == (2, A)
    reference = DiffusionChunkPlanner(policy, seed=0)
    td_prompt = pipeline(td.clone())
    assert torch.equal(reference(td_prompt)[ACTION_CHUNK], out[ACTION_CHUNK])


def test_actor_in_a_torchrl_rollout_replans_on_reset():
    from torchrl.data import Bounded, Composite, Unbounded
    from torchrl.envs import (
        CatFrames,
        Compose,
        EnvBase,
        InitTracker,
        StepCounter,
        TransformedEnv,
        UnsqueezeTransform,
    )

    from ppl_rl.keys import DONE, OBSERVATION, REWARD, TERMINATED

    class PointEnv(EnvBase):
        def __init__(self):
            super().__init__(batch_size=torch.Size([]))
            self.observation_spec = Composite({STATE: Unbounded(shape=(S,))})
            self.action_spec = Bounded(-1.0, 1.0, shape=(A,))
            self.reward_spec = Unbounded(shape=(1,))

        def _reset(self, td=None):
            self.pos = torch.zeros(S)
            return TensorDict({STATE: self.pos.clone()}, [])

        def _step(self, td):
            self.pos[:A] += 0.1 * td[ACTION]
            return TensorDict(
                {
                    STATE: self.pos.clone(),
                    REWARD: torch.zeros(1),
                    DONE: torch.tensor([False]),
                    TERMINATED: torch.tensor([False]),
                },
                [],
            )

        def _set_seed(self, seed):
            pass

    step_key = (OBSERVATION, "state_step")
    env = TransformedEnv(
        PointEnv(),
        Compose(
            InitTracker(),
            UnsqueezeTransform(dim=-2, in_keys=[STATE], out_keys=[step_key]),
            CatFrames(N=2, dim=-2, in_keys=[step_key], out_keys=[STATE_HISTORY]),
            StepCounter(max_steps=10),
        ),
    )
    policy = _policy(text_dim=0)
    counter = _CountingPolicy(policy)
    rollout = env.rollout(25, ChunkDiffusionActor(policy, seed=0), break_when_any_done=False)
    assert rollout[ACTION].shape == (25, A) and rollout[ACTION_CHUNK].shape == (25, 16, A)
    # Plans at steps 0 and 8, at the reset of step 10, then 18, and the reset of step 20.
    assert len(counter.calls) == 5
    assert torch.equal(rollout[ACTION][10], rollout[ACTION_CHUNK][10, 0])
    assert torch.equal(rollout[ACTION][9], rollout[ACTION_CHUNK][9, 1])


def test_a_chunk_planned_alone_equals_it_planned_beside_others():
    # Why planning pads to min_plan_rows: without it, a 1-row GEMM takes another MKL path.
    policy = _policy(d_model=64, n_heads=4)
    obs = _obs(20)
    obs[EPISODE_SEED] = torch.arange(100, 120)[:, None]
    obs[EPISODE_STEP] = torch.full((20, 1), 8)
    planner = DiffusionChunkPlanner(policy)
    one = planner(obs[3:4].clone())[ACTION_CHUNK][0]
    many = planner(obs.clone())[ACTION_CHUNK][3]
    assert torch.equal(one, many)


def test_episode_noise_stream_is_draw_step_over_n_action_steps():
    # Row i at step t samples draw t // n_action_steps of a generator seeded with its episode seed.
    policy = _policy()
    obs = _obs(2)
    obs[EPISODE_SEED] = torch.tensor([[5], [6]])
    obs[EPISODE_STEP] = torch.tensor([[0], [16]])
    planner = DiffusionChunkPlanner(policy, min_plan_rows=1)
    g5, g6 = torch.Generator().manual_seed(5), torch.Generator().manual_seed(6)
    noise6 = [torch.randn(16, A, generator=g6) for _ in range(3)][-1]
    noise = torch.stack([torch.randn(16, A, generator=g5), noise6])
    assert torch.equal(planner(obs.clone())[ACTION_CHUNK], policy.predict_chunk(obs, noise=noise))
    del obs[EPISODE_STEP]
    with pytest.raises(KeyError, match="step"):
        planner(obs)


def test_padding_rows_are_dropped():
    policy = _policy()
    counter = _CountingPolicy(policy)
    planner = DiffusionChunkPlanner(policy, seed=0)  # min_plan_rows=16
    obs = _obs(3)
    out = planner(obs.clone())
    assert counter.calls[-1][0] == 16 and out[ACTION_CHUNK].shape == (3, 16, A)
    # The padding copies row 0; rows 1 and 2 are the real ones, not copies.
    assert not torch.equal(out[ACTION_CHUNK][1], out[ACTION_CHUNK][0])
    with pytest.raises(ValueError, match="min_plan_rows"):
        DiffusionChunkPlanner(policy, min_plan_rows=0)


def test_a_state_map_is_what_the_encoder_reads():
    # s + W s with W = P - I (P swapping state dims 0 and 1) reads the swapped state: the policy
    # then plans what it plans for an observation whose two dims are swapped (min-max stats equal
    # per dimension, so normalising commutes with the swap).
    policy = DiffusionPolicy(state_dim=4, action_dim=2, d_model=16, n_layers=1).eval()
    policy.set_normalization_stats({"state": dict(min=-torch.ones(4), max=torch.ones(4)),
                                    "action": dict(min=-torch.ones(2), max=torch.ones(2))})
    state = torch.rand(3, 2, 4) * 2 - 1
    swap = torch.eye(4)[[1, 0, 2, 3]]
    noise = torch.randn(3, policy.config.horizon, 2)
    mapped = policy.predict_chunk({STATE_HISTORY: state}, noise=noise, state_map=(swap - torch.eye(4)).expand(3, 4, 4))
    swapped = policy.predict_chunk({STATE_HISTORY: state[..., [1, 0, 2, 3]]}, noise=noise)
    assert torch.allclose(mapped, swapped, atol=1e-5)
    # Not vacuous: the map changes the condition tokens (an untrained policy barely reads them).
    tokens = policy.encode_obs({STATE_HISTORY: state})
    assert not torch.allclose(policy.encode_obs({STATE_HISTORY: state}, (swap - torch.eye(4)).expand(3, 4, 4)), tokens)
    with pytest.raises(ValueError, match=r"state_map must be \[3, 4, 4\]"):
        policy.predict_chunk({STATE_HISTORY: state}, noise=noise, state_map=torch.zeros(3, 4))


def test_a_token_map_is_what_the_condition_mlp_reads():
    policy = DiffusionPolicy(state_dim=4, action_dim=2, d_model=16, n_layers=1).eval()
    policy.set_normalization_stats({"state": dict(min=-torch.ones(4), max=torch.ones(4)),
                                    "action": dict(min=-torch.ones(2), max=torch.ones(2))})
    obs = {STATE_HISTORY: torch.rand(3, 2, 4) * 2 - 1}
    tokens = policy.encode_obs(obs)
    w = torch.randn(3, 16, 16) * 0.1
    assert torch.allclose(policy.encode_obs(obs, token_map=w), tokens + torch.einsum("bij,btj->bti", w, tokens))
    noise = torch.randn(3, policy.config.horizon, 2)
    plain = policy.predict_chunk(obs, noise=noise)
    assert torch.equal(policy.predict_chunk(obs, noise=noise, token_map=torch.zeros(3, 16, 16)), plain)
    assert not torch.allclose(policy.predict_chunk(obs, noise=noise, token_map=w), plain)
    with pytest.raises(ValueError, match=r"token_map must be \[3, 16, 16\]"):
        policy.predict_chunk(obs, noise=noise, token_map=torch.zeros(3, 4, 4))

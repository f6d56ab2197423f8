"""Training and evaluation build the same policy inputs.

The features a policy reads are built twice: for training from the stored demonstrations
(:class:`~ppl_rl.data.dataset.DemoDataset` windows: index arithmetic over the memory map, flow
precomputed at collection and stored as float16, the instruction embedded once), and for
evaluation by env transforms (:func:`~ppl_rl.builders.make_policy_env`: ``InitTracker``,
``OpticalFlowTransform``, a ``CatFrames`` state history; the text embedded by the policy's
:class:`~ppl_rl.modules.text.TextEmbedding` module). Here each stored demo episode is replayed,
action for action, through the evaluation env from the episode's seed, and the policy inputs of
every step are compared with the training window of the same step.
"""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import step_mdp

from ppl_rl import keys
from ppl_rl.builders import make_policy_env, make_text_encoder
from ppl_rl.config import load_config
from ppl_rl.data.collect import collect_demos
from ppl_rl.data.dataset import _PAD_AFTER, _SRC, DemoDataset

SKILL = "grasp_cube"
SIZE = 32


@pytest.fixture(scope="module")
def cfg():
    return load_config(["profile=smoke", f"env.image_size={SIZE}"])


@pytest.fixture(scope="module")
def dataset(cfg, tmp_path_factory):
    root = tmp_path_factory.mktemp("demos")
    collect_demos(suite=cfg.env.suite, skills=[SKILL], episodes=2, image_size=SIZE, seed=0, out=root,
                  lighting=cfg.env.lighting, flow_backend=cfg.data.flow_backend, progress=False)
    # A text encoder of its own, as a resumed run would build: the policy's is another instance.
    return DemoDataset(root, SKILL, n_obs_steps=cfg.policy.n_obs_steps, horizon=cfg.policy.horizon,
                       text_encoder=make_text_encoder(cfg), suite=cfg.env.suite, seed=0, with_image=True)


def training_window(ds: DemoDataset, episode: int, t: int) -> TensorDict:
    """The window whose last observation step is step ``t`` of ``episode``, as training draws it.

    The slice sampler draws an episode, then a start inside that episode's run of the dataset's
    window table; the window of last observation step ``t`` starts ``t`` rows into the run (the run
    begins ``n_obs_steps - 1`` padding rows before step 0). Those rows go through the dataset's own
    ``_gather``, the transform of its replay buffer.
    """
    table = ds.replay_buffer.storage[:]
    padded = ds.episode_lengths + ds.slice_len - 1
    start = int(padded[:episode].sum()) + t
    rows = table[start: start + ds.slice_len]
    assert (rows[keys.EPISODE] == episode).all()
    window = ds._gather(rows.select(_SRC, _PAD_AFTER))[0]
    assert int(window[keys.EPISODE]) == episode and int(window[keys.STEP]) == t
    return window


def expected_history(ds: DemoDataset, episode: int, t: int) -> torch.Tensor:
    """State history of step ``t`` by the documented rule: steps before 0 repeat step 0."""
    states = ds.episode(episode)[keys.STATE]
    steps = [max(t - k, 0) for k in range(ds.n_obs_steps - 1, -1, -1)]
    return states[steps]


def assert_flow_matches(live: torch.Tensor, stored: torch.Tensor, where: str) -> None:
    # Stored as float16, computed live as float32: the stored value is the live one rounded.
    assert live.dtype == torch.float32, where
    if not torch.equal(live.half().float(), stored):
        err = (live - stored).abs().max().item()
        # float16 keeps 11 significant bits: half an ulp is at most |x| * 2**-11.
        tol = (live.abs() * 2.0**-11).clamp_min(2.0**-25)
        bad = ((live - stored).abs() > tol).sum().item()
        pytest.fail(f"{where}: live flow differs from the stored one by {err:.3g} px ({bad} entries beyond "
                    "float16 rounding)")


def replay(env, ds: DemoDataset, episode: int):
    """Steps ``env`` from the episode's seed with its stored actions; yields ``(t, observation)``."""
    seed = ds.meta["episode_seeds"][episode]
    actions = ds.episode(episode)[keys.ACTION]
    env.set_seed(seed)  # as collect_demos' rollout_episode does before its rollout
    td = env.reset()
    for t in range(actions.shape[0]):
        yield t, td
        td = step_mdp(env.step(td.set(keys.ACTION, actions[t].clone())))


def test_hand_built_windows_are_the_sampled_ones(dataset):
    # The comparison below is only as good as training_window: every window the sampler draws
    # must be the hand-built window of its (episode, step).
    batch = dataset.sample(48)
    for b in range(batch.shape[0]):
        ref = training_window(dataset, int(batch[b][keys.EPISODE]), int(batch[b][keys.STEP]))
        assert (batch[b] == ref).all(), f"sample {b} is not the window of its (episode, step)"


def test_eval_env_inputs_equal_training_windows(cfg, dataset):
    env = make_policy_env(cfg, SKILL, with_flow=True)
    try:
        # One env for both episodes: the second reset must clear the history and the flow's frame.
        for episode in range(dataset.n_episodes):
            n = 0
            for t, obs in replay(env, dataset, episode):
                where = f"episode {episode}, step {t}"
                window = training_window(dataset, episode, t)
                assert torch.equal(window[keys.STATE_HISTORY], expected_history(dataset, episode, t)), where
                assert bool(obs["is_init"]) == (t == 0), where
                assert torch.equal(obs[keys.IMAGE], window[keys.IMAGE_HISTORY][-1]), f"{where}: image"
                assert torch.equal(obs[keys.STATE], window[keys.STATE]), f"{where}: state"
                assert obs[keys.STATE_HISTORY].shape == (cfg.policy.n_obs_steps, dataset.state_dim)
                assert torch.equal(obs[keys.STATE_HISTORY], window[keys.STATE_HISTORY]), f"{where}: history"
                assert_flow_matches(obs[keys.FLOW], window[keys.FLOW], where)
                n += 1
            assert n == int(dataset.episode_lengths[episode])
    finally:
        env.close()


def test_comparison_sees_an_off_by_one_step(cfg, dataset):
    # Consecutive windows differ, so a history or flow one step late would fail the test above.
    for episode in range(dataset.n_episodes):
        windows = [training_window(dataset, episode, t) for t in range(int(dataset.episode_lengths[episode]))]
        h0 = windows[0][keys.STATE_HISTORY]
        assert torch.equal(h0[0], h0[-1])  # padded by repeating the first observation
        assert torch.count_nonzero(windows[0][keys.FLOW]) == 0
        pairs = list(zip(windows, windows[1:]))
        late = sum(torch.equal(a[keys.STATE_HISTORY], b[keys.STATE_HISTORY]) for a, b in pairs)
        late_flow = sum(torch.equal(a[keys.FLOW], b[keys.FLOW]) for a, b in pairs)
        # (the flow repeats only where nothing in view moves for two steps, e.g. while the gripper closes)
        assert late == 0 and late_flow < len(windows) // 4


def test_batched_eval_env_inputs_equal_training_windows(cfg, dataset):
    # Evaluation steps several episodes at once (eval.n_envs): the same features, per element.
    n = dataset.n_episodes
    env = make_policy_env(cfg, SKILL, with_flow=True, n_envs=n)
    try:
        env.base_env.set_seeds(dataset.meta["episode_seeds"])
        lengths = [int(x) for x in dataset.episode_lengths]
        actions = torch.zeros(n, max(lengths), dataset.action_dim)
        for i in range(n):
            actions[i, : lengths[i]] = dataset.episode(i)[keys.ACTION]
        td = env.reset()
        for t in range(max(lengths)):
            for i in [i for i in range(n) if t < lengths[i]]:
                where = f"element {i}, step {t}"
                window = training_window(dataset, i, t)
                assert torch.equal(td[i][keys.STATE_HISTORY], window[keys.STATE_HISTORY]), f"{where}: history"
                assert_flow_matches(td[i][keys.FLOW], window[keys.FLOW], where)
            td = step_mdp(env.step(td.set(keys.ACTION, actions[:, t].clone())))
    finally:
        env.close()


def test_policy_text_embedding_equals_the_datasets(cfg, dataset):
    env = make_policy_env(cfg, SKILL, with_flow=False, render=False)
    try:
        obs = env.reset()
    finally:
        env.close()
    assert obs[keys.INSTRUCTION] == dataset.instruction
    text = make_text_encoder(cfg)  # the module the evaluation policy starts with
    live = text(obs.clone())[keys.TEXT_EMBEDDING]
    window = training_window(dataset, 0, 0)
    assert live.shape == window[keys.TEXT_EMBEDDING].shape == (text.embed_dim,)
    assert torch.equal(live, window[keys.TEXT_EMBEDDING])
    # Batched: each element's instruction embeds to the same vector.
    batch = torch.stack([obs, obs]).clone()
    assert torch.equal(text(batch)[keys.TEXT_EMBEDDING], window[keys.TEXT_EMBEDDING].expand(2, -1))


def test_proprio_image_policy_inputs_equal_training_windows_and_hold_no_object_state(cfg, dataset):
    # policy.state=proprio, policy.use_image=true: the paper's observation (proprioception, image,
    # instruction). The env's policy inputs equal the windows of a dataset built as the run builds
    # it, and nothing the policy reads holds an object pose.
    from ppl_rl.config import policy_state_dims
    from ppl_rl.lifelong.strategies import make_strategy

    pcfg = load_config(["profile=smoke", f"env.image_size={SIZE}", "policy.use_image=true", "policy.state=proprio"])
    dims = policy_state_dims(pcfg)
    assert dims == [0, 1, 2, 3]
    ds = DemoDataset.from_folder(dataset.path, n_obs_steps=pcfg.policy.n_obs_steps, horizon=pcfg.policy.horizon,
                                 seed=0, with_image=True, state_dims=dims)
    assert ds.state_dim == 4 and torch.equal(ds.stats()[keys.STATE]["max"], dataset.stats()[keys.STATE]["max"][dims])
    env = make_policy_env(pcfg, SKILL, with_flow=True, render=False)
    try:
        for t, obs in replay(env, ds, 0):
            window = training_window(ds, 0, t)
            where = f"step {t}"
            assert torch.equal(obs[keys.STATE_HISTORY], window[keys.STATE_HISTORY]), f"{where}: history"
            assert torch.equal(obs[keys.IMAGE_HISTORY], window[keys.IMAGE_HISTORY]), f"{where}: images"
            assert torch.equal(obs[keys.STATE_HISTORY][-1], obs[keys.STATE][dims]), where
    finally:
        env.close()
    stats = {k: v for k, v in ds.stats().items()}
    s = make_strategy(pcfg, ds.state_dim, ds.action_dim, 32, stats)
    s.setup_pretrain()
    s.register_skill(SKILL, 0)
    from ppl_rl.modules.text import TextEmbedding

    policy = s.eval_policy(TextEmbedding(encoder="tiny-clip", tiny_dim=32), SKILL, 0, mode="scoped", seed=0)
    read = set(policy.in_keys)
    assert keys.IMAGE_HISTORY in read and keys.STATE_HISTORY in read
    assert keys.STATE not in read, read  # the whole state (object poses) is never read
    # The current frame only for the motion-aware query's flow (computed where the policy plans).
    from ppl_rl.modules.flow import DeferredFlow

    assert keys.IMAGE not in read - set(DeferredFlow().in_keys), read
    assert s.policy.config.state_dim == 4 and s.policy.image_encoder is not None
    loss = s.loss(ds.sample(4).set(keys.TEXT_EMBEDDING, torch.zeros(4, 32)))["loss_diffusion"]
    assert torch.isfinite(loss)

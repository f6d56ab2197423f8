"""Windowed sampling, padding, seeding, statistics, multi-skill mixing and replay subsets."""

from __future__ import annotations

import shutil

import pytest
import torch
from demo_synth import ACTION_DIM, SIZE, STATE_DIM, SUITE, synthetic_episode, write_skill

from ppl_rl.data import (
    DemoDataset,
    DemoDatasetError,
    MultiSkillDataset,
    compute_stats,
    make_replay_subset,
    skill_dir,
)
from ppl_rl.keys import (
    ACTION,
    ACTION_IS_PAD,
    EPISODE,
    FLOW,
    IMAGE,
    IMAGE_HISTORY,
    SKILL_ID,
    STATE,
    STATE_HISTORY,
    STEP,
    TEXT_EMBEDDING,
)

LENGTHS = [7, 3, 12]


def _episodes(lengths=LENGTHS, skill_id=0, offset=0.0):
    return [synthetic_episode(i, n, skill_id, offset) for i, n in enumerate(lengths)]


def test_sample_shapes(demo_root):
    ds = DemoDataset(demo_root, "grasp_cube", n_obs_steps=2, horizon=4, seed=0, with_image=True)
    b = ds.sample(8)
    assert b.batch_size == torch.Size([8])
    assert b[STATE_HISTORY].shape == (8, 2, STATE_DIM)
    assert b[STATE].shape == (8, STATE_DIM)
    assert b[FLOW].shape == (8, 2, SIZE, SIZE) and b[FLOW].dtype == torch.float32
    assert b[IMAGE_HISTORY].shape == (8, 2, 3, SIZE, SIZE) and b[IMAGE_HISTORY].dtype == torch.uint8
    assert b[ACTION].shape == (8, 4, ACTION_DIM)
    assert b[ACTION_IS_PAD].shape == (8, 4)
    assert b[SKILL_ID].shape == (8,) and (b[SKILL_ID] == 0).all()
    assert TEXT_EMBEDDING not in b
    assert len(ds) == sum(LENGTHS) and ds.n_episodes == 3
    assert IMAGE_HISTORY not in DemoDataset(demo_root, "grasp_cube", seed=0).sample(2).keys(True)


@pytest.mark.parametrize("pad_action", ["hold", "repeat"])
def test_windows_match_stored_steps(demo_root, pad_action):
    n_obs, horizon = 3, 5
    ds = DemoDataset(demo_root, "grasp_cube", n_obs_steps=n_obs, horizon=horizon, seed=1, with_image=True,
                     pad_action=pad_action)
    eps = _episodes()
    b = ds.sample(256)
    for i in range(256):
        e, t = int(b[EPISODE][i]), int(b[STEP][i])
        ep, n = eps[e], LENGTHS[e]
        obs_steps = [min(max(s, 0), n - 1) for s in range(t - n_obs + 1, t + 1)]  # first obs repeated
        assert torch.equal(b[STATE_HISTORY][i], ep[STATE][obs_steps])
        assert torch.equal(b[STATE][i], ep[STATE][t])
        assert torch.equal(b[IMAGE_HISTORY][i], ep[IMAGE][obs_steps])
        torch.testing.assert_close(b[FLOW][i], ep[FLOW][t], rtol=0, atol=1e-3)
        for k in range(horizon):
            s = t + k
            if s < n:
                assert torch.equal(b[ACTION][i, k], ep[ACTION][s]) and not b[ACTION_IS_PAD][i, k]
            else:
                assert b[ACTION_IS_PAD][i, k]
                last = ep[ACTION][n - 1]
                if pad_action == "hold":  # zero motion, gripper command kept
                    expected = torch.cat([torch.zeros(ACTION_DIM - 1), last[-1:]])
                else:
                    expected = last
                assert torch.equal(b[ACTION][i, k], expected)


def test_every_step_can_be_the_last_observation(demo_root):
    # The 3-step episode is shorter than the window (2 + 16 - 1): padding must still serve it.
    ds = DemoDataset(demo_root, "grasp_cube", n_obs_steps=2, horizon=16, seed=0)
    b = ds.sample(4000)
    seen = set(zip(b[EPISODE].tolist(), b[STEP].tolist()))
    assert seen == {(e, t) for e, n in enumerate(LENGTHS) for t in range(n)}


def test_same_seed_same_batches_and_resume(demo_root):
    a = DemoDataset(demo_root, "grasp_cube", seed=7)
    b = DemoDataset(demo_root, "grasp_cube", seed=7)
    c = DemoDataset(demo_root, "grasp_cube", seed=8)
    first = a.sample(32)
    assert (first == b.sample(32)).all()
    assert not torch.equal(first[STEP], c.sample(32)[STEP])
    # Resume: a run saved after one batch draws, after reload, what it would have drawn.
    state = a.state_dict()
    expected = [a.sample(32) for _ in range(3)]
    resumed = DemoDataset(demo_root, "grasp_cube", seed=123)
    resumed.load_state_dict(state)
    for e in expected:
        assert (resumed.sample(32) == e).all()


def test_text_embedding_computed_once(demo_root):
    class CountingEncoder:
        def __init__(self):
            self.calls = []

        def embed(self, texts):
            self.calls.append(list(texts))
            return torch.arange(6, dtype=torch.float32).expand(len(texts), 6) + len(texts[0])

    enc = CountingEncoder()
    ds = DemoDataset(demo_root, "grasp_cube", text_encoder=enc, seed=0)
    b1, b2 = ds.sample(4), ds.sample(5)
    assert enc.calls == [["grasp cube"]]
    assert b1[TEXT_EMBEDDING].shape == (4, 6) and b2[TEXT_EMBEDDING].shape == (5, 6)
    assert torch.equal(b1[TEXT_EMBEDDING][0], torch.arange(6.0) + len("grasp cube"))


def test_stats_on_hand_made_data(demo_root):
    ds = DemoDataset(demo_root, "grasp_cube", seed=0)
    full = torch.cat(_episodes())
    for key in (STATE, ACTION):
        x = full[key].double()
        st = ds.stats()[key]
        torch.testing.assert_close(st["mean"], x.mean(0).float())
        torch.testing.assert_close(st["std"], x.std(0, unbiased=False).float())
        assert torch.equal(st["min"], x.amin(0).float()) and torch.equal(st["max"], x.amax(0).float())
    assert ds.stats() is ds.stats()  # cached


def test_merged_stats_equal_stats_of_the_union(demo_root):
    a = DemoDataset(demo_root, "grasp_cube", seed=0)
    b = DemoDataset(demo_root, "open_drawer", seed=0)
    union = torch.cat(_episodes() + _episodes([5, 9], 2, 0.5))
    merged = compute_stats([a, b])
    for key in (STATE, ACTION):
        x = union[key].double()
        torch.testing.assert_close(merged[key]["mean"], x.mean(0).float())
        torch.testing.assert_close(merged[key]["std"], x.std(0, unbiased=False).float())
        assert torch.equal(merged[key]["max"], x.amax(0).float())
    assert MultiSkillDataset(demo_root, ["grasp_cube", "open_drawer"], seed=0).stats()[STATE]["mean"].equal(
        merged[STATE]["mean"])


def test_multi_skill_sampling(demo_root):
    ds = MultiSkillDataset(demo_root, ["grasp_cube", "open_drawer"], seed=0, horizon=4)
    b = ds.sample(400)
    counts = torch.bincount(b[SKILL_ID], minlength=3)
    assert counts[1] == 0 and 150 < counts[0] < 250 and counts[0] + counts[2] == 400
    only = MultiSkillDataset(demo_root, ["grasp_cube", "open_drawer"], weights=[0, 1], seed=0, horizon=4)
    assert (only.sample(50)[SKILL_ID] == 2).all()
    again = MultiSkillDataset(demo_root, ["grasp_cube", "open_drawer"], seed=0, horizon=4)
    assert (again.sample(400) == b).all()
    state = ds.state_dict()
    nxt = ds.sample(64)
    again.load_state_dict(state)
    assert (again.sample(64) == nxt).all()
    with pytest.raises(ValueError, match="weights"):
        MultiSkillDataset(demo_root, ["grasp_cube", "open_drawer"], weights=[1.0], seed=0)


def test_multi_skill_rejects_mismatched_windows(demo_root):
    a = DemoDataset(demo_root, "grasp_cube", horizon=4, seed=0)
    b = DemoDataset(demo_root, "open_drawer", horizon=8, seed=0)
    with pytest.raises(ValueError, match="horizon differs"):
        MultiSkillDataset.from_datasets([a, b])


def test_state_dims_select_the_policy_state(demo_root):
    full = DemoDataset(demo_root, "grasp_cube", seed=0)
    part = DemoDataset(demo_root, "grasp_cube", seed=0, state_dims=[0, 2])
    a, b = full.sample(16), part.sample(16)
    assert torch.equal(b[STATE_HISTORY], a[STATE_HISTORY][..., [0, 2]]) and torch.equal(b[STATE], a[STATE][:, [0, 2]])
    assert torch.equal(part.stats()[STATE]["mean"], full.stats()[STATE]["mean"][[0, 2]])
    with pytest.raises(ValueError, match="state_dims must index"):
        DemoDataset(demo_root, "grasp_cube", seed=0, state_dims=[0, STATE_DIM])


def test_reseeded_mix_does_not_depend_on_earlier_use(demo_root):
    # Replay buffers serve several phases; a phase's batches must not depend on how far earlier
    # phases advanced the buffers' generators (a resume at a phase boundary cannot know that).
    def mix(used_before: int, reseed: bool):
        a = DemoDataset(demo_root, "grasp_cube", seed=1)
        b = DemoDataset(demo_root, "open_drawer", seed=2)
        for _ in range(used_before):
            a.sample(8), b.sample(8)
        return MultiSkillDataset.from_datasets([a, b], seed=5, reseed_datasets=reseed).sample(64)

    assert (mix(0, True) == mix(3, True)).all()
    assert not (mix(0, False) == mix(3, False)).all()  # without reseeding they differ
    with pytest.raises(ValueError, match="needs a seed"):
        MultiSkillDataset.from_datasets([DemoDataset(demo_root, "grasp_cube", seed=1)], reseed_datasets=True)


def test_replay_subset_is_bounded_and_self_contained(tmp_path):
    write_skill(tmp_path, "s", [6] * 10)
    ds = DemoDataset(tmp_path, "s", horizon=4, seed=0, with_image=True)
    sub = make_replay_subset(ds, max_episodes=3, seed=0)
    assert sub.n_episodes == 3 and sub.n_steps == 18
    assert 0 < sub.nbytes() and sub.nbytes() * 10 == ds.nbytes() * 3
    assert sub.nbytes() == sum(t.numel() * t.element_size() for t in sub.data.values(True, True))
    kept = set(sub.meta["episodes"])
    assert kept == set(make_replay_subset(ds, 3, seed=0).meta["episodes"])
    assert kept != set(make_replay_subset(ds, 3, seed=1).meta["episodes"])
    shutil.rmtree(skill_dir(tmp_path, SUITE, "s"))  # the subset holds its own copy
    b = sub.sample(64)
    assert set(b[EPISODE].tolist()) <= kept
    e = next(iter(kept))
    rows = b[EPISODE] == e
    torch.testing.assert_close(b[STATE][rows], synthetic_episode(e, 6)[STATE][b[STEP][rows]])
    assert make_replay_subset(ds, 100, seed=0).n_episodes == 10


def test_open_errors_surface_through_the_dataset(tmp_path):
    with pytest.raises(DemoDatasetError, match="no demo folder"):
        DemoDataset(tmp_path, "grasp_cube")
    write_skill(tmp_path, "grasp_cube", [4])
    with pytest.raises(ValueError, match="pad_action"):
        DemoDataset(tmp_path, "grasp_cube", pad_action="zero")


def test_episode_access(demo_root):
    ds = DemoDataset(demo_root, "grasp_cube", seed=0)
    ep = ds.episode(2)
    assert ep.batch_size == torch.Size([LENGTHS[2]])
    assert torch.equal(ep[STATE], synthetic_episode(2, LENGTHS[2])[STATE])
    assert not ep.is_memmap()
    with pytest.raises(IndexError):
        ds.episode(3)


def test_cached_image_features_are_the_frozen_encoders_on_the_same_windows(demo_root):
    from ppl_rl.keys import IMAGE_FEATURES
    from ppl_rl.modules.actor import DiffusionPolicy
    from ppl_rl.objectives.diffusion import DiffusionLoss

    policy = DiffusionPolicy(state_dim=STATE_DIM, action_dim=ACTION_DIM, d_model=32, n_layers=1, horizon=4,
                             n_action_steps=2, image_shape=(3, SIZE, SIZE))
    policy.set_normalization_stats({"state": dict(min=-torch.ones(STATE_DIM), max=torch.ones(STATE_DIM)),
                                    "action": dict(min=-torch.ones(ACTION_DIM), max=torch.ones(ACTION_DIM))})
    plain = DemoDataset(demo_root, "grasp_cube", n_obs_steps=2, horizon=4, seed=3, with_image=True)
    cached = DemoDataset(demo_root, "grasp_cube", n_obs_steps=2, horizon=4, seed=3, with_image=True)
    with pytest.raises(ValueError, match="trainable parameters"):
        cached.cache_image_features(policy.image_encoder)
    policy.image_encoder.requires_grad_(False)
    assert cached.cache_image_features(policy.image_encoder, batch_size=5) == sum(LENGTHS)
    a, b = plain.sample(8), cached.sample(8)
    assert IMAGE_HISTORY not in b.keys(True) and b[IMAGE_FEATURES].shape == (8, 2, 32)
    assert torch.equal(a[STATE_HISTORY], b[STATE_HISTORY])  # the same windows
    with torch.no_grad():
        assert torch.allclose(b[IMAGE_FEATURES], policy.image_encoder(a[IMAGE_HISTORY]), atol=1e-5)
    # The loss on either batch: the same draws of noise and step, the same value.
    loss = DiffusionLoss(policy)
    torch.manual_seed(0)
    la = loss(a)["loss_diffusion"]
    torch.manual_seed(0)
    lb = loss(b)["loss_diffusion"]
    assert torch.allclose(la, lb, atol=1e-6)
    cached.clear_image_features()
    assert IMAGE_HISTORY in cached.sample(2).keys(True)
    with pytest.raises(ValueError, match="no images read"):
        DemoDataset(demo_root, "grasp_cube", seed=0).cache_image_features(policy.image_encoder)


def test_cached_image_features_are_of_the_unshifted_frames(demo_root):
    from ppl_rl.keys import IMAGE_FEATURES
    from ppl_rl.modules.encoders import ImageEncoder

    enc = ImageEncoder(32, shift=3).requires_grad_(False)  # in training mode: it would shift
    plain = DemoDataset(demo_root, "grasp_cube", n_obs_steps=2, horizon=4, seed=3, with_image=True)
    cached = DemoDataset(demo_root, "grasp_cube", n_obs_steps=2, horizon=4, seed=3, with_image=True)
    cached.cache_image_features(enc, batch_size=7)
    assert enc.training  # its mode given back
    a, b = plain.sample(8), cached.sample(8)
    with torch.no_grad():
        assert torch.allclose(b[IMAGE_FEATURES], enc.eval()(a[IMAGE_HISTORY]), atol=1e-5)

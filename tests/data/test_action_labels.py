"""DART-style labels: the expert's intended actions are stored beside the executed ones."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from ppl_rl.data.collect import collect_demos
from ppl_rl.data.dataset import DemoDataset
from ppl_rl.data.storage import DemoDatasetError, DemoWriter, skill_dir
from ppl_rl.keys import ACTION, EXPERT_ACTION, FLOW, IMAGE, STATE


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    out = tmp_path_factory.mktemp("demos")
    collect_demos(suite="tabletop", skills=["press_button"], episodes=2, image_size=16, seed=0, out=out,
                  progress=False)
    return out


def test_clean_labels_are_the_executed_actions_without_noise(demos):
    executed = DemoDataset(demos, "press_button", seed=0)
    clean = DemoDataset(demos, "press_button", seed=0, action_label="clean")
    a, c = executed._action, clean._action
    assert a.shape == c.shape
    assert torch.equal(a[:, 3], c[:, 3])  # the gripper command carries no noise
    noise = (a[:, :3] - c[:, :3]).abs()
    assert noise.max() > 0.05  # noise 0.1 per translation axis...
    assert noise.mean() < 0.2  # ...and nothing else differs
    # Same windows, other labels.
    b1, b2 = executed.sample(8), clean.sample(8)
    assert torch.equal(b1[STATE], b2[STATE]) and not torch.equal(b1[ACTION], b2[ACTION])


def test_clean_labels_need_the_stored_column(tmp_path):
    t = 5
    ep = TensorDict({STATE: torch.zeros(t, 3), IMAGE: torch.zeros(t, 3, 8, 8, dtype=torch.uint8),
                     FLOW: torch.zeros(t, 2, 8, 8), ACTION: torch.zeros(t, 4)}, [t])
    with DemoWriter(skill_dir(tmp_path, "tabletop", "s"), capacity=10) as w:
        w.add_episode(ep, skill_id=0)
        w.finalize({"skill": "s"})
    DemoDataset(tmp_path, "s", n_obs_steps=1, horizon=2)
    with pytest.raises(DemoDatasetError, match="expert_action.*collect them again"):
        DemoDataset(tmp_path, "s", n_obs_steps=1, horizon=2, action_label="clean")


def test_writer_refuses_mixed_optional_keys(tmp_path):
    t = 4
    base = {STATE: torch.zeros(t, 3), IMAGE: torch.zeros(t, 3, 8, 8, dtype=torch.uint8),
            FLOW: torch.zeros(t, 2, 8, 8), ACTION: torch.zeros(t, 4)}
    with DemoWriter(tmp_path / "s", capacity=20) as w:
        w.add_episode(TensorDict({**base, EXPERT_ACTION: torch.zeros(t, 4)}, [t]), skill_id=0)
        with pytest.raises(ValueError, match="all or none"):
            w.add_episode(TensorDict(base, [t]), skill_id=0)

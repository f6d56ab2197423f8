"""Synthetic demo folders: values encode (episode, step) so windows can be checked exactly."""

from __future__ import annotations

import torch
from tensordict import TensorDict

from ppl_rl.data.storage import DemoWriter, skill_dir
from ppl_rl.keys import ACTION, FLOW, IMAGE, SKILL_ID, STATE

SUITE = "tabletop"
STATE_DIM, ACTION_DIM, SIZE = 5, 4, 16


def synthetic_episode(ep: int, length: int, skill_id: int = 0, offset: float = 0.0) -> TensorDict:
    """STATE[t] = (ep, t, ...), ACTION[t] = (100 ep + t, ..., gripper = +-1), images = t."""
    t = torch.arange(length, dtype=torch.float32)
    state = torch.stack([torch.full_like(t, ep), t] + [t * (k + 1) + offset for k in range(STATE_DIM - 2)], -1)
    action = torch.stack([100 * ep + t, -t, t / 10, torch.where(t % 2 == 0, 1.0, -1.0)], -1)
    image = (torch.arange(length, dtype=torch.uint8) * 3 + ep).view(-1, 1, 1, 1).expand(length, 3, SIZE, SIZE)
    flow = (t / 4).view(-1, 1, 1, 1).expand(length, 2, SIZE, SIZE).clone()
    return TensorDict(
        {STATE: state, ACTION: action, IMAGE: image.clone(), FLOW: flow,
         SKILL_ID: torch.full((length, 1), skill_id, dtype=torch.int64)},
        batch_size=[length],
    )


def write_skill(root, skill: str, lengths, skill_id: int = 0, offset: float = 0.0, overwrite: bool = False,
                instruction: str | None = None) -> dict:
    path = skill_dir(root, SUITE, skill)
    with DemoWriter(path, capacity=sum(lengths), overwrite=overwrite) as w:
        for i, n in enumerate(lengths):
            w.add_episode(synthetic_episode(i, n, skill_id, offset))
        return w.finalize({"suite": SUITE, "skill": skill, "instruction": instruction or skill.replace("_", " ")})


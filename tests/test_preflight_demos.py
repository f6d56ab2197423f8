"""The start-of-run check of the demos a run reads against the suite's env and the policy settings.

Demo folders of another layout (written here with the storage's own writer, as an import of a file
of another robot would leave them) are refused by every recipe that reads demos with one line
naming both shapes, exit status 2, before the run folder exists.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from ppl_rl.cli import run_cli
from ppl_rl.config import ConfigError, load_config
from ppl_rl.data.storage import DemoWriter, skill_dir
from ppl_rl.envs.sim import STATE_DIM
from ppl_rl.keys import ACTION, FLOW, IMAGE, STATE
from ppl_rl.preflight import check_demos

SMOKE = ["profile=smoke", "text_encoder=tiny-clip"]


def _write(root: Path, skill: str, state: int = STATE_DIM, action: int = 4, images: bool = True,
           episodes: int = 4, size: int = 32) -> None:
    with DemoWriter(skill_dir(root, "tabletop", skill), capacity=episodes * 5) as w:
        for _ in range(episodes):
            ep = {STATE: torch.zeros(5, state), ACTION: torch.zeros(5, action)}
            if images:
                ep.update({IMAGE: torch.zeros(5, 3, size, size, dtype=torch.uint8), FLOW: torch.zeros(5, 2, size, size)})
            w.add_episode(TensorDict(ep, [5]), skill_id=0)
        w.finalize({"skill": skill})


CASES = {
    # (folder written, extra overrides, the line's expected words)
    "wrong state size": ({"state": 5}, [], r"holds states \[5\] per step, the tabletop env's are \[31\]"),
    "wrong action size": ({"action": 7}, [], r"holds actions \[7\] per step, the tabletop env takes \[4\]"),
    "wrong image size": ({"size": 16}, ["method=ppl"],
                         r"env.image_size=32: .* holds images \[3, 16, 16\] per step, the env renders \[3, 32, 32\]"),
    "state-only for a flow query": ({"images": False}, ["method=ppl"],
                                    r"method=ppl: the policy reads the flow .* is state-only"),
    "episode count": ({"episodes": 2}, [], r"data.pretrain_episodes=4: .* holds 2 episodes"),
}


@pytest.mark.parametrize("case", list(CASES))
def test_demos_of_another_layout_are_refused_before_the_run_folder_exists(tmp_path, recipe_main, capsys, case):
    folder, extra, words = CASES[case]
    _write(tmp_path / "demos", "grasp_cube", **folder)
    run_dir = tmp_path / "run"
    args = [*SMOKE, "method=sequential", *extra, f"data.root={tmp_path / 'demos'}", f"run_dir={run_dir}"]
    with pytest.raises(ConfigError, match=words):
        check_demos(load_config(args))
    with pytest.raises(SystemExit) as exit_:
        run_cli(recipe_main("ppl_continual"), args)
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and err.count("\n") == 1 and err.startswith("error: ") and "Traceback" not in err
    assert not run_dir.exists()


def test_demos_of_the_env_layout_pass(tmp_path):
    _write(tmp_path / "demos", "grasp_cube")
    _write(tmp_path / "demos", "open_drawer", images=False)  # state-only: fine for a state policy
    check_demos(load_config([*SMOKE, "method=sequential", f"data.root={tmp_path / 'demos'}"]))
    check_demos(load_config([*SMOKE, "method=ppl_text", f"data.root={tmp_path / 'demos'}"]))

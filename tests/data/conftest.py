"""Fixtures of the data tests."""

from __future__ import annotations

import pytest
from demo_synth import write_skill


@pytest.fixture
def demo_root(tmp_path):
    """Two skills: episodes of lengths (7, 3, 12) and (5, 9)."""
    write_skill(tmp_path, "grasp_cube", [7, 3, 12], skill_id=0)
    write_skill(tmp_path, "open_drawer", [5, 9], skill_id=2, offset=0.5)
    return tmp_path

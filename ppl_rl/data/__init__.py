"""Demonstrations: collection, memory-mapped storage, windowed datasets, normalisation stats."""

from __future__ import annotations

from ppl_rl.data.collect import (
    CollectionSummary,
    collect_demos,
    demo_episode_seeds,
    flow_of_episode,
    resolve_skills,
)
from ppl_rl.data.dataset import (
    DemoDataset,
    MultiSkillDataset,
    compute_stats,
    make_replay_subset,
)
from ppl_rl.data.storage import (
    FORMAT_VERSION,
    DemoDatasetError,
    DemoWriter,
    file_checksums,
    open_demo_folder,
    read_meta,
    skill_dir,
)

__all__ = [
    "FORMAT_VERSION",
    "CollectionSummary",
    "DemoDataset",
    "DemoDatasetError",
    "DemoWriter",
    "MultiSkillDataset",
    "collect_demos",
    "compute_stats",
    "demo_episode_seeds",
    "file_checksums",
    "flow_of_episode",
    "make_replay_subset",
    "open_demo_folder",
    "read_meta",
    "resolve_skills",
    "skill_dir",
]

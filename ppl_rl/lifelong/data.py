"""The data of a run: demonstrations on disk, one dataset per skill, normalisation statistics.

Demonstrations are collected once per data setting and shared by every run of a sweep
(:func:`~ppl_rl.builders.demo_root`), so that every method trains on the same episodes.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from ppl_rl import keys
from ppl_rl.config import Config, policy_state_dims, resolve_skills
from ppl_rl.seeds import DATASET_SEED_FACTOR, PROBE_SEED


def run_skills(cfg: Config, suite: Any) -> tuple[list[str], list[str]]:
    """The run's pre-training and lifelong skills: ``data.*_skills``, else the suite's
    (:func:`ppl_rl.config.resolve_skills`, the one resolver, which :func:`~ppl_rl.config.load_config`
    has already run on the same settings).

    Raises:
        ConfigError: an unknown or repeated skill, or a skill in both lists.
    """
    return resolve_skills(cfg.data, suite)


class SkillData:
    """Demonstrations and datasets of a run's skills.

    Args:
        cfg: the experiment configuration.
        root: the demonstration folder (:func:`~ppl_rl.builders.demo_root`).
        skill_ids: ``{skill: index in the suite}`` of every skill of the run.
        with_flow: whether datasets carry optical flow (the policy reads it:
            :meth:`~ppl_rl.lifelong.strategies.Strategy.reads_flow`).
        progress: show progress bars while collecting.

    The text encoder (:attr:`text`) is loaded by the experiment after construction (it takes
    seconds) and must be set before the first :meth:`dataset` or :meth:`probe`.

    Example:
        >>> data = SkillData(cfg, Path("runs/demos/x"), {"grasp_cube": 0}, with_flow=False)  # doctest: +SKIP
        >>> data.text = make_text_encoder(cfg)  # doctest: +SKIP
        >>> batch = data.dataset("grasp_cube").sample(16)  # doctest: +SKIP
    """

    #: Windows per probe batch of :meth:`probe` (the action digests).
    PROBE_WINDOWS = 8

    def __init__(self, cfg: Config, root: Path, skill_ids: dict[str, int], with_flow: bool,
                 progress: bool = True) -> None:
        self.cfg = cfg
        self.root = Path(root)
        self.skill_ids = dict(skill_ids)
        self.with_flow = with_flow
        self.progress = progress
        self.text: Any = None
        self._datasets: dict[str, Any] = {}
        self._probes: dict[str, Any] = {}

    def ensure_demos(self, episodes: dict[str, int]) -> None:
        """Collects the demonstrations of every skill of ``{skill: episodes}`` that has none yet.

        Raises:
            ValueError: a skill's folder holds another number of episodes than asked for.
        """
        from ppl_rl.data.collect import collect_demos
        from ppl_rl.data.storage import read_meta, skill_dir

        cfg = self.cfg
        for skill, n in episodes.items():
            folder = skill_dir(self.root, cfg.env.suite, skill)
            if (folder / "meta.json").exists():
                meta = read_meta(folder)
                if int(meta["n_episodes"]) != n:
                    raise ValueError(f"{folder} holds {meta['n_episodes']} episodes, the config asks for {n}; "
                                     "point data.root elsewhere or remove the folder")
                continue
            collect_demos(suite=cfg.env.suite, skills=[skill], episodes=n, image_size=cfg.env.image_size,
                          seed=cfg.data.seed, out=self.root, lighting=cfg.env.lighting,
                          flow_backend=cfg.data.flow_backend, overwrite=False, progress=self.progress)

    def dataset(self, skill: str):
        """The training dataset of ``skill`` (built once, seeded per skill)."""
        from ppl_rl.data.dataset import DemoDataset

        if skill not in self._datasets:
            self._datasets[skill] = DemoDataset(
                self.root, skill, n_obs_steps=self.cfg.policy.n_obs_steps, horizon=self.cfg.policy.horizon,
                text_encoder=self.text, suite=self.cfg.env.suite,
                seed=self.cfg.seed * DATASET_SEED_FACTOR + self.skill_ids[skill],
                with_flow=self.with_flow, action_label=self.cfg.data.action_label,
                with_image=self.cfg.policy.use_image, state_dims=policy_state_dims(self.cfg),
                device=self.cfg.device,
            )
        return self._datasets[skill]

    def probe(self, skill: str):
        """Fixed demonstration windows of ``skill`` (a seed of their own, whatever the run's seed),
        on which the action digests are computed; a fresh copy at every call."""
        if skill not in self._probes:
            from ppl_rl.data.dataset import DemoDataset

            ds = DemoDataset(self.root, skill, n_obs_steps=self.cfg.policy.n_obs_steps,
                             horizon=self.cfg.policy.horizon, text_encoder=self.text, suite=self.cfg.env.suite,
                             seed=PROBE_SEED, verify=False, with_flow=self.with_flow,
                             with_image=self.cfg.policy.use_image, state_dims=policy_state_dims(self.cfg))
            self._probes[skill] = ds.sample(self.PROBE_WINDOWS)
        return self._probes[skill].clone()

    #: ``data_or_env``: a demo range narrower than this fraction of the scene's counts as constant.
    CONSTANT_SPAN = 0.01

    def normalization_stats(self, datasets: list, suite: Any) -> dict:
        """Normalisation statistics of the policy, from the pre-training ``datasets``.

        Actions are bounded by the env's action spec: they are normalised with those bounds (not
        the pre-training data's range), so that later skills' actions are never out of range.
        The state's range follows ``policy.state_bounds``: ``data``, the pre-training demos' range;
        ``env``, the scene's ranges (``suite.state_bounds()``, see ``ppl_rl.envs.sim.state_bounds``);
        ``data_or_env``, the demos' range except where it spans less than
        :data:`CONSTANT_SPAN` of the scene's, which takes the scene's range (a dimension no
        pre-training skill moves would otherwise be mapped to a constant for every later skill).
        """
        from ppl_rl.data.dataset import compute_stats

        stats = compute_stats(datasets)
        adim = datasets[0].action_dim
        stats[keys.ACTION] = dict(stats[keys.ACTION], min=-torch.ones(adim), max=torch.ones(adim))
        mode = self.cfg.policy.state_bounds
        if mode in ("env", "data_or_env"):
            lo, hi = (torch.from_numpy(b) for b in suite.state_bounds())
            dims = policy_state_dims(self.cfg)
            if dims is not None:
                lo, hi = lo[dims], hi[dims]
            if mode == "data_or_env":
                d_lo, d_hi = stats[keys.STATE]["min"].float(), stats[keys.STATE]["max"].float()
                narrow = (d_hi - d_lo) < self.CONSTANT_SPAN * (hi - lo)
                lo, hi = torch.where(narrow, lo, d_lo), torch.where(narrow, hi, d_hi)
            stats[keys.STATE] = dict(stats[keys.STATE], min=lo, max=hi)
        return stats

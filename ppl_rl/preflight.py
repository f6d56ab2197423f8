"""Checks of a configuration that only trying can make: paths on disk, the demos already there, the
run a pre-training is copied from, a loadable text encoder.

:func:`ppl_rl.config.validate_config` checks what the values say; :func:`preflight` checks what
this machine holds, before an experiment creates its run folder or collects a demo, so that a
typo in a path, demos of another layout or a missing model cost a one-line error, not a traceback
after the work.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from ppl_rl.config import Config, config_error

if TYPE_CHECKING:
    from ppl_rl.modules.text import TextEmbedding

__all__ = ["check_demos", "check_folder", "preflight"]


def check_folder(key: str, value: str, path: Path | None = None) -> None:
    """Refuses a folder-to-be when it, or the nearest of its parents that exists, is not a folder.

    A file there would make the later ``mkdir`` fail with a pathlib traceback.

    Args:
        key: the setting, for the message.
        value: its value, for the message.
        path: the folder (default: ``Path(value)``).

    Raises:
        ConfigError: ``path`` or its nearest existing parent is a file.
    """
    path = Path(value) if path is None else path
    if path.exists():
        if not path.is_dir():
            raise config_error(key, value, "exists and is not a directory")
        return
    for parent in path.parents:
        if parent.exists():
            if not parent.is_dir():
                raise config_error(key, value, f"{parent} is a file, not a directory")
            return


def _shape(dims) -> str:
    return "[" + ", ".join(str(int(d)) for d in dims) + "]"


def check_demos(cfg: Config, run_dir: Path | None = None) -> None:
    """Checks the demo folders a run will read, those already on disk, against the suite's env and
    the policy settings, opening only their ``meta.json`` and array headers (no array is read).

    Every skill of the run (``data.*_skills``, else the suite's) whose folder exists under the
    run's demo root (:func:`~ppl_rl.builders.demo_root`) must hold: the number of episodes the
    configuration asks for; a state of the size the suite's env gives (the policy reads all of it,
    or ``policy.state=proprio``'s dimensions of it); actions of the env's action size; and, when
    the policy reads images (``policy.use_image``) or the flow (a text-flow prompt query), images
    ``[3, S, S]`` and flow ``[2, S, S]`` at ``env.image_size`` S. Folders not there yet are
    collected by the run, from the env itself.

    Args:
        cfg: a validated configuration.
        run_dir: the run folder (default: ``cfg.run_dir``, else the default one), which places the
            shared demo root when ``data.root`` is unset.

    Raises:
        ConfigError: one line naming the folder, what it holds and what the env and policy read
            (both shapes).
        DemoDatasetError: a folder is incomplete or damaged (e.g. a truncated memmap), named.
    """
    from ppl_rl.builders import demo_root
    from ppl_rl.data.storage import open_demo_folder, skill_dir
    from ppl_rl.envs import get_suite
    from ppl_rl.keys import ACTION, FLOW, IMAGE, STATE
    from ppl_rl.lifelong.data import run_skills
    from ppl_rl.lifelong.strategies import strategy_class
    from ppl_rl.rundir import default_run_dir

    run_dir = Path(run_dir) if run_dir is not None else (Path(cfg.run_dir) if cfg.run_dir else default_run_dir(cfg))
    root = demo_root(cfg, run_dir)
    suite = get_suite(cfg.env.suite)
    pretrain, lifelong = run_skills(cfg, suite)
    episodes = {**{s: ("data.pretrain_episodes", cfg.data.pretrain_episodes) for s in pretrain},
                **{s: ("data.lifelong_episodes", cfg.data.lifelong_episodes) for s in lifelong}}
    folders = {s: skill_dir(root, cfg.env.suite, s) for s in episodes}
    folders = {s: f for s, f in folders.items() if (f / "meta.json").exists()}
    if not folders:
        return
    env_state = int(len(suite.state_bounds()[0])) if suite.state_bounds is not None else None
    reads = [what for what, on in (("images (policy.use_image=true)", cfg.policy.use_image),
                                   (f"the flow (method={cfg.method}'s text-flow prompt query)",
                                    strategy_class(cfg.method).reads_flow(cfg))) if on]
    side = int(cfg.env.image_size)
    for skill, folder in folders.items():
        data, meta = open_demo_folder(folder, verify=False)  # sizes only: the run verifies the digests
        where = f"demo folder {str(folder)!r}"
        key, n = episodes[skill]
        if int(meta["n_episodes"]) != int(n):
            raise config_error(key, n, f"{where} holds {meta['n_episodes']} episodes; point data.root elsewhere "
                                       f"or remove the folder")
        state = tuple(data[STATE].shape[1:])
        if env_state is not None and state != (env_state,):
            raise config_error("env.suite", cfg.env.suite, f"{where} holds states {_shape(state)} per step, the "
                               f"{cfg.env.suite} env's are {_shape([env_state])} (policy.state={cfg.policy.state}); "
                               f"collect the demos for this suite, or point data.root at demos of its layout")
        action = tuple(data[ACTION].shape[1:])
        if action != (suite.action_dim,):
            raise config_error("env.suite", cfg.env.suite, f"{where} holds actions {_shape(action)} per step, the "
                               f"{cfg.env.suite} env takes {_shape([suite.action_dim])}; collect the demos for this "
                               f"suite, or point data.root at demos of its layout")
        if not reads:
            continue
        if IMAGE not in data.keys(True, True):
            raise config_error("method" if "flow" in reads[-1] else "policy.use_image",
                               cfg.method if "flow" in reads[-1] else cfg.policy.use_image,
                               f"the policy reads {' and '.join(reads)}, but {where} is state-only (no images, "
                               f"no flow); train a policy that reads the state only (method=ppl_text, "
                               f"policy.use_image=false)")
        for name, stored, want in (("images", tuple(data[IMAGE].shape[1:]), (3, side, side)),
                                   ("flow", tuple(data[FLOW].shape[1:]), (2, side, side))):
            if stored != want:
                raise config_error("env.image_size", side, f"{where} holds {name} {_shape(stored)} per step, the "
                                   f"env renders {_shape(want)} and the policy reads {' and '.join(reads)}; "
                                   f"set env.image_size={stored[-1]}, or point data.root at demos of this size")


def preflight(cfg: Config, text_encoder: bool = True) -> TextEmbedding | None:
    """Checks the paths of ``cfg`` and that its text encoder loads, building nothing else.

    Call it after :func:`~ppl_rl.config.load_config` and before
    :class:`~ppl_rl.lifelong.loop.LifelongExperiment` (which creates the run folder).

    Args:
        cfg: a validated configuration.
        text_encoder: also build the text encoder (default). A caller checking several runs
            that share one encoder setting builds it once.

    Returns:
        The text encoder it built (the caller may reuse it), or ``None`` when not asked.

    Raises:
        ConfigError: ``run_dir`` or ``data.root`` is (or lies under) a file, ``pretrain_from``
            is not a run folder with a finished pre-training computed as this run's would be
            (:func:`~ppl_rl.lifelong.pretraining.check_pretraining_source`), demos already on
            disk do not fit the suite's env and the policy (:func:`check_demos`), or the text
            encoder cannot be loaded (the first line of the loader's message: what to install or
            where to point ``text_model``).
        DemoDatasetError: a demo folder the run would read is incomplete or damaged.

    Example:
        >>> from ppl_rl.config import load_config
        >>> text = preflight(load_config(["profile=smoke", "run_dir=/tmp/ppl_smoke"]))
        >>> text.encoder_name
        'tiny-clip'
    """
    from ppl_rl.builders import make_text_encoder
    from ppl_rl.rundir import default_run_dir

    if cfg.run_dir:
        check_folder("run_dir", cfg.run_dir, Path(cfg.run_dir))
    else:  # the default folder can be blocked by a file as well
        check_folder("run_dir", str(default_run_dir(cfg)), default_run_dir(cfg))
    if cfg.data.root:
        check_folder("data.root", cfg.data.root, Path(cfg.data.root))
    if cfg.pretrain_from and not Path(cfg.pretrain_from).is_dir():
        what = "is not a directory" if Path(cfg.pretrain_from).exists() else "does not exist"
        raise config_error("pretrain_from", cfg.pretrain_from,
                           f"{what}; give a run folder with a finished pre-training")
    if cfg.pretrain_from:
        from ppl_rl.config import to_dict
        from ppl_rl.lifelong.pretraining import check_pretraining_source
        from ppl_rl.rundir import CONFIG_FILE

        here = Path(cfg.run_dir) if cfg.run_dir else default_run_dir(cfg)
        # A run that has its pre-training already does not read the source again.
        if not (here / CONFIG_FILE).exists() or not _pretrained(here):
            check_pretraining_source(Path(cfg.pretrain_from), to_dict(cfg))
    check_demos(cfg)
    if not text_encoder:
        return None
    try:
        return make_text_encoder(cfg)
    except RuntimeError as err:  # the encoder's files or package are missing
        first = (str(err).splitlines() or [type(err).__name__])[0]
        # A model folder given by the user is the likelier culprit than the encoder's name.
        if cfg.text_model:
            raise config_error("text_model", cfg.text_model, first) from err
        raise config_error("text_encoder", cfg.text_encoder, first) from err



def _pretrained(run_dir: Path) -> bool:
    """Whether the run folder ``run_dir`` has its pre-training (read only)."""
    import json

    from ppl_rl.rundir import STATE_FILE

    try:
        done = json.loads((run_dir / STATE_FILE).read_text()).get("done", {})
    except (OSError, ValueError, AttributeError):
        return False
    return "pretrain/train" in done

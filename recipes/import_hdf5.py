"""Import robomimic-format HDF5 demonstrations (robomimic, MimicGen, LIBERO) into a demo folder.

Usage::

    python recipes/import_hdf5.py pick_up_the_ketchup_demo.hdf5 --suite libero_object \\
        --skill pick_up_the_ketchup --state-keys ee_pos,gripper_states --image-key agentview_rgb
    python recipes/import_hdf5.py lift/ph/image_v15.hdf5 --suite robomimic --skill lift \\
        --state-keys robot0_eef_pos,robot0_gripper_qpos,object --image-key agentview_image \\
        --instruction "lift the cube" --filter-key train
    python recipes/import_hdf5.py grasp_cube.hdf5 --skill grasp_cube --out /tmp/demos   # an export

The demos land in ``<out>/<suite>/<skill>/`` (``meta.json`` + ``storage/``), as collected ones do,
with ``source.hdf5`` beside them: what the folder does not hold of the file (simulator states,
rewards, masks, ``model_file``, the other obs keys, ...), so that ``export_hdf5.py`` gives the file
back (``--no-keep-source``: not kept). Without ``--image-key`` the folder is state-only (robomimic's
``low_dim.hdf5``: no camera), for policies that read the state; the result line says what a
flow-reading prompt query would then lack.
The instruction is the file's ``problem_info.language_instruction`` (LIBERO) unless
``--instruction`` is given; the state is the ``--state-keys`` concatenated in that order. Images
are resized to ``--image-size`` (a run's ``env.image_size``, same default) and the flow is computed
with ``--flow-backend`` (a run's ``data.flow_backend``). A file written by ``export_hdf5.py`` records
its state keys, image key, instruction and flow, so it needs only ``--skill`` (and ``--image-size``
when its images are not of the default size). A bad file or option is one ``error:`` line (exit
status 2) and leaves nothing behind: a truncated or damaged file, a damaged chunk, NaN or Inf in the
actions or the state (``--allow-nonfinite`` imports them as they are, and says so).
"""

from __future__ import annotations

import argparse
import os

from ppl_rl.config import DataConfig, EnvConfig


def main(argv: list[str] | None = None) -> dict:
    from ppl_rl.cli import user_errors
    from ppl_rl.config import check_int
    from ppl_rl.data.hdf5 import IMPORT_FLOW_BACKENDS, import_hdf5

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("file", help="the HDF5 file")
    parser.add_argument("--suite", default=EnvConfig.suite, help=f"suite folder (default {EnvConfig.suite})")
    parser.add_argument("--skill", required=True, help="skill folder")
    parser.add_argument("--state-keys", default=None,
                        help="comma-separated obs keys forming the state, in order (an export records them)")
    parser.add_argument("--image-key", default=None,
                        help="obs key of the camera, [T, H, W, 3] uint8 (default: none, a state-only folder; "
                             "an export records its own)")
    parser.add_argument("--instruction", default=None, help="wins over the file's problem_info")
    parser.add_argument("--filter-key", default=None, help="import only the demos of mask/<filter key>")
    parser.add_argument("--image-size", type=int, default=EnvConfig.image_size,
                        help=f"image side in pixels, resized if needed (default {EnvConfig.image_size})")
    parser.add_argument("--flow-backend", default=None, choices=IMPORT_FLOW_BACKENDS,
                        help=f"optical flow (default: the export's, else {DataConfig.flow_backend})")
    parser.add_argument("--skill-index", type=int, default=None,
                        help="stored skill id (default: the skill's index in the suite, else 0)")
    parser.add_argument("--allow-nonfinite", action="store_true",
                        help="import NaN/Inf in the actions or the state as they are (refused by default)")
    parser.add_argument("--no-keep-source", action="store_true",
                        help="do not keep what the folder does not hold of the file (source.hdf5)")
    parser.add_argument("--out", default="runs/demos", help="demo root (default runs/demos)")
    parser.add_argument("--overwrite", action="store_true", help="replace a non-empty skill folder")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    with user_errors():
        check_int("--image-size", args.image_size, 8)  # as a run's env.image_size
        if args.skill_index is not None:
            check_int("--skill-index", args.skill_index, 0)
    state_keys = None if args.state_keys is None else [k.strip() for k in args.state_keys.split(",") if k.strip()]
    meta = import_hdf5(
        args.file, args.out, args.suite, args.skill,
        state_keys=state_keys, image_key=args.image_key, instruction=args.instruction,
        filter_key=args.filter_key, image_size=args.image_size, flow_backend=args.flow_backend,
        skill_index=args.skill_index, allow_nonfinite=args.allow_nonfinite, keep_source=not args.no_keep_source,
        overwrite=args.overwrite, progress=not args.no_progress,
    )
    line = (f"imported {meta['n_episodes']} demos ({meta['n_steps']} steps) from {args.file} into "
            f"{os.path.join(args.out, args.suite, args.skill)}; instruction: {meta.get('instruction', '')!r}")
    if meta.get("flow_source"):  # a state-only folder
        line += f"; state-only, flow of the prompt query: {meta['flow_source']}"
    if meta.get("nonfinite"):
        bad = meta["nonfinite"]
        line += (f"; kept {sum(b['count'] for b in bad)} non-finite values (--allow-nonfinite), first in "
                 f"{bad[0]['dataset']} at step {bad[0]['first_step']}")
    print(line)
    return meta


if __name__ == "__main__":
    from ppl_rl.cli import run_cli

    run_cli(main)

"""Export a demo folder as a robomimic-format HDF5 file (the layout of robomimic and LIBERO).

Usage::

    python recipes/export_hdf5.py runs/demos/tabletop/grasp_cube grasp_cube.hdf5
    python recipes/export_hdf5.py runs/demos/tabletop/grasp_cube grasp_cube.hdf5 --image-key agentview_image

The file holds ``data/demo_<i>/{actions, obs/<key>, rewards, dones, states}``, ``num_samples``,
``total``, ``env_args`` and ``problem_info`` (see :mod:`ppl_rl.data.hdf5`), plus what
``import_hdf5.py`` needs to give the same folder back bit for bit. A folder imported from HDF5
gives back its source file (every dataset and attribute, dtypes included: simulator ``states``,
rewards, masks, ``model_file``, ...), from the ``source.hdf5`` the import kept, or from ``--source``
for a folder that kept none. An existing file is kept unless ``--overwrite``; a bad folder is one
``error:`` line (exit status 2).
"""

from __future__ import annotations

import argparse


def main(argv: list[str] | None = None) -> str:
    from ppl_rl.data.hdf5 import export_hdf5

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("demo_folder", help="a skill folder, <root>/<suite>/<skill>")
    parser.add_argument("file", help="the HDF5 file to write")
    parser.add_argument("--image-key", default=None,
                        help="obs key of the image (default: the imported file's, else agentview_rgb)")
    parser.add_argument("--source", default=None,
                        help="the HDF5 file the folder was imported from (default: the source.hdf5 it kept)")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing file")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    path = export_hdf5(args.demo_folder, args.file, image_key=args.image_key, source=args.source,
                       overwrite=args.overwrite, progress=not args.no_progress)
    print(f"exported {args.demo_folder} to {path}")
    return str(path)


if __name__ == "__main__":
    from ppl_rl.cli import run_cli

    run_cli(main)

"""Run folders as users handle them: copied or moved, resumed elsewhere; refused in one line.

On a finished smoke run: a copy of it, cut back to a half-finished run (the journal up to the end
of stage 1, no later checkpoint or output, as ``test_resume._stopped_after`` makes one) and placed
in another folder, with no demos beside it and its ``config.json`` untouched, resumes there to the
same ``results.json``. Every refusal of the main recipe (another configuration, a ``pretrain_from``
that pre-trains differently, a damaged checkpoint, a damaged demo memmap) is one ``error:`` line
with exit status 2 and no traceback.
"""

from __future__ import annotations

import importlib.util
import json
import shutil
import sys
from pathlib import Path

import pytest
from conftest import SMOKE_LORA

from ppl_rl.cli import run_cli
from ppl_rl.config import load_config
from ppl_rl.data.storage import open_demo_folder
from ppl_rl.lifelong.loop import LifelongExperiment

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[2]
SMOKE = SMOKE_LORA  # the configuration of the shared run (conftest.smoke_lora)


def _comparable(results: dict) -> dict:
    """Results without what legitimately differs between two runs: wall times and the folder."""

    def strip(obj):
        if isinstance(obj, dict):
            return {k: strip(v) for k, v in obj.items() if k not in ("wall_time_s", "train_s", "run_dir", "videos")}
        if isinstance(obj, list):
            return [strip(v) for v in obj]
        return obj

    return strip(json.loads(json.dumps(results)))


@pytest.fixture(scope="module")
def finished(smoke_lora) -> tuple[Path, dict]:
    """The session's finished smoke LoRA run (``conftest.smoke_lora``), made with :data:`SMOKE`."""
    return smoke_lora


def _half_finished_copy(src: Path, dst: Path) -> None:
    """``dst``: the finished run ``src`` as a kill right after ``stage1/train`` leaves it."""
    shutil.copytree(src, dst)
    state = json.loads((dst / "state.json").read_text())
    state["done"] = {k: v for k, v in state["done"].items()
                     if k == "demos" or k.startswith("pretrain/") or (k.startswith("stage1/") and k != "stage1/eval")}
    (dst / "state.json").write_text(json.dumps(state))
    for ck in (dst / "checkpoints").iterdir():
        if ck.name.startswith("stage2_"):
            ck.unlink()
    for out in [*dst.glob("*.png"), *dst.glob("results.*")]:
        out.unlink()


def test_half_finished_run_moved_elsewhere_resumes_to_the_same_results(finished):
    src, uninterrupted = finished
    dst = src.parents[1] / "elsewhere" / "moved"  # another parent: no shared demos beside it
    _half_finished_copy(src, dst)
    created_with = (dst / "config.json").read_text()
    assert json.loads(created_with)["run_dir"] == str(src)
    resumed = LifelongExperiment(load_config([*SMOKE, f"run_dir={dst}"]), progress=False).run_all()
    a, b = _comparable(resumed), _comparable(uninterrupted)
    for key in sorted(set(a) | set(b)):
        assert a.get(key) == b.get(key), key
    assert _comparable(json.loads((dst / "results.json").read_text())) == b
    assert (dst / "config.json").read_text() == created_with  # the configuration as created
    # The demos were collected again where the moved run looks for them: the same ones.
    tag = next((src.parent / "demos").iterdir()).name
    for skill in (src.parent / "demos" / tag / "tabletop").iterdir():
        moved = dst.parent / "demos" / tag / "tabletop" / skill.name
        assert open_demo_folder(moved)[1]["checksum"] == open_demo_folder(skill)[1]["checksum"]


def _main(monkeypatch):
    monkeypatch.syspath_prepend(str(ROOT / "recipes"))
    monkeypatch.delenv("PPL_DEBUG", raising=False)
    spec = importlib.util.spec_from_file_location("ppl_continual_recipe", ROOT / "recipes" / "ppl_continual.py")
    module = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, spec.name, module)
    spec.loader.exec_module(module)
    return module.main


def _refused(main, args: list[str], capsys, words: str) -> str:
    with pytest.raises(SystemExit) as exit_:
        run_cli(main, [*SMOKE, *args, "quiet=true"])
    err = capsys.readouterr().err
    assert exit_.value.code == 2, err
    assert err.count("\n") == 1 and err.startswith("error: ") and "Traceback" not in err, err
    assert words in err, err
    return err


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_every_refusal_is_one_line_with_exit_status_2(finished, monkeypatch, capsys):
    src, _ = finished
    main = _main(monkeypatch)
    work = src.parents[1]

    before = _snapshot(src)
    _refused(main, [f"run_dir={src}", "train.lifelong_steps=7"], capsys,
             f"run folder {src} was created with a different configuration (key: old -> new): "
             f"train.lifelong_steps: 20 -> 7; use another run_dir")
    assert _snapshot(src) == before

    other = src.parent / "other"
    _refused(main, [f"run_dir={other}", f"pretrain_from={src}", "train.pretrain_steps=41"], capsys,
             f"pretrain_from={src}: pre-trains differently from this run (key: theirs -> ours): "
             f"train.pretrain_steps: 40 -> 41")
    assert not other.exists()

    damaged = src.parent / "damaged_checkpoint"
    shutil.copytree(src, damaged)
    (damaged / "results.json").unlink()
    ck = damaged / "checkpoints" / "pretrain_final.pt"
    raw = bytearray(ck.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    ck.write_bytes(bytes(raw))
    _refused(main, [f"run_dir={damaged}"], capsys, f"Checkpoint {ck} is corrupted or truncated")

    demos = work / "cut" / "demos"
    shutil.copytree(src.parent / "demos", demos)
    memmap = sorted(demos.rglob("*.memmap"))[0]
    size = memmap.stat().st_size
    with open(memmap, "r+b") as f:
        f.truncate(size // 2)
    fresh = work / "cut" / "run"
    _refused(main, [f"run_dir={fresh}"], capsys,
             f"{str(memmap)!r} is truncated or altered: {size // 2} bytes, expected {size}")
    assert not fresh.exists()

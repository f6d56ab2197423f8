"""The ``results.json`` of a run: a versioned JSON schema, a builder, atomic I/O, a markdown table.

One file per (method, mode) run. Layout (schema version 1)::

    schema_version   1
    package_version  ppl_rl version that wrote the file
    created          ISO-8601 UTC time
    method           e.g. "ppl", "sequential", "er", "lora", "dit_mtl", "moe_mtl"
    mode             "scoped" | "open" for PPL's two inference modes, else null
    config           the run's configuration (dict)
    text_encoder     TextEmbedding.describe() (encoder, model id, dim) or null
    suite            skill-suite name
    skills           {"pretrain": [...], "lifelong": [...]} in order
    eval             {"n_episodes", "seed", "max_steps"}: the evaluation protocol
    pretrain         {"per_skill": {skill: EvalResult}, "mean"} or null
    stages           one entry per lifelong stage, in order: {"index" (1-based), "skill",
                     "wall_time_s", "trainable_params", "checkpoint_success" (success on the
                     stage's skill of every checkpoint evaluated while learning it),
                     "eval": {skill: EvalResult} (every skill evaluated after the stage)}
    success_matrix   {"rows": stage skills, "cols": skills, "matrix": R[i][j] (null = not
                     evaluated), "checkpoint_success"} or null (no lifelong stage)
    fwt              {"per_skill", "mean", "variant": "max"}          (see ppl_rl.lifelong.metrics)
    bwt              {"per_stage", "mean"}                            (paper's definition)
    nbt, auc         {"per_skill", "mean"}                            (LIBERO's definitions)
    pretrain_wall_time_s, pretrain_trainable_params   numbers or null

``EvalResult`` entries are :meth:`ppl_rl.evaluation.EvalResult.to_dict` dicts (success rate,
Wilson 95% interval, per-episode successes, lengths and seeds, wall time). Undefined metrics (BWT
with one stage) are ``null``: JSON has no NaN.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from ppl_rl import __version__
from ppl_rl.lifelong.metrics import SuccessMatrix
from ppl_rl.rundir import atomic_write_json

__all__ = [
    "RESULTS_SCHEMA_VERSION",
    "RESULTS_SCHEMA",
    "build_results",
    "validate_results",
    "write_results",
    "load_results",
    "results_to_markdown",
]

RESULTS_SCHEMA_VERSION = 1

_num_or_null = {"type": ["number", "null"]}
_rate = {"type": "number", "minimum": 0, "maximum": 1}
_rate_or_null = {"type": ["number", "null"], "minimum": 0, "maximum": 1}
_str_list = {"type": "array", "items": {"type": "string"}}

_EVAL_RESULT = {
    "type": "object",
    "required": ["success_rate", "ci_low", "ci_high", "n", "successes", "episode_lengths", "seeds", "wall_time_s"],
    "properties": {
        "success_rate": _rate,
        "ci_low": _rate,
        "ci_high": _rate,
        "n": {"type": "integer", "minimum": 1},
        "successes": {"type": "array", "items": {"type": "boolean"}},
        "episode_lengths": {"type": "array", "items": {"type": "integer", "minimum": 0}},
        "seeds": {"type": "array", "items": {"type": "integer"}},
        "wall_time_s": {"type": "number", "minimum": 0},
        "videos": _str_list,
    },
}
_PER_SKILL_NUM = {"type": "object", "additionalProperties": _num_or_null}

#: JSON Schema (draft 2020-12) of ``results.json``, version :data:`RESULTS_SCHEMA_VERSION`.
RESULTS_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "ppl_rl results",
    "type": "object",
    "required": [
        "schema_version", "package_version", "method", "mode", "config", "text_encoder", "suite",
        "skills", "eval", "pretrain", "stages", "success_matrix", "fwt", "bwt", "nbt", "auc",
    ],
    "properties": {
        "schema_version": {"const": RESULTS_SCHEMA_VERSION},
        "package_version": {"type": "string"},
        "created": {"type": "string"},
        "method": {"type": "string", "minLength": 1},
        "mode": {"enum": ["scoped", "open", None]},
        "config": {"type": "object"},
        "text_encoder": {"type": ["object", "null"]},
        "suite": {"type": "string"},
        "skills": {
            "type": "object",
            "required": ["pretrain", "lifelong"],
            "properties": {"pretrain": _str_list, "lifelong": _str_list},
        },
        "eval": {
            "type": "object",
            "required": ["n_episodes", "seed"],
            "properties": {
                "n_episodes": {"type": "integer", "minimum": 1},
                "seed": {"type": "integer"},
                "max_steps": {"type": ["integer", "null"]},
            },
        },
        "pretrain": {
            "oneOf": [
                {"type": "null"},
                {
                    "type": "object",
                    "required": ["per_skill", "mean"],
                    "properties": {
                        "per_skill": {"type": "object", "additionalProperties": _EVAL_RESULT},
                        "mean": _rate,
                    },
                },
            ]
        },
        "pretrain_wall_time_s": _num_or_null,
        "pretrain_trainable_params": {"type": ["integer", "null"]},
        "stages": {
            "type": "array",
            "items": {
                "type": "object",
                "required": ["index", "skill", "eval", "wall_time_s", "trainable_params"],
                "properties": {
                    "index": {"type": "integer", "minimum": 1},
                    "skill": {"type": "string"},
                    "wall_time_s": _num_or_null,
                    "trainable_params": {"type": ["integer", "null"], "minimum": 0},
                    "checkpoint_success": {"type": ["array", "null"], "items": _rate},
                    "eval": {"type": "object", "additionalProperties": _EVAL_RESULT},
                },
            },
        },
        "success_matrix": {
            "oneOf": [
                {"type": "null"},
                {
                    "type": "object",
                    "required": ["rows", "cols", "matrix"],
                    "properties": {
                        "rows": _str_list,
                        "cols": _str_list,
                        "matrix": {"type": "array", "items": {"type": "array", "items": _rate_or_null}},
                        "checkpoint_success": {"type": "object"},
                    },
                },
            ]
        },
        "fwt": {
            "type": ["object", "null"],
            "required": ["per_skill", "mean"],
            "properties": {"per_skill": _PER_SKILL_NUM, "mean": _num_or_null, "variant": {"enum": ["max", "mean"]}},
        },
        "bwt": {
            "type": ["object", "null"],
            "required": ["per_stage", "mean"],
            "properties": {"per_stage": _PER_SKILL_NUM, "mean": _num_or_null},
        },
        "nbt": {
            "type": ["object", "null"],
            "required": ["per_skill", "mean"],
            "properties": {"per_skill": _PER_SKILL_NUM, "mean": _num_or_null},
        },
        "auc": {
            "type": ["object", "null"],
            "required": ["per_skill", "mean"],
            "properties": {"per_skill": _PER_SKILL_NUM, "mean": _num_or_null},
        },
    },
}


def _eval_dict(r: Any) -> dict[str, Any]:
    d = r.to_dict() if hasattr(r, "to_dict") else dict(r)
    return json.loads(json.dumps(d))


def _clean(x: Any) -> Any:
    # JSON has no NaN: undefined metrics are written as null.
    if isinstance(x, float) and math.isnan(x):
        return None
    if isinstance(x, Mapping):
        return {str(k): _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    return x


def build_results(
    method: str,
    config: Mapping[str, Any],
    suite: str,
    pretrain_skills: Sequence[str],
    lifelong_skills: Sequence[str],
    eval_settings: Mapping[str, Any],
    pretrain_eval: Mapping[str, Any] | None = None,
    stage_evals: Sequence[Mapping[str, Any]] = (),
    stage_wall_times: Sequence[float | None] | None = None,
    stage_trainable_params: Sequence[int | None] | None = None,
    checkpoint_success: Mapping[str, Sequence[float]] | None = None,
    text_encoder: Mapping[str, Any] | None = None,
    mode: str | None = None,
    pretrain_wall_time_s: float | None = None,
    pretrain_trainable_params: int | None = None,
) -> dict[str, Any]:
    """Assembles a schema-valid results dict, computing the success matrix and all metrics.

    Args:
        method: method name.
        config: the run's configuration.
        suite: skill-suite name.
        pretrain_skills: pre-training skill names.
        lifelong_skills: lifelong skill names, in learning order (stage ``i`` learns the ``i``-th).
        eval_settings: ``{"n_episodes", "seed", "max_steps"?}``.
        pretrain_eval: ``{skill: EvalResult}`` after pre-training (``None``: no pre-training).
        stage_evals: one ``{skill: EvalResult}`` per completed lifelong stage; entry ``i`` must
            hold every lifelong skill ``j <= i`` (and may hold later ones and pre-training ones).
        stage_wall_times: training wall time of each stage, in seconds.
        stage_trainable_params: trainable parameter count of each stage.
        checkpoint_success: ``{skill: [success of each checkpoint while learning it]}``.
        text_encoder: ``TextEmbedding.describe()``.
        mode: ``"scoped"``/``"open"`` for PPL, else ``None``.
        pretrain_wall_time_s: pre-training wall time.
        pretrain_trainable_params: trainable parameters during pre-training.

    Returns:
        The results dict (validated when jsonschema is installed).

    Raises:
        ValueError: lengths that do not match the stages, unknown skills, missing evaluations.
    """
    lifelong = list(lifelong_skills)
    n_stages = len(stage_evals)
    if n_stages > len(lifelong):
        raise ValueError(f"{n_stages} stage evaluations for {len(lifelong)} lifelong skills {lifelong}.")
    for name, seq in (("stage_wall_times", stage_wall_times), ("stage_trainable_params", stage_trainable_params)):
        if seq is not None and len(seq) != n_stages:
            raise ValueError(f"{name} has {len(seq)} entries for {n_stages} stages.")
    if mode not in (None, "scoped", "open"):
        raise ValueError(f"mode must be 'scoped', 'open' or None, got {mode!r}.")

    stages = []
    for i, ev in enumerate(stage_evals):
        skill = lifelong[i]
        if skill not in ev:
            raise ValueError(f"Stage {i + 1} ('{skill}') evaluation lacks its own skill; has {sorted(ev)}.")
        curve = (checkpoint_success or {}).get(skill)
        stages.append({
            "index": i + 1,
            "skill": skill,
            "wall_time_s": None if stage_wall_times is None else stage_wall_times[i],
            "trainable_params": None if stage_trainable_params is None else stage_trainable_params[i],
            "checkpoint_success": None if curve is None else [float(v) for v in curve],
            "eval": {k: _eval_dict(v) for k, v in ev.items()},
        })

    matrix_dict = None
    metrics: dict[str, Any] = {"fwt": None, "bwt": None, "nbt": None, "auc": None}
    if n_stages:
        learned = lifelong[:n_stages]
        rows = [
            [stage["eval"][s]["success_rate"] if s in stage["eval"] else None for s in learned]
            for stage in stages
        ]
        curves = {k: v for k, v in (checkpoint_success or {}).items() if k in learned}
        sm = SuccessMatrix(learned, rows, checkpoint_success=curves or None)
        matrix_dict = {"rows": learned, "cols": learned, **sm.to_dict()}
        matrix_dict.pop("skills")
        metrics = sm.summary()

    pretrain = None
    if pretrain_eval:
        per = {k: _eval_dict(v) for k, v in pretrain_eval.items()}
        pretrain = {"per_skill": per, "mean": sum(v["success_rate"] for v in per.values()) / len(per)}

    results = {
        "schema_version": RESULTS_SCHEMA_VERSION,
        "package_version": __version__,
        "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "method": method,
        "mode": mode,
        "config": json.loads(json.dumps(dict(config), default=str)),
        "text_encoder": None if text_encoder is None else dict(text_encoder),
        "suite": suite,
        "skills": {"pretrain": list(pretrain_skills), "lifelong": lifelong},
        "eval": {
            "n_episodes": int(eval_settings["n_episodes"]),
            "seed": int(eval_settings["seed"]),
            "max_steps": eval_settings.get("max_steps"),
        },
        "pretrain": pretrain,
        "pretrain_wall_time_s": pretrain_wall_time_s,
        "pretrain_trainable_params": pretrain_trainable_params,
        "stages": stages,
        "success_matrix": matrix_dict,
        **metrics,
    }
    results = _clean(results)
    try:
        validate_results(results)
    except ImportError:
        pass  # validation is a test-time check; writing does not need jsonschema
    return results


def validate_results(results: Mapping[str, Any]) -> None:
    """Validates a results dict against :data:`RESULTS_SCHEMA`.

    Raises:
        ImportError: jsonschema is not installed (``pip install ppl_rl[test]``).
        ValueError: the dict does not follow the schema; the message gives the path of the
            offending entry.
    """
    try:
        import jsonschema
    except ImportError as e:
        raise ImportError("validate_results needs jsonschema: pip install 'ppl_rl[test]' (or jsonschema)") from e
    version = results.get("schema_version") if isinstance(results, Mapping) else None
    if version != RESULTS_SCHEMA_VERSION:
        raise ValueError(
            f"results schema_version is {version!r}; this ppl_rl reads version {RESULTS_SCHEMA_VERSION}."
        )
    validator = jsonschema.Draft202012Validator(RESULTS_SCHEMA)
    errors = sorted(validator.iter_errors(results), key=lambda e: list(e.absolute_path))
    if errors:
        lines = [f"  at {'/'.join(map(str, e.absolute_path)) or '<root>'}: {e.message}" for e in errors[:10]]
        raise ValueError("results do not follow the results schema:\n" + "\n".join(lines))


def write_results(path: str | os.PathLike, results: Mapping[str, Any], overwrite: bool = False) -> Path:
    """Writes ``results`` to ``path`` atomically (tmp + fsync + ``os.replace``).

    Args:
        path: destination, usually ``<run>/results.json``.
        results: a results dict (see :func:`build_results`).
        overwrite: replace an existing file; without it an existing file raises.

    Returns:
        The path written.

    Raises:
        FileExistsError: ``path`` exists and ``overwrite`` is not set.
        ValueError: the dict holds NaN/inf (JSON cannot) or fails validation.
    """
    path = Path(path)
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path} exists; pass overwrite=True to replace it.")
    try:
        validate_results(results)
    except ImportError:
        pass
    return atomic_write_json(path, results)


def load_results(path: str | os.PathLike, validate: bool = True) -> dict[str, Any]:
    """Reads a ``results.json``, validating it against the schema (needs jsonschema) by default."""
    path = Path(path)
    with open(path) as f:
        results = json.load(f)
    if validate:
        try:
            validate_results(results)
        except ValueError as e:
            raise ValueError(f"{path}: {e}") from e
    return results


def _fmt(x: Any) -> str:
    return "–" if x is None else f"{x:.2f}"


def _mean(d: Mapping[str, Any] | None) -> Any:
    return None if d is None else d.get("mean")


def results_to_markdown(results_list: Sequence[Mapping[str, Any]]) -> str:
    """A markdown table comparing runs: method, pre-training mean, FWT per lifelong skill and mean,
    BWT, NBT, AUC. Cells a run does not define show ``–``.

    Args:
        results_list: results dicts (e.g. from :func:`load_results`).

    Returns:
        The table, one row per run, columns in the lifelong skills' order of first appearance.
    """
    if not results_list:
        raise ValueError("results_to_markdown needs at least one results dict.")
    skills: list[str] = []
    for r in results_list:
        for s in r["skills"]["lifelong"]:
            if s not in skills:
                skills.append(s)
    header = ["method", "pretrain avg", *[f"FWT {s}" for s in skills], "FWT avg", "BWT", "NBT", "AUC"]
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(["---"] + ["---:"] * (len(header) - 1)) + "|"]
    for r in results_list:
        name = r["method"] + (f" ({r['mode']})" if r.get("mode") else "")
        fwt = r.get("fwt") or {}
        per = fwt.get("per_skill", {})
        cells = [
            name,
            _fmt(_mean(r.get("pretrain"))),
            *[_fmt(per.get(s)) for s in skills],
            _fmt(fwt.get("mean")),
            _fmt(_mean(r.get("bwt"))),
            _fmt(_mean(r.get("nbt"))),
            _fmt(_mean(r.get("auc"))),
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"

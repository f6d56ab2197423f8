"""The ``results.json`` of a run: a versioned JSON schema, a builder, atomic I/O, a markdown table.

One file per (method, seed) run; PPL's two inference modes (``scoped``, ``open``) sit side by
side under ``lifelong``. Layout (schema version 1)::

    schema_version   1
    package_version  ppl_rl version that wrote the file
    method           a key of ppl_rl.lifelong.strategies.STRATEGIES ("ppl", "er", "multitask"...)
    config           the run's configuration (dict)
    text_encoder     TextEmbedding.describe() (encoder, model id, dim) or null
    suite            skill-suite name
    skills           {"pretrain": [...], "lifelong": [...]} in order
    eval             {"episodes", "seed", "checkpoints_per_stage"}: the evaluation protocol
    pretrain         {"per_skill": {skill: EvalResult}, "success": {skill: rate}, "mean"}
    stages           [stage 0 = pre-training, then one entry per lifelong stage]: {"stage", "name",
                     "skills", "trainable_parameters", "train_s", and for lifelong stages
                     "best_segment" (index of the kept checkpoint) and "checkpoints" (EvalResult
                     of the stage's skill at every checkpoint)}; extra facts allowed
                     (e.g. "replay_bytes" for ER)
    structure        method-specific facts (components, adapters), optional
    wall_time_s      whole run, optional
    lifelong         {mode: {                       (empty for multi-task baselines)
                       "fwt": {"per_skill", "mean", "variant"},
                       "bwt": {"per_stage", "mean"},      paper's definition (null when undefined)
                       "nbt": {"per_skill", "mean"}, "auc": {"per_skill", "mean", "fwt_variant"},
                       "success_matrix": SuccessMatrix.to_dict() (lifelong skills x stages),
                       "full_matrix": {"rows": ["pretrain", "after <skill>", ...],
                                       "cols": pretrain + lifelong skills, "values"},
                       "bwt_pretrain": mean over stages and pre-training skills of
                                       (success after the stage - success after pre-training),
                       "per_stage": [{skill: EvalResult} per stage]}}

``EvalResult`` entries are :meth:`ppl_rl.evaluation.EvalResult.to_dict` dicts (success rate,
Wilson 95% interval, per-episode successes, lengths and seeds, wall time). Metrics follow
:mod:`ppl_rl.metrics`. Undefined metrics are ``null``: JSON has no NaN.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from ppl_rl import __version__
from ppl_rl.fileio import atomic_write_json
from ppl_rl.metrics import SuccessMatrix

__all__ = [
    "MODES",
    "RESULTS_SCHEMA",
    "RESULTS_SCHEMA_VERSION",
    "build_results",
    "lifelong_metrics",
    "load_results",
    "result_rows",
    "results_to_markdown",
    "validate_results",
    "write_results",
]

RESULTS_SCHEMA_VERSION = 1
MODES = ("scoped", "open")

_num_or_null = {"type": ["number", "null"]}
_rate = {"type": "number", "minimum": 0, "maximum": 1}
_rate_or_null = {"type": ["number", "null"], "minimum": 0, "maximum": 1}
_str_list = {"type": "array", "items": {"type": "string"}}

_EVAL_RESULT = {
    "type": "object",
    "required": [
        "success_rate",
        "ci_low",
        "ci_high",
        "n",
        "successes",
        "episode_lengths",
        "seeds",
        "wall_time_s",
    ],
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
        "action_digests": _str_list,
    },
}
_SKILL_EVALS = {"type": "object", "additionalProperties": _EVAL_RESULT}
_PER_NUM = {"type": "object", "additionalProperties": _num_or_null}


def _metric(per: str) -> dict[str, Any]:
    return {"type": "object", "required": [per, "mean"], "properties": {per: _PER_NUM, "mean": _num_or_null}}


_LIFELONG_MODE = {
    "type": "object",
    "required": ["fwt", "bwt", "nbt", "auc", "success_matrix", "full_matrix", "bwt_pretrain", "per_stage"],
    "properties": {
        "fwt": _metric("per_skill"),
        "bwt": _metric("per_stage"),
        "nbt": _metric("per_skill"),
        "auc": _metric("per_skill"),
        "success_matrix": {
            "type": "object",
            "required": ["skills", "matrix"],
            "properties": {
                "skills": _str_list,
                "matrix": {"type": "array", "items": {"type": "array", "items": _rate_or_null}},
                "checkpoint_success": {
                    "type": "object",
                    "additionalProperties": {"type": "array", "items": _rate},
                },
            },
        },
        "full_matrix": {
            "type": "object",
            "required": ["rows", "cols", "values"],
            "properties": {
                "rows": _str_list,
                "cols": _str_list,
                "values": {"type": "array", "items": {"type": "array", "items": _rate_or_null}},
            },
        },
        "bwt_pretrain": _num_or_null,
        "per_stage": {"type": "array", "items": _SKILL_EVALS},
    },
}

#: JSON Schema (draft 2020-12) of ``results.json``, version :data:`RESULTS_SCHEMA_VERSION`.
RESULTS_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "ppl_rl results",
    "type": "object",
    "required": [
        "schema_version",
        "package_version",
        "method",
        "config",
        "text_encoder",
        "suite",
        "skills",
        "eval",
        "pretrain",
        "stages",
        "lifelong",
    ],
    "properties": {
        "schema_version": {"const": RESULTS_SCHEMA_VERSION},
        "package_version": {"type": "string"},
        "method": {"type": "string", "minLength": 1},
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
            "required": ["episodes", "seed"],
            "properties": {
                "episodes": {"type": "integer", "minimum": 1},
                "seed": {"type": "integer"},
                "checkpoints_per_stage": {"type": "integer", "minimum": 1},
            },
        },
        "pretrain": {
            "type": "object",
            "required": ["per_skill", "mean"],
            "properties": {
                "per_skill": _SKILL_EVALS,
                "success": {"type": "object", "additionalProperties": _rate},
                "mean": _rate,
            },
        },
        "stages": {
            "type": "array",
            "items": {
                "type": "object",
                "required": ["stage", "name", "skills", "trainable_parameters", "train_s"],
                "properties": {
                    "stage": {"type": "integer", "minimum": 0},
                    "name": {"type": "string"},
                    "skills": _str_list,
                    "trainable_parameters": {"type": "integer", "minimum": 0},
                    "train_s": {"type": "number", "minimum": 0},
                    "best_segment": {"type": "integer", "minimum": 0},
                    "checkpoints": {"type": "array", "items": _EVAL_RESULT},
                },
            },
        },
        "structure": {"type": "object"},
        "wall_time_s": {"type": "number", "minimum": 0},
        "lifelong": {
            "type": "object",
            "propertyNames": {"enum": list(MODES)},
            "additionalProperties": _LIFELONG_MODE,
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


def lifelong_metrics(
    pretrain_skills: Sequence[str],
    lifelong_skills: Sequence[str],
    pretrain_success: Mapping[str, float],
    fwt_success: Mapping[str, float],
    stage_evals: Sequence[Mapping[str, Any]],
    checkpoint_success: Mapping[str, Sequence[float]] | None = None,
) -> dict[str, Any]:
    """The ``lifelong[mode]`` entry for one inference mode.

    Args:
        pretrain_skills: pre-training skills (columns of the full matrix before the lifelong ones).
        lifelong_skills: lifelong skills learned so far, in order (stage ``i`` learns the ``i``-th).
        pretrain_success: ``{skill: success after pre-training}``.
        fwt_success: ``{lifelong skill: success of the kept (best) checkpoint}``, the diagonal.
        stage_evals: per stage, ``{skill: EvalResult}`` of the earlier skills (pre-training and
            lifelong) evaluated with the stage's kept model in this mode.
        checkpoint_success: ``{skill: [success at every checkpoint]}`` (for the FWT variants).

    Returns:
        ``{fwt, bwt, nbt, auc, success_matrix, full_matrix, bwt_pretrain, per_stage}``.
    """
    life = list(lifelong_skills)
    pre = list(pretrain_skills)
    n = len(stage_evals)
    if n == 0 or n > len(life):
        raise ValueError(f"Need 1..{len(life)} stage evaluations for lifelong skills {life}, got {n}.")
    life = life[:n]
    cols = pre + life
    mat: list[list[float | None]] = [[None] * n for _ in range(n)]
    full: list[list[float | None]] = [[None] * len(cols) for _ in range(n + 1)]
    for j, sk in enumerate(pre):
        full[0][j] = float(pretrain_success[sk])
    for i, ev in enumerate(stage_evals):
        if life[i] not in fwt_success:
            raise ValueError(f"fwt_success lacks stage {i + 1}'s skill '{life[i]}'.")
        mat[i][i] = float(fwt_success[life[i]])
        full[i + 1][len(pre) + i] = mat[i][i]
        for sk, r in ev.items():
            if sk == life[i]:
                continue  # the diagonal is the kept checkpoint's success (FWT) by definition
            if sk not in cols:
                raise ValueError(f"Stage {i + 1} evaluated unknown skill '{sk}'; known: {cols}.")
            rate = float(_eval_dict(r)["success_rate"])
            full[i + 1][cols.index(sk)] = rate
            if sk in life:
                mat[i][life.index(sk)] = rate
    curves = {k: list(v) for k, v in (checkpoint_success or {}).items() if k in life}
    sm = SuccessMatrix(life, mat, checkpoint_success=curves or None)
    drops = [
        full[i + 1][j] - full[0][j] for i in range(n) for j in range(len(pre)) if full[i + 1][j] is not None
    ]
    return _clean(
        {
            **sm.summary(),
            "success_matrix": sm.to_dict(),
            "full_matrix": {
                "rows": ["pretrain"] + [f"after {sk}" for sk in life],
                "cols": cols,
                "values": full,
            },
            "bwt_pretrain": float(sum(drops) / len(drops)) if drops else None,
            "per_stage": [{k: _eval_dict(v) for k, v in ev.items()} for ev in stage_evals],
        }
    )


def build_results(
    method: str,
    config: Mapping[str, Any],
    suite: str,
    pretrain_skills: Sequence[str],
    lifelong_skills: Sequence[str],
    eval_settings: Mapping[str, Any],
    pretrain_eval: Mapping[str, Any],
    stages: Sequence[Mapping[str, Any]],
    stage_evals: Sequence[Mapping[str, Mapping[str, Any]]] = (),
    text_encoder: Mapping[str, Any] | None = None,
    structure: Mapping[str, Any] | None = None,
    wall_time_s: float | None = None,
) -> dict[str, Any]:
    """Assembles a schema-valid results dict, computing the matrices and metrics of every mode.

    Args:
        method: method name.
        config: the run's configuration.
        suite: skill-suite name.
        pretrain_skills: pre-training skill names.
        lifelong_skills: lifelong skill names, in learning order.
        eval_settings: ``{"episodes", "seed", "checkpoints_per_stage"?}``.
        pretrain_eval: ``{skill: EvalResult}`` after pre-training.
        stages: the ``stages`` entries (stage 0 = pre-training; lifelong stages carry
            ``best_segment`` and ``checkpoints``, whose best entry gives the FWT).
        stage_evals: per lifelong stage, ``{mode: {skill: EvalResult}}`` of the earlier skills.
        text_encoder: ``TextEmbedding.describe()``.
        structure: method-specific facts.
        wall_time_s: whole run.

    Returns:
        The results dict (validated when jsonschema is installed).
    """
    pre = {k: _eval_dict(v) for k, v in pretrain_eval.items()}
    if not pre:
        raise ValueError("pretrain_eval is empty.")
    pre_success = {k: v["success_rate"] for k, v in pre.items()}
    stages = [dict(st) for st in stages]
    life_stages = [st for st in stages if st.get("stage", 0) > 0]
    if len(life_stages) != len(stage_evals):
        raise ValueError(f"{len(life_stages)} lifelong stages but {len(stage_evals)} stage evaluations.")
    out: dict[str, Any] = {
        "schema_version": RESULTS_SCHEMA_VERSION,
        "package_version": __version__,
        "method": method,
        "config": json.loads(json.dumps(dict(config), default=str)),
        "text_encoder": None if text_encoder is None else dict(text_encoder),
        "suite": suite,
        "skills": {"pretrain": list(pretrain_skills), "lifelong": list(lifelong_skills)},
        "eval": dict(eval_settings),
        "pretrain": {
            "per_skill": pre,
            "success": pre_success,
            "mean": sum(pre_success.values()) / len(pre_success),
        },
        "stages": [_clean(json.loads(json.dumps(st, default=_eval_dict))) for st in stages],
        "lifelong": {},
    }
    if structure is not None:
        out["structure"] = dict(structure)
    if wall_time_s is not None:
        out["wall_time_s"] = float(wall_time_s)
    if stage_evals:
        life = list(lifelong_skills)
        fwt, curves = {}, {}
        for k, st in enumerate(out["stages"][1:][: len(stage_evals)]):
            ck = st.get("checkpoints") or []
            if not ck or "best_segment" not in st:
                raise ValueError(f"Lifelong stage {st.get('stage')} lacks 'checkpoints'/'best_segment'.")
            fwt[life[k]] = ck[st["best_segment"]]["success_rate"]
            curves[life[k]] = [c["success_rate"] for c in ck]
        tests = [st.get("test") for st in out["stages"][1:][: len(stage_evals)]]
        if tests and all(tests):
            # The kept checkpoints scored on episodes that did not choose them (unbiased FWT).
            per = {life[k]: t["success_rate"] for k, t in enumerate(tests)}
            out["fwt_test"] = {"per_skill": per, "mean": sum(per.values()) / len(per),
                               "episodes": tests[0]["n"], "seed": tests[0].get("eval_seed")}
        for mode in stage_evals[0]:
            if mode not in MODES:
                raise ValueError(f"Unknown mode {mode!r}; valid: {MODES}.")
            out["lifelong"][mode] = lifelong_metrics(
                pretrain_skills, life, pre_success, fwt, [ev[mode] for ev in stage_evals], curves
            )
    out = _clean(out)
    try:
        validate_results(out)
    except ImportError:
        pass  # validation is a test-time check; building does not need jsonschema
    return out


def validate_results(results: Mapping[str, Any]) -> None:
    """Validates a results dict against :data:`RESULTS_SCHEMA`.

    Raises:
        ImportError: jsonschema is not installed (a dependency of ppl_rl).
        ValueError: the dict does not follow the schema; the message gives the path of the
            offending entry.
    """
    try:
        import jsonschema
    except ImportError as e:
        raise ImportError(
            "validate_results needs jsonschema: pip install jsonschema (a dependency of ppl_rl)"
        ) from e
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


def entries_when_learned(results: Mapping[str, Any]) -> dict[str, dict]:
    """``{skill: entry}`` of every skill as evaluated when it was learned: its pre-training entry,
    or the kept (best-segment) FWT checkpoint of its lifelong stage."""
    learned = dict(results["pretrain"]["per_skill"])
    for stage in results["stages"][1:]:
        learned[stage["skills"][0]] = stage["checkpoints"][stage["best_segment"]]
    return learned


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
    return None if not d else d.get("mean")


def result_rows(results: Mapping[str, Any]) -> list[tuple[str, Mapping[str, Any] | None]]:
    """``(label, lifelong[mode] or None)`` per row: one row per mode, or one row without stages."""
    modes = results.get("lifelong") or {}
    if not modes:
        return [(results["method"], None)]
    return [(f"{results['method']} ({m})", modes[m]) for m in modes]


def results_to_markdown(results_list: Sequence[Mapping[str, Any]]) -> str:
    """A markdown table comparing runs, one row per (method, mode): pre-training mean, FWT per
    lifelong skill and mean, FWT of the kept checkpoints on separate test episodes (``fwt_test``),
    BWT, NBT, AUC, and the change on pre-training skills. Cells a run
    does not define show ``–``.

    Args:
        results_list: results dicts (e.g. from :func:`load_results`).

    Returns:
        The table, columns in the lifelong skills' order of first appearance.
    """
    if not results_list:
        raise ValueError("results_to_markdown needs at least one results dict.")
    skills: list[str] = []
    for r in results_list:
        for s in r["skills"]["lifelong"]:
            if s not in skills:
                skills.append(s)
    header = [
        "method",
        "pretrain avg",
        *[f"FWT {s}" for s in skills],
        "FWT avg",
        "FWT test avg",
        "BWT",
        "NBT",
        "AUC",
        "BWT pretrain",
    ]
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(["---"] + ["---:"] * (len(header) - 1)) + "|"]
    for r in results_list:
        for label, lr in result_rows(r):
            lr = lr or {}
            per = (lr.get("fwt") or {}).get("per_skill", {})
            cells = [
                label,
                _fmt(_mean(r.get("pretrain"))),
                *[_fmt(per.get(s)) for s in skills],
                _fmt(_mean(lr.get("fwt"))),
                _fmt(_mean(r.get("fwt_test")) if lr else None),
                _fmt(_mean(lr.get("bwt"))),
                _fmt(_mean(lr.get("nbt"))),
                _fmt(_mean(lr.get("auc"))),
                _fmt(lr.get("bwt_pretrain")),
            ]
            lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"

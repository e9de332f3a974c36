"""Cross-validation by sequence: the folds, and the hash that freezes the recipe they run.

A fold holds out whole sequences: the recipe is trained (learner, range models, prior map) on the
others and scored on the held-out ones, so every sequence is scored once by a recipe that never
saw it. ``loso`` holds out one sequence per fold; an integer k splits the sequences, in the order
given, into k contiguous groups of near-equal size (``numpy.array_split``'s rule).

:func:`recipe_hash` is the resolved recipe's identity: the stages' tasks, overrides, inputs and
checkpoints and the final stage, less what only says how the work is spread or shown (``n_jobs=``
overrides, the ``reference`` columns, the MLflow experiment's name). Result files record it, and
``cv`` refuses fold runs whose hash differs from the recipe it runs.

:func:`cv_metrics` turns the folds' held-out sequences into a seed's cv figures; ``cv`` uses it on
its fold runs, and ``aggregate files=`` on the result files of single folds recorded apart (folds
run on different machines, whose cv folder is gone).
"""

from __future__ import annotations

import hashlib
import json
import math

import numpy as np

from uloc.errors import ULocError

#: overrides that change where or how fast the work runs, not what it computes
NOT_COMPUTATION = ("n_jobs=",)
#: the metrics of a fold's held-out sequence that a cv reports (those the run reported)
COLUMNS = ("rmse", "rmse_cm", "rmse_G", "frac_uncovered", "rmse_covered", "rmse_uncovered")
#: those a cv averages over its held-out sequences
MEANS = ("rmse", "rmse_cm", "rmse_G")


def make_folds(scheme, sequences: list[str]) -> list[dict[str, list[str]]]:
    """The folds of ``scheme`` (``loso`` or an integer k >= 2) over ``sequences``: a list of
    ``{"test": [...], "train": [...]}``, every sequence in exactly one fold's test."""
    names = [str(s) for s in sequences]
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})[0]
        raise ULocError(f"cv: sequence {dup} is listed twice")
    if len(names) < 2:
        raise ULocError(f"cv: needs at least two sequences, got {names}")
    if scheme == "loso":
        groups = [[n] for n in names]
    else:
        if isinstance(scheme, bool) or not isinstance(scheme, int) or not 2 <= scheme <= len(names):
            raise ULocError(f"folds={scheme}: loso (leave one sequence out) or a number of folds from 2 to "
                            f"{len(names)} (the sequences)")
        groups = [list(g) for g in np.array_split(np.array(names, dtype=object), scheme)]
    return [{"test": g, "train": [n for n in names if n not in g]} for g in groups]


def _computation(recipe: dict) -> dict:
    """The part of a resolved recipe (a plain dict) that decides what it computes."""
    stages = {}
    for name, spec in (recipe.get("stages") or {}).items():
        spec = dict(spec)
        for key in ("overrides", "extra"):
            spec[key] = [o for o in spec.get(key) or [] if not str(o).startswith(NOT_COMPUTATION)]
        spec.setdefault("inputs", {})
        spec["inputs"] = spec["inputs"] or {}
        spec.setdefault("ckpt_path", None)
        stages[name] = spec
    return {"name": recipe.get("name"), "stages": stages, "final": recipe.get("final") or (list(stages) or [None])[-1]}


def recipe_hash(recipe: dict) -> str:
    """The first 16 hex digits of the SHA-256 of the recipe's computation (see the module doc)."""
    text = json.dumps(_computation(recipe), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def cv_metrics(per_sequence: dict[str, dict[str, float]]) -> dict[str, float]:
    """A seed's cv metrics: ``per_sequence`` maps each held-out sequence to its metrics (named as
    in ``COLUMNS``) in the fold that held it out. Out come ``test/<col>/<sequence>`` and, for
    ``MEANS``, ``test/<col>`` (the mean over the held-out sequences, each weighing the same) and
    ``test/<col>_max`` (the worst)."""
    out: dict[str, float] = {}
    for seq, values in per_sequence.items():
        for col in COLUMNS:
            value = values.get(col)
            if value is not None and not math.isnan(float(value)):
                out[f"test/{col}/{seq}"] = float(value)
    for col in MEANS:
        found = [out[f"test/{col}/{seq}"] for seq in per_sequence if f"test/{col}/{seq}" in out]
        if found:
            out[f"test/{col}"] = float(np.mean(found))
            out[f"test/{col}_max"] = float(max(found))
    return out

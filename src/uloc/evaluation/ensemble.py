"""The seeds of one configuration as an ensemble: a second uncertainty estimate beside the
Gaussian head.

From the seeds' ``predictions.csv`` (same test windows, aligned on sequence and time): the
ensemble's prediction is the mean of the seeds' tag midpoints; its uncertainty the spread of
the seeds (per-axis variance, ddof 1). With Gaussian-head seeds, also the mixture: the mean of
the heads' variances plus the spread. Each is scored like the head
(:func:`uloc.evaluation.uncertainty.gaussian_scores`).
"""

from __future__ import annotations

import logging
import re
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd

from uloc.evaluation import scoring
from uloc.evaluation.uncertainty import gaussian_scores, reliability_curve

log = logging.getLogger("uloc")

_POS = re.compile(r"^pred_pt(\d+)([xyz])$")


def _axes(frame: pd.DataFrame) -> tuple[list[str], list[str]]:
    """The tag ids and axes of a predictions table's ``pred_pt<tag><axis>`` columns, in order."""
    found = [m.groups() for m in map(_POS.match, frame.columns) if m]
    return list(dict.fromkeys(t for t, _ in found)), list(dict.fromkeys(a for _, a in found))


def _mid(frame: pd.DataFrame, prefix: str, tags, axes) -> np.ndarray:
    return np.stack([np.mean([frame[f"{prefix}_pt{t}{a}"] for t in tags], axis=0) for a in axes], axis=1)


def seed_ensemble(frames: list[pd.DataFrame], scale: float = 1.0):
    """Seeds' prediction tables -> ({metric: value}, {estimate: reliability curve}); metrics
    ``ensemble/rmse[/<sequence>]`` (in the unit of ``scale``) and ``ensemble/<estimate>/<score>``
    for the estimates ``spread`` and (Gaussian heads) ``mixture``."""
    if len(frames) < 2:
        return {}, {}
    keys = ["sequence", "t"]
    base = frames[0][keys]
    for i, frame in enumerate(frames[1:], 1):
        if len(frame) != len(base) or not (frame[keys].values == base.values).all():
            raise ValueError(f"seed {i}'s predictions cover other test windows than seed 0's")
    tags, axes = _axes(frames[0])
    mids = np.stack([_mid(f, "pred", tags, axes) for f in frames])  # (seeds, N, d)
    label = _mid(frames[0], "label", tags, axes)
    mean = mids.mean(axis=0)
    err = mean - label
    metrics = {"ensemble/rmse": scoring.rmse(err) * scale}
    for name in base.sequence.unique():
        sel = (base.sequence == name).values
        metrics[f"ensemble/rmse/{name}"] = scoring.rmse(err[sel]) * scale
    spread = mids.var(axis=0, ddof=1)
    # windows where every seed gives the same estimate (deterministic parts, e.g. a fused run's
    # geometric windows) have no spread: it is no uncertainty estimate there, so it is not scored
    # (its NLL would be dominated by err^2 / 0)
    estimates = {} if (spread <= 0).all(axis=1).any() else {"spread": spread}
    if all(f"std_pt{tags[0]}{axes[0]}" in f.columns for f in frames):
        head = np.stack([np.stack([sum(f[f"std_pt{t}{a}"] ** 2 for t in tags) / len(tags) ** 2 for a in axes], axis=1)
                         for f in frames])  # (seeds, N, d) variance of each seed's midpoint
        estimates["mixture"] = head.mean(axis=0) + mids.var(axis=0, ddof=0)
    curves = {}
    if "mixture" in estimates:  # the heads themselves, every seed's errors with its own variances
        pooled_err = (mids - label[None]).reshape(-1, len(axes))
        curves["Gaussian head (seeds pooled)"] = reliability_curve(pooled_err, head.reshape(-1, len(axes)))
    for name, var in estimates.items():
        for key, value in gaussian_scores(err, var, scale).items():
            metrics[f"ensemble/{name}/{key}"] = value
        curves[f"seed ensemble ({name})"] = reliability_curve(err, var)
    return metrics, curves


def download_predictions(client, runs) -> list[pd.DataFrame] | None:
    """Each run's ``predictions.csv`` artifact, or None when one is missing."""
    frames = []
    with tempfile.TemporaryDirectory() as tmp:
        for run in runs:
            try:
                path = client.download_artifacts(run.info.run_id, "predictions.csv", tmp)
            except Exception as exc:  # an old or failed run without predictions: no ensemble
                log.info("seed ensemble skipped: run %s has no predictions.csv (%s)", run.info.run_id, exc)
                return None
            frames.append(pd.read_csv(path))
            Path(path).unlink()
    return frames

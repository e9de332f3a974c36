"""``breakdown``: where along each sequence a run's error comes from.

    python -m uloc breakdown predictions=<run>/predictions.csv [sequence=ntu_night_04] [seconds=20]

For every segment of ``seconds`` of each sequence: the RMSE of the tags' midpoint (the point the
metric scores, in the file's label frame), its worst error, and the segment's share of the
sequence's squared error, so that a poor RMSE can be traced to a stretch (a start parked beside a
multipath anchor, an outage with one anchor heard) instead of guessed at. It needs only the file,
which every ``fit``, ``test``, ``baseline`` and ``fuse`` run writes; the table is printed and saved
as ``breakdown.csv`` in the run folder.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pandas as pd

from uloc.errors import ULocError
from uloc.evaluation.estimates import Estimates
from uloc.utils import positive

_COLUMN = re.compile(r"^pred_pt(\d+)([xyz])$")


def midpoint_errors(frame: pd.DataFrame, path: str = "predictions") -> np.ndarray:
    """Per row: |midpoint(pred) - midpoint(label)| over the tags and axes the file has."""
    pairs = [(m.group(1), m.group(2)) for c in frame.columns if (m := _COLUMN.match(c))]
    missing = [f"label_pt{k}{a}" for k, a in pairs if f"label_pt{k}{a}" not in frame.columns]
    if missing:
        raise ULocError(f"{path}: lacks {', '.join(missing)} (needs the label columns of fit/test/baseline)")
    tags = sorted({k for k, _ in pairs})
    axes = sorted({a for _, a in pairs})
    pred = np.stack([frame[[f"pred_pt{k}{a}" for a in axes]].to_numpy(float) for k in tags], 1).mean(1)
    label = np.stack([frame[[f"label_pt{k}{a}" for a in axes]].to_numpy(float) for k in tags], 1).mean(1)
    return np.linalg.norm(pred - label, axis=1)


def segment_table(frame: pd.DataFrame, seconds: float, path: str = "predictions") -> pd.DataFrame:
    """One row per (sequence, segment): start_s, end_s (from the sequence's first row), rows,
    rmse, max, share (of the sequence's squared error); then one row per sequence (segment 'all')."""
    seconds = positive(seconds, "seconds", "must be a finite number > 0")
    err = midpoint_errors(frame, path)
    if not np.isfinite(err).all():
        raise ULocError(f"{path}: {int((~np.isfinite(err)).sum())} rows with non-finite positions")
    rows = []
    for name, idx in frame.groupby("sequence", sort=False).indices.items():
        t = frame["t"].to_numpy(float)[idx]
        e = err[idx]
        order = np.argsort(t, kind="stable")
        t, e = t[order] - t[order][0], e[order]
        total = float((e**2).sum())
        seg = np.floor(t / seconds).astype(int)
        for s in np.unique(seg):
            part = e[seg == s]
            rows.append({"sequence": name, "segment": int(s), "start_s": s * seconds, "end_s": (s + 1) * seconds,
                         "rows": len(part), "rmse": float(np.sqrt((part**2).mean())), "max": float(part.max()),
                         "share": float((part**2).sum() / total) if total > 0 else 0.0})
        rows.append({"sequence": name, "segment": "all", "start_s": 0.0, "end_s": float(t[-1]), "rows": len(e),
                     "rmse": float(np.sqrt((e**2).mean())), "max": float(e.max()), "share": 1.0})
    return pd.DataFrame(rows)


def breakdown(cfg):
    path = str(cfg.predictions)
    frame = Estimates.read_frame(path, "predictions")
    if cfg.sequence is not None:
        name = str(cfg.sequence)
        if name not in set(frame["sequence"]):
            raise ULocError(f"sequence={name}: not in {path} (has: {', '.join(frame['sequence'].unique())})")
        frame = frame[frame["sequence"] == name]
    table = segment_table(frame, cfg.seconds, path)
    out = Path(str(cfg.paths.output_dir))
    out.mkdir(parents=True, exist_ok=True)
    table.to_csv(out / "breakdown.csv", index=False)
    for name, part in table.groupby("sequence", sort=False):
        print(f"\n{name}  (RMSE of the tags' midpoint, m; share = of the sequence's squared error)")
        print(f"{'from s':>7} {'to s':>7} {'rows':>6} {'rmse':>8} {'max':>8} {'share':>6}")
        for r in part.itertuples():
            label = "all" if r.segment == "all" else f"{r.start_s:7.0f} {r.end_s:7.0f}"
            print(f"{label:>15} {r.rows:>6} {r.rmse:>8.2f} {r.max:>8.2f} {r.share:>6.1%}")
    print(f"\n[uloc] table: {out / 'breakdown.csv'}")
    overall = table[table["segment"] == "all"]
    return {f"breakdown/rmse/{r.sequence}": r.rmse for r in overall.itertuples()}, {"table": table}

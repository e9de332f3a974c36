"""How well a Gaussian-head learner's sigma tracks its error on MCD, where GO's learned prior acts.

    python benchmarks/head_sigma_vs_error.py <fit run>/predictions.csv

For each test window's last row and tag: the error of the learner's position against the labels,
the head's sigma (the root of the three variances' sum, as ``go.learned_sigma_ref`` uses it) and
the most anchors any tag hears at that row (from the packed files under
``$ULOC_DATA_DIR/mcd/slamprior``). Prints the error and sigma at the rows where GO's prior acts
(no tag hears more than two anchors) and elsewhere, their rank correlation, and the error per
quintile of sigma at the prior's rows.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np
import pandas as pd

from uloc.data.readers import read_mcd_csv


def main(path: str) -> None:
    pred = pd.read_csv(path)
    if not any(c.startswith("std_pt") for c in pred.columns):
        sys.exit(f"{path}: no std_pt* columns (not a model.head=gaussian run)")
    root = Path(os.environ.get("ULOC_DATA_DIR", "data")) / "mcd" / "slamprior"
    parts = []
    for name, g in pred.groupby("sequence", sort=False):
        seq = read_mcd_csv(root / f"{name}_packed.csv", name=name)
        heard = (seq.ranges > 0).sum(-1).max(1)  # per row: the most anchors a tag hears
        idx = np.searchsorted(seq.t, g["t"].to_numpy() - 1e-6)
        if not np.allclose(seq.t[idx], g["t"].to_numpy(), atol=1e-4):
            sys.exit(f"{path}: the times of {name} do not match {root / f'{name}_packed.csv'}")
        for k in (0, 1):
            p = g[[f"pred_pt{k}{a}" for a in "xyz"]].to_numpy()
            y = g[[f"label_pt{k}{a}" for a in "xyz"]].to_numpy()
            s = g[[f"std_pt{k}{a}" for a in "xyz"]].to_numpy()
            parts.append(pd.DataFrame({"seq": name, "heard": heard[idx], "err": np.linalg.norm(p - y, axis=1),
                                       "head": np.sqrt((s**2).sum(1))}))
    d = pd.concat(parts)
    rms = lambda e: float(np.sqrt(np.mean(np.square(e))))  # noqa: E731
    for label, part in (("prior acts (<= 2 anchors)", d[d.heard <= 2]), ("3+ anchors", d[d.heard > 2])):
        q = np.percentile(part["head"], [10, 50, 90])
        rho = part[["err", "head"]].corr("spearman").iloc[0, 1]
        print(f"{label}: {len(part)} rows, error RMS {rms(part.err):.2f} m, median {part.err.median():.2f} m; "
              f"head sigma q10/50/90 {q[0]:.2f}/{q[1]:.2f}/{q[2]:.2f} m; Spearman {rho:.2f}")
    a = d[d.heard <= 2].copy()
    a["quintile"] = pd.qcut(a["head"], 5, labels=False) + 1
    table = a.groupby("quintile").agg(rows=("err", "size"), err_rms=("err", rms), err_median=("err", "median"),
                                      head_median=("head", "median"))
    print(table.round(2).to_string())


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit(__doc__)
    main(sys.argv[1])

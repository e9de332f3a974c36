"""Checks on the real data in ../shared/data (or ULOC_DATA_DIR); skipped when it is absent."""

from __future__ import annotations

import csv

import pytest
from conftest import compose_cfg

from uloc.tasks import builders

pytestmark = pytest.mark.realdata

TRAIN = ["ntu_day_04", "ntu_day_05", "ntu_day_06", "ntu_day_09", "ntu_night_03", "ntu_night_09", "ntu_night_12"]
TEST = ["ntu_day_02", "ntu_day_10", "ntu_night_04", "ntu_night_13"]


def independent_count(path, lo_frac=0.0, hi_frac=1.0, seq_len=20):
    """Windows of rows [round(T*lo), round(T*hi)) by the method page's rules, with csv + loops."""
    with open(path, newline="") as fh:
        reader = csv.reader(fh)
        next(reader)
        rows = [[float(c) for c in r] for r in reader]
    n = len(rows)
    lo, hi = round(n * lo_frac), round(n * hi_frac)
    rows = rows[lo:hi]
    times = [r[0] for r in rows]
    heard = []
    for r in rows:
        dis0 = [r[7 + 3 * a] for a in range(10)]
        dis1 = [r[37 + 3 * a] for a in range(10)]
        heard.append(sum(1 for a in range(10) if dis0[a] > 0 or dis1[a] > 0))
    count = 0
    for i in range(len(rows) - seq_len + 1):
        if times[i + seq_len - 1] - times[i] < 2 * seq_len * 0.05 and max(heard[i:i + seq_len]) >= 1:
            count += 1
    return count


def test_mcd_window_counts_per_split(tmp_path, real_root):
    cfg = compose_cfg(tmp_path, ["data=mcd", f"data.root={real_root}"])
    dm = builders.build_datamodule(cfg.data)
    dm.setup("fit")
    folder = real_root / "mcd" / "slamprior"
    assert dm.splits["train"].names == TRAIN and dm.splits["test"].names == TEST
    for name in TRAIN:
        path = folder / f"{name}_packed.csv"
        assert dm.splits["train"].counts[name] == independent_count(path, 0.0, 0.9), name
        assert dm.splits["val"].counts[f"{name}:val"] == independent_count(path, 0.9, 1.0), name
    for name in TEST:
        assert dm.splits["test"].counts[name] == independent_count(folder / f"{name}_packed.csv"), name
    assert dm.input_dim == 20 and dm.output_dim == 6


def test_ronet_split(tmp_path, real_root):
    cfg = compose_cfg(tmp_path, ["data=ronet", f"data.root={real_root}"])
    dm = builders.build_datamodule(cfg.data)
    dm.setup("fit")
    assert dm.splits["test"].names == ["02-38", "fast-02-27"]
    assert dm.splits["val"].names == ["02-32"]
    assert (dm.input_dim, dm.output_dim, dm.unit) == (8, 2, "cm")
    assert len(dm.splits["train"].starts) > 20_000

"""check-data on simulated data: consistent ranges, and a swap of two anchor columns found."""

from __future__ import annotations

import numpy as np
from conftest import compose_cfg

from uloc.data.readers import MCD_COLUMNS
from uloc.data.sim import write_sim_dataset
from uloc.tasks.check_data import check_data


def _cfg(tmp_path, root):
    return compose_cfg(tmp_path, ["data=mcd", f"data.root={root}", "+data.subdir=sim", "data.train=[tr0,tr1]",
                                  "data.test=[te0]", "data.optional=[]"], config_name="check-data")


def test_clean_data_reports_no_swap(tmp_path):
    root = write_sim_dataset(tmp_path / "root", {"tr0": 800, "tr1": 800, "te0": 400}, seed=6)
    metrics, out = check_data(_cfg(tmp_path, root))
    assert not out["proposed"] and (out["assignment"] == np.arange(10)).all()
    assert metrics["quality/median_abs_residual_m"] < 0.5  # noise 0.1 m plus NLOS bias
    text = out["report"].read_text()
    for heading in ("Range consistency", "Label frames", "Coverage", "Visibility"):
        assert heading in text
    assert (out["report"].parent / "coverage_map.png").is_file()
    cov = out["coverage"]
    assert list(cov.sequence) == ["te0"] and 0.0 <= cov.iloc[0]["beyond_10m"] <= 1.0


def test_swapped_anchor_columns_are_found(tmp_path, capsys):
    root = write_sim_dataset(tmp_path / "root", {"tr0": 800, "tr1": 800, "te0": 400}, seed=6)
    a, b = 2, 5
    for path in (root / "sim").glob("*/*_packed.csv"):
        values = np.loadtxt(path, delimiter=",", comments="#")
        for k in (0, 1):
            for q in ("dis", "fps", "rss"):
                i, j = MCD_COLUMNS.index(f"{q}_{k}_{a}"), MCD_COLUMNS.index(f"{q}_{k}_{b}")
                values[:, [i, j]] = values[:, [j, i]]
        np.savetxt(path, values, delimiter=",", fmt="%.6f", header=",".join(MCD_COLUMNS), comments="# ")
    _, out = check_data(_cfg(tmp_path, root))
    assert out["proposed"]
    assert out["assignment"][a] == b and out["assignment"][b] == a
    assert (np.delete(out["assignment"], [a, b]) == np.delete(np.arange(10), [a, b])).all()
    printed = capsys.readouterr().out
    assert f"column {a} -> anchor {b}" in printed and f"column {b} -> anchor {a}" in printed
    flagged = out["residual_table"]
    assert set(flagged[flagged.flag].anchor) >= {a, b}

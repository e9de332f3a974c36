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


def test_a_biased_and_a_dead_anchor_are_flagged_per_sequence(tmp_path, capsys):
    """A 1 m bias on one anchor and another anchor dead in the test sequence (perturb's faults):
    check-data flags both there, the bias estimated within 0.2 m, and nothing else."""
    from uloc.data.faults import Fault, apply
    from uloc.data.readers import read_mcd_csv, write_mcd_csv

    root = write_sim_dataset(tmp_path / "root", {"tr0": 800, "tr1": 800, "te0": 400}, seed=6)
    for path in (root / "sim").glob("*/te0_packed.csv"):
        seq = read_mcd_csv(path)
        faulty, _ = apply(seq, [Fault.parse({"kind": "bias", "anchor": 3, "meters": 1.0}, 10),
                                Fault.parse({"kind": "dead", "anchor": 6}, 10)])
        write_mcd_csv(path, faulty)
    metrics, out = check_data(_cfg(tmp_path, root))
    flagged = out["anchor_health"].query("flag != ''")
    assert sorted(zip(flagged.sequence, flagged.anchor, strict=True)) == [("te0", 3), ("te0", 6)], flagged
    row = flagged.set_index("anchor").loc[3]
    assert row.flag.startswith("biased") and abs(row.bias - 1.0) <= 0.2
    assert flagged.set_index("anchor").loc[6].flag == "dead"
    assert "te0 anchor 3 biased" in capsys.readouterr().out and metrics["quality/anchor_faults"] == 2

"""Fault injection (uloc.data.faults, ``python -m uloc perturb``): each fault class does what it
says, deterministically, and bad faults are one-line errors."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import run_cli_here

from uloc.data.faults import Fault, apply
from uloc.data.readers import read_mcd_csv
from uloc.data.sim import write_sim_dataset
from uloc.errors import ULocError


@pytest.fixture
def seq(tmp_path):
    root = write_sim_dataset(tmp_path / "sim", {"s": 1200}, seed=4)
    return read_mcd_csv(root / "sim" / "slamprior" / "s_packed.csv")


def busiest(seq) -> int:
    return int(np.argmax((seq.ranges > 0).sum(axis=(0, 1))))


def test_each_fault_class_changes_what_it_names(seq):
    a = busiest(seq)
    heard = seq.ranges > 0
    rel = seq.t - seq.t[0]
    dead, _ = apply(seq, [Fault("dead", anchor=a, start=10.0, end=30.0)])
    span = (rel >= 10) & (rel < 30)
    assert not (dead.ranges[span][..., a] > 0).any() and (dead.power[span][..., a, :][~heard[span][..., a]] <= -200).all()
    np.testing.assert_array_equal(dead.ranges[~span], seq.ranges[~span])
    biased, _ = apply(seq, [Fault("bias", anchor=a, meters=1.0)])
    np.testing.assert_allclose(biased.ranges[..., a][heard[..., a]], seq.ranges[..., a][heard[..., a]] + 1.0)
    np.testing.assert_array_equal(np.delete(biased.ranges, a, axis=2), np.delete(seq.ranges, a, axis=2))
    scaled, _ = apply(seq, [Fault("scale", anchor=a, factor=1.01)])
    np.testing.assert_allclose(scaled.ranges[..., a][heard[..., a]], seq.ranges[..., a][heard[..., a]] * 1.01)
    dropped, report = apply(seq, [Fault("dropout", rate=0.3)], seed=1)
    lost = heard & ~(dropped.ranges > 0)
    assert abs(lost.sum() / heard.sum() - 0.3) < 0.03 and report == [{"kind": "dropout", "ranges": int(lost.sum())}]
    nlos, report = apply(seq, [Fault("nlos", rate=6.0, burst=2.0, meters=10.0)], seed=2)
    longer = nlos.ranges - seq.ranges
    assert report[0]["ranges"] > 0 and ((longer == 0) | ((longer >= 5.0) & (longer <= 10.0))).all()
    other = (a + 1) % seq.ranges.shape[2]
    swapped, _ = apply(seq, [Fault("swap", anchors=(a, other))])
    np.testing.assert_array_equal(swapped.ranges[..., a], seq.ranges[..., other])
    np.testing.assert_array_equal(swapped.power[..., other, :], seq.power[..., a, :])
    again, _ = apply(seq, [Fault("dropout", rate=0.3)], seed=1)
    np.testing.assert_array_equal(again.ranges, dropped.ranges)  # deterministic given the seed
    np.testing.assert_array_equal(dropped.pos, seq.pos)  # labels untouched


def test_perturb_writes_a_file_the_readers_take_and_refuses_bad_faults(tmp_path, seq):
    src = seq.path
    res = run_cli_here(["perturb", f"input={src}", "out=out/p.csv", "faults=[{kind: dead, anchor: 0}]", "seed=3"],
                       tmp_path)
    assert res.returncode == 0, res.stderr[-2000:]
    back = read_mcd_csv(tmp_path / "out" / "p.csv")
    assert not (back.ranges[..., 0] > 0).any()
    np.testing.assert_allclose(back.ranges[..., 1:], seq.ranges[..., 1:], atol=1e-6)
    meta = json.loads((tmp_path / "out" / "p.csv.faults.json").read_text())
    assert meta["seed"] == 3 and meta["faults"] == [{"kind": "dead", "anchor": 0}]
    for faults, message in (("[{kind: melt}]", "faults[0]: kind=melt: choose from"),
                            ("[{kind: dead}]", "faults[0]: kind=dead needs anchor"),
                            ("[{kind: dead, anchor: 12}]", "anchor 12 is not an anchor index 0..9"),
                            ("[{kind: bias, anchor: 1, meter: 1}]", "kind=bias has no option meter"),
                            ("[{kind: dropout, rate: 2}]", "rate=2 is not a probability"),
                            ("[]", "faults: give a list of faults")):
        res = run_cli_here(["perturb", f"input={src}", "out=bad.csv", f"faults={faults}"], tmp_path)
        assert res.returncode == 1 and message in res.stderr.strip().splitlines()[-1], (faults, res.stderr[-500:])
    with pytest.raises(ULocError, match="kind=swap: anchors must be two different"):
        Fault.parse({"kind": "swap", "anchors": [2, 2]}, 10)


@pytest.mark.slow
def test_robustness_scores_a_recipe_under_each_fault(tmp_path):
    """robustness of demo_sim (shrunk) under a dead anchor, a 1 m bias and 30 % dropout: the
    learner trained once (in the clean scenario) and tested on the faulty copies, every score
    finite, the table and plot written, the faulty test files differing from the clean ones
    exactly where the fault says, the training files shared."""
    from conftest import compose_cfg

    from test_run import TINY
    from uloc.tasks.robustness import robustness

    out = tmp_path / "rob"
    cfg = compose_cfg(tmp_path, ["recipe=demo_sim", *TINY, "grid.dead=[0]", "grid.bias=[1.0]", "grid.bias_anchors=[1]",
                                 "grid.dropout=[0.3]", "grid.nlos=[]"], "robustness")
    cfg.paths.output_dir = str(out)
    _, objects = robustness(cfg)
    table = objects["table"]
    assert set(table.scenario) == {"clean", "dead_a0", "bias_a1_1m", "dropout_0.3"}
    assert set(table.estimator) == {"demo_sim", "learner alone"}
    assert np.isfinite(table.rmse).all() and (table[table.scenario == "clean"].ratio == 1).all()
    assert (out / "robustness.png").is_file() and "| dead_a0 |" in (out / "robustness.md").read_text()
    assert not (out / "runs" / "dead_a0" / "learner" / "checkpoints").exists()  # tested, not trained again
    clean = read_mcd_csv(next((out / "data" / "clean").rglob("slamprior/sim_test_0_packed.csv")))
    dead = read_mcd_csv(next((out / "data" / "dead_a0").rglob("slamprior/sim_test_0_packed.csv")))
    biased = read_mcd_csv(next((out / "data" / "bias_a1_1m").rglob("slamprior/sim_test_0_packed.csv")))
    assert (clean.ranges[..., 0] > 0).any() and not (dead.ranges[..., 0] > 0).any()
    heard = clean.ranges[..., 1] > 0
    np.testing.assert_allclose(biased.ranges[..., 1][heard], clean.ranges[..., 1][heard] + 1.0, atol=1e-5)
    np.testing.assert_array_equal(biased.ranges[..., 2:], clean.ranges[..., 2:])
    assert next((out / "data" / "dead_a0").rglob("slamprior/sim_train_0_packed.csv")).is_symlink()
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["robustness/failed"] == 0 and metrics["robustness/nonfinite"] == 0


def test_robustness_on_a_cv_fold_faults_only_its_held_out_sequence(tmp_path):
    """robustness with fold.*: every stage trains on the fold's training sequences (sim_test_1
    among them) and is scored on its held-out one, which alone carries the fault."""
    from conftest import compose_cfg

    from test_run import TINY
    from uloc.tasks.robustness import robustness

    out = tmp_path / "rob"
    names = ["sim_train_0", "sim_train_1", "sim_test_0", "sim_test_1"]
    cfg = compose_cfg(tmp_path, ["recipe=demo_sim", *TINY, "grid.dead=[0]", "grid.bias=[]", "grid.dropout=[]",
                                 "grid.nlos=[]", "fold.scheme=loso", f"fold.sequences=[{','.join(names)}]",
                                 "fold.index=2"], "robustness")
    cfg.paths.output_dir = str(out)
    _, objects = robustness(cfg)
    table = objects["table"]
    assert set(table.sequence) == {"sim_test_0"} and set(table.scenario) == {"clean", "dead_a0"}
    assert np.isfinite(table.rmse).all()
    assert next((out / "data" / "dead_a0").rglob("slamprior/sim_test_1_packed.csv")).is_symlink()
    dead = read_mcd_csv(next((out / "data" / "dead_a0").rglob("slamprior/sim_test_0_packed.csv")))
    assert not (dead.ranges[..., 0] > 0).any()
    for scenario, stage in (("clean", "learner"), ("dead_a0", "geometry")):  # the learner trained in the fold
        command = json.loads((out / "runs" / scenario / stage / "run.json").read_text())["command"]
        assert "data.test=[sim_test_0]" in command and "sim_test_1" in command, command
    # the faulty scenario tests that checkpoint on the split stored with it, the fold's
    scored = json.loads((out / "runs" / "dead_a0" / "learner" / "metrics.json").read_text())
    assert "test/rmse/sim_test_0" in scored and not any("sim_test_1" in k for k in scored), sorted(scored)

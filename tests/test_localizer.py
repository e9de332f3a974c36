"""The online localizer (uloc.tasks.localizer): a recipe's learner and GO online, row by row, in
process and from an exported bundle that runs without the training data."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pandas as pd
import pytest
import yaml
from conftest import TINY_SIM, run_cli, run_cli_here

from uloc.baselines import gtsam_backend

pytestmark = [pytest.mark.slow, pytest.mark.skipif(not gtsam_backend.available(), reason="gtsam not installed")]
# the demo recipe's geometric stage on the same tiny simulated data as its learner
GEOMETRY = "recipe.stages.geometry.extra=" + json.dumps([o for o in TINY_SIM if o.startswith("data.")])


def _fit(tmp_path):
    res = run_cli_here(["fit", "experiment=demo_sim", *TINY_SIM, "logger=none", "hydra.run.dir=run"], tmp_path)
    assert res.returncode == 0, res.stderr[-3000:]
    return next((tmp_path / "run" / "checkpoints").glob("best-*.ckpt")), tmp_path / "run" / "sim_data" / "sim"


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """One demo learner and its recipe's bundle for this module's tests (fitting and
    torch.export take most of their time): (folder, the simulated data, the recipe's options);
    the bundle is ``folder / "bundle"``, for reading only (a test that breaks it copies it)."""
    where = tmp_path_factory.mktemp("localizer")
    ckpt, data = _fit(where)
    recipe = ["recipe=demo_sim", f"recipe_dir={where / 'run'}", GEOMETRY, f"ckpt_path={ckpt}"]
    res = run_cli_here(["export", *recipe, "out=bundle"], where)
    assert res.returncode == 0, res.stderr[-3000:]
    return where, data, recipe


@pytest.mark.xdist_group("localizer")
def test_bundle_round_trip_without_the_training_data(exported, tmp_path):
    """export recipe=demo_sim writes a folder that predict runs on a copied CSV in another folder
    with no data root: the same estimates, row by row, as the localizer built in process."""
    where, data, recipe = exported
    csv = data / "slamprior" / "sim_test_1_packed.csv"
    here = run_cli_here(["predict", *recipe, f"input={csv}", "out=inproc.csv", "--stream"], tmp_path)
    assert here.returncode == 0, here.stderr[-3000:]
    assert "per-row latency (learner + GO online)" in here.stdout
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (elsewhere / "mine.csv").write_text(csv.read_text())
    res = run_cli(["predict", f"bundle={where / 'bundle'}", "input=mine.csv", "out=bundle.csv", "--stream"],
                  elsewhere, env_extra={"ULOC_DATA_DIR": str(tmp_path / "absent")})
    assert res.returncode == 0, res.stderr[-3000:]
    a, b = pd.read_csv(tmp_path / "inproc.csv"), pd.read_csv(elsewhere / "bundle.csv")
    assert len(a) == len(pd.read_csv(csv)) and list(a.columns) == list(b.columns)
    assert {"pred_pt0x", "pred_midz", "anchors_heard", "source", "restarted"} <= set(a.columns)
    pred = [c for c in a.columns if c.startswith("pred_")]
    np.testing.assert_allclose(a[pred].to_numpy(), b[pred].to_numpy(), atol=1e-6)
    assert (a.source == b.source).all() and set(a.source) <= {"ranges", "learner", "motion"}
    rmse = float(next(ln for ln in res.stdout.splitlines() if "RMSE against" in ln).split(":")[-1].split()[0])
    assert rmse < 2.0  # the simulator's test drive, within its 0.1 m range noise's reach


@pytest.mark.xdist_group("localizer")
def test_predict_writes_the_fixed_lag_estimate_beside_the_causal_one(exported, tmp_path):
    """go.online_smooth_lag=10 in the recipe's geometry stage: predict writes smooth_* columns
    (each row's estimate 10 rows later) beside pred_*, which stay the causal estimates of a run
    without the option, and prints the RMSE of both."""
    where, data, recipe = exported
    csv = data / "slamprior" / "sim_test_1_packed.csv"
    lagged = [o for o in recipe if not o.startswith("recipe.stages.geometry.extra=")]
    extra = [o for o in TINY_SIM if o.startswith("data.")] + ["go.online_smooth_lag=10"]
    lagged.append("recipe.stages.geometry.extra=" + json.dumps(extra))
    runs = {}
    for name, options in (("causal", recipe), ("lagged", lagged)):
        res = run_cli_here(["predict", *options, f"input={csv}", f"out={name}.csv"], tmp_path)
        assert res.returncode == 0, res.stderr[-3000:]
        runs[name] = (pd.read_csv(tmp_path / f"{name}.csv"), res.stdout)
    (causal, _), (lag, out) = runs["causal"], runs["lagged"]
    pred = [c for c in causal.columns if c.startswith("pred_")]
    smooth = [c.replace("pred_", "smooth_") for c in pred]
    assert not any(c.startswith("smooth_") for c in causal.columns) and set(smooth) <= set(lag.columns)
    np.testing.assert_array_equal(causal[pred].to_numpy(), lag[pred].to_numpy())
    assert np.isfinite(lag[smooth].to_numpy()).all()
    assert np.abs(lag[smooth].to_numpy() - lag[pred].to_numpy()).max() > 1e-3
    assert "10 rows late (go.online_smooth_lag)" in out


@pytest.mark.xdist_group("localizer")
def test_a_bundle_refuses_another_layout_and_a_broken_folder(exported, tmp_path):
    where, data, _ = exported
    shutil.copytree(where / "bundle", tmp_path / "bundle")  # this test breaks its copy
    csv = data / "slamprior" / "sim_test_1_packed.csv"
    site = yaml.safe_load((data / "site.yaml").read_text())
    site["anchors"]["anchor_3"][0] += 2.0  # another survey
    (tmp_path / "moved.yaml").write_text(yaml.safe_dump(site))
    res = run_cli_here(["predict", "bundle=bundle", f"input={csv}", "site=moved.yaml"], tmp_path)
    assert res.returncode == 1
    assert res.stderr.strip().splitlines()[-1].startswith("uloc: error: site moved.yaml: anchor 3 is 2.00 m from")
    header = csv.read_text().splitlines()[0].split(",")
    keep = [i for i, c in enumerate(header) if not c.endswith("_9")]  # a site with one anchor less
    rows = [",".join(ln.split(",")[i] for i in keep) for ln in csv.read_text().splitlines()]
    (tmp_path / "fewer.csv").write_text("\n".join(rows) + "\n")
    res = run_cli_here(["predict", "bundle=bundle", "input=fewer.csv"], tmp_path)
    assert res.returncode == 1 and res.stderr.strip().splitlines()[-1].startswith("uloc: error: fewer.csv")
    (tmp_path / "bundle" / "ranging.npz").unlink()
    res = run_cli_here(["predict", "bundle=bundle", f"input={csv}"], tmp_path)
    assert res.returncode == 1 and "ranging.npz missing" in res.stderr.strip().splitlines()[-1]
    res = run_cli_here(["predict", "bundle=nowhere", "input=fewer.csv"], tmp_path)
    assert res.stderr.strip().splitlines()[-1] == "uloc: error: bundle nowhere: not a folder"


def _tiny_localizer(learner):
    from uloc.baselines.go import GOConfig
    from uloc.evaluation.site import Site
    from uloc.tasks.localizer import Layout, Localizer

    anchors = np.array([[0.0, 0, 2], [30, 0, 2], [0, 30, 2], [30, 30, 2]])
    layout = Layout([0], 4, "ranges", 5, "gndtruth", {})
    return Localizer(learner, layout, Site(anchors, np.eye(4)), GOConfig.plain(mode="online"), None, None, None, 0.05)


@pytest.mark.parametrize("works", [True, False])
def test_compile_learner_compiles_before_the_first_row_or_stays_eager(monkeypatch, works):
    """compile_learner() wraps the learner with torch.compile and calls it once on a zero
    window of the layout's shape (so no row pays the compile); where compiling fails the eager
    learner stays, with one warning. (The compiled numbers themselves: torch's inductor, run by
    the Mamba tests.)"""
    import torch

    calls = []

    def learner(x):
        calls.append(tuple(x.shape))
        return torch.zeros(x.shape[0], 3)

    def fake_compile(fn, dynamic=None):
        assert dynamic is False
        if not works:
            raise RuntimeError("no C++ compiler")
        return lambda x: fn(x) + 0

    monkeypatch.setattr(torch, "compile", fake_compile)
    loc = _tiny_localizer(learner)
    if works:
        assert loc.compile_learner() and loc.learner is not learner
        assert calls == [(1, 5, 4)]  # the warm-up window: batch 1, seq_len rows, tags x anchors inputs
    else:
        with pytest.warns(RuntimeWarning, match="compiling the learner failed"):
            assert not loc.compile_learner()
        assert loc.learner is learner and calls == []


def test_the_stream_runs_the_learner_only_on_the_windows_the_data_modules_keep():
    """The localizer's learner answers at a row only where the data modules keep the window
    ending there (uloc.data.windows.make_windows: no long gap inside it, some anchor heard):
    the windows the learner was trained on, and those at which a recipe run scores it."""
    import torch

    from uloc.data.windows import anchors_heard, make_windows

    loc = _tiny_localizer(lambda x: torch.ones(x.shape[0], 3))
    t = np.r_[np.arange(12) * 0.05, 3.0 + np.arange(12) * 0.05]  # a 2.45 s gap after row 11
    ranges = np.full((len(t), 1, 4), 20.0)
    ranges[18:23] = 0.0  # five rows with no anchor heard: the window of rows 18-22 hears none
    answered = []
    for i in range(len(t)):
        loc.step(t[i], ranges[i, 0], ranges[i])
        answered.append(loc.learned_now() is not None)
    kept = make_windows(t, anchors_heard(ranges), 5) + 4  # the rows that end a kept window
    assert np.flatnonzero(answered).tolist() == kept.tolist()
    assert not answered[13] and answered[11] and answered[16] and not answered[22] and answered[23]

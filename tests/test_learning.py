"""A learner that learns, in metres: short fits on simulated data (a GRU, and the Mamba on its
compiled path) must beat predicting the training mean by a factor of two, with predictions that
are positions in metres (not the scaled network outputs); RoNet's layout reports centimetres.
Then the verbs that use a fitted model or its files, each through the CLI (a real process):
export, smooth, fuse, breakdown and check-data, each checked on what it writes.

The tests that share the module's fitted GRU (``gru_run``) carry one ``xdist_group``, so that
``nox -s test`` (``--dist loadgroup``) fits it once, in one worker."""

from __future__ import annotations

import json
import os
from pathlib import Path

import mlflow
import numpy as np
import pandas as pd
import pytest
import torch
from conftest import cli_ok, compose_cfg, write_ronet
from scipy.spatial import cKDTree

from uloc.evaluation.estimates import Estimates, Layout
from uloc.evaluation.scoring import rmse, score
from uloc.tasks import fit

#: a 40 m x 30 m site (the default is 120 m x 80 m), so that two training drives of 60 s cover
#: most of it: the test drives then lie mostly where the learner trained
SITE = (40.0, 30.0)
LEARN_DATA = ["data=sim", "data.n_train=2", "data.n_test=2", "data.train_rows=1200", "data.test_rows=200",
              f"++data.sim={{width: {SITE[0]:g}, height: {SITE[1]:g}}}"]
# 8 short epochs at 3x the default learning rate (~1 s each for the GRU on one thread)
SHORT_FIT = ["trainer.enable_progress_bar=false", "trainer.accelerator=cpu", "trainer.max_epochs=8",
             "model.lr=3e-3", "seed=0", "logger=none"]
SMALL_GRU = ["model=gru", "model.net.embed_dim=32", "model.net.hidden=[64,32]"]
SMALL_MAMBA = ["model=mamba", "model.net.d_model=32", "model.net.n_layers=2", "model.net.d_state=8",
               "model.compile=true"]  # compile is mamba's default; said here as what is tested
GROUP = "learning_gru"


def _fit_in(folder: Path, overrides: list[str]) -> tuple[dict, dict, Path]:
    """``fit`` in this process with outputs under ``folder``/out: (metrics, objects, out)."""
    metrics, objects = fit(compose_cfg(folder, overrides))
    return metrics, objects, folder / "out"


def windows_of(dm) -> tuple[np.ndarray, np.ndarray]:
    """The test split's windows (N, seq_len, D), unscaled, and their last rows."""
    split = dm.splits["test"]
    rows = split.starts[:, None] + np.arange(dm.seq_len)
    return split.x[rows].astype(np.float32), rows[:, -1]


def training_mean_rmse(dm) -> float:
    """The test RMSE of predicting the training labels' mean for every window, scored as the
    model is (the tags' midpoint at the windows' last step)."""
    mean = dm.splits["train"].y.mean(axis=0)
    n = len(dm.splits["test"].starts)
    return score(Estimates.of_split("training mean", dm, np.tile(mean, (n, 1))))[f"test/rmse{_unit(dm)}"]


def _unit(dm) -> str:
    return "" if dm.unit == "m" else f"_{dm.unit}"


def check_learned_in_metres(metrics: dict, objects: dict, out: Path) -> None:
    """The fit beats the training mean by 2x, and its predictions (predictions.csv, and the
    model's own ``predict_positions``) are positions in metres, in the site's frame."""
    dm, model = objects["datamodule"], objects["model"]
    baseline = training_mean_rmse(dm)
    assert baseline > 3.0, baseline  # a site of tens of metres: the mean is metres off
    assert metrics["test/rmse"] < 0.5 * baseline, (
        f"test RMSE {metrics['test/rmse']:.2f} m is not below half the training mean's {baseline:.2f} m: "
        "the model did not learn (learning rate, optimizer, loss?) or its positions are not in metres")

    frame = pd.read_csv(out / "predictions.csv")
    layout = Layout.of(dm)
    pred, label = frame[layout.columns("pred")].to_numpy(), frame[layout.columns("label")].to_numpy()
    _, ends = windows_of(dm)
    np.testing.assert_allclose(label, dm.splits["test"].y[ends], atol=2e-6)  # the files' metres
    # the errors are metres: the RMSE of the file's columns is the reported one
    assert rmse(layout.midpoints(pred) - layout.midpoints(label)) == pytest.approx(metrics["test/rmse"], rel=1e-4)
    # positions in the site (x, y in metres), spread over it as the labels are, centred as they are:
    # scaled outputs (0..1) would be a dot at the origin
    xy = pred.reshape(len(pred), layout.num_tags, layout.pos_dim)[..., :2].reshape(-1, 2)
    xy_label = label.reshape(len(label), layout.num_tags, layout.pos_dim)[..., :2].reshape(-1, 2)
    margin = 5.0
    assert (xy > -margin).all() and (xy < np.array(SITE) + margin).all(), (xy.min(0), xy.max(0))
    np.testing.assert_allclose(xy.mean(0), xy_label.mean(0), atol=0.25 * baseline)
    assert (xy.std(0) > 0.5 * xy_label.std(0)).all(), (xy.std(0), xy_label.std(0))

    # the model's own inference path (predict, smooth, export use it) gives the same metres
    windows, _ = windows_of(dm)
    pos, std = model.cpu().eval().predict_positions(torch.from_numpy(windows))
    assert std is None
    np.testing.assert_allclose(pos[:, -1].numpy(), pred, atol=1e-3)


@pytest.fixture(scope="module")
def gru_run(tmp_path_factory):
    """A short GRU fit on LEARN_DATA, in this process: (metrics, objects, output folder with
    predictions.csv, metrics.json, checkpoints/ and sim_data/)."""
    root = tmp_path_factory.mktemp("gru_run")
    with pytest.MonkeyPatch.context() as mp:  # module scope: before the autouse _isolate
        mp.chdir(root)
        mp.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{root / 'mlflow.db'}")
        return _fit_in(root, [*SMALL_GRU, *LEARN_DATA, *SHORT_FIT])


def _data_of(out: Path) -> list[str]:
    """The data overrides that name the fit's simulated data (for the verbs that read it)."""
    return [*LEARN_DATA, f"data.root={out / 'sim_data'}"]


@pytest.mark.xdist_group(GROUP)
def test_gru_learns_to_half_the_training_means_rmse_in_metres(gru_run):
    check_learned_in_metres(*gru_run)


def test_a_learner_that_does_not_learn_fails_the_check(tmp_path):
    """The check is not vacuous: the same GRU fit with a learning rate of 0 fails it."""
    metrics, objects, out = _fit_in(tmp_path, [*SMALL_GRU, *LEARN_DATA, *SHORT_FIT, "model.lr=0",
                                               "trainer.max_epochs=1"])
    with pytest.raises(AssertionError, match="is not below half the training mean's"):
        check_learned_in_metres(metrics, objects, out)


@pytest.mark.slow
def test_compiled_mamba_learns_to_half_the_training_means_rmse_in_metres(tmp_path):
    """The Mamba on its default path: torch.compile'd (the C++ scan kernel inside), and the
    compile really ran (no eager fallback); skipped only without a C++ compiler."""
    from torch._inductor.cpp_builder import get_cpp_compiler
    from torch._inductor.exc import InvalidCxxCompiler

    try:
        get_cpp_compiler()
    except InvalidCxxCompiler as exc:
        pytest.skip(f"no C++ compiler for torch.compile (model.compile=true falls back to eager): {exc}")
    metrics, objects, out = _fit_in(tmp_path, [*SMALL_MAMBA, *LEARN_DATA, *SHORT_FIT])
    model = objects["model"]
    assert model.hparams.compile and "net" in model._compiled and not model._compiled.get("failed"), (
        "model.compile=true fell back to eager (see the RuntimeWarning)")
    check_learned_in_metres(metrics, objects, out)


# -- RoNet's layout: centimetres -----------------------------------------------------------

def test_ronet_layout_reports_centimetres_of_metre_predictions(tmp_path):
    rows = write_ronet(tmp_path / "ronet_root")
    metrics, objects, out = _fit_in(tmp_path, [
        "data=ronet", f"data.root={tmp_path / 'ronet_root'}", *SMALL_GRU, *SHORT_FIT, "trainer.max_epochs=3"])
    saved = json.loads((out / "metrics.json").read_text())
    tests = ["02-38", "fast-02-27"]
    assert {"test/rmse_cm", *(f"test/rmse_cm/{n}" for n in tests)} <= set(saved)
    assert not any(k == "test/rmse" or k.startswith("test/rmse/") for k in saved), sorted(saved)
    assert "val/rmse_cm" in metrics and "val/rmse" not in metrics
    frame = pd.read_csv(out / "predictions.csv")
    assert [c for c in frame.columns if c.startswith(("pred_", "label_"))] == [
        "pred_pt0x", "pred_pt0y", "label_pt0x", "label_pt0y"]  # one tag, 2-D
    seq_len = objects["datamodule"].seq_len
    for name in tests:
        part = frame[frame.sequence == name]
        # every row is heard and 50 ms apart: one window per row from the seq_len-th on; the
        # labels are the file's x, y in metres
        np.testing.assert_allclose(part[["label_pt0x", "label_pt0y"]].to_numpy(),
                                   rows[f"test/{name}"][seq_len - 1:, 8:], atol=2e-6)
        pred = part[["pred_pt0x", "pred_pt0y"]].to_numpy()
        assert (pred > -1.0).all() and (pred < np.array([6.0, 5.0]) + 1.0).all()  # metres in the room
        err = pred - part[["label_pt0x", "label_pt0y"]].to_numpy()
        assert saved[f"test/rmse_cm/{name}"] == pytest.approx(100 * rmse(err), rel=1e-4, abs=1e-3)
    err = frame[["pred_pt0x", "pred_pt0y"]].to_numpy() - frame[["label_pt0x", "label_pt0y"]].to_numpy()
    assert saved["test/rmse_cm"] == pytest.approx(100 * rmse(err), rel=1e-4, abs=1e-3)
    assert metrics["test/rmse_cm"] == pytest.approx(saved["test/rmse_cm"])


# -- the verbs on a fitted model, through the CLI --------------------------------------------

@pytest.mark.slow
@pytest.mark.xdist_group(GROUP)
def test_export_cli_file_reproduces_the_checkpoints_predictions(tmp_path, gru_run):
    from uloc.tasks.export import load_exported
    from uloc.tasks.test import load_module

    _, objects, out = gru_run
    best = objects["best_checkpoint"]
    res = cli_ok(tmp_path, "export", f"ckpt_path={best}", "hydra.run.dir=export")
    path = tmp_path / "export" / "model.pt2"
    assert path.is_file() and str(path) in res.stdout and "max difference to the checkpoint" in res.stdout
    exported = load_exported(path)
    dm = objects["datamodule"]
    windows, _ = windows_of(dm)
    with torch.no_grad():
        got = exported(torch.from_numpy(windows)).numpy()  # unscaled windows in, metres out
    layout = Layout.of(dm)
    assert got.shape == (len(windows), layout.num_tags * layout.pos_dim)
    # the checkpoint's own test predictions (fit tested this best checkpoint) ...
    pred = pd.read_csv(out / "predictions.csv")[layout.columns("pred")].to_numpy()
    np.testing.assert_allclose(got, pred, atol=1e-4)
    # ... and the checkpoint reloaded alone
    _, module = load_module(best)
    np.testing.assert_allclose(got, module.eval().predict_positions(torch.from_numpy(windows))[0][:, -1].numpy(),
                               atol=1e-5)


@pytest.mark.slow
@pytest.mark.xdist_group(GROUP)
def test_smooth_cli_from_the_checkpoint_alone(tmp_path, gru_run):
    """smooth with no data=: the checkpoint's data config (the simulation made again in the
    smooth run's folder); its unfiltered test RMSE is fit's, the ratio is chosen on validation,
    the run is scored from its own predictions.csv and logged as gru+cv."""
    metrics, objects, out = gru_run
    best = objects["best_checkpoint"]
    res = cli_ok(tmp_path, "smooth", f"ckpt_path={best}", "hydra.run.dir=smooth")
    assert "validation RMSE" in res.stdout
    got = json.loads((tmp_path / "smooth" / "metrics.json").read_text())
    assert got["smooth/test_unfiltered"] == pytest.approx(metrics["test/rmse"], rel=1e-5)
    assert got["smooth/val"] <= got["smooth/val_unfiltered"] + 1e-9
    assert got["smooth/applied"] == float("smooth/ratio" in got)
    frame = pd.read_csv(tmp_path / "smooth" / "predictions.csv")
    fitted = pd.read_csv(out / "predictions.csv")
    layout = Layout.of(objects["datamodule"])
    assert (frame.sequence == fitted.sequence).all() and np.allclose(frame.t, fitted.t)
    np.testing.assert_allclose(frame[layout.columns("label")], fitted[layout.columns("label")], atol=2e-6)
    err = layout.midpoints(frame[layout.columns("pred")].to_numpy()) - layout.midpoints(
        frame[layout.columns("label")].to_numpy())
    assert got["test/rmse"] == pytest.approx(rmse(err), rel=1e-4)
    if got["smooth/applied"]:
        assert not np.allclose(frame[layout.columns("pred")], fitted[layout.columns("pred")], atol=1e-4)
    client = mlflow.MlflowClient(os.environ["MLFLOW_TRACKING_URI"])
    runs = client.search_runs([e.experiment_id for e in client.search_experiments()], "tags.task = 'smooth'")
    assert [(r.data.tags["model"], r.info.status) for r in runs] == [("gru+cv", "FINISHED")]


@pytest.mark.slow
@pytest.mark.xdist_group(GROUP)
def test_fuse_cli_takes_the_geometry_exactly_off_the_training_map(tmp_path, gru_run):
    """fuse with a stand-in geometry (the labels 1 m off in x): it takes the geometry exactly
    for the windows whose geometric midpoint lies farther than ``radius`` from every training
    position (computed here independently), and is scored from the fused estimates."""
    metrics, objects, out = gru_run
    dm = objects["datamodule"]
    layout = Layout.of(dm)
    learned = pd.read_csv(out / "predictions.csv")
    geometry = learned.copy()
    geometry[layout.columns("pred")] = learned[layout.columns("label")].to_numpy()
    geometry[[f"pred_pt{k}x" for k in layout.tag_index]] += 1.0
    geometry.to_csv(tmp_path / "geometry.csv", index=False, float_format="%.6f")
    geometry = pd.read_csv(tmp_path / "geometry.csv")  # as fuse reads it
    train_mid = layout.midpoints(dm.splits["train"].y)
    dist = cKDTree(train_mid).query(layout.midpoints(geometry[layout.columns("pred")].to_numpy()))[0]
    # a radius about half the windows beyond, in a gap between their distances (no window on it)
    d = np.sort(dist)
    i = len(d) // 2 + int(np.argmax(np.diff(d[len(d) // 2 : len(d) // 2 + 20])))
    radius = float((d[i] + d[i + 1]) / 2)
    off_map = dist > radius
    assert np.abs(dist - radius).min() > 1e-5
    assert 0.2 < off_map.mean() < 0.8
    cli_ok(tmp_path, "fuse", f"learned={out / 'predictions.csv'}", f"geometry={tmp_path / 'geometry.csv'}",
             *_data_of(out), f"radius={radius!r}", "heard_anchors=0", "learned_name=gru", "geometry_name=offset",
             "hydra.run.dir=fuse")
    got = json.loads((tmp_path / "fuse" / "metrics.json").read_text())
    assert got["fuse/frac_geometry"] == pytest.approx(off_map.mean())
    for i, name in enumerate(dm.splits["test"].names):
        assert got[f"fuse/frac_geometry/{name}"] == pytest.approx(off_map[learned.sequence == name].mean()), i
    fused = pd.read_csv(tmp_path / "fuse" / "predictions.csv")
    want = np.where(off_map[:, None], geometry[layout.columns("pred")], learned[layout.columns("pred")])
    np.testing.assert_allclose(fused[layout.columns("pred")], want, atol=2e-6)
    err = layout.midpoints(want) - layout.midpoints(learned[layout.columns("label")].to_numpy())
    assert got["test/rmse"] == pytest.approx(rmse(err), rel=1e-4)
    # where it took the geometry, the error is the offset: 1 m
    assert rmse(err[off_map]) == pytest.approx(1.0, abs=1e-4)
    client = mlflow.MlflowClient(os.environ["MLFLOW_TRACKING_URI"])
    runs = client.search_runs([e.experiment_id for e in client.search_experiments()], "tags.task = 'fuse'")
    assert [r.data.tags["model"] for r in runs] == ["gru+offset"]


@pytest.mark.slow
@pytest.mark.xdist_group(GROUP)
def test_breakdown_cli_splits_the_fits_error_by_segment(tmp_path, gru_run):
    metrics, _, out = gru_run
    res = cli_ok(tmp_path, "breakdown", f"predictions={out / 'predictions.csv'}", "seconds=2",
                   "hydra.run.dir=breakdown")
    table = pd.read_csv(tmp_path / "breakdown" / "breakdown.csv")
    frame = pd.read_csv(out / "predictions.csv")
    assert list(table.sequence.unique()) == ["sim_test_0", "sim_test_1"]
    for name, part in table.groupby("sequence"):
        whole = part[part.segment == "all"].iloc[0]
        segments = part[part.segment != "all"]
        assert whole.rmse == pytest.approx(metrics[f"test/rmse/{name}"], rel=1e-5)  # the sequence's RMSE
        assert whole.rows == segments.rows.sum() == (frame.sequence == name).sum()
        assert segments.share.sum() == pytest.approx(1.0)
        assert len(segments) >= 4  # 9 s of windows in 2 s segments
        # the segments' squared errors add up to the sequence's
        assert (segments.rmse**2 * segments.rows).sum() == pytest.approx(whole.rmse**2 * whole.rows, rel=1e-6)
        assert f"{whole.rmse:.2f}" in res.stdout
    assert str(tmp_path / "breakdown" / "breakdown.csv") in res.stdout


@pytest.mark.slow
@pytest.mark.xdist_group(GROUP)
def test_check_data_cli_reports_the_simulations_quality(tmp_path, gru_run):
    """check-data on the simulated data: against its surveyed anchors and truth the ranges
    agree to the noise (median |residual| ~ 0.1 m), no anchor ID swap, every section written."""
    _, _, out = gru_run
    res = cli_ok(tmp_path, "check-data", *_data_of(out), "hydra.run.dir=check")
    report = (tmp_path / "check" / "report.md").read_text()
    for section in ("# Data quality report: sim", "## 1. Range consistency", "## 2. Label frames",
                    "## 3. Coverage", "## 4. Visibility", "## Figures"):
        assert section in report, section
    assert "Anchors: surveyed" in report and "Anchor IDs: the listed assignment explains the ranges best" in report
    for name in ("sim_train_0", "sim_train_1", "sim_test_0", "sim_test_1"):
        assert name in report
    figures = [line.split("(")[-1].rstrip(")") for line in report.splitlines() if line.startswith("![")]
    assert figures and all((tmp_path / "check" / f).is_file() for f in figures)
    line = next(ln for ln in res.stdout.splitlines() if "range residual against the surveyed anchors" in ln)
    assert 0.0 < float(line.split("median |r|")[1].split()[0]) < 0.3, line
    assert "proposed anchor ID permutation: none" in res.stdout
    assert "check-data sim: 4 sequences" in res.stdout

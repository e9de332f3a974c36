"""End-to-end: fit/test on simulated data, metrics.json, MLflow contents, CLI errors."""

from __future__ import annotations

import json
import os
from pathlib import Path

import mlflow
import pytest
import torch
from conftest import TINY_SIM, compose_cfg, run_cli, run_cli_here

from uloc.cli import group_options
from uloc.tasks import fit
from uloc.tasks import test as run_test

MODELS = group_options("model")


@pytest.mark.parametrize("model", MODELS)
def test_fit_each_model_writes_metrics(tmp_path, model):
    cfg = compose_cfg(tmp_path, [f"model={model}", *TINY_SIM, "logger=none"])
    metrics, objects = fit(cfg)
    out = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert {"test/rmse", "test/rmse/sim_test_0", "test/rmse/sim_test_1", "test/rmse_G", "test/rmse_G_xy/sim_test_1",
            "test/frac_uncovered", "test/rmse_covered"} <= set(out)
    assert all(v >= 0 and v == v for v in out.values())
    assert metrics["test/rmse"] == pytest.approx(out["test/rmse"])
    assert (tmp_path / "out" / "predictions.csv").is_file()
    assert objects["best_checkpoint"].endswith(".ckpt")


def test_fit_logs_to_mlflow_and_test_reloads(tmp_path):
    cfg = compose_cfg(tmp_path, ["model=gru", *TINY_SIM, "trainer.max_epochs=2", "seed=7"])
    metrics, objects = fit(cfg)
    uri = os.environ["MLFLOW_TRACKING_URI"]
    assert uri.startswith("sqlite:///") and str(tmp_path) in uri
    mlflow.set_tracking_uri(uri)
    runs = mlflow.search_runs(experiment_names=["uloc"], output_format="list")
    assert len(runs) == 1
    run = runs[0]
    assert run.info.status == "FINISHED"
    tags = run.data.tags
    assert (tags["model"], tags["data"], tags["label_source"], tags["tags"], tags["seed"]) == (
        "gru", "sim", "slamprior", "both", "7")
    m = run.data.metrics
    for key in ("test/rmse", "test/rmse/sim_test_0", "test/rmse/sim_test_1", "val/rmse", "train/loss",
                "train/windows_per_s"):
        assert key in m, key
    assert m["test/rmse"] == pytest.approx(metrics["test/rmse"], rel=1e-5)
    assert run.data.params["model/net/cell"] == "gru" and run.data.params["seed"] == "7"
    client = mlflow.MlflowClient()
    names = {a.path for a in client.list_artifacts(run.info.run_id)}
    assert {"metrics.json", "predictions.csv", "checkpoints"} <= names
    history = client.get_metric_history(run.info.run_id, "val/rmse")
    assert len(history) == 2  # per epoch

    # `test` rebuilds model, scaler and data from the checkpoint alone and gets the same numbers
    ckpt = objects["best_checkpoint"]
    tcfg = compose_cfg(tmp_path / "t", [f"ckpt_path={ckpt}", "logger=none", "trainer.enable_progress_bar=false",
                                        "trainer.accelerator=cpu"], config_name="test")
    tmetrics, _ = run_test(tcfg)
    assert tmetrics["test/rmse"] == pytest.approx(metrics["test/rmse"], rel=1e-5)


def test_checkpoint_is_plain_data(tmp_path):
    cfg = compose_cfg(tmp_path, ["model=rnn", *TINY_SIM, "logger=none"])
    _, objects = fit(cfg)
    ckpt = torch.load(objects["best_checkpoint"], weights_only=True)  # no pickled objects
    assert ckpt["hyper_parameters"]["net"]["_target_"] == "uloc.models.rnn.RNNLocalizer"
    assert "y_span" in "".join(ckpt["state_dict"])


def test_cli_fit_sim(tmp_path):
    res = run_cli(["fit", "model=gru", *TINY_SIM, f"hydra.run.dir={tmp_path / 'run'}"], tmp_path)
    assert res.returncode == 0, res.stderr[-2000:]
    assert "sim_test_0" in res.stdout and "overall" in res.stdout
    assert json.loads((tmp_path / "run" / "metrics.json").read_text())["test/rmse"] > 0


def _error_line(res) -> str:
    lines = [ln for ln in res.stderr.strip().splitlines() if ln.startswith("uloc: error:")]
    assert res.returncode != 0
    assert len(lines) == 1, res.stderr[-3000:]
    assert "Traceback" not in res.stderr
    return lines[0]


def test_cli_malformed_csv_one_line(tmp_path, sim_root):
    bad = sim_root / "sim" / "slamprior" / "a_packed.csv"
    lines = bad.read_text().splitlines()
    lines[4] = lines[4].replace(",", ",oops,", 1)
    bad.write_text("\n".join(lines) + "\n")
    res = run_cli(["fit", "data=mcd", "+data.subdir=sim", "data.train=[a]", "data.test=[b]", "logger=none",
                   f"hydra.run.dir={tmp_path / 'run'}"], tmp_path, {"ULOC_DATA_DIR": str(sim_root)})
    line = _error_line(res)
    assert str(bad) in line and "line 5" in line and "expected 67 columns, found 68" in line


def test_cli_missing_data_root(tmp_path):
    res = run_cli(["fit", "data=mcd", "logger=none", f"hydra.run.dir={tmp_path / 'run'}"], tmp_path,
                  {"ULOC_DATA_DIR": str(tmp_path / "nowhere")})
    line = _error_line(res)
    assert "nowhere" in line and "ULOC_DATA_DIR" in line


def test_cli_unknown_model(tmp_path):
    res = run_cli_here(["fit", "model=transformerx"], tmp_path)
    line = _error_line(res)
    assert "model=transformerx" in line and "bilstm" in line


def test_cli_bad_override_one_line(tmp_path):
    res = run_cli_here(["fit", "data=sim", "trainer.max_epochs=lots"], tmp_path)
    line = _error_line(res)
    assert "max_epochs" in line or "lots" in line
    assert not (tmp_path / "mlflow.db").exists()  # refused before the (default) store is created
    res = run_cli_here(["fit", "data.nonsense=1"], tmp_path)
    assert "nonsense" in _error_line(res)


def test_cli_help_lists_verbs_and_groups(tmp_path):
    res = run_cli_here(["--help"], tmp_path)
    assert res.returncode == 0
    for word in ("fit", "test", "bilstm", "mcd", "ronet", "sim", "experiment"):
        assert word in res.stdout


def test_configs_work_from_any_directory(tmp_path):
    # packaged configs: the CLI runs where no config files are
    res = run_cli_here(["fit", "--cfg", "job"], tmp_path)
    assert res.returncode == 0 and "_target_: uloc.data.mcd.MCDDataModule" in res.stdout
    assert not Path(tmp_path, "configs").exists()


def test_score_with_one_test_sequence():
    """One test sequence of one window: the overall and per-sequence keys both appear."""
    import numpy as np

    from uloc.evaluation.estimates import Estimates, Layout
    from uloc.evaluation.scoring import score

    est = Estimates(name="x", layout=Layout((0,), 3, "m"), names=("only",), seq=np.zeros(1, int), end=np.zeros(1, int),
                    t=np.zeros(1), pred=np.array([[3.0, 4.0, 0.0]]), target=np.zeros((1, 3)))
    assert score(est) == {"test/rmse": 5.0, "test/rmse/only": 5.0} and est.counts == {"only": 1}


def test_scoring_rmse_matches_grouped_rmse():
    """The numpy RMSE that predict, smooth and the seed ensemble score with equals GroupedRMSE's."""
    import numpy as np
    import torch

    from uloc.evaluation.scoring import rmse
    from uloc.metrics import GroupedRMSE

    rng = np.random.default_rng(0)
    pred, target = rng.normal(size=(50, 2)), rng.normal(size=(50, 2))
    metric = GroupedRMSE(1)
    metric.update(torch.from_numpy(pred), torch.from_numpy(target))
    assert rmse(pred - target) == pytest.approx(float(metric.compute()["overall"]))
    assert rmse(np.array([[3.0, 4.0], [0.0, 0.0]])) == pytest.approx(np.sqrt(12.5))

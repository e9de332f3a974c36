"""The paper's protocol: step LR, seed aggregation, frame-G and coverage scoring, report."""

from __future__ import annotations

import os
import types
from pathlib import Path

import pytest
import torch

from uloc.callbacks import StepLR


def test_step_lr_schedule():
    cb = StepLR(step_size=20, gamma=0.5)
    param = torch.nn.Parameter(torch.zeros(1))
    opt = torch.optim.Adam([param], lr=1e-3)
    logged = {}
    module = types.SimpleNamespace(log=lambda k, v, **kw: logged.__setitem__(k, v))
    lrs = {}
    for epoch in (0, 19, 20, 39, 40, 0):
        trainer = types.SimpleNamespace(optimizers=[opt], current_epoch=epoch)
        cb.on_train_epoch_start(trainer, module)
        lrs[epoch] = opt.param_groups[0]["lr"]
    assert lrs[0] == pytest.approx(1e-3) and lrs[19] == pytest.approx(1e-3)
    assert lrs[20] == pytest.approx(5e-4) and lrs[39] == pytest.approx(5e-4)
    assert lrs[40] == pytest.approx(2.5e-4)
    assert logged["train/lr"] == pytest.approx(1e-3)  # back at epoch 0: stateless
    with pytest.raises(ValueError):
        StepLR(step_size=0)


def _sweep(tmp_path, seeds="0,1"):
    from conftest import TINY_SIM, run_cli_here

    res = run_cli_here(["fit", "-m", "model=gru", *TINY_SIM, f"seed={seeds}", f"hydra.sweep.dir={tmp_path / 'sweep'}"],
                       tmp_path)
    assert res.returncode == 0, res.stderr[-3000:]
    return res


@pytest.mark.slow
def test_seed_sweep_aggregates_into_parent_run(tmp_path):
    import mlflow
    import pandas as pd

    res = _sweep(tmp_path)
    assert "seeds found 0,1" in res.stdout
    csv = pd.read_csv(tmp_path / "sweep" / "aggregate.csv")
    row = csv[csv.metric == "test/rmse/sim_test_0"].iloc[0]
    assert row["n"] == 2 and row["std"] >= 0 and row["seeds"] == "0,1"
    md = (tmp_path / "sweep" / "aggregate.md").read_text()
    assert "sim_test_0" in md and "±" in md and "frame G" in md and "Covered test positions" in md
    client = mlflow.MlflowClient(os.environ["MLFLOW_TRACKING_URI"])
    exp = client.get_experiment_by_name("uloc")
    runs = client.search_runs([exp.experiment_id])
    parents = [r for r in runs if r.data.tags.get("task") == "aggregate"]
    children = [r for r in runs if r.data.tags.get("task") == "fit"]
    assert len(parents) == 1 and len(children) == 2
    assert all(c.data.tags["mlflow.parentRunId"] == parents[0].info.run_id for c in children)
    assert {c.data.tags["ablation"] for c in children} == {"none"}
    means = [c.data.metrics["test/rmse/sim_test_0"] for c in children]
    assert parents[0].data.metrics["test/rmse/sim_test_0/mean"] == pytest.approx(sum(means) / 2)
    plots = {a.path for a in client.list_artifacts(children[0].info.run_id, "plots")}
    assert {"plots/error_cdf.png", "plots/curves.png", "plots/trajectory_sim_test_0.png"} <= plots

    # report and aggregate read the same store; a missing seed is named
    from conftest import run_cli_here

    rep = run_cli_here(["report", "data_name=sim", f"hydra.run.dir={tmp_path / 'rep'}"], tmp_path)
    assert rep.returncode == 0, rep.stderr[-2000:]
    assert "gru (slamprior, both) [seeds 0,1]" in (tmp_path / "rep" / "report.md").read_text()
    agg = run_cli_here(["aggregate", "data_name=sim", "seeds=[0,1,2]", f"hydra.run.dir={tmp_path / 'agg'}"], tmp_path)
    assert agg.returncode == 0 and "MISSING seeds 2" in agg.stdout

    # the notebook runs headless on this store
    import nbformat
    from nbclient import NotebookClient

    nb = nbformat.read(Path(__file__).resolve().parents[1] / "notebooks" / "compare.ipynb", as_version=4)
    os.environ["ULOC_REPORT_DATA"] = "sim"
    try:
        NotebookClient(nb, timeout=300, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}}).execute()
    finally:
        os.environ.pop("ULOC_REPORT_DATA", None)
    text = "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []))
    assert "2 finished fit runs" in text and "sim_test_0" in text


def test_frame_g_scores_use_the_transform():
    import numpy as np

    from uloc.evaluation.scoring import coverage_scores, frame_g_scores, match_times

    t_ref = np.array([0.0, 0.05, 0.1, 0.15])
    assert match_times(np.array([0.0501, 0.2, 0.1]), t_ref).tolist() == [1, -1, 2]
    # predictions in L equal to the truth mapped back from G by a known transform: zero error in G
    T = np.eye(4)
    T[:3, 3] = [10.0, -5.0, 1.0]
    truth = np.random.default_rng(0).normal(size=(4, 2, 3))
    pred_l = truth - T[:3, 3]
    out = frame_g_scores(["s"], np.zeros(4, int), t_ref, pred_l, {"s": (t_ref, truth)}, lambda p: p + T[:3, 3])
    assert out["test/rmse_G"] == pytest.approx(0.0, abs=1e-12) and out["test/frac_matched_G"] == 1.0
    out = frame_g_scores(["s"], np.zeros(4, int), t_ref, pred_l, {"s": (t_ref, truth)}, lambda p: p)
    assert out["test/rmse_G"] == pytest.approx(np.linalg.norm(T[:3, 3]))
    assert out["test/rmse_G_xy"] == pytest.approx(np.linalg.norm(T[:2, 3]))
    cov = coverage_scores(["s"], np.zeros(3, int), np.array([[0.0, 1], [0, 0], [50, 0]]),
                          np.array([[0.0, 0], [0, 0], [50, 2]]), np.array([[0.0, 0]]), radius=10)
    assert cov["test/frac_uncovered"] == pytest.approx(1 / 3)
    assert cov["test/rmse_covered"] == pytest.approx(np.sqrt(0.5))
    assert cov["test/rmse_uncovered"] == pytest.approx(2.0)


def _result_file(path: Path, metrics: dict, command: str = "", **extra) -> Path:
    import json

    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"command": command, "metrics": metrics, **extra}))
    return path


def test_aggregate_reads_committed_result_files(tmp_path):
    """``aggregate files=`` gives the store's table from result files: one column per file name less
    its seed, mean ± std over the seeds, the seeds read from the command or a ``seed`` field."""
    import pandas as pd
    from conftest import run_cli_here

    res = tmp_path / "results"
    _result_file(res / "d1" / "mcd_a_seed0.json", {"test/rmse": 1.0, "test/rmse/s1": 2.0, "epoch": 3},
                 "python -m uloc fit model=gru data.seed=9 seed=0")
    _result_file(res / "d2" / "mcd_a_seed1.json", {"test/rmse": 3.0, "test/rmse/s1": 4.0}, "fit seed=1 x=2")
    _result_file(res / "d2" / "go_b.json", {"test/rmse": 7.5, "test/rmse_G": 8.0}, "baseline method=go")
    _result_file(res / "d2" / "mcd_c_seed4.json", {"test/rmse_cm": 3.25}, "fit", seed=4)
    out = run_cli_here(["aggregate", f"files=[{res}/d*/mcd_a_seed*.json,{res}/d2/go_b.json,{res}/d2/mcd_c_seed4.json]",
                        "seeds=[0,1,2]", f"hydra.run.dir={tmp_path / 'agg'}"], tmp_path)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "mcd_a: 2 result file(s), seeds 0,1; MISSING seeds 2" in out.stdout
    assert "go_b" in out.stdout and "mcd_c" not in out.stdout  # seed 4 is not in seeds=[0,1,2]
    md = (tmp_path / "agg" / "aggregate.md").read_text()
    assert "| sequence | go_b [seeds -] | mcd_a [seeds 0,1] |" in md and "| s1 |  | 3.00 ± 1.41 |" in md
    assert "| overall | 7.50 | 2.00 ± 1.41 |" in md
    csv = pd.read_csv(tmp_path / "agg" / "aggregate.csv")
    row = csv[(csv.model == "mcd_a") & (csv.metric == "test/rmse")].iloc[0]
    assert row["mean"] == pytest.approx(2.0) and row["n"] == 2 and "epoch" not in set(csv.metric)
    out = run_cli_here(["aggregate", f"files={res}/d2/mcd_c_seed4.json", f"hydra.run.dir={tmp_path / 'agg2'}"],
                       tmp_path)
    assert out.returncode == 0 and "| overall | 3.25 |" in (tmp_path / "agg2" / "aggregate.md").read_text()
    # merge=: two names of one configuration's seeds in one column, mean ± std over all of them
    _result_file(res / "d3" / "mcd_a_long_seed2.json", {"test/rmse": 5.0, "test/rmse/s1": 6.0}, "fit seed=2")
    out = run_cli_here(["aggregate", f"files=[{res}/d*/mcd_a*_seed*.json,{res}/d2/go_b.json]",
                        "merge={mcd_all: [mcd_a, mcd_a_long]}", f"hydra.run.dir={tmp_path / 'agg3'}"], tmp_path)
    assert out.returncode == 0, out.stderr[-2000:]
    md = (tmp_path / "agg3" / "aggregate.md").read_text()
    assert "mcd_all: 3 result file(s), seeds 0,1,2" in out.stdout
    assert "| sequence | go_b [seeds -] | mcd_all [seeds 0,1,2] |" in md and "| overall | 7.50 | 3.00 ± 2.00 |" in md


def test_committed_result_files_are_readable():
    """Every committed result file (results/<date>/*.json, which back the README's numbers) reads
    as one: test metrics as numbers, at most one file per seed and group."""
    from uloc.evaluation.aggregate import read_result_files

    root = Path(__file__).resolve().parents[1] / "results"
    files = sorted(root.glob("*/*.json"))
    assert files, root
    results = read_result_files([str(f) for f in files])
    assert len(results) == len(files) and all(r["metrics"] for r in results)

"""``run recipe=...``: a recipe's stages as one estimator, one MLflow parent run, resumable."""

from __future__ import annotations

import json
import os
from pathlib import Path

import mlflow
import pandas as pd
import pytest
from conftest import compose_cfg, run_cli_here
from hydra import compose, initialize_config_module

from uloc.errors import ULocError
from uloc.tasks.run import STAGE_TASKS, check_recipe, run

RECIPES = sorted(p.stem for p in (Path(__file__).resolve().parents[1] / "src/uloc/configs/recipe").glob("*.yaml"))
SIM = ["data.n_train=2", "data.n_test=2", "data.train_rows=300", "data.test_rows=160"]
TINY = [f"recipe.stages.learner.extra={json.dumps([*SIM, 'trainer.max_epochs=1', 'model.compile=false', 'trainer.enable_progress_bar=false'])}",
        f"recipe.stages.geometry.extra={json.dumps([*SIM, 'go.map_start=null', 'n_jobs=1'])}"]


@pytest.mark.parametrize("name", RECIPES)
def test_every_recipe_and_stage_composes(name):
    """Each packaged recipe passes the shape checks and each stage's overrides compose with its
    task's config (a typo in an option fails here, not hours into a run)."""
    with initialize_config_module(config_module="uloc.configs", version_base="1.3"):
        cfg = compose("run", overrides=[f"recipe={name}", "paths.output_dir=/tmp/x"])
        stages = check_recipe(cfg.recipe)
        for stage, spec in stages.items():
            inputs = [f"{k}=/tmp/{v}/predictions.csv" for k, v in spec["inputs"].items()]
            own = [o.replace("{run_dir}", "/tmp/x") for o in spec["overrides"]]
            stage_cfg = compose(spec["task"], overrides=[*own, *inputs, "paths.output_dir=/tmp/x"])
            assert stage_cfg.task_name == spec["task"], stage
    assert set(STAGE_TASKS) >= {s["task"] for s in stages.values()}


@pytest.mark.slow
def test_a_recipe_runs_as_one_parent_run_and_resumes(tmp_path, capsys):
    """demo_sim (a GRU, then GO with it as its prior), shrunk: one metrics.json and
    predictions.csv (the final stage's), an MLflow parent run with one child per stage that
    report lists under the recipe's name alone; run again in the same folder it reuses both
    stages; reuse= takes a finished stage from another folder."""
    out = tmp_path / "r"
    cfg = compose_cfg(tmp_path, ["recipe=demo_sim", *TINY], "run")
    cfg.paths.output_dir = str(out)
    metrics, objects = run(cfg)
    final = json.loads((out / "geometry" / "metrics.json").read_text())
    assert metrics == final == json.loads((out / "metrics.json").read_text())
    assert {"test/rmse", "test/rmse/sim_test_0", "test/rmse_G"} <= set(metrics)
    pd.testing.assert_frame_equal(pd.read_csv(out / "predictions.csv"), pd.read_csv(out / "geometry" / "predictions.csv"))
    info = json.loads((out / "run.json").read_text())
    assert info["recipe"]["name"] == "demo_sim" and set(info["recipe"]["stages"]) == {"learner", "geometry"}
    client = mlflow.MlflowClient(os.environ["MLFLOW_TRACKING_URI"])
    exp = client.get_experiment_by_name("uloc-demo")
    runs = client.search_runs([exp.experiment_id])
    parent = [r for r in runs if r.data.tags.get("task") == "run"]
    assert len(parent) == 1 and parent[0].info.run_id == objects["parent_run_id"]
    children = {r.data.tags["uloc.stage"]: r for r in runs if r.data.tags.get("mlflow.parentRunId") == parent[0].info.run_id}
    assert set(children) == {"learner", "geometry"}
    assert children["geometry"].data.tags["model"] == "go+gru"  # the prior named after the learner
    assert parent[0].data.metrics["test/rmse"] == pytest.approx(metrics["test/rmse"])
    assert parent[0].data.tags["data"] == "sim" and parent[0].data.tags["model"] == "demo_sim"
    # the learner's stage command runs on its own
    assert json.loads((out / "learner" / "run.json").read_text())["command"].startswith("python -m uloc fit experiment=demo_sim")
    from uloc.evaluation.aggregate import find_runs

    found = find_runs(client, "uloc-demo", {"data": "sim"})
    assert [r.data.tags["model"] for r in found] == ["demo_sim"]  # the stages stay out of the tables
    from uloc.tasks.aggregate import report_task

    _, report = report_task(compose_cfg(tmp_path / "rep", ["experiment_name=[uloc-demo,uloc-none]", "data_name=sim"],
                                        "report"))
    assert set(report["summary"].model) == {"demo_sim"}  # recipes of several experiments in one table
    capsys.readouterr()
    again, _ = run(cfg)
    printed = capsys.readouterr().out
    assert "stage learner: reusing" in printed and "stage geometry: reusing" in printed and again == metrics
    # reuse= another run's finished learner: only the geometry runs
    cfg2 = compose_cfg(tmp_path, ["recipe=demo_sim", *TINY, f"+reuse.learner={out / 'learner'}"], "run")
    cfg2.paths.output_dir = str(tmp_path / "r2")
    again2, _ = run(cfg2)
    assert again2["test/rmse"] == pytest.approx(metrics["test/rmse"]) and not (tmp_path / "r2" / "learner").exists()


def test_bad_recipes_fail_in_one_line(tmp_path):
    def bad(overrides, message):
        with pytest.raises(ULocError, match=message):
            run(compose_cfg(tmp_path, ["recipe=demo_sim", *overrides], "run"))

    bad(["recipe.stages.geometry.inputs.learned=nope"], r"inputs.learned=nope: not an earlier stage")
    bad(["recipe.stages.learner.task=train"], r"recipe.stages.learner.task=train: choose from fit, test")
    bad(["recipe.final=smoother"], r"recipe.final=smoother: not a stage")
    bad(["+recipe.stages.learner.epochs=3"], r"recipe.stages.learner.epochs: unknown stage key")
    bad(["+reuse.geometry=/nowhere"], r"reuse.geometry=/nowhere: not a finished run folder")
    bad(["+reuse.smoother=/nowhere"], r"reuse.smoother: not a stage of this recipe")
    bad(['recipe.stages.learner.extra=["model.nope=1"]'], r"bad stage override for fit")


def test_run_cli_names_an_unknown_recipe(tmp_path):
    res = run_cli_here(["run", "recipe=nope"], tmp_path)
    assert res.returncode == 2 and "recipe=nope: unknown recipe option (choose from:" in res.stderr

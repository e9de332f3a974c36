"""The protocol's guarantees: estimates never read the test labels; cv folds and frozen recipes."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from conftest import compose_cfg, require_real_root

from test_run import SIM, TINY
from uloc.data.readers import MCD_COLUMNS
from uloc.errors import ULocError
from uloc.evaluation.aggregate import aggregate_files
from uloc.evaluation.cv import make_folds, recipe_hash
from uloc.tasks.run import run

#: the packed CSV's label columns: both tags' positions (t is column 0)
POSITION_COLUMNS = slice(1, 7)
PRED = [f"pred_pt{k}{a}" for k in (0, 1) for a in "xyz"]


def scramble_labels(src: Path, dst: Path, names: list[str], seed: int = 0) -> None:
    """Copy the data folder ``src`` to ``dst`` with every position of the named sequences'
    CSVs (``<name>_packed.csv`` in every label folder below) replaced by random numbers."""
    shutil.copytree(src, dst, symlinks=True)
    rng = np.random.default_rng(seed)
    paths = [p for name in names for p in dst.rglob(f"{name}_packed.csv")]  # every label folder's copy
    assert len(paths) >= len(names)
    for path in paths:
        lines = path.read_text().splitlines()
        out = [lines[0]]
        for line in lines[1:]:
            cells = line.split(",")
            cells[POSITION_COLUMNS] = [f"{v:.4f}" for v in rng.uniform(-500, 500, 6)]
            out.append(",".join(cells))
        path.unlink()  # a copy, not the symlinked original
        path.write_text("\n".join(out) + "\n")
    assert len(MCD_COLUMNS) == len(lines[0].removeprefix("# ").split(","))


def _preds(path: Path) -> pd.DataFrame:
    return pd.read_csv(path)[["sequence", "t", *PRED]]


@pytest.mark.slow
def test_no_estimate_reads_a_test_label(tmp_path):
    """The recipe demo_sim (a learner trained on the training sequences, then GO with it as its
    prior) run on the simulated data and on a copy whose test sequences' positions are random
    numbers: the learner's and GO's predictions are bit-identical; only the scores change."""
    first = tmp_path / "a"
    cfg = compose_cfg(tmp_path, ["recipe=demo_sim", *TINY], "run")
    cfg.paths.output_dir = str(first)
    metrics_a, _ = run(cfg)
    scrambled = tmp_path / "scrambled"
    scramble_labels(first / "sim_data", scrambled, ["sim_test_0", "sim_test_1"])
    root = [f"data.root={scrambled}"]
    second = tmp_path / "b"
    cfg = compose_cfg(tmp_path, ["recipe=demo_sim",
                                 f"recipe.stages.learner.extra={json.dumps([*SIM, 'trainer.max_epochs=1', 'model.compile=false', 'trainer.enable_progress_bar=false', *root])}",
                                 f"recipe.stages.geometry.extra={json.dumps([*SIM, 'go.map_start=null', 'n_jobs=1', *root])}"],
                      "run")
    cfg.paths.output_dir = str(second)
    metrics_b, _ = run(cfg)
    assert not (second / "sim_data").exists()  # the scrambled copy was read, not a new simulation
    for stage in ("learner", "geometry"):
        pd.testing.assert_frame_equal(_preds(first / stage / "predictions.csv"), _preds(second / stage / "predictions.csv"),
                                      check_exact=True)
        labels_a = pd.read_csv(first / stage / "predictions.csv").filter(like="label_")
        labels_b = pd.read_csv(second / stage / "predictions.csv").filter(like="label_")
        assert not np.allclose(labels_a.to_numpy(), labels_b.to_numpy())  # the labels did change
    assert metrics_b["test/rmse"] > 10 * metrics_a["test/rmse"]  # and so did the score


@pytest.mark.realdata
@pytest.mark.slow
def test_go_on_real_data_reads_no_test_label(tmp_path):
    """The best recipe's geometric stage (power and place range models, map start, height and
    speed priors from the training drives) on the start of a real test drive, and on the same
    rows with random positions: the same estimates."""
    real = require_real_root()
    site = real / "mcd" / "slamprior"
    roots = {}
    for which in ("plain", "scrambled"):
        root = tmp_path / which / "mcd" / "slamprior"
        root.mkdir(parents=True)
        for f in site.iterdir():
            if f.name != "ntu_day_02_packed.csv":
                (root / f.name).symlink_to(f)
        lines = (site / "ntu_day_02_packed.csv").read_text().splitlines()[:1201]  # the first minute
        (root / "ntu_day_02_packed.csv").write_text("\n".join(lines) + "\n")
        for extra in (real / "mcd").iterdir():  # the site file and the other label folders
            if extra.name != "slamprior":
                (tmp_path / which / "mcd" / extra.name).symlink_to(extra)
        roots[which] = tmp_path / which
    shutil.rmtree(roots["scrambled"])
    scramble_labels(roots["plain"], roots["scrambled"], ["ntu_day_02"])
    from uloc.tasks.baseline import baseline

    preds = {}
    for which, root in roots.items():
        cfg = compose_cfg(tmp_path / which, ["data=mcd", f"data.root={root}", "data.train=[ntu_day_05]",
                                            "data.test=[ntu_day_02]", "method=go", "anchors=surveyed",
                                            "ranging.model=power", "ranging.place_cell=10", "go.motion_dt=time",
                                            "go.backend=gtsam", "n_jobs=1", "logger=none"], "baseline")
        _, objects = baseline(cfg)
        preds[which] = objects["estimates"].pred
    assert np.array_equal(preds["plain"], preds["scrambled"])


def test_folds_hold_every_sequence_out_once():
    names = ["a", "b", "c", "d", "e"]
    for scheme, sizes in (("loso", [1] * 5), (2, [3, 2]), (5, [1] * 5)):
        folds = make_folds(scheme, names)
        assert [len(f["test"]) for f in folds] == sizes
        assert sorted(n for f in folds for n in f["test"]) == names
        assert all(not set(f["test"]) & set(f["train"]) and set(f["test"]) | set(f["train"]) == set(names) for f in folds)
    for bad, message in ((1, "folds=1"), (6, "folds=6"), ("k3", "folds=k3")):
        with pytest.raises(ULocError, match=message):
            make_folds(bad, names)
    with pytest.raises(ULocError, match="listed twice"):
        make_folds("loso", ["a", "a", "b"])


def test_the_recipe_hash_sees_what_is_computed_only():
    base = {"name": "r", "experiment_name": "x", "stages": {"s": {"task": "baseline", "overrides": ["method=go"],
                                                                    "extra": []}}, "final": "s",
            "reference": {"paper": {"a": 1.0}}}
    same = json.loads(json.dumps(base))
    same["stages"]["s"]["extra"] = ["n_jobs=2"]  # how many processes: the same numbers
    same["reference"] = {}
    same["experiment_name"] = "y"
    other = json.loads(json.dumps(base))
    other["stages"]["s"]["extra"] = ["go.sigma_range=2"]
    assert recipe_hash(base) == recipe_hash(same) != recipe_hash(other)


def _fold_file(path: Path, index: int, held: str, rmse: float, seed: int = 0, digest: str = "a" * 16,
               names=("a", "b", "c")) -> Path:
    """A single cv fold's result file as ``record`` writes it for a fold run."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fold = {"index": index, "scheme": "loso", "test": [held], "train": [n for n in names if n != held]}
    path.write_text(json.dumps({"command": f"python -m uloc run recipe=frozen seed={seed} fold.index={index}",
                                "recipe": {"name": "r", "hash": digest}, "fold": fold,
                                "metrics": {"test/rmse": rmse, f"test/rmse/{held}": rmse,
                                            f"test/rmse_G/{held}": rmse + 1, "test/rmse_G": rmse + 1}}))
    return path


def test_aggregate_joins_single_fold_files_into_their_cv(tmp_path, capsys):
    """Folds recorded one file each (run apart, their cv folder gone) join per seed into the cv's
    figures: each held-out sequence from its fold, the mean over them; a missing fold is named in
    the column, and folds of another recipe or a fold twice are refused."""
    res = tmp_path / "res"
    for seed, values in ((0, (1.0, 2.0, 6.0)), (1, (3.0, 2.0, 4.0))):
        for i, (held, v) in enumerate(zip("abc", values, strict=True)):
            _fold_file(res / f"cv_r_fold{i}_seed{seed}.json", i, held, v, seed)
    summary = aggregate_files([str(res / "cv_r_fold*_seed*.json")], tmp_path / "agg")
    row = summary[(summary.model == "cv_r") & (summary.metric == "test/rmse")].iloc[0]
    assert row["mean"] == pytest.approx(3.0) and row["std"] == pytest.approx(0.0) and row["n"] == 2  # 3 and 3
    worst = summary[(summary.model == "cv_r") & (summary.metric == "test/rmse_max")].iloc[0]
    assert worst["mean"] == pytest.approx(5.0)  # 6 and 4
    g = summary[(summary.model == "cv_r") & (summary.metric == "test/rmse_G/c")].iloc[0]
    assert g["mean"] == pytest.approx(6.0)
    assert "cv_r: seed 0 joins folds 0,1,2 of 3" in capsys.readouterr().out
    (res / "cv_r_fold2_seed1.json").unlink()
    summary = aggregate_files([str(res / "cv_r_fold*_seed1.json")], tmp_path / "agg2")
    assert set(summary.model) == {"cv_r (2 of 3 folds)"}
    assert "MISSING folds 2" in capsys.readouterr().out
    _fold_file(res / "cv_r_fold2_seed1.json", 2, "c", 4.0, 1, digest="b" * 16)
    with pytest.raises(ULocError, match=r"cv_r_fold2_seed1.json: recipe hash b+, but .* folds of different recipes"):
        aggregate_files([str(res / "cv_r_fold*_seed1.json")], tmp_path / "agg3")
    _fold_file(res / "cv_r_fold2_seed1.json", 1, "b", 2.5, 1)  # named fold 2, but its run was fold 1
    with pytest.raises(ULocError, match=r"fold 1 of cv_r, seed 1, is also .*one file per fold and seed"):
        aggregate_files([str(res / "cv_r_fold*_seed1.json")], tmp_path / "agg4")


def test_a_run_folder_refuses_another_recipe(tmp_path):
    out = tmp_path / "r"
    out.mkdir()
    (out / "recipe.json").write_text(json.dumps({"name": "demo_sim", "hash": "0" * 16}))
    cfg = compose_cfg(tmp_path, ["recipe=demo_sim", *TINY], "run")
    cfg.paths.output_dir = str(out)
    with pytest.raises(ULocError, match=r"recipe.json: this run folder holds stages of recipe demo_sim"):
        run(cfg)


@pytest.mark.slow
def test_cv_runs_every_fold_of_a_frozen_recipe(tmp_path):
    """cv of demo_sim (shrunk) over the four simulated sequences in two folds, through the CLI
    and the basic launcher: a table row per held-out sequence from the fold that held it out,
    a result folder per seed that record accepts, one MLflow parent with the folds' runs as
    children; a fold run of another recipe in the folder stops the cv."""
    import mlflow
    from conftest import run_cli_here

    out = tmp_path / "cv"
    args = ["cv", "recipe=demo_sim", "folds=2", "seeds=[0]", "launcher=basic", f"hydra.run.dir={out}", *TINY]
    done = run_cli_here(args, tmp_path)
    assert done.returncode == 0, done.stderr[-3000:]
    table = pd.read_csv(out / "cv.csv")
    assert sorted(table.sequence) == ["sim_test_0", "sim_test_1", "sim_train_0", "sim_train_1"]
    assert list(table.fold) == [0, 0, 1, 1]
    fold0 = json.loads((out / "folds" / "fold0_s0" / "run.json").read_text())
    assert fold0["fold"]["test"] == ["sim_train_0", "sim_train_1"]
    for seq, fold in zip(table.sequence, table.fold, strict=True):
        held = json.loads((out / "folds" / f"fold{fold}_s0" / "metrics.json").read_text())
        assert table.loc[table.sequence == seq, "rmse"].item() == pytest.approx(held[f"test/rmse/{seq}"])
    seed = json.loads((out / "seed0" / "metrics.json").read_text())
    assert seed["test/rmse"] == pytest.approx(table.rmse.mean())
    assert json.loads((out / "seed0" / "run.json").read_text())["command"].endswith("'seeds=[0]'")
    done = run_cli_here(["record", f"run={out / 'seed0'}", f"out={tmp_path / 'res' / 'cv_demo_seed0.json'}"], tmp_path)
    assert done.returncode == 0, done.stderr[-2000:]
    client = mlflow.MlflowClient(f"sqlite:///{tmp_path / 'mlflow.db'}")
    runs = client.search_runs([client.get_experiment_by_name("uloc-demo").experiment_id])
    (parent,) = [r for r in runs if r.data.tags.get("task") == "cv"]
    folds = [r for r in runs if r.data.tags.get("mlflow.parentRunId") == parent.info.run_id]
    assert sorted(r.data.tags["uloc.part"] for r in folds) == ["fold0", "fold1"]
    # a fold run recorded with another recipe's hash: the cv refuses to mix them
    from uloc.tasks.cv import _gather

    digest = json.loads((out / "seed0" / "run.json").read_text())["recipe"]["hash"]
    folds = make_folds(2, ["sim_train_0", "sim_train_1", "sim_test_0", "sim_test_1"])
    assert len(_gather(out, digest, folds, [0])) == 4
    path = out / "folds" / "fold1_s0" / "run.json"
    info = json.loads(path.read_text())
    info["recipe"]["hash"] = "f" * 16
    path.write_text(json.dumps(info))
    with pytest.raises(ULocError, match="folds of different recipes are not mixed"):
        _gather(out, digest, folds, [0])

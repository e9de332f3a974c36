"""``record``: a run folder's metrics and provenance as a result file that ``aggregate`` reads."""

from __future__ import annotations

import json

from conftest import TINY_SIM, compose_cfg, run_cli_here

from uloc.evaluation.aggregate import read_result_files


def test_fit_writes_run_json_and_record_makes_a_result_file(tmp_path):
    run = tmp_path / "run"
    fit = run_cli_here(["fit", "model=gru", *TINY_SIM, "trainer.max_epochs=2", "seed=2", f"hydra.run.dir={run}"],
                       tmp_path)
    assert fit.returncode == 0, fit.stderr[-2000:]
    info = json.loads((run / "run.json").read_text())
    # the command a reader can paste: the verb and the overrides, not where the outputs went
    assert info["command"] == " ".join(["python -m uloc fit model=gru", *TINY_SIM, "trainer.max_epochs=2", "seed=2"])
    assert info["resumed"] is False and info["threads"] >= 1 and "cores" in info["machine"]
    assert info["code"]  # a commit in a checkout, else the package version
    assert len(info["history"]["val/rmse"]) == 2 and len(info["history"]["train/epoch_time_s"]) == 2
    assert info["mlflow"]["run_id"] and info["mlflow"]["experiment"] == "uloc"

    out = tmp_path / "results" / "sim_gru_seed2.json"
    rec = run_cli_here(["record", f"run={run}", f"out={out}", "note=why", f"hydra.run.dir={tmp_path / 'r'}"], tmp_path)
    assert rec.returncode == 0, rec.stderr[-2000:]
    data = json.loads(out.read_text())
    assert data["metrics"] == json.loads((run / "metrics.json").read_text())
    assert data["command"] == info["command"] and data["note"] == "why" and "history" not in data
    assert data["val_rmse_per_epoch"] == [round(v, 4) for v in info["history"]["val/rmse"]]
    assert data["best_checkpoint"] == f"best-{data['best_epoch']:03d}.ckpt"
    (result,) = read_result_files([str(out)])
    assert result["seed"] == 2 and result["group"] == "sim_gru"

    # an existing result file is not replaced unless asked
    again = run_cli_here(["record", f"run={run}", f"out={out}", f"hydra.run.dir={tmp_path / 'r2'}"], tmp_path)
    assert again.returncode == 1 and "exists (overwrite=true to replace it)" in again.stderr
    assert json.loads(out.read_text())["note"] == "why"
    # a name whose seed contradicts the command's is refused, naming the file, and nothing is written
    wrong = tmp_path / "results" / "sim_gru_seed5.json"
    bad = run_cli_here(["record", f"run={run}", f"out={wrong}", f"hydra.run.dir={tmp_path / 'r3'}"], tmp_path)
    assert bad.returncode == 1 and f"out={wrong}: the seed differs" in bad.stderr and not wrong.exists()
    assert sorted(p.name for p in out.parent.iterdir()) == ["sim_gru_seed2.json"]


def test_record_bad_run_folders_one_line(tmp_path):
    run = tmp_path / "run"

    def record(arg, out="x.json"):
        done = run_cli_here(["record", arg, f"out={tmp_path / out}", f"hydra.run.dir={tmp_path / 'r'}"], tmp_path)
        assert done.returncode == 1 and len(done.stderr.strip().splitlines()) == 1, done.stderr
        return done.stderr

    assert "no such run folder" in record(f"run={tmp_path / 'nope'}")
    run.mkdir()
    assert "metrics.json: no metrics.json (not a finished run folder: run did not reach its test)" in record(f"run={run}")
    (run / "metrics.json").write_text(json.dumps({"test/rmse": 1.0}))
    assert "run.json: no run.json" in record(f"run={run}")
    (run / "run.json").write_text('{"command": "python -m uloc fit", ')
    assert "run.json: not a run.json (JSONDecodeError" in record(f"run={run}")
    (run / "run.json").write_text(json.dumps({"command": "python -m uloc fit"}))
    assert "a result file is a .json file" in record(f"run={run}", "x.txt")
    assert "run.json: lacks code, machine" in record(f"run={run}")
    (run / "run.json").write_text(json.dumps({"command": None, "code": "abc", "machine": "m"}))
    assert "run.json: no command (the run was started from Python" in record(f"run={run}")
    assert not (tmp_path / "x.json").exists()


def test_run_started_from_python_has_no_command(tmp_path):
    """A task called with a composed config has no command line: run.json says so (None), and
    without a logger it has no MLflow run or learning curve."""
    from uloc.tasks import fit

    fit(compose_cfg(tmp_path, ["model=rnn", *TINY_SIM, "logger=none"]))
    info = json.loads((tmp_path / "out" / "run.json").read_text())
    assert info["command"] is None and "mlflow" not in info and "history" not in info and info["machine"]


def test_code_version_outside_a_checkout(tmp_path, monkeypatch):
    """A copy of the package that git does not track (an install, even inside a checkout) gives
    the package version, never the commit of whatever repository encloses it."""
    import subprocess

    import uloc
    from uloc.tasks.record import code_version

    subprocess.run(["git", "init", "-q", str(tmp_path)], check=True)
    subprocess.run(["git", "-C", str(tmp_path), "-c", "user.name=t", "-c", "user.email=t@t", "commit", "-q",
                    "--allow-empty", "-m", "other project"], check=True)  # HEAD exists: rev-parse would succeed
    copy = tmp_path / "venv" / "uloc"
    copy.mkdir(parents=True)
    (copy / "__init__.py").write_text("")
    monkeypatch.setattr(uloc, "__file__", str(copy / "__init__.py"))
    assert code_version() == f"uloc {uloc.__version__}"


def test_metric_history_one_value_per_step():
    """A resumed run that logged an epoch twice (killed between logging and saving it) keeps the
    later value, so the per-epoch lists that run.json and the result file hold stay one per epoch."""
    from types import SimpleNamespace

    from uloc.tasks.tracking import metric_history

    def metric(step, value, timestamp):
        return SimpleNamespace(step=step, value=value, timestamp=timestamp)

    logged = {"val/rmse": [metric(20, 3.0, 5), metric(10, 4.0, 1), metric(20, 2.5, 9), metric(30, 2.0, 12)]}
    experiment = SimpleNamespace(get_metric_history=lambda run_id, key: logged.get(key, []))
    history = metric_history(SimpleNamespace(experiment=experiment, run_id="r"))
    assert history == {"val/rmse": [(10, 4.0), (20, 2.5), (30, 2.0)]}


def test_run_json_names_the_code_the_process_started_on(tmp_path, monkeypatch):
    """A run of hours outlives commits: run.json names the commit its process started on (the CLI
    notes it before the task), not the one the checkout is at when the run finishes."""
    from uloc.tasks import fit, record

    monkeypatch.setattr(record, "_CODE_AT_START", None)
    monkeypatch.setattr(record, "code_version", lambda: "aaaa")
    record.note_code_version()
    monkeypatch.setattr(record, "code_version", lambda: "bbbb")  # the checkout moved on meanwhile
    fit(compose_cfg(tmp_path, ["model=rnn", *TINY_SIM, "logger=none"]))
    assert json.loads((tmp_path / "out" / "run.json").read_text())["code"] == "aaaa"

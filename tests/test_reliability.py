"""Reliability: safe checkpoints, resume after SIGKILL, determinism, MLflow run states."""

from __future__ import annotations

import json
import os
import pickle

import mlflow
import pytest
import torch
from conftest import TINY_SIM, compose_cfg, run_cli, run_cli_here

from uloc.checkpoint import load_checkpoint
from uloc.errors import ULocError
from uloc.tasks import fit


class _Payload:
    """Unpickling this runs code: it would create the marker file."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_malicious_checkpoint_is_refused_without_running(tmp_path):
    marker = tmp_path / "pwned"
    path = tmp_path / "evil.ckpt"
    torch.save({"state_dict": {}, "hyper_parameters": {}, "x": _Payload(marker)}, path)
    with pytest.raises(ULocError, match="refused"):
        load_checkpoint(path)
    assert not marker.exists()
    # and a plain pickle file, not a torch zip
    path.write_bytes(pickle.dumps(_Payload(marker)))
    with pytest.raises(ULocError):
        load_checkpoint(path)
    assert not marker.exists()


def test_truncated_and_missing_checkpoint(tmp_path):
    path = tmp_path / "ok.ckpt"
    torch.save({"state_dict": {"w": torch.ones(1000)}, "hyper_parameters": {}}, path)
    data = path.read_bytes()
    (tmp_path / "cut.ckpt").write_bytes(data[: len(data) // 2])
    with pytest.raises(ULocError, match=r"cut\.ckpt: corrupt or truncated"):
        load_checkpoint(tmp_path / "cut.ckpt")
    with pytest.raises(ULocError, match="file not found"):
        load_checkpoint(tmp_path / "nope.ckpt")
    torch.save({"weights": torch.ones(2)}, tmp_path / "other.ckpt")
    with pytest.raises(ULocError, match="not a uloc checkpoint"):
        load_checkpoint(tmp_path / "other.ckpt")


def test_checkpoint_with_untrusted_target_is_refused(tmp_path):
    from uloc.tasks.test import test as run_test

    cfg = compose_cfg(tmp_path, ["model=rnn", *TINY_SIM, "logger=none"])
    _, objects = fit(cfg)
    ckpt = torch.load(objects["best_checkpoint"], weights_only=True)
    ckpt["hyper_parameters"]["net"]["_target_"] = "os.system"
    bad = tmp_path / "bad.ckpt"
    torch.save(ckpt, bad)
    tcfg = compose_cfg(tmp_path / "t", [f"ckpt_path={bad}", "logger=none", "trainer.enable_progress_bar=false"],
                       config_name="test")
    with pytest.raises(ULocError, match="not a trusted network class"):
        run_test(tcfg)


def _cli(args, cwd):
    return run_cli(["fit", *args], cwd, timeout=600)


def _cli_here(args, cwd):
    """``fit`` through the CLI in this process (one torch thread, as the processes ``_cli``
    starts have): the interpreter's start-up saved where no process needs killing."""
    return run_cli_here(["fit", *args], cwd)


RESUME = ["model=gru", *[o for o in TINY_SIM if not o.startswith("trainer.max_epochs")],
          "trainer.max_epochs=4", "trainer.deterministic=true", "seed=3"]


@pytest.mark.slow
def test_resume_after_sigkill_gives_the_same_metrics(tmp_path):
    ref = _cli_here([*RESUME, f"hydra.run.dir={tmp_path / 'ref'}"], tmp_path)
    assert ref.returncode == 0, ref.stderr[-2000:]
    run = tmp_path / "run"
    killed = _cli([*RESUME, f"hydra.run.dir={run}", "+callbacks.fault._target_=uloc.callbacks.FaultInjection",
                   "+callbacks.fault.epoch=2", "+callbacks.fault.batch=1"], tmp_path)
    assert killed.returncode == -9  # SIGKILL, in the middle of epoch 2
    assert (run / "checkpoints" / "last.ckpt").is_file() and not (run / "metrics.json").exists()
    resumed = _cli_here([*RESUME, f"hydra.run.dir={run}", f"ckpt_path={run / 'checkpoints' / 'last.ckpt'}"], tmp_path)
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert "resuming from" in resumed.stdout
    a = json.loads((tmp_path / "ref" / "metrics.json").read_text())
    b = json.loads((run / "metrics.json").read_text())
    assert a == b
    # its record names the command that computes the same run, without the resume, and says it resumed
    ref_info, info = (json.loads((d / "run.json").read_text()) for d in (tmp_path / "ref", run))
    assert info["command"] == ref_info["command"] and "ckpt_path" not in info["command"]
    assert info["resumed"] is True and ref_info["resumed"] is False
    # the resumed fit continued the killed run in MLflow: one run for it, finished
    mlflow.set_tracking_uri(os.environ["MLFLOW_TRACKING_URI"])
    runs = mlflow.search_runs(experiment_names=["uloc"], output_format="list")
    assert len(runs) == 2 and {r.info.status for r in runs} == {"FINISHED"}


def test_same_seed_same_metrics(tmp_path):
    first, _ = fit(compose_cfg(tmp_path / "a", ["model=lstm", *TINY_SIM, "logger=none", "trainer.max_epochs=2"]))
    second, _ = fit(compose_cfg(tmp_path / "b", ["model=lstm", *TINY_SIM, "logger=none", "trainer.max_epochs=2"]))
    keys = [k for k in first if k.startswith("test/")]
    assert keys and all(first[k] == second[k] for k in keys)
    other, _ = fit(compose_cfg(tmp_path / "c", ["model=lstm", *TINY_SIM, "logger=none", "trainer.max_epochs=2", "seed=1"]))
    assert other["test/rmse"] != first["test/rmse"]


def test_failed_run_is_marked_failed_with_log(tmp_path):
    cfg = compose_cfg(tmp_path, ["model=gru", *TINY_SIM, "+callbacks.boom._target_=uloc.callbacks.FaultInjection",
                                 "+callbacks.boom.epoch=0", "+callbacks.boom.signal_name=SIGUSR1"])
    # SIGUSR1 has no handler here: make it raise inside training like a crash would
    import signal

    def boom(signum, frame):
        raise RuntimeError("injected crash")

    old = signal.signal(signal.SIGUSR1, boom)
    try:
        with pytest.raises(RuntimeError, match="injected crash"):
            fit(cfg)
    finally:
        signal.signal(signal.SIGUSR1, old)
    mlflow.set_tracking_uri(os.environ["MLFLOW_TRACKING_URI"])
    run = mlflow.search_runs(experiment_names=["uloc"], output_format="list")[0]
    assert run.info.status == "FAILED"
    assert "injected crash" in run.data.tags["error"]


def test_ctrl_c_marks_run_killed(tmp_path):
    cfg = compose_cfg(tmp_path, ["model=gru", *TINY_SIM, "+callbacks.stop._target_=uloc.callbacks.FaultInjection",
                                 "+callbacks.stop.epoch=0", "+callbacks.stop.batch=2", "+callbacks.stop.signal_name=SIGINT"])
    import signal

    old = signal.getsignal(signal.SIGINT)
    # Python's own Ctrl-C handler, whatever the test runner's worker inherited (a worker that
    # ignores SIGINT would let the signal pass and the fit finish)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with pytest.raises((KeyboardInterrupt, SystemExit)):
            fit(cfg)
    finally:
        signal.signal(signal.SIGINT, old)  # Lightning ignores SIGINT after the first one
    mlflow.set_tracking_uri(os.environ["MLFLOW_TRACKING_URI"])
    run = mlflow.search_runs(experiment_names=["uloc"], output_format="list")[0]
    assert run.info.status == "KILLED"
    assert run.data.params["model/name"] == "gru"  # what was logged before the interrupt is kept


def test_last_checkpoint_is_the_last_epoch_even_when_it_is_not_the_best(tmp_path):
    # lr 0: every epoch validates the same, so only epoch 0 is ever the best; last.ckpt must still
    # be the last epoch (a resume from it would otherwise redo every epoch since the best)
    cfg = compose_cfg(tmp_path, ["model=mamba", *TINY_SIM, "logger=none", "trainer.max_epochs=2", "model.lr=0.0"])
    _, objects = fit(cfg)
    checkpoints = tmp_path / "out" / "checkpoints"
    assert torch.load(checkpoints / "last.ckpt", weights_only=True)["epoch"] == 1
    assert objects["best_checkpoint"] == str(checkpoints / "best-000.ckpt")

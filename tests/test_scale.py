"""Scale-out: DDP across processes (gloo on CPU), parallel sweeps with the joblib launcher, the
SLURM launcher config, the thread budget."""

from __future__ import annotations

import os

import mlflow
import pandas as pd
import pytest
from conftest import TINY_SIM, compose_cfg, run_cli, run_cli_here

from uloc.data.base import EpochShuffleSampler, ShardSampler
from uloc.errors import ULocError
from uloc.tasks import builders, resources


def _uloc(tmp_path, *args, timeout=600):
    return run_cli(list(args), tmp_path, timeout=timeout, unset=("ULOC_DEBUG", "ULOC_NUM_THREADS"))


@pytest.mark.parametrize("n,world", [(10, 2), (11, 2), (7, 3), (1, 2)])
def test_train_sampler_shards_cover_every_window_with_equal_steps(n, world):
    shards = []
    for rank in range(world):
        s = EpochShuffleSampler(n, seed=4, rank=rank, world_size=world)
        s.set_epoch(3)
        shards.append(list(s))
    assert len({len(x) for x in shards}) == 1  # equal steps: no rank waits in the all-reduce
    assert sorted(set(i for x in shards for i in x)) == list(range(n))
    assert sum(map(len, shards)) - n < world  # padding only to even out the ranks
    single = EpochShuffleSampler(n, seed=4)
    single.set_epoch(3)
    assert sorted(list(single)) == list(range(n))
    with pytest.raises(ValueError):
        EpochShuffleSampler(n, rank=world, world_size=world)


@pytest.mark.parametrize("n,world", [(10, 2), (11, 2), (7, 3), (1, 2)])
def test_eval_shards_score_each_window_exactly_once(n, world):
    shards = [list(ShardSampler(n, rank, world)) for rank in range(world)]
    assert sorted(i for x in shards for i in x) == list(range(n))
    assert [len(ShardSampler(n, r, world)) for r in range(world)] == list(map(len, shards))


def test_thread_budget(monkeypatch):
    monkeypatch.setenv("ULOC_NUM_THREADS", "3")
    assert resources.thread_budget() == (3, "ULOC_NUM_THREADS")
    monkeypatch.setenv("ULOC_NUM_THREADS", "many")
    with pytest.raises(ULocError, match="ULOC_NUM_THREADS"):
        resources.thread_budget()
    monkeypatch.delenv("ULOC_NUM_THREADS")
    monkeypatch.setenv("SLURM_CPUS_PER_TASK", "6")
    assert resources.thread_budget() == (6, "SLURM_CPUS_PER_TASK")


def _blas_threads() -> set[int]:
    import threadpoolctl

    return {p["num_threads"] for p in threadpoolctl.threadpool_info() if p["user_api"] == "blas"}


def test_thread_budget_caps_blas_as_well_as_torch(monkeypatch):
    """set_threads: numpy/scipy's BLAS (GO's solver runs there) gets the budget too, and GO's
    spawned workers run one BLAS thread each."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    import threadpoolctl
    import torch

    from uloc.baselines.estimate import _worker_init

    monkeypatch.setenv("ULOC_NUM_THREADS", "1")
    before = torch.get_num_threads()
    try:
        with threadpoolctl.threadpool_limits(2):  # restored on exit
            assert _blas_threads() == {2}
            resources.set_threads()
            assert _blas_threads() == {1} and torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)
    with threadpoolctl.threadpool_limits(2), ProcessPoolExecutor(
            1, mp_context=multiprocessing.get_context("spawn"), initializer=_worker_init) as pool:
        assert pool.submit(_blas_threads).result(timeout=120) == {1}


def test_a_worker_orphaned_while_starting_exits():
    """A GO worker whose parent died before it set its death signal (its getppid is no longer the
    parent it was started by) exits in its initializer instead of waiting for work forever."""
    import subprocess
    import sys

    code = "import os; from uloc.baselines.estimate import _worker_init; _worker_init({}); print('alive')"
    orphan = subprocess.run([sys.executable, "-c", code.format("-1")], capture_output=True, text=True, timeout=120)
    assert orphan.returncode == 1 and "alive" not in orphan.stdout, orphan.stderr
    child = subprocess.run([sys.executable, "-c", code.format("os.getppid()")], capture_output=True, text=True,
                           timeout=120)
    assert child.returncode == 0 and "alive" in child.stdout, child.stderr


def test_slurm_launcher_config_composes(tmp_path):
    from hydra import compose, initialize_config_module

    with initialize_config_module(config_module="uloc.configs", version_base="1.3"):
        cfg = compose(config_name="fit", overrides=["hydra/launcher=slurm", "hydra.launcher.partition=gpu",
                                                    "hydra.launcher.tasks_per_node=4"], return_hydra_config=True)
    launcher = cfg.hydra.launcher
    assert launcher._target_.endswith("submitit_launcher.SlurmLauncher")
    assert launcher.partition == "gpu" and launcher.tasks_per_node == 4 and launcher.timeout_min == 720
    assert launcher.name == "uloc-fit"


def test_ddp_trainer_config(tmp_path):
    cfg = compose_cfg(tmp_path, ["trainer=ddp", "trainer.devices=4", "trainer.num_nodes=2"])
    assert cfg.trainer.strategy._target_.endswith("DDPStrategy")
    assert cfg.trainer.devices == 4 and cfg.trainer.num_nodes == 2 and cfg.trainer.accelerator == "auto"


def _run_metrics(client, run_id, key):
    return [m.value for m in client.get_metric_history(run_id, key)]


@pytest.mark.slow
def test_ddp_two_processes_log_once_and_score_the_same_windows(tmp_path):
    """2 DDP processes (gloo): one MLflow run, one set of outputs, and test predictions over
    exactly the windows (and values) that a one-process test of the same checkpoint scores."""
    args = ["fit", "model=gru", *TINY_SIM, "trainer.max_epochs=2", "trainer=ddp", "trainer.devices=2",
            "trainer.accelerator=cpu", "callbacks.model_checkpoint.save_top_k=0", "hydra.run.dir=ddp"]
    res = _uloc(tmp_path, *args)
    assert res.returncode == 0, res.stderr[-3000:]
    assert "Starting with 2 processes" in res.stdout + res.stderr
    assert res.stdout.count("[uloc] metrics:") == 1  # the worker prints and writes nothing
    client = mlflow.MlflowClient(os.environ["MLFLOW_TRACKING_URI"])
    runs = client.search_runs([e.experiment_id for e in client.search_experiments()])
    assert len(runs) == 1 and runs[0].info.status == "FINISHED"
    run_id = runs[0].info.run_id
    assert len(_run_metrics(client, run_id, "train/loss")) == 2  # once per epoch, not per rank
    assert len(_run_metrics(client, run_id, "test/rmse")) == 1

    # the one-process test runs in this process (run_cli_here: no interpreter start-up)
    one = run_cli_here(["test", "ckpt_path=ddp/checkpoints/last.ckpt", "trainer.accelerator=cpu",
                        "trainer.enable_progress_bar=false", "logger=none", "hydra.run.dir=single"], tmp_path)
    assert one.returncode == 0, one.stderr[-3000:]
    ddp = pd.read_csv(tmp_path / "ddp" / "predictions.csv")
    single = pd.read_csv(tmp_path / "single" / "predictions.csv")
    assert len(ddp) == len(single) and len(ddp) > 0
    pd.testing.assert_frame_equal(ddp, single, check_exact=False, atol=1e-5)
    import json

    m_ddp = json.loads((tmp_path / "ddp" / "metrics.json").read_text())
    m_one = json.loads((tmp_path / "single" / "metrics.json").read_text())
    for key in ("test/rmse", "test/rmse/sim_test_0", "test/rmse/sim_test_1"):
        assert m_ddp[key] == pytest.approx(m_one[key], rel=1e-5)


def test_ddp_inside_a_local_multirun_is_refused(tmp_path):
    res = _uloc(tmp_path, "fit", "-m", "model=gru", *TINY_SIM, "trainer=ddp", "trainer.accelerator=cpu",
                "seed=0", "logger=none", "hydra.sweep.dir=sweep", timeout=300)
    assert res.returncode == 1
    lines = res.stderr.strip().splitlines()
    assert lines[-1].startswith("uloc: error: trainer=ddp in a local multirun") and "Traceback" not in res.stderr


@pytest.mark.slow
def test_joblib_launcher_runs_seeds_in_parallel_and_aggregates(tmp_path):
    res = _uloc(tmp_path, "fit", "-m", "hydra/launcher=joblib", "hydra.launcher.n_jobs=2", "seed=0,1",
                "model=gru", *TINY_SIM, "hydra.sweep.dir=sweep")
    assert res.returncode == 0, res.stderr[-3000:]
    assert "is launching 2 jobs" in res.stdout + res.stderr
    assert "seeds found 0,1" in res.stdout
    logs = "".join((tmp_path / "sweep" / str(i) / "cli.log").read_text() for i in (0, 1))
    assert logs.count("torch threads: 1 (2 cores / 2 joblib jobs)") == 2 or os.cpu_count() != 2
    client = mlflow.MlflowClient(os.environ["MLFLOW_TRACKING_URI"])
    runs = client.search_runs([e.experiment_id for e in client.search_experiments()])
    children = [r for r in runs if r.data.tags.get("seed") in ("0", "1")]
    sweep_id = (tmp_path / "sweep" / ".uloc_sweep_id").read_text().strip()
    assert len(children) == 2 and {r.data.tags.get("sweep") for r in children} == {sweep_id}
    assert all(r.info.status == "FINISHED" for r in runs)


def _log_one_run(uri: str) -> str:
    from omegaconf import OmegaConf

    cfg = OmegaConf.create({"logger": {"mlflow": {
        "_target_": "lightning.pytorch.loggers.MLFlowLogger", "experiment_name": "together",
        "tracking_uri": uri, "artifact_location": None}}})
    logger = builders.build_loggers(cfg, {"model": "x"})[0]
    logger.log_metrics({"m": 1.0})
    logger.finalize("success")
    return logger.run_id


def test_separate_runs_started_together_share_a_new_sqlite_store(tmp_path):
    # separate processes (not one sweep) that open a new SQLite store at once: without the lock
    # around the store's creation they raced to migrate it ("table ... already exists")
    import multiprocessing

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    with multiprocessing.get_context("spawn").Pool(3) as pool:
        run_ids = pool.map(_log_one_run, [uri] * 3)
    client = mlflow.MlflowClient(uri)
    runs = client.search_runs([client.get_experiment_by_name("together").experiment_id])
    assert sorted(r.info.run_id for r in runs) == sorted(run_ids) and len(set(run_ids)) == 3

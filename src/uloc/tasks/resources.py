"""Resource budgets and process hygiene of a task: the threads of torch and of numpy / scipy's
BLAS for this job, and the warnings and log records that are understood and silenced."""

from __future__ import annotations

import logging
import os
import warnings

import threadpoolctl
import torch

from uloc.errors import ULocError

log = logging.getLogger("uloc")


def quiet_known_warnings() -> None:
    """Silence specific, understood warnings (never a blanket filter)."""
    # our windows live in memory and are gathered a batch at a time: workers would only add cost
    warnings.filterwarnings("ignore", message=r".*does not have many workers.*")
    warnings.filterwarnings("ignore", message=r".*Checkpoint directory .* exists and is not empty.*")
    # Lightning >= 2.5 on torch >= 2.10 warns about its own use of torch's pytree API
    warnings.filterwarnings("ignore", message=r".*isinstance\(treespec, LeafSpec\)` is deprecated.*")
    # trainer=ddp sets broadcast_buffers=False, which works on every torch we support (its
    # replacement forward_sync_buffers exists only in recent torch)
    warnings.filterwarnings("ignore", message=r".*`broadcast_buffers` is deprecated.*")
    # MLflow's SQLite store logs schema migrations at INFO on first use
    logging.getLogger("alembic").setLevel(logging.WARNING)
    root = logging.getLogger()
    if root.handlers:  # Hydra's console + file handlers: route Lightning's records through them
        for name in ("lightning", "lightning.pytorch", "lightning.fabric"):
            lg = logging.getLogger(name)
            lg.handlers.clear()
            lg.propagate = True
        for handler in root.handlers:
            if not any(isinstance(f, _DropTips) for f in handler.filters):
                handler.addFilter(_DropTips())


class _DropTips(logging.Filter):
    """Drop Lightning's advertising tips (e.g. for litlogger); keep every other record."""

    def filter(self, record: logging.LogRecord) -> bool:
        return "Tip:" not in str(record.msg)


def thread_budget() -> tuple[int | None, str]:
    """(torch threads for this job, why): ``ULOC_NUM_THREADS`` when set; under the joblib
    launcher the machine's cores shared among its ``n_jobs`` parallel jobs; under SLURM the
    job's ``SLURM_CPUS_PER_TASK``; else None (torch's default: all cores)."""
    n = os.environ.get("ULOC_NUM_THREADS")
    if n:
        if not n.isdigit() or int(n) < 1:
            raise ULocError(f"ULOC_NUM_THREADS={n!r}: expected a positive integer")
        return int(n), "ULOC_NUM_THREADS"
    from hydra.core.hydra_config import HydraConfig

    if HydraConfig.initialized():
        launcher = HydraConfig.get().get("launcher") or {}
        if "JoblibLauncher" in str(launcher.get("_target_", "")):
            cores = os.cpu_count() or 1
            jobs = int(launcher.get("n_jobs", -1))
            jobs = cores if jobs < 1 else jobs
            return max(1, cores // jobs), f"{cores} cores / {jobs} joblib jobs"
    if os.environ.get("SLURM_CPUS_PER_TASK", "").isdigit():
        return int(os.environ["SLURM_CPUS_PER_TASK"]), "SLURM_CPUS_PER_TASK"
    return None, "torch default"


def set_threads() -> None:
    """Apply :func:`thread_budget` to torch and to numpy/scipy's BLAS and OpenMP pools
    (threadpoolctl), so parallel jobs do not oversubscribe the cores: GO's solver, for one, runs
    in scipy, whose OpenBLAS otherwise starts a busy thread per core in every job."""
    n, why = thread_budget()
    if n is not None:
        torch.set_num_threads(n)
        threadpoolctl.threadpool_limits(n)
    log.info("torch threads: %d (%s)", torch.get_num_threads(), why)

"""One sequence's baseline estimate, and the test sequences solved in parallel processes.

GO solves each sequence on its own, in scipy code that runs on one core; the sequences of a test
split are independent, so ``estimate_all`` solves them in worker processes, one per core. Each
solve is deterministic, so the estimates equal those of the serial loop exactly. This module
imports no torch: a spawned worker loads numpy, scipy and this package's geometry only.
"""

from __future__ import annotations

import ctypes
import logging
import multiprocessing
import os
import signal
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool

import numpy as np
import threadpoolctl
from tqdm import tqdm

from uloc.baselines.geometry import interpolate_gaps, multilaterate
from uloc.baselines.go import GOConfig, graph_optimize

log = logging.getLogger("uloc")


def start(seq_t, ranges, anchors, scale, offset, go_cfg: GOConfig | None) -> np.ndarray:
    """GO's start (T, tags, 3): per-step multilateration, its gaps filled by ``go.init_gaps``
    (go_cfg None: held, the multilateration baseline)."""
    solved = [multilaterate(ranges[:, k], anchors, scale, offset) for k in range(ranges.shape[1])]
    if go_cfg is not None and go_cfg.init_gaps == "interpolate":
        return np.stack([interpolate_gaps(seq_t, p, ok) for p, ok in solved], axis=1)
    return np.stack([p for p, _ in solved], axis=1)


def estimate(method, seq_t, ranges, anchors, scale, offset, go_cfg, desc, ground=None, learned=None,
             rel_sigma=None, learned_sigma=None, bar: bool = True) -> np.ndarray:
    """Tag positions (T, tags, 3) in the anchors' frame; ``bar``: a progress bar over GO's windows."""
    init = start(seq_t, ranges, anchors, scale, offset, go_cfg if method == "go" else None)
    if method == "multilateration":
        return init
    alternatives = None
    if go_cfg.map_start is not None:  # the starts without each anchor heard (GOConfig.map_start)
        alternatives = []
        for a in np.flatnonzero((ranges > 0).any(axis=(0, 1))):
            without = ranges.copy()
            without[..., a] = 0.0
            alternatives.append(start(seq_t, without, anchors, scale, offset, go_cfg))
    progress_bar = tqdm(total=None, desc=desc, unit="window", leave=False, disable=not bar)

    def progress(i, n):
        progress_bar.total = n
        progress_bar.update(1)

    try:
        return graph_optimize(seq_t, ranges, anchors, init, scale, offset, go_cfg, progress, ground, alternatives,
                              learned, rel_sigma, learned_sigma)
    finally:
        progress_bar.close()


def _timed(args: tuple, kwargs: dict) -> tuple[np.ndarray, float]:
    t0 = time.perf_counter()
    return estimate(*args, **kwargs), time.perf_counter() - t0


def _worker_init(parent: int | None = None) -> None:
    """A worker leaves Ctrl-C to its parent, which stops it, and ends with its parent (Linux
    PR_SET_PDEATHSIG), so that a parent killed by SIGTERM or SIGKILL leaves no solver running.
    ``parent``: the parent's pid; a parent that died while this worker was still starting (before
    the death signal was set, e.g. on a loaded machine) is caught by comparing it with getppid.
    It runs its BLAS on one thread: the workers are the parallelism (one per core of the budget),
    and OpenBLAS's own threads would double each worker's load for no gain."""
    threadpoolctl.threadpool_limits(1)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # 1: PR_SET_PDEATHSIG
    except (OSError, AttributeError, TypeError):  # not Linux: no such call
        pass
    if parent is not None and os.getppid() != parent:  # orphaned before the call above
        os._exit(1)


def _stop(pool: ProcessPoolExecutor) -> None:
    """Cancel what has not started and end the running workers now, instead of letting
    ``shutdown`` wait for their sequences (minutes)."""
    procs = list((getattr(pool, "_processes", None) or {}).values())  # no public API before 3.14
    pool.shutdown(wait=False, cancel_futures=True)  # (this drops the pool's list of processes)
    for proc in procs:
        proc.terminate()


def _in_process(jobs: dict[str, tuple[tuple, dict]]) -> dict[str, np.ndarray]:
    """The jobs solved one after another in this process, its BLAS on one thread as in the
    workers (restored after). GO's BLAS calls are on one window's vectors, too small to share out,
    and OpenBLAS's threads wait for each other actively: measured on a 2-core EPYC, one ntu_day_10
    window took 28 s on two threads against 10 s on one while another job held the other core,
    and 12-13 s against 10-12 s on an idle machine (a run with n_jobs=1 beside a fit took 62 min
    where two worker processes take 8-11)."""
    with threadpoolctl.threadpool_limits(1):
        return {name: estimate(*args, **kwargs) for name, (args, kwargs) in jobs.items()}


def estimate_all(jobs: dict[str, tuple[tuple, dict]], n_jobs: int) -> dict[str, np.ndarray]:
    """``estimate(*args, **kwargs)`` for each named job (a sequence), in ``n_jobs`` spawned worker
    processes (1, or a single job: in this process, with a bar over each sequence's windows; more:
    a bar over the sequences, and one line per sequence as it finishes)."""
    n_jobs = max(1, min(int(n_jobs), len(jobs)))
    if n_jobs == 1:
        return _in_process(jobs)
    out = {}
    try:
        # spawn, not fork: the parent has torch (and its thread pools) loaded, which fork does not copy safely
        with ProcessPoolExecutor(n_jobs, mp_context=multiprocessing.get_context("spawn"),
                                 initializer=_worker_init, initargs=(os.getpid(),)) as pool:
            try:
                futures = {pool.submit(_timed, args, {**kwargs, "bar": False}): name
                           for name, (args, kwargs) in jobs.items()}
                with tqdm(total=len(futures), desc=f"sequences ({n_jobs} processes)", unit="seq",
                          leave=False) as bar:
                    for future in as_completed(futures):
                        name = futures[future]
                        out[name], seconds = future.result()
                        bar.update(1)
                        tqdm.write(f"[uloc] {name}: {seconds:.1f} s")
            except BaseException as exc:  # Ctrl-C, an error in a sequence: stop the others now
                if not isinstance(exc, BrokenProcessPool):
                    _stop(pool)
                raise
    except BrokenProcessPool as exc:  # a worker died (memory, or a main module it cannot import)
        left = {name: job for name, job in jobs.items() if name not in out}
        log.warning("baseline: the worker processes failed (%s); solving %d sequence(s) in this process",
                    exc, len(left))
        out.update(_in_process(left))
    return {name: out[name] for name in jobs}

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
from dataclasses import dataclass, replace

import numpy as np
import threadpoolctl
from tqdm import tqdm

from uloc.baselines.geometry import interpolate_gaps, multilaterate
from uloc.baselines.go import GOConfig, GOProblem, quick_config, solve

log = logging.getLogger("uloc")


@dataclass(frozen=True)
class Job:
    """One sequence to estimate: ``method`` (go | multilateration) on ``problem`` with ``cfg``
    (GO's; None for multilateration); ``name`` labels its progress."""

    method: str
    problem: GOProblem
    cfg: GOConfig | None
    name: str = ""
    # a PlaceModel (uloc.baselines.ranging): GO solves again with each heard range's sigma from
    # the place of the first solution, where that place has one
    place: object | None = None


def start(problem: GOProblem, go_cfg: GOConfig | None, ranges: np.ndarray | None = None) -> np.ndarray:
    """GO's start (T, tags, 3): per-step multilateration of ``ranges`` (default the problem's),
    its gaps filled by ``go.init_gaps`` (go_cfg None: held, the multilateration baseline)."""
    ranges = problem.ranges if ranges is None else ranges
    solved = [multilaterate(ranges[:, k], problem.anchors, problem.scale, problem.offset)
              for k in range(ranges.shape[1])]
    if go_cfg is not None and go_cfg.init_gaps == "interpolate":
        return np.stack([interpolate_gaps(problem.t, p, ok) for p, ok in solved], axis=1)
    return np.stack([p for p, _ in solved], axis=1)


class Starts:
    """GO's starts for one problem: the first (multilateration of every range) and the
    alternatives for ``go.map_start`` (without each heard anchor in turn), each computed when a
    window first needs it and kept, so that windows and a second pass share them."""

    def __init__(self, problem: GOProblem, cfg: GOConfig):
        self.problem, self.cfg = problem, cfg
        self.first = start(problem, cfg)
        self._alternatives: list[np.ndarray] | None = None

    def alternatives(self, s: int, e: int) -> list[np.ndarray]:
        """The alternative starts over steps ``s:e``."""
        if self._alternatives is None:
            self._alternatives = []
            for a in np.flatnonzero((self.problem.ranges > 0).any(axis=(0, 1))):
                without = self.problem.ranges.copy()
                without[..., a] = 0.0
                self._alternatives.append(start(self.problem, self.cfg, without))
        return [alt[s:e] for alt in self._alternatives]


def _solve(job: Job, bar: bool = True) -> tuple[np.ndarray, tuple[int, int]]:
    """:func:`estimate`'s positions, and (ranges with a place sigma, heard ranges) for a job with
    a place model ((0, 0) without)."""
    problem, cfg = job.problem, job.cfg
    if job.method == "multilateration":
        return start(problem, None), (0, 0)
    progress_bar = tqdm(total=None, desc=job.name, unit="window", leave=False, disable=not bar)

    def progress(i, n):
        progress_bar.total = n
        progress_bar.update(1)

    if cfg.mode == "online":  # row by row (causal), the place sigmas from each row's prediction: one pass
        from uloc.baselines.online import solve_online

        try:
            return solve_online(problem, cfg.check(), progress, job.place)
        finally:
            progress_bar.close()
    starts = Starts(problem, cfg)
    alternatives = starts.alternatives if cfg.map_start is not None else None

    try:
        quick = job.place is not None and cfg.place_first == "quick"  # only to place the ranges (see GOConfig)
        X = solve(problem, starts.first, quick_config(cfg) if quick else cfg, progress, alternatives)
        corrected = None if cfg.bias_check is None else bias_corrected(problem, X, cfg.bias_check, job.name)
        if job.place is None:  # a second pass only on corrected ranges, from the first pass's solution
            if corrected is None:
                return X, (0, 0)
            progress_bar.reset()
            return solve(corrected, X, cfg, progress, None), (0, 0)
        if corrected is not None:
            problem = corrected
        rel = job.place.relative_sigma(X, problem.ranges)  # each range's sigma from the place of X
        got = np.isfinite(rel)
        progress_bar.reset()
        problem = replace(problem, rel_sigma=np.where(got, rel, problem.rel_sigma))
        if cfg.place_start == "previous":  # the first pass's solution, its map start's choices made
            X = solve(problem, X, cfg, progress, None)
        else:
            X = solve(problem, starts.first, cfg, progress, alternatives)
        return X, (int(got.sum()), int((problem.ranges > 0).sum()))
    finally:
        progress_bar.close()


def bias_corrected(problem: GOProblem, X: np.ndarray, flag: float, name: str = "") -> GOProblem | None:
    """``problem`` with the ranges of every anchor that ``go.bias_check`` flags at the solution
    ``X`` less its bias (:func:`uloc.baselines.health.drive_biases`), one line printed per
    anchor; None when no anchor is flagged."""
    from uloc.baselines.health import drive_biases

    heard = problem.ranges > 0
    metres = np.where(heard, (problem.ranges - problem.offset) / problem.scale, 0.0)
    _, flagged = drive_biases(problem.anchors, problem.t, metres, X, flag)
    if not flagged:
        return None
    ranges = problem.ranges.copy()
    for a, b in flagged.items():
        print(f"[uloc] GO {name}: anchor {a} reads {b:+.2f} m (median leave-one-out residual over the drive): "
              "its ranges corrected", flush=True)
        ranges[..., a] = np.where(heard[..., a], np.maximum(ranges[..., a] - b * problem.scale[a], 1e-3), 0.0)
    return replace(problem, ranges=ranges)


def estimate(job: Job, bar: bool = True) -> np.ndarray:
    """Tag positions (T, tags, 3) in the anchors' frame; ``bar``: a progress bar over GO's windows."""
    return _solve(job, bar)[0]


def _timed(job: Job) -> tuple[tuple[np.ndarray, tuple[int, int]], float]:
    t0 = time.perf_counter()
    return _solve(job, bar=False), time.perf_counter() - t0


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


def _in_process(jobs: dict[str, Job]) -> dict[str, tuple[np.ndarray, tuple[int, int]]]:
    """The jobs solved one after another in this process, its BLAS on one thread as in the
    workers (restored after). GO's BLAS calls are on one window's vectors, too small to share out,
    and OpenBLAS's threads wait for each other actively, so more threads make a window slower,
    most of all beside another job (the measurements: docs/experiments.md, Idea 10)."""
    with threadpoolctl.threadpool_limits(1):
        return {name: _solve(job) for name, job in jobs.items()}


def estimate_all(jobs: dict[str, Job], n_jobs: int, place_counts: dict | None = None) -> dict[str, np.ndarray]:
    """:func:`estimate` of each named job (a sequence), in ``n_jobs`` spawned worker
    processes (1, or a single job: in this process, with a bar over each sequence's windows; more:
    a bar over the sequences, and one line per sequence as it finishes). ``place_counts``, if
    given, receives each job's (ranges with a place sigma, heard ranges)."""
    n_jobs = max(1, min(int(n_jobs), len(jobs)))
    out = _in_process(jobs) if n_jobs == 1 else _in_pool(jobs, n_jobs)
    if place_counts is not None:
        place_counts.update({name: out[name][1] for name in jobs})
    return {name: out[name][0] for name in jobs}


def _in_pool(jobs: dict[str, Job], n_jobs: int) -> dict[str, tuple[np.ndarray, tuple[int, int]]]:
    out = {}
    try:
        # spawn, not fork: the parent has torch (and its thread pools) loaded, which fork does not copy safely
        with ProcessPoolExecutor(n_jobs, mp_context=multiprocessing.get_context("spawn"),
                                 initializer=_worker_init, initargs=(os.getpid(),)) as pool:
            try:
                futures = {pool.submit(_timed, job): name for name, job in jobs.items()}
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
    return out

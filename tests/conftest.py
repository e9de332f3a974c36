from __future__ import annotations

import contextlib
import io
import os
import subprocess
import sys
import traceback
from pathlib import Path

import numpy as np
import pytest
from hydra import compose, initialize_config_module
from hydra.core.global_hydra import GlobalHydra
from hydra.core.hydra_config import HydraConfig

from uloc.data.sim import SimConfig, sim_path, write_sim_dataset

REPO = Path(__file__).resolve().parents[1]

if os.environ.get("PYTEST_XDIST_WORKER"):
    # ``nox -s test`` runs one pytest worker per core (pytest-xdist): one torch thread each, in
    # this process and in the ``python -m uloc`` processes it starts (ULOC_NUM_THREADS), instead of
    # every worker using every core; BLAS too (numpy / scipy's, e.g. GO's solver called in-process:
    # with each worker's BLAS on every core, the longest GO test ran ~10 % slower on 2 cores)
    import scipy.linalg  # noqa: F401  (loads scipy's BLAS, so that the limit below reaches it)
    import threadpoolctl
    import torch

    os.environ.setdefault("ULOC_NUM_THREADS", "1")
    torch.set_num_threads(1)
    threadpoolctl.threadpool_limits(1)  # in this process only, not in the processes it starts


def resolve_real_data_root(environ=os.environ, cwd: Path | None = None) -> Path:
    """ULOC_DATA_DIR when set (a relative path taken from ``cwd``, default the current
    directory), else ../shared/data next to the repository; absolute."""
    given = environ.get("ULOC_DATA_DIR")
    root = Path(given).expanduser() if given else REPO.parent / "shared" / "data"
    return (root if root.is_absolute() else (cwd or Path.cwd()) / root).resolve()


#: resolved once, at import, before any test changes the working directory (``_isolate``):
#: ``ULOC_DATA_DIR=../shared/data nox -s test`` means ../shared/data from where pytest started
REAL_DATA_ROOT = resolve_real_data_root()
_GIVEN_DATA_DIR = os.environ.get("ULOC_DATA_DIR")
if _GIVEN_DATA_DIR:  # and so for the `python -m uloc` processes tests start elsewhere
    os.environ["ULOC_DATA_DIR"] = str(REAL_DATA_ROOT)


def real_data_root() -> Path | None:
    """The real data's root (:data:`REAL_DATA_ROOT`) when it holds the data; None when absent."""
    return REAL_DATA_ROOT if (REAL_DATA_ROOT / "mcd" / "slamprior").is_dir() else None


def in_ci(environ=os.environ) -> bool:
    """``CI`` set to true (GitHub Actions, GitLab and most CI services set CI=true)."""
    return environ.get("CI", "").strip().lower() in ("true", "1", "yes")


@pytest.fixture
def real_root() -> Path:
    return require_real_root()


def require_real_root() -> Path:
    """The real data's root (the ``real_root`` fixture); skipped where it is absent, except in CI
    (``CI=true``), where an absent root fails the test: CI has the data, so a skip there would
    hide a broken path."""
    root = real_data_root()
    if root is None:
        where = f"{REAL_DATA_ROOT} (ULOC_DATA_DIR={_GIVEN_DATA_DIR!r} where pytest started)" \
            if _GIVEN_DATA_DIR else f"{REAL_DATA_ROOT} (../shared/data from the repository)"
        if in_ci():
            pytest.fail(f"real data absent with CI=true: no mcd/slamprior under {where}; CI must have the "
                        "data there or point ULOC_DATA_DIR at it", pytrace=False)
        pytest.skip(f"real data absent: no mcd/slamprior under {where}; set ULOC_DATA_DIR or place it at "
                    "../shared/data")
    return root


@pytest.fixture(autouse=True)
def _isolate(tmp_path, monkeypatch):
    """Every test gets its own MLflow store and working directory."""
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path / 'mlflow.db'}")
    monkeypatch.chdir(tmp_path)
    GlobalHydra.instance().clear()
    yield
    GlobalHydra.instance().clear()


TINY_SIM = [
    "data=sim",
    "data.n_train=2",
    "data.n_test=2",
    "data.train_rows=260",
    "data.test_rows=140",
    "trainer.max_epochs=1",
    "trainer.enable_progress_bar=false",
    "trainer.accelerator=cpu",
    "model.compile=false",  # compiling costs a minute; the compiled path has its own tests
]


def run_cli(args, cwd, env_extra=None, timeout=300, unset=("ULOC_DEBUG",)):
    """``python -m uloc <args>`` in a subprocess, with the variables in ``unset`` removed from
    this process's environment (ULOC_DEBUG: the one-line errors) and then ``env_extra`` added."""
    env = {k: v for k, v in os.environ.items() if k not in unset}
    env.update(env_extra or {})
    return subprocess.run([sys.executable, "-m", "uloc", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=timeout)


def run_cli_here(args, cwd, env_extra=None, unset=("ULOC_DEBUG",)):
    """``python -m uloc <args>`` run by ``uloc.cli.main`` in this process, with ``run_cli``'s
    environment rules and result type: the exit code and the text printed to stdout/stderr (an
    exception the CLI lets through is printed as its traceback, exit code 1). For the bad-input
    corpus, which only needs the CLI's own handling of each case: a new interpreter spends ~10 s
    importing torch, Lightning and MLflow before it gets there (test_fit runs the same paths as
    real processes)."""
    from uloc import cli

    saved_env, saved_argv, saved_cwd = dict(os.environ), list(sys.argv), os.getcwd()
    out, err = io.StringIO(), io.StringIO()
    code = 0
    try:
        for key in unset:
            os.environ.pop(key, None)
        os.environ.update(env_extra or {})
        os.chdir(cwd)
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                cli.main([str(a) for a in args])
            except SystemExit as exc:
                code = exc.code if isinstance(exc.code, int) else int(exc.code is not None)
            except Exception:
                traceback.print_exc()
                code = 1
    finally:
        os.environ.clear()
        os.environ.update(saved_env)
        sys.argv = saved_argv
        os.chdir(saved_cwd)
        GlobalHydra.instance().clear()
        HydraConfig.instance().cfg = None  # a task called from Python later has no command line
    return subprocess.CompletedProcess(list(args), code, out.getvalue(), err.getvalue())


def cli_ok(cwd, *args):
    """``run_cli_here`` of ``args`` (each made a string) that must succeed; its result."""
    res = run_cli_here([str(a) for a in args], cwd)
    assert res.returncode == 0, res.stderr[-3000:]
    return res

def compose_cfg(tmp_path: Path, overrides: list[str], config_name: str = "fit"):
    """The real packaged config, composed as the CLI would, with outputs under tmp_path."""
    with initialize_config_module(config_module="uloc.configs", version_base="1.3"):
        cfg = compose(config_name=config_name, overrides=[f"paths.output_dir={tmp_path / 'out'}", *overrides])
    return cfg


@pytest.fixture
def sim_root(tmp_path) -> Path:
    return write_sim_dataset(tmp_path / "simroot", {"a": 300, "b": 200}, seed=3)


# RoNet's layout (no header, 8 ranges then x, y), for data=ronet
RONET_FILES = {"val/02-22": 500, "val/02-25": 500, "val/02_11_00-28": 500, "val/02-32": 200,
               "test/02-38": 200, "test/fast-02-27": 200}


def write_ronet(root: Path, seed: int = 0) -> dict[str, np.ndarray]:
    """RoNet CSVs (no header; ranges to anchors 0..7, then x, y in metres) of walks in a 6 m x
    5 m room, under ``root``/ronet/ as data=ronet expects; returns each file's rows."""
    rng = np.random.default_rng(seed)
    room = SimConfig(width=6.0, height=5.0, speed=1.0)
    anchors = np.c_[rng.uniform([0, 0], [room.width, room.height], size=(8, 2)), rng.uniform(0.5, 2.5, 8)]
    rows = {}
    for name, n in RONET_FILES.items():
        pos, _ = sim_path(room, n, rng)
        tag = np.c_[pos[:, :2], np.full(n, 1.0)]
        ranges = np.linalg.norm(tag[:, None] - anchors[None], axis=-1) + rng.normal(0, 0.05, (n, 8))
        rows[name] = np.c_[np.maximum(ranges, 0.01), pos[:, :2]]
        path = root / "ronet" / f"{name}.csv"
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savetxt(path, rows[name], delimiter=",", fmt="%.6f")
    return rows

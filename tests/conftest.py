from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from hydra import compose, initialize_config_module
from hydra.core.global_hydra import GlobalHydra

from uloc.data.sim import write_sim_dataset

REPO = Path(__file__).resolve().parents[1]


def real_data_root() -> Path | None:
    """ULOC_DATA_DIR when set, else ../shared/data next to the repository; None when absent."""
    root = Path(os.environ.get("ULOC_DATA_DIR") or REPO.parent / "shared" / "data")
    return root if (root / "mcd" / "slamprior").is_dir() else None


@pytest.fixture
def real_root() -> Path:
    root = real_data_root()
    if root is None:
        pytest.skip("real data absent: set ULOC_DATA_DIR or place it at ../shared/data")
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


def compose_cfg(tmp_path: Path, overrides: list[str], config_name: str = "fit"):
    """The real packaged config, composed as the CLI would, with outputs under tmp_path."""
    with initialize_config_module(config_module="uloc.configs", version_base="1.3"):
        cfg = compose(config_name=config_name, overrides=[f"paths.output_dir={tmp_path / 'out'}", *overrides])
    return cfg


@pytest.fixture
def sim_root(tmp_path) -> Path:
    return write_sim_dataset(tmp_path / "simroot", {"a": 300, "b": 200}, seed=3)

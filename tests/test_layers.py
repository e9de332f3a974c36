"""The package's layers hold: import-linter's contracts in pyproject.toml (CLI -> tasks -> {data,
models, baselines, evaluation, callbacks} -> core helpers; data never imports models, baselines
or tasks; evaluation never imports tasks, models or baselines)."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def test_import_contracts_are_kept():
    exe = shutil.which("lint-imports") or str(Path(sys.executable).parent / "lint-imports")
    if not Path(exe).exists():
        pytest.fail("lint-imports not installed (pip install -e '.[dev]')")
    res = subprocess.run([exe, "--no-cache"], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-2000:]
    assert "0 broken" in res.stdout

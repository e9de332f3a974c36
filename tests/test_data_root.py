"""Where the tests find the real data: ``ULOC_DATA_DIR`` (relative: from where pytest started,
resolved before any test changes directory) or ../shared/data; absent in CI: a failure, not a
skip."""

from __future__ import annotations

import os
import subprocess
import sys

import conftest
import pytest
from conftest import REPO, resolve_real_data_root


def test_a_relative_data_dir_is_taken_from_where_pytest_started(tmp_path):
    want = (REPO.parent / "shared" / "data").resolve()
    assert resolve_real_data_root({"ULOC_DATA_DIR": "../shared/data"}, cwd=REPO) == want
    assert resolve_real_data_root({}, cwd=tmp_path) == want  # unset: next to the repository
    assert resolve_real_data_root({"ULOC_DATA_DIR": str(tmp_path)}, cwd=REPO) == tmp_path.resolve()
    # resolved once, at conftest's import, not from the test's own working directory (_isolate's)
    assert os.getcwd() == str(tmp_path) and conftest.REAL_DATA_ROOT.is_absolute()
    if os.environ.get("ULOC_DATA_DIR"):  # and made absolute for the CLI processes tests start
        assert os.path.isabs(os.environ["ULOC_DATA_DIR"])


@pytest.mark.parametrize("ci", ["true", None])
def test_absent_real_data_fails_in_ci_and_skips_elsewhere(tmp_path, monkeypatch, ci):
    monkeypatch.setattr(conftest, "REAL_DATA_ROOT", tmp_path / "no_data")
    if ci is None:
        monkeypatch.delenv("CI", raising=False)
        with pytest.raises(pytest.skip.Exception, match="real data absent: no mcd/slamprior under"):
            conftest.require_real_root()
    else:
        monkeypatch.setenv("CI", ci)
        with pytest.raises(pytest.fail.Exception, match="real data absent with CI=true"):
            conftest.require_real_root()
    (tmp_path / "no_data" / "mcd" / "slamprior").mkdir(parents=True)
    assert conftest.require_real_root() == tmp_path / "no_data"


@pytest.mark.realdata
def test_the_readmes_relative_data_dir_finds_the_real_data(tmp_path, real_root):
    """``ULOC_DATA_DIR=../shared/data`` (relative, as in the README) from the repository root:
    a real-data test runs and passes, in CI mode, instead of being skipped as absent."""
    env = {**os.environ, "ULOC_DATA_DIR": os.path.relpath(real_root, REPO), "CI": "true"}
    res = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-o", "addopts=-ra",
                          f"--basetemp={tmp_path / 'inner'}", "tests/test_realdata.py::test_ronet_split"],
                         cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0 and "1 passed" in res.stdout and "skipped" not in res.stdout, \
        res.stdout[-3000:] + res.stderr[-2000:]

"""nox sessions: ``nox -s test`` (pytest) and ``nox -s lint`` (ruff, and import-linter's layer
contracts in pyproject.toml).

PyTorch is installed first, pinned, so pip never pulls a multi-GB CUDA build for the range in
pyproject.toml. Override for a GPU machine, e.g. ``ULOC_TORCH_SPEC="torch==2.13.0 --index-url
https://download.pytorch.org/whl/cu126" nox -s test``.
"""

import os
import shlex

import nox

nox.options.sessions = ["test"]
nox.options.reuse_existing_virtualenvs = False

TORCH_SPEC = os.environ.get("ULOC_TORCH_SPEC", "torch==2.13.0")


@nox.session
def test(session: nox.Session) -> None:
    session.install(*shlex.split(TORCH_SPEC))
    session.install("-e", ".[dev,bench]")  # bench: mambapy, for the parity test
    # one worker per core (pytest-xdist; tests marked with one xdist_group share a worker and its
    # module fixtures); ``nox -s test -- -q -x tests/test_fit.py`` runs a choice
    session.run("python", "-m", "pytest", *(session.posargs or ["-q", "-n", "auto", "--dist", "loadgroup"]))


@nox.session
def lint(session: nox.Session) -> None:
    session.install("ruff", "import-linter")
    session.install("--no-deps", "-e", ".")  # lint-imports reads the package's own import graph
    session.run("ruff", "check", "src", "tests", "benchmarks", "noxfile.py")
    session.run("lint-imports")

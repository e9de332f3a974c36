"""The embedded MLflow store, shared by every run of a working directory: where a new
experiment keeps its artifacts, and its creation under a lock between this machine's processes.
A core helper: the tasks and the seed aggregation (``uloc.evaluation.aggregate``) both use it."""

from __future__ import annotations

import contextlib
import os
from pathlib import Path


def artifact_location(lcfg) -> str | None:
    """Where a new experiment of the MLflow logger config keeps artifacts: its
    ``artifact_location``, or ./mlartifacts for the default store (MLflow's own default for a
    SQLite store would be ./mlruns)."""
    if lcfg.get("artifact_location") is not None:
        return str(lcfg.artifact_location)
    if str(lcfg.get("tracking_uri") or "") == "sqlite:///mlflow.db":
        return Path("mlartifacts").resolve().as_uri()
    return None


@contextlib.contextmanager
def _store_lock(uri: str):
    """An exclusive lock between the processes of this machine on a SQLite store (a file in the
    temporary directory named after the database's path, so nothing is left beside the store);
    no lock for other stores or where ``fcntl`` is missing (Windows)."""
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX
        fcntl = None
    if fcntl is None or not uri.startswith("sqlite:///"):
        yield
        return
    import hashlib
    import tempfile

    db = os.path.abspath(uri[len("sqlite:///"):])
    lock = Path(tempfile.gettempdir()) / f"uloc-mlflow-{hashlib.sha1(db.encode()).hexdigest()[:16]}.lock"
    with open(lock, "a") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def prepare_mlflow_store(lcfg, experiment: str) -> None:
    """Create the store's schema and the experiment once, under a lock between processes (the
    sweep callback calls it before a sweep's jobs start, every run before it logs): runs that start
    together would otherwise race to migrate a new SQLite store ("table ... already exists") or to
    create the experiment."""
    import mlflow

    uri = str(lcfg.tracking_uri)
    with _store_lock(uri):
        client = mlflow.MlflowClient(uri)
        if client.get_experiment_by_name(experiment) is None:
            try:
                client.create_experiment(experiment, artifact_location=artifact_location(lcfg))
            except mlflow.exceptions.MlflowException:
                if client.get_experiment_by_name(experiment) is None:  # not a lost race: a real error
                    raise

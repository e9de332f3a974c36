"""Experiment tracking of a task's run in MLflow: the tags runs are filtered and compared by,
the parameters, the run's state on failure, and the learning curve read back once it ends."""

from __future__ import annotations

import contextlib
import logging
from pathlib import Path

from lightning.pytorch.loggers import MLFlowLogger
from omegaconf import DictConfig

from uloc.data.base import UWBDataModule
from uloc.tasks.builders import plain

log = logging.getLogger("uloc")


def run_tags(cfg: DictConfig, dm: UWBDataModule, model_name: str) -> dict[str, str]:
    """MLflow tags to filter and compare runs by; ``ablation`` names what differs from the paper's
    main setting (slamprior labels, both tags); ``sweep`` groups the runs of one multirun."""
    label_source = str(getattr(dm, "label_source", "none"))
    tags = str(getattr(dm, "tags", "tag0"))
    ablation = [a for a, on in (("gndtruth_labels", label_source == "gndtruth"),
                                ("one_tag", tags in ("tag0", "tag1"))) if on]
    out = {
        "model": model_name,
        "data": dm.name,
        "label_source": label_source,
        "tags": tags,
        "ablation": "+".join(ablation) or "none",
        "seed": str(cfg.seed),
        "task": str(cfg.task_name),
    }
    from uloc.evaluation.aggregate import current_sweep_id

    sweep = current_sweep_id()
    if sweep:
        out["sweep"] = sweep
    stage = cfg.get("stage")
    if stage is not None:  # a recipe's stage (uloc.tasks.run): a child of the recipe's run
        out["uloc.stage"] = str(stage.name)
        out["recipe"] = str(stage.recipe)
        if stage.get("parent_run_id"):
            out["mlflow.parentRunId"] = str(stage.parent_run_id)
    return out


def mlflow_logger(loggers) -> MLFlowLogger | None:
    """The MLflow logger, on the global-zero process only (DDP workers log nothing)."""
    if not is_global_zero():
        return None
    return next((lg for lg in loggers if isinstance(lg, MLFlowLogger)), None)


def is_global_zero() -> bool:
    """Whether this process writes outputs and logs: rank 0 of a DDP job, or a plain run.
    Lightning sets the rank when the trainer is built (and from RANK / LOCAL_RANK /
    SLURM_PROCID at import)."""
    from lightning.pytorch.utilities.rank_zero import rank_zero_only

    return getattr(rank_zero_only, "rank", 0) == 0


def flatten(d: dict, prefix: str = "") -> dict[str, str]:
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict) and v:
            out.update(flatten(v, key + "/"))
        else:
            out[key] = str(v)
    return out


#: run-control options, not hyper-parameters: not logged (a resumed run changes them)
NOT_PARAMS = ("hydra", "ckpt_path", "paths/output_dir")


def log_params(loggers, cfg: DictConfig) -> None:
    """The resolved config as parameters; a resumed run logs only what it has not logged yet
    (MLflow refuses to change a logged parameter)."""
    if not is_global_zero():
        return
    params = {k: v for k, v in flatten(plain(cfg)).items() if not k.startswith(NOT_PARAMS)}
    for lg in loggers:
        if isinstance(lg, MLFlowLogger):
            logged = lg.experiment.get_run(lg.run_id).data.params
            params_here = {k: v for k, v in params.items() if k not in logged}
            changed = sorted(k for k, v in params.items() if k in logged and logged[k] != v[:6000])
            if changed:
                log.warning("MLflow run %s: parameters changed since it was logged, kept the first values: %s",
                            lg.run_id, ", ".join(changed))
            lg.log_hyperparams(params_here)
        else:
            lg.log_hyperparams(params)


#: the per-epoch metrics read back from MLflow once a run is tested: the curves figure's and
#: run.json's learning curve
HISTORY_KEYS = ("train/loss", "val/rmse", "val/rmse_cm", "train/lr", "train/epoch_time_s")


def metric_history(mlf) -> dict[str, list[tuple[int, float]]]:
    """Each of HISTORY_KEYS the run logged, as its (step, value) pairs in step order, one per
    step: a run killed after logging an epoch but before saving it logs that epoch again when
    resumed, and the later value is the one its checkpoint holds, so the list stays one entry
    per epoch. {} without MLflow. A store that fails here is logged, never fatal: the curves are
    a convenience."""
    if mlf is None:
        return {}
    try:
        history = {}
        for k in HISTORY_KEYS:
            latest = {}  # step -> value, the last logged winning (sorted by time within a step)
            for m in sorted(mlf.experiment.get_metric_history(mlf.run_id, k),
                            key=lambda m: (m.step, m.timestamp)):
                latest[m.step] = m.value
            history[k] = sorted(latest.items())
    except Exception as exc:
        log.warning("no learning curve from MLflow: %s: %s", type(exc).__name__, exc)
        return {}
    return {k: v for k, v in history.items() if v}


@contextlib.contextmanager
def run_state(cfg, loggers):
    """Mark the MLflow run FAILED when the body raises, KILLED on Ctrl-C/SIGTERM (Lightning turns
    Ctrl-C into SystemExit(1) after marking it FAILED), and keep the run's log as an artifact.
    Nothing already logged is lost: metrics and artifacts are written as they happen."""
    try:
        yield
    except BaseException as exc:
        killed = isinstance(exc, (KeyboardInterrupt, SystemExit)) or type(exc).__name__ == "SIGTERMException"
        mlf = mlflow_logger(loggers)
        if mlf is not None and mlf._initialized:
            try:
                for path in Path(str(cfg.paths.output_dir)).glob("*.log"):
                    mlf.experiment.log_artifact(mlf.run_id, str(path))
                mlf.experiment.set_tag(mlf.run_id, "error", f"{type(exc).__name__}: {str(exc)[:500]}")
                mlf.experiment.set_terminated(mlf.run_id, "KILLED" if killed else "FAILED")
            except Exception as log_exc:  # the store itself failing must not hide the real error
                log.warning("could not mark the MLflow run: %s", log_exc)
        raise

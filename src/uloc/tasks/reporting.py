"""The end of every task that estimates: score the one result type, print the table, write
``metrics.json``, ``predictions.csv``, ``run.json`` and plots, and log them to MLflow."""

from __future__ import annotations

import json
import logging
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from uloc.evaluation.estimates import Estimates
from uloc.evaluation.plots import estimate_plots
from uloc.evaluation.scoring import score
from uloc.evaluation.tables import format_table, format_uncertainty
from uloc.models.module import UWBLocalizer, count_parameters
from uloc.tasks.builders import build_loggers
from uloc.tasks.tracking import is_global_zero, log_params, metric_history, mlflow_logger, run_state

log = logging.getLogger("uloc")


def output_dir(cfg: DictConfig) -> Path:
    out = Path(str(cfg.paths.output_dir))
    out.mkdir(parents=True, exist_ok=True)
    return out


def describe_model(model: UWBLocalizer, name: str) -> None:
    if not is_global_zero():
        return
    log.info("model %s: %s parameters", name, count_parameters(model.net))
    print(f"[uloc] model {name}: {model.num_parameters:,} parameters ({count_parameters(model.net)})", flush=True)


def run_name(path: str, given: str | None, key: str) -> str:
    """The name to tag with: ``given``, else the model name / baseline method from the run's
    Hydra config next to the file, else the file's folder name."""
    if given:
        return str(given)
    config = Path(path).parent / ".hydra" / "config.yaml"
    if config.is_file():
        value = OmegaConf.select(OmegaConf.load(config), key)
        if value:
            return str(value)
    return Path(path).parent.name


def finish(cfg, est: Estimates, dm, loggers, extra: dict | None = None) -> dict:
    """Score ``est`` (:func:`uloc.evaluation.scoring.score`) and log the scores to ``loggers``;
    on the global-zero process also print the table, write metrics.json, predictions.csv,
    run.json and plots and log them to MLflow (DDP workers only return the scores)."""
    metrics = score(est, dm)
    metrics.update(extra or {})
    if not is_global_zero():
        return metrics
    for lg in loggers:
        lg.log_metrics(metrics)
    out = output_dir(cfg)
    metrics_path = out / "metrics.json"
    metrics_path.write_text(json.dumps(metrics, indent=2, sort_keys=True) + "\n")
    pred_path = est.write(out / "predictions.csv") if len(est.seq) else None
    layout = est.layout
    print(f"\n[uloc] test RMSE ({dm.name}, last step of each window, "
          f"{'midpoint of the tags' if layout.num_tags > 1 else 'one tag'}, unit {layout.unit}):")
    print(format_table(metrics, list(est.names), est.counts, layout.unit))
    if "test/nll" in metrics:
        print(format_uncertainty(metrics, layout.unit))
    if "test/rmse_G" in metrics:
        print("RMSE_G: against the survey-grade truth in frame G (xy: horizontal only); uncov.: fraction of "
              f"test windows farther than {dm.coverage_radius:g} m from every training position")
    print(f"[uloc] metrics: {metrics_path}", flush=True)
    mlf = mlflow_logger(loggers)
    from uloc.tasks.record import write_run_info

    history = metric_history(mlf)
    info_path = write_run_info(out, cfg, mlf, history)
    plots = estimate_plots(out / "plots", est, dm, history)
    if mlf is not None:
        for path in (metrics_path, info_path, pred_path):
            if path is not None:
                mlf.experiment.log_artifact(mlf.run_id, str(path))
        for path in plots:
            mlf.experiment.log_artifact(mlf.run_id, str(path), "plots")
        print(f"[uloc] MLflow run {mlf.run_id} in {mlf._tracking_uri} (experiment {mlf._experiment_name})")
    return metrics


def finish_run(cfg, est: Estimates, dm, tags: dict[str, str], extra: dict[str, float] | None = None) -> dict:
    """:func:`finish` for estimates made outside Lightning (baselines, fusion, smoothing), in an
    MLflow run of their own tagged ``tags``, with the config as its parameters."""
    loggers = build_loggers(cfg, tags)
    with run_state(cfg, loggers):
        log_params(loggers, cfg)
        metrics = finish(cfg, est, dm, loggers, extra)
        for lg in loggers:
            lg.finalize("success")
    return metrics

"""``aggregate`` and ``report``: seed averages and the results table from the MLflow store."""

from __future__ import annotations

from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from uloc.errors import ULocError
from uloc.evaluation.aggregate import GROUP_TAGS, aggregate

#: config key of each tag filter (``model``/``data`` are config groups, so the filters are named apart)
FILTER_KEYS = {"model": "model_name", "data": "data_name", "label_source": "label_source", "tags": "tags",
               "ablation": "ablation"}


def _filters(cfg: DictConfig) -> dict:
    return {t: (None if cfg.get(FILTER_KEYS[t]) is None else str(cfg.get(FILTER_KEYS[t]))) for t in GROUP_TAGS}


def _seeds(cfg: DictConfig):
    seeds = cfg.get("seeds")
    if seeds is None:
        return None
    seeds = OmegaConf.to_container(seeds) if OmegaConf.is_list(seeds) else [seeds]
    try:
        return [int(s) for s in seeds]
    except (TypeError, ValueError):
        raise ULocError(f"seeds={seeds}: expected a list of integers, e.g. seeds=[0,1,2]") from None


def aggregate_task(cfg: DictConfig):
    """Mean ± std over the seeds of the matching runs; a parent run with the seeds as children."""
    summary, runs = aggregate(str(cfg.tracking_uri), str(cfg.experiment_name), _filters(cfg),
                              Path(str(cfg.paths.output_dir)), _seeds(cfg),
                              title=" ".join(f"{k}={v}" for k, v in _filters(cfg).items() if v) or "all runs")
    return {}, {"summary": summary, "runs": runs}


def report_task(cfg: DictConfig):
    """The paper's results table (rows: test sequences; columns: models, mean ± std over seeds),
    with frame-G and coverage tables where the runs have them, as Markdown and CSV."""
    summary, runs = aggregate(str(cfg.tracking_uri), str(cfg.experiment_name), _filters(cfg),
                              Path(str(cfg.paths.output_dir)), _seeds(cfg), title=f"Results ({cfg.data_name or 'all data'})",
                              parent=False, stem="report")
    return {}, {"summary": summary, "runs": runs}

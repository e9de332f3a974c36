"""``aggregate`` and ``report``: seed averages and the results table from the MLflow store."""

from __future__ import annotations

from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from uloc.errors import ULocError
from uloc.evaluation.aggregate import GROUP_TAGS, aggregate, aggregate_files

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


def _files(cfg: DictConfig) -> list[str] | None:
    files = cfg.get("files")
    if files is None:
        return None
    files = OmegaConf.to_container(files) if OmegaConf.is_list(files) else [files]
    if not files or not all(isinstance(f, str) and f for f in files):
        raise ULocError(f"files={files}: expected a path or glob of result files, or a list of them, "
                        "e.g. files='results/2026-12-14/mcd_bilstm_2ep_seed*.json'")
    return files


def _merge(cfg: DictConfig) -> dict | None:
    merge = cfg.get("merge")
    if merge is None:
        return None
    if not OmegaConf.is_dict(merge):
        raise ULocError(f"merge={merge}: expected a mapping of a new column name to result-file groups, "
                        "e.g. merge='{ronet_mamba_steps: [ronet_mamba_150ep, ronet_mamba_60ep]}'")
    return {str(k): (OmegaConf.to_container(v) if OmegaConf.is_list(v) else v) for k, v in merge.items()}


def _experiments(cfg: DictConfig) -> str | list[str]:
    """``experiment_name``: one MLflow experiment, or a list of them (e.g. the recipes' own)."""
    value = cfg.experiment_name
    if OmegaConf.is_list(value):
        names = [str(v) for v in value]
        if not names:
            raise ULocError("experiment_name=[]: name at least one MLflow experiment")
        return names
    return str(value)


def aggregate_task(cfg: DictConfig):
    """Mean ± std over the seeds of the matching runs; a parent run with the seeds as children.
    With ``files=``: over those committed result files instead of the store's runs."""
    files = _files(cfg)
    if files is not None:
        used = [f"{key}={cfg.get(key)}" for key in FILTER_KEYS.values() if cfg.get(key) is not None]
        if used:
            raise ULocError(f"{used[0]}: a filter of the store's runs; with files= the files are the selection")
        summary = aggregate_files(files, Path(str(cfg.paths.output_dir)), _seeds(cfg), merge=_merge(cfg))
        return {}, {"summary": summary, "runs": []}
    if cfg.get("merge") is not None:
        raise ULocError("merge=: joins groups of result files, so it needs files=")
    summary, runs = aggregate(str(cfg.tracking_uri), _experiments(cfg), _filters(cfg),
                              Path(str(cfg.paths.output_dir)), _seeds(cfg),
                              title=" ".join(f"{k}={v}" for k, v in _filters(cfg).items() if v) or "all runs")
    return {}, {"summary": summary, "runs": runs}


def report_task(cfg: DictConfig):
    """The paper's results table (rows: test sequences; columns: models, mean ± std over seeds),
    with frame-G and coverage tables where the runs have them, as Markdown and CSV."""
    summary, runs = aggregate(str(cfg.tracking_uri), _experiments(cfg), _filters(cfg),
                              Path(str(cfg.paths.output_dir)), _seeds(cfg), title=f"Results ({cfg.data_name or 'all data'})",
                              parent=False, stem="report")
    return {}, {"summary": summary, "runs": runs}

"""``smooth``: a checkpoint's window estimates through a causal constant-velocity filter.

    python -m uloc smooth ckpt_path=<fit run>/checkpoints/best-<epoch>.ckpt [ratio=<1/s³>]

The model runs on the validation split and on the test sequences of its stored data config;
the filter's one parameter (:mod:`uloc.evaluation.smoothing`) is the ratio of the grid with the
lowest validation RMSE (or ``ratio=`` as given), never chosen on the test sequences. Where no
ratio beats the unfiltered estimates on validation, the estimates are left as they are. The
test is scored and logged as ``fit`` scores it, as a run tagged ``model=<model>+cv``, so
``report`` and ``aggregate`` put it beside the model's own runs. A Gaussian head's σ is not
carried through the filter: the run's ``predictions.csv`` holds positions only.
"""

from __future__ import annotations

import numpy as np
import torch
from omegaconf import DictConfig, open_dict

from uloc.errors import ULocError
from uloc.evaluation import scoring
from uloc.evaluation.estimates import Estimates
from uloc.evaluation.scoring import UNIT_SCALE
from uloc.evaluation.smoothing import RATIO_GRID, choose_ratio, filter_windows
from uloc.tasks import builders, reporting, resources, tracking
from uloc.tasks.predict import _batch
from uloc.tasks.test import check_dims, data_config, load_module
from uloc.utils import positive


def _estimates(model, dm, role: str, batch_size: int):
    """(t, sequence ids, estimates, labels, window ends) of ``role``'s windows, at their last step."""
    split = dm.splits[role]
    ends = split.starts + dm.seq_len - 1
    with torch.no_grad():
        pred, _ = _batch(model, torch.from_numpy(split.x).float(), split.starts, dm.seq_len, batch_size)
    return split.t[ends], split.seq_ids, pred.astype(np.float64), split.y[ends], ends


def _from_checkpoint(cfg: DictConfig, ckpt: dict) -> None:
    """``seed`` and ``experiment_name`` left null: the checkpoint's run's (so that the smoothed
    run is averaged over seeds and sits in the same MLflow experiment)."""
    stored = ckpt.get("uloc_config") or {}
    with open_dict(cfg):
        if cfg.get("seed") is None:
            cfg.seed = int(stored.get("seed", 0))
        if cfg.get("experiment_name") is None:
            cfg.experiment_name = str(stored.get("experiment_name", "uloc"))


def smooth(cfg: DictConfig) -> tuple[dict[str, float], dict]:
    resources.quiet_known_warnings()
    resources.set_threads()
    ckpt, model = load_module(cfg.ckpt_path)
    model.eval()
    _from_checkpoint(cfg, ckpt)
    gap = positive(cfg.gap, "gap", "must be a positive number of seconds")
    ratio = positive(cfg.ratio, "ratio", "must be a positive number (1/s³), or null to choose it on validation",
                            optional=True)
    dm = builders.build_datamodule(data_config(cfg, ckpt))
    dm.set_scaler(model.scaler_state())
    dm.setup("fit")
    check_dims(cfg.ckpt_path, model, dm)
    if len(dm.splits["val"].starts) == 0:
        raise ULocError(f"data {dm.name}: the validation split has no windows, and smooth chooses its ratio there")
    scale = UNIT_SCALE[dm.unit]

    def score(pred, target):
        return scoring.rmse(dm.midpoints(pred) - dm.midpoints(target)) * scale

    t, seq, pred, target, _ = _estimates(model, dm, "val", int(cfg.batch_size))
    best, scores = choose_ratio(t, seq, pred, target, score, RATIO_GRID if ratio is None else (ratio,), gap)
    if ratio is not None:
        best = ratio  # as given, even where validation prefers the raw estimates
    unit = dm.unit
    print(f"[uloc] validation RMSE ({len(t):,} windows): unfiltered {scores[None]:.3f} {unit}, "
          + (f"filtered with ratio {best:.4g}/s³ {scores[best]:.3f} {unit}" if best is not None
             else f"no ratio of {RATIO_GRID[0]:g}..{RATIO_GRID[-1]:g}/s³ beats it: estimates left unfiltered"),
          flush=True)

    t, seq, pred, target, ends = _estimates(model, dm, "test", int(cfg.batch_size))
    raw = {f"smooth/test_unfiltered/{name}": score(pred[seq == i], target[seq == i])
           for i, name in enumerate(dm.splits["test"].names) if (seq == i).any()}
    raw["smooth/test_unfiltered"] = score(pred, target)
    if best is not None:
        pred = filter_windows(t, seq, pred, best, gap)
    extra = {"smooth/applied": float(best is not None), "smooth/val_unfiltered": scores[None],
             "smooth/val": scores[best], **raw}
    if best is not None:
        extra["smooth/ratio"] = best
    base = str(model.hparams.get("name") or type(model.net).__name__)
    name = f"{base}+cv"
    print(f"[uloc] test RMSE unfiltered: {raw['smooth/test_unfiltered']:.3f} {unit} (the filtered table follows)")
    est = Estimates.of_split(name, dm, pred, ends)
    metrics = reporting.finish_run(cfg, est, dm, tracking.run_tags(cfg, dm, name), extra)
    return metrics, {"datamodule": dm, "model": model, "estimates": est, "scores": scores}

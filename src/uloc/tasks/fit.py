"""``fit``: train a model, then test its best checkpoint."""

from __future__ import annotations

import logging

import lightning as L
from lightning.pytorch.callbacks import ModelCheckpoint
from omegaconf import DictConfig

from uloc.callbacks.collect import WindowCollector
from uloc.checkpoint import load_checkpoint
from uloc.errors import ULocError
from uloc.evaluation.estimates import Estimates
from uloc.evaluation.scoring import metric_key
from uloc.tasks import builders, reporting, resources, tracking

log = logging.getLogger("uloc")


def fit(cfg: DictConfig) -> tuple[dict[str, float], dict]:
    """Train ``cfg.model`` on ``cfg.data``; test the best checkpoint; return (metrics, objects)."""
    resources.quiet_known_warnings()
    resources.set_threads()
    L.seed_everything(int(cfg.seed), workers=True, verbose=False)
    dm = builders.build_datamodule(cfg.data)
    dm.shuffle_seed = int(cfg.seed)
    dm.setup("fit")
    model = builders.build_module(cfg.model, dm)
    model.uloc_config = builders.plain(cfg, resolve=False)
    name = str(cfg.model.get("name", type(model.net).__name__))
    reporting.describe_model(model, name)
    for role in ("train", "val", "test") if tracking.is_global_zero() else ():
        split = dm.splits[role]
        print(f"[uloc] {role}: {len(split.starts):,} windows from {len(split.names)} sequences", flush=True)

    monitor = metric_key("val", dm.unit)
    callbacks = [*builders.build_callbacks(cfg, monitor), WindowCollector()]
    ckpt_path = cfg.get("ckpt_path")
    run_id = None
    if ckpt_path:
        # refuse an unsafe or corrupt file before Lightning opens it; continue its MLflow run
        run_id = load_checkpoint(ckpt_path).get("uloc_mlflow_run_id")
        print(f"[uloc] resuming from {ckpt_path}", flush=True)
    loggers = builders.build_loggers(cfg, tracking.run_tags(cfg, dm, name), run_id=run_id)
    trainer = builders.build_trainer(cfg, callbacks, loggers)
    with tracking.run_state(cfg, loggers):
        tracking.log_params(loggers, cfg)
        mlf = tracking.mlflow_logger(loggers)
        model.mlflow_run_id = mlf.run_id if mlf is not None else None
        trainer.fit(model, datamodule=dm, ckpt_path=ckpt_path, weights_only=True)
        return _test_best(cfg, model, dm, trainer, callbacks, loggers)


def test_model(cfg, model, dm, trainer, loggers) -> dict:
    """Run ``trainer.test`` (its callbacks hold a :class:`WindowCollector`), then score, write
    and log the model's test estimates like any estimator's."""
    trainer.test(model, datamodule=dm, verbose=False)
    collector = next(cb for cb in trainer.callbacks if isinstance(cb, WindowCollector))
    rows = collector.rows
    name = str(model.hparams.get("name") or type(model.net).__name__)
    if not rows:
        raise ULocError(f"data {dm.name}: no test windows to score")
    est = Estimates.of_split(name, dm, rows["pred"], rows["end"], rows.get("var"))
    return reporting.finish(cfg, est, dm, loggers)


def _test_best(cfg, model, dm, trainer, callbacks, loggers):
    """Test the best checkpoint (else the final weights), write and log the results."""
    metrics = {k: float(v) for k, v in trainer.callback_metrics.items() if v.numel() == 1}
    objects = {"datamodule": dm, "model": model, "trainer": trainer, "loggers": loggers}
    if not cfg.get("test_after_fit", True):
        return metrics, objects
    best = next((cb.best_model_path for cb in callbacks if isinstance(cb, ModelCheckpoint) and cb.monitor), "")
    if best:
        ckpt = load_checkpoint(best)
        model.load_state_dict(ckpt["state_dict"])
        message = f"[uloc] testing the best checkpoint {best}"
    else:
        message = "[uloc] no checkpoint callback: testing the final weights"
    if tracking.is_global_zero():
        print(message, flush=True)
    metrics.update(test_model(cfg, model, dm, trainer, loggers))
    mlf = tracking.mlflow_logger(loggers)
    if mlf is not None and best:
        mlf.experiment.log_artifact(mlf.run_id, best, "checkpoints")
    objects["best_checkpoint"] = best
    return metrics, objects

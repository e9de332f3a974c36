"""``fit``: train a model, then test its best checkpoint."""

from __future__ import annotations

import logging

import lightning as L
from lightning.pytorch.callbacks import ModelCheckpoint
from omegaconf import DictConfig

from uloc.checkpoint import load_checkpoint
from uloc.models.module import metric_key
from uloc.tasks import common

log = logging.getLogger("uloc")


def fit(cfg: DictConfig) -> tuple[dict[str, float], dict]:
    """Train ``cfg.model`` on ``cfg.data``; test the best checkpoint; return (metrics, objects)."""
    common.quiet_known_warnings()
    common.set_threads()
    L.seed_everything(int(cfg.seed), workers=True, verbose=False)
    dm = common.build_datamodule(cfg.data)
    dm.shuffle_seed = int(cfg.seed)
    dm.setup("fit")
    model = common.build_module(cfg.model, dm)
    model.uloc_config = common.plain(cfg, resolve=False)
    name = str(cfg.model.get("name", type(model.net).__name__))
    common.describe_model(model, name)
    for role in ("train", "val", "test") if common.is_global_zero() else ():
        split = dm.splits[role]
        print(f"[uloc] {role}: {len(split.starts):,} windows from {len(split.names)} sequences", flush=True)

    monitor = metric_key("val", dm.unit)
    callbacks = common.build_callbacks(cfg, monitor)
    ckpt_path = cfg.get("ckpt_path")
    run_id = None
    if ckpt_path:
        # refuse an unsafe or corrupt file before Lightning opens it; continue its MLflow run
        run_id = load_checkpoint(ckpt_path).get("uloc_mlflow_run_id")
        print(f"[uloc] resuming from {ckpt_path}", flush=True)
    loggers = common.build_loggers(cfg, common.run_tags(cfg, dm, name), run_id=run_id)
    trainer = common.build_trainer(cfg, callbacks, loggers)
    with common.run_state(cfg, loggers):
        common.log_params(loggers, cfg)
        mlf = common.mlflow_logger(loggers)
        model.mlflow_run_id = mlf.run_id if mlf is not None else None
        trainer.fit(model, datamodule=dm, ckpt_path=ckpt_path, weights_only=True)
        return _test_best(cfg, model, dm, trainer, callbacks, loggers)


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
    if common.is_global_zero():
        print(message, flush=True)
    trainer.test(model, datamodule=dm, verbose=False)
    mlf = common.mlflow_logger(loggers)
    if mlf is not None and best:
        mlf.experiment.log_artifact(mlf.run_id, best, "checkpoints")
    metrics.update(common.finish_test(cfg, model, dm, loggers))
    objects["best_checkpoint"] = best
    return metrics, objects

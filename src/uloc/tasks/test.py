"""``test``: score a saved checkpoint on test sequences."""

from __future__ import annotations

import lightning as L
from omegaconf import DictConfig, OmegaConf

from uloc.callbacks.collect import WindowCollector
from uloc.checkpoint import load_checkpoint
from uloc.errors import ULocError
from uloc.models.module import UWBLocalizer
from uloc.tasks import builders, reporting, resources, tracking
from uloc.tasks.fit import test_model


def data_config(cfg: DictConfig, ckpt: dict) -> DictConfig:
    """The data config: ``cfg.data`` when given, else the one stored in the checkpoint,
    re-resolved against this run's ``paths`` (so ULOC_DATA_DIR applies), read from
    ``cfg.data_root`` where that is set."""
    if cfg.get("data") is not None:
        return cfg.data
    stored = ckpt.get("uloc_config") or {}
    if "data" not in stored:
        raise ULocError(f"ckpt_path {cfg.ckpt_path}: no data config stored, pass data=<name>")
    merged = OmegaConf.create({"paths": builders.plain(cfg.paths), "data": stored["data"]})
    if cfg.get("data_root"):
        merged.data.root = str(cfg.data_root)
    return merged.data


def load_module(path) -> tuple[dict, UWBLocalizer]:
    """(checkpoint dict, the model rebuilt from it with its weights and scaler)."""
    ckpt = load_checkpoint(path)
    try:
        model = UWBLocalizer(**ckpt["hyper_parameters"])
        model.load_state_dict(ckpt["state_dict"])
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        raise ULocError(f"ckpt_path {path}: cannot rebuild the model ({str(exc).splitlines()[0]})") from None
    return ckpt, model


def check_dims(path, model: UWBLocalizer, dm) -> None:
    """The checkpoint's model and the set-up data module agree on inputs and outputs."""
    if dm.input_dim != model.hparams.input_dim or dm.output_dim != model.hparams.output_dim:
        raise ULocError(
            f"ckpt_path {path}: model expects {model.hparams.input_dim} inputs/{model.hparams.output_dim} "
            f"outputs, data {dm.name} gives {dm.input_dim}/{dm.output_dim} (check data.tags / data.features)"
        )


def test(cfg: DictConfig) -> tuple[dict[str, float], dict]:
    resources.quiet_known_warnings()
    resources.set_threads()
    L.seed_everything(int(cfg.seed), workers=True, verbose=False)
    ckpt, model = load_module(cfg.ckpt_path)
    dm = builders.build_datamodule(data_config(cfg, ckpt))
    dm.set_scaler(model.scaler_state())
    dm.setup("test")
    check_dims(cfg.ckpt_path, model, dm)
    name = str(model.hparams.get("name") or type(model.net).__name__)
    reporting.describe_model(model, name)
    loggers = builders.build_loggers(cfg, tracking.run_tags(cfg, dm, name))
    trainer = builders.build_trainer(cfg, [WindowCollector()], loggers)
    with tracking.run_state(cfg, loggers):
        tracking.log_params(loggers, cfg)
        metrics = test_model(cfg, model, dm, trainer, loggers)
    return metrics, {"datamodule": dm, "model": model, "trainer": trainer, "loggers": loggers}

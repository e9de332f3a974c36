"""Objects a task builds from its config: data module, model, loggers, callbacks, trainer, each
type-checked against the constructor it configures, with one-line errors for bad options."""

from __future__ import annotations

import logging

import hydra
import lightning as L
from omegaconf import DictConfig, OmegaConf

from uloc.data.base import UWBDataModule
from uloc.errors import ULocError
from uloc.mlflow_store import artifact_location, prepare_mlflow_store
from uloc.models.module import UWBLocalizer
from uloc.utils import check_option_types

log = logging.getLogger("uloc")


def plain(cfg, resolve: bool = True):
    return OmegaConf.to_container(cfg, resolve=resolve, throw_on_missing=False)


def check_types(node: DictConfig, prefix: str) -> None:
    """Type-check a ``_target_`` config against its constructor's annotations."""
    target = node.get("_target_")
    if not target:
        return
    try:
        cls = hydra.utils.get_class(str(target))
    except Exception as exc:
        raise ULocError(f"{prefix}._target_ {target!r} cannot be imported: {exc}") from None
    options = plain(node)
    check_option_types(cls, options, prefix)
    # data modules pass shared options to UWBDataModule through **kwargs
    for base in cls.__mro__[1:]:
        if base.__module__.startswith("uloc."):
            check_option_types(base, options, prefix)


def build_datamodule(data_cfg: DictConfig) -> UWBDataModule:
    check_types(data_cfg, "data")
    try:
        dm = hydra.utils.instantiate(data_cfg, _convert_="all")
    except hydra.errors.InstantiationException as exc:
        cause = exc.__cause__
        if isinstance(cause, ULocError):
            raise cause from None
        raise ULocError(f"data ({data_cfg.get('_target_')}): {str(cause or exc).splitlines()[0]}") from None
    if not isinstance(dm, UWBDataModule):
        raise ULocError(f"data._target_ {data_cfg.get('_target_')} is not a uloc data module")
    return dm


def build_module(model_cfg: DictConfig, dm: UWBDataModule) -> UWBLocalizer:
    kwargs = plain(model_cfg)
    target = kwargs.pop("_target_", "uloc.models.module.UWBLocalizer")
    cls = hydra.utils.get_class(target)
    if not (isinstance(cls, type) and issubclass(cls, UWBLocalizer)):
        raise ULocError(f"model._target_ {target} is not a UWBLocalizer")
    check_option_types(cls, kwargs, "model")
    try:
        n_anchors = getattr(dm, "n_anchors", None)
        model = cls(input_dim=dm.input_dim, output_dim=dm.output_dim, num_tags=dm.num_tags,
                    pos_dim=dm.pos_dim, unit=dm.unit,
                    range_inputs=dm.num_tags * n_anchors if n_anchors else None, **kwargs)
    except (TypeError, ValueError) as exc:
        raise ULocError(f"model ({kwargs.get('name', target)}): {exc}") from None
    model.set_scaler(dm.scaler_state())
    return model


def build_loggers(cfg: DictConfig, tags: dict[str, str], run_id: str | None = None) -> list:
    if cfg.get("trainer") is not None:  # a bad trainer option fails before the store is created
        check_types(cfg.trainer, "trainer")
    loggers = []
    for name, lcfg in (cfg.get("logger") or {}).items():
        if lcfg is None or "_target_" not in lcfg:
            continue
        kwargs = {}
        if "MLFlowLogger" in str(lcfg._target_):
            if str(lcfg.get("tracking_uri") or "").startswith("sqlite:///"):
                try:  # separate runs started together on a new store: one creates it, the others wait
                    prepare_mlflow_store(lcfg, str(lcfg.experiment_name))
                except Exception as exc:  # the logger below reports a broken store in one line
                    log.debug("MLflow store not prepared: %s", exc)
            kwargs["tags"] = tags
            location = artifact_location(lcfg)
            if location:
                kwargs["artifact_location"] = location
            if run_id:
                kwargs["run_id"] = run_id  # a resumed fit continues its run
        try:
            loggers.append(hydra.utils.instantiate(lcfg, **kwargs))
        except hydra.errors.InstantiationException as exc:
            raise ULocError(f"logger.{name}: {str(exc.__cause__ or exc).splitlines()[0]}") from None
    return loggers


def build_callbacks(cfg: DictConfig, monitor: str) -> list:
    callbacks = []
    for name, ccfg in (cfg.get("callbacks") or {}).items():
        if ccfg is None or "_target_" not in ccfg:
            continue
        if "ProgressBar" in str(ccfg._target_) and not cfg.trainer.get("enable_progress_bar", True):
            continue  # trainer.enable_progress_bar=false turns the bar off, whatever its callback
        kwargs = {}
        if ccfg.get("monitor") == "auto":
            kwargs["monitor"] = monitor
        try:
            callbacks.append(hydra.utils.instantiate(ccfg, **kwargs))
        except hydra.errors.InstantiationException as exc:
            raise ULocError(f"callbacks.{name}: {str(exc.__cause__ or exc).splitlines()[0]}") from None
    return callbacks


def build_trainer(cfg: DictConfig, callbacks, loggers) -> L.Trainer:
    """The trainer; our data modules shard their loaders across DDP ranks themselves (unpadded
    for evaluation, so no test window counts twice), hence ``use_distributed_sampler=False``.
    Build it before touching a logger's run: it fixes this process's rank."""
    check_types(cfg.trainer, "trainer")
    try:
        trainer = hydra.utils.instantiate(cfg.trainer, callbacks=callbacks, logger=loggers or False,
                                          use_distributed_sampler=False)
    except hydra.errors.InstantiationException as exc:
        raise ULocError(f"trainer: {str(exc.__cause__ or exc).splitlines()[0]}") from None
    check_relaunch(trainer)
    return trainer


def check_relaunch(trainer: L.Trainer) -> None:
    """Refuse DDP that Lightning would start by re-running the command line inside a local
    multirun: each worker would re-run the whole sweep. (Under SLURM or torchrun the cluster
    starts the processes and nothing is re-run.)"""
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode
    from lightning.pytorch.strategies.launchers.subprocess_script import _SubprocessScriptLauncher

    strategy = trainer.strategy
    launcher = getattr(strategy, "launcher", None)
    env = getattr(strategy, "cluster_environment", None)
    if (isinstance(launcher, _SubprocessScriptLauncher) and env is not None
            and not env.creates_processes_externally and HydraConfig.initialized()
            and HydraConfig.get().mode == RunMode.MULTIRUN):
        raise ULocError("trainer=ddp in a local multirun (-m): Lightning starts DDP workers by re-running "
                        "the command line, which would re-run the sweep; run one DDP fit per command, "
                        "or sweep with hydra/launcher=slurm (one task per device)")

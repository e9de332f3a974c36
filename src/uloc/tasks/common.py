"""Building blocks shared by the tasks: data, model, loggers, trainer, outputs."""

from __future__ import annotations

import contextlib
import json
import logging
import math
import numbers
import os
import warnings
from pathlib import Path

import hydra
import lightning as L
import numpy as np
import pandas as pd
import threadpoolctl
import torch
from lightning.pytorch.loggers import MLFlowLogger
from omegaconf import DictConfig, OmegaConf

from uloc.data.base import UWBDataModule
from uloc.errors import ULocError
from uloc.models.module import UNIT_SCALE, UWBLocalizer, count_parameters
from uloc.utils import check_option_types

log = logging.getLogger("uloc")


def quiet_known_warnings() -> None:
    """Silence specific, understood warnings (never a blanket filter)."""
    # our windows live in memory and are gathered a batch at a time: workers would only add cost
    warnings.filterwarnings("ignore", message=r".*does not have many workers.*")
    warnings.filterwarnings("ignore", message=r".*Checkpoint directory .* exists and is not empty.*")
    # Lightning >= 2.5 on torch >= 2.10 warns about its own use of torch's pytree API
    warnings.filterwarnings("ignore", message=r".*isinstance\(treespec, LeafSpec\)` is deprecated.*")
    # trainer=ddp sets broadcast_buffers=False, which works on every torch we support (its
    # replacement forward_sync_buffers exists only in recent torch)
    warnings.filterwarnings("ignore", message=r".*`broadcast_buffers` is deprecated.*")
    # MLflow's SQLite store logs schema migrations at INFO on first use
    logging.getLogger("alembic").setLevel(logging.WARNING)
    root = logging.getLogger()
    if root.handlers:  # Hydra's console + file handlers: route Lightning's records through them
        for name in ("lightning", "lightning.pytorch", "lightning.fabric"):
            lg = logging.getLogger(name)
            lg.handlers.clear()
            lg.propagate = True
        for handler in root.handlers:
            if not any(isinstance(f, _DropTips) for f in handler.filters):
                handler.addFilter(_DropTips())


class _DropTips(logging.Filter):
    """Drop Lightning's advertising tips (e.g. for litlogger); keep every other record."""

    def filter(self, record: logging.LogRecord) -> bool:
        return "Tip:" not in str(record.msg)


def positive(value, key: str, what: str, optional: bool = False) -> float | None:
    """``value`` as a finite real number > 0 (Python's or numpy's ints and floats, not a bool),
    or a one-line ``<key>=<value>: <what>`` error; None passes through when ``optional``."""
    if value is None and optional:
        return None
    real = isinstance(value, numbers.Real) and not isinstance(value, bool | np.bool_)
    if not (real and math.isfinite(value) and value > 0):
        raise ULocError(f"{key}={value}: {what}")
    return float(value)


def read_predictions(path: str, what: str) -> pd.DataFrame:
    """A run's predictions.csv (``what``: the option that named it, for the error message)."""
    p = Path(path)
    if not p.is_file():
        raise ULocError(f"{what}={p}: file not found")
    try:
        frame = pd.read_csv(p)
    except Exception as exc:
        raise ULocError(f"{what}={p}: not a predictions CSV ({exc})") from None
    if not {"sequence", "t"} <= set(frame.columns) or not any(c.startswith("pred_pt") for c in frame.columns):
        raise ULocError(f"{what}={p}: expected the predictions.csv of fit/test/baseline (sequence, t, pred_pt...)")
    return frame


def output_dir(cfg: DictConfig) -> Path:
    out = Path(str(cfg.paths.output_dir))
    out.mkdir(parents=True, exist_ok=True)
    return out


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


def describe_model(model: UWBLocalizer, name: str) -> None:
    if not is_global_zero():
        return
    log.info("model %s: %s parameters", name, count_parameters(model.net))
    print(f"[uloc] model {name}: {model.num_parameters:,} parameters ({count_parameters(model.net)})", flush=True)


def write_predictions(path: Path, model: UWBLocalizer, dm: UWBDataModule) -> Path | None:
    """predictions.csv: one row per test window (its last step): sequence, t, predicted and
    labelled tag positions, and the predicted std per axis with a Gaussian head; unit metres."""
    pred = model.test_predictions
    if not pred:
        return None
    split = dm.splits["test"]
    names = np.asarray(split.names, dtype=object)
    frame = {"sequence": names[pred["seq"]], "t": split.t[pred["end"]]}
    frame.update(position_columns(dm, "pred", pred["pred"]))
    frame.update(position_columns(dm, "label", pred["target"]))
    if "var" in pred:
        frame.update(position_columns(dm, "std", np.sqrt(pred["var"])))
    pd.DataFrame(frame).to_csv(path, index=False, float_format="%.6f")
    return path


def position_columns(dm: UWBDataModule, prefix: str, values: np.ndarray) -> dict[str, np.ndarray]:
    """(N, num_tags * pos_dim) -> {``<prefix>_pt<tag><axis>``: (N,)}, the predictions files' columns."""
    values = values.reshape(len(values), dm.num_tags, dm.pos_dim)
    return {f"{prefix}_pt{tag}{ax}": values[:, k, j]
            for k, tag in enumerate(dm.tag_index) for j, ax in enumerate("xyz"[: dm.pos_dim])}


def read_positions(frame: pd.DataFrame, dm: UWBDataModule, prefix: str) -> np.ndarray:
    """The inverse of :func:`position_columns`: (N, num_tags * pos_dim) from a predictions file."""
    cols = list(position_columns(dm, prefix, np.zeros((0, dm.num_tags * dm.pos_dim))))
    missing = [c for c in cols if c not in frame.columns]
    if missing:
        raise ULocError(f"predictions file lacks {', '.join(missing)} (another data.tags?)")
    return frame[cols].to_numpy(np.float64)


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


def check_test_windows(frame: pd.DataFrame, dm: UWBDataModule, what: str, path) -> np.ndarray:
    """The test windows' last rows (N,) in the split's arrays, after checking that ``frame`` (a
    predictions.csv, option ``what``) has one row per test window of ``dm``, in order."""
    split = dm.splits["test"]
    ends = split.starts + dm.seq_len - 1
    names = np.asarray(split.names, dtype=object)[split.seq_ids]
    if len(frame) != len(ends) or not (frame.sequence.values == names).all() \
            or not np.allclose(frame.t.values, split.t[ends], atol=5e-4):
        raise ULocError(f"{what}={path}: its windows differ from data={dm.name}'s test windows "
                        "(the run used another data config)")
    return ends


#: table columns: (heading, metric key prefix)
COLUMNS = [("RMSE", "rmse"), ("RMSE_G", "rmse_G"), ("RMSE_G_xy", "rmse_G_xy"),
           ("uncov.", "frac_uncovered"), ("covered", "rmse_covered"), ("uncovered", "rmse_uncovered")]


def format_table(metrics: dict[str, float], names: list[str], counts: dict[str, int], unit: str) -> str:
    """Per-sequence table of the test metrics present (RMSE in ``unit``; ``uncov.`` a fraction)."""
    base = "rmse" if unit == "m" else f"rmse_{unit}"
    cols = [(h, base if k == "rmse" else k) for h, k in COLUMNS if f"test/{base if k == 'rmse' else k}" in metrics]
    width = max([len("overall"), *(len(n) for n in names)])
    head = f"{'sequence':<{width}}  {'windows':>8}" + "".join(f"  {h:>10}" for h, _ in cols)
    lines = [head, "-" * len(head)]
    for name in [*names, None]:
        if name is None:
            lines.append("-" * len(head))
        suffix = "" if name is None else f"/{name}"
        count = sum(counts.values()) if name is None else counts.get(name, 0)
        cells = "".join(f"  {metrics.get(f'test/{k}{suffix}', float('nan')):>10.3f}" for _, k in cols)
        lines.append(f"{name or 'overall':<{width}}  {count:>8}{cells}")
    return "\n".join(lines)


def format_uncertainty(metrics: dict[str, float], unit: str, prefix: str = "test/") -> str:
    """One line per uncertainty score of the Gaussian head (observed vs nominal coverage)."""
    m = {k[len(prefix):]: v for k, v in metrics.items() if k.startswith(prefix)}
    return (f"uncertainty (tag midpoint): NLL {m['nll']:.3f} nats (metres); inside the 1σ region "
            f"{100 * m['cover_1sigma']:.1f} % (nominal {100 * m['cover_1sigma_nominal']:.1f} %), 2σ "
            f"{100 * m['cover_2sigma']:.1f} % ({100 * m['cover_2sigma_nominal']:.1f} %), ±1σ per axis "
            f"{100 * m['cover_axis_1sigma']:.1f} % ({100 * m['cover_axis_1sigma_nominal']:.1f} %); "
            f"sharpness (RMS σ) {m['sharpness']:.3f} {unit}")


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


def make_plots(out: Path, model: UWBLocalizer, dm: UWBDataModule,
               history: dict[str, list[tuple[int, float]]]) -> list[Path]:
    """Trajectory, error-CDF and curve figures (``history``: :func:`metric_history`'s); a
    plotting problem is logged, never fatal."""
    from uloc.evaluation import plots

    pred = model.test_predictions
    if not pred:
        return []
    try:
        out.mkdir(parents=True, exist_ok=True)
        scale = UNIT_SCALE[dm.unit]
        label_mid, pred_mid = dm.midpoints(pred["target"]), dm.midpoints(pred["pred"])
        err = np.linalg.norm(pred_mid - label_mid, axis=1) * scale
        site = dm.site() if hasattr(dm, "site") else None
        to_g = dm.label_to_g(site) if site is not None else None
        names = dm.splits["test"].names
        paths = plots.trajectory_plots(out, names, pred["seq"], label_mid, err, site, to_g, dm.unit)
        paths.append(plots.error_cdf(out, names, pred["seq"], err, dm.unit, str(model.hparams.get("name", ""))))
        if "var" in pred:
            from uloc.evaluation.uncertainty import (
                midpoint_variance,
                reliability_curve,
                reliability_plot,
            )

            var = midpoint_variance(pred["var"], dm.num_tags, dm.pos_dim)
            curve = reliability_curve(pred_mid - label_mid, var)
            paths.append(reliability_plot(out / "reliability.png", {"Gaussian head": curve},
                                          f"{model.hparams.get('name', '')} on {dm.name}: calibration"))
        curve = plots.curves(out, history)
        if curve is not None:
            paths.append(curve)
        return paths
    except Exception as exc:  # figures are a convenience: never lose a run's results over them
        log.warning("plots skipped: %s: %s", type(exc).__name__, exc)
        return []


def finish_test(cfg, model: UWBLocalizer, dm: UWBDataModule, loggers, extra: dict | None = None) -> dict:
    """Print the table, write metrics.json, run.json and predictions.csv, log them to MLflow (on the
    global-zero process; DDP workers return the metrics, which hold every rank's windows)."""
    metrics = dict(model.test_results)
    if not is_global_zero():
        return metrics
    out = output_dir(cfg)
    scores = dm.extra_scores(model.test_predictions, scale=UNIT_SCALE[dm.unit])
    metrics.update(scores)
    if scores:
        for lg in loggers:
            lg.log_metrics(scores)
    metrics.update(extra or {})
    metrics_path = out / "metrics.json"
    metrics_path.write_text(json.dumps(metrics, indent=2, sort_keys=True) + "\n")
    pred_path = write_predictions(out / "predictions.csv", model, dm)
    print(f"\n[uloc] test RMSE ({dm.name}, last step of each window, "
          f"{'midpoint of the tags' if dm.num_tags > 1 else 'one tag'}, unit {dm.unit}):")
    print(format_table(metrics, model.test_names, model.test_counts, dm.unit))
    if "test/nll" in metrics:
        print(format_uncertainty(metrics, dm.unit))
    if "test/rmse_G" in metrics:
        print("RMSE_G: against the survey-grade truth in frame G (xy: horizontal only); uncov.: fraction of "
              f"test windows farther than {dm.coverage_radius:g} m from every training position")
    print(f"[uloc] metrics: {metrics_path}", flush=True)
    mlf = mlflow_logger(loggers)
    from uloc.tasks.record import write_run_info

    history = metric_history(mlf)
    info_path = write_run_info(out, cfg, mlf, history)
    plots = make_plots(out / "plots", model, dm, history)
    if mlf is not None:
        for path in (metrics_path, info_path, pred_path):
            if path is not None:
                mlf.experiment.log_artifact(mlf.run_id, str(path))
        for path in plots:
            mlf.experiment.log_artifact(mlf.run_id, str(path), "plots")
        print(f"[uloc] MLflow run {mlf.run_id} in {mlf._tracking_uri} (experiment {mlf._experiment_name})")
    return metrics


def finish_estimates(cfg, dm: UWBDataModule, predictions: dict[str, np.ndarray], name: str,
                     tags: dict[str, str], extra: dict[str, float]) -> dict:
    """Score window estimates made outside Lightning (baselines, fusion) as ``test`` scores a
    model: the per-sequence RMSE, then :func:`finish_test`'s files, table and MLflow run.
    ``predictions``: ``seq``, ``end``, ``pred``, ``target`` per test window (metres)."""
    from types import SimpleNamespace

    from uloc.metrics import GroupedRMSE
    from uloc.models.module import rmse_results

    split = dm.splits["test"]
    metric = GroupedRMSE(len(split.names))
    metric.update(torch.from_numpy(dm.midpoints(predictions["pred"])),
                  torch.from_numpy(dm.midpoints(predictions["target"])), torch.as_tensor(predictions["seq"]))
    results, counts = rmse_results(metric.compute(), split.names, dm.unit)
    runner = SimpleNamespace(test_results=results, test_predictions=predictions, test_names=list(split.names),
                             test_counts=counts, hparams={"name": name})
    loggers = build_loggers(cfg, tags)
    with run_state(cfg, loggers):
        log_params(loggers, cfg)
        for lg in loggers:
            lg.log_metrics({**results, **extra})
        metrics = finish_test(cfg, runner, dm, loggers, extra)
        for lg in loggers:
            lg.finalize("success")
    return metrics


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


def thread_budget() -> tuple[int | None, str]:
    """(torch threads for this job, why): ``ULOC_NUM_THREADS`` when set; under the joblib
    launcher the machine's cores shared among its ``n_jobs`` parallel jobs; under SLURM the
    job's ``SLURM_CPUS_PER_TASK``; else None (torch's default: all cores)."""
    n = os.environ.get("ULOC_NUM_THREADS")
    if n:
        if not n.isdigit() or int(n) < 1:
            raise ULocError(f"ULOC_NUM_THREADS={n!r}: expected a positive integer")
        return int(n), "ULOC_NUM_THREADS"
    from hydra.core.hydra_config import HydraConfig

    if HydraConfig.initialized():
        launcher = HydraConfig.get().get("launcher") or {}
        if "JoblibLauncher" in str(launcher.get("_target_", "")):
            cores = os.cpu_count() or 1
            jobs = int(launcher.get("n_jobs", -1))
            jobs = cores if jobs < 1 else jobs
            return max(1, cores // jobs), f"{cores} cores / {jobs} joblib jobs"
    if os.environ.get("SLURM_CPUS_PER_TASK", "").isdigit():
        return int(os.environ["SLURM_CPUS_PER_TASK"]), "SLURM_CPUS_PER_TASK"
    return None, "torch default"


def set_threads() -> None:
    """Apply :func:`thread_budget` to torch and to numpy/scipy's BLAS and OpenMP pools
    (threadpoolctl), so parallel jobs do not oversubscribe the cores: GO's solver, for one, runs
    in scipy, whose OpenBLAS otherwise starts a busy thread per core in every job."""
    n, why = thread_budget()
    if n is not None:
        torch.set_num_threads(n)
        threadpoolctl.threadpool_limits(n)
    log.info("torch threads: %d (%s)", torch.get_num_threads(), why)

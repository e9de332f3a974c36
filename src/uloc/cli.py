"""``python -m uloc <verb> [group=option ...] [key=value ...]``: a thin layer over Hydra.

Each verb is a plain task function composed with its packaged config (``configs/<verb>.yaml``).
User errors (:class:`uloc.errors.ULocError`) print one line and exit 1; ``ULOC_DEBUG=1`` shows
the traceback instead.
"""

from __future__ import annotations

import os
import sys
from importlib import resources

import hydra
from hydra.errors import HydraException
from omegaconf import DictConfig
from omegaconf.errors import OmegaConfBaseException

from uloc.errors import ULocError

VERBS = {
    "run": ("uloc.tasks.run", "run",
            "a recipe (learner, geometry, ...) as one estimator: run recipe=mcd_best seed=0"),
    "cv": ("uloc.tasks.cv", "cv",
           "a recipe cross-validated by sequence: cv recipe=mcd_best folds=loso seeds=[0,1,2]"),
    "fit": ("uloc.tasks.fit", "fit", "train a model, then test its best checkpoint"),
    "test": ("uloc.tasks.test", "test", "score a checkpoint: test ckpt_path=<file.ckpt>"),
    "baseline": ("uloc.tasks.baseline", "baseline",
                 "classical baseline: baseline method=go|multilateration anchors=surveyed|calibrated"),
    "predict": ("uloc.tasks.predict", "predict",
                "a checkpoint on a packed CSV: predict ckpt_path=<file.ckpt> input=<csv> [--stream]"),
    "export": ("uloc.tasks.export", "export",
               "a deployable model file: export ckpt_path=<file.ckpt> [format=export|torchscript]"),
    "fuse": ("uloc.tasks.fuse", "fuse",
             "learned + geometry per window: fuse learned=<predictions.csv> geometry=<predictions.csv>"),
    "smooth": ("uloc.tasks.smooth", "smooth",
               "a checkpoint's estimates through a causal filter tuned on validation: smooth ckpt_path=<file.ckpt>"),
    "check-data": ("uloc.tasks.check_data", "check_data",
                   "data quality report: range consistency, anchor ID swaps, coverage, visibility"),
    "perturb": ("uloc.tasks.perturb", "perturb",
                "a packed CSV with anchor and radio faults injected: perturb input=<csv> out=<csv> "
                "'faults=[{kind: dead, anchor: 3}]'"),
    "robustness": ("uloc.tasks.robustness", "robustness",
                   "a recipe under a grid of anchor faults (dead, bias, dropout, NLOS): robustness recipe=<name> "
                   "recipe.stages.learner.ckpt_path=<ckpt>"),
    "ingest": ("uloc.tasks.ingest", "ingest_task",
               "ROS bags -> packed CSV: ingest bag=<file|folder> poses=<pose file> out=<csv>"),
    "aggregate": ("uloc.tasks.aggregate", "aggregate_task",
                  "mean ± std over seeds from the MLflow store (aggregate model_name=mamba data_name=mcd) "
                  "or from result files (aggregate files='results/<date>/<name>_seed*.json')"),
    "record": ("uloc.tasks.record", "record",
               "a finished run folder as a result file: record run=<folder> out=results/<date>/<name>.json"),
    "report": ("uloc.tasks.aggregate", "report_task", "the results table from the MLflow store: report data_name=mcd"),
    "breakdown": ("uloc.tasks.breakdown", "breakdown",
                  "where a run's error comes from: RMSE per time segment of predictions=<predictions.csv>"),
}
GROUPS = ("recipe", "data", "model", "trainer", "callbacks", "logger", "experiment", "paths")


def config_dir():
    return resources.files("uloc") / "configs"


def group_options(group: str) -> list[str]:
    folder = config_dir() / group
    if not folder.is_dir():
        return []
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".yaml"))


def usage() -> str:
    lines = [
        "usage: python -m uloc <verb> [group=option ...] [key=value ...] [-m for a multirun sweep]",
        "",
        "verbs:",
    ]
    lines += [f"  {verb:<10} {doc}" for verb, (_, _, doc) in VERBS.items()]
    lines += ["", "config groups (group=option):"]
    for group in GROUPS:
        lines.append(f"  {group:<11} {', '.join(group_options(group))}")
    lines.append(f"  {'hydra/launcher':<11} basic, joblib, slurm (how a multirun's jobs run)")
    lines += [
        "",
        "examples:",
        "  python -m uloc run recipe=mcd_best seed=0          # the best MCD recipe: learner + GO",
        "  python -m uloc run -m recipe=mcd_best seed=0,1,2,3,4",
        "  python -m uloc fit model=bilstm data=mcd",
        "  python -m uloc fit model=gru data=sim trainer.max_epochs=3",
        "  python -m uloc fit -m model=gru,lstm seed=0,1,2",
        "  python -m uloc test ckpt_path=outputs/fit/<run>/checkpoints/last.ckpt",
        "  python -m uloc fit -m experiment=paper_mcd model=mamba seed=0,1,2,3,4   # + seed average",
        "  python -m uloc fit -m hydra/launcher=joblib seed=0,1,2,3,4             # seeds in parallel",
        "  python -m uloc fit trainer=ddp trainer.devices=4                       # DDP, 4 devices",
        "  python -m uloc report data_name=mcd",
        "  python -m uloc fit --cfg job        # print the composed config",
        "",
        "data root: ULOC_DATA_DIR (default ./data) or data.root=<folder>;",
        "MLflow store: MLFLOW_TRACKING_URI (default sqlite:///mlflow.db in the working directory).",
        "Hydra's own help: python -m uloc fit --help",
    ]
    return "\n".join(lines)


def fail(message: str, code: int = 1):
    print(f"uloc: error: {message}", file=sys.stderr, flush=True)
    sys.exit(code)


def check_group_choices(args: list[str]) -> None:
    """Reject ``group=unknown`` in one line, before Hydra prints its multi-line report."""
    if any(a.startswith(("hydra.searchpath", "+hydra.searchpath")) for a in args):
        return  # options may come from a user's config package
    for arg in args:
        key, sep, value = arg.partition("=")
        key = key.lstrip("+~")
        if not sep or key not in GROUPS or key == "paths":
            continue
        options = group_options(key)
        for choice in value.split(","):
            if choice and choice != "null" and choice not in options:
                fail(f"{key}={choice}: unknown {key} option (choose from: {', '.join(options)})", 2)


def _run_task(module: str, func: str, cfg: DictConfig):
    import importlib

    from uloc.tasks.record import note_code_version

    task = getattr(importlib.import_module(module), func)
    note_code_version()
    try:
        metrics, _ = task(cfg)
        return metrics.get("test/rmse")
    except ULocError as exc:
        if os.environ.get("ULOC_DEBUG"):
            raise
        fail(str(exc))


#: the verb of this process tree, for processes that re-run the command line without it
VERB_ENV = "ULOC_CLI_VERB"


def main(argv: list[str] | None = None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] not in VERBS and os.environ.get(VERB_ENV) in VERBS and "LOCAL_RANK" in os.environ:
        # a DDP worker started by Lightning: it re-runs ``python -m uloc`` with sys.argv, from
        # which the verb was removed for Hydra (see below), plus its own hydra.run.dir overrides
        argv = [os.environ[VERB_ENV], *argv]
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(usage())
        return
    verb, rest = argv[0], argv[1:]
    if verb not in VERBS:
        fail(f"unknown verb {verb!r} (choose from: {', '.join(VERBS)}); see python -m uloc --help", 2)
    if verb == "predict":  # the documented flag, as the Hydra override it stands for
        rest = ["stream=true" if a == "--stream" else a for a in rest]
    check_group_choices(rest)
    module, func, _ = VERBS[verb]
    # Hydra parses sys.argv[1:] as overrides: drop the verb, keep the program (Lightning's DDP
    # launcher re-runs sys.argv[0]) and tell re-run processes the verb through the environment
    sys.argv = [sys.argv[0] if sys.argv else "uloc", *rest]
    os.environ[VERB_ENV] = verb

    @hydra.main(version_base="1.3", config_path="configs", config_name=verb)
    def _entry(cfg: DictConfig):
        return _run_task(module, func, cfg)

    # let Hydra's composition errors reach us instead of its multi-line report
    os.environ.setdefault("HYDRA_FULL_ERROR", "1")
    try:
        _entry()
    except ValueError as exc:
        if not str(exc).startswith("Only one of --run"):  # Hydra's check of its own flags
            raise
        fail(f"{exc} (to see a sweep's config, drop -m: python -m uloc {verb} ... --cfg job)", 2)
    except (HydraException, OmegaConfBaseException) as exc:
        if os.environ.get("ULOC_DEBUG"):
            raise
        text = " ".join(str(exc).split())  # one line
        fail(f"bad config or override: {text[:400]}", 2)

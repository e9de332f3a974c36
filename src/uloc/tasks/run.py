"""``run``: a recipe, i.e. a chain of stages run as one estimator and scored once.

    python -m uloc run recipe=mcd_best seed=0 [hydra.run.dir=<dir>]
    python -m uloc run -m recipe=mcd_best seed=0,1,2,3,4

A recipe (``configs/recipe/<name>.yaml``) names its stages in order. Each stage is one of the
project's tasks (``fit``, ``test``, ``baseline``, ``fuse``, ``smooth``) composed from that task's
packaged config with the stage's ``overrides`` (then its ``extra``), the run's ``seed`` and the
recipe's MLflow experiment; ``inputs`` feeds an option of the stage from an earlier stage's
outputs (``<stage>``: its ``predictions.csv``; ``<stage>.checkpoint``: its best checkpoint). The
stage runs in ``<run dir>/<stage>/`` as an MLflow child run of the recipe's parent run; the
``final`` stage's ``metrics.json`` and ``predictions.csv`` are the recipe's, copied to
``<run dir>/`` and logged on the parent, which ``report`` and ``aggregate`` list under the
recipe's name (its stages stay out of their tables).

A stage whose folder already holds a finished run is reused, so rerunning the command with the
same ``hydra.run.dir`` resumes a recipe without re-training; a ``fit`` stage stopped mid-way
resumes from its ``checkpoints/last.ckpt``; ``+reuse.<stage>=<folder>`` takes a finished stage
from another run folder; ``recipe.stages.<stage>.ckpt_path=<file.ckpt>`` tests a trained learner
instead of fitting it.

``fold.*`` (set by ``cv``, :mod:`uloc.tasks.cv`) makes the run one fold of a cross-validation:
every stage trains on the fold's training sequences and is scored on its held-out ones;
``data_root=<folder>`` makes every stage read its data from that folder (``robustness``: perturbed
test files); ``within.*`` makes the run a part of a cv or robustness run in MLflow. The run
folder records the recipe's hash (``recipe.json``) and refuses to resume stages of another.
"""

from __future__ import annotations

import importlib
import json
import logging
import shlex
import shutil
import time
from pathlib import Path

from omegaconf import DictConfig, OmegaConf, open_dict

from uloc.errors import ULocError, read_json
from uloc.evaluation.cv import make_folds, recipe_hash
from uloc.mlflow_store import prepare_mlflow_store
from uloc.tasks import builders, reporting, resources, tracking

log = logging.getLogger("uloc")

#: the tasks a stage may run: (module, function)
STAGE_TASKS = {
    "fit": ("uloc.tasks.fit", "fit"),
    "test": ("uloc.tasks.test", "test"),
    "baseline": ("uloc.tasks.baseline", "baseline"),
    "fuse": ("uloc.tasks.fuse", "fuse"),
    "smooth": ("uloc.tasks.smooth", "smooth"),
}
STAGE_KEYS = {"task", "overrides", "extra", "inputs", "ckpt_path"}
#: what a finished stage folder holds
FINISHED = ("metrics.json", "predictions.csv")


def _strings(value, where: str) -> list[str]:
    if value is None:
        return []
    items = OmegaConf.to_container(value) if OmegaConf.is_list(value) else value
    if not isinstance(items, list) or not all(isinstance(v, str) for v in items):
        raise ULocError(f"{where}: expected a list of Hydra overrides (strings), got {items!r}")
    return items


def check_recipe(recipe) -> dict[str, dict]:
    """The recipe's stages in order as plain dicts, after one-line checks of its shape."""
    if recipe is None or not OmegaConf.is_dict(recipe):
        raise ULocError("recipe: choose one, e.g. recipe=mcd_best (python -m uloc --help lists them)")
    name = recipe.get("name")
    stages = recipe.get("stages")
    if not name or not OmegaConf.is_dict(stages) or not stages:
        raise ULocError(f"recipe {name or '?'}: needs a name and at least one stage under stages")
    out: dict[str, dict] = {}
    for stage, spec in stages.items():
        where = f"recipe.stages.{stage}"
        if not OmegaConf.is_dict(spec):
            raise ULocError(f"{where}: expected a mapping with task, overrides, inputs")
        unknown = sorted(set(spec.keys()) - STAGE_KEYS)
        if unknown:
            raise ULocError(f"{where}.{unknown[0]}: unknown stage key (choose from {', '.join(sorted(STAGE_KEYS))})")
        task = spec.get("task")
        if task not in STAGE_TASKS:
            raise ULocError(f"{where}.task={task}: choose from {', '.join(STAGE_TASKS)}")
        inputs = OmegaConf.to_container(spec.inputs) if OmegaConf.is_dict(spec.get("inputs")) else {}
        if spec.get("inputs") is not None and not OmegaConf.is_dict(spec.inputs):
            raise ULocError(f"{where}.inputs: expected a mapping of an option to an earlier stage")
        for option, ref in inputs.items():
            source = str(ref).removesuffix(".checkpoint")
            if source not in out:
                raise ULocError(f"{where}.inputs.{option}={ref}: not an earlier stage "
                                f"(earlier: {', '.join(out) or 'none'})")
        ckpt = spec.get("ckpt_path")
        if ckpt is not None and task != "fit":
            raise ULocError(f"{where}.ckpt_path: a learner loaded from a checkpoint replaces a fit stage, "
                            f"not a {task} stage")
        out[str(stage)] = {"task": task, "overrides": _strings(spec.get("overrides"), f"{where}.overrides"),
                           "extra": _strings(spec.get("extra"), f"{where}.extra"), "inputs": inputs,
                           "ckpt_path": None if ckpt is None else str(ckpt)}
    final = recipe.get("final") or list(out)[-1]
    if final not in out:
        raise ULocError(f"recipe.final={final}: not a stage of recipe {name} ({', '.join(out)})")
    return out


def _finished(folder: Path) -> bool:
    return all((folder / f).is_file() for f in FINISHED)


def _reuse(cfg: DictConfig, stages: dict) -> dict[str, Path]:
    given = OmegaConf.to_container(cfg.reuse) if OmegaConf.is_config(cfg.get("reuse")) else cfg.get("reuse") or {}
    if not isinstance(given, dict):
        raise ULocError(f"reuse={given}: expected a mapping of stage name to a finished run folder")
    out = {}
    for stage, folder in given.items():
        if stage not in stages:
            raise ULocError(f"reuse.{stage}: not a stage of this recipe ({', '.join(stages)})")
        path = Path(str(folder))
        if not _finished(path):
            raise ULocError(f"reuse.{stage}={path}: not a finished run folder (needs {' and '.join(FINISHED)})")
        out[stage] = path
    return out


def _best_checkpoint(folder: Path, stage: str) -> Path:
    best = sorted((folder / "checkpoints").glob("best-*.ckpt"))
    if len(best) != 1:
        raise ULocError(f"stage {stage} ({folder}): expected one best-*.ckpt in checkpoints/, found {len(best)}")
    return best[0]


def _compose(task: str, overrides: list[str]) -> DictConfig:
    """The stage's config: its task's packaged config with ``overrides``, as the CLI composes it."""
    from hydra import compose, initialize_config_module
    from hydra.core.global_hydra import GlobalHydra
    from hydra.errors import HydraException
    from omegaconf.errors import OmegaConfBaseException

    try:
        if GlobalHydra.instance().is_initialized():  # inside python -m uloc: Hydra's search path
            return compose(config_name=task, overrides=overrides)
        with initialize_config_module(config_module="uloc.configs", version_base="1.3"):
            return compose(config_name=task, overrides=overrides)
    except (HydraException, OmegaConfBaseException) as exc:
        raise ULocError(f"bad stage override for {task}: {' '.join(str(exc).split())[:400]}") from None


def _logger_choice(cfg: DictConfig) -> str:
    """The run's logger choice (mlflow | none), passed on to every stage."""
    from hydra.core.hydra_config import HydraConfig

    if HydraConfig.initialized():
        return str(HydraConfig.get().runtime.choices.get("logger", "mlflow"))
    return "mlflow" if (cfg.get("logger") or {}).get("mlflow") is not None else "none"


class ParentRun:
    """The recipe's MLflow parent run (no-op without an MLflow logger): created before the first
    stage, so each stage's run becomes its child; the final stage's metrics and files logged on it.
    ``cv`` and ``robustness`` hold one the same way over their parts' runs."""

    def __init__(self, cfg: DictConfig, experiment: str, tags: dict[str, str], run_name: str | None = None):
        self.client = self.run_id = None
        lcfg = (cfg.get("logger") or {}).get("mlflow")
        if lcfg is None or not tracking.is_global_zero():
            return
        import mlflow

        self.uri = str(lcfg.tracking_uri)
        try:
            prepare_mlflow_store(lcfg, experiment)
            self.client = mlflow.MlflowClient(self.uri)
            exp = self.client.get_experiment_by_name(experiment)
            run = self.client.create_run(exp.experiment_id, tags=tags,
                                         run_name=run_name or f"run-{tags['recipe']}-s{tags['seed']}")
        except Exception as exc:
            raise ULocError(f"MLflow store {self.uri}: {type(exc).__name__}: {str(exc).splitlines()[0]}") from None
        self.run_id = run.info.run_id
        self.experiment = experiment

    def log(self, metrics: dict, params: dict, tags: dict, files: list[Path]) -> None:
        if self.client is None:
            return
        from mlflow.entities import Metric, Param, RunTag

        now = int(time.time() * 1000)
        numbers = [Metric(k, float(v), now, 0) for k, v in metrics.items() if isinstance(v, (int, float))]
        for i in range(0, len(numbers), 500):  # MLflow's batch limit is 1000 metrics
            self.client.log_batch(self.run_id, metrics=numbers[i:i + 500])
        items = [Param(k, str(v)[:6000]) for k, v in params.items()]
        for i in range(0, len(items), 90):
            self.client.log_batch(self.run_id, params=items[i:i + 90])
        self.client.log_batch(self.run_id, tags=[RunTag(k, str(v)) for k, v in tags.items()])
        for path in files:
            self.client.log_artifact(self.run_id, str(path))

    def end(self, status: str) -> None:
        if self.client is not None:
            try:
                self.client.set_terminated(self.run_id, status)
            except Exception as exc:  # the store failing must not hide the run's own outcome
                log.warning("could not end the MLflow parent run: %s", exc)


def _stage_overrides(cfg, stage: str, spec: dict, folder: Path, run_dir: Path, outputs: dict[str, Path],
                     experiment: str) -> tuple[str, list[str]]:
    """(task, overrides) of one stage: its own, its extra, its inputs, then the run's seed,
    experiment, logger and the stage's folder."""
    task = spec["task"]
    own = own_overrides(spec, run_dir)
    root = cfg.get("data_root")
    if spec["ckpt_path"] is not None:  # a trained learner: test its checkpoint instead of fitting
        task, own = "test", [f"ckpt_path={spec['ckpt_path']}"] + ([f"data_root={root}"] if root else [])
    elif root:  # every stage reads this data folder (e.g. perturbed copies of the test files)
        own.append(f"data.root={root}")
    for option, ref in spec["inputs"].items():
        ref = str(ref)
        source = ref.removesuffix(".checkpoint")
        path = _best_checkpoint(outputs[source], source) if ref.endswith(".checkpoint") \
            else outputs[source] / "predictions.csv"
        own.append(f"{option}={path}")
    last = folder / "checkpoints" / "last.ckpt"
    if task == "fit" and last.is_file():
        own.append(f"ckpt_path={last}")
        print(f"[uloc] stage {stage}: resuming from {last}", flush=True)
    if task != "test":  # a tested checkpoint keeps the split stored with it (a fold's learner: the fold's)
        own += fold_overrides(cfg)
    own += [f"seed={int(cfg.seed)}", f"experiment_name={experiment}", f"logger={_logger_choice(cfg)}"]
    return task, own


def own_overrides(spec: dict, run_dir: Path) -> list[str]:
    """A stage's ``overrides`` then ``extra`` (a :func:`check_recipe` stage), ``{run_dir}`` replaced."""
    return [o.replace("{run_dir}", str(run_dir)) for o in spec["overrides"] + spec["extra"]]


def stage_data(spec: dict, run_dir: Path, output_dir: Path, extra: list[str] = ()) -> DictConfig:
    """The data config a stage composes with its own overrides (then ``extra``, e.g. a fold's
    split), for a recipe run in ``run_dir``."""
    return _compose(spec["task"], [*own_overrides(spec, run_dir), *extra, f"paths.output_dir={output_dir}"]).data


def current_fold(cfg) -> dict | None:
    """This run's fold (``{"index", "test", "train", "scheme"}``) when ``fold.index`` is set, else None."""
    node = cfg.get("fold")
    if node is None or node.get("index") is None:
        return None
    scheme = node.get("scheme")
    scheme = int(scheme) if isinstance(scheme, int) or str(scheme).isdigit() else str(scheme)
    folds = make_folds(scheme, [str(s) for s in node.get("sequences") or []])
    index = node.index
    if isinstance(index, bool) or not isinstance(index, int) or not 0 <= index < len(folds):
        raise ULocError(f"fold.index={index}: a fold from 0 to {len(folds) - 1}")
    return {"index": index, "scheme": scheme, **folds[index]}


def fold_overrides(cfg) -> list[str]:
    """The data split of this run's fold, as overrides of every stage (none outside a fold):
    validation stays the data config's own (the last part of each training sequence)."""
    fold = current_fold(cfg)
    if fold is None:
        return []
    return [f"data.train=[{','.join(fold['train'])}]", f"data.test=[{','.join(fold['test'])}]", "data.val=[]"]


def _claim(run_dir: Path, name: str, digest: str) -> None:
    """Mark ``run_dir`` as a run of the recipe with hash ``digest``; refuse one of another recipe."""
    path = run_dir / "recipe.json"
    if path.is_file():
        held = read_json(path, "recipe.json", "unreadable")
        held = held if isinstance(held, dict) else {}
        if held.get("hash") != digest:
            raise ULocError(f"{path}: this run folder holds stages of recipe {held.get('name', '?')} (hash "
                            f"{held.get('hash', '?')}), not of {name} as now resolved (hash {digest}): "
                            "choose another hydra.run.dir")
        return
    path.write_text(json.dumps({"name": name, "hash": digest}) + "\n")


def _stage_command(task: str, overrides: list[str]) -> str:
    """The command line that runs one stage on its own (less where its outputs go)."""
    return " ".join(["python -m uloc", task, *(shlex.quote(o) for o in overrides if not o.startswith("ckpt_path=")
                                               or task == "test")])


def run(cfg: DictConfig) -> tuple[dict[str, float], dict]:
    """Run ``cfg.recipe``'s stages in order; returns (the final stage's metrics, objects)."""
    resources.quiet_known_warnings()
    stages = check_recipe(cfg.get("recipe"))
    recipe = cfg.recipe
    name, final = str(recipe.name), str(recipe.get("final") or list(stages)[-1])
    experiment = str(cfg.get("experiment_name") or "uloc")
    reuse = _reuse(cfg, stages)
    run_dir = reporting.output_dir(cfg)
    digest = recipe_hash(builders.plain(recipe))
    _claim(run_dir, name, digest)
    from uloc.evaluation.aggregate import current_sweep_id

    tags = {"task": "run", "recipe": name, "model": name, "seed": str(cfg.seed), "recipe_hash": digest}
    sweep = current_sweep_id()
    if sweep:
        tags["sweep"] = sweep
    fold = current_fold(cfg)
    if fold is not None:
        tags["fold_test"] = ",".join(fold["test"])
    within = cfg.get("within") or {}
    if within.get("kind"):  # one part of a cv or robustness run: its child, out of report's tables
        tags.update({"uloc.part_of": f"{within.kind}:{within.get('id') or ''}", "uloc.part": str(within.get("label"))})
        if within.get("run_id"):
            tags["mlflow.parentRunId"] = str(within.run_id)
    parent = ParentRun(cfg, experiment, tags)
    outputs: dict[str, Path] = {}
    summary: dict[str, dict] = {}
    t0 = time.perf_counter()
    try:
        for stage, spec in stages.items():
            folder = run_dir / stage
            if stage in reuse or _finished(folder):
                outputs[stage] = reuse.get(stage, folder)
                print(f"[uloc] stage {stage}: reusing the finished run in {outputs[stage]}", flush=True)
                summary[stage] = {"reused": str(outputs[stage])}
                continue
            task, overrides = _stage_overrides(cfg, stage, spec, folder, run_dir, outputs, experiment)
            stage_cfg = _compose(task, [*overrides, f"paths.output_dir={folder}"])
            with open_dict(stage_cfg):
                stage_cfg.stage = {"name": stage, "recipe": name, "parent_run_id": parent.run_id,
                                   "command": _stage_command(task, overrides)}
            _write_stage_config(folder, stage_cfg, overrides)
            module, func = STAGE_TASKS[task]
            print(f"\n[uloc] recipe {name}, stage {stage}: {task} ({folder})", flush=True)
            started = time.perf_counter()
            getattr(importlib.import_module(module), func)(stage_cfg)
            outputs[stage] = folder
            summary[stage] = {"task": task, "seconds": round(time.perf_counter() - started, 1)}
        final_dir = outputs[final]
        metrics = json.loads((final_dir / "metrics.json").read_text())
        files = []
        for f in FINISHED:
            if final_dir != run_dir:
                shutil.copyfile(final_dir / f, run_dir / f)
            files.append(run_dir / f)
        info = _write_run_info(cfg, run_dir, name, stages, summary, outputs, parent, digest, fold)
        files.append(info)
        child_tags = _final_tags(final_dir)
        parent.log(metrics, _params(cfg), {**child_tags, "final_stage": final}, files)
        parent.end("FINISHED")
    except BaseException as exc:
        killed = isinstance(exc, (KeyboardInterrupt, SystemExit))
        parent.end("KILLED" if killed else "FAILED")
        raise
    _print_summary(recipe, name, stages, summary, metrics, time.perf_counter() - t0, parent)
    return metrics, {"outputs": outputs, "parent_run_id": parent.run_id}


def _write_stage_config(folder: Path, stage_cfg: DictConfig, overrides: list[str]) -> None:
    """The stage's config and overrides in ``<folder>/.hydra/``, where Hydra keeps a run's: what
    reads a run folder (a later stage naming its prior, ``record``) finds a stage's the same way."""
    hydra_dir = folder / ".hydra"
    hydra_dir.mkdir(parents=True, exist_ok=True)
    (hydra_dir / "config.yaml").write_text(OmegaConf.to_yaml(stage_cfg))
    (hydra_dir / "overrides.yaml").write_text(OmegaConf.to_yaml(OmegaConf.create(overrides)))


def _final_tags(folder: Path) -> dict[str, str]:
    """The data tags of the final stage's run (data, labels, tags, ablation), from its run.json's
    MLflow run; {} without one."""
    try:
        info = json.loads((folder / "run.json").read_text())
        ref = info.get("mlflow") or {}
        if not ref:
            return {}
        import mlflow

        run = mlflow.MlflowClient(ref["tracking_uri"]).get_run(ref["run_id"])
    except Exception as exc:  # tags are for filtering: never lose the run over them
        log.warning("recipe: no data tags from the final stage: %s", exc)
        return {}
    return {k: run.data.tags[k] for k in ("data", "label_source", "tags", "ablation") if k in run.data.tags}


def _params(cfg: DictConfig) -> dict[str, str]:
    return {k: v for k, v in tracking.flatten(builders.plain(cfg)).items() if not k.startswith(tracking.NOT_PARAMS)}


def _write_run_info(cfg, run_dir: Path, name: str, stages: dict, summary: dict, outputs: dict, parent,
                    digest: str, fold: dict | None) -> Path:
    """run.json of the recipe: record's fields (command, code, machine, ...) plus each stage's
    folder, task, seconds (or the folder it reused), the resolved recipe and its hash, and the
    fold of a cv."""
    from uloc.tasks.record import write_run_info

    path = write_run_info(run_dir, cfg)
    info = json.loads(path.read_text())
    if parent.run_id:
        info["mlflow"] = {"run_id": parent.run_id, "experiment": parent.experiment, "tracking_uri": parent.uri}
    info["recipe"] = {"name": name, "hash": digest, "config": builders.plain(cfg.recipe),
                      "stages": {s: {**summary.get(s, {}), "folder": str(outputs.get(s, ""))} for s in stages}}
    if fold is not None:
        info["fold"] = fold
    path.write_text(json.dumps(info, indent=1) + "\n")
    return path


def _print_summary(recipe, name: str, stages: dict, summary: dict, metrics: dict, seconds: float, parent) -> None:
    print(f"\n[uloc] recipe {name}: {len(stages)} stage(s) in {seconds / 60:.1f} min", flush=True)
    for stage, info in summary.items():
        what = f"reused {info['reused']}" if "reused" in info else f"{info['task']}, {info['seconds'] / 60:.1f} min"
        print(f"  {stage}: {what}")
    reference = OmegaConf.to_container(recipe.reference) if OmegaConf.is_dict(recipe.get("reference")) else {}
    keys = sorted(k for k in metrics if k.startswith(("test/rmse/", "test/rmse_cm/")))
    if keys:
        unit = "cm" if keys[0].startswith("test/rmse_cm/") else "m"
        cols = list(reference)
        print(f"\n{'sequence':<16} {'RMSE ' + unit:>9}" + "".join(f" {c:>12}" for c in cols))
        overall = keys[0].rsplit("/", 1)[0]  # test/rmse or test/rmse_cm: over every test window
        rows = [(key.split("/")[-1], key) for key in keys]
        if overall in metrics and any("overall" in reference[c] for c in cols):  # a reference of the
            # whole test split only (RoNet's paper figure): a row over every test window
            rows.append(("overall", overall))
        for seq, key in rows:
            ref = "".join(f" {reference[c].get(seq, float('nan')):>12.2f}" for c in cols)
            print(f"{seq:<16} {metrics[key]:>9.2f}{ref}")
    if parent.run_id:
        print(f"[uloc] MLflow parent run {parent.run_id} in {parent.uri} (experiment {parent.experiment})", flush=True)

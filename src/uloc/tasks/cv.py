"""``cv``: a recipe cross-validated by sequence, the same frozen recipe in every fold.

    python -m uloc cv recipe=mcd_best folds=loso seeds=[0,1,2]
    python -m uloc cv recipe=go folds=loso seeds=[0] launcher=basic
    python -m uloc cv recipe=mcd_best folds=4 seeds=[0] launcher=slurm hydra.launcher.partition=cpu

Each fold holds out whole sequences (``folds=loso``: one per fold, over every sequence of the
recipe's data, or ``sequences=[...]``; ``folds=<k>``: k contiguous groups) and runs the recipe
with ``run`` on the others: learner, range models and prior map see only the fold's training
sequences, validation is the last part of each of them (the data config's ``val_fraction``), and
the held-out ones are scored. The recipe is resolved once and written to
``<cv dir>/configs/recipe/frozen.yaml``; every fold runs that file, through Hydra's launchers
(``launcher=joblib``: folds in parallel on this machine; ``slurm``: a job array; ``basic``: one
after the other), in ``<cv dir>/folds/fold<i>_s<seed>/``. A fold whose run folder holds a finished
run is reused, so the same command with the same ``hydra.run.dir`` resumes a cv. Every fold's
``run.json`` must carry the frozen recipe's hash (:func:`uloc.evaluation.cv.recipe_hash`), else
the cv stops: folds of different recipes are never mixed.

Outputs in ``<cv dir>``: ``cv.md`` / ``cv.csv`` (per fold and seed: the held-out sequence, RMSE in
the data's metric and in frame G, the share of its windows off the training map and the RMSE on
and off it; then the mean over folds per seed and over seeds), and per seed a folder
``seed<s>/`` with ``metrics.json`` and ``run.json`` that ``record`` turns into a result file
(``test/<metric>/<sequence>`` from the fold that held the sequence out, ``test/rmse`` the mean over
the sequences) and ``aggregate files=...`` averages over seeds. One MLflow run (tag ``task=cv``)
is the parent of every fold's run.
"""

from __future__ import annotations

import json
import logging
import os
import shlex
import subprocess
import sys
import uuid
from pathlib import Path

import numpy as np
import pandas as pd
from omegaconf import DictConfig, OmegaConf

from uloc.errors import ULocError, read_json
from uloc.evaluation.cv import COLUMNS, cv_metrics, make_folds, recipe_hash
from uloc.tasks import builders, reporting, resources
from uloc.tasks.run import ParentRun, _logger_choice, check_recipe, stage_data

log = logging.getLogger("uloc")
LAUNCHERS = ("basic", "joblib", "slurm")


def _scheme(value):
    if isinstance(value, str) and value.isdigit():
        value = int(value)
    if value != "loso" and (isinstance(value, bool) or not isinstance(value, int)):
        raise ULocError(f"folds={value}: loso (leave one sequence out) or a number of folds, e.g. folds=4")
    return value


def _seeds(cfg) -> list[int]:
    seeds = cfg.get("seeds")
    seeds = OmegaConf.to_container(seeds) if OmegaConf.is_list(seeds) else [seeds]
    if not seeds or any(isinstance(s, bool) or not isinstance(s, int) for s in seeds) or len(set(seeds)) != len(seeds):
        raise ULocError(f"seeds={seeds}: a list of distinct integers, e.g. seeds=[0,1,2]")
    return seeds


def recipe_sequences(recipe, stages: dict, out: Path) -> list[str]:
    """Every sequence of the recipe's data that is present (train, val and test of its first
    stage's data config), in that order."""
    dm = builders.build_datamodule(stage_data(next(iter(stages.values())), out, out))
    dm.prepare_data()  # simulated data: generated here
    names = []
    for role in ("train", "val", "test"):
        names += [s.name for s in dm.load_sequences(role) if s.name not in names]
    return names


def _freeze(recipe, out: Path) -> str:
    """Write the resolved recipe as ``<out>/configs/recipe/frozen.yaml`` (what every fold runs)
    and return its hash; a cv folder holding another recipe's is refused."""
    plain = builders.plain(recipe)
    digest = recipe_hash(plain)
    path = out / "configs" / "recipe" / "frozen.yaml"
    if path.is_file():
        held = OmegaConf.to_container(OmegaConf.load(path))
        if recipe_hash(held) != digest:
            raise ULocError(f"{path}: this cv folder ran recipe {held.get('name')} (hash {recipe_hash(held)}), "
                            f"not {plain.get('name')} as now resolved (hash {digest}): choose another hydra.run.dir")
    else:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text("# @package recipe\n# frozen by cv: the resolved recipe every fold runs\n"
                        + OmegaConf.to_yaml(OmegaConf.create(plain)))
    return digest


def _launch(cfg, out: Path, name: str, digest: str, scheme, sequences: list[str], seeds: list[int],
            n_folds: int, cv_id: str, parent_id: str | None, launcher: str) -> None:
    """Run every (fold, seed) with ``python -m uloc run -m`` through the chosen launcher."""
    command = [sys.executable, "-m", "uloc", "run", "-m", f"hydra.searchpath=[file://{out / 'configs'}]",
               "recipe=frozen", f"seed={','.join(map(str, seeds))}", f"fold.scheme={scheme}",
               f"fold.sequences=[{','.join(sequences)}]", f"fold.index={','.join(map(str, range(n_folds)))}",
               "within.kind=cv", f"within.id={cv_id}", "within.label=fold${fold.index}",
               f"hydra.sweep.dir={out / 'folds'}", "hydra.sweep.subdir=fold${fold.index}_s${seed}",
               "~hydra.callbacks.aggregate_seeds", f"logger={_logger_choice(cfg)}",
               f"experiment_name={cfg.experiment_name}"]
    if parent_id:
        command.append(f"within.run_id={parent_id}")
    lcfg = (cfg.get("logger") or {}).get("mlflow")
    if lcfg is not None:
        command.append(f"logger.mlflow.tracking_uri={lcfg.tracking_uri}")
    if launcher != "basic":
        command.append(f"hydra/launcher={launcher}")
    n_jobs = cfg.get("n_jobs")
    if launcher == "joblib" and n_jobs is not None:
        if isinstance(n_jobs, bool) or not isinstance(n_jobs, int) or n_jobs < 1:
            raise ULocError(f"n_jobs={n_jobs}: the folds run at once, an integer >= 1, or null (one per core)")
        command.append(f"hydra.launcher.n_jobs={n_jobs}")
    command += [str(o) for o in cfg.get("launcher_overrides") or []]
    print(f"[uloc] cv {name} (hash {digest}): {n_folds} folds x {len(seeds)} seed(s), launcher {launcher}\n"
          f"  python {shlex.join(command[1:])}", flush=True)
    done = subprocess.run(command, env=dict(os.environ))
    if done.returncode != 0:
        raise ULocError(f"cv {name}: a fold run failed (exit {done.returncode}): see its output above and "
                        f"{out / 'folds'}/fold<i>_s<seed>/; the same command with hydra.run.dir={out} resumes")


def _gather(out: Path, digest: str, folds: list[dict], seeds: list[int]) -> pd.DataFrame:
    """One row per (seed, fold, held-out sequence) from the fold runs' metrics.json and run.json."""
    rows = []
    for seed in seeds:
        for i, fold in enumerate(folds):
            folder = out / "folds" / f"fold{i}_s{seed}"
            info = read_json(folder / "run.json", "run.json", "the fold did not finish")
            held = (info.get("recipe") or {}).get("hash")
            if held != digest:
                raise ULocError(f"{folder / 'run.json'}: recipe hash {held}, not the frozen recipe's {digest}: "
                                "folds of different recipes are not mixed")
            metrics = read_json(folder / "metrics.json", "metrics.json", "the fold did not finish")
            for seq in fold["test"]:
                row = {"seed": seed, "fold": i, "sequence": seq}
                for col in COLUMNS:
                    value = metrics.get(f"test/{col}/{seq}")
                    if value is not None:
                        row[col] = float(value)
                rows.append(row)
    return pd.DataFrame(rows)


def _seed_metrics(table: pd.DataFrame) -> dict[str, float]:
    """A seed's metrics: each sequence's from the fold that held it out, and the means over them."""
    per_sequence = {row["sequence"]: {c: row[c] for c in COLUMNS if c in row and pd.notna(row[c])}
                    for _, row in table.iterrows()}
    return {**cv_metrics(per_sequence), "cv/folds": float(table["fold"].nunique())}


def _markdown(table: pd.DataFrame, name: str, scheme, digest: str) -> str:
    cols = [c for c in COLUMNS if c in table and table[c].notna().any()]
    head = f"# cv {name}, folds={scheme}, recipe hash {digest}\n\n"
    lines = ["| seed | fold | held out | " + " | ".join(cols) + " |", "|---:|---:|---|" + "---:|" * len(cols)]

    def fmt(col, v):
        return "–" if pd.isna(v) else f"{100 * v:.0f} %" if col == "frac_uncovered" else f"{v:.2f}"

    for _, r in table.iterrows():
        lines.append(f"| {r['seed']} | {r['fold']} | {r['sequence']} | " + " | ".join(fmt(c, r.get(c)) for c in cols) + " |")
    means = table.groupby("seed")[cols].mean()
    for seed, r in means.iterrows():
        lines.append(f"| {seed} | mean | {len(table[table.seed == seed])} sequences | "
                     + " | ".join(fmt(c, r[c]) for c in cols) + " |")
    if len(means) > 1:
        m, s = means.mean(), means.std(ddof=1)
        lines.append(f"| {','.join(map(str, means.index))} | mean ± std over seeds | | "
                     + " | ".join("–" if pd.isna(m[c]) else f"{m[c]:.2f} ± {s[c]:.2f}" for c in cols) + " |")
    return head + "\n".join(lines) + "\n"


def _write_seed(out: Path, cfg, name: str, digest: str, scheme, sequences, seed: int, metrics: dict) -> Path:
    """``<out>/seed<s>/``: metrics.json and run.json in the form ``record`` reads."""
    from uloc.tasks.record import write_run_info

    folder = out / f"seed{seed}"
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "metrics.json").write_text(json.dumps(metrics, indent=1) + "\n")
    path = write_run_info(folder, cfg)
    info = json.loads(path.read_text())
    if info.get("command"):  # this seed alone, as a command
        parts = [p for p in shlex.split(info["command"]) if not p.startswith("seeds=")]
        info["command"] = shlex.join([*parts, f"seeds=[{seed}]"])
    frozen = OmegaConf.to_container(OmegaConf.load(out / "configs" / "recipe" / "frozen.yaml"))
    info["recipe"] = {"name": name, "hash": digest, "config": frozen}
    info["cv"] = {"folds": scheme, "sequences": sequences, "fold_runs": str(out / "folds")}
    info["seed"] = seed
    path.write_text(json.dumps(info, indent=1) + "\n")
    return folder


def cv(cfg: DictConfig):
    resources.quiet_known_warnings()
    stages = check_recipe(cfg.get("recipe"))
    name = str(cfg.recipe.name)
    scheme, seeds = _scheme(cfg.get("folds")), _seeds(cfg)
    launcher = str(cfg.get("launcher"))
    if launcher not in LAUNCHERS:
        raise ULocError(f"launcher={launcher}: choose from {', '.join(LAUNCHERS)}")
    out = reporting.output_dir(cfg)
    digest = _freeze(cfg.recipe, out)
    given = cfg.get("sequences")
    sequences = [str(s) for s in given] if given else recipe_sequences(cfg.recipe, stages, out)
    folds = make_folds(scheme, sequences)
    print(f"[uloc] cv {name}: {len(sequences)} sequences, {len(folds)} folds: "
          + "; ".join(",".join(f["test"]) for f in folds), flush=True)
    cv_id = uuid.uuid4().hex[:12]
    experiment = str(cfg.experiment_name)
    parent = ParentRun(cfg, experiment, {"task": "cv", "recipe": name, "model": f"cv:{name}", "recipe_hash": digest,
                                         "cv": cv_id, "folds": str(scheme), "seeds": ",".join(map(str, seeds))},
                       run_name=f"cv-{name}")
    try:
        _launch(cfg, out, name, digest, scheme, sequences, seeds, len(folds), cv_id, parent.run_id, launcher)
        table = _gather(out, digest, folds, seeds)
    except BaseException:
        parent.end("FAILED")
        raise
    table.to_csv(out / "cv.csv", index=False)
    (out / "cv.md").write_text(_markdown(table, name, scheme, digest))
    metrics: dict[str, float] = {}
    for seed in seeds:
        own = _seed_metrics(table[table.seed == seed])
        _write_seed(out, cfg, name, digest, scheme, sequences, seed, own)
        metrics.update({f"{k}/seed{seed}" if not k.startswith("cv/") else k: v for k, v in own.items()})
    per_seed = table.groupby("seed")["rmse" if "rmse" in table else "rmse_cm"].mean()
    metrics["cv/mean"] = float(per_seed.mean())
    parent.log({k: v for k, v in metrics.items() if np.isfinite(v)}, {}, {}, [out / "cv.md", out / "cv.csv"])
    parent.end("FINISHED")
    print("\n" + (out / "cv.md").read_text(), flush=True)
    print(f"[uloc] cv {name}: {out / 'cv.md'}; per seed seed<s>/ (record run={out}/seed<s> out=...)"
          + (f"; MLflow run {parent.run_id}" if parent.run_id else ""), flush=True)
    return {"cv/mean": metrics["cv/mean"]}, {"table": table, "out": out, "hash": digest}

"""``robustness``: a recipe scored on its test sequences under a grid of anchor and radio faults.

    python -m uloc robustness recipe=mcd_best_online recipe.stages.learner.ckpt_path=<learner.ckpt>
    python -m uloc robustness recipe=mcd_best_online +reuse.learner=<a run>/learner 'grid.bias=[1.0]'
    python -m uloc robustness recipe=mcd_best_gtsam fold.scheme=loso 'fold.sequences=[...]' fold.index=4 \
        +reuse.learner=<that fold's run>/learner

With ``fold.*`` (as for ``run``: one fold of a cross-validation by sequence) every stage trains on
the fold's training sequences and the faults go into its held-out ones, so a fault's effect is
measured on drives the recipe's design has not looked at.

Each scenario is a list of faults (:mod:`uloc.data.faults`) applied to every test sequence (the
same faults and seed for each; the training files are untouched): the clean run, every anchor dead
in turn for the whole sequence (``grid.dead``), a constant bias on each anchor in turn
(``grid.bias`` metres on ``grid.bias_anchors``), random dropout of every range (``grid.dropout``
rates), NLOS bursts (``grid.nlos`` bursts per minute, 2 s each, up to 5 m long), and any named
``scenarios``. A scenario's data is a copy of the data folder that links every file but the test
sequences' (``<out>/data/<scenario>/``); the recipe then runs on it with ``run`` (``data_root=``)
in ``<out>/runs/<scenario>/``. A learner stage that would be trained is trained once, in the clean
scenario, and its checkpoint tested in the others.

Outputs in ``<out>``: ``robustness.csv`` (per scenario, estimator and sequence: RMSE and its
ratio to the clean run; the estimators are the recipe and its learner stage alone),
``robustness.md`` (the table), ``robustness.png`` (RMSE against the fault's severity, per fault
kind and estimator), ``metrics.json`` and ``run.json`` for ``record``; one MLflow run (tag
``task=robustness``) with every scenario's run as its child. A scenario that fails is reported
as failed in the table (its one-line error), the others still run, and the task ends with an error
naming them.
"""

from __future__ import annotations

import json
import logging
import time
import uuid
from pathlib import Path

import numpy as np
import pandas as pd
from omegaconf import DictConfig, OmegaConf, open_dict

from uloc.data.faults import Fault, apply
from uloc.data.readers import read_mcd_csv, write_mcd_csv
from uloc.errors import ULocError
from uloc.tasks import builders, reporting, resources
from uloc.tasks.run import (
    ParentRun,
    _best_checkpoint,
    _compose,
    check_recipe,
    fold_overrides,
    run,
    stage_data,
)

log = logging.getLogger("uloc")
#: the label folders of an MCD-layout data folder whose test files get the faults
LABEL_FOLDERS = ("slamprior", "gndtruth")


def _anchors(value, n: int, what: str) -> list[int]:
    if value == "all":
        return list(range(n))
    items = OmegaConf.to_container(value) if OmegaConf.is_list(value) else value
    if not isinstance(items, list) or any(isinstance(a, bool) or not isinstance(a, int) or not 0 <= a < n for a in items):
        raise ULocError(f"{what}={items}: all, or a list of anchor indices 0..{n - 1}")
    return items


def _numbers(value, what: str) -> list[float]:
    items = OmegaConf.to_container(value) if OmegaConf.is_list(value) else value
    if not isinstance(items, list) or any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in items):
        raise ULocError(f"{what}={items}: a list of numbers, e.g. [0.1, 0.3]")
    return [float(v) for v in items]


def scenarios(grid, extra, n_anchors: int) -> list[dict]:
    """The scenarios, each ``{"name", "kind", "severity", "anchor", "faults"}``, clean first."""
    out = [{"name": "clean", "kind": "clean", "severity": 0.0, "anchor": None, "faults": []}]
    for a in _anchors(grid.get("dead", []), n_anchors, "grid.dead"):
        out.append({"name": f"dead_a{a}", "kind": "dead", "severity": float(a), "anchor": a,
                    "faults": [{"kind": "dead", "anchor": a}]})
    for a in _anchors(grid.get("bias_anchors", "all"), n_anchors, "grid.bias_anchors"):
        for m in _numbers(grid.get("bias", []), "grid.bias"):
            out.append({"name": f"bias_a{a}_{m:g}m", "kind": "bias", "severity": m, "anchor": a,
                        "faults": [{"kind": "bias", "anchor": a, "meters": m}]})
    for r in _numbers(grid.get("dropout", []), "grid.dropout"):
        out.append({"name": f"dropout_{r:g}", "kind": "dropout", "severity": r, "anchor": None,
                    "faults": [{"kind": "dropout", "rate": r}]})
    for r in _numbers(grid.get("nlos", []), "grid.nlos"):
        out.append({"name": f"nlos_{r:g}_per_min", "kind": "nlos", "severity": r, "anchor": None,
                    "faults": [{"kind": "nlos", "rate": r, "burst": 2.0, "meters": 5.0}]})
    for i, spec in enumerate(OmegaConf.to_container(extra) if OmegaConf.is_list(extra) else extra or []):
        if not isinstance(spec, dict) or not spec.get("name") or not isinstance(spec.get("faults"), list):
            raise ULocError(f"scenarios[{i}]: expected {{name: <name>, faults: [<fault>, ...]}}, got {spec!r}")
        out.append({"name": str(spec["name"]), "kind": "custom", "severity": float(i), "anchor": None,
                     "faults": spec["faults"]})
    names = [s["name"] for s in out]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ULocError(f"scenarios: {dup[0]} is named twice")
    for s in out:  # a bad fault stops the task before any run
        s["parsed"] = [Fault.parse(f, n_anchors, f"scenario {s['name']}") for f in s["faults"]]
    return out


def _test_files(recipe, stages: dict, out: Path, split: list[str] = ()):
    """(the data module of the recipe's final stage, its test sequences' names); ``split``: a
    fold's data split, as overrides."""
    final = stages[str(recipe.get("final") or list(stages)[-1])]
    dm = builders.build_datamodule(stage_data(final, out / "runs" / "clean", out, split))
    if not hasattr(dm, "label_dir"):
        raise ULocError(f"robustness: data {dm.name} is not in the MCD layout (packed CSVs with ranges per anchor)")
    dm.prepare_data()  # simulated data: generated here
    folder = dm.label_dir()
    names = [n for n in dm.names["test"] if (folder / f"{n}_packed.csv").is_file()]  # less absent optional ones
    if not names:
        raise ULocError(f"robustness: none of the test sequences {dm.names['test']} is in {folder}")
    return dm, names


def _faulty_copy(dm, names: list[str], scenario: dict, dest: Path, seed: int) -> Path:
    """``dest``: the data folder with links to every file but the test sequences', which carry the
    scenario's faults (the same seed for every file); returns the new data root."""
    src = dm.label_dir().parent  # <root>/<subdir>
    target = dest / src.name
    if (dest / ".complete").is_file():
        return dest
    target.mkdir(parents=True, exist_ok=True)
    for entry in src.iterdir():
        link = target / entry.name
        if entry.name in LABEL_FOLDERS and entry.is_dir():
            link.mkdir(exist_ok=True)
            for f in entry.iterdir():
                name = f.name.removesuffix("_packed.csv")
                out = link / f.name
                if out.exists() or out.is_symlink():
                    out.unlink()
                if f.name.endswith("_packed.csv") and name in names and scenario["parsed"]:
                    perturbed, _ = apply(read_mcd_csv(f, name=name), scenario["parsed"], seed)
                    write_mcd_csv(out, perturbed)
                else:
                    out.symlink_to(f.resolve())
        elif not link.exists():
            link.symlink_to(entry.resolve())
    (dest / ".complete").write_text(json.dumps(scenario["faults"]) + "\n")
    return dest


def _fit_stages(stages: dict) -> list[str]:
    return [s for s, spec in stages.items() if spec["task"] == "fit" and spec["ckpt_path"] is None]


def _scores(folder: Path) -> dict[str, float]:
    """The per-sequence RMSE of the run in ``folder`` (its metrics.json)."""
    metrics = json.loads((folder / "metrics.json").read_text())
    return {k: float(v) for k, v in metrics.items() if k.startswith(("test/rmse/", "test/rmse_cm/"))}


def _table(rows: list[dict]) -> pd.DataFrame:
    frame = pd.DataFrame(rows)
    if frame.empty:
        return frame
    clean = frame[frame.scenario == "clean"].set_index(["estimator", "sequence"])["rmse"]
    frame["ratio"] = [r / clean.get((e, q), np.nan) if np.isfinite(r) else np.nan
                      for r, e, q in zip(frame.rmse, frame.estimator, frame.sequence, strict=True)]
    return frame


def _markdown(frame: pd.DataFrame, failed: dict, name: str) -> str:
    lines = [f"# robustness of {name}", "",
             "RMSE per test sequence (m; the data's metric) and, last, the worst ratio to the clean run.", ""]
    seqs = list(dict.fromkeys(frame.sequence))
    for est in dict.fromkeys(frame.estimator):
        sub = frame[frame.estimator == est]
        lines += [f"## {est}", "", "| scenario | " + " | ".join(seqs) + " | worst × clean |",
                  "|---|" + "---:|" * (len(seqs) + 1)]
        for scen in dict.fromkeys(sub.scenario):
            rows = sub[sub.scenario == scen].set_index("sequence")
            cells = [f"{rows.rmse.get(q, np.nan):.2f}" for q in seqs]
            lines.append(f"| {scen} | " + " | ".join(cells) + f" | {rows.ratio.max():.2f} |")
        lines.append("")
    for scen, why in failed.items():
        lines.append(f"- **{scen} failed**: {why}")
    return "\n".join(lines) + "\n"


def _plot(frame: pd.DataFrame, path: Path, name: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    kinds = [k for k in ("dead", "bias", "dropout", "nlos") if (frame.kind == k).any()]
    if not kinds:
        return
    xlabel = {"dead": "dead anchor", "bias": "bias (m), every anchor in turn", "dropout": "dropout rate",
              "nlos": "NLOS bursts per minute"}
    fig, axes = plt.subplots(1, len(kinds), figsize=(4.2 * len(kinds), 3.4), squeeze=False)
    for ax, kind in zip(axes[0], kinds, strict=True):
        for est in dict.fromkeys(frame.estimator):
            sub = frame[(frame.estimator == est) & (frame.kind == kind)]
            per = sub.groupby("severity").rmse.mean()  # mean over sequences (and anchors for bias)
            line, = ax.plot(per.index, per.values, "o-", label=est)
            clean = frame[(frame.estimator == est) & (frame.kind == "clean")].rmse.mean()
            ax.axhline(clean, ls="--", color=line.get_color(), lw=0.8)
        ax.set_xlabel(xlabel[kind])
        ax.set_ylabel("RMSE (m), mean over sequences")
        ax.set_yscale("log")
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=8)
    fig.suptitle(f"{name} under faults (dashed: clean)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def robustness(cfg: DictConfig):
    resources.quiet_known_warnings()
    stages = check_recipe(cfg.get("recipe"))
    name = str(cfg.recipe.name)
    out = reporting.output_dir(cfg)
    split = fold_overrides(cfg)  # a cv fold's split (none without fold.index)
    dm, names = _test_files(cfg.recipe, stages, out, split)
    first = read_mcd_csv(dm.label_dir() / f"{names[0]}_packed.csv", name=names[0])
    grid = scenarios(cfg.grid, cfg.get("scenarios"), first.ranges.shape[2])
    fits = _fit_stages(stages)
    reuse = OmegaConf.to_container(cfg.reuse) if OmegaConf.is_config(cfg.get("reuse")) else {}
    learner = next((s for s, spec in stages.items() if spec["task"] in ("fit", "test")), None)
    print(f"[uloc] robustness {name}: {len(grid)} scenarios on {', '.join(names)}", flush=True)
    rid = uuid.uuid4().hex[:12]
    parent = ParentRun(cfg, str(cfg.experiment_name), {"task": "robustness", "recipe": name,
                                                       "model": f"robustness:{name}", "robustness": rid},
                       run_name=f"robustness-{name}")
    rows, failed = [], {}
    t0 = time.perf_counter()
    try:
        for i, scen in enumerate(grid):
            print(f"\n[uloc] robustness {name}: scenario {i + 1}/{len(grid)} {scen['name']} {scen['faults']}", flush=True)
            root = _faulty_copy(dm, names, scen, out / "data" / scen["name"], int(cfg.seed))
            folder = out / "runs" / scen["name"]
            overrides = [f"data_root={root}", f"seed={int(cfg.seed)}",
                         "within.kind=robustness", f"within.id={rid}", f"within.label={scen['name']}"]
            if parent.run_id:
                overrides.append(f"within.run_id={parent.run_id}")
            run_cfg = _run_config(cfg, overrides, folder, reuse if scen["name"] == "clean" else {})
            if scen["name"] != "clean":  # the clean run's (or the reused) learner, tested on the faulty files
                for stage in fits:
                    source = Path(str(reuse[stage])) if stage in reuse else out / "runs" / "clean" / stage
                    with open_dict(run_cfg):
                        run_cfg.recipe.stages[stage].ckpt_path = str(_best_checkpoint(source, stage))
            try:
                run(run_cfg)
            except Exception as exc:  # a faulty scenario's failure is a finding: reported, the others go on
                if scen["name"] == "clean":
                    raise
                why = str(exc) if isinstance(exc, ULocError) else f"{type(exc).__name__}: {' '.join(str(exc).split())[:300]}"
                failed[scen["name"]] = why
                print(f"[uloc] robustness: scenario {scen['name']} failed: {why}", flush=True)
                continue
            scored = {name: _scores(folder)}
            if learner is not None:
                src = Path(reuse[learner]) if learner in reuse and scen["name"] == "clean" else folder / learner
                scored[f"{learner} alone"] = _scores(src) if src.is_dir() else {}
            for est, metrics in scored.items():
                for key, value in metrics.items():
                    rows.append({"scenario": scen["name"], "kind": scen["kind"], "severity": scen["severity"],
                                 "anchor": scen["anchor"], "estimator": est, "sequence": key.split("/")[-1],
                                 "rmse": value})
    except BaseException:
        parent.end("FAILED")
        raise
    frame = _table(rows)
    frame.to_csv(out / "robustness.csv", index=False)
    (out / "robustness.md").write_text(_markdown(frame, failed, name))
    _plot(frame, out / "robustness.png", name)
    metrics = {f"test/rmse/{r.scenario}/{r.sequence}" + ("" if r.estimator == name else "/learner"): float(r.rmse)
               for r in frame.itertuples()}
    nonfinite = int(sum(not np.isfinite(v) for v in metrics.values()))
    metrics["robustness/scenarios"] = float(len(grid))
    metrics["robustness/failed"] = float(len(failed))
    metrics["robustness/nonfinite"] = float(nonfinite)
    (out / "metrics.json").write_text(json.dumps(metrics, indent=1) + "\n")
    from uloc.tasks.record import write_run_info

    info_path = write_run_info(out, cfg)
    info = json.loads(info_path.read_text())
    info["recipe"] = {"name": name, "config": builders.plain(cfg.recipe)}
    info["scenarios"] = [{k: v for k, v in s.items() if k != "parsed"} for s in grid]
    info_path.write_text(json.dumps(info, indent=1) + "\n")
    files = [out / "robustness.csv", out / "robustness.md"] + ([out / "robustness.png"] if (out / "robustness.png").is_file() else [])
    parent.log({k: v for k, v in metrics.items() if np.isfinite(v)}, {}, {}, files)
    parent.end("FINISHED")
    print("\n" + (out / "robustness.md").read_text(), flush=True)
    print(f"[uloc] robustness {name}: {len(grid)} scenarios in {(time.perf_counter() - t0) / 60:.1f} min; "
          f"{out / 'robustness.md'}, robustness.csv, robustness.png", flush=True)
    if failed:
        raise ULocError(f"robustness {name}: {len(failed)} scenario(s) failed: {', '.join(failed)} "
                        f"(the others are in {out / 'robustness.md'})")
    return {"robustness/failed": 0.0}, {"table": frame, "out": out}


def _run_config(cfg, overrides: list[str], folder: Path, reuse: dict) -> DictConfig:
    """``run``'s config for one scenario: this task's recipe (as resolved), logger, fold (the run
    applies its split to every stage) and ``reuse``."""
    run_cfg = _compose("run", [*overrides, f"paths.output_dir={folder}"])
    with open_dict(run_cfg):
        run_cfg.recipe = OmegaConf.create(builders.plain(cfg.recipe))
        run_cfg.fold = OmegaConf.create(builders.plain(cfg.fold))
        run_cfg.experiment_name = str(cfg.experiment_name)
        run_cfg.logger = OmegaConf.create(builders.plain(cfg.logger)) if cfg.get("logger") is not None else None
        run_cfg.reuse = OmegaConf.create(reuse)
    return run_cfg

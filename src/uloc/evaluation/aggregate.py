"""Seed averaging from the MLflow store: mean ± std over seeds per test metric, written as CSV and
Markdown and logged to an MLflow parent run whose children are the seeds' runs. The same table
from committed result files (``results/<date>/<name>.json``), for runs whose store is elsewhere.

Seed averaging lives outside one Trainer (a Lightning callback sees one run): a Hydra multirun
callback aggregates a sweep when it ends, and ``python -m uloc aggregate`` / ``report`` aggregate
whatever runs the store holds (some seeds run earlier, other launchers).
"""

from __future__ import annotations

import glob
import logging
import numbers
import os
import re
import uuid
from pathlib import Path

import mlflow
import numpy as np
import pandas as pd
from hydra.experimental.callback import Callback
from mlflow.entities import ViewType
from omegaconf import DictConfig

from uloc.errors import ULocError, read_json
from uloc.evaluation.cv import COLUMNS, cv_metrics, make_folds

log = logging.getLogger("uloc")

GROUP_TAGS = ("model", "data", "label_source", "tags", "ablation")
SWEEP_ENV = "ULOC_SWEEP_ID"
#: the sweep's id, written into the sweep directory when it starts, so that jobs find it whichever
#: launcher ran them (local processes, joblib workers, SLURM nodes sharing the file system)
SWEEP_FILE = ".uloc_sweep_id"


def current_sweep_id() -> str | None:
    """The id of the multirun this job belongs to (``ULOC_SWEEP_ID``, else the id file in
    Hydra's sweep directory), or None outside a sweep."""
    if os.environ.get(SWEEP_ENV):
        return os.environ[SWEEP_ENV]
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode

    if not HydraConfig.initialized() or HydraConfig.get().mode != RunMode.MULTIRUN:
        return None
    path = Path(str(HydraConfig.get().sweep.dir)) / SWEEP_FILE
    return path.read_text().strip() if path.is_file() else None


def find_runs(client: mlflow.MlflowClient, experiment: str | list[str], filters: dict[str, str | None],
              seeds: list[int] | None = None) -> list:
    """FINISHED ``fit``, ``baseline``, ``fuse`` and ``run`` (recipe) runs matching the tag filters,
    less a recipe's stages (tagged ``uloc.stage``: the recipe's own run stands for them) and the
    parts of a cross-validation or robustness run (``uloc.part_of``); per group
    and seed, the latest run."""
    names = [experiment] if isinstance(experiment, str) else list(experiment)
    ids = [e.experiment_id for e in map(client.get_experiment_by_name, names) if e is not None]
    if not ids:
        return []
    runs = []
    for task in ("fit", "baseline", "fuse", "run"):  # learned models, classical baselines, fusion, recipes
        clauses = [f"tags.task = '{task}'", "attributes.status = 'FINISHED'"]
        for key, value in filters.items():
            if value is not None:
                clauses.append(f"tags.{key} = '{value}'")
        runs += client.search_runs(ids, " and ".join(clauses), run_view_type=ViewType.ACTIVE_ONLY,
                                   order_by=["attributes.start_time DESC"], max_results=5000)
    runs.sort(key=lambda r: r.info.start_time, reverse=True)
    latest = {}
    for run in runs:
        if "uloc.stage" in run.data.tags or "uloc.part_of" in run.data.tags:
            continue  # a recipe's stage, or a part of a cv / robustness run: that run stands for it
        key = (*(run.data.tags.get(t, "") for t in GROUP_TAGS), run.data.tags.get("seed", ""))
        if key not in latest and (seeds is None or int(run.data.tags.get("seed", -1)) in seeds):
            latest[key] = run
    return list(latest.values())


def summarize(runs: list) -> pd.DataFrame:
    """Long table: group tags, metric, mean, std (over seeds, ddof=1), n, seeds."""
    rows = []
    for run in runs:
        for metric, value in run.data.metrics.items():
            if metric.startswith("test/"):
                rows.append({**{t: run.data.tags.get(t, "") for t in GROUP_TAGS}, "metric": metric,
                             "value": value, "seed": int(run.data.tags.get("seed", -1)), "run_id": run.info.run_id})
    if not rows:
        return pd.DataFrame(columns=[*GROUP_TAGS, "metric", "mean", "std", "n", "seeds"])
    return seed_stats(pd.DataFrame(rows))


def seed_stats(frame: pd.DataFrame, seed_label=str) -> pd.DataFrame:
    """Per group and metric of a long frame (group tags, ``metric``, ``value``, ``seed``): mean,
    std over seeds (ddof=1), n and the seeds (each written by ``seed_label``)."""
    return (frame.groupby([*GROUP_TAGS, "metric"], sort=True)
            .agg(mean=("value", "mean"), std=("value", lambda v: float(np.std(v, ddof=1)) if len(v) > 1 else float("nan")),
                 n=("value", "size"), seeds=("seed", lambda s: ",".join(seed_label(x) for x in sorted(s))))
            .reset_index())


def markdown_table(summary: pd.DataFrame, base: str = "test/rmse") -> str:
    """Rows: test sequences (then overall); columns: one per group (model, labels, tags), mean ± std."""
    if summary.empty:
        return "(no runs)"
    part = summary[summary.metric.str.fullmatch(rf"{base}(/[^/]+)?")]
    if part.empty:
        return f"(no {base} metrics)"
    labelled = (part.label_source != "") | (part.tags != "")
    part = part.assign(sequence=part.metric.str.slice(len(base) + 1).replace("", "overall"),
                       column=part.model.where(~labelled, part.model + " (" + part.label_source + ", " + part.tags + ")"))
    cell = part.apply(lambda r: f"{r['mean']:.2f} ± {r['std']:.2f}" if r["n"] > 1 and np.isfinite(r["std"])
                      else f"{r['mean']:.2f}", axis=1)
    table = part.assign(cell=cell).pivot_table(index="sequence", columns="column", values="cell", aggfunc="first")
    order = [s for s in table.index if s != "overall"] + (["overall"] if "overall" in table.index else [])
    table = table.loc[order]
    seeds = part.groupby("column").seeds.first()
    head = "| sequence | " + " | ".join(f"{c} [seeds {seeds[c]}]" for c in table.columns) + " |"
    lines = [head, "|" + "---|" * (len(table.columns) + 1)]
    for seq, row in table.iterrows():
        lines.append(f"| {seq} | " + " | ".join(str(v) if isinstance(v, str) else "" for v in row) + " |")
    return "\n".join(lines)


UNCERTAINTY = [("NLL", "nll", None), ("1σ region", "cover_1sigma", "cover_1sigma_nominal"),
               ("2σ region", "cover_2sigma", "cover_2sigma_nominal"),
               ("±1σ per axis", "cover_axis_1sigma", "cover_axis_1sigma_nominal"), ("sharpness", "sharpness", None)]


def uncertainty_table(summary: pd.DataFrame) -> str | None:
    """Gaussian head (mean over seeds) against the seed ensemble's spread (and the mixture):
    NLL, observed (nominal) coverage, sharpness; None when no run has uncertainty scores."""
    rows = []
    estimates = [("Gaussian head, mean over seeds", "test/"), ("seed ensemble: spread of the seeds", "ensemble/spread/"),
                 ("seed ensemble: mixture (heads + spread)", "ensemble/mixture/")]
    for group, sub in summary.groupby(list(GROUP_TAGS)):
        values = dict(zip(sub.metric, sub["mean"], strict=True))
        for label, prefix in estimates:
            if f"{prefix}nll" not in values:
                continue
            cells = []
            for _, key, nominal in UNCERTAINTY:
                value = values[f"{prefix}{key}"]
                if nominal:
                    cells.append(f"{100 * value:.1f} % ({100 * values[prefix + nominal]:.1f} %)")
                else:
                    cells.append(f"{value:.3f}")
            rows.append(f"| {group[0]} ({group[2]}, {group[3]}) | {label} | " + " | ".join(cells) + " |")
    if not rows:
        return None
    head = "| model | estimate | " + " | ".join(h for h, _, _ in UNCERTAINTY) + " |"
    return "\n".join([head, "|" + "---|" * (len(UNCERTAINTY) + 2), *rows])


def add_ensembles(client, runs: list, summary: pd.DataFrame, out_dir: Path) -> pd.DataFrame:
    """Per group with >= 2 seeds: the seed ensemble's RMSE and uncertainty scores as summary
    rows (``ensemble/...``), and a reliability plot comparing it with the Gaussian head."""
    from uloc.evaluation.ensemble import download_predictions, seed_ensemble
    from uloc.evaluation.uncertainty import reliability_plot

    extra = []
    by_group: dict[tuple, list] = {}
    for run in runs:
        by_group.setdefault(tuple(run.data.tags.get(t, "") for t in GROUP_TAGS), []).append(run)
    for group, members in by_group.items():
        if len(members) < 2:
            continue
        members = sorted(members, key=lambda r: int(r.data.tags.get("seed", -1)))
        frames = download_predictions(client, members)
        if frames is None:
            continue
        scale = 100.0 if any("test/rmse_cm" in r.data.metrics for r in members) else 1.0
        try:
            metrics, curves = seed_ensemble(frames, scale)
        except ValueError as exc:
            log.warning("seed ensemble of %s skipped: %s", group, exc)
            continue
        seeds = ",".join(r.data.tags.get("seed", "") for r in members)
        extra += [{**dict(zip(GROUP_TAGS, group, strict=True)), "metric": k, "mean": v, "std": float("nan"),
                   "n": len(members), "seeds": seeds} for k, v in metrics.items()]
        out_dir.mkdir(parents=True, exist_ok=True)
        reliability_plot(out_dir / f"reliability_{group[0]}_{group[2]}_{group[3]}.png", curves,
                         f"{group[0]} ({group[2]}, {group[3]}), seeds {seeds}")
    if not extra:
        return summary
    return pd.concat([summary, pd.DataFrame(extra)], ignore_index=True)


def write_outputs(summary: pd.DataFrame, out_dir: Path, title: str, stem: str = "aggregate") -> tuple[Path, Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    csv_path, md_path = out_dir / f"{stem}.csv", out_dir / f"{stem}.md"
    summary.to_csv(csv_path, index=False)
    parts = [f"# {title}", "", "RMSE, mean ± std over seeds (metres; RoNet: cm), last step of each window, "
             "tag midpoint.", "", "## Paper's metric (labels of the training source)", "", markdown_table(summary)]
    for base, heading in (("test/rmse_cm", "RoNet (cm)"), ("test/rmse_G", "Against the truth, frame G"),
                          ("test/rmse_G_xy", "Frame G, horizontal only"),
                          ("test/rmse_covered", "Covered test positions (within the coverage radius of training)"),
                          ("test/rmse_uncovered", "Uncovered test positions")):
        if summary.metric.str.startswith(base).any():
            parts += ["", f"## {heading}", "", markdown_table(summary, base)]
    if summary.metric.str.startswith("ensemble/rmse").any():
        parts += ["", "## Seed ensemble (mean of the seeds' predictions), paper's metric", "",
                  markdown_table(summary, "ensemble/rmse")]
    table = uncertainty_table(summary)
    if table:
        parts += ["", "## Uncertainty (tag midpoint; coverage observed (nominal), NLL in nats with metres, "
                  "sharpness = RMS σ)", "", table]
    md_path.write_text("\n".join(parts) + "\n")
    return csv_path, md_path


def log_parent(client: mlflow.MlflowClient, experiment: str, runs: list, summary: pd.DataFrame,
               files: tuple[Path, Path], name: str) -> str:
    """A parent run holding the aggregate (in ``experiment``, or the first of a list); the seeds'
    runs become its children."""
    exp = client.get_experiment_by_name(experiment if isinstance(experiment, str) else experiment[0])
    tags = {t: ",".join(sorted({r.data.tags.get(t, "") for r in runs})) for t in GROUP_TAGS}
    parent = client.create_run(exp.experiment_id, run_name=name, tags={**tags, "task": "aggregate",
                               "seeds": ",".join(sorted({r.data.tags.get("seed", "") for r in runs}))})
    pid = parent.info.run_id
    # one group: plain metric names; several: prefixed by the group (model-labels-tags), so two
    # groups of the same model (e.g. slamprior and gndtruth labels) do not write the same key
    several = summary[list(GROUP_TAGS)].drop_duplicates().shape[0] > 1
    for _, row in summary.iterrows():
        prefix = f"{row['model']}-{row['label_source']}-{row['tags']}/" if several else ""
        client.log_metric(pid, f"{prefix}{row['metric']}/mean", float(row["mean"]))
        if row["n"] > 1 and np.isfinite(row["std"]):
            client.log_metric(pid, f"{prefix}{row['metric']}/std", float(row["std"]))
    for path in files:
        client.log_artifact(pid, str(path))
    for run in runs:
        client.set_tag(run.info.run_id, "mlflow.parentRunId", pid)
    client.set_terminated(pid, "FINISHED")
    return pid


def aggregate(tracking_uri: str, experiment: str, filters: dict, out_dir: Path, seeds: list[int] | None = None,
              title: str = "Seed average", parent: bool = True, stem: str = "aggregate") -> tuple[pd.DataFrame, list]:
    client = mlflow.MlflowClient(tracking_uri)
    runs = find_runs(client, experiment, filters, seeds)
    if not runs:
        shown = ", ".join(f"{k}={v}" for k, v in filters.items() if v is not None) or "no filter"
        raise ULocError(f"aggregate: no finished fit runs in experiment {experiment!r} of {tracking_uri} ({shown})")
    summary = summarize(runs)
    summary = add_ensembles(client, runs, summary, out_dir)
    for group, sub in summary.groupby(list(GROUP_TAGS)):
        found = sub.seeds.iloc[0]
        missing = sorted(set(seeds or []) - {int(x) for x in found.split(",")})
        print(f"[uloc] aggregate {dict(zip(GROUP_TAGS, group, strict=True))}: seeds found {found}"
              + (f"; MISSING seeds {','.join(map(str, missing))}" if missing else ""), flush=True)
    files = write_outputs(summary, out_dir, title, stem)
    if parent:
        pid = log_parent(client, experiment, runs, summary, files, f"aggregate-{title}")
        print(f"[uloc] MLflow parent run {pid} with {len(runs)} child runs", flush=True)
    show_outputs(files)
    return summary, runs


def show_outputs(files: tuple[Path, Path]) -> None:
    """Print where the table went, then the Markdown table itself."""
    print(f"[uloc] aggregate: {files[0]} and {files[1]}", flush=True)
    print(files[1].read_text(), flush=True)


#: a result file name's seed part (``..._seed3``)
NAME_SEED = re.compile(r"[_-]seed(\d+)$")


def result_group(path: str) -> str:
    """The column a result file belongs to: its name without the seed part
    (``mcd_bilstm_2ep_seed3.json`` → ``mcd_bilstm_2ep``)."""
    return NAME_SEED.sub("", Path(path).stem)


def read_result_files(patterns: list[str], merge: dict[str, list[str]] | None = None) -> list[dict]:
    """The result files matching ``patterns`` (paths or globs), each as ``{"path", "group", "seed",
    "metrics", "fold", "hash"}`` (its ``test/`` metrics; a cv fold run's ``fold`` field, else None;
    its recipe's hash, else None).

    A result file is a JSON object with the run's ``metrics`` (as its ``metrics.json`` wrote them)
    and the ``command`` that produced it; the seed is its ``seed`` field, else the command's
    ``seed=<n>``, else the name's ``_seed<n>``, else None (a run without a seed, e.g. GO alone);
    where two of them name a seed they must agree. Files of one group (the name
    less its ``_seed<n>``) are seeds of one configuration, so a seed may appear once per group.
    ``merge`` (``{new: [group, ...]}``) puts groups under one name: the seeds of one configuration
    recorded under two names (e.g. a run cut short and one run in full that ends at the same
    checkpoint); each named group must be among the files, and the seed rule holds for the merge."""
    renamed = _merge_map(merge)
    paths: list[str] = []
    for pattern in patterns:
        found = sorted(glob.glob(pattern)) if glob.has_magic(pattern) else [pattern]
        if not found:
            raise ULocError(f"aggregate: files={pattern}: no file matches")
        paths += [p for p in found if p not in paths]
    out, seen, own_groups = [], {}, set()
    for path in paths:
        data = read_json(path, "result file", "no such result file")
        metrics = data.get("metrics") if isinstance(data, dict) else None
        if not isinstance(metrics, dict):
            raise ULocError(f"{path}: not a result file (no 'metrics' object)")
        test = {k: v for k, v in metrics.items() if k.startswith("test/")}
        bad = [k for k, v in test.items() if isinstance(v, bool) or not isinstance(v, numbers.Real)]
        if bad or not test:
            raise ULocError(f"{path}: " + (f"metric {bad[0]} is not a number" if bad else "no test/ metrics"))
        field = data.get("seed")
        if field is not None and (isinstance(field, bool) or not isinstance(field, int)):
            raise ULocError(f"{path}: seed {field!r} is not an integer")
        command = re.search(r"(?<![\w.])seed=(\d+)\b", str(data.get("command", "")))
        name = NAME_SEED.search(Path(path).stem)
        named = {"its 'seed' field": field, "its command": int(command.group(1)) if command else None,
                 "its name": int(name.group(1)) if name else None}
        named = {k: v for k, v in named.items() if v is not None}
        if len(set(named.values())) > 1:
            raise ULocError(f"{path}: the seed differs between " + " and ".join(f"{k} ({v})" for k, v in named.items()))
        seed = next(iter(named.values()), None)
        own = result_group(path)
        own_groups.add(own)
        group = renamed.get(own, own)
        if (group, seed) in seen:
            which = "no seed" if seed is None else f"seed {seed}"
            raise ULocError(f"{path}: {which} of {group} is also {seen[group, seed]}; one file per seed")
        seen[group, seed] = path
        fold, recipe = data.get("fold"), data.get("recipe")
        out.append({"path": path, "group": group, "seed": seed, "metrics": {k: float(v) for k, v in test.items()},
                    "fold": fold if isinstance(fold, dict) else None,
                    "hash": recipe.get("hash") if isinstance(recipe, dict) else None})
    absent = sorted(set(renamed) - own_groups)
    if absent:
        raise ULocError(f"aggregate: merge names {absent[0]}, but no result file of that group is among files=")
    return out


#: a single cv fold's result file name part (``cv_mcd_best_fold4``, less its seed)
NAME_FOLD = re.compile(r"_fold(\d+)$")


def _split(result: dict) -> tuple:
    fold = result["fold"]
    return fold.get("scheme"), tuple(sorted([*fold["test"], *(fold.get("train") or [])]))


def combine_folds(results: list[dict]) -> list[dict]:
    """The result files of single cv folds (a ``fold`` field with its index and held-out
    sequences, as a fold's run records it; the name ``<cv name>_fold<i>_seed<s>``) joined into one
    result per cv name and seed, as ``cv`` writes it for its own folds (:func:`uloc.evaluation.cv.cv_metrics`:
    each held-out sequence's metrics from its fold, ``test/rmse`` the mean over them). Refused:
    folds of different recipes (recipe hash) or splits, and a fold twice. A cv missing folds is
    named so (``cv_mcd_best (7 of 11 folds)``): its mean is over the folds present only."""
    joined: dict[tuple, list[dict]] = {}
    out = []
    for r in results:
        fold = r.get("fold")
        if not fold or "index" not in fold or not fold.get("test") or not NAME_FOLD.search(r["group"]):
            out.append(r)
            continue
        joined.setdefault((NAME_FOLD.sub("", r["group"]), r["seed"]), []).append(r)
    for (group, seed), members in joined.items():
        first, by_index = members[0], {}
        scheme, sequences = _split(first)
        for r in members:
            if r["hash"] != first["hash"]:
                raise ULocError(f"{r['path']}: recipe hash {r['hash']}, but {first['path']} has {first['hash']}: "
                                "folds of different recipes are not combined")
            other = _split(r)
            if other != (scheme, sequences):
                raise ULocError(f"{r['path']}: a fold of another split ({other[0]} over {list(other[1])}) "
                                f"than {first['path']} ({scheme} over {list(sequences)})")
            index = int(r["fold"]["index"])
            if index in by_index:
                raise ULocError(f"{r['path']}: fold {index} of {group}, seed {seed}, is also {by_index[index]['path']}; "
                                "one file per fold and seed")
            by_index[index] = r
        per_sequence = {seq: {c: r["metrics"][f"test/{c}/{seq}"] for c in COLUMNS if f"test/{c}/{seq}" in r["metrics"]}
                        for r in members for seq in r["fold"]["test"]}
        total = len(make_folds(scheme, list(sequences)))
        missing = sorted(set(range(total)) - set(by_index))
        name = group if not missing else f"{group} ({len(by_index)} of {total} folds)"
        print(f"[uloc] aggregate {group}: seed {seed} joins folds {','.join(map(str, sorted(by_index)))} of {total} "
              f"(recipe hash {first['hash']})" + (f"; MISSING folds {','.join(map(str, missing))}: its means are "
                                                  "over the folds present" if missing else ""), flush=True)
        out.append({"path": ", ".join(r["path"] for r in members), "group": name, "seed": seed,
                    "metrics": cv_metrics(per_sequence), "fold": None, "hash": first["hash"],
                    "folds": sorted(by_index), "n_folds": total})
    return out


def _merge_map(merge: dict[str, list[str]] | None) -> dict[str, str]:
    """``{new: [group, ...]}`` → ``{group: new}``; a group may be merged into one name only."""
    renamed: dict[str, str] = {}
    for new, groups in (merge or {}).items():
        if not isinstance(new, str) or not new or isinstance(groups, str) or not groups \
                or not all(isinstance(g, str) and g for g in groups):
            raise ULocError(f"merge={{{new}: {groups}}}: expected a name and a list of result-file groups, "
                            "e.g. merge='{ronet_mamba_steps: [ronet_mamba_150ep, ronet_mamba_60ep]}'")
        for g in groups:
            if g in renamed and renamed[g] != new:
                raise ULocError(f"merge: group {g} is merged into both {renamed[g]} and {new}")
            renamed[g] = new
    return renamed


def aggregate_files(patterns: list[str], out_dir: Path, seeds: list[int] | None = None,
                    title: str = "Result files", merge: dict[str, list[str]] | None = None) -> pd.DataFrame:
    """Mean ± std over the seeds of committed result files, one column per group (file name less
    its seed; single cv folds joined per seed first, :func:`combine_folds`): the store's
    ``aggregate`` table (``aggregate.csv``/``.md`` in ``out_dir``) without the store."""
    results = combine_folds(read_result_files(patterns, merge))
    if seeds is not None:
        results = [r for r in results if r["seed"] is None or r["seed"] in seeds]  # a run without a seed stays
        if not results:
            raise ULocError(f"aggregate: none of the result files has a seed in seeds={seeds}")
    rows = [{"model": r["group"], "data": "", "label_source": "", "tags": "", "ablation": "", "metric": k,
             "value": v, "seed": -1 if r["seed"] is None else r["seed"]}
            for r in results for k, v in r["metrics"].items()]
    summary = seed_stats(pd.DataFrame(rows), seed_label=lambda x: "-" if x < 0 else str(x))
    for group in dict.fromkeys(r["group"] for r in results):
        members = [r for r in results if r["group"] == group]
        found = sorted(r["seed"] for r in members if r["seed"] is not None)
        missing = sorted(set(seeds or []) - set(found))
        keys = [set(r["metrics"]) for r in members]
        uneven = set.union(*keys) - set.intersection(*keys)
        files = sum(len(r.get("folds") or [r]) for r in members)  # a joined cv counts its fold files
        print(f"[uloc] aggregate {group}: {files} result file(s), seeds "
              + (",".join(map(str, found)) or "none")
              + (f"; MISSING seeds {','.join(map(str, missing))}" if missing else "")
              + (f"; {len(uneven)} metrics not in every file, e.g. {sorted(uneven)[0]}" if uneven else ""),
              flush=True)
    show_outputs(write_outputs(summary, out_dir, title))
    return summary


class AggregateSeeds(Callback):
    """Hydra callback: tags the sweep's runs (``sweep`` tag) and aggregates them when it ends."""

    def on_multirun_start(self, config: DictConfig, **kwargs) -> None:
        sweep = uuid.uuid4().hex[:12]
        os.environ[SWEEP_ENV] = sweep
        out = Path(str(config.hydra.sweep.dir))
        out.mkdir(parents=True, exist_ok=True)
        (out / SWEEP_FILE).write_text(sweep + "\n")
        lcfg = (config.get("logger") or {}).get("mlflow")
        if lcfg is not None and config.get("task_name") in ("fit", "baseline", "test", "run"):
            from uloc.mlflow_store import prepare_mlflow_store

            try:
                prepare_mlflow_store(lcfg, str(config.experiment_name))
            except Exception as exc:  # the jobs will report a broken store themselves
                log.warning("MLflow store not prepared: %s", exc)

    def on_multirun_end(self, config: DictConfig, **kwargs) -> None:
        sweep = os.environ.get(SWEEP_ENV)
        if config.get("task_name") not in ("fit", "run") or not sweep:
            return
        lcfg = (config.get("logger") or {}).get("mlflow")
        if lcfg is None:
            log.info("aggregate: no MLflow logger in this sweep, nothing to aggregate")
            return
        out = Path(str(config.hydra.sweep.dir))
        try:
            aggregate(str(lcfg.tracking_uri), str(config.experiment_name), {"sweep": sweep}, out,
                      title=f"sweep {sweep}")
        except ULocError as exc:
            log.error("%s", exc)

"""Seed averaging from the MLflow store: mean ± std over seeds per test metric, written as CSV and
Markdown and logged to an MLflow parent run whose children are the seeds' runs.

Seed averaging lives outside one Trainer (a Lightning callback sees one run): a Hydra multirun
callback aggregates a sweep when it ends, and ``python -m uloc aggregate`` / ``report`` aggregate
whatever runs the store holds (some seeds run earlier, other launchers).
"""

from __future__ import annotations

import logging
import os
import uuid
from pathlib import Path

import mlflow
import numpy as np
import pandas as pd
from hydra.experimental.callback import Callback
from mlflow.entities import ViewType
from omegaconf import DictConfig

from uloc.errors import ULocError

log = logging.getLogger("uloc")

GROUP_TAGS = ("model", "data", "label_source", "tags", "ablation")
SWEEP_ENV = "ULOC_SWEEP_ID"


def find_runs(client: mlflow.MlflowClient, experiment: str, filters: dict[str, str | None],
              seeds: list[int] | None = None) -> list:
    """FINISHED ``fit`` and ``baseline`` runs matching the tag filters; per group and seed, the
    latest run."""
    exp = client.get_experiment_by_name(experiment)
    if exp is None:
        return []
    runs = []
    for task in ("fit", "baseline"):  # learned models and classical baselines side by side
        clauses = [f"tags.task = '{task}'", "attributes.status = 'FINISHED'"]
        for key, value in filters.items():
            if value is not None:
                clauses.append(f"tags.{key} = '{value}'")
        runs += client.search_runs([exp.experiment_id], " and ".join(clauses), run_view_type=ViewType.ACTIVE_ONLY,
                                   order_by=["attributes.start_time DESC"], max_results=5000)
    runs.sort(key=lambda r: r.info.start_time, reverse=True)
    latest = {}
    for run in runs:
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
    frame = pd.DataFrame(rows)
    out = (frame.groupby([*GROUP_TAGS, "metric"], sort=True)
           .agg(mean=("value", "mean"), std=("value", lambda v: float(np.std(v, ddof=1)) if len(v) > 1 else float("nan")),
                n=("value", "size"), seeds=("seed", lambda s: ",".join(str(x) for x in sorted(s))))
           .reset_index())
    return out


def markdown_table(summary: pd.DataFrame, base: str = "test/rmse") -> str:
    """Rows: test sequences (then overall); columns: one per group (model, labels, tags), mean ± std."""
    if summary.empty:
        return "(no runs)"
    part = summary[summary.metric.str.fullmatch(rf"{base}(/[^/]+)?")]
    if part.empty:
        return f"(no {base} metrics)"
    part = part.assign(sequence=part.metric.str.slice(len(base) + 1).replace("", "overall"),
                       column=part.model + " (" + part.label_source + ", " + part.tags + ")")
    cell = part.apply(lambda r: f"{r['mean']:.2f} ± {r['std']:.2f}" if r["n"] > 1 else f"{r['mean']:.2f}", axis=1)
    table = part.assign(cell=cell).pivot_table(index="sequence", columns="column", values="cell", aggfunc="first")
    order = [s for s in table.index if s != "overall"] + (["overall"] if "overall" in table.index else [])
    table = table.loc[order]
    seeds = part.groupby("column").seeds.first()
    head = "| sequence | " + " | ".join(f"{c} [seeds {seeds[c]}]" for c in table.columns) + " |"
    lines = [head, "|" + "---|" * (len(table.columns) + 1)]
    for seq, row in table.iterrows():
        lines.append(f"| {seq} | " + " | ".join(str(v) if isinstance(v, str) else "" for v in row) + " |")
    return "\n".join(lines)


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
    md_path.write_text("\n".join(parts) + "\n")
    return csv_path, md_path


def log_parent(client: mlflow.MlflowClient, experiment: str, runs: list, summary: pd.DataFrame,
               files: tuple[Path, Path], name: str) -> str:
    """A parent run holding the aggregate; the seeds' runs become its children."""
    exp = client.get_experiment_by_name(experiment)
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
        if row["n"] > 1:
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
    for group, sub in summary.groupby(list(GROUP_TAGS)):
        found = sub.seeds.iloc[0]
        missing = sorted(set(seeds or []) - {int(x) for x in found.split(",")})
        print(f"[uloc] aggregate {dict(zip(GROUP_TAGS, group, strict=True))}: seeds found {found}"
              + (f"; MISSING seeds {','.join(map(str, missing))}" if missing else ""), flush=True)
    files = write_outputs(summary, out_dir, title, stem)
    if parent:
        pid = log_parent(client, experiment, runs, summary, files, f"aggregate-{title}")
        print(f"[uloc] MLflow parent run {pid} with {len(runs)} child runs", flush=True)
    print(f"[uloc] aggregate: {files[0]} and {files[1]}", flush=True)
    print(files[1].read_text(), flush=True)
    return summary, runs


class AggregateSeeds(Callback):
    """Hydra callback: tags the sweep's runs (``sweep`` tag) and aggregates them when it ends."""

    def on_multirun_start(self, config: DictConfig, **kwargs) -> None:
        os.environ[SWEEP_ENV] = uuid.uuid4().hex[:12]

    def on_multirun_end(self, config: DictConfig, **kwargs) -> None:
        sweep = os.environ.get(SWEEP_ENV)
        if config.get("task_name") != "fit" or not sweep:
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

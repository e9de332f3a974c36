"""``predict``: run a trained model on a packed CSV (a sequence it may never have seen).

Batch mode scores the windows the data module would build for that file (``seq_len`` rows, the
same dropping rules as ``test``) and writes one row per window, at its last step. Stream mode
(``stream=true`` or ``--stream``) feeds the rows one at a time to a constant-cost streamer
(:mod:`uloc.models.streaming`) and writes a row for every input row from the ``seq_len``-th on;
on the rows that end a batch-mode window (``full_window`` = 1) both modes give the same numbers.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np
import pandas as pd
import torch
from omegaconf import DictConfig, OmegaConf

from uloc.baselines.health import AnchorMonitor
from uloc.data.windows import anchors_heard, make_windows
from uloc.errors import ULocError
from uloc.evaluation import scoring
from uloc.evaluation.estimates import Layout
from uloc.evaluation.scoring import UNIT_SCALE
from uloc.models.streaming import make_stream
from uloc.tasks import builders, reporting, resources
from uloc.tasks.test import data_config, load_module

log = logging.getLogger("uloc")


def _columns(dm, prefix: str, values: np.ndarray) -> dict[str, np.ndarray]:
    """The tags' columns as in ``predictions.csv``, plus the midpoint for predicted positions."""
    out = dict(zip(Layout.of(dm).columns(prefix), np.asarray(values).T, strict=True))
    if dm.num_tags > 1 and prefix == "pred":
        mid = dm.midpoints(values)
        out.update({f"pred_mid{ax}": mid[:, j] for j, ax in enumerate("xyz"[: dm.pos_dim])})
    return out


def _batch(model, x: torch.Tensor, starts: np.ndarray, seq_len: int, batch_size: int):
    offsets = torch.arange(seq_len)
    pos, std = [], []
    for i in range(0, len(starts), batch_size):
        idx = torch.as_tensor(starts[i : i + batch_size])[:, None] + offsets
        p, s = model.predict_positions(x[idx])
        pos.append(p[:, -1])
        if s is not None:
            std.append(s[:, -1])
    return torch.cat(pos).numpy(), (torch.cat(std).numpy() if std else None)


def _stream(model, x: torch.Tensor, seq_len: int, mode: str, compile: bool):
    try:
        stream = make_stream(model, seq_len, mode=mode, compile=compile)
    except ValueError as exc:
        raise ULocError(f"stream_mode={mode}: {exc}") from None
    rows, pos, std, lat = [], [], [], []
    for i in range(len(x)):
        t0 = time.perf_counter()
        out = stream.push(x[i])
        lat.append(time.perf_counter() - t0)
        if out is not None:
            rows.append(i)
            pos.append(out[0])
            if out[1] is not None:
                std.append(out[1])
    if not rows:
        return np.zeros(0, np.int64), np.zeros((0, model.hparams.output_dim)), None, np.asarray(lat)
    return (np.asarray(rows), torch.stack(pos).numpy(), torch.stack(std).numpy() if std else None,
            np.asarray(lat))


def predict(cfg: DictConfig) -> tuple[dict[str, float], dict]:
    resources.quiet_known_warnings()
    resources.set_threads()
    if cfg.get("bundle") is not None or cfg.get("recipe") is not None:
        return _predict_localizer(cfg)
    if cfg.get("ckpt_path") is None:
        raise ULocError("predict: needs ckpt_path=<file.ckpt> (or bundle=<folder>)")
    ckpt, model = load_module(cfg.ckpt_path)
    model.eval()
    dm = builders.build_datamodule(data_config(cfg, ckpt))
    dm.set_scaler(model.scaler_state())
    path = Path(str(cfg.input))
    if not path.is_file():
        raise ULocError(f"input {path}: file not found")
    seq = dm.read_file(path)
    split = dm._build_split([seq])
    if dm.input_dim != model.hparams.input_dim:
        raise ULocError(f"input {path}: gives {dm.input_dim} model inputs, the checkpoint expects "
                        f"{model.hparams.input_dim} (check data.tags / data.features)")
    x = torch.from_numpy(split.x).float()
    seq_len = dm.seq_len
    if len(x) < seq_len:
        raise ULocError(f"input {path}: {len(x)} rows, fewer than one window of {seq_len}")
    ends = split.starts + seq_len - 1
    t0 = time.perf_counter()
    if cfg.stream:
        rows, pos, std, latency = _stream(model, x, seq_len, str(cfg.stream_mode), bool(cfg.stream_compile))
        full = np.isin(rows, ends).astype(np.int64)
    else:
        rows = ends
        pos, std = _batch(model, x, split.starts, seq_len, int(cfg.batch_size))
        full, latency = None, None
    elapsed = time.perf_counter() - t0
    frame = {"t": split.t[rows]}
    if full is not None:
        frame["full_window"] = full
    frame.update(_columns(dm, "pred", pos))
    if std is not None:
        frame.update(_columns(dm, "std", std))
    out = Path(str(cfg.out)) if cfg.get("out") else reporting.output_dir(cfg) / "predictions.csv"
    out.parent.mkdir(parents=True, exist_ok=True)
    pd.DataFrame(frame).to_csv(out, index=False, float_format="%.6f")

    metrics = {"predict/rows": float(len(rows)), "predict/seconds": elapsed}
    scored = full.astype(bool) if full is not None else np.ones(len(rows), bool)
    if scored.any():  # the file's own labels: the paper's metric on the windows both modes share
        label = split.y[rows[scored]]
        err = dm.midpoints(pos[scored]) - dm.midpoints(label)
        rmse = scoring.rmse(err) * UNIT_SCALE[dm.unit]
        metrics[f"predict/rmse{'' if dm.unit == 'm' else '_' + dm.unit}"] = rmse
    mode = "stream" if cfg.stream else "batch"
    print(f"[uloc] {mode}: {len(rows):,} predictions for {path.name} in {elapsed:.2f} s -> {out}", flush=True)
    if latency is not None and len(latency) > 1:
        steady = latency[1:]  # the first row pays the compile time, if any
        metrics["predict/first_step_s"] = float(latency[0])
        metrics["predict/step_ms_median"] = float(np.median(steady) * 1e3)
        metrics["predict/step_ms_p99"] = float(np.percentile(steady, 99) * 1e3)
        print(f"[uloc] per-row latency after the first row: median {metrics['predict/step_ms_median']:.3f} ms, "
              f"p99 {metrics['predict/step_ms_p99']:.3f} ms ({torch.get_num_threads()} threads; first row "
              f"{latency[0]:.2f} s)")
    key = next((k for k in metrics if k.startswith("predict/rmse")), None)
    if key:
        print(f"[uloc] RMSE against the file's labels ({int(scored.sum()):,} windows, tag midpoint): "
              f"{metrics[key]:.3f} {dm.unit}")
    return metrics, {"model": model, "datamodule": dm, "predictions": out}


def _predict_localizer(cfg: DictConfig) -> tuple[dict[str, float], dict]:
    """``predict recipe=<name> ckpt_path=<learner>`` or ``predict bundle=<folder>``: the online
    localizer row by row over the input file (always causal, whether or not --stream is given)."""
    from tqdm import tqdm

    from uloc.tasks import localizer

    if cfg.get("bundle") is not None and cfg.get("recipe") is not None:
        raise ULocError("predict: give bundle=<folder> or recipe=<name>, not both")
    if cfg.get("bundle") is not None:
        loc = localizer.load_bundle(cfg.bundle)
        dm = builders.build_datamodule(OmegaConf.create(loc.layout.data))
        source = f"bundle {cfg.bundle}"
    else:
        if cfg.get("ckpt_path") is None:
            raise ULocError(f"predict recipe={cfg.recipe.name}: needs ckpt_path=<the learner's checkpoint>")
        loc, dm, _ = localizer.from_recipe(cfg.recipe, str(cfg.ckpt_path), cfg.get("recipe_dir"))
        source = f"recipe={cfg.recipe.name}"
    path = Path(str(cfg.input))
    if not path.is_file():
        raise ULocError(f"input {path}: file not found")
    seq = dm.read_file(path)
    localizer.check_file(loc, seq, path)
    site = cfg.get("site") or localizer.site_of(path)  # given, or the file's own in the data layout
    if site is not None:
        localizer.check_site(loc, site)
    if cfg.get("stream_compile"):  # after the checks: a wrong file or site fails before the compile
        loc.compile_learner()
    with tqdm(total=len(seq), desc=path.name, unit="row", leave=False) as bar:
        pos, health, latency, smoothed = localizer.run_file(loc, dm, seq, progress=lambda i: bar.update(1))
    n = pos.shape[1]
    frame = {"t": seq.t}
    for name, P in (("pred", pos), ("smooth", smoothed)):  # smooth_*: go.online_smooth_lag rows late
        if P is None:
            continue
        flat = P.reshape(len(seq), -1)
        frame.update({f"{name}_pt{k}{ax}": flat[:, 3 * k + j] for k in range(n) for j, ax in enumerate("xyz")})
        if n > 1:
            frame.update({f"{name}_mid{ax}": P[:, :, j].mean(1) for j, ax in enumerate("xyz")})
    for key in ("anchors_heard", "source", "restarted"):
        frame[key] = [h[key] for h in health]
    frame["flagged"] = [AnchorMonitor.describe(h["flagged"]) for h in health]  # e.g. 3:bias+0.98;7:dead
    out = Path(str(cfg.out)) if cfg.get("out") else reporting.output_dir(cfg) / "predictions.csv"
    out.parent.mkdir(parents=True, exist_ok=True)
    pd.DataFrame(frame).to_csv(out, index=False, float_format="%.6f")
    steady = latency[loc.layout.seq_len:] if len(latency) > loc.layout.seq_len else latency
    metrics = {"predict/rows": float(len(seq)), "predict/step_ms_median": float(np.median(steady) * 1e3),
               "predict/step_ms_p99": float(np.percentile(steady, 99) * 1e3),
               "predict/restarts": float(sum(h["restarted"] for h in health))}
    print(f"[uloc] {source}: {len(seq):,} rows of {path.name} one at a time -> {out}", flush=True)
    print(f"[uloc] per-row latency (learner + GO online): median {metrics['predict/step_ms_median']:.2f} ms, "
          f"p99 {metrics['predict/step_ms_p99']:.2f} ms ({torch.get_num_threads()} threads)")
    first: dict[int, tuple[float, str]] = {}  # anchor -> (s from the start, what) when first flagged
    for t, h in zip(seq.t, health, strict=True):
        for a, what in h["flagged"].items():
            first.setdefault(a, (float(t - seq.t[0]), what))
    metrics["predict/flagged_anchors"] = float(len(first))
    if first:
        bias = loc.online.monitor.bias()
        print("[uloc] anchors flagged (first at; bias estimate at the end): " + ", ".join(
            f"{a} {what.rstrip('+-.0123456789')} at {t:.0f} s" + (f" ({bias[a]:+.2f} m)" if np.isfinite(bias[a]) else "")
            for a, (t, what) in sorted(first.items())), flush=True)
    else:
        print("[uloc] no anchor flagged as dead or biased", flush=True)
    labels = seq.pos[:, list(loc.layout.tag_index)]
    if np.isfinite(labels).all() and np.abs(labels).sum() > 0:  # the file's own labels (frame of its labels)
        err = pos.mean(1) - labels.mean(1)
        metrics["predict/rmse"] = scoring.rmse(err)
        # the recipe's metric: the rows that end a window the data modules keep (a run's test rows)
        ends = make_windows(seq.t, anchors_heard(seq.ranges[:, list(loc.layout.tag_index)]), dm.seq_len,
                            dm.min_anchors, dm.bin_s) + dm.seq_len - 1
        metrics["predict/rmse_windows"] = scoring.rmse(err[ends]) if len(ends) else float("nan")
        print(f"[uloc] RMSE against the file's labels ({len(seq):,} rows, tag midpoint): {metrics['predict/rmse']:.3f} m; "
              f"at the {len(ends):,} rows that end a window (a recipe run's metric): "
              f"{metrics['predict/rmse_windows']:.3f} m")
        if smoothed is not None:
            metrics["predict/rmse_smoothed"] = scoring.rmse(smoothed.mean(1) - labels.mean(1))
            print(f"[uloc] the same, {loc.go_cfg.online_smooth_lag} rows late (go.online_smooth_lag): "
                  f"{metrics['predict/rmse_smoothed']:.3f} m")
    return metrics, {"predictions": out, "localizer": loc}

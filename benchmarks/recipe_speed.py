"""The best recipe's geometric stage, scipy against GTSAM side by side, and the online per-row cost.

    ULOC_DATA_DIR=../shared/data python benchmarks/recipe_speed.py [--learned <predictions.csv>]
        [--ckpt <learner.ckpt>] [--json] [--skip-scipy] [--rows 2000]

* offline: GO of ``recipe=mcd_best`` (power and place range models, motion priors per second,
  stitched windows, the learned prior from ``--learned``, a learner run's predictions.csv on the
  MCD test split; without it GO has no learned prior) over the four MCD test sequences, once with
  ``go.backend=scipy`` and once with ``go.backend=gtsam``, one process each (``n_jobs=1``), one
  after the other in this run; seconds and per-sequence RMSE of each;
* online: ``go.mode=online`` row by row over the first ``--rows`` rows of ntu_day_02 on one
  thread: the per-row latency (median, p99) of the smoother, plus the learner's streaming step
  when ``--ckpt`` names its checkpoint (the window stream of :mod:`uloc.models.streaming`).

``--json`` prints one JSON line with ``offline_s_scipy``, ``offline_s_gtsam``,
``online_ms_median``, ``online_ms_p99`` (and the per-sequence RMSE). These VMs drift by 20-30 %
within minutes: compare the two back ends only within one run.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np


def _geometry(backend: str, learned: str | None, out: Path) -> tuple[float, dict]:
    from hydra import compose, initialize_config_module

    from uloc.tasks.baseline import baseline

    overrides = ["data=mcd", "method=go", "ranging.model=power", "ranging.place_cell=10", "go.motion_dt=time",
                 "go.sigma_stitch=0.1", f"go.backend={backend}", "n_jobs=1", "logger=none",
                 f"paths.output_dir={out / backend}"]
    if learned:
        overrides.append(f"learned={learned}")
    with initialize_config_module(config_module="uloc.configs", version_base="1.3"):
        cfg = compose("baseline", overrides=overrides)
    t0 = time.perf_counter()
    metrics, _ = baseline(cfg)
    return time.perf_counter() - t0, {k.split("/")[-1]: round(v, 3) for k, v in metrics.items()
                                      if k.startswith("test/rmse/")}


def _online(rows: int, learned: str | None, ckpt: str | None) -> dict:
    import torch
    from hydra import compose, initialize_config_module

    from uloc.baselines.go import GOConfig
    from uloc.baselines.online import OnlineGO
    from uloc.tasks import builders

    torch.set_num_threads(1)
    with initialize_config_module(config_module="uloc.configs", version_base="1.3"):
        cfg = compose("baseline", overrides=["data=mcd", "paths.output_dir=/tmp/uloc-bench"])
    dm = builders.build_datamodule(cfg.data)
    site = dm.site()
    seq = next(s for s in dm.load_sequences("test") if s.name == "ntu_day_02")
    ranges = seq.ranges[:rows]
    go = GOConfig(motion_dt="time", mode="online", sigma_height=None, map_start=None)
    online = OnlineGO(site.anchors, go, ranges.shape[1], dt_typical=float(np.median(np.diff(seq.t))))
    stream = None
    if ckpt:
        from uloc.models.streaming import make_stream
        from uloc.tasks.test import load_module

        _, model = load_module(ckpt)
        model.eval()
        stream = make_stream(model, mode="window")
    x = np.concatenate([ranges.reshape(len(ranges), -1)], axis=1).astype(np.float32)
    times = []
    for i in range(len(ranges)):
        t0 = time.perf_counter()
        learned_row = None
        if stream is not None:
            with torch.no_grad():
                out = stream.push(torch.from_numpy(x[i]))  # None until the first window is full
            if out is not None:
                pos = out[0].numpy().reshape(-1, 3)
                learned_row = site.to_g(pos) if dm.label_source == "slamprior" else pos
        online.update(float(seq.t[i]), ranges[i], learned_row)
        times.append(time.perf_counter() - t0)
    ms = 1000 * np.asarray(times[50:])
    return {"online_ms_median": round(float(np.median(ms)), 3), "online_ms_p99": round(float(np.percentile(ms, 99)), 3),
            "online_rows": len(ms), "online_learner_step": stream is not None, "online_restarts": online.restarts}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--learned", help="a learner run's predictions.csv on the MCD test split (the learned prior)")
    ap.add_argument("--ckpt", help="the learner's checkpoint, for the online learner step")
    ap.add_argument("--rows", type=int, default=2000, help="rows of ntu_day_02 streamed online")
    ap.add_argument("--skip-scipy", action="store_true", help="GTSAM only (the scipy stage takes ~25-35 min)")
    ap.add_argument("--online-only", action="store_true", help="only the online per-row latency")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    os.environ.setdefault("ULOC_NUM_THREADS", "1")
    out = Path("/tmp/uloc-recipe-speed")
    result = {"machine": platform.processor() or platform.machine(), "learned_prior": bool(args.learned)}
    try:
        from uloc.tasks.record import machine_description

        result["machine"] = machine_description()
    except Exception:  # the description is a convenience
        pass
    import contextlib

    with contextlib.redirect_stdout(sys.stderr):  # the tasks' own tables: stdout keeps the result alone
        for backend in () if args.online_only else ("gtsam", *(() if args.skip_scipy else ("scipy",))):
            seconds, rmse = _geometry(backend, args.learned, out)
            result[f"offline_s_{backend}"] = round(seconds, 1)
            result[f"rmse_{backend}"] = rmse
        result.update(_online(args.rows, args.learned, args.ckpt))
    if args.json:
        print(json.dumps(result))
    else:
        for k, v in result.items():
            print(f"{k:>22}: {v}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

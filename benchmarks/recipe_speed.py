"""The best recipe's geometric stage, scipy against GTSAM side by side, and the online per-row cost.

    ULOC_DATA_DIR=../shared/data python benchmarks/recipe_speed.py --learned <predictions.csv>
        --ckpt <learner.ckpt> [--json] [--skip-scipy] [--screen] [--ceres] [--recipe <name> ...]
        [--variant <label>=<overrides> ...] [--online-only | --skip-online] [--rows 2000] [--n-jobs 2]

* offline: GO of ``recipe=mcd_best`` (its geometry stage's overrides, read from the recipe: power
  and place range models, motion priors per second, stitched windows), the learned prior from
  ``--learned`` (a learner run's predictions.csv on the MCD test split; without it GO has no
  learned prior) over the four MCD test sequences, once with
  ``go.backend=gtsam`` and once with ``go.backend=scipy``, one after the other in this run, each
  in ``--n-jobs`` processes (default 2: the four sequences over two cores); the stage's seconds
  (fitting the range models included) and per-sequence RMSE of each;
* with ``--screen``, also GTSAM with ``go.map_start_screen=true`` (``offline_s_gtsam_screen``);
  with ``--ceres``, also GTSAM with ``go.gtsam_damping=ceres`` (``offline_s_gtsam_ceres``, and
  ``offline_s_gtsam_screen_ceres`` with both flags); with ``--recipe <name>`` (repeatable), also
  the geometry stage of that packaged recipe as its config has it (``offline_s_<name>``, e.g.
  ``--recipe mcd_best_gtsam``), with the same learned prior; with ``--variant <label>=<overrides>``
  (repeatable), also the first ``--recipe``'s stage with those overrides (``offline_s_<label>``),
  e.g. ``--variant 'tol5=go.gtsam_tol=1e-5'`` times a recipe's option against the recipe in one run;
* online: the localizer of ``recipe=mcd_best_online`` (:mod:`uloc.tasks.localizer`: the learner
  from ``--ckpt`` and GO online, as ``predict recipe=mcd_best_online --stream`` runs it) over the
  first ``--rows`` rows of ntu_day_02 on one thread: the per-row latency (median, p99), the
  learner's step included where the localizer asks for it (``go.online_learner``), with the
  learner compiled (``predict ... stream_compile=true``, the real-time setting) and, side by side
  in the same run, eager (``online_ms_*_eager``) and compiled with the ranges to anchor keys
  instead of fixed anchors (``online_ms_*_anchor_keys``, ``go.gtsam_ranges``).

``--json`` prints one JSON line with ``offline_s_scipy``, ``offline_s_gtsam``,
``online_ms_median``, ``online_ms_p99`` (and the per-sequence RMSE). These VMs drift by 20-30 %
within minutes: compare the two back ends only within one run.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np


def recipe_geometry(name: str) -> list[str]:
    """The geometry stage's overrides of the packaged recipe ``name`` (its ``overrides`` and
    ``extra``)."""
    from importlib import resources

    from omegaconf import OmegaConf

    path = resources.files("uloc") / "configs" / "recipe" / f"{name}.yaml"
    if not path.is_file():
        raise SystemExit(f"--recipe {name}: no packaged recipe {path}")
    stage = OmegaConf.create(path.read_text()).stages.get("geometry")
    if stage is None or stage.task != "baseline":
        raise SystemExit(f"--recipe {name}: {path} has no geometry stage (task baseline)")
    return [str(o) for o in [*stage.overrides, *(stage.get("extra") or [])]]


def _geometry(name: str, learned: str | None, out: Path, n_jobs: int) -> tuple[float, dict]:
    """The offline stage as ``name``: scipy, or gtsam with the suffixes ``_screen``
    (``go.map_start_screen=true``) and ``_ceres`` (``go.gtsam_damping=ceres``), or ``recipe:<name>``
    (that recipe's geometry stage), or ``variant:<label>:<recipe>:<overrides>`` (that stage with
    the overrides, space-separated, after its own)."""
    from hydra import compose, initialize_config_module

    from uloc.tasks.baseline import baseline

    run = [f"n_jobs={n_jobs}", "logger=none", f"paths.output_dir={out / name.split(':')[1 if ':' in name else 0]}"]
    if name.startswith("recipe:"):
        overrides = [*recipe_geometry(name.split(":", 1)[1]), *run]
    elif name.startswith("variant:"):  # variant:<label>:<recipe>:<override> ...
        _, _, recipe, extra = name.split(":", 3)
        overrides = [*recipe_geometry(recipe), *extra.split(), *run]
    else:
        overrides = [*recipe_geometry("mcd_best"), f"go.backend={name.split('_')[0]}", *run]
        if "_screen" in name:
            overrides.append("go.map_start_screen=true")
        if "_ceres" in name:
            overrides.append("go.gtsam_damping=ceres")
    if learned:
        overrides.append(f"learned={learned}")
    with initialize_config_module(config_module="uloc.configs", version_base="1.3"):
        cfg = compose("baseline", overrides=overrides)
    t0 = time.perf_counter()
    metrics, _ = baseline(cfg)
    return time.perf_counter() - t0, {k.split("/")[-1]: round(v, 3) for k, v in metrics.items()
                                      if k.startswith("test/rmse/")}


def _online(rows: int, ckpt: str) -> dict:
    """The online localizer of ``recipe=mcd_best_online`` (the learner from ``ckpt``) over the
    first ``rows`` rows of ntu_day_02, one thread: per-row latency."""
    import torch
    from hydra import compose, initialize_config_module

    from uloc.tasks import localizer, resources

    resources.set_threads()  # ULOC_NUM_THREADS=1: one thread for torch and BLAS, as predict --stream sets them
    torch.set_num_threads(1)
    with initialize_config_module(config_module="uloc.configs", version_base="1.3"):
        cfg = compose("predict", overrides=["recipe=mcd_best_online", "input=-"])
        loc, dm, _ = localizer.from_recipe(cfg.recipe, ckpt)
    seq = next(s for s in dm.load_sequences("test") if s.name == "ntu_day_02").slice(0, rows)
    result = {}

    def timed(suffix: str) -> list[dict]:
        """One pass over the rows: its per-row latency (after the first window) under ``suffix``."""
        _, health, latency, _ = localizer.run_file(loc, dm, seq)
        ms = 1000 * latency[loc.layout.seq_len:]
        result.update({f"online_ms_median{suffix}": round(float(np.median(ms)), 3),
                       f"online_ms_p99{suffix}": round(float(np.percentile(ms, 99)), 3), "online_rows": len(ms)})
        return health

    health = timed("_eager")  # eager first, then the same localizer with its learner compiled
    result["online_learner_compiled"] = loc.compile_learner()
    if result["online_learner_compiled"]:
        health = timed("")
    else:  # no compiler: the eager figures are the localizer's
        result.update(online_ms_median=result["online_ms_median_eager"], online_ms_p99=result["online_ms_p99_eager"])
    # the same localizer with the ranges to anchor keys (go.gtsam_ranges=anchor_keys), side by side
    fixed_cfg = loc.go_cfg
    loc.go_cfg = dataclasses.replace(fixed_cfg, gtsam_ranges="anchor_keys").check()
    timed("_anchor_keys")
    loc.go_cfg = fixed_cfg
    result.update({"online_rows_on_learner": sum(h["source"] == "learner" for h in health),
                   "online_learner": loc.go_cfg.online_learner,
                   "online_restarts": int(sum(h["restarted"] for h in health))})
    return result


def machine() -> str:
    """This machine in words (uloc's own description; the processor's name where it fails)."""
    try:
        from uloc.tasks.record import machine_description

        return machine_description()
    except Exception:  # the description is a convenience
        return platform.processor() or platform.machine()


def emit(result: dict, as_json: bool) -> None:
    """The benchmark's result on stdout: one JSON line, or one aligned ``key: value`` per line."""
    if as_json:
        print(json.dumps(result))
        return
    width = max(map(len, result), default=0)
    for k, v in result.items():
        print(f"{k:>{width}}: {v}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--learned", help="a learner run's predictions.csv on the MCD test split (the learned prior)")
    ap.add_argument("--ckpt", help="the learner's checkpoint, for the online learner step")
    ap.add_argument("--rows", type=int, default=2000, help="rows of ntu_day_02 streamed online")
    ap.add_argument("--n-jobs", type=int, default=2, help="processes for the offline stage (the four sequences)")
    ap.add_argument("--skip-scipy", action="store_true", help="GTSAM only (the scipy stage takes ~25-35 min)")
    ap.add_argument("--online-only", action="store_true", help="only the online per-row latency")
    ap.add_argument("--screen", action="store_true",
                    help="also GTSAM with the map start's alternatives screened (go.map_start_screen=true)")
    ap.add_argument("--ceres", action="store_true",
                    help="also GTSAM with its Ceres-style damping (go.gtsam_damping=ceres)")
    ap.add_argument("--recipe", action="append", default=[], metavar="NAME",
                    help="also the geometry stage of this packaged recipe, e.g. mcd_best_gtsam (repeatable)")
    ap.add_argument("--variant", action="append", default=[], metavar="LABEL=OVERRIDES",
                    help="also the first --recipe's geometry stage with these overrides (space-separated), "
                         "timed as offline_s_<LABEL>, e.g. --variant 'tol5=go.gtsam_tol=1e-5'")
    ap.add_argument("--skip-online", action="store_true", help="only the offline stages (no --ckpt needed)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    # checked before the offline stages (minutes), not after them
    for flag, path in (("--ckpt", args.ckpt), ("--learned", args.learned)):
        if path is not None and not Path(path).is_file():
            ap.error(f"{flag} {path}: file not found")
    if args.online_only and args.skip_online:
        ap.error("--online-only and --skip-online exclude each other")
    if args.ckpt is None and not args.skip_online:
        ap.error("--ckpt <the learner's checkpoint> is needed for the online latency (learner included)")
    for name in args.recipe:
        recipe_geometry(name)  # a wrong name stops here, not after minutes of the other stages
    variants = []
    for spec in args.variant:
        label, _, extra = spec.partition("=")
        if not args.recipe or not label or not extra or ":" in label:
            ap.error(f"--variant {spec}: expected LABEL=OVERRIDES after a --recipe")
        variants.append(f"variant:{label}:{args.recipe[0]}:{extra}")
    os.environ.setdefault("ULOC_NUM_THREADS", "1")
    out = Path("/tmp/uloc-recipe-speed")
    result = {"machine": machine(), "learned_prior": bool(args.learned)}
    import contextlib

    with contextlib.redirect_stdout(sys.stderr):  # the tasks' own tables: stdout keeps the result alone
        gtsam = ["gtsam", *(["gtsam_screen"] if args.screen else [])]
        gtsam += [f"{g}_ceres" for g in gtsam] if args.ceres else []
        stages = (*gtsam, *(f"recipe:{r}" for r in args.recipe), *variants, *(() if args.skip_scipy else ("scipy",)))
        for name in () if args.online_only else stages:
            seconds, rmse = _geometry(name, args.learned, out, args.n_jobs)
            label = name.split(":")[1] if ":" in name else name
            result[f"offline_s_{label}"] = round(seconds, 1)
            result[f"rmse_{label}"] = rmse
        if not args.skip_online:
            result.update(_online(args.rows, args.ckpt))
    emit(result, args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())

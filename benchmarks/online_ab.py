"""Online GO of another version against this one, side by side in one process, on the localizer.

    ULOC_DATA_DIR=../shared/data python benchmarks/online_ab.py --other <frozen online.py>
        --ckpt <learner.ckpt> [--rows 2000] [--passes 6] [--json]

The localizer of ``recipe=mcd_best_online`` (the learner from ``--ckpt``, compiled, one thread,
as ``benchmarks/recipe_speed.py`` runs it) streams the first ``--rows`` rows of ntu_day_02 in
``--passes`` passes, alternating between ``uloc.baselines.online.OnlineGO`` of ``--other`` (e.g.
``git show <commit>:src/uloc/baselines/online.py > /tmp/online_old.py``; it imports the rest of
uloc from this checkout) and of this checkout, so that both see the same machine: these VMs drift
by 20-30 % within minutes, and a comparison of runs minutes apart measures the drift. Prints each
version's per-row latency (median over passes of each pass's median and p99, after the first
window), the ratio of the medians pass by pass, and whether the two gave identical estimates.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import os
import sys

import numpy as np
from recipe_speed import emit, machine  # benchmarks/ is this script's sys.path[0]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--other", required=True, help="another version's online.py (its OnlineGO)")
    ap.add_argument("--ckpt", required=True, help="the learner's checkpoint (recipe=mcd_best_online's network)")
    ap.add_argument("--rows", type=int, default=2000, help="rows of ntu_day_02 per pass")
    ap.add_argument("--passes", type=int, default=6, help="passes per version, alternating")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    if not args.other.endswith(".py") or not os.path.isfile(args.other):
        raise SystemExit(f"--other {args.other}: not a Python file (e.g. git show <commit>:src/uloc/baselines/"
                         "online.py > /tmp/online_old.py)")
    os.environ.setdefault("ULOC_NUM_THREADS", "1")
    import torch
    from hydra import compose, initialize_config_module

    from uloc.baselines import online as this
    from uloc.tasks import localizer, resources

    resources.set_threads()  # one thread for torch and BLAS, as predict --stream sets them
    torch.set_num_threads(1)
    spec = importlib.util.spec_from_file_location("uloc_online_other", args.other)
    other = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(other)
    with contextlib.redirect_stdout(sys.stderr):  # the range models' tables: stdout keeps the result alone
        with initialize_config_module(config_module="uloc.configs", version_base="1.3"):
            cfg = compose("predict", overrides=["recipe=mcd_best_online", "input=-"])
            loc, dm, _ = localizer.from_recipe(cfg.recipe, args.ckpt)
        seq = next(s for s in dm.load_sequences("test") if s.name == "ntu_day_02").slice(0, args.rows)
        compiled = loc.compile_learner()
    passes: dict[str, list[tuple[float, float]]] = {"other": [], "this": []}
    estimates = {}
    try:
        for i in range(args.passes * 2):
            name = ("other", "this")[(i + i // 2) % 2]  # other, this, this, other, other, this, ...
            localizer.OnlineGO = (other if name == "other" else this).OnlineGO
            out, _, latency, _ = localizer.run_file(loc, dm, seq)
            ms = 1000 * latency[loc.layout.seq_len:]
            passes[name].append((float(np.median(ms)), float(np.percentile(ms, 99))))
            estimates.setdefault(name, out)
    finally:
        localizer.OnlineGO = this.OnlineGO
    result = {"rows": len(seq), "passes": args.passes, "learner_compiled": compiled}
    for name, got in passes.items():
        got = np.array(got)
        result[f"ms_median_{name}"] = round(float(np.median(got[:, 0])), 3)
        result[f"ms_p99_{name}"] = round(float(np.median(got[:, 1])), 3)
    ratio = np.array([p[0] for p in passes["this"]]) / np.array([p[0] for p in passes["other"]])
    result["this_over_other_median"] = round(float(np.median(ratio)), 3)
    result["identical_estimates"] = bool(np.array_equal(estimates["other"], estimates["this"]))
    result["machine"] = machine()
    emit(result, args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())

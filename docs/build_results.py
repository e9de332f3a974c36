"""The numeric tables of README.md and docs/results.md, generated from the committed result files.

    python docs/build_results.py           # rewrite the tables between their marker comments
    python docs/build_results.py --check   # exit 1, with a diff, where the committed text differs

Each table sits between ``<!-- results:<name> -->`` and ``<!-- /results:<name> -->``; only the
text between the markers is rewritten, the prose around it is left as it is. Every mean ± std is
the one ``python -m uloc aggregate files=...`` prints: the result files read by
``uloc.evaluation.aggregate.read_result_files`` (one group per file name less its ``_seed<n>``),
mean and standard deviation over the seeds (ddof=1) by ``uloc.evaluation.aggregate.seed_stats``.
The paper's numbers are the constants below (the ULOC paper's tables, as quoted in the data
README, ../shared/data/README.md).
"""

from __future__ import annotations

import argparse
import difflib
import json
import math
import re
import statistics
import sys
from pathlib import Path

import pandas as pd

from uloc.evaluation.aggregate import GROUP_TAGS, read_result_files, seed_stats

ROOT = Path(__file__).resolve().parents[1]

MCD = ("ntu_day_02", "ntu_day_10", "ntu_night_04", "ntu_night_13")
UNCOVERED = ("ntu_day_10", "ntu_night_04")  # the test sequences with parts > 10 m off the training map
RONET = ("02-38", "fast-02-27")

#: the paper's MCD results, metres, mean of five seeds (its ntu_night_02 is absent from our copy)
PAPER_MCD = {
    "GO": {"ntu_day_02": 19.97, "ntu_day_10": 22.55, "ntu_night_04": 10.47, "ntu_night_13": 16.84},
    "BiLSTM": {"ntu_day_02": 3.65, "ntu_day_10": 7.17, "ntu_night_04": 4.16, "ntu_night_13": 4.23},
    "ULOC": {"ntu_day_02": 1.59, "ntu_day_10": 2.90, "ntu_night_04": 2.02, "ntu_night_13": 1.75},
}
#: the paper's RoNet results, centimetres, both test files
PAPER_RONET = {"ULOC": 3.06, "BiLSTM": 3.77}

#: result-file groups: name -> (file patterns relative to the repository root, merge=)
GROUPS = {
    "go_nopriors": (["results/2026-12-14/mcd_go_nopriors.json"], None),
    "go_default": (["results/2026-12-14/mcd_go_default.json"], None),
    "bilstm_150": (["results/2026-12-15/mcd_bilstm_150ep_seed*.json"], None),
    "mamba_20": (["results/2026-12-14/mcd_mamba_20ep_seed*.json"], None),
    "mamba_150": (["results/2026-12-14/mcd_mamba_150ep_seed0.json"], None),
    "learner": (["results/2026-12-1?/mcd_mamba_go_prior_mcd_seed*.json"], None),
    "prior_jump": (["results/2026-12-13/mcd_go_power_prior_jump_seed*.json"], None),
    "prior_time": (["results/2026-12-1?/mcd_go_power_prior_time_seed*.json"], None),
    "prior_time_stitch": (["results/2026-12-14/mcd_go_power_prior_time_stitch_seed*.json"], None),
    "best": (["results/2026-12-14/mcd_go_power_place_prior_time_stitch_seed*.json"], None),
    "run_best": (["results/2026-12-20/mcd_best_seed*.json", "results/2026-12-21/mcd_best_seed*.json"], None),
    "run_go": (["results/2026-12-20/recipe_go_seed*.json"], None),
    "run_online": (["results/2026-12-22/mcd_best_online_gate_seed[0-9].json"], None),
    # recipe=mcd_best on the learners of run_online's files: seeds 2-4 as run, seeds 0 and 1 with
    # the learners fitted again for the online recipe (+reuse.learner; theirs of run_best are gone)
    "run_best_paired": (["results/2026-12-21/mcd_best_seed[0-9].json", "results/2026-12-21/mcd_best_refit_seed*.json"],
                        {"mcd_best_paired": ["mcd_best", "mcd_best_refit"]}),
    # recipe=mcd_best_gtsam (the batch recipe's GO on GTSAM) on the same learners as run_best_paired, as the
    # recipe was until 2026-12-25 (go.gtsam_tol at its default 1e-5; the files record that recipe)
    "run_gtsam_tol5": (["results/2026-12-21/mcd_best_gtsam_seed*.json"], None),
    # recipe=mcd_best_gtsam as committed (go.gtsam_tol=1e-4), seed 0 with a learner fitted again
    "run_gtsam": (["results/2026-12-25/mcd_best_gtsam_refit_seed*.json"], None),
    # recipe=mcd_best_online before the online map start (its learners, seeds 0 and 1, are gone)
    "run_online_before": (["results/2026-12-21/mcd_best_online_fixed_seed*.json"], None),
    "cv_go": (["results/2026-12-21/cv_go_seed*.json"], None),
    "calibrated": (["results/2026-12-21/mcd_best_calibrated_seed*.json"], None),
    "robust_online": (["results/2026-12-21/robustness_mcd_best_online_seed*.json"], None),
    "robust_faults": (["results/2026-12-21/robustness_mcd_robust_online_seed*.json"], None),
    "robust_gtsam": (["results/2026-12-22/robustness_mcd_best_gtsam_seed*.json"], None),
    # recipe=mcd_best_online since 2026-12-22 (the learner's own jump check, the growing gate)
    "robust_online_gate": (["results/2026-12-22/robustness_mcd_best_online_gate_seed*.json"], None),
    "run_robust": (["results/2026-12-21/mcd_robust_online_seed*.json"], None),
    "run_robust_learner": (["results/2026-12-21/mcd_robust_online_learner_seed*.json"], None),
    # RoNet without the anchors: recipe=ronet_go (GO alone), recipe=ronet_hybrid and its learners alone
    "ronet_go": (["results/2026-12-24/ronet_go_seed*.json"], None),
    "ronet_hybrid": (["results/2026-12-2[45]/ronet_hybrid_seed*.json"], None),
    "ronet_hybrid_learner": (["results/2026-12-2[45]/ronet_hybrid_learner_seed*.json"], None),
    "ronet_cosine150": (["results/2026-12-14/ronet_mamba_cosine150_seed*.json"], None),
    "ronet_cosine60": (["results/2026-12-14/ronet_mamba_cosine60_seed*.json"], None),
    "ronet_bilstm_cosine30": (["results/2026-12-14/ronet_bilstm_cosine30_seed*.json"], None),
    "ronet_bilstm_150": (["results/2026-12-15/ronet_bilstm_150ep_seed*.json"], None),
    "ronet_mamba_steps": (["results/2026-12-18/ronet_mamba_150ep_seed*.json",
                           "results/2026-12-18/ronet_mamba_60ep_seed*.json"],
                          {"ronet_mamba_steps": ["ronet_mamba_150ep", "ronet_mamba_60ep"]}),
}


class Group:
    """One configuration's result files: per metric the mean, std (ddof=1) and n over its seeds,
    and each seed's value."""

    def __init__(self, name: str):
        patterns, merge = GROUPS[name]
        results = read_result_files([str(ROOT / p) for p in patterns], merge)
        groups = {r["group"] for r in results}
        if len(groups) != 1:
            raise SystemExit(f"build_results: {name}: expected one result-file group, found {sorted(groups)}")
        self.name, self.patterns = name, patterns
        self.seeds = sorted(r["seed"] for r in results if r["seed"] is not None)
        self.per_seed = {r["seed"]: r["metrics"] for r in results}
        rows = [{**dict.fromkeys(GROUP_TAGS, ""), "metric": k, "value": v,
                 "seed": -1 if r["seed"] is None else r["seed"]}
                for r in results for k, v in r["metrics"].items()]
        stats = seed_stats(pd.DataFrame(rows), seed_label=lambda x: "-" if x < 0 else str(x))
        self.stats = {row.metric: (float(row["mean"]), float(row["std"]), int(row["n"]))
                      for _, row in stats.iterrows()}

    def mean(self, metric: str) -> float:
        return self.stats[metric][0]

    def cell(self, metric: str) -> str:
        """``mean ± std`` over the seeds (``mean`` for one file)."""
        mean, std, n = self.stats[metric]
        return f"{mean:.2f} ± {std:.2f}" if n > 1 and math.isfinite(std) else f"{mean:.2f}"

    def seed(self, s: int, metric: str) -> str:
        return f"{self.per_seed[s][metric]:.2f}"

    def uncovered(self, seed: int | None = None) -> str:
        """The uncovered parts' RMSE, ntu_day_10 / ntu_night_04 (the mean over the seeds, or one seed's)."""
        if seed is None:
            return " / ".join(f"{self.mean(f'test/rmse_uncovered/{s}'):.2f}" for s in UNCOVERED)
        return " / ".join(self.seed(seed, f"test/rmse_uncovered/{s}") for s in UNCOVERED)

    def seeds_label(self) -> str:
        s = self.seeds
        if not s:
            return "–"
        if len(s) > 2 and s == list(range(s[0], s[-1] + 1)):
            return f"{s[0]}–{s[-1]}"
        return ", ".join(map(str, s))

    def files(self) -> str:
        return ", ".join(f"`{p}`" for p in self.patterns)


_cache: dict[str, Group] = {}


def group(name: str) -> Group:
    if name not in _cache:
        _cache[name] = Group(name)
    return _cache[name]


def bold(text: str, on: bool = True) -> str:
    return f"**{text}**" if on and text else text


def table(head: list[str], rows: list[list[str]], right_from: int = 1, text_last: bool = False) -> str:
    """A Markdown table: the first ``right_from`` columns (and the last with ``text_last``) left-aligned,
    the numbers right-aligned."""
    align = ["---"] * right_from + ["---:"] * (len(head) - right_from - text_last) + ["---"] * text_last
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join(align) + "|"]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines)


def seeds_name(name: str) -> str:
    g = group(name)
    return f"seed {g.seeds[0]}" if len(g.seeds) == 1 else f"seeds {g.seeds_label()}"


# --- README.md ---------------------------------------------------------------------------------

def mcd_headline() -> str:
    """The README's headline: the paper, the paper's models as trained here, our best recipe."""
    cols = [("bilstm_150", "BiLSTM, 150 epochs"), ("mamba_20", "Mamba, 20 epochs"),
            ("best", "best recipe")]
    head = ["sequence", "paper GO", "paper BiLSTM", "paper ULOC"] + [bold(f"{t}, {seeds_name(n)}", n == "best")
                                                                    for n, t in cols]
    rows = []
    for seq in MCD:
        rows.append([seq] + [f"{PAPER_MCD[m][seq]:.2f}" for m in ("GO", "BiLSTM", "ULOC")]
                    + [bold(group(n).cell(f"test/rmse/{seq}"), n == "best") for n, _ in cols])
    rows.append(["uncovered day_10 / night_04", "–", "–", "–"] + [group(n).uncovered() for n, _ in cols])
    return table(head, rows)


def mcd_best_print() -> str:
    """What ``python -m uloc run recipe=mcd_best`` (seed 0) printed at its end (the per-sequence
    table of ``uloc.tasks.run._print_summary``), from that run's result file."""
    best = group("run_best")
    lines = [f"{'sequence':<16} {'RMSE m':>9} {'paper ULOC':>12}"]
    for seq in MCD:
        lines.append(f"{seq:<16} {best.per_seed[0][f'test/rmse/{seq}']:>9.2f} {PAPER_MCD['ULOC'][seq]:>12.2f}")
    return "```\n" + "\n".join(lines) + "\n```"


def mcd_best_range() -> str:
    best = group("best")
    ours = " / ".join(best.cell(f"test/rmse/{s}") for s in MCD)
    paper = " / ".join(f"{PAPER_MCD['ULOC'][s]:.2f}" for s in MCD)
    per_seed = "; ".join(f"seed {s} " + " / ".join(best.seed(s, f"test/rmse/{q}") for q in MCD)
                         for s in best.seeds)
    return (f"Over {seeds_name('best')} of the committed files: **{ours} m** against the paper's "
            f"ULOC {paper} m ({per_seed}).")


def _over(g: Group, seeds: list[int], metric: str) -> str:
    """``mean ± std`` of ``metric`` over ``seeds`` of ``g`` (ddof=1, as ``seed_stats``; one seed:
    its value)."""
    values = [g.per_seed[s][metric] for s in seeds]
    if len(values) == 1:
        return f"{values[0]:.2f}"
    return f"{statistics.mean(values):.2f} ± {statistics.stdev(values):.2f}"


def _per_seed(g: Group, seeds: list[int], metric: str) -> str:
    return " / ".join(g.seed(s, metric) for s in seeds)


def _uncovered_over(g: Group, seeds: list[int]) -> str:
    return " / ".join(f"{statistics.mean(g.per_seed[s][f'test/rmse_uncovered/{q}'] for s in seeds):.2f}"
                      for q in UNCOVERED)


def _seeds_text(seeds: list[int]) -> str:
    if len(seeds) > 2 and seeds == list(range(seeds[0], seeds[-1] + 1)):
        return f"seeds {seeds[0]}–{seeds[-1]}"
    return ("seed " if len(seeds) == 1 else "seeds ") + ", ".join(map(str, seeds))


def mcd_run_seeds() -> str:
    """The ``run`` result files: recipe=mcd_best over its seeds (and each seed's value) against
    the two-step files of the same seeds, and recipe=go (the geometry alone)."""
    run, old, go = group("run_best"), group("best"), group("run_go")
    seeds = run.seeds
    label = _seeds_text(seeds)
    head = ["sequence", f"`run recipe=mcd_best`, {label}", "per seed", f"two-step files, {label}",
            f"`run recipe=go`, {seeds_name('run_go')}", "paper ULOC"]
    rows = []
    for seq in MCD:
        key = f"test/rmse/{seq}"
        rows.append([seq, _over(run, seeds, key), _per_seed(run, seeds, key), _over(old, seeds, key),
                     go.cell(key), f"{PAPER_MCD['ULOC'][seq]:.2f}"])
    rows.append(["frame G, overall", _over(run, seeds, "test/rmse_G"), _per_seed(run, seeds, "test/rmse_G"),
                 _over(old, seeds, "test/rmse_G"), go.cell("test/rmse_G"), "–"])
    rows.append(["uncovered day_10 / night_04 (mean)", _uncovered_over(run, seeds), "–", _uncovered_over(old, seeds),
                 go.uncovered(), "–"])
    return table(head, rows)


def mcd_online() -> str:
    """recipe=mcd_best_online over its seeds (paper metric, each seed's value, frame G) beside
    recipe=mcd_best on the same learners, the worst seed's online/batch ratio, and the paper's ULOC."""
    on, run = group("run_online"), group("run_best_paired")
    seeds = [s for s in on.seeds if s in run.per_seed]
    label = _seeds_text(seeds)
    head = ["sequence", f"online, {label}", "per seed", "online frame G", f"batch (`mcd_best`), {label}",
            "online ÷ batch, worst seed", "paper ULOC"]
    rows = []
    for seq in MCD:
        key = f"test/rmse/{seq}"
        worst = max(on.per_seed[s][key] / run.per_seed[s][key] for s in seeds)
        rows.append([seq, _over(on, seeds, key), _per_seed(on, seeds, key), _over(on, seeds, f"test/rmse_G/{seq}"),
                     _over(run, seeds, key), f"{worst:.2f}×", f"{PAPER_MCD['ULOC'][seq]:.2f}"])
    rows.append(["uncovered day_10 / night_04 (mean)", _uncovered_over(on, seeds), "–", "–",
                 _uncovered_over(run, seeds), "–", "–"])
    return table(head, rows)


def mcd_gtsam() -> str:
    """recipe=mcd_best_gtsam (as it was until 2026-12-25: go.gtsam_tol 1e-5) over its seeds beside
    recipe=mcd_best (scipy) on the same learners:
    the mean, each seed's value, and the worst seed's GTSAM/scipy ratio."""
    gt, run = group("run_gtsam_tol5"), group("run_best_paired")
    seeds = [s for s in gt.seeds if s in run.per_seed]
    label = _seeds_text(seeds)
    head = ["sequence", f"GTSAM (`mcd_best_gtsam`, `go.gtsam_tol=1e-5`), {label}", "per seed", f"scipy (`mcd_best`), {label}",
            "per seed", "GTSAM ÷ scipy, worst seed", "paper ULOC"]
    rows = []
    for seq in MCD:
        key = f"test/rmse/{seq}"
        worst = max(gt.per_seed[s][key] / run.per_seed[s][key] for s in seeds)
        rows.append([seq, _over(gt, seeds, key), _per_seed(gt, seeds, key), _over(run, seeds, key),
                     _per_seed(run, seeds, key), f"{worst:.2f}×", f"{PAPER_MCD['ULOC'][seq]:.2f}"])
    rows.append(["frame G, overall", _over(gt, seeds, "test/rmse_G"), _per_seed(gt, seeds, "test/rmse_G"),
                 _over(run, seeds, "test/rmse_G"), _per_seed(run, seeds, "test/rmse_G"), "–", "–"])
    return table(head, rows)


#: every MCD sequence of our copy, training then test, as cv's folds hold them out
MCD_ALL = ("ntu_day_04", "ntu_day_05", "ntu_day_06", "ntu_day_09", "ntu_night_03", "ntu_night_09", "ntu_night_12",
           *MCD)


def mcd_cv() -> str:
    """The best recipe cross-validated (leave one sequence out) per held-out sequence and seed,
    the batch recipe on GTSAM with the same folds' learners, and recipe=go's cv."""
    m = _first_seed("cv_go")
    runs = _cv_runs(("mcd_best", "mcd_best_gtsam"))
    seeds = [s for s in CV_SEEDS if runs["mcd_best", s]]
    label = " / ".join(map(str, seeds))

    def cell(name: str, seq: str) -> str:
        values = [next((d["metrics"][f"test/rmse/{seq}"] for d in runs[name, s].values() if seq in d["fold"]["test"]),
                       None) for s in seeds]
        return " / ".join("–" if v is None else f"{v:.2f}" for v in values)

    def mean(name: str) -> str:
        out = []
        for s in seeds:
            values = [d["metrics"][f"test/rmse/{d['fold']['test'][0]}"] for d in runs[name, s].values()]
            out.append(f"{statistics.mean(values):.2f} ({max(values):.2f})" + ("" if len(values) == 11 else
                                                                             f" [{len(values)}]") if values else "–")
        return " / ".join(out)

    head = ["held-out sequence", f"`mcd_best`, seeds {label}", f"`mcd_best_gtsam`, seeds {label}", "GO"]
    rows = [[seq, cell("mcd_best", seq), cell("mcd_best_gtsam", seq), f"{m[f'test/rmse/{seq}']:.2f}"] for seq in MCD_ALL]
    rows.append(["**mean** (worst) [folds]", mean("mcd_best"), mean("mcd_best_gtsam"),
                 f"**{m['test/rmse']:.2f}** ({m['test/rmse_max']:.2f})"])
    return table(head, rows)


#: one result file per cv fold and seed: the folds of ``cv recipe=mcd_best folds=loso`` (name
#: ``mcd_best``), ``recipe=<name>`` run on such a fold with that fold's learner (``+reuse.learner``)
#: and that learner stage alone (``mcd_best_learner``)
CV_BEST_ANY = "results/2026-12-2[0-9]/cv_{name}_fold*_seed{seed}.json"
CV_SEEDS = (0, 1, 2)
#: the finished folds of seed 0, and the same-learner runs of seed 0 by name
CV_BEST_FOLDS = CV_BEST_ANY.format(name="mcd_best", seed=0)
CV_SAME_LEARNER = CV_BEST_ANY.format(name="{name}", seed=0)


def _by_fold(pattern: str) -> dict[int, dict]:
    return {d["fold"]["index"]: d for d in (json.loads(f.read_text()) for f in sorted(ROOT.glob(pattern)))}


def _cv_runs(names) -> dict[tuple[str, int], dict[int, dict]]:
    """(name, seed) -> the fold files of that name and seed by fold index (see ``CV_BEST_ANY``)."""
    return {(n, s): _by_fold(CV_BEST_ANY.format(name=n, seed=s)) for n in names for s in CV_SEEDS}


def mcd_cv_best() -> str:
    """The finished folds of the best recipe's cross-validation (seed 0), each beside recipe=go's
    same fold and, where recorded, the fold's learner alone and the batch recipe on GTSAM and the
    online recipe with that learner."""
    g = _first_seed("cv_go")
    same = {name: _by_fold(CV_SAME_LEARNER.format(name=name))
            for name in ("mcd_best_learner", "mcd_best_gtsam", "mcd_best_online")}
    rows = []
    for i, d in sorted(_by_fold(CV_BEST_FOLDS).items()):
        (seq,), m = d["fold"]["test"], d["metrics"]
        other = [f"{same[name][i]['metrics'][f'test/rmse/{seq}']:.2f}" if i in same[name] else "–" for name in same]
        rows.append([str(i), seq, f"{m[f'test/rmse/{seq}']:.2f}", f"{m[f'test/rmse_G/{seq}']:.2f}", *other,
                     f"{g[f'test/rmse/{seq}']:.2f}"])
    return table(["fold", "held-out sequence", "`mcd_best`, cv, seed 0 (paper metric)", "(frame G)", "its learner alone",
                  "`mcd_best_gtsam`, its learner", "`mcd_best_online`, its learner", "GO, cv"], rows, right_from=2)


def mcd_cv_seeds() -> str:
    """The best recipe's cv folds over seeds 0-2 (each cell "seed 0 / seed 1 / seed 2", "–" where
    that fold and seed has not run), beside each fold's learner alone and the GTSAM and online
    recipes on it."""
    names = ("mcd_best", "mcd_best_learner", "mcd_best_gtsam", "mcd_best_online")
    runs = _cv_runs(names)
    folds = sorted({i for (n, _), by in runs.items() if n == "mcd_best" for i in by})
    rows = []
    for i in folds:
        seq = next(by[i]["fold"]["test"][0] for (n, _), by in runs.items() if i in by)
        cells = [" / ".join(f"{runs[n, s][i]['metrics'][f'test/rmse/{seq}']:.2f}" if i in runs[n, s] else "–"
                            for s in CV_SEEDS) for n in names]
        rows.append([str(i), seq, *cells])
    done = [len(runs["mcd_best", s]) for s in CV_SEEDS]
    label = " / ".join(map(str, CV_SEEDS))
    return table(["fold", "held-out sequence", f"`mcd_best`, cv, seeds {label}", f"its learner alone, seeds {label}",
                  f"`mcd_best_gtsam`, its learner, seeds {label}", f"`mcd_best_online`, its learner, seeds {label}"],
                 rows, right_from=2) + (
        f"\n\nFolds run per seed: {' / '.join(map(str, done))} of 11.")


def mcd_calibrated() -> str:
    """recipe=mcd_best_calibrated per seed beside recipe=mcd_best's same seeds (and the ratio)."""
    cal, run = group("calibrated"), group("run_best")
    head = ["sequence"] + [f"{t}, seed {s}" for s in cal.seeds for t in ("anchor-free", "surveyed", "ratio")] + [
        "paper ULOC"]
    rows = []
    for seq in MCD:
        key = f"test/rmse/{seq}"
        cells = []
        for s in cal.seeds:
            a, b = cal.per_seed[s][key], run.per_seed[s][key]
            cells += [f"{a:.2f}", f"{b:.2f}", f"{a / b:.2f}×"]
        rows.append([seq] + cells + [f"{PAPER_MCD['ULOC'][seq]:.2f}"])
    return table(head, rows)


#: the robustness grid's scenarios in the order of the table
def _scenarios(metrics: dict) -> list[str]:
    return list(dict.fromkeys(k.split("/")[2] for k in metrics if k.startswith("test/rmse/") and k.count("/") >= 3))


def _first_seed(name: str) -> dict:
    g = group(name)
    return g.per_seed[g.seeds[0]] if g.seeds else next(iter(g.per_seed.values()))


def _robustness(name: str, other: str | None = None, other_title: str = "") -> str:
    """A robustness run (one seed's learner): per scenario the recipe's RMSE per test sequence,
    its worst ratio to the clean run, the learner alone's mean over them (and the same two for
    ``other``'s run, side by side)."""
    m = _first_seed(name)
    o = _first_seed(other) if other else None
    head = ["scenario"] + list(MCD) + ["worst × clean", "learner alone, mean"]
    if o is not None:
        head += [f"{other_title}: worst × clean", f"{other_title}: learner alone, mean"]

    def summary(d: dict, scen: str) -> list[str]:
        if f"test/rmse/{scen}/{MCD[0]}" not in d:
            return ["–", "–"]
        ratio = max(d[f"test/rmse/{scen}/{q}"] / d[f"test/rmse/clean/{q}"] for q in MCD)
        return [f"{ratio:.2f}", f"{sum(d[f'test/rmse/{scen}/{q}/learner'] for q in MCD) / len(MCD):.2f}"]

    rows = []
    for scen in _scenarios(m):
        rows.append([scen] + [f"{m[f'test/rmse/{scen}/{q}']:.2f}" for q in MCD] + summary(m, scen)
                    + (summary(o, scen) if o is not None else []))
    return table(head, rows)


def mcd_robust_online() -> str:
    """recipe=mcd_robust_online per seed beside recipe=mcd_best_online's same seeds as it was when
    they ran, before the online map start (clean test split)."""
    rob, alone, on = group("run_robust"), group("run_robust_learner"), group("run_online_before")
    seeds = [s for s in rob.seeds if s in on.seeds]
    head = (["sequence"] + [f"`mcd_robust_online`, seed {s}" for s in seeds] + [f"its learner alone, seed {s}" for s in seeds]
            + [f"`mcd_best_online` before the online map start, seed {s}" for s in seeds] + ["paper ULOC"])
    rows = [[q] + [rob.seed(s, f"test/rmse/{q}") for s in seeds] + [alone.seed(s, f"test/rmse/{q}") for s in seeds]
            + [on.seed(s, f"test/rmse/{q}") for s in seeds] + [f"{PAPER_MCD['ULOC'][q]:.2f}"] for q in MCD]
    return table(head, rows)


def mcd_robustness() -> str:
    """robustness of recipe=mcd_best_online (seed 0's learner)."""
    return _robustness("robust_online")


def mcd_robustness_faults() -> str:
    """robustness of recipe=mcd_robust_online (its seed 0 learner), beside mcd_best_online's."""
    return _robustness("robust_faults", "robust_online", "mcd_best_online")


def mcd_robustness_gtsam() -> str:
    """robustness of recipe=mcd_best_gtsam (the batch recipe on GTSAM, seed 0's learner), beside
    mcd_best_online's with the same learner."""
    return _robustness("robust_gtsam", "robust_online", "mcd_best_online")


def mcd_robustness_online_gate() -> str:
    """robustness of recipe=mcd_best_online as it is since 2026-12-22 (seed 0's learner), beside
    the same recipe's run of 2026-12-21 with that learner."""
    return _robustness("robust_online_gate", "robust_online", "`mcd_best_online` of 2026-12-21")


def ronet_headline() -> str:
    ours, bilstm = group("ronet_cosine150"), group("ronet_bilstm_150")
    return (f"RoNet (centimetres, both test files; trained on three of its validation files, its "
            f"training files being absent): our Mamba recipe, `python -m uloc fit "
            f"experiment=ronet_cosine150 seed=<s>`, **{ours.cell('test/rmse_cm')}** over {seeds_name('ronet_cosine150')} "
            f"({ours.mean('test/rmse_cm'):.3f} unrounded; chosen on these test files, "
            f"as RoNet has no hold-out) against the paper's ULOC {PAPER_RONET['ULOC']:.2f}; the paper's BiLSTM as trained here (150 epochs) "
            f"{bilstm.cell('test/rmse_cm')} against the paper's {PAPER_RONET['BiLSTM']:.2f} "
            f"([results](docs/results.md#ronet)).")


# --- docs/results.md ---------------------------------------------------------------------------

def mcd_main() -> str:
    cols = [("go_nopriors", "GO, no priors"), ("go_default", "GO (default)"),
            ("bilstm_150", "BiLSTM, 150 epochs"), ("mamba_20", "Mamba, 20 epochs"),
            ("mamba_150", "Mamba, 150 epochs"),
            ("learner", "Mamba + Gaussian head, cosine LR, 20 epochs"), ("best", "best recipe")]

    def title(name: str, text: str) -> str:
        return bold(text if not group(name).seeds else f"{text}, {seeds_name(name)}", name == "best")

    head = ["sequence", "paper GO", "paper BiLSTM", "paper ULOC"] + [title(n, t) for n, t in cols]
    rows = []
    for seq in MCD:
        rows.append([seq] + [f"{PAPER_MCD[m][seq]:.2f}" for m in ("GO", "BiLSTM", "ULOC")]
                    + [bold(group(n).cell(f"test/rmse/{seq}"), n == "best") for n, _ in cols])
    rows.append(["uncovered day_10 / night_04 (mean)", "–", "–", "–"] + [group(n).uncovered() for n, _ in cols])
    rows.append(["overall (all test windows)", "–", "–", "–"] + [group(n).cell("test/rmse") for n, _ in cols])
    return table(head, rows)


def mcd_best_seeds() -> str:
    best = group("best")
    head = (["sequence"] + [f"seed {s}" for s in best.seeds]
            + [f"**mean ± std, {seeds_name('best')}**", "frame G", "paper ULOC"])
    rows = []
    for seq in MCD:
        rows.append([seq] + [best.seed(s, f"test/rmse/{seq}") for s in best.seeds]
                    + [bold(best.cell(f"test/rmse/{seq}")), best.cell(f"test/rmse_G/{seq}"),
                       f"{PAPER_MCD['ULOC'][seq]:.2f}"])
    rows.append(["uncovered day_10 / night_04"] + [best.uncovered(s) for s in best.seeds]
                + [best.uncovered(), "", "–"])
    return table(head, rows)


#: the steps from the learner alone to the best recipe: (group, what the step adds)
STEPS = [
    ("learner", "the learner alone"),
    ("prior_jump", "GO + power range model + the learner as prior, without its jumps "
                   "(`ranging.model=power learned=... seed=<s>`; Ideas 4, 5, 8)"),
    ("prior_time", "+ the motion priors per second (`go.motion_dt=time`, Idea 10)"),
    ("prior_time_stitch", "+ each window started where the last one ended (`go.sigma_stitch=0.1`, Idea 11)"),
    ("best", "+ each anchor's range spread by place (`ranging.place_cell=10`, Idea 12): **the best recipe**"),
]


def mcd_steps() -> str:
    head = ["step", "seeds"] + list(MCD) + ["uncovered day_10 / night_04", "result files (`aggregate files=...`)"]
    rows = [[text, group(n).seeds_label()] + [group(n).cell(f"test/rmse/{s}") for s in MCD]
            + [group(n).uncovered(), group(n).files()] for n, text in STEPS]
    return table(head, rows, right_from=2, text_last=True)


def ronet() -> str:
    main = group("ronet_cosine150")
    cols = [("ronet_cosine60", "60 epochs (cosine)"), ("ronet_bilstm_cosine30", "BiLSTM, 30 epochs (cosine)"),
            ("ronet_bilstm_150", "BiLSTM, 150 epochs (the paper's steps)"),
            ("ronet_mamba_steps", "Mamba, the paper's steps (seed 0: 150 epochs; 1–4: cut to 60)")]
    head = (["test file"] + [f"seed {s}" for s in main.seeds]
            + [f"**mean ± std, {seeds_name('ronet_cosine150')}**"]
            + [f"{t}, {seeds_name(n)}" for n, t in cols] + ["paper ULOC", "paper BiLSTM"])
    rows = []
    for name, key in [(f, f"test/rmse_cm/{f}") for f in RONET] + [("both", "test/rmse_cm")]:
        paper = [f"{PAPER_RONET['ULOC']:.2f}", f"{PAPER_RONET['BiLSTM']:.2f}"] if name == "both" else ["", ""]
        rows.append([name] + [main.seed(s, key) for s in main.seeds] + [bold(main.cell(key))]
                    + [group(n).cell(key) for n, _ in cols] + paper)
    return table(head, rows)



def ronet_anchor_free() -> str:
    """recipe=ronet_hybrid per seed beside its learners alone and recipe=ronet_go (no seed)."""
    hyb, alone, go = group("ronet_hybrid"), group("ronet_hybrid_learner"), group("ronet_go")
    head = (["test file"] + [f"hybrid, seed {s}" for s in hyb.seeds] + [f"**hybrid, {seeds_name('ronet_hybrid')}**",
            f"learner alone, {seeds_name('ronet_hybrid_learner')}", "GO alone (`ronet_go`)", "paper ULOC"])
    rows = []
    for name, key in [(f, f"test/rmse_cm/{f}") for f in RONET] + [("both", "test/rmse_cm")]:
        rows.append([name] + [hyb.seed(s, key) for s in hyb.seeds] + [bold(hyb.cell(key)), alone.cell(key),
                    go.cell(key), f"{PAPER_RONET['ULOC']:.2f}" if name == "both" else ""])
    return table(head, rows)


#: file -> {block name: its generator}
BLOCKS = {
    "README.md": {"mcd-headline": mcd_headline, "mcd-best-print": mcd_best_print,
                  "mcd-best-range": mcd_best_range, "ronet-headline": ronet_headline, "mcd-online": mcd_online,
                  "mcd-cv": mcd_cv},
    "docs/results.md": {"mcd-main": mcd_main, "mcd-best-seeds": mcd_best_seeds, "mcd-run": mcd_run_seeds,
                        "mcd-steps": mcd_steps, "mcd-online": mcd_online, "mcd-gtsam": mcd_gtsam,
                        "mcd-calibrated": mcd_calibrated, "mcd-cv-best": mcd_cv_best, "mcd-cv-seeds": mcd_cv_seeds,
                        "mcd-robustness": mcd_robustness, "mcd-robust-online": mcd_robust_online,
                        "mcd-robustness-faults": mcd_robustness_faults, "mcd-robustness-gtsam": mcd_robustness_gtsam,
                        "mcd-robustness-online-gate": mcd_robustness_online_gate,
                        "ronet": ronet, "ronet-anchor-free": ronet_anchor_free},
}


def rebuild(text: str, blocks: dict, where: str) -> str:
    """``text`` with each block's generated content between its markers."""
    for name, make in blocks.items():
        pattern = re.compile(rf"(<!-- results:{re.escape(name)} -->\n)(.*?)(<!-- /results:{re.escape(name)} -->)",
                             re.DOTALL)
        if len(pattern.findall(text)) != 1:
            raise SystemExit(f"build_results: {where}: expected one <!-- results:{name} --> ... "
                             f"<!-- /results:{name} --> pair")
        body = make()
        text = pattern.sub(lambda m, body=body: m.group(1) + body + "\n" + m.group(3), text)
    return text


def generated() -> dict[str, tuple[str, str]]:
    """Per file (relative to the repository root): (its committed text, the text with the tables rebuilt)."""
    out = {}
    for rel, blocks in BLOCKS.items():
        text = (ROOT / rel).read_text(encoding="utf-8")
        out[rel] = (text, rebuild(text, blocks, rel))
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="exit 1 with a diff where a file differs")
    args = parser.parse_args(argv)
    status = 0
    for rel, (old, new) in generated().items():
        if old == new:
            continue
        if args.check:
            status = 1
            sys.stdout.writelines(difflib.unified_diff(old.splitlines(keepends=True), new.splitlines(keepends=True),
                                                       f"{rel} (committed)", f"{rel} (from results/)"))
        else:
            (ROOT / rel).write_text(new, encoding="utf-8")
            print(f"rewrote the tables of {rel}")
    return status


if __name__ == "__main__":
    sys.exit(main())

"""``check-data``: a data quality report before training on a site.

    python -m uloc check-data data=mcd
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pandas as pd

from uloc.data.readers import read_mcd_csv
from uloc.errors import ULocError
from uloc.evaluation import quality
from uloc.evaluation.scoring import distance_to_training
from uloc.tasks import builders

log = logging.getLogger("uloc")


def _md(frame: pd.DataFrame, floatfmt: str = ".3f") -> str:
    cols = list(frame.columns)
    lines = ["| " + " | ".join(map(str, cols)) + " |", "|" + "---|" * len(cols)]
    for _, row in frame.iterrows():
        cells = [format(v, floatfmt) if isinstance(v, float) else str(v) for v in row]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _figures(out: Path, res, train_mid_g, test_mid_g, dist, site) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    A = res.shape[2]
    fig, axes = plt.subplots(2, (A + 1) // 2, figsize=(3 * ((A + 1) // 2), 5), squeeze=False)
    for a in range(A):
        ax = axes.flat[a]
        r = res[:, :, a].ravel()
        r = r[np.isfinite(r)]
        ax.hist(np.clip(r, -5, 5), bins=60)
        ax.set_title(f"anchor {a} (n={len(r)})", fontsize=9)
        ax.set_xlabel("range - distance [m]", fontsize=8)
    for ax in list(axes.flat)[A:]:
        ax.axis("off")
    fig.tight_layout()
    paths.append(out / "range_residuals.png")
    fig.savefig(paths[-1], dpi=100)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(8, 6))
    if site is not None and site.map_image is not None and site.map_extent is not None:
        ax.imshow(plt.imread(site.map_image), extent=site.map_extent, origin="upper", alpha=0.6)
    ax.plot(train_mid_g[:, 0], train_mid_g[:, 1], ",", color="0.3", label="training positions")
    for name, q in test_mid_g.items():
        sc = ax.scatter(q[:, 0], q[:, 1], c=dist[name], s=3, cmap="magma_r", vmin=0, vmax=30)
    if test_mid_g:
        fig.colorbar(sc, ax=ax, label="distance to the nearest training position [m]")
    if site is not None:
        ax.scatter(site.anchors[:, 0], site.anchors[:, 1], marker="^", c="tab:blue", s=50, label="anchors")
    ax.set_aspect("equal")
    ax.legend(loc="best", fontsize=8)
    ax.set_title("Coverage of the test paths by the training paths")
    paths.append(out / "coverage_map.png")
    fig.savefig(paths[-1], dpi=110, bbox_inches="tight")
    plt.close(fig)
    return paths


def check_data(cfg):
    dm = builders.build_datamodule(cfg.data)
    if hasattr(dm, "prepare_data"):
        dm.prepare_data()
    seqs = {role: dm.load_sequences(role) for role in ("train", "val", "test")}
    every = [s for role in ("train", "val", "test") for s in seqs[role]]
    if not every:
        raise ULocError(f"check-data: data={dm.name} lists no sequences that are present")
    site = dm.site() if hasattr(dm, "site") else None
    tags = list(dm.tag_index)
    label_in_l = getattr(dm, "label_source", "") == "slamprior"
    to_g = dm.label_to_g(site) if site is not None else (lambda p: p)
    out = Path(str(cfg.paths.output_dir))
    out.mkdir(parents=True, exist_ok=True)
    lines = [f"# Data quality report: {dm.name}", ""]

    # each label file is read once: the sequences loaded above, the others on first use
    loaded = {s.path: s for s in every}

    def load(path: Path):
        if str(path) not in loaded:
            loaded[str(path)] = read_mcd_csv(path)
        return loaded[str(path)]

    base = Path(str(dm.root)).expanduser().resolve() / dm.subdir if hasattr(dm, "subdir") else None
    # positions in G for the range checks: the survey-grade truth where the data has it
    pos_parts, range_parts, used_truth = [], [], 0
    for s in every:
        gt = base / "gndtruth" / f"{s.name}_packed.csv" if base is not None else None
        if gt is not None and gt.is_file():
            g = load(gt)
            pos_parts.append(g.pos[:, tags])
            range_parts.append(g.ranges[:, tags])
            used_truth += 1
        else:
            pos_parts.append(to_g(s.pos[:, tags]))
            range_parts.append(s.ranges[:, tags])
    pos_g, ranges = np.concatenate(pos_parts), np.concatenate(range_parts)
    positions = ("the gndtruth positions (frame G)" if used_truth == len(every) else
                 f"the {getattr(dm, 'label_source', 'labelled')} positions"
                 f"{' mapped into G with T_G_L' if label_in_l and site is not None else ''}")
    if site is not None and len(site.anchors) == ranges.shape[2]:
        anchors, source = site.anchors, "surveyed (site.yaml, frame G)"
    else:
        from uloc.baselines.calibration import calibrate_anchors

        cal = calibrate_anchors(pos_g, ranges)
        anchors, source = cal.anchors, "self-calibrated from the labels (ID swaps cannot show against these)"
    dist = quality.distances(pos_g, anchors)
    res = quality.residuals(pos_g, ranges, anchors, dist)
    table = quality.residual_table(res)
    finite = res[np.isfinite(res)]
    overall_median = float(np.median(np.abs(finite))) if len(finite) else float("nan")
    lines += ["## 1. Range consistency", "", f"Anchors: {source}. Residual = range - distance from the tag "
              f"position to the anchor, with {positions}.", "",
              f"Median |residual| over all {len(finite):,} ranges: **{overall_median:.3f} m**; "
              f"within 1 m: {np.mean(np.abs(finite) <= 1):.1%}.", "", _md(table), ""]
    flagged = table[table.get("flag", False) == True]  # noqa: E712
    assign, listed, best, proposed, _ = quality.id_permutation(pos_g, ranges, anchors)
    swap_text = "none"
    if proposed:
        moves = [f"column {c} -> anchor {assign[c]}" for c in range(len(assign)) if assign[c] != c]
        swap_text = "; ".join(moves)
        lines += [f"**Proposed anchor ID permutation**: {swap_text} (median |residual| {listed:.3f} m as listed, "
                  f"{best:.3f} m after).", ""]
    else:
        lines += [f"Anchor IDs: the listed assignment explains the ranges best (median |residual| {listed:.3f} m).", ""]

    # per sequence: each anchor's bias against its own other drives, and anchors never heard
    cuts = np.cumsum([len(s) for s in every])[:-1]
    names = [s.name for s in every]
    health = (quality.anchor_health(dict(zip(names, np.split(res, cuts), strict=True)),
                                    dict(zip(names, np.split(dist, cuts), strict=True)))
              if len(every) > 1 else pd.DataFrame(columns=["flag"]))
    faults = health[health["flag"] != ""]
    lines += ["### Anchor faults per sequence", "", "An anchor whose median residual in one sequence differs from "
              "its median over the other sequences by more than 0.5 m (its bias estimate), or that is heard in under "
              "1 % of the rows closer to it than the other sequences' median distance when heard (dead).", ""]
    lines += ([_md(faults[["sequence", "anchor", "heard_share", "expected_rows", "heard_when_expected", "count",
                           "median", "others_median", "bias", "flag"]]), ""] if len(faults) else ["None.", ""])

    # 2. label frames
    frames = []
    if base is not None and site is not None:
        for s in every:
            sp, gt = base / "slamprior" / f"{s.name}_packed.csv", base / "gndtruth" / f"{s.name}_packed.csv"
            if not (sp.is_file() and gt.is_file()):
                continue
            a, b = load(sp), load(gt)
            row = {"sequence": s.name}
            for label, p, r in (("slamprior as is (L)", a.pos, a.ranges), ("slamprior -> G (T_G_L)", site.to_g(a.pos), a.ranges),
                                ("gndtruth (G)", b.pos, b.ranges)):
                rr = quality.residuals(p, r, site.anchors)
                row[label] = float(np.nanmedian(np.abs(rr)))
            frames.append(row)
    if frames:
        lines += ["## 2. Label frames", "", "Median |range residual| [m] against the surveyed anchors under each "
                  "label source: a frame mix-up shows as a large value.", "", _md(pd.DataFrame(frames)), ""]

    # 3. coverage
    train_mid = np.concatenate([s.pos[:, tags].mean(1) for s in seqs["train"]]) if seqs["train"] else None
    radius = dm.coverage_radius or 10.0
    dist, cov = {}, None
    test_mid_g = {}
    if train_mid is not None and seqs["test"]:
        test_mid = {s.name: s.pos[:, tags].mean(1) for s in seqs["test"]}
        cov = quality.coverage(train_mid, test_mid, radius)
        dist = {n: distance_to_training(train_mid, q) for n, q in test_mid.items()}
        test_mid_g = {n: to_g(q) for n, q in test_mid.items()}
        lines += ["## 3. Coverage", "", f"Distance of each test position to the nearest training position; "
                  f"fraction beyond {radius:g} m.", "", _md(cov), ""]

    # 4. visibility
    vis = pd.DataFrame([quality.visibility(s.name, s.t, s.ranges[:, tags], dm.bin_s) for s in every])
    lines += ["## 4. Visibility", "", "Anchors heard per 50 ms bin and per 1 s window, time gaps, and the fraction "
              "of bins in which each anchor is heard.", "", _md(vis, ".2f"), ""]

    figs = _figures(out, res, to_g(train_mid) if train_mid is not None else np.zeros((0, 3)), test_mid_g, dist, site)
    lines += ["## Figures", ""] + [f"![{p.stem}]({p.name})" for p in figs]
    report = out / "report.md"
    report.write_text("\n".join(lines) + "\n")

    print(f"[uloc] check-data {dm.name}: {len(every)} sequences, {len(finite):,} ranges")
    print(f"  range residual against the {source.split(' (')[0]} anchors: median |r| {overall_median:.3f} m")
    print(f"  inconsistent tag/anchor pairs: {', '.join(f'tag {r.tag} anchor {r.anchor}' for r in flagged.itertuples()) or 'none'}")
    print(f"  proposed anchor ID permutation: {swap_text}")
    print("  anchor faults: " + ("; ".join(f"{r.sequence} anchor {r.anchor} {r.flag}" for r in faults.itertuples())
                                 or "none"))
    if cov is not None:
        print("  coverage: " + ", ".join(f"{r.sequence} {r[f'beyond_{radius:g}m']:.0%} beyond {radius:g} m"
                                         for _, r in cov.iterrows()))
    print(f"  visibility: bins with < 3 anchors {vis.bins_under_3.mean():.1%} on average; "
          f"largest gap {vis.max_gap_s.max():.2f} s")
    print(f"[uloc] report: {report}")
    metrics = {"quality/median_abs_residual_m": overall_median, "quality/swap_proposed": float(proposed),
               "quality/anchor_faults": float(len(faults))}
    return metrics, {"report": report, "residual_table": table, "assignment": assign, "proposed": proposed,
                     "anchor_health": health,
                     "coverage": cov, "visibility": vis}

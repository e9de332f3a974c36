"""Text tables of a test run's scores, as the tasks print them."""

from __future__ import annotations

#: table columns: (heading, metric key prefix)
COLUMNS = [("RMSE", "rmse"), ("RMSE_G", "rmse_G"), ("RMSE_G_xy", "rmse_G_xy"),
           ("uncov.", "frac_uncovered"), ("covered", "rmse_covered"), ("uncovered", "rmse_uncovered")]


def format_table(metrics: dict[str, float], names: list[str], counts: dict[str, int], unit: str) -> str:
    """Per-sequence table of the test metrics present (RMSE in ``unit``; ``uncov.`` a fraction)."""
    base = "rmse" if unit == "m" else f"rmse_{unit}"
    cols = [(h, base if k == "rmse" else k) for h, k in COLUMNS if f"test/{base if k == 'rmse' else k}" in metrics]
    width = max([len("overall"), *(len(n) for n in names)])
    head = f"{'sequence':<{width}}  {'windows':>8}" + "".join(f"  {h:>10}" for h, _ in cols)
    lines = [head, "-" * len(head)]
    for name in [*names, None]:
        if name is None:
            lines.append("-" * len(head))
        suffix = "" if name is None else f"/{name}"
        count = sum(counts.values()) if name is None else counts.get(name, 0)
        cells = "".join(f"  {metrics.get(f'test/{k}{suffix}', float('nan')):>10.3f}" for _, k in cols)
        lines.append(f"{name or 'overall':<{width}}  {count:>8}{cells}")
    return "\n".join(lines)


def format_uncertainty(metrics: dict[str, float], unit: str, prefix: str = "test/") -> str:
    """One line per uncertainty score of the Gaussian head (observed vs nominal coverage)."""
    m = {k[len(prefix):]: v for k, v in metrics.items() if k.startswith(prefix)}
    return (f"uncertainty (tag midpoint): NLL {m['nll']:.3f} nats (metres); inside the 1σ region "
            f"{100 * m['cover_1sigma']:.1f} % (nominal {100 * m['cover_1sigma_nominal']:.1f} %), 2σ "
            f"{100 * m['cover_2sigma']:.1f} % ({100 * m['cover_2sigma_nominal']:.1f} %), ±1σ per axis "
            f"{100 * m['cover_axis_1sigma']:.1f} % ({100 * m['cover_axis_1sigma_nominal']:.1f} %); "
            f"sharpness (RMS σ) {m['sharpness']:.3f} {unit}")

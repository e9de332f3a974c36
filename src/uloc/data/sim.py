"""A small UWB simulator writing the packed MCD layout: the no-download demo and test data.

Anchors at fixed positions, a vehicle driving a smooth random path with two tags 0.80 m apart,
ranges with Gaussian noise, a positive NLOS bias on some ranges, a maximum range and random
dropouts, 50 ms bins with occasional 100 ms gaps. Files go to ``<root>/sim/gndtruth`` (truth)
and ``<root>/sim/slamprior`` (truth plus a slowly varying bias, like prior-map labels), so the
MCD reader, label sources and ablations all work on it.
"""

from __future__ import annotations

import json
import logging
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import yaml

from uloc.data.mcd import MCDDataModule
from uloc.data.readers import write_mcd_rows
from uloc.errors import ULocError

log = logging.getLogger(__name__)


@dataclass
class SimConfig:
    n_anchors: int = 10
    width: float = 120.0  # m, x extent of the site
    height: float = 80.0  # m, y extent
    speed: float = 3.0  # m/s
    lever: float = 0.80  # m between the two tags
    noise_std: float = 0.10  # m
    nlos_prob: float = 0.15
    nlos_bias: float = 1.5  # m, mean of the exponential NLOS bias
    max_range: float = 70.0  # m
    dropout: float = 0.3
    gap_prob: float = 0.01  # chance that a bin is missing (a 100 ms gap)
    bin_s: float = 0.05


def sim_anchors(cfg: SimConfig, rng: np.random.Generator) -> np.ndarray:
    xy = rng.uniform([0, 0], [cfg.width, cfg.height], size=(cfg.n_anchors, 2))
    z = rng.uniform(1.0, 8.0, size=(cfg.n_anchors, 1))
    return np.concatenate([xy, z], axis=1)  # (A, 3)


def sim_path(cfg: SimConfig, n_rows: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Centre positions (T, 3) and headings (T,) of a smooth random drive inside the site."""
    pos = np.zeros((n_rows, 3))
    heading = np.zeros(n_rows)
    p = rng.uniform([0.2 * cfg.width, 0.2 * cfg.height], [0.8 * cfg.width, 0.8 * cfg.height])
    h = rng.uniform(-np.pi, np.pi)
    turn = 0.0
    for i in range(n_rows):
        turn = 0.95 * turn + rng.normal(0.0, 0.02)
        h += turn
        step = cfg.speed * cfg.bin_s * np.array([np.cos(h), np.sin(h)])
        nxt = p + step
        if not (0 <= nxt[0] <= cfg.width and 0 <= nxt[1] <= cfg.height):
            h += np.pi * rng.uniform(0.6, 1.0)  # turn back inside
            nxt = np.clip(p, [0, 0], [cfg.width, cfg.height])
        p = nxt
        pos[i] = [p[0], p[1], 0.5]
        heading[i] = h
    return pos, heading


def sim_sequence(cfg: SimConfig, anchors: np.ndarray, n_rows: int, rng: np.random.Generator,
                 t0: float = 1.6e9) -> tuple[np.ndarray, np.ndarray]:
    """Rows of one sequence in the packed layout: (truth rows, slamprior rows), each (T, 67)."""
    centre, heading = sim_path(cfg, n_rows, rng)
    half = 0.5 * cfg.lever * np.stack([np.cos(heading), np.sin(heading), np.zeros(n_rows)], axis=1)
    tags = np.stack([centre + half, centre - half], axis=1)  # (T, 2, 3)
    dist = np.linalg.norm(tags[:, :, None, :] - anchors[None, None], axis=-1)  # (T, 2, A)
    nlos = rng.random(dist.shape) < cfg.nlos_prob
    meas = dist + rng.normal(0.0, cfg.noise_std, dist.shape) + nlos * rng.exponential(cfg.nlos_bias, dist.shape)
    heard = (dist < cfg.max_range) & (rng.random(dist.shape) > cfg.dropout)
    meas = np.where(heard, np.maximum(meas, 0.01), 0.0)
    rss = np.where(heard, -60.0 - 20.0 * np.log10(np.maximum(dist, 1.0)) + rng.normal(0, 1, dist.shape), -200.0)
    fps = np.where(heard, rss - 2.0 - 8.0 * nlos + rng.normal(0, 1, dist.shape), -200.0)
    steps = np.where(rng.random(n_rows) < cfg.gap_prob, 2, 1) * cfg.bin_s
    t = t0 + np.cumsum(steps)
    uwb = np.stack([meas, fps, rss], axis=-1).reshape(n_rows, -1)  # (T, 2*A*3), tag-major
    keep = heard.any(axis=(1, 2))  # the published files drop rows without any range
    truth = np.concatenate([t[:, None], tags.reshape(n_rows, 6), uwb], axis=1)[keep]
    # prior-map labels: truth plus a bias that drifts slowly along the path (mostly in z)
    bias = np.stack([0.2 * np.sin(centre[:, 0] / 15.0), 0.2 * np.cos(centre[:, 1] / 15.0),
                     0.8 * np.sin(centre[:, 0] / 30.0)], axis=1)
    prior = truth.copy()
    prior[:, 1:7] += np.tile(bias[keep], 2)
    return truth, prior


def write_sim_dataset(root: str | Path, sequences: dict[str, int], seed: int = 0,
                      cfg: SimConfig | None = None) -> Path:
    """Write ``<root>/sim/{gndtruth,slamprior}/<name>_packed.csv`` for ``{name: n_rows}``.

    Deterministic for a given seed; files that already exist with the same content are rewritten
    identically. Returns ``<root>``.
    """
    cfg = cfg or SimConfig()
    root = Path(root)
    rng = np.random.default_rng(seed)
    anchors = sim_anchors(cfg, rng)
    for folder in ("gndtruth", "slamprior"):
        (root / "sim" / folder).mkdir(parents=True, exist_ok=True)
    for i, (name, n_rows) in enumerate(sequences.items()):
        truth, prior = sim_sequence(cfg, anchors, int(n_rows), rng, t0=1.6e9 + 1000.0 * i)
        for folder, rows in (("gndtruth", truth), ("slamprior", prior)):
            write_mcd_rows(root / "sim" / folder / f"{name}_packed.csv", rows)
    # the site file: anchors in G; slamprior labels are truth plus a bias, in the same frame
    site = {"anchors": {f"anchor_{a}": [float(v) for v in anchors[a]] for a in range(len(anchors))},
            "T_G_L": np.eye(4).tolist()}
    (root / "sim" / "site.yaml").write_text(yaml.safe_dump(site, sort_keys=False))
    return root


class SimDataModule(MCDDataModule):
    """Simulated sequences in the MCD layout, generated into ``root`` on first use."""

    def __init__(
        self,
        root: str,
        n_train: int = 4,
        n_test: int = 2,
        train_rows: int = 1200,
        test_rows: int = 600,
        sim_seed: int = 0,
        sim: dict | None = None,
        train: list[str] | None = None,
        test: list[str] | None = None,
        **kwargs,
    ):
        made_train = [f"sim_train_{i}" for i in range(int(n_train))]
        made_test = [f"sim_test_{i}" for i in range(int(n_test))]
        sizes = {**{n: int(train_rows) for n in made_train}, **{n: int(test_rows) for n in made_test}}
        for role, given in (("train", train), ("test", test)):  # a split of the simulated sequences (cv)
            unknown = [n for n in given or [] if n not in sizes]
            if unknown:
                raise ULocError(f"data.{role}: {unknown[0]} is not a simulated sequence ({', '.join(sizes)})")
        kwargs.setdefault("on_missing", "error")
        super().__init__(root=root, train=made_train if train is None else list(train),
                         test=made_test if test is None else list(test), subdir="sim", **kwargs)
        self.sizes = sizes
        self.sim_seed = int(sim_seed)
        self.sim_cfg = SimConfig(**(sim or {}))

    def _params(self) -> str:
        return json.dumps({"sizes": self.sizes, "seed": self.sim_seed, "sim": asdict(self.sim_cfg)}, sort_keys=True)

    def prepare_data(self) -> None:
        """Simulate into ``<root>/sim`` unless it already holds data made with these parameters."""
        marker = Path(self.root) / "sim" / "params.json"
        if marker.is_file() and marker.read_text() == self._params():
            return
        write_sim_dataset(self.root, self.sizes, seed=self.sim_seed, cfg=self.sim_cfg)
        marker.write_text(self._params())
        log.info("simulated %d sequences into %s", len(self.sizes), Path(self.root) / "sim")

    def setup(self, stage: str | None = None) -> None:
        self.prepare_data()
        super().setup(stage)

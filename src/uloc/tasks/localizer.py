"""The online localizer: a recipe's learner and its GO online (``go.mode=online``) as one
estimator, fed one packed-CSV row at a time.

Per row: the learner runs on the last ``seq_len`` rows (its exported form: unscaled window in,
positions in metres out), the power range model corrects the row's ranges and gives their
sigmas, and :class:`~uloc.baselines.online.OnlineGO` adds the row to GTSAM's fixed-lag smoother
(the place model's sigma from the place the row is predicted at). The row's position comes back
at once (causal), in the labels' frame, with a health record: anchors heard, whether the estimate
rests on the ranges or on the learner, the smoother's restarts, and the anchors that look dead or
biased now (:class:`~uloc.baselines.health.AnchorMonitor`: ``{anchor: "dead" | "bias+0.98"}``).

Built in process from a recipe (:func:`from_recipe`: the recipe's geometric stage fitted on its
training data, the learner from a checkpoint) or loaded from a bundle (:func:`load_bundle`) that
:func:`save_bundle` wrote: one folder with the learner (``learner.pt2``, ``torch.export``), the
site (``site.yaml``), the range and place models and the prior map (``ranging.npz``,
``ground.npz``), and GO's options and the input layout (``bundle.json``). A bundle needs neither
the training data nor the checkpoint, and both routes give the same estimates.
"""

from __future__ import annotations

import json
import logging
import time
import warnings
from collections import deque
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import torch
import yaml
from omegaconf import OmegaConf

from uloc.baselines.go import GOConfig, GroundMap
from uloc.baselines.online import FixedLag, OnlineGO, fill
from uloc.baselines.ranging import PlaceModel, RangeModel
from uloc.data.windows import anchors_heard, window_kept
from uloc.errors import ULocError
from uloc.evaluation.site import Site

log = logging.getLogger("uloc")

BUNDLE_VERSION = 1
FILES = ("bundle.json", "learner.pt2", "site.yaml", "ranging.npz", "ground.npz")


@dataclass
class Layout:
    """The packed CSV's layout the learner was trained on."""

    tag_index: list[int]  # which tags of the file (0, 1)
    n_anchors: int
    features: str  # ranges | ranges+power
    seq_len: int
    label_source: str  # slamprior (frame L) | gndtruth (frame G)
    data: dict  # the data config (to read a file as training did)

    @property
    def n_inputs(self) -> int:
        """The learner's inputs per row: a range per tag and anchor (with fps and rss: three)."""
        return len(self.tag_index) * self.n_anchors * (1 if self.features == "ranges" else 3)


class Localizer:
    """One row at a time: :meth:`step` (t, the row's input features, ranges (tags, A), power
    (tags, A, 2) or None) -> (tag positions (tags, 3) in the labels' frame, health)."""

    def __init__(self, learner, layout: Layout, site: Site, go_cfg: GOConfig,
                 range_model: RangeModel | None, place: PlaceModel | None, ground: GroundMap | None,
                 dt_typical: float):
        self.learner, self.layout = learner, layout
        self.site = site  # the anchors (frame G) and T_G_L
        self.go_cfg, self.range_model, self.place, self.ground = go_cfg, range_model, place, ground
        self.dt_typical = float(dt_typical)
        self.recipe_name: str | None = None  # the recipe it was built from (kept in a bundle)
        self.reset()

    def reset(self) -> None:
        """Forget every row: the next is the first of a new drive."""
        self.window: deque = deque(maxlen=self.layout.seq_len)
        self.times: deque = deque(maxlen=self.layout.seq_len)  # the window's row times and anchors heard
        self.heard: deque = deque(maxlen=self.layout.seq_len)
        self.online = OnlineGO(self.site.anchors, self.go_cfg, len(self.layout.tag_index), ground=self.ground,
                               dt_typical=self.dt_typical, place=self.place)


    def compile_learner(self) -> bool:
        """Run the learner through ``torch.compile`` (inductor fuses the scan's loop over the
        window into C++ kernels: on 2 EPYC cores ~3x faster per window than eager, see
        docs/experiments.md), compiling now on a zero window so that no row pays for it (tens of
        seconds on 2 cores). Where compiling fails (no C++ compiler) the learner stays eager, with
        one warning. True if compiled."""
        window = torch.zeros(1, self.layout.seq_len, self.layout.n_inputs)
        eager = self.learner
        try:
            compiled = torch.compile(eager, dynamic=False)
            t0 = time.perf_counter()
            with torch.no_grad():
                compiled(window)
            log.info("localizer: learner compiled in %.0f s", time.perf_counter() - t0)
        except Exception as exc:  # no compiler: the eager learner gives the same numbers, slower
            warnings.warn(f"localizer: compiling the learner failed ({type(exc).__name__}: "
                          f"{str(exc).splitlines()[0][:120] if str(exc) else ''}); running it eagerly",
                          RuntimeWarning, stacklevel=2)
            return False
        self.learner = compiled
        return True

    # -- frames -------------------------------------------------------------------------
    def _to_g(self, p):
        return self.site.to_g(p) if self.layout.label_source == "slamprior" else p

    def _to_label(self, p):
        return self.site.to_l(p) if self.layout.label_source == "slamprior" else p

    def learned_now(self) -> np.ndarray | None:
        """The learner's tag positions (tags, 3) in frame G for the window ending at the last row
        pushed; None until ``seq_len`` rows are in, and where the data modules drop that window
        (:func:`uloc.data.windows.window_kept`: it spans a long gap, or no step hears
        ``data.min_anchors``): the learner never saw such a window, and the recipe run that scores
        this localizer has no estimate there either."""
        data = self.layout.data
        if len(self.window) < self.layout.seq_len or not window_kept(
                self.times[-1] - self.times[0], max(self.heard), self.layout.seq_len,
                int(data.get("min_anchors", 1)), float(data.get("bin_s", 0.05))):
            return None
        with torch.no_grad():
            out = self.learner(torch.from_numpy(np.stack(self.window))[None])
        mean = out[0] if isinstance(out, tuple) else out
        return self._to_g(mean[0].double().numpy().reshape(-1, 3))

    def step(self, t: float, x_row: np.ndarray, ranges: np.ndarray, power: np.ndarray | None = None):
        self.window.append(np.asarray(x_row, np.float32))
        self.times.append(float(t))
        self.heard.append(int(anchors_heard(np.asarray(ranges)[None])[0]))  # distinct anchors, any tag
        asked = []

        def learned():  # GO asks for it where it uses it (go.online_learner)
            out = self.learned_now()
            asked.append(out is not None)
            return out

        ranges = np.asarray(ranges, float)
        rel = None
        if self.range_model is not None:
            if power is None:
                raise ULocError("the localizer's range model needs each row's power readings (fps/rss)")
            ranges, rel = self.range_model.apply(ranges, np.asarray(power, float))
        restarts = self.online.restarts
        est = self.online.update(float(t), ranges, learned, rel)
        heard = int((ranges > 0).sum(axis=-1).max())
        few = self.go_cfg.learned_max_anchors is None or heard <= self.go_cfg.learned_max_anchors
        source = "ranges" if heard >= 3 else "learner" if (any(asked) and few) else "motion"
        health = {"anchors_heard": heard, "source": source, "restarted": int(self.online.restarts > restarts),
                  "flagged": self.online.monitor.flags()}
        return self._to_label(est), health


# -- building one ------------------------------------------------------------------------
def _learner(module):
    """The checkpoint's module as the exported form computes it (the plain-PyTorch scan)."""
    from uloc.tasks.export import ExportedLocalizer, _eager_scans

    module.eval()
    _eager_scans(module.net)
    return ExportedLocalizer(module).eval()


def _geometry_stage(recipe) -> dict:
    stages = OmegaConf.to_container(recipe.stages, resolve=True)
    found = [s for s in stages.values() if s.get("task") == "baseline"]
    if not found:
        raise ULocError(f"recipe={recipe.name}: no geometric stage (task: baseline) to run online")
    return found[-1]


def from_recipe(recipe, ckpt_path: str, run_dir=None) -> tuple[Localizer, object, object]:
    """The recipe's localizer, online: its geometric stage's config (``go.mode=online`` on
    GTSAM whatever the recipe's mode), fitted on the recipe's training data, and the learner from
    ``ckpt_path``; also the data module (to read files as training did) and the checkpoint's
    module (to export). ``run_dir``: the recipe run's folder, for a ``{run_dir}`` in its
    overrides."""
    from uloc.tasks.baseline import geometry, go_config
    from uloc.tasks.run import _compose
    from uloc.tasks.test import load_module

    stage = _geometry_stage(recipe)
    overrides = [*stage.get("overrides", []), *stage.get("extra", [])]
    if any("{run_dir}" in o for o in overrides):
        if run_dir is None:
            raise ULocError(f"recipe={recipe.name}: its overrides name {{run_dir}}; pass recipe_dir=<its run folder>")
        overrides = [o.replace("{run_dir}", str(run_dir)) for o in overrides]
    overrides += ["go.mode=online", "go.backend=gtsam"]
    cfg = _compose("baseline", overrides)
    go_cfg = go_config(cfg.go)
    g = geometry(cfg, go_cfg)
    _, module = load_module(ckpt_path)
    dm = g.dm
    if g.which != "surveyed":
        raise ULocError(f"recipe={recipe.name}: the online localizer takes surveyed anchors (anchors=surveyed)")
    layout = Layout(list(dm.tag_index), int(len(g.anchors)), str(dm.features), int(dm.seq_len),
                    str(getattr(dm, "label_source", "gndtruth")), OmegaConf.to_container(cfg.data, resolve=True))
    want = layout.n_inputs
    if int(module.hparams.input_dim) != want:
        raise ULocError(f"ckpt_path {ckpt_path}: the learner takes {module.hparams.input_dim} inputs, the recipe's "
                        f"data gives {want} (check data.tags / data.features)")
    loc = Localizer(_learner(module), layout, g.site, g.go_cfg, g.model, g.place, g.ground, g.dt_typical or 0.05)
    loc.recipe_name = str(recipe.name)
    return loc, dm, module


def save_bundle(loc: Localizer, folder: Path, module) -> Path:
    """The localizer as one folder (see the module doc); the learner exported from ``module``."""
    from uloc.tasks.export import export_module

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    export_module(module, loc.layout.seq_len, folder / "learner.pt2", "export")
    site = {"anchors": {f"anchor_{a}": [float(v) for v in p] for a, p in enumerate(loc.site.anchors)},
            "T_G_L": [[float(v) for v in row] for row in loc.site.T_G_L]}
    (folder / "site.yaml").write_text(yaml.safe_dump(site, sort_keys=False))
    arrays = {}
    if loc.range_model is not None:
        for name, value in asdict(loc.range_model).items():
            arrays[f"range_{name}"] = np.asarray(value, float)
    if loc.place is not None:
        keys = np.asarray(list(loc.place.spread.index), np.int64).reshape(-1, 3)
        arrays.update(place_keys=keys, place_values=loc.place.spread.to_numpy(float),
                      place_cell=np.float64(loc.place.cell), place_ref=np.float64(loc.place.ref_spread))
    np.savez(folder / "ranging.npz", **arrays)
    if loc.ground is not None:
        np.savez(folder / "ground.npz", xy=loc.ground.tree.data, z=loc.ground.z, normal=loc.ground.normal,
                 max_distance=np.float64(loc.ground.max_distance))
    else:
        np.savez(folder / "ground.npz")
    meta = {"version": BUNDLE_VERSION, "recipe": loc.recipe_name, "layout": asdict(loc.layout),
            "go": asdict(loc.go_cfg), "dt_typical": loc.dt_typical,
            "created": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}
    (folder / "bundle.json").write_text(json.dumps(meta, indent=1))
    return folder


def load_bundle(folder) -> Localizer:
    """A :func:`save_bundle` folder as a :class:`Localizer` (one-line errors for a missing or
    unreadable part)."""
    from uloc.evaluation.site import load_site
    from uloc.tasks.export import load_exported

    folder = Path(folder)
    if not folder.is_dir():
        raise ULocError(f"bundle {folder}: not a folder")
    for name in FILES:
        if not (folder / name).is_file():
            raise ULocError(f"bundle {folder}: {name} missing (write one with python -m uloc export recipe=...)")
    try:
        meta = json.loads((folder / "bundle.json").read_text())
        layout = Layout(**meta["layout"])
        go_cfg = GOConfig(**meta["go"]).check()
    except (ValueError, KeyError, TypeError) as exc:
        raise ULocError(f"bundle {folder / 'bundle.json'}: unreadable ({str(exc).splitlines()[0]})") from None
    if meta.get("version") != BUNDLE_VERSION:
        raise ULocError(f"bundle {folder}: version {meta.get('version')}, this uloc reads {BUNDLE_VERSION}")
    site = load_site(folder / "site.yaml")
    try:
        learner = load_exported(folder / "learner.pt2")
    except Exception as exc:  # torch raises many kinds for a damaged archive
        raise ULocError(f"bundle {folder / 'learner.pt2'}: cannot load ({str(exc).splitlines()[0][:120]})") from None
    try:
        z = np.load(folder / "ranging.npz")
        model = place = None
        if "range_bias" in z:
            names = ("fps_edges", "gap_edges", "bias", "spread", "count", "global_bias", "global_spread", "ref_spread")
            model = RangeModel(*(z[f"range_{n}"] if z[f"range_{n}"].ndim else float(z[f"range_{n}"]) for n in names))
        if "place_keys" in z:
            index = pd.MultiIndex.from_arrays(z["place_keys"].T.tolist())
            place = PlaceModel(float(z["place_cell"]), pd.Series(z["place_values"], index=index), float(z["place_ref"]))
        gz = np.load(folder / "ground.npz")
        ground = None
        if "xy" in gz:
            normal = gz["normal"]
            directions = np.stack([normal[:, 1], -normal[:, 0]], 1)
            ground = GroundMap(np.c_[gz["xy"], gz["z"]], float(gz["max_distance"]), directions=directions)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ULocError(f"bundle {folder}: range models or prior map unreadable ({str(exc).splitlines()[0]})") from None
    loc = Localizer(learner, layout, site, go_cfg, model, place, ground, float(meta["dt_typical"]))
    loc.recipe_name = meta.get("recipe")
    return loc


def check_site(loc: Localizer, site_path) -> None:
    """The site file's anchors against the localizer's (within 1 cm), a one-line error naming it."""
    from uloc.evaluation.site import load_site

    site = load_site(site_path)
    if site.anchors.shape != loc.site.anchors.shape:
        raise ULocError(f"site {site_path}: {len(site.anchors)} anchors, the localizer's site has "
                        f"{len(loc.site.anchors)}")
    moved = np.linalg.norm(site.anchors - loc.site.anchors, axis=1)
    if (moved > 0.01).any():
        a = int(np.argmax(moved))
        raise ULocError(f"site {site_path}: anchor {a} is {moved[a]:.2f} m from the localizer's (another site, or "
                        "a new survey: export the localizer again)")


def site_of(path) -> Path | None:
    """The site file of a packed CSV in the data layout (<root>/<data>/<labels>/<file>: <root>/<data>/site.yaml)."""
    candidate = Path(path).resolve().parent.parent / "site.yaml"
    return candidate if candidate.is_file() else None


def check_file(loc: Localizer, seq, path) -> None:
    """The file's layout against the localizer's: one-line errors naming the file."""
    A = seq.ranges.shape[2]
    if A != loc.layout.n_anchors:
        raise ULocError(f"input {path}: {A} anchors per tag, the localizer's site has {loc.layout.n_anchors} "
                        "(a file of another site?)")
    if seq.ranges.shape[1] <= max(loc.layout.tag_index):
        raise ULocError(f"input {path}: {seq.ranges.shape[1]} tag(s), the localizer reads tags {loc.layout.tag_index}")
    if (loc.range_model is not None or loc.layout.features != "ranges") and seq.power is None:
        raise ULocError(f"input {path}: no power columns (fps/rss), which the localizer's range model needs")


def run_file(loc: Localizer, dm, seq, progress=None):
    """Every row of ``seq`` through ``loc`` (reset first): positions (T, tags, 3) in the labels'
    frame, the health records, each row's latency (s) and, with ``go.online_smooth_lag``, each
    row's estimate that many rows later in the labels' frame (its causal one where the smoother
    had none; None without the option)."""
    loc.reset()
    tags = list(loc.layout.tag_index)
    x = dm._features(seq).astype(np.float32)
    ranges = seq.ranges[:, tags]
    power = None if seq.power is None else seq.power[:, tags]
    out = np.empty((len(seq), len(tags), 3))
    health, latency = [], np.empty(len(seq))
    lag = loc.go_cfg.online_smooth_lag
    late = FixedLag(len(seq), len(tags), lag) if lag else None
    for i in range(len(seq)):
        t0 = time.perf_counter()
        out[i], h = loc.step(seq.t[i], x[i], ranges[i], None if power is None else power[i])
        if late is not None:  # (inside the latency: a deployed smoother reads it at every row)
            late.after(i, loc.online)
        latency[i] = time.perf_counter() - t0
        health.append(h)
        if progress is not None:
            progress(i)
    smoothed = None if late is None else fill(loc._to_label(late.finish(loc.online)), out)
    return out, health, latency, smoothed

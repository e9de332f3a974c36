"""The one result type every estimator returns: per test window, its estimate and its label.

A learned model, GO, multilateration, ``fuse``, ``smooth`` and every recipe stage produce an
:class:`Estimates`; :func:`uloc.evaluation.scoring.score` scores any of them, and the tasks write
and log it the same way (``predictions.csv``, ``metrics.json``, plots, MLflow). Its CSV form is
the ``predictions.csv`` that later stages read back (:meth:`Estimates.read`).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pandas as pd

from uloc.errors import ULocError


@dataclass(frozen=True)
class Layout:
    """How a position vector is laid out: the tags it holds (their indices in the data files),
    the axes per tag, and the unit the scores are reported in (positions are always metres)."""

    tag_index: tuple[int, ...] = (0, 1)
    pos_dim: int = 3
    unit: str = "m"

    @property
    def num_tags(self) -> int:
        return len(self.tag_index)

    @classmethod
    def of(cls, dm) -> Layout:
        """The layout of a data module (any object with ``tag_index``, ``pos_dim``, ``unit``)."""
        return cls(tuple(int(t) for t in dm.tag_index), int(dm.pos_dim), str(dm.unit))

    def columns(self, prefix: str) -> list[str]:
        """``<prefix>_pt<tag><axis>`` per tag and axis: the predictions files' columns."""
        return [f"{prefix}_pt{tag}{ax}" for tag in self.tag_index for ax in "xyz"[: self.pos_dim]]

    def midpoints(self, flat: np.ndarray) -> np.ndarray:
        """(N, num_tags * pos_dim) positions -> (N, pos_dim) tag midpoints."""
        return np.asarray(flat).reshape(len(flat), self.num_tags, self.pos_dim).mean(axis=1)


@dataclass(frozen=True)
class Estimates:
    """Per test window (its last step): the sequence it belongs to (``seq`` indexes ``names``),
    its end row in the test split's arrays and time, each tag's estimated position (N, tags *
    pos_dim, metres, the labels' frame), optionally the per-axis variance (m²), and the label.
    ``name`` is the estimator's (e.g. ``mamba``, ``go_power_place+mamba``)."""

    name: str
    layout: Layout
    names: tuple[str, ...]
    seq: np.ndarray
    end: np.ndarray
    t: np.ndarray
    pred: np.ndarray
    target: np.ndarray
    var: np.ndarray | None = None

    def __post_init__(self):
        n, width = len(self.seq), self.layout.num_tags * self.layout.pos_dim
        for key in ("end", "t", "pred", "target", *(["var"] if self.var is not None else [])):
            value = getattr(self, key)
            if len(value) != n:
                raise ValueError(f"Estimates.{key}: {len(value)} rows for {n} windows")
            if key in ("pred", "target", "var") and np.asarray(value).shape[1:] != (width,):
                raise ValueError(f"Estimates.{key}: shape {np.shape(value)}, expected ({n}, {width})")

    @classmethod
    def of_split(cls, name: str, dm, pred: np.ndarray, ends: np.ndarray | None = None,
                 var: np.ndarray | None = None) -> Estimates:
        """Estimates ``pred`` (N, O) of the test windows of a set-up data module ``dm`` (``ends``:
        their last rows, default every test window's), labelled from its test split."""
        split = dm.splits["test"]
        if ends is None:
            ends = split.starts + dm.seq_len - 1
        seq = split.row_seq[ends] if len(ends) else np.zeros(0, int)
        return cls(name=name, layout=Layout.of(dm), names=tuple(split.names), seq=np.asarray(seq),
                   end=np.asarray(ends), t=split.t[ends], pred=np.asarray(pred, np.float64),
                   target=np.asarray(split.y[ends], np.float64),
                   var=None if var is None else np.asarray(var, np.float64))

    def renamed(self, name: str) -> Estimates:
        return replace(self, name=name)

    def with_pred(self, pred: np.ndarray, var: np.ndarray | None = None) -> Estimates:
        """The same windows with other estimates (and variances, else none)."""
        return replace(self, pred=np.asarray(pred, np.float64), var=None if var is None else np.asarray(var))

    @property
    def counts(self) -> dict[str, int]:
        """Windows per sequence."""
        return {name: int((self.seq == i).sum()) for i, name in enumerate(self.names)}

    def sequence_names(self) -> np.ndarray:
        return np.asarray(self.names, dtype=object)[self.seq]

    # -- predictions.csv -----------------------------------------------------------------
    def frame(self) -> pd.DataFrame:
        """predictions.csv's table: sequence, t, predicted and labelled positions per tag and
        axis, and the predicted std per axis where there are variances."""
        out = {"sequence": self.sequence_names(), "t": self.t}
        for prefix, values in (("pred", self.pred), ("label", self.target),
                               *([("std", np.sqrt(self.var))] if self.var is not None else [])):
            out.update(dict(zip(self.layout.columns(prefix), np.asarray(values).T, strict=True)))
        return pd.DataFrame(out)

    def write(self, path: Path) -> Path:
        self.frame().to_csv(path, index=False, float_format="%.6f")
        return path

    @staticmethod
    def read_frame(path, what: str) -> pd.DataFrame:
        """A predictions.csv as a table, or a one-line error naming ``what`` (the option that
        named it) and the file."""
        p = Path(str(path))
        if not p.is_file():
            raise ULocError(f"{what}={p}: file not found")
        try:
            frame = pd.read_csv(p)
        except Exception as exc:
            raise ULocError(f"{what}={p}: not a predictions CSV ({exc})") from None
        if not {"sequence", "t"} <= set(frame.columns) or not any(c.startswith("pred_pt") for c in frame.columns):
            raise ULocError(f"{what}={p}: expected the predictions.csv of fit/test/baseline/run "
                            "(sequence, t, pred_pt...)")
        return frame

    @classmethod
    def read(cls, path, dm, what: str, name: str = "") -> Estimates:
        """A predictions.csv as the estimates of ``dm``'s test windows (set up for test), after
        checking that it has one row per test window, in order; ``what``: the option naming it."""
        return cls.from_frame(cls.read_frame(path, what), dm, f"{what}={path}", name)

    @classmethod
    def from_frame(cls, frame: pd.DataFrame, dm, what: str, name: str = "") -> Estimates:
        """:meth:`read` of a table already read (``what``: ``<option>=<path>``, for errors)."""
        split = dm.splits["test"]
        ends = split.starts + dm.seq_len - 1
        names = np.asarray(split.names, dtype=object)[split.seq_ids]
        if len(frame) != len(ends) or not (frame.sequence.values == names).all() \
                or not np.allclose(frame.t.values, split.t[ends], atol=5e-4):
            raise ULocError(f"{what}: its windows differ from data={dm.name}'s test windows "
                            "(the run used another data config)")
        layout = Layout.of(dm)
        pred = positions(frame, layout, "pred", what)
        std = positions(frame, layout, "std", what) if layout.columns("std")[0] in frame else None
        return cls.of_split(name, dm, pred, ends, None if std is None else std**2)


def positions(frame: pd.DataFrame, layout: Layout, prefix: str, what: str = "predictions file") -> np.ndarray:
    """(N, num_tags * pos_dim) positions ``<prefix>_pt...`` from a predictions table."""
    cols = layout.columns(prefix)
    missing = [c for c in cols if c not in frame.columns]
    if missing:
        raise ULocError(f"{what}: lacks {', '.join(missing)} (another data.tags?)")
    return frame[cols].to_numpy(np.float64)

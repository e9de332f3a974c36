"""Anchor and radio faults injected into a sequence (``python -m uloc perturb``), deterministic
given a seed, so that an estimator can be scored on the faults a real site has.

Each fault is a dict with ``kind`` and its options (times in seconds from the sequence's first
row; ``start``/``end`` default to the whole sequence; ``anchor`` is the anchor's index, the column
group ``*_<tag>_<anchor>``):

- ``dead``: the anchor is not heard (``anchor``, ``start``, ``end``);
- ``bias``: every range from the anchor reads ``meters`` long (negative: short), e.g. a wrong
  antenna delay (``anchor``, ``meters``, ``start``, ``end``);
- ``scale``: every range from the anchor is multiplied by ``factor`` (``anchor``, ``factor``);
- ``dropout``: each heard range is lost with probability ``rate`` (``anchor``: one anchor's only;
  default every anchor);
- ``nlos``: bursts of non-line-of-sight ranges, ``rate`` bursts per minute of ``burst`` s each,
  each on one anchor (``anchor``, or drawn per burst), its ranges reading long by a uniform draw in
  [0.5, 1] x ``meters``;
- ``swap``: two anchors' identities swapped, e.g. a misconfigured ID (``anchors: [a, b]``,
  ``start``, ``end``).

A range that is lost becomes the files' "not heard" (range 0, power -200 dBm); a range that is
changed keeps its power readings.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from uloc.data.readers import Sequence
from uloc.errors import ULocError

KINDS = ("dead", "bias", "scale", "dropout", "nlos", "swap")
UNHEARD_POWER = -200.0  # dBm, the packed files' power of a range not heard
_OPTIONS = {
    "dead": {"anchor", "start", "end"},
    "bias": {"anchor", "meters", "start", "end"},
    "scale": {"anchor", "factor", "start", "end"},
    "dropout": {"rate", "anchor", "start", "end"},
    "nlos": {"rate", "burst", "meters", "anchor", "start", "end"},
    "swap": {"anchors", "start", "end"},
}
_REQUIRED = {"dead": {"anchor"}, "bias": {"anchor", "meters"}, "scale": {"anchor", "factor"},
             "dropout": {"rate"}, "nlos": {"rate"}, "swap": {"anchors"}}


@dataclass(frozen=True)
class Fault:
    kind: str
    anchor: int | None = None
    anchors: tuple[int, int] | None = None
    start: float | None = None
    end: float | None = None
    meters: float = 5.0
    factor: float = 1.0
    rate: float = 0.0
    burst: float = 2.0

    @classmethod
    def parse(cls, spec, n_anchors: int, where: str = "faults") -> Fault:
        """A fault from its dict, with a one-line error naming ``where`` for a bad one."""
        if not isinstance(spec, dict) or "kind" not in spec:
            raise ULocError(f"{where}: each fault is {{kind: <{'|'.join(KINDS)}>, ...}}, got {spec!r}")
        kind = str(spec["kind"])
        if kind not in KINDS:
            raise ULocError(f"{where}: kind={kind}: choose from {', '.join(KINDS)}")
        options = set(spec) - {"kind"}
        unknown = sorted(options - _OPTIONS[kind])
        if unknown:
            raise ULocError(f"{where}: kind={kind} has no option {unknown[0]} (it takes {', '.join(sorted(_OPTIONS[kind]))})")
        missing = sorted(_REQUIRED[kind] - options)
        if missing:
            raise ULocError(f"{where}: kind={kind} needs {missing[0]}")
        fault = cls(kind, **{k: (tuple(v) if k == "anchors" else v) for k, v in spec.items() if k != "kind"})
        for a in ([fault.anchor] if fault.anchor is not None else []) + list(fault.anchors or []):
            if isinstance(a, bool) or not isinstance(a, int) or not 0 <= a < n_anchors:
                raise ULocError(f"{where}: kind={kind}: anchor {a!r} is not an anchor index 0..{n_anchors - 1}")
        if fault.anchors is not None and (len(fault.anchors) != 2 or fault.anchors[0] == fault.anchors[1]):
            raise ULocError(f"{where}: kind=swap: anchors must be two different indices, got {list(fault.anchors)}")
        if kind == "dropout" and not 0.0 <= float(fault.rate) <= 1.0:
            raise ULocError(f"{where}: kind=dropout: rate={fault.rate} is not a probability in [0, 1]")
        if kind == "nlos" and (float(fault.rate) < 0 or float(fault.burst) <= 0):
            raise ULocError(f"{where}: kind=nlos: rate (bursts per minute) must be >= 0 and burst (s) > 0")
        if kind == "scale" and not float(fault.factor) > 0:
            raise ULocError(f"{where}: kind=scale: factor={fault.factor} must be > 0")
        return fault

    def rows(self, t: np.ndarray) -> np.ndarray:
        """(T,) the rows inside [start, end) s from the first row."""
        rel = t - t[0]
        lo = -np.inf if self.start is None else float(self.start)
        hi = np.inf if self.end is None else float(self.end)
        return (rel >= lo) & (rel < hi)


def _lose(ranges, power, mask):
    ranges[mask] = 0.0
    if power is not None:
        power[mask] = UNHEARD_POWER


def apply(seq: Sequence, faults: list[Fault], seed: int = 0) -> tuple[Sequence, list[dict]]:
    """``seq`` with ``faults`` applied in order (a new sequence; labels and times unchanged), and
    per fault the count of ranges it removed or changed."""
    rng = np.random.default_rng(seed)
    ranges = seq.ranges.copy()
    power = None if seq.power is None else seq.power.copy()
    T, _, A = ranges.shape
    report = []
    for f in faults:
        rows = f.rows(seq.t)
        heard = ranges > 0
        if f.kind == "dead":
            mask = heard & rows[:, None, None] & (np.arange(A) == f.anchor)
            _lose(ranges, power, mask)
        elif f.kind in ("bias", "scale"):
            mask = heard & rows[:, None, None] & (np.arange(A) == f.anchor)
            changed = ranges[mask] + float(f.meters) if f.kind == "bias" else ranges[mask] * float(f.factor)
            ranges[mask] = np.maximum(changed, 1e-3)  # still heard
        elif f.kind == "dropout":
            which = np.ones(A, bool) if f.anchor is None else np.arange(A) == f.anchor
            mask = heard & rows[:, None, None] & which & (rng.random(ranges.shape) < float(f.rate))
            _lose(ranges, power, mask)
        elif f.kind == "nlos":
            mask = np.zeros_like(heard)
            span = seq.t[rows] if rows.any() else seq.t[:0]
            minutes = (span[-1] - span[0]) / 60.0 if len(span) > 1 else 0.0
            for _ in range(rng.poisson(float(f.rate) * minutes)):
                t0 = rng.uniform(span[0], span[-1])
                a = f.anchor if f.anchor is not None else int(rng.integers(A))
                burst = rows & (seq.t >= t0) & (seq.t < t0 + float(f.burst))
                mask[burst, :, a] = True
            mask &= heard
            ranges[mask] += rng.uniform(0.5, 1.0, int(mask.sum())) * float(f.meters)
        else:  # swap
            a, b = f.anchors
            sub = ranges[rows]
            sub[..., [a, b]] = sub[..., [b, a]]
            ranges[rows] = sub
            if power is not None:
                sub = power[rows]
                sub[:, :, [a, b]] = sub[:, :, [b, a]]
                power[rows] = sub
            mask = (heard[..., a] | heard[..., b]) & rows[:, None]
        report.append({"kind": f.kind, "ranges": int(mask.sum())})
    return replace(seq, ranges=ranges, power=power), report

"""Readers for the packed MCD CSV and the RoNet CSV, with validation.

The fast path parses with pandas' C parser. Only when that fails or the values are not all
finite does a slow line-by-line scan run, to name the exact line and problem in the error.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from uloc.errors import DataFormatError

log = logging.getLogger(__name__)

MCD_N_TAGS = 2
MCD_N_ANCHORS = 10
#: a range above this (metres) is treated as corrupt input, not as a measurement
MAX_RANGE_M = 10_000.0
#: the ranging firmware's error code: uint32 -1 in millimetres (seen in RoNet's 02-25)
UINT32_ERROR_M = 4294967.295
#: a position coordinate above this (metres) is treated as corrupt input
MAX_COORD_M = 1.0e6


def mcd_columns(n_tags: int = MCD_N_TAGS, n_anchors: int = MCD_N_ANCHORS) -> list[str]:
    """Column names of the packed MCD layout, in file order."""
    cols = ["t"]
    for k in range(n_tags):
        cols += [f"pt{k}x", f"pt{k}y", f"pt{k}z"]
    for k in range(n_tags):
        for a in range(n_anchors):
            cols += [f"dis_{k}_{a}", f"fps_{k}_{a}", f"rss_{k}_{a}"]
    return cols


MCD_COLUMNS = mcd_columns()


@dataclass
class Sequence:
    """One recorded sequence, one row per 50 ms bin.

    Shapes: ``t`` (T,), ``ranges`` (T, n_tags, n_anchors) metres with 0 = no range,
    ``power`` (T, n_tags, n_anchors, 2) dBm (first-path, total) or None,
    ``pos`` (T, n_tags, pos_dim) metres.
    """

    name: str
    t: np.ndarray
    ranges: np.ndarray
    pos: np.ndarray
    power: np.ndarray | None = None
    path: str = ""

    def __len__(self) -> int:
        return len(self.t)

    def slice(self, start: int, stop: int, name: str | None = None) -> Sequence:
        """Rows ``start:stop`` as a new sequence (used to hold out validation tails)."""
        return Sequence(
            name=name or self.name,
            t=self.t[start:stop],
            ranges=self.ranges[start:stop],
            pos=self.pos[start:stop],
            power=None if self.power is None else self.power[start:stop],
            path=self.path,
        )


def _scan_for_problem(path: Path, n_cols: int, first_line: int) -> None:
    """Slow path: find the first malformed line and raise a precise error for it."""
    with open(path, encoding="utf-8", errors="strict") as fh:
        for lineno, line in enumerate(fh, start=1):
            if lineno < first_line or not line.strip():
                continue
            cells = line.rstrip("\r\n").split(",")
            if len(cells) != n_cols:
                raise DataFormatError(
                    path, f"expected {n_cols} columns, found {len(cells)}", line=lineno
                )
            for col, cell in enumerate(cells, start=1):
                try:
                    value = float(cell)
                except ValueError:
                    raise DataFormatError(
                        path, f"column {col}: not a number: {cell.strip()[:40]!r}", line=lineno
                    ) from None
                if not math.isfinite(value):
                    raise DataFormatError(
                        path, f"column {col}: non-finite value {cell.strip()!r}", line=lineno
                    )


def _read_numeric(path: Path, n_cols: int, skip_header: bool) -> np.ndarray:
    """Parse a headerless numeric CSV body into a finite (rows, n_cols) float64 array."""
    path = Path(path)
    if not path.is_file():
        raise DataFormatError(path, "file not found")
    if path.stat().st_size == 0:
        raise DataFormatError(path, "empty file")
    with open(path, "rb") as fh:
        head = fh.read(4096)
    if b"\x00" in head:
        raise DataFormatError(path, "binary data, not a text CSV")
    try:
        head.decode("utf-8")
    except UnicodeDecodeError:
        # a multi-byte character may be cut at the 4096 boundary: only fail on a real error
        try:
            head[:-4].decode("utf-8")
        except UnicodeDecodeError:
            raise DataFormatError(path, "not UTF-8 text, not a CSV") from None
    first_line = 2 if skip_header else 1
    try:
        frame = pd.read_csv(
            path,
            header=None,
            skiprows=first_line - 1,
            dtype=np.float64,
            engine="c",
            skip_blank_lines=True,
        )
        values = frame.to_numpy(dtype=np.float64)
    except pd.errors.EmptyDataError:
        raise DataFormatError(path, "no data rows") from None
    except (ValueError, pd.errors.ParserError, UnicodeDecodeError, OverflowError):
        values = None
    if values is None or values.ndim != 2 or values.shape[1] != n_cols or not np.isfinite(values).all():
        try:
            _scan_for_problem(path, n_cols, first_line)
        except UnicodeDecodeError:
            raise DataFormatError(path, "not UTF-8 text, not a CSV") from None
        if values is None or values.ndim != 2 or values.shape[1] != n_cols:
            found = "?" if values is None or values.ndim != 2 else values.shape[1]
            raise DataFormatError(path, f"expected {n_cols} columns, found {found}")
        raise DataFormatError(path, "non-finite values")
    if len(values) == 0:
        raise DataFormatError(path, "no data rows")
    return values


def _drop_error_codes(path: Path, ranges: np.ndarray) -> None:
    """Ranges equal to the ranging firmware's error code (uint32 -1 mm) mean no range: set to 0."""
    codes = np.abs(ranges - UINT32_ERROR_M) < 1e-3
    if codes.any():
        ranges[codes] = 0.0
        log.warning("%s: %d range(s) equal to the error code %.3f m (uint32 -1 mm), read as 'no range'",
                    path, int(codes.sum()), UINT32_ERROR_M)


def _check_ranges_and_positions(path: Path, ranges: np.ndarray, pos: np.ndarray, first_line: int):
    _drop_error_codes(path, ranges)
    bad = ranges < 0
    if bad.any():
        row = int(np.argwhere(bad)[0][0])
        raise DataFormatError(path, f"negative range {ranges[bad][0]:g}", line=row + first_line)
    bad = ranges > MAX_RANGE_M
    if bad.any():
        row = int(np.argwhere(bad)[0][0])
        raise DataFormatError(
            path, f"implausible range {ranges[bad][0]:g} m (> {MAX_RANGE_M:g})", line=row + first_line
        )
    bad = np.abs(pos) > MAX_COORD_M
    if bad.any():
        row = int(np.argwhere(bad)[0][0])
        raise DataFormatError(
            path, f"implausible position {pos[bad][0]:g} m (> {MAX_COORD_M:g})", line=row + first_line
        )


def read_mcd_csv(path: str | Path, name: str | None = None) -> Sequence:
    """Read a packed MCD CSV (67 columns, ``# `` header line) into a :class:`Sequence`."""
    path = Path(path)
    if not path.is_file():
        raise DataFormatError(path, "file not found")
    with open(path, "rb") as fh:
        first = fh.readline(65536)
    if not first.strip():
        raise DataFormatError(path, "empty file" if not first else "first line is empty, expected the '# t,pt0x,...' header")
    if not first.startswith(b"#"):
        raise DataFormatError(path, "missing the '# t,pt0x,...' header line", line=1)
    header = [c.strip() for c in first.decode("utf-8", errors="replace").lstrip("#").strip().split(",")]
    if header != MCD_COLUMNS:
        raise DataFormatError(
            path, f"header has {len(header)} columns, expected the {len(MCD_COLUMNS)} MCD columns t,pt0x,...,rss_1_9", line=1
        )
    values = _read_numeric(path, len(MCD_COLUMNS), skip_header=True)
    t = values[:, 0]
    dt = np.diff(t)
    if (dt <= 0).any():
        row = int(np.argmax(dt <= 0)) + 1
        kind = "duplicate" if dt[row - 1] == 0 else "decreasing"
        raise DataFormatError(path, f"time not strictly increasing ({kind} t={t[row]!r})", line=row + 2)
    n = len(t)
    pos = values[:, 1:7].reshape(n, MCD_N_TAGS, 3)
    uwb = values[:, 7:].reshape(n, MCD_N_TAGS, MCD_N_ANCHORS, 3)
    ranges = np.ascontiguousarray(uwb[..., 0])
    power = np.ascontiguousarray(uwb[..., 1:])
    _check_ranges_and_positions(path, ranges, pos, first_line=2)
    return Sequence(
        name=name or path.stem.removesuffix("_packed"),
        t=t.copy(),
        ranges=ranges,
        pos=np.ascontiguousarray(pos),
        power=power,
        path=str(path),
    )


def write_mcd_csv(path: str | Path, seq: Sequence) -> Path:
    """``seq`` (two tags, MCD's ten anchors, with power) as a packed MCD CSV that
    :func:`read_mcd_csv` reads back (six decimals, as the simulator writes)."""
    path = Path(path)
    n = len(seq.t)
    power = seq.power if seq.power is not None else np.full((*seq.ranges.shape, 2), -200.0)
    uwb = np.concatenate([seq.ranges[..., None], power], axis=-1).reshape(n, -1)
    rows = np.concatenate([seq.t[:, None], seq.pos.reshape(n, -1), uwb], axis=1)
    if rows.shape[1] != len(MCD_COLUMNS):
        raise DataFormatError(path, f"a sequence of {seq.ranges.shape[1]} tags and {seq.ranges.shape[2]} anchors "
                              f"is not the MCD layout ({MCD_N_TAGS} tags, {MCD_N_ANCHORS} anchors)")
    path.parent.mkdir(parents=True, exist_ok=True)
    return write_mcd_rows(path, rows)


def write_mcd_rows(path: str | Path, rows: np.ndarray) -> Path:
    """Rows (T, 67) in the packed MCD column order as a CSV with its ``# t,pt0x,...`` header."""
    np.savetxt(path, rows, delimiter=",", fmt="%.6f", header=",".join(MCD_COLUMNS), comments="# ")
    return Path(path)


def read_ronet_csv(
    path: str | Path, name: str | None = None, n_anchors: int = 8, period: float = 0.05
) -> Sequence:
    """Read a RoNet CSV (no header; ``n_anchors`` ranges then x, y) into a :class:`Sequence`.

    RoNet files carry no timestamps; rows are taken as ``period`` seconds apart.
    """
    path = Path(path)
    values = _read_numeric(path, n_anchors + 2, skip_header=False)
    n = len(values)
    ranges = np.ascontiguousarray(values[:, :n_anchors].reshape(n, 1, n_anchors))
    pos = np.ascontiguousarray(values[:, n_anchors:].reshape(n, 1, 2))
    _check_ranges_and_positions(path, ranges, pos, first_line=1)
    return Sequence(
        name=name or path.stem,
        t=np.arange(n, dtype=np.float64) * period,
        ranges=ranges,
        pos=pos,
        power=None,
        path=str(path),
    )

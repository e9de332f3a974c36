"""Raw MCD UWB ROS bags -> the packed CSV layout, with ``rosbags`` (pure Python).

Reads the ``nlink_parser/LinktrackNodeframe3`` topics (``*/nlnf3``) with the message definitions
embedded in the bag (with or without a ``Header header``; without one, the bag record time is the
message time), bins them into 50 ms rows, adds the two tag positions from a body pose file, and
writes the published layout (``# t,pt0x,...,rss_1_9``, 67 columns).

Binning rule (the published files' conventions): a grid of ``bin_s`` bins anchored at the first
message stamp, bin k = [t0 + k*bin_s - bin_s/2, t0 + k*bin_s + bin_s/2); a row's time is the stamp of
the earliest message in its bin, so row times follow the stamps (and their drift), not an ideal
grid. One (dis, fp_rssi, rx_rssi) per tag and anchor and bin: when a bin holds several for the
same pair (two messages of one tag), the one whose message stamp is nearest the bin centre is
kept (counted as a duplicate in the summary). Rows without any range are dropped, empty cells
are 0.0 / -200.0 / -200.0, and only rows inside the pose file's time span are kept.
"""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation, Slerp
from tqdm import tqdm

from uloc.data.readers import MCD_COLUMNS
from uloc.errors import ULocError

log = logging.getLogger("uloc")

UWB_TYPE = "LinktrackNodeframe3"


@dataclass
class IngestSummary:
    messages: int = 0
    rows_written: int = 0
    ranges: dict = field(default_factory=dict)  # (tag, anchor) -> count
    dropped_outside_poses: int = 0
    dropped_no_range: int = 0
    duplicates: int = 0
    ignored_nodes: int = 0

    def text(self) -> str:
        per_anchor = {}
        for (k, a), n in sorted(self.ranges.items()):
            per_anchor.setdefault(a, [0, 0])[k] += n
        lines = [f"messages read: {self.messages:,}", f"rows written: {self.rows_written:,}",
                 f"rows dropped: {self.dropped_outside_poses:,} outside the pose time span, "
                 f"{self.dropped_no_range:,} without any range",
                 f"duplicate (tag, anchor) ranges in a bin, nearest-to-centre kept: {self.duplicates:,}",
                 f"nodes ignored (not an anchor, or id not mapped): {self.ignored_nodes:,}",
                 "ranges per anchor (tag 0 / tag 1): "
                 + ", ".join(f"{a}: {n[0]}/{n[1]}" for a, n in sorted(per_anchor.items()))]
        return "\n".join(lines)


def bag_files(bag: str | Path) -> list[Path]:
    path = Path(str(bag)).expanduser()
    if path.is_dir():
        files = sorted(path.glob("*.bag"))
        if not files:
            raise ULocError(f"bag={path}: folder holds no .bag files")
        return files
    if not path.is_file():
        raise ULocError(f"bag={path}: file not found")
    return [path]


def tag_of_topic(topic: str, mapping: dict | None) -> int | None:
    if mapping:
        return mapping.get(topic)
    m = re.search(r"tag(\d+)", topic)
    return int(m.group(1)) if m else None


def read_uwb(bags: list[Path], tag_topics: dict | None = None, anchor_ids: dict | None = None,
             anchor_roles=(1,), n_anchors: int = 10, summary: IngestSummary | None = None):
    """(structured array of (t, tag, anchor, dis, fp, rx), one per received range;
    the stamps of all UWB messages (M,))."""
    from rosbags.highlevel import AnyReader, AnyReaderError
    from rosbags.rosbag1 import ReaderError

    summary = summary or IngestSummary()
    records, stamps = [], []
    for bag in bags:
        try:
            with AnyReader([bag]) as reader:
                conns = [c for c in reader.connections
                         if c.msgtype.endswith(UWB_TYPE) or c.topic.endswith("/nlnf3")]
                if not conns:
                    topics = ", ".join(sorted({f"{c.topic} ({c.msgtype})" for c in reader.connections})) or "none"
                    raise ULocError(f"bag {bag}: no UWB topics (*/nlnf3, nlink_parser/LinktrackNodeframe3); has: {topics}")
                total = sum(c.msgcount for c in conns)
                for conn, t_ns, raw in tqdm(reader.messages(connections=conns), total=total, unit="msg",
                                            desc=bag.name, leave=False):
                    tag = tag_of_topic(conn.topic, tag_topics)
                    if tag is None or tag > 1:
                        raise ULocError(f"bag {bag}: topic {conn.topic} maps to no tag 0/1 (set tag_topics)")
                    msg = reader.deserialize(raw, conn.msgtype)
                    summary.messages += 1
                    header = getattr(msg, "header", None)
                    t = header.stamp.sec + header.stamp.nanosec * 1e-9 if header is not None else t_ns * 1e-9
                    stamps.append(t)
                    for node in msg.nodes:
                        anchor = (anchor_ids or {}).get(int(node.id), int(node.id)) if anchor_ids else int(node.id)
                        if int(node.role) not in anchor_roles or anchor is None or not 0 <= anchor < n_anchors:
                            summary.ignored_nodes += 1
                            continue
                        records.append((t, tag, anchor, float(node.dis), float(node.fp_rssi), float(node.rx_rssi)))
        except ULocError:
            raise
        except (AnyReaderError, ReaderError, EOFError, OSError, ValueError, KeyError, IndexError) as exc:
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise ULocError(f"bag {bag}: cannot read it, truncated or corrupt? ({first[:200]})") from None
    dtype = [("t", "f8"), ("tag", "i4"), ("anchor", "i4"), ("dis", "f8"), ("fp", "f8"), ("rx", "f8")]
    return np.array(records, dtype=dtype), np.asarray(stamps, dtype=np.float64)


def read_poses(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pose file ``[num] t x y z qx qy qz qw`` (MCD's pose_inW.csv; optional header line) ->
    (t (P,), position (P, 3), quaternion xyzw (P, 4)), sorted by time."""
    path = Path(str(path)).expanduser()
    if not path.is_file():
        raise ULocError(f"poses={path}: file not found")
    try:
        with open(path) as fh:
            first = fh.readline()
        skip = 0 if re.match(r"^\s*[-+0-9.eE]+([,\s]+[-+0-9.eE]+)+\s*$", first) else 1
        delim = "," if "," in first else None
        values = np.loadtxt(path, delimiter=delim, skiprows=skip, ndmin=2)
    except (ValueError, OSError) as exc:
        raise ULocError(f"poses={path}: not a numeric pose file ({str(exc).splitlines()[0][:160]})") from None
    if values.shape[1] not in (8, 9):
        raise ULocError(f"poses={path}: expected 8 columns (t x y z qx qy qz qw) or 9 (num first), found {values.shape[1]}")
    if values.shape[1] == 9:
        values = values[:, 1:]
    if len(values) < 2 or not np.isfinite(values).all():
        raise ULocError(f"poses={path}: needs at least two finite poses")
    order = np.argsort(values[:, 0])
    values = values[order]
    return values[:, 0], values[:, 1:4], values[:, 4:8]


def bin_rows(uwb: np.ndarray, stamps: np.ndarray, bin_s: float, n_anchors: int, summary: IngestSummary):
    """Rows (one per bin holding a message): times (R,), cells (R, 2, A, 3) of (dis, fp, rx),
    empty = (0, -200, -200)."""
    if len(uwb) == 0:
        raise ULocError("ingest: the UWB topics hold no anchor ranges")
    t0 = stamps.min()
    bins, first = np.unique(np.floor((stamps - t0) / bin_s + 0.5).astype(np.int64), return_inverse=True)
    row_t = np.full(len(bins), np.inf)
    np.minimum.at(row_t, first, stamps)
    k = np.floor((uwb["t"] - t0) / bin_s + 0.5).astype(np.int64)
    inverse = np.searchsorted(bins, k)
    cells = np.empty((len(bins), 2, n_anchors, 3))
    cells[..., 0], cells[..., 1:] = 0.0, -200.0
    best = np.full((len(bins), 2, n_anchors), np.inf)
    off_centre = np.abs(uwb["t"] - (t0 + k * bin_s))
    for i in np.argsort(off_centre, kind="stable")[::-1]:  # nearest to the centre written last, so kept
        r, tag, a = inverse[i], uwb["tag"][i], uwb["anchor"][i]
        if np.isfinite(best[r, tag, a]):
            summary.duplicates += 1
        best[r, tag, a] = off_centre[i]
        cells[r, tag, a] = (uwb["dis"][i], uwb["fp"][i], uwb["rx"][i])
    return row_t, cells


def tag_positions(row_t, pose_t, pose_p, pose_q, levers) -> np.ndarray:
    """(R, 2, 3): body position (linear) plus the rotated lever arm (orientation by slerp)."""
    pos = np.stack([np.interp(row_t, pose_t, pose_p[:, j]) for j in range(3)], axis=1)
    rot = Slerp(pose_t, Rotation.from_quat(pose_q))(row_t)
    return np.stack([pos + rot.apply(np.asarray(levers[k], float)) for k in (0, 1)], axis=1)


def ingest(bag, poses, out, tag_topics=None, anchor_ids=None, anchor_roles=(1,), n_anchors: int = 10,
           levers=None, bin_s: float = 0.05) -> IngestSummary:
    """Bag(s) + pose file -> packed CSV at ``out``; returns the summary."""
    if n_anchors != 10:
        raise ULocError("n_anchors: the packed MCD layout has 10 anchors per tag")
    levers = levers or {0: [0.4, 0.0, 0.0], 1: [-0.4, 0.0, 0.0]}
    summary = IngestSummary()
    uwb, stamps = read_uwb(bag_files(bag), tag_topics, anchor_ids, tuple(anchor_roles), n_anchors, summary)
    pose_t, pose_p, pose_q = read_poses(poses)
    row_t, cells = bin_rows(uwb, stamps, bin_s, n_anchors, summary)
    has_range = (cells[..., 0] > 0).any(axis=(1, 2))
    inside = (row_t >= pose_t[0]) & (row_t <= pose_t[-1])
    summary.dropped_no_range = int((~has_range).sum())
    summary.dropped_outside_poses = int((has_range & ~inside).sum())
    keep = has_range & inside
    row_t, cells = row_t[keep], cells[keep]
    pts = tag_positions(row_t, pose_t, pose_p, pose_q, {int(k): v for k, v in levers.items()})
    table = np.concatenate([row_t[:, None], pts.reshape(len(row_t), 6), cells.reshape(len(row_t), -1)], axis=1)
    out = Path(str(out)).expanduser()
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(out, "w") as fh:  # shortest round-trip floats, as the published files
        fh.write("# " + ",".join(MCD_COLUMNS) + "\n")
        fh.writelines(",".join(map(repr, row)) + "\n" for row in table.tolist())
    summary.rows_written = len(table)
    for k in (0, 1):
        for a in range(n_anchors):
            summary.ranges[(k, a)] = int((cells[:, k, a, 0] > 0).sum())
    return summary

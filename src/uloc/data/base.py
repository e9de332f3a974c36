"""Shared machinery of the data modules: features, labels, scaling, windows, loaders."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import lightning as L
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from uloc.data.readers import Sequence
from uloc.data.scaling import MinMaxScaler
from uloc.data.windows import anchors_heard, make_windows
from uloc.errors import ULocError

log = logging.getLogger(__name__)

FEATURES = ("ranges", "ranges+power")


def resolve_root(root: str | Path | None, what: str) -> Path:
    """The data root as an absolute path, or a one-line error that says how to point at it."""
    if root is None or str(root).strip() == "":
        raise ULocError(
            f"no data root given for {what}: set ULOC_DATA_DIR=<folder> or pass data.root=<folder>"
        )
    path = Path(str(root)).expanduser().resolve()
    if not path.is_dir():
        raise ULocError(
            f"data root {path} does not exist (expected {what} there): "
            "set ULOC_DATA_DIR=<folder> or pass data.root=<folder>"
        )
    return path


def _parse_region(region) -> tuple[tuple[float, float], float] | None:
    """``data.holdout_region``: null or {center: [x, y], radius: r} (label frame, metres)."""
    if region is None:
        return None
    try:
        center = [float(v) for v in region["center"]]
        radius = float(region["radius"])
    except (KeyError, TypeError, ValueError):
        raise ULocError(f"data.holdout_region={region}: expected {{center: [x, y], radius: r}}") from None
    if len(center) != 2 or not radius > 0:
        raise ULocError(f"data.holdout_region={region}: center needs 2 values (x, y) and radius must be > 0")
    return (center[0], center[1]), radius


def _identity_collate(batch):
    return batch


def process_group() -> tuple[int, int]:
    """(rank, world size) of this process: (0, 1) unless torch.distributed is initialized."""
    dist = torch.distributed
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


class EpochShuffleSampler(torch.utils.data.Sampler):
    """A shuffle whose order depends only on (seed, epoch), not on the global RNG's history.

    Lightning calls ``set_epoch`` at each epoch start, so a run resumed from a checkpoint sees
    the same order in each epoch as an uninterrupted run (the default RandomSampler draws from
    the global RNG, whose state a checkpoint does not hold).

    With ``world_size`` > 1 (DDP) every rank draws the same permutation and takes every
    ``world_size``-th index from ``rank``; the permutation is padded by wrapping around so that
    all ranks run the same number of steps (a rank with one batch fewer would hang the others
    in the gradient all-reduce)."""

    def __init__(self, n: int, seed: int = 0, rank: int = 0, world_size: int = 1):
        if not 0 <= rank < world_size:
            raise ValueError(f"rank {rank} outside world size {world_size}")
        self.n, self.seed, self.epoch = int(n), int(seed), 0
        self.rank, self.world_size = int(rank), int(world_size)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return -(-self.n // self.world_size)

    def __iter__(self):
        g = torch.Generator().manual_seed(self.seed * 1_000_003 + self.epoch)
        order = torch.randperm(self.n, generator=g)
        if self.world_size > 1:
            pad = len(self) * self.world_size - self.n
            order = torch.cat([order, order[:pad]])[self.rank :: self.world_size]
        return iter(order.tolist())


class ShardSampler(torch.utils.data.Sampler):
    """Evaluation order for DDP: rank r gets windows r, r + W, r + 2W, ... with no padding, so
    across ranks every window is scored exactly once (Lightning's DistributedSampler repeats
    windows to even out the ranks, which would count them twice in the test RMSE)."""

    def __init__(self, n: int, rank: int = 0, world_size: int = 1):
        self.n, self.rank, self.world_size = int(n), int(rank), int(world_size)

    def __len__(self) -> int:
        return len(range(self.rank, self.n, self.world_size))

    def __iter__(self):
        return iter(range(self.rank, self.n, self.world_size))


class WindowDataset(Dataset):
    """Windows over concatenated sequences, gathered a whole batch at a time.

    ``x`` (T, D) and ``y`` (T, O) hold all rows of a split; ``starts`` (N,) the global row
    index of each window's first step; ``seq_ids`` (N,) its sequence. ``__getitems__`` lets
    the DataLoader fetch a batch with one vectorized gather instead of N item calls.
    """

    def __init__(self, x: torch.Tensor, y: torch.Tensor, starts: np.ndarray, seq_ids: np.ndarray, seq_len: int):
        self.x, self.y, self.seq_len = x, y, seq_len
        self.starts = torch.as_tensor(starts, dtype=torch.long)
        self.seq_ids = torch.as_tensor(seq_ids, dtype=torch.long)
        self._offsets = torch.arange(seq_len)

    def __len__(self) -> int:
        return len(self.starts)

    def __getitems__(self, indices) -> dict[str, torch.Tensor]:
        starts = self.starts[torch.as_tensor(indices, dtype=torch.long)]
        idx = starts[:, None] + self._offsets[None, :]  # (B, S)
        return {
            "x": self.x[idx],  # (B, S, D)
            "y": self.y[idx],  # (B, S, O)
            "seq": self.seq_ids[torch.as_tensor(indices, dtype=torch.long)],  # (B,)
            "end": idx[:, -1],  # (B,) global row of the last step
        }

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        batch = self.__getitems__([i])
        return {k: v[0] for k, v in batch.items()}


@dataclass
class Split:
    """The rows and windows of one split (train, val or test)."""

    names: list[str]
    x: np.ndarray  # (T, D) unscaled features
    y: np.ndarray  # (T, O) unscaled labels
    t: np.ndarray  # (T,)
    row_seq: np.ndarray  # (T,) sequence id of each row
    starts: np.ndarray  # (N,) global window starts
    seq_ids: np.ndarray  # (N,)
    counts: dict[str, int] = field(default_factory=dict)  # windows per sequence


class UWBDataModule(L.LightningDataModule):
    """Base class: subclasses implement :meth:`load_sequences` and say their geometry.

    Attributes subclasses set: ``num_tags`` (tags used), ``pos_dim`` (2 or 3), ``unit``
    (``"m"`` or ``"cm"``: the unit metrics are reported in), ``tag_index`` (which tags of
    the files are used).
    """

    unit = "m"
    pos_dim = 3

    def __init__(
        self,
        seq_len: int = 20,
        min_anchors: int = 1,
        batch_size: int = 64,
        eval_batch_size: int = 512,
        num_workers: int = 0,
        val_fraction: float = 0.1,
        bin_s: float = 0.05,
        features: str = "ranges",
        tag_index: tuple[int, ...] = (0, 1),
        name: str = "",
        coverage_radius: float | None = None,
        holdout_region: dict | None = None,
    ):
        super().__init__()
        self.name = name or type(self).__name__
        self.holdout_region = _parse_region(holdout_region)
        #: test positions farther than this from every training position are "uncovered"
        self.coverage_radius = None if coverage_radius is None else float(coverage_radius)
        if features not in FEATURES:
            raise ULocError(f"data.features must be one of {'|'.join(FEATURES)}, got {features!r}")
        if not 0.0 <= float(val_fraction) < 1.0:
            raise ULocError(f"data.val_fraction must be in [0, 1), got {val_fraction}")
        if int(seq_len) < 1:
            raise ULocError(f"data.seq_len must be >= 1, got {seq_len}")
        self.seq_len = int(seq_len)
        self.min_anchors = int(min_anchors)
        self.batch_size = int(batch_size)
        self.eval_batch_size = int(eval_batch_size)
        self.num_workers = int(num_workers)
        self.val_fraction = float(val_fraction)
        self.bin_s = float(bin_s)
        self.features = features
        self.tag_index = tuple(int(i) for i in tag_index)
        self.num_tags = len(self.tag_index)
        self.x_scaler: MinMaxScaler | None = None
        self.y_scaler: MinMaxScaler | None = None
        self.splits: dict[str, Split] = {}
        self.n_anchors: int | None = None
        #: seeds the training shuffle (set from the run's seed by the fit task)
        self.shuffle_seed = 0

    def set_split(self, train, val, test) -> None:
        """The sequence names of each role; test must not share any with train or val."""
        self.names = {"train": list(train or []), "val": list(val or []), "test": list(test or [])}
        overlap = set(self.names["test"]) & (set(self.names["train"]) | set(self.names["val"]))
        if overlap:
            raise ULocError(f"data.test shares sequences with train/val: {sorted(overlap)}")

    # -- to implement -------------------------------------------------------------------
    def load_sequences(self, role: str) -> list[Sequence]:
        """The sequences of ``role`` (``train``, ``val`` or ``test``) as configured."""
        raise NotImplementedError

    def read_file(self, path: str | Path) -> Sequence:
        """One file in this data's format (for ``predict`` on a sequence outside the split)."""
        raise ULocError(f"{type(self).__name__} cannot read single files")

    # -- geometry -----------------------------------------------------------------------
    @property
    def output_dim(self) -> int:
        return self.num_tags * self.pos_dim

    @property
    def input_dim(self) -> int:
        if self.n_anchors is None:
            raise RuntimeError("input_dim is known after setup()")
        per = self.num_tags * self.n_anchors
        return per if self.features == "ranges" else 3 * per

    @property
    def test_names(self) -> list[str]:
        return self.splits["test"].names if "test" in self.splits else []

    # -- features -----------------------------------------------------------------------
    def _features(self, seq: Sequence) -> np.ndarray:
        """(T, D): ranges tag-major (tag k, anchors 0..A-1), then fps, then rss."""
        tags = list(self.tag_index)
        n = len(seq)
        parts = [seq.ranges[:, tags, :].reshape(n, -1)]
        if self.features == "ranges+power":
            if seq.power is None:
                raise ULocError(f"data.features=ranges+power: {seq.path} has no power columns")
            parts += [seq.power[:, tags, :, 0].reshape(n, -1), seq.power[:, tags, :, 1].reshape(n, -1)]
        return np.concatenate(parts, axis=1)

    def _labels(self, seq: Sequence) -> np.ndarray:
        return seq.pos[:, list(self.tag_index), : self.pos_dim].reshape(len(seq), -1)

    def _heard(self, seq: Sequence) -> np.ndarray:
        return anchors_heard(seq.ranges[:, list(self.tag_index), :])

    def _build_split(self, seqs: list[Sequence]) -> Split:
        xs, ys, ts, rows, starts, ids, counts = [], [], [], [], [], [], {}
        offset = 0
        for i, seq in enumerate(seqs):
            if self.n_anchors is None:
                self.n_anchors = seq.ranges.shape[2]
            elif seq.ranges.shape[2] != self.n_anchors:
                raise ULocError(f"{seq.path}: {seq.ranges.shape[2]} anchors, others have {self.n_anchors}")
            w = make_windows(seq.t, self._heard(seq), self.seq_len, self.min_anchors, self.bin_s)
            xs.append(self._features(seq))
            ys.append(self._labels(seq))
            ts.append(seq.t)
            rows.append(np.full(len(seq), i, dtype=np.int64))
            starts.append(w + offset)
            ids.append(np.full(len(w), i, dtype=np.int64))
            counts[seq.name] = int(len(w))
            offset += len(seq)
        if not seqs:
            return Split([], np.zeros((0, 0)), np.zeros((0, 0)), np.zeros(0), np.zeros(0, np.int64),
                         np.zeros(0, np.int64), np.zeros(0, np.int64), {})
        return Split(
            names=[s.name for s in seqs],
            x=np.concatenate(xs),
            y=np.concatenate(ys),
            t=np.concatenate(ts),
            row_seq=np.concatenate(rows),
            starts=np.concatenate(starts),
            seq_ids=np.concatenate(ids),
            counts=counts,
        )

    # -- scaler -------------------------------------------------------------------------
    def set_scaler(self, state: dict[str, np.ndarray | torch.Tensor]) -> None:
        """Use a stored scaler (from a checkpoint) instead of fitting one."""
        def arr(v):
            return v.detach().cpu().double().numpy() if isinstance(v, torch.Tensor) else np.asarray(v, np.float64)
        self.x_scaler = MinMaxScaler(arr(state["x_min"]), arr(state["x_min"]) + arr(state["x_span"]))
        self.y_scaler = MinMaxScaler(arr(state["y_min"]), arr(state["y_min"]) + arr(state["y_span"]))

    def scaler_state(self) -> dict[str, torch.Tensor]:
        xs, ys = self.x_scaler.state(), self.y_scaler.state()
        return {"x_min": xs["min"], "x_span": xs["span"], "y_min": ys["min"], "y_span": ys["span"]}

    def _train_val_sequences(self) -> tuple[list[Sequence], list[Sequence]]:
        """The training sequences less their last ``val_fraction`` (which joins the validation
        sequences): what the model trains on."""
        train = self.load_sequences("train")
        if not train:
            raise ULocError("no training sequences: data.train lists none that are present")
        val = self.load_sequences("val")
        if self.val_fraction > 0:
            kept = []
            for seq in train:
                cut = int(round(len(seq) * (1.0 - self.val_fraction)))
                kept.append(seq.slice(0, cut))
                val.append(seq.slice(cut, len(seq), name=f"{seq.name}:val"))
            train = kept
        return self.drop_holdout(train), self.drop_holdout(val)

    def drop_holdout(self, seqs: list[Sequence]) -> list[Sequence]:
        """``seqs`` less their rows whose tag midpoint lies inside ``holdout_region`` (a disc in
        xy of the label frame): each sequence becomes its stretches outside, ``<name>:<k>``, so
        that no window crosses a removed row. A spatial hold-out: test rows in the disc's core
        are then off the training map by construction (see docs/experiments.md)."""
        if self.holdout_region is None:
            return seqs
        (cx, cy), radius = self.holdout_region
        out = []
        for seq in seqs:
            mid = seq.pos[:, list(self.tag_index), :2].mean(axis=1)
            outside = np.hypot(mid[:, 0] - cx, mid[:, 1] - cy) > radius
            if outside.all():
                out.append(seq)
                continue
            edges = np.flatnonzero(np.diff(np.r_[False, outside, False].astype(np.int8)))
            for k, (a, b) in enumerate(zip(edges[::2], edges[1::2], strict=True)):
                out.append(seq.slice(int(a), int(b), name=f"{seq.name}:{k}"))
        return out

    # -- Lightning hooks ----------------------------------------------------------------
    def setup(self, stage: str | None = None) -> None:
        roles = ["train", "val", "test"] if stage in (None, "fit") else ["test"]
        if stage == "validate":
            roles = ["train", "val"]
        if stage == "predict":
            roles = ["test"]
        if all(r in self.splits for r in roles):
            return
        if "train" in roles and "train" not in self.splits:
            train, val = self._train_val_sequences()
            self.splits["train"] = self._build_split(train)
            self.splits["val"] = self._build_split(val)
            if self.x_scaler is None:
                self.x_scaler = MinMaxScaler().fit(self.splits["train"].x)
                self.y_scaler = MinMaxScaler().fit(self.splits["train"].y)
        if "test" in roles and "test" not in self.splits:
            test = self.load_sequences("test")
            if not test:
                raise ULocError("no test sequences: data.test lists none that are present")
            self.splits["test"] = self._build_split(test)
        if self.x_scaler is None:
            raise ULocError("no scaler: fit on training data first or load one from a checkpoint")
        for role in roles:
            split = self.splits[role]
            if role in ("train", "test") and len(split.starts) == 0:
                raise ULocError(f"the {role} split has no windows (seq_len={self.seq_len}, min_anchors={self.min_anchors})")
        self._log_counts(roles)

    def _log_counts(self, roles) -> None:
        for role in roles:
            split = self.splits[role]
            log.info("%s: %d windows from %d sequences (%s)", role, len(split.starts), len(split.names),
                     ", ".join(f"{k} {v}" for k, v in split.counts.items()))

    # -- extra scores -------------------------------------------------------------------
    def midpoints(self, flat: np.ndarray) -> np.ndarray:
        """(N, num_tags * pos_dim) positions -> (N, pos_dim) tag midpoints."""
        return flat.reshape(len(flat), self.num_tags, self.pos_dim).mean(axis=1)

    def train_positions(self) -> np.ndarray | None:
        """Labelled tag midpoints of the rows trained on (loaded when only testing), or None."""
        if "train" not in self.splits:
            try:
                self.splits["train"] = self._build_split(self._train_val_sequences()[0])
            except Exception as exc:  # training files absent where a checkpoint is tested
                log.info("coverage scores skipped: training sequences unavailable (%s)", exc)
                return None
        y = self.splits["train"].y
        return self.midpoints(y) if len(y) else None

    def dataset(self, role: str) -> WindowDataset:
        split = self.splits[role]
        if len(split.x) == 0:
            x = torch.zeros(0, self.input_dim)
            y = torch.zeros(0, self.output_dim)
        else:
            x = torch.from_numpy(self.x_scaler.transform(split.x))
            y = torch.from_numpy(self.y_scaler.transform(split.y))
        return WindowDataset(x, y, split.starts, split.seq_ids, self.seq_len)

    def _loader(self, role: str, shuffle: bool, batch_size: int) -> DataLoader:
        """The loaders shard themselves across DDP ranks (the tasks turn Lightning's
        ``use_distributed_sampler`` off): training padded to equal steps, evaluation unpadded."""
        dataset = self.dataset(role)
        rank, world = process_group()
        if shuffle:
            sampler = EpochShuffleSampler(len(dataset), self.shuffle_seed, rank, world)
        else:
            sampler = ShardSampler(len(dataset), rank, world) if world > 1 else None
        return DataLoader(
            dataset,
            batch_size=batch_size,
            sampler=sampler,
            num_workers=self.num_workers,
            collate_fn=_identity_collate,
            persistent_workers=self.num_workers > 0,
        )

    def train_dataloader(self) -> DataLoader:
        return self._loader("train", True, self.batch_size)

    def val_dataloader(self) -> DataLoader:
        return self._loader("val", False, self.eval_batch_size)

    def test_dataloader(self) -> DataLoader:
        return self._loader("test", False, self.eval_batch_size)

    def predict_dataloader(self) -> DataLoader:
        return self.test_dataloader()

"""The RoNet indoor data (Pozyx, 8 anchors, 2-D motion-capture ground truth)."""

from __future__ import annotations

from pathlib import Path

from uloc.data.base import UWBDataModule, resolve_root
from uloc.data.readers import Sequence, read_ronet_csv
from uloc.errors import ULocError


class RoNetDataModule(UWBDataModule):
    """RoNet files ``<root>/<subdir>/<name>.csv`` (names like ``val/02-22``).

    Errors are reported in centimetres (the RoNet convention), 2-D. Our copy lacks RoNet's own
    training files, so the default split trains on three of the ``val/`` files and validates on
    the fourth; the ``test/`` files are the test set.
    """

    unit = "cm"
    pos_dim = 2

    def __init__(
        self,
        root: str | None,
        train: list[str],
        val: list[str],
        test: list[str],
        n_anchors: int = 8,
        subdir: str = "ronet",
        **kwargs,
    ):
        kwargs.setdefault("val_fraction", 0.0)
        super().__init__(tag_index=(0,), **kwargs)
        self.root = root
        self.subdir = subdir
        self.n_file_anchors = int(n_anchors)
        self.set_split(train, val, test)

    def load_sequences(self, role: str) -> list[Sequence]:
        names = self.names[role]
        if not names:
            return []
        folder = resolve_root(self.root, f"the RoNet CSVs in {self.subdir}/") / self.subdir
        out = []
        for name in names:
            path = folder / f"{name}.csv"
            if not path.is_file():
                raise ULocError(
                    f"data.{role}: RoNet file {path} not found: set ULOC_DATA_DIR=<folder> or pass data.root=<folder>"
                )
            out.append(read_ronet_csv(path, name=name.rsplit("/", 1)[-1], n_anchors=self.n_file_anchors, period=self.bin_s))
        return out

    def read_file(self, path) -> Sequence:
        path = Path(path)
        return read_ronet_csv(path, name=path.stem, n_anchors=self.n_file_anchors, period=self.bin_s)

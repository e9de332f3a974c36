"""The MCD NTU campus data (packed CSVs, two label sources)."""

from __future__ import annotations

import logging
from pathlib import Path

from uloc.data.base import UWBDataModule, resolve_root
from uloc.data.readers import Sequence, read_mcd_csv
from uloc.errors import ULocError

log = logging.getLogger(__name__)

LABEL_SOURCES = ("slamprior", "gndtruth")
TAG_CHOICES = {"both": (0, 1), "tag0": (0,), "tag1": (1,)}
ON_MISSING = ("skip", "error")


def parse_tags(tags: str) -> tuple[int, ...]:
    if tags not in TAG_CHOICES:
        raise ULocError(f"data.tags must be one of {'|'.join(TAG_CHOICES)}, got {tags!r}")
    return TAG_CHOICES[tags]


class MCDDataModule(UWBDataModule):
    """MCD sequences from ``<root>/<subdir>/<label_source>/<name>_packed.csv``.

    ``train``/``val``/``test`` name sequences. A named sequence whose file is absent is an error,
    unless it is listed in ``optional`` (the default config lists the paper's sequences that our
    copy lacks, so the paper's split runs on what is present; one log line names the skipped
    ones) or ``on_missing=skip`` (skip any absent sequence). With
    ``val_fraction > 0`` the last fraction of every training sequence is held out for
    validation (no window crosses the cut), in addition to any sequences listed in ``val``.
    """

    unit = "m"
    pos_dim = 3

    def __init__(
        self,
        root: str | None,
        train: list[str],
        test: list[str],
        val: list[str] | None = None,
        label_source: str = "slamprior",
        tags: str = "both",
        on_missing: str = "error",
        optional: list[str] | None = None,
        subdir: str = "mcd",
        coverage_radius: float | None = 10.0,
        **kwargs,
    ):
        if label_source not in LABEL_SOURCES:
            raise ULocError(f"data.label_source must be one of {'|'.join(LABEL_SOURCES)}, got {label_source!r}")
        if on_missing not in ON_MISSING:
            raise ULocError(f"data.on_missing must be one of {'|'.join(ON_MISSING)}, got {on_missing!r}")
        super().__init__(tag_index=parse_tags(tags), coverage_radius=coverage_radius, **kwargs)
        self.root = root
        self.subdir = subdir
        self.label_source = label_source
        self.tags = tags
        self.on_missing = on_missing
        self.optional = set(optional or [])
        self.set_split(train, val, test)

    def label_dir(self) -> Path:
        root = resolve_root(self.root, f"the MCD CSVs in {self.subdir}/{self.label_source}/")
        folder = root / self.subdir / self.label_source
        if not folder.is_dir() or not any(folder.glob("*_packed.csv")):
            raise ULocError(
                f"no MCD data in {folder} (expected {self.subdir}/{self.label_source}/<sequence>_packed.csv "
                "under the data root): set ULOC_DATA_DIR=<folder> or pass data.root=<folder>"
            )
        return folder

    def load_sequences(self, role: str) -> list[Sequence]:
        names = self.names[role]
        if not names:
            return []
        folder = self.label_dir()
        present = [n for n in names if (folder / f"{n}_packed.csv").is_file()]
        missing = [n for n in names if n not in present]
        required = [n for n in missing if n not in self.optional]
        if required and self.on_missing == "error":
            raise ULocError(f"data.{role}: sequence(s) {', '.join(required)} not found in {folder} "
                            "(list them in data.optional, or pass data.on_missing=skip)")
        if missing:
            log.info("data.%s: %d of %d sequences absent from %s, skipped: %s",
                     role, len(missing), len(names), folder, ", ".join(missing))
        return [read_mcd_csv(folder / f"{n}_packed.csv", name=n) for n in present]

    def read_file(self, path) -> Sequence:
        path = Path(path)
        return read_mcd_csv(path, name=path.stem.removesuffix("_packed"))

    # -- frame G ------------------------------------------------------------------------
    def site(self):
        """The site file (anchors, T_G_L), or None when the data has none."""
        from uloc.evaluation.site import load_site

        path = resolve_root(self.root, "the site file") / self.subdir / "site.yaml"
        return load_site(path) if path.is_file() else None

    def label_to_g(self, site):
        """The map from this data's label frame into G: ``T_G_L`` for slamprior, identity else."""
        return site.to_g if self.label_source == "slamprior" else (lambda p: p)

    def truth(self, names: list[str]) -> dict:
        """{name: (t, tag positions (T, num_tags, 3) in G)} from the gndtruth files present."""
        folder = resolve_root(self.root, "gndtruth") / self.subdir / "gndtruth"
        out = {}
        for name in names:
            path = folder / f"{name}_packed.csv"
            if path.is_file():
                seq = read_mcd_csv(path, name=name)
                out[name] = (seq.t, seq.pos[:, list(self.tag_index), :])
        return out

"""The site file (``site.yaml``): surveyed anchors in frame G, ``T_G_L``, map image extent."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from uloc.errors import DataFormatError


@dataclass
class Site:
    anchors: np.ndarray  # (A, 3) frame G, row a = anchor a
    T_G_L: np.ndarray  # (4, 4)
    map_image: Path | None = None
    map_extent: tuple[float, float, float, float] | None = None  # x0, x1, y0, y1

    def to_g(self, points_l: np.ndarray) -> np.ndarray:
        """(..., 3) points in frame L -> frame G."""
        return points_l @ self.T_G_L[:3, :3].T + self.T_G_L[:3, 3]

    def to_l(self, points_g: np.ndarray) -> np.ndarray:
        """(..., 3) points in frame G -> frame L (the inverse of ``to_g``)."""
        return (points_g - self.T_G_L[:3, 3]) @ self.T_G_L[:3, :3]


def load_site(path: str | Path) -> Site:
    path = Path(path)
    try:
        doc = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise DataFormatError(path, f"cannot read site file ({str(exc).splitlines()[0]})") from None
    try:
        names = sorted(doc["anchors"], key=lambda k: int(str(k).rsplit("_", 1)[-1]))
        anchors = np.asarray([doc["anchors"][k] for k in names], dtype=np.float64)
        T = np.asarray(doc.get("T_G_L", np.eye(4)), dtype=np.float64)
    except (KeyError, TypeError, ValueError) as exc:
        raise DataFormatError(path, f"malformed site file ({exc})") from None
    if anchors.ndim != 2 or anchors.shape[1] != 3 or T.shape != (4, 4) or not np.isfinite(T).all():
        raise DataFormatError(path, "site file needs anchors as [x, y, z] and a 4x4 T_G_L")
    extent = doc.get("map_image_extent")
    image = path.parent / "ntu_map_2d.png"
    return Site(
        anchors=anchors,
        T_G_L=T,
        map_image=image if image.is_file() else None,
        map_extent=(extent["x"][0], extent["x"][1], extent["y"][0], extent["y"][1]) if extent else None,
    )

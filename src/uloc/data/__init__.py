"""Readers, windowing, scaling, simulation and Lightning data modules."""

from uloc.data.readers import Sequence, read_mcd_csv, read_ronet_csv
from uloc.data.scaling import MinMaxScaler
from uloc.data.windows import make_windows

__all__ = ["Sequence", "read_mcd_csv", "read_ronet_csv", "MinMaxScaler", "make_windows"]

"""ULOC's Mamba model: selective scan (reference, pure-PyTorch fast, optional C++ CPU kernel),
Mamba blocks, the localizer."""

from uloc.models.mamba import kernel
from uloc.models.mamba.block import Mamba, MambaBlock, MambaConfig, ResidualBlock, RMSNorm
from uloc.models.mamba.localizer import MambaLocalizer
from uloc.models.mamba.scan import selective_scan, selective_scan_ref

__all__ = [
    "Mamba", "MambaBlock", "MambaConfig", "ResidualBlock", "RMSNorm", "MambaLocalizer",
    "selective_scan", "selective_scan_ref", "kernel",
]

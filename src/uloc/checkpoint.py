"""Safe checkpoint loading: tensors and plain data only, never pickled code."""

from __future__ import annotations

import pickle
import zipfile
from pathlib import Path

import torch

from uloc.errors import ULocError


def load_checkpoint(path: str | Path, map_location="cpu") -> dict:
    """Load a checkpoint with ``weights_only=True``; errors name the file and the problem."""
    path = Path(str(path)).expanduser()
    if not path.is_file():
        raise ULocError(f"ckpt_path {path}: file not found")
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else "unsafe content"
        raise ULocError(f"ckpt_path {path}: refused, not a plain-data checkpoint ({first[:160]})") from None
    except (RuntimeError, EOFError, zipfile.BadZipFile, OSError, ValueError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ULocError(f"ckpt_path {path}: corrupt or truncated checkpoint ({first[:160]})") from None
    if not isinstance(ckpt, dict) or "state_dict" not in ckpt or "hyper_parameters" not in ckpt:
        raise ULocError(f"ckpt_path {path}: not a uloc checkpoint (no state_dict/hyper_parameters)")
    return ckpt

"""Min-max scaling fitted on training data only.

Written here rather than taken from scikit-learn: its state must live as tensors in the model
checkpoint (no pickles) and unscale on the model's device inside the LightningModule.
"""

from __future__ import annotations

import numpy as np
import torch


class MinMaxScaler:
    """Per-feature min-max scaling to [0, 1]; constant features get a span of 1."""

    def __init__(self, minimum=None, maximum=None):
        self.min = None if minimum is None else np.asarray(minimum, dtype=np.float64)
        self.max = None if maximum is None else np.asarray(maximum, dtype=np.float64)

    def fit(self, values: np.ndarray) -> MinMaxScaler:
        values = np.asarray(values, dtype=np.float64).reshape(-1, np.shape(values)[-1])
        if len(values) == 0:
            raise ValueError("MinMaxScaler.fit: no rows")
        self.min = values.min(axis=0)
        self.max = values.max(axis=0)
        return self

    @property
    def span(self) -> np.ndarray:
        span = self.max - self.min
        return np.where(span > 0, span, 1.0)

    def transform(self, values: np.ndarray) -> np.ndarray:
        return ((values - self.min) / self.span).astype(np.float32)

    def inverse(self, values: np.ndarray) -> np.ndarray:
        return values * self.span + self.min

    def state(self) -> dict[str, torch.Tensor]:
        return {
            "min": torch.as_tensor(self.min, dtype=torch.float32),
            "span": torch.as_tensor(self.span, dtype=torch.float32),
        }

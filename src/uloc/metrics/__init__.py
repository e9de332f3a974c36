"""Metrics: RMSE of the Euclidean position error, overall and per sequence (torchmetrics)."""

from uloc.metrics.rmse import GroupedRMSE, position_of_interest

__all__ = ["GroupedRMSE", "position_of_interest"]

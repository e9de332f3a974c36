from __future__ import annotations

import torch
from torchmetrics import Metric


def position_of_interest(pos: torch.Tensor, num_tags: int, pos_dim: int) -> torch.Tensor:
    """(..., num_tags * pos_dim) -> (..., pos_dim): the midpoint of the tags (one tag: itself)."""
    return pos.reshape(*pos.shape[:-1], num_tags, pos_dim).mean(dim=-2)


class GroupedRMSE(Metric):
    """sqrt(mean |p_hat - p|^2) of the Euclidean error, overall and per group (sequence).

    States are sums, reduced by summation across processes, so DDP gathers them exactly.
    """

    full_state_update = False
    higher_is_better = False

    def __init__(self, num_groups: int = 1, **kwargs):
        super().__init__(**kwargs)
        self.num_groups = int(num_groups)
        self.add_state("sum_sq", default=torch.zeros(self.num_groups, dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("count", default=torch.zeros(self.num_groups, dtype=torch.float64), dist_reduce_fx="sum")

    def update(self, pred: torch.Tensor, target: torch.Tensor, groups: torch.Tensor | None = None) -> None:
        """pred, target: (B, pos_dim); groups: (B,) int in [0, num_groups) or None (group 0)."""
        sq = (pred.double() - target.double()).pow(2).sum(dim=-1)  # (B,)
        if groups is None:
            groups = torch.zeros(len(sq), dtype=torch.long, device=sq.device)
        self.sum_sq.index_add_(0, groups, sq)
        self.count.index_add_(0, groups, torch.ones_like(sq))

    def compute(self) -> dict[str, torch.Tensor]:
        total = self.count.sum().clamp_min(1.0)
        return {
            "overall": (self.sum_sq.sum() / total).sqrt(),
            "per_group": (self.sum_sq / self.count.clamp_min(1.0)).sqrt(),
            "count": self.count,
        }

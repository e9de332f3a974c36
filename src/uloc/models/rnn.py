"""The RNN family (RoNet-style baselines): RNN / GRU / LSTM, uni- or bidirectional.

Linear(inputs -> 128) + ReLU, then 3 stacked levels. Level k: recurrent layer with hidden size
256, 128, 64 (input 128, then the previous level's output), ReLU, an efficient-channel-attention
gate (per channel sigmoid(w * mean over time), one shared scalar w) with a residual connection,
Linear to half the hidden size (128, 64, 32), non-affine BatchNorm; then ReLU and
Linear(32 -> outputs) per step. BiLSTM at the defaults has ~1.21 M parameters, as the paper's code.
"""

from __future__ import annotations

import torch
from torch import nn

CELLS = {"rnn": nn.RNN, "gru": nn.GRU, "lstm": nn.LSTM}


class ECAGate(nn.Module):
    """x * sigmoid(w * mean_t(x)) + x with one shared scalar weight w. x: (B, L, C)."""

    def __init__(self):
        super().__init__()
        self.weight = nn.Parameter(torch.ones(1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        gate = torch.sigmoid(self.weight * x.mean(dim=1, keepdim=True))  # (B, 1, C)
        return x * gate + x


class RNNLevel(nn.Module):
    def __init__(self, cell: str, input_size: int, hidden: int, bidirectional: bool):
        super().__init__()
        self.rnn = CELLS[cell](input_size, hidden, batch_first=True, bidirectional=bidirectional)
        width = hidden * (2 if bidirectional else 1)
        self.eca = ECAGate()
        self.proj = nn.Linear(width, hidden // 2)
        self.norm = nn.BatchNorm1d(hidden // 2, affine=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y, _ = self.rnn(x)  # (B, L, H*dirs)
        y = self.eca(torch.relu(y))
        y = self.proj(y)  # (B, L, H/2)
        return self.norm(y.transpose(1, 2)).transpose(1, 2)


class RNNLocalizer(nn.Module):
    """Sequence of range vectors (B, L, input_dim) -> positions (B, L, output_dim)."""

    def __init__(
        self,
        input_dim: int,
        output_dim: int,
        cell: str = "lstm",
        bidirectional: bool = True,
        embed_dim: int = 128,
        hidden: tuple[int, ...] = (256, 128, 64),
    ):
        super().__init__()
        if cell not in CELLS:
            raise ValueError(f"model.net.cell must be one of {'|'.join(CELLS)}, got {cell!r}")
        self.embed = nn.Sequential(nn.Linear(input_dim, embed_dim), nn.ReLU())
        levels, size = [], embed_dim
        for h in hidden:
            levels.append(RNNLevel(cell, size, int(h), bidirectional))
            size = int(h) // 2
        self.levels = nn.ModuleList(levels)
        self.head = nn.Linear(size, output_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.embed(x)  # (B, L, E)
        for level in self.levels:
            h = level(h)
        return self.head(torch.relu(h))  # (B, L, output_dim)

"""ULOC's network: Linear(inputs -> d_model) + ReLU, + a learnable position embedding per step
index, Mamba blocks, ReLU, Linear(d_model -> outputs) per step.

Streaming. The position embedding ties the trained model to its window length ``seq_len``:
  * ``pos_embedding="learned"`` (the paper): ``step()`` adds the embedding of the current step
    index, so stepping through a window of ``seq_len`` inputs from a zero state reproduces
    ``forward()`` on that window, step by step. Past ``seq_len`` steps the model leaves what it was
    trained on; to stream indefinitely, re-run ``forward()`` on the last ``seq_len`` inputs (a rolling
    window, constant O(seq_len) cost per step): :class:`RollingWindow`.
  * ``pos_embedding="none"``: no position embedding; ``step()`` reproduces ``forward()`` at every
    step of any length, with constant cost per step and unbounded context (the Mamba state).
"""

from __future__ import annotations

from collections import deque

import torch
from torch import nn

from uloc.models.mamba.block import Mamba, MambaConfig

POS_EMBEDDINGS = ("learned", "none")


class MambaLocalizer(nn.Module):
    def __init__(
        self,
        input_dim: int,
        output_dim: int,
        d_model: int = 128,
        n_layers: int = 4,
        d_state: int = 16,
        expand: int = 2,
        d_conv: int = 4,
        dt_rank: int | str = "auto",
        seq_len: int = 20,
        pos_embedding: str = "learned",
        scan: str = "kernel",
    ):
        super().__init__()
        if pos_embedding not in POS_EMBEDDINGS:
            raise ValueError(f"pos_embedding must be one of {'|'.join(POS_EMBEDDINGS)}, got {pos_embedding!r}")
        self.seq_len = int(seq_len)
        self.embed = nn.Linear(input_dim, d_model)
        self.pos = nn.Parameter(torch.zeros(self.seq_len, d_model)) if pos_embedding == "learned" else None
        if self.pos is not None:
            nn.init.normal_(self.pos, std=0.02)
        self.cfg = MambaConfig(d_model=d_model, n_layers=n_layers, d_state=d_state, expand=expand,
                               d_conv=d_conv, dt_rank=dt_rank, scan=scan)
        self.mamba = Mamba(self.cfg)
        self.head = nn.Linear(d_model, output_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, L, input_dim) -> (B, L, output_dim); with a position embedding L <= seq_len."""
        h = torch.relu(self.embed(x))  # (B, L, d_model)
        if self.pos is not None:
            length = x.shape[1]
            if length > self.seq_len:
                raise ValueError(f"input length {length} > seq_len {self.seq_len} of the position embedding")
            h = h + self.pos[:length]
        h = self.mamba(h)
        return self.head(torch.relu(h))

    def init_state(self, batch: int = 1, device=None, dtype=torch.float32) -> dict:
        return {"t": 0, "layers": self.mamba.init_state(batch, device, dtype)}

    def step(self, x: torch.Tensor, state: dict):
        """One 50 ms input (B, input_dim) and the state -> output (B, output_dim), new state."""
        h = torch.relu(self.embed(x))
        t = state["t"]
        if self.pos is not None:
            if t >= self.seq_len:
                raise ValueError(f"step {t} >= seq_len {self.seq_len}: use RollingWindow, or pos_embedding=none")
            h = h + self.pos[t]
        h, layers = self.mamba.step(h, state["layers"])
        return self.head(torch.relu(h)), {"t": t + 1, "layers": layers}


class RollingWindow:
    """Streams any sequence model trained on windows of ``seq_len``: each call appends one input
    and returns the prediction for the last step of the latest window (the batch-mode result)."""

    def __init__(self, net: nn.Module, seq_len: int):
        self.net, self.seq_len = net, int(seq_len)
        self.buffer: deque[torch.Tensor] = deque(maxlen=self.seq_len)

    @torch.no_grad()
    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        """x: (B, input_dim) -> (B, output_dim)."""
        self.buffer.append(x)
        window = torch.stack(list(self.buffer), dim=1)  # (B, <=S, input_dim)
        return self.net(window)[:, -1]

"""Mamba blocks: ``Mamba -> ResidualBlock(norm, mixer) -> MambaBlock``, with a ``step()`` path.

Parameter names (``in_proj, conv1d, x_proj, dt_proj, A_log, D, out_proj``, ``norm.weight``)
follow mamba.py / mamba_ssm, so weights line up with those implementations. Shapes are
(B, L, D) at every boundary.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from uloc.models.mamba import kernel
from uloc.models.mamba.scan import SCANS


@dataclass
class MambaConfig:
    d_model: int = 128
    n_layers: int = 4
    d_state: int = 16  # N
    expand: int = 2  # E: d_inner = E * d_model
    d_conv: int = 4
    dt_rank: int | str = "auto"  # ceil(d_model / 16)
    dt_min: float = 1e-3
    dt_max: float = 0.1
    dt_init_floor: float = 1e-4
    dt_scale: float = 1.0
    rms_norm_eps: float = 1e-5
    bias: bool = False
    conv_bias: bool = True
    scan: str = "kernel"  # kernel | fast | compiled | ref (see uloc.models.mamba.scan.SCANS)

    def __post_init__(self):
        self.d_inner = self.expand * self.d_model
        if self.dt_rank == "auto":
            self.dt_rank = math.ceil(self.d_model / 16)
        if self.scan not in SCANS:
            raise ValueError(f"scan must be one of {'|'.join(SCANS)}, got {self.scan!r}")
        if self.scan == "kernel":
            kernel.load_kernel()  # before any torch.compile tracing; falls back with a warning


def causal_conv(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
    """Causal depthwise conv over time in (B, L, C), equal to ``Conv1d(C, C, K, groups=C,
    padding=K-1)(x.transpose(1, 2))[..., :L]``; as K shifted multiply-adds it is several times
    faster on CPU than the depthwise convolution kernels (forward and backward).
    weight: (C, 1, K)."""
    length, k = x.shape[1], weight.shape[-1]
    # (K, C), contiguous over channels: with the (C, K) view's stride-K taps inductor's kernels
    # for this conv and its SiLU stayed scalar (a scalar exp per element)
    w = weight[:, 0, :].t().contiguous()
    out = x * w[k - 1]
    for j in range(1, min(k, length)):
        # tap k-1-j sees the input j steps back
        out = out + F.pad(x[:, : length - j], (0, 0, j, 0)) * w[k - 1 - j]
    return out if bias is None else out + bias


def conv_silu(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None, use_kernel: bool) -> torch.Tensor:
    """``silu(causal_conv(x, weight, bias))``; with ``use_kernel``, on CPU, by the C++ kernel
    (one pass forward and backward instead of inductor's padded copies)."""
    if use_kernel and x.device.type == "cpu" and kernel.available() and x.dtype in (torch.float32, torch.float64):
        if bias is None:
            bias = x.new_zeros(x.shape[-1])
        return torch.ops.uloc_scan.conv_silu(x, weight[:, 0, :].t().contiguous(), bias)
    return F.silu(causal_conv(x, weight, bias))


class RMSNorm(nn.Module):
    def __init__(self, d_model: int, eps: float = 1e-5):
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(d_model))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * torch.rsqrt(x.pow(2).mean(-1, keepdim=True) + self.eps) * self.weight


class MambaBlock(nn.Module):
    """The selective-SSM mixer. x: (B, L, d_model) -> (B, L, d_model)."""

    def __init__(self, cfg: MambaConfig):
        super().__init__()
        self.cfg = cfg
        ed, n = cfg.d_inner, cfg.d_state
        self.in_proj = nn.Linear(cfg.d_model, 2 * ed, bias=cfg.bias)
        self.conv1d = nn.Conv1d(ed, ed, kernel_size=cfg.d_conv, groups=ed, padding=cfg.d_conv - 1,
                                bias=cfg.conv_bias)
        self.x_proj = nn.Linear(ed, cfg.dt_rank + 2 * n, bias=False)
        self.dt_proj = nn.Linear(cfg.dt_rank, ed, bias=True)
        # init as mamba_ssm: dt_proj weight uniform(+-dt_rank^-0.5 * dt_scale); dt bias =
        # inverse softplus of dt ~ log-uniform in [dt_min, dt_max]; A = -(1..N); D = 1
        std = cfg.dt_rank**-0.5 * cfg.dt_scale
        nn.init.uniform_(self.dt_proj.weight, -std, std)
        dt = torch.exp(torch.rand(ed) * (math.log(cfg.dt_max) - math.log(cfg.dt_min)) + math.log(cfg.dt_min))
        dt = dt.clamp(min=cfg.dt_init_floor)
        with torch.no_grad():
            self.dt_proj.bias.copy_(dt + torch.log(-torch.expm1(-dt)))
        self.A_log = nn.Parameter(torch.log(torch.arange(1, n + 1, dtype=torch.float32).repeat(ed, 1)))  # (ED, N)
        self.D = nn.Parameter(torch.ones(ed))
        self.A_log._no_weight_decay = True
        self.D._no_weight_decay = True
        self.out_proj = nn.Linear(ed, cfg.d_model, bias=cfg.bias)
        self.scan_name = cfg.scan  # a name, not the function: survives pickling (DDP spawn)

    def __setstate__(self, state):
        super().__setstate__(state)
        if self.scan_name == "kernel":  # an unpickled copy (a spawned worker) loads the kernel too
            kernel.load_kernel()

    def _project(self, x: torch.Tensor):
        """x (B, L, ED) after conv+SiLU -> delta (before softplus, without bias), B, C."""
        cfg = self.cfg
        dbc = self.x_proj(x)  # (B, L, R + 2N)
        delta, Bm, Cm = torch.split(dbc, [cfg.dt_rank, cfg.d_state, cfg.d_state], dim=-1)
        delta = F.linear(delta, self.dt_proj.weight)  # (B, L, ED); bias added inside the scan
        return delta, Bm, Cm

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x, z = self.in_proj(x).chunk(2, dim=-1)  # (B, L, ED) each
        # the conv follows the scan's choice (export sets scan_name to the pure-PyTorch "fast")
        x = conv_silu(x, self.conv1d.weight, self.conv1d.bias, self.scan_name == "kernel")  # (B, L, ED)
        delta, Bm, Cm = self._project(x)
        A = -torch.exp(self.A_log.float())  # (ED, N)
        y = SCANS[self.scan_name](x, delta, A, Bm, Cm, D=self.D.float(), z=z,
                                  delta_bias=self.dt_proj.bias.float(), delta_softplus=True)
        return self.out_proj(y)  # (B, L, d_model)

    def init_state(self, batch: int, device=None, dtype=torch.float32):
        """(h (B, ED, N), conv inputs (B, ED, d_conv - 1)), all zeros."""
        cfg = self.cfg
        return (torch.zeros(batch, cfg.d_inner, cfg.d_state, device=device, dtype=dtype),
                torch.zeros(batch, cfg.d_inner, cfg.d_conv - 1, device=device, dtype=dtype))

    def step(self, x: torch.Tensor, state):
        """One time step. x: (B, d_model) -> (B, d_model), new state. Constant cost per step."""
        h, inputs = state
        x, z = self.in_proj(x).chunk(2, dim=-1)  # (B, ED)
        window = torch.cat([inputs, x[:, :, None]], dim=2)  # (B, ED, d_conv)
        xc = (window * self.conv1d.weight[:, 0, :]).sum(-1)
        if self.conv1d.bias is not None:
            xc = xc + self.conv1d.bias
        xc = F.silu(xc)
        delta, Bm, Cm = self._project(xc[:, None, :])
        delta = F.softplus(delta[:, 0] + self.dt_proj.bias)  # (B, ED)
        A = -torch.exp(self.A_log.float())
        h = torch.exp(delta[:, :, None] * A) * h + (delta * xc)[:, :, None] * Bm[:, 0, None, :]
        y = (h * Cm[:, 0, None, :]).sum(-1) + self.D * xc
        y = y * F.silu(z)
        return self.out_proj(y), (h, window[:, :, 1:])


class ResidualBlock(nn.Module):
    def __init__(self, cfg: MambaConfig):
        super().__init__()
        self.mixer = MambaBlock(cfg)
        self.norm = RMSNorm(cfg.d_model, cfg.rms_norm_eps)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.mixer(self.norm(x)) + x

    def step(self, x: torch.Tensor, state):
        out, state = self.mixer.step(self.norm(x), state)
        return out + x, state


class Mamba(nn.Module):
    def __init__(self, cfg: MambaConfig):
        super().__init__()
        self.cfg = cfg
        self.layers = nn.ModuleList([ResidualBlock(cfg) for _ in range(cfg.n_layers)])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for layer in self.layers:
            x = layer(x)
        return x

    def init_state(self, batch: int, device=None, dtype=torch.float32):
        return [layer.mixer.init_state(batch, device, dtype) for layer in self.layers]

    def step(self, x: torch.Tensor, states):
        new = []
        for layer, state in zip(self.layers, states, strict=True):
            x, state = layer.step(x, state)
            new.append(state)
        return x, new

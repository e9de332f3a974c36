"""The optional C++ CPU kernels of the Mamba mixer (``csrc/scan_cpu.cpp``), built on first use.

Why kernels besides the pure-PyTorch scan: profiling the compiled training step (batch 64, this
project's 2-core machine) showed ~70 % of its time in inductor's kernels for the scan's backward
(~14 ms per block), which cannot keep the reverse scan's sums over the states and over the
channels in one pass; its kernels for the causal conv + SiLU wrote padded copies of the input.
The hand-written kernels (one task per batch row and 16 channels, 8 on x86-64 without AVX-512,
the channels as SIMD lanes, the states recomputed in the backward instead of stored; softplus,
skip and gate fused in) take ~1.2 ms forward and ~3 ms backward per block for the scan, ~0.2 /
0.3 ms for the conv: training ~2x faster than the compiled pure-PyTorch model (README, Speed).

They are built by ``torch.utils.cpp_extension`` with the C++ compiler that torch.compile needs
on CPU anyway (plus ninja, a dependency), once per machine and CPU type, cached in
``$TORCH_EXTENSIONS_DIR`` (default ``~/.cache/torch_extensions``). Where that fails (no compiler,
no ninja, no OpenMP) ``scan=kernel`` runs the pure-PyTorch scan after one warning that says why;
``ULOC_SCAN_KERNEL=0`` switches the kernels off silently.

The ops (``torch.ops.uloc_scan.fwd`` / ``gated_fwd`` / ``conv_silu`` and their ``*bwd``) have fake
(meta) implementations and registered autograd formulas, so they work eagerly and inside
``torch.compile`` alike.
"""

from __future__ import annotations

import hashlib
import logging
import os
import platform
import warnings
from pathlib import Path

import torch

SOURCE = Path(__file__).with_name("csrc") / "scan_cpu.cpp"

_state: dict[str, object] = {"ok": None}
log = logging.getLogger(__name__)


def _cpu_tag() -> str:
    """A short hash of this CPU's model and feature flags: the kernel is built with
    -march=native, so a cache shared between different machines must not mix builds."""
    text = platform.machine()
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
        text += "".join(sorted({ln for ln in lines if ln.startswith(("model name", "flags", "Features"))}))
    except OSError:
        text += platform.processor()
    return hashlib.sha1(text.encode()).hexdigest()[:8]


def _flags() -> list[str]:
    flags = ["-O3", "-march=native", "-fopenmp"]
    if platform.machine() in ("x86_64", "AMD64"):
        flags.append("-mprefer-vector-width=512")  # GCC otherwise keeps AVX-512 CPUs at 256 bits
    return flags


def _register() -> None:
    """Fake implementations and autograd for the ops; once per process."""
    if _state.get("registered"):
        return

    @torch.library.register_fake("uloc_scan::fwd")
    def _fwd_fake(u, delta, A, B, C):
        return torch.empty_like(u)

    @torch.library.register_fake("uloc_scan::bwd")
    def _bwd_fake(gy, u, delta, A, B, C):
        return (torch.empty_like(u), torch.empty_like(u), torch.empty_like(A), B.new_empty(B.shape),
                C.new_empty(C.shape))

    @torch.library.register_fake("uloc_scan::gated_fwd")
    def _gated_fake(u, dt, A, B, C, D, z, delta_bias):
        return torch.empty_like(u)

    @torch.library.register_fake("uloc_scan::gated_bwd")
    def _gated_bwd_fake(gy, u, dt, A, B, C, D, z, delta_bias):
        return (torch.empty_like(u), torch.empty_like(u), torch.empty_like(A), B.new_empty(B.shape),
                C.new_empty(C.shape), torch.empty_like(D), z.new_empty(z.shape), torch.empty_like(delta_bias))

    @torch.library.register_fake("uloc_scan::conv_silu")
    def _conv_fake(x, w, bias):
        return x.new_empty(x.shape)

    @torch.library.register_fake("uloc_scan::conv_silu_bwd")
    def _conv_bwd_fake(g, x, w, bias):
        return x.new_empty(x.shape), torch.empty_like(w), torch.empty_like(bias)

    # each forward op saves its inputs; its backward op takes (grad, *inputs)
    def setup_context(ctx, inputs, output):
        ctx.save_for_backward(*inputs)

    for forward, backward in (("fwd", "bwd"), ("gated_fwd", "gated_bwd"), ("conv_silu", "conv_silu_bwd")):
        op = getattr(torch.ops.uloc_scan, backward)
        torch.library.register_autograd(
            f"uloc_scan::{forward}", lambda ctx, g, op=op: op(g.contiguous(), *ctx.saved_tensors),
            setup_context=setup_context)
    _state["registered"] = True


def load_kernel() -> bool:
    """Build (first time on this machine) and load the kernel; False, with one warning, where
    that is impossible. Idempotent."""
    if _state["ok"] is None:
        if os.environ.get("ULOC_SCAN_KERNEL", "1") == "0":
            _state["ok"] = False
            return False
        try:
            from torch.utils.cpp_extension import load

            log.info("selective scan: loading the C++ CPU kernel (a machine's first use builds it, ~10 s)")
            load(name=f"uloc_scan_cpu_{_cpu_tag()}", sources=[str(SOURCE)], extra_cflags=_flags(),
                 extra_ldflags=["-fopenmp"], is_python_module=False, verbose=False)
            _register()
            _state["ok"] = True
        except Exception as exc:  # no compiler, no ninja, no OpenMP, a compile error
            first = str(exc).strip().splitlines()[0][:200] if str(exc).strip() else ""
            warnings.warn(f"selective scan: the C++ CPU kernel could not be built ({type(exc).__name__}: "
                          f"{first}); scan=kernel runs the pure-PyTorch scan", RuntimeWarning, stacklevel=2)
            _state["ok"] = False
    return bool(_state["ok"])


def available() -> bool:
    """Whether the kernel is loaded (no build attempt: cheap, and traceable by torch.compile)."""
    return _state["ok"] is True

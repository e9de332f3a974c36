"""The selective scan of Mamba (Gu & Dao), in the (B, L, ·) layout.

Semantics of ``selective_scan_ref`` in mamba_ssm (the specification), for inputs
``u`` (B, L, D), ``delta`` (B, L, D), ``A`` (D, N), ``B`` (B, L, N), ``C`` (B, L, N):

    delta = softplus(delta + delta_bias)            (when delta_softplus)
    h_t   = exp(delta_t ⊗ A) ⊙ h_{t-1} + (delta_t · u_t) ⊗ B_t       h: (B, D, N), h_{-1} = 0
    y_t   = h_t · C_t + D ⊙ u_t                      y: (B, L, D)
    y    *= silu(z)                                  (when z is given)

computed in float32 (or float64 when the inputs are). mamba_ssm uses (B, D, L); we keep
(B, L, D) at every boundary, like ``batch_first`` RNNs.

``selective_scan`` is the fast version: a custom autograd function with a hand-written backward
(a reverse scan) instead of autograd through a per-step graph, that never materialises the
(B, L, D, N) tensors of exp(delta ⊗ A) or delta·B·u. Three ways to run it, same numbers:

* eager (``_EagerScanFn``): in-place updates of one (B, D, N) state tile that stays in cache;
  runs anywhere (CPU, CUDA) with no compiler;
* compiled (``_CompiledScanFn``): the same loops (``_scan_forward`` / ``_scan_backward``) compiled
  by ``torch.compile``: inductor fuses each loop over time into a few C++/Triton kernels, with the
  state in registers. Falls back to eager, with one warning, when compiling fails (no compiler);
* inside a ``torch.compile``'d model (``UWBLocalizer(compile=True)``) the loops are traced into
  the model's graph (``_LoopScanFn``), so inductor fuses them with the surrounding ops.

Written here since no library offers a fast CPU selective scan: mamba_ssm is CUDA-only and
mambapy materialises (B, L, D, N) tensors (~117-136 windows/s training at our sizes here).
``backend="kernel"`` (the default ``scan`` of the model) runs CPU tensors through the optional
C++ kernel of :mod:`uloc.models.mamba.kernel` instead: the same function, faster still.
"""

from __future__ import annotations

import functools
import warnings

import torch
import torch.nn.functional as F

from uloc.models.mamba import kernel


def selective_scan_ref(u, delta, A, B, C, D=None, z=None, delta_bias=None, delta_softplus=False,
                       return_last_state=False):
    """Plain reference scan (a loop over time, autograd through every step)."""
    dtype_in = u.dtype
    compute = torch.float64 if u.dtype == torch.float64 else torch.float32
    u, delta, A, B, C = (t.to(compute) for t in (u, delta, A, B, C))
    if delta_bias is not None:
        delta = delta + delta_bias.to(compute)
    if delta_softplus:
        delta = F.softplus(delta)
    batch, length, dim = u.shape
    h = u.new_zeros(batch, dim, A.shape[1])  # (B, D, N)
    ys = []
    for t in range(length):
        dA = torch.exp(delta[:, t, :, None] * A)  # (B, D, N)
        dBu = (delta[:, t] * u[:, t])[:, :, None] * B[:, t, None, :]  # (B, D, N)
        h = dA * h + dBu
        ys.append((h * C[:, t, None, :]).sum(-1))  # (B, D)
    y = torch.stack(ys, dim=1)  # (B, L, D)
    if D is not None:
        y = y + u * D.to(compute)
    if z is not None:
        y = y * F.silu(z.to(compute))
    y = y.to(dtype_in)
    return (y, h) if return_last_state else y


def _scan_forward(u, delta, A, Bm, Cm, keep_states: bool = True):
    """y (B, L, D) and, when ``keep_states``, the states hs (B, L, D, N) for the backward.

    Plain tensor code written for fusion: under torch.compile the whole loop becomes one kernel
    per (b, d) row that keeps h in registers."""
    length = u.shape[1]
    du = delta * u
    h = u.new_zeros(u.shape[0], u.shape[2], A.shape[1])  # (B, D, N)
    ys, hs = [], []
    for t in range(length):
        h = torch.exp(delta[:, t, :, None] * A) * h + du[:, t, :, None] * Bm[:, t, None, :]
        if keep_states:
            hs.append(h)
        ys.append((h * Cm[:, t, None, :]).sum(-1))  # (B, D)
    y = torch.stack(ys, dim=1)
    return (y, torch.stack(hs, dim=1)) if keep_states else (y, None)


def _scan_backward(gy, u, delta, A, Bm, Cm, hs):
    """Gradients w.r.t. (u, delta, A, B, C) by a reverse scan; every reduction is done on the
    step's (B, D, N) tile, so nothing of size (B, L, D, N) but the saved states is read.

    With g_t = dL/dh_t (from y_t and from h_{t+1}):  g_t = gy_t ⊗ C_t + a_{t+1} ⊙ g_{t+1};
    dC_t = Σ_d gy_t h_t;  d(du)_t = Σ_n g_t B_t;  dB_t = Σ_d g_t du_t;
    w_t = g_t ⊙ a_t ⊙ h_{t-1} = g_t ⊙ (h_t - du_t ⊗ B_t);  d(delta)_t += Σ_n w_t A;  dA = Σ_{b,t} w_t delta_t.
    """
    length = u.shape[1]
    du = delta * u
    gh = torch.zeros_like(hs[:, 0])
    gA = torch.zeros_like(A)
    gC, gdu, gB, gd = [None] * length, [None] * length, [None] * length, [None] * length
    for t in range(length - 1, -1, -1):
        h_t = hs[:, t]
        gh = gh + gy[:, t, :, None] * Cm[:, t, None, :]
        gC[t] = (gy[:, t, :, None] * h_t).sum(1)  # (B, N)
        gdu[t] = (gh * Bm[:, t, None, :]).sum(-1)  # (B, D)
        gB[t] = (gh * du[:, t, :, None]).sum(1)  # (B, N)
        w = gh * (h_t - du[:, t, :, None] * Bm[:, t, None, :])
        gd[t] = (w * A).sum(-1)  # (B, D)
        gA = gA + (w * delta[:, t, :, None]).sum(0)
        gh = gh * torch.exp(delta[:, t, :, None] * A)
    gdu_ = torch.stack(gdu, dim=1)
    gdelta = torch.stack(gd, dim=1) + gdu_ * u
    return gdu_ * delta, gdelta, gA, torch.stack(gB, dim=1), torch.stack(gC, dim=1)


class _LoopScanFn(torch.autograd.Function):
    """The plain loops as an autograd function: what a compiled model traces."""

    @staticmethod
    def forward(ctx, u, delta, A, Bm, Cm):
        y, hs = _scan_forward(u, delta, A, Bm, Cm, keep_states=True)
        ctx.save_for_backward(u, delta, A, Bm, Cm, hs)
        return y

    @staticmethod
    def backward(ctx, gy):
        return _scan_backward(gy.contiguous(), *ctx.saved_tensors)


_COMPILED: dict[str, object] = {}


def _compiled(name: str, fn):
    """torch.compile'd ``fn``, built once; None once compiling has failed on this machine."""
    if name not in _COMPILED:
        try:
            _COMPILED[name] = torch.compile(fn, dynamic=None)
        except Exception as exc:  # pragma: no cover - depends on the machine
            _compile_failed(exc)
    return _COMPILED.get(name)


def _compile_failed(exc: Exception) -> None:
    global _COMPILE_OK
    if _COMPILE_OK:
        warnings.warn(f"selective scan: torch.compile unavailable ({type(exc).__name__}: "
                      f"{str(exc).splitlines()[0][:200] if str(exc) else ''}); using the eager scan",
                      RuntimeWarning, stacklevel=3)
    _COMPILE_OK = False
    _COMPILED.clear()


_COMPILE_OK = True


class _CompiledScanFn(torch.autograd.Function):
    """The loops compiled by torch.compile as standalone kernels (an eager model can use them)."""

    @staticmethod
    def forward(ctx, u, delta, A, Bm, Cm):
        y, hs = _compiled("forward", _scan_forward)(u, delta, A, Bm, Cm, True)
        ctx.save_for_backward(u, delta, A, Bm, Cm, hs)
        return y

    @staticmethod
    def backward(ctx, gy):
        return _compiled("backward", _scan_backward)(gy.contiguous(), *ctx.saved_tensors)



def _eager_forward(u, delta, A, Bm, Cm, keep_states: bool):
    """In-place scan on one (B, D, N) tile: y (B, L, D), du, and the states when kept."""
    batch, length, dim = u.shape
    n = A.shape[1]
    du = delta * u  # (B, L, D)
    y = u.new_empty(batch, length, dim)
    hs = u.new_empty(batch, length, dim, n) if keep_states else None  # for the backward
    a = u.new_empty(batch, dim, n)
    h = u.new_zeros(batch, dim, n)
    for t in range(length):
        torch.mul(delta[:, t, :, None], A, out=a)
        a.exp_()
        h.mul_(a).addcmul_(du[:, t, :, None], Bm[:, t, None, :])
        if keep_states:
            hs[:, t] = h
        else:
            torch.matmul(h, Cm[:, t, :, None], out=y[:, t, :, None])
    if keep_states:
        torch.matmul(hs, Cm[:, :, :, None], out=y[..., None])  # (B, L, D, N) @ (B, L, N, 1)
    return y, du, hs


class _EagerScanFn(torch.autograd.Function):
    """y_t = C_t · h_t with h_t = exp(delta_t ⊗ A) h_{t-1} + (delta_t u_t) ⊗ B_t.

    Inputs (B, L, D) u and delta (already softplus'ed), A (D, N), B and C (B, L, N).
    """

    @staticmethod
    def forward(ctx, u, delta, A, Bm, Cm):
        y, du, hs = _eager_forward(u, delta, A, Bm, Cm, keep_states=True)
        ctx.save_for_backward(u, delta, A, Bm, Cm, du, hs)
        return y

    @staticmethod
    def backward(ctx, gy):
        u, delta, A, Bm, Cm, du, hs = ctx.saved_tensors
        batch, length, dim = u.shape
        n = A.shape[1]
        gy = gy.contiguous()
        gh_all = torch.empty_like(hs)  # dL/dh_t, total (from y_t and from h_{t+1})
        gh = u.new_zeros(batch, dim, n)
        a = u.new_empty(batch, dim, n)
        for t in range(length - 1, -1, -1):
            gh.addcmul_(gy[:, t, :, None], Cm[:, t, None, :])
            gh_all[:, t] = gh
            if t > 0:
                torch.mul(delta[:, t, :, None], A, out=a)
                a.exp_()
                gh.mul_(a)
        # everything else is batched over time
        gC = torch.matmul(gy[:, :, None, :], hs).squeeze(2)  # (B, L, N): sum_d gy h
        gdu = torch.matmul(gh_all, Bm[:, :, :, None]).squeeze(3)  # (B, L, D): sum_n gh B
        gB = torch.matmul(du[:, :, None, :], gh_all).squeeze(2)  # (B, L, N): sum_d gh du
        # w = gh_t ⊙ a_t ⊙ h_{t-1} = gh_t ⊙ (h_t - du_t ⊗ B_t): the part of h_t carried from t-1
        w = gh_all.mul_(hs.addcmul(du[:, :, :, None], Bm[:, :, None, :], value=-1.0))
        gdelta = (w * A).sum(-1)  # (B, L, D): sum_n w A, as a_t = exp(delta_t A)
        gA = torch.einsum("bldn,bld->dn", w, delta)
        gdelta.addcmul_(gdu, u)
        gu = gdu.mul_(delta)
        return gu, gdelta, gA, gB, gC


def _core(u, delta, A, B, C, backend: str):
    """C · h over the scan, without the D skip and the gate: picks the implementation."""
    if backend == "kernel" and u.device.type == "cpu" and kernel.available():
        return torch.ops.uloc_scan.fwd(u, delta, A, B, C)  # eager or inside a compiled model
    if torch.compiler.is_compiling():
        # a compiled model traces the loops into its graph: faster in training than calling the
        # standalone compiled kernels between graph pieces (benchmarks/mamba_speed.py)
        return _LoopScanFn.apply(u, delta, A, B, C)
    needs_grad = torch.is_grad_enabled() and any(t.requires_grad for t in (u, delta, A, B, C))
    if backend == "compiled" and _COMPILE_OK and u.device.type in ("cpu", "cuda"):
        try:
            if not needs_grad:
                return _compiled("forward", _scan_forward)(u, delta, A, B, C, False)[0]
            return _CompiledScanFn.apply(u, delta, A, B, C)
        except Exception as exc:  # no C++ compiler / Triton: degrade to eager, once, with a warning
            _compile_failed(exc)
    if not needs_grad:
        return _eager_forward(u, delta, A, B, C, keep_states=False)[0]
    return _EagerScanFn.apply(u, delta, A, B, C)


def selective_scan(u, delta, A, B, C, D=None, z=None, delta_bias=None, delta_softplus=False,
                   backend: str = "eager"):
    """Fast selective scan with ``selective_scan_ref``'s semantics and signature.

    ``backend``: ``eager`` (no compiler needed), ``compiled`` (torch.compile'd kernels, eager
    when compiling is impossible; inside a compiled model the loops are traced either way) or
    ``kernel`` (the C++ CPU kernel of :mod:`uloc.models.mamba.kernel` for CPU tensors, loaded by
    :func:`~uloc.models.mamba.kernel.load_kernel` beforehand; otherwise as ``eager``)."""
    compute = torch.float64 if u.dtype == torch.float64 else torch.float32
    dtype_in = u.dtype
    if (backend == "kernel" and u.device.type == "cpu" and kernel.available() and delta_softplus
            and D is not None and z is not None and delta_bias is not None):
        # the Mamba mixer's whole scan (softplus, skip, gate) in one C++ op; B, C and z may be
        # views with unit stride in the last dimension
        def rows(t):
            t = t.to(compute)
            return t if t.stride(-1) == 1 else t.contiguous()

        y = torch.ops.uloc_scan.gated_fwd(
            u.to(compute).contiguous(), delta.to(compute).contiguous(), A.to(compute).contiguous(), rows(B),
            rows(C), D.to(compute).contiguous(), rows(z), delta_bias.to(compute).contiguous())
        return y.to(dtype_in)
    u, delta, A, B, C = (t.to(compute).contiguous() for t in (u, delta, A, B, C))
    if delta_bias is not None:
        delta = delta + delta_bias.to(compute)
    if delta_softplus:
        delta = F.softplus(delta)
    y = _core(u, delta, A, B, C, backend)
    if D is not None:
        y = y + u * D.to(compute)
    if z is not None:
        y = y * F.silu(z.to(compute))
    return y.to(dtype_in)


#: the scan implementations selectable with ``model.net.scan``
SCANS = {
    "fast": selective_scan,
    "compiled": functools.partial(selective_scan, backend="compiled"),
    "kernel": functools.partial(selective_scan, backend="kernel"),
    "ref": selective_scan_ref,
}

"""The Mamba scan and model: parity with the reference (float64, values and gradients), with
mambapy's block, and streaming."""

from __future__ import annotations

import os
import pickle
import shutil
import warnings

import pytest
import torch

from uloc.models.mamba import MambaLocalizer, kernel, selective_scan, selective_scan_ref
from uloc.models.mamba import scan as S
from uloc.models.mamba.block import MambaBlock, MambaConfig, ResidualBlock, conv_silu
from uloc.models.mamba.localizer import RollingWindow


def scan_inputs(batch, length, dim=6, n=4, seed=0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)

    def r(*shape, scale=1.0):
        return (torch.randn(*shape, generator=g, dtype=dtype) * scale).requires_grad_()

    return {
        "u": r(batch, length, dim),
        "delta": r(batch, length, dim, scale=0.5),
        "A": (-torch.rand(dim, n, generator=g, dtype=dtype) * 3 - 0.1).requires_grad_(),
        "B": r(batch, length, n),
        "C": r(batch, length, n),
        "D": r(dim),
        "z": r(batch, length, dim),
        "delta_bias": r(dim, scale=0.3),
    }


def values_and_grads(fn, inputs, **kw):
    for t in inputs.values():
        t.grad = None
    kw.setdefault("delta_softplus", True)
    y = fn(**inputs, **kw)
    weights = torch.linspace(-1, 1, y.numel(), dtype=y.dtype).reshape(y.shape)  # a non-trivial dL/dy
    (y * weights).sum().backward()
    return y.detach().clone(), {k: t.grad.clone() for k, t in inputs.items()}


@pytest.mark.parametrize("length", [1, 7, 20, 64])
@pytest.mark.parametrize("batch", [1, 5])
@pytest.mark.parametrize("impl", ["eager", "loop"])
def test_fast_scan_matches_reference_float64(length, batch, impl, monkeypatch):
    inputs = scan_inputs(batch, length, seed=length * 10 + batch)
    y_ref, g_ref = values_and_grads(selective_scan_ref, inputs)
    if impl == "loop":  # the loops that torch.compile fuses, run eagerly
        monkeypatch.setattr(S, "_EagerScanFn", S._LoopScanFn)
    y, g = values_and_grads(selective_scan, inputs)
    assert y.dtype == torch.float64
    torch.testing.assert_close(y, y_ref, rtol=1e-10, atol=1e-10)
    for key in inputs:
        torch.testing.assert_close(g[key], g_ref[key], rtol=1e-9, atol=1e-9, msg=f"grad {key}")


def test_scan_without_grad_matches():
    inputs = {k: v.detach() for k, v in scan_inputs(3, 20, seed=1).items()}
    with torch.no_grad():
        torch.testing.assert_close(selective_scan(**inputs, delta_softplus=True),
                                   selective_scan_ref(**inputs, delta_softplus=True), rtol=1e-10, atol=1e-10)


def test_parity_detects_a_perturbed_scan(monkeypatch):
    """The parity check is not vacuous: a slightly wrong recurrence fails it."""
    inputs = scan_inputs(2, 20, seed=3)
    y_ref, _ = values_and_grads(selective_scan_ref, inputs)
    original = S._eager_forward

    def perturbed(u, delta, A, Bm, Cm, keep_states):
        return original(u, delta * (1 + 1e-6), A, Bm, Cm, keep_states)

    monkeypatch.setattr(S, "_eager_forward", perturbed)
    y, _ = values_and_grads(selective_scan, inputs)
    assert not torch.allclose(y, y_ref, rtol=1e-10, atol=1e-10)


def require_kernel():
    """The C++ scan kernel, built; skipped only where it is switched off or there is no compiler
    (a build that fails where a compiler exists fails the test)."""
    if os.environ.get("ULOC_SCAN_KERNEL") == "0" or shutil.which(os.environ.get("CXX", "c++")) is None:
        pytest.skip("C++ scan kernel switched off (ULOC_SCAN_KERNEL=0) or no C++ compiler")
    assert kernel.load_kernel(), "the C++ scan kernel did not build (see the RuntimeWarning)"


@pytest.mark.parametrize("length", [1, 7, 20, 64])
@pytest.mark.parametrize("batch", [1, 5])
@pytest.mark.parametrize("op", ["gated", "core"])
def test_kernel_scan_matches_reference_float64(length, batch, op):
    """The C++ kernel: values and gradients of every input as the reference, float64. 37
    channels = two full 16-lane chunks and a partial one. ``core``: no skip, gate or softplus."""
    require_kernel()
    inputs = scan_inputs(batch, length, dim=37, n=5, seed=length * 10 + batch)
    if op == "core":
        inputs = {k: inputs[k] for k in ("u", "delta", "A", "B", "C")}
    softplus = op == "gated"
    y_ref, g_ref = values_and_grads(selective_scan_ref, inputs, delta_softplus=softplus)
    y, g = values_and_grads(selective_scan, inputs, delta_softplus=softplus, backend="kernel")
    torch.testing.assert_close(y, y_ref, rtol=1e-10, atol=1e-10)
    for key in inputs:
        torch.testing.assert_close(g[key], g_ref[key], rtol=1e-9, atol=1e-9, msg=f"grad {key}")
    # not vacuous: a relative change of 1e-6 in delta is far outside the tolerance
    with torch.no_grad():
        moved = {**inputs, "delta": inputs["delta"] * (1 + 1e-6)}
        assert not torch.allclose(selective_scan(**moved, delta_softplus=softplus, backend="kernel"), y_ref,
                                  rtol=1e-10, atol=1e-10)


def test_kernel_float32_matches_reference():
    """float32 runs the kernel's own exp / softplus / sigmoid (float64 uses libm's): over a wide
    range of delta pre-activations (about -12 .. 12) and d_state 16, as float32 PyTorch."""
    require_kernel()
    inputs = scan_inputs(4, 20, dim=37, n=16, seed=11, dtype=torch.float32)
    inputs["delta"] = (inputs["delta"].detach() * 8).requires_grad_()
    y_ref, g_ref = values_and_grads(selective_scan_ref, inputs)
    y, g = values_and_grads(selective_scan, inputs, backend="kernel")
    torch.testing.assert_close(y, y_ref, rtol=1e-5, atol=1e-5)
    for key in inputs:
        torch.testing.assert_close(g[key], g_ref[key], rtol=1e-4, atol=1e-4, msg=f"grad {key}")


@pytest.mark.parametrize("length", [1, 3, 20])
def test_kernel_conv_silu_matches_pytorch_float64(length):
    """silu(causal conv) by the kernel on a view into a wider tensor (as in_proj's output)."""
    require_kernel()
    g = torch.Generator().manual_seed(length)
    xz = torch.randn(3, length, 2 * 37, generator=g, dtype=torch.float64, requires_grad=True)
    w = torch.randn(37, 1, 4, generator=g, dtype=torch.float64, requires_grad=True)
    b = torch.randn(37, generator=g, dtype=torch.float64, requires_grad=True)
    results = []
    for use_kernel in (False, True):
        for t in (xz, w, b):
            t.grad = None
        y = conv_silu(xz[..., :37], w, b, use_kernel)
        (y * torch.linspace(-1, 1, y.numel(), dtype=y.dtype).reshape(y.shape)).sum().backward()
        results.append((y.detach(), xz.grad.clone(), w.grad.clone(), b.grad.clone()))
    for ours, ref, name in zip(results[1], results[0], ("y", "grad x", "grad w", "grad b"), strict=True):
        torch.testing.assert_close(ours, ref, rtol=1e-10, atol=1e-10, msg=name)


def test_kernel_block_matches_reference_block_float64():
    """A whole residual block on the kernel path (conv op, gated scan op on views of x_proj's
    and in_proj's outputs) against the same weights on the reference scan: outputs and every
    gradient."""
    require_kernel()
    torch.manual_seed(4)
    ref = ResidualBlock(MambaConfig(d_model=24, d_state=8, scan="ref")).double()
    ours = ResidualBlock(MambaConfig(d_model=24, d_state=8, scan="kernel")).double()
    ours.load_state_dict(ref.state_dict())
    x = torch.randn(3, 20, 24, dtype=torch.float64)
    grads = []
    for block in (ref, ours):
        xi = x.clone().requires_grad_()
        out = block(xi)
        (out * torch.linspace(-1, 1, out.numel(), dtype=out.dtype).reshape(out.shape)).sum().backward()
        grads.append((out.detach(), xi.grad, {k: p.grad.clone() for k, p in block.named_parameters()}))
    torch.testing.assert_close(grads[1][0], grads[0][0], rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(grads[1][1], grads[0][1], rtol=1e-9, atol=1e-9)
    for key, value in grads[0][2].items():
        torch.testing.assert_close(grads[1][2][key], value, rtol=1e-9, atol=1e-9, msg=f"grad {key}")


@pytest.mark.slow
def test_kernel_in_a_compiled_model_matches_reference():
    """The kernel ops inside torch.compile (fake implementations, registered autograd)."""
    require_kernel()
    torch.manual_seed(5)
    ref = MambaLocalizer(6, 3, d_model=32, n_layers=2, d_state=8, seq_len=10, scan="ref")
    ours = MambaLocalizer(6, 3, d_model=32, n_layers=2, d_state=8, seq_len=10, scan="kernel")
    ours.load_state_dict(ref.state_dict())
    x = torch.randn(4, 10, 6)
    outs = []
    for module, run in ((ref, ref), (ours, torch.compile(ours))):
        out = run(x)
        out.square().sum().backward()
        outs.append((out.detach(), [p.grad.clone() for p in module.parameters()]))
    torch.testing.assert_close(outs[1][0], outs[0][0], rtol=1e-5, atol=1e-5)
    for ours_g, ref_g in zip(outs[1][1], outs[0][1], strict=True):
        torch.testing.assert_close(ours_g, ref_g, rtol=1e-4, atol=1e-4)


def test_kernel_unavailable_falls_back_to_pytorch(monkeypatch):
    """A failed build warns once and scan=kernel computes with the pure-PyTorch scan;
    ULOC_SCAN_KERNEL=0 switches the kernel off without a warning."""
    import torch.utils.cpp_extension as cpp

    def broken(*args, **kwargs):
        raise RuntimeError("Ninja is required to load C++ extensions")

    monkeypatch.setattr(cpp, "load", broken)
    monkeypatch.setitem(kernel._state, "ok", None)
    with pytest.warns(RuntimeWarning, match="could not be built.*Ninja is required"):
        assert not kernel.load_kernel()
    assert not kernel.available()
    inputs = {k: v.detach() for k, v in scan_inputs(2, 9, dim=20, seed=8).items()}
    with torch.no_grad():
        torch.testing.assert_close(selective_scan(**inputs, delta_softplus=True, backend="kernel"),
                                   selective_scan_ref(**inputs, delta_softplus=True), rtol=1e-10, atol=1e-10)
    monkeypatch.setitem(kernel._state, "ok", None)
    monkeypatch.setenv("ULOC_SCAN_KERNEL", "0")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert not kernel.load_kernel()


def test_unpickled_block_loads_the_kernel(monkeypatch):
    """A block sent to a spawned worker (pickled: no __init__ there) loads the kernel itself."""
    require_kernel()
    data = pickle.dumps(MambaBlock(MambaConfig(d_model=8, d_state=4)))
    monkeypatch.setitem(kernel._state, "ok", None)  # as in a fresh process
    block = pickle.loads(data)
    assert block.scan_name == "kernel" and kernel.available()


def no_cxx_compiler(exc: BaseException | None) -> bool:
    """Whether ``exc`` (or an exception it was raised from) says inductor found no C++ compiler."""
    from torch._inductor.exc import InvalidCxxCompiler

    seen = set()
    while exc is not None and id(exc) not in seen:
        seen.add(id(exc))
        if isinstance(exc, InvalidCxxCompiler) or "InvalidCxxCompiler" in str(exc) \
                or "No working C++ compiler" in str(exc):
            return True
        exc = exc.__cause__ or exc.__context__
    return False


@pytest.mark.slow
def test_compiled_scan_matches_reference(monkeypatch):
    """torch.compile'd kernels (CPU inductor): same numbers as the reference in float32. A
    compile error fails the test (the scan's own fallback to eager, with a warning, would hide
    it); only a machine without a C++ compiler skips, saying so."""
    from torch._inductor.cpp_builder import get_cpp_compiler
    from torch._inductor.exc import InvalidCxxCompiler

    try:
        get_cpp_compiler()
    except InvalidCxxCompiler as exc:
        pytest.skip(f"no C++ compiler for torch.compile's CPU backend (inductor): {exc}")

    def compile_failed(exc):  # instead of the fallback: the error itself
        raise exc

    monkeypatch.setattr(S, "_compile_failed", compile_failed)
    monkeypatch.setattr(S, "_COMPILE_OK", True)  # as in a fresh process, whatever ran before
    monkeypatch.setattr(S, "_COMPILED", {})
    inputs = scan_inputs(3, 20, dim=16, n=4, seed=7, dtype=torch.float32)
    y_ref, g_ref = values_and_grads(selective_scan_ref, inputs)
    try:
        y, g = values_and_grads(selective_scan, inputs, backend="compiled")
    except Exception as exc:
        if no_cxx_compiler(exc):
            pytest.skip(f"no C++ compiler for torch.compile's CPU backend (inductor): {exc}")
        raise
    assert S._COMPILE_OK and {"forward", "backward"} <= set(S._COMPILED)  # the compiled kernels ran
    torch.testing.assert_close(y, y_ref, rtol=1e-5, atol=1e-5)
    for key in inputs:
        torch.testing.assert_close(g[key], g_ref[key], rtol=1e-4, atol=1e-4, msg=f"grad {key}")


def test_block_matches_mambapy():
    mp = pytest.importorskip("mambapy.mamba", reason="mambapy not installed (pip install -e .[bench])")
    torch.manual_seed(0)
    theirs = mp.ResidualBlock(mp.MambaConfig(d_model=32, n_layers=1, d_state=8, pscan=True))
    ours = ResidualBlock(MambaConfig(d_model=32, d_state=8))
    missing = ours.load_state_dict(theirs.state_dict(), strict=True)
    assert not missing.missing_keys and not missing.unexpected_keys
    x = torch.randn(4, 20, 32)
    with torch.no_grad():
        torch.testing.assert_close(ours(x), theirs(x), rtol=1e-5, atol=1e-5)
    # gradients through the block agree too
    x1, x2 = x.clone().requires_grad_(), x.clone().requires_grad_()
    ours(x1).square().sum().backward()
    theirs(x2).square().sum().backward()
    torch.testing.assert_close(x1.grad, x2.grad, rtol=1e-4, atol=1e-4)


def test_model_shapes_params_and_init():
    net = MambaLocalizer(20, 6)
    assert 400_000 < sum(p.numel() for p in net.parameters()) < 500_000
    mixer = net.mamba.layers[0].mixer
    assert mixer.cfg.dt_rank == 8
    torch.testing.assert_close(-torch.exp(mixer.A_log[0]), -torch.arange(1, 17, dtype=torch.float32))
    assert torch.all(mixer.D == 1) and mixer.A_log._no_weight_decay and mixer.D._no_weight_decay
    dt = torch.nn.functional.softplus(mixer.dt_proj.bias)
    assert dt.min() >= 1e-4 - 1e-7 and dt.max() <= 0.1 + 1e-6
    assert net(torch.rand(3, 20, 20)).shape == (3, 20, 6)
    with pytest.raises(ValueError, match="seq_len"):
        net(torch.rand(1, 21, 20))


def test_no_weight_decay_on_A_log_and_D():
    from uloc.models.module import UWBLocalizer

    m = UWBLocalizer({"_target_": "uloc.models.mamba.MambaLocalizer", "d_model": 16, "n_layers": 1},
                     input_dim=4, output_dim=3, num_tags=1, weight_decay=0.1)
    groups = m.configure_optimizers().param_groups
    no_decay = [g for g in groups if g["weight_decay"] == 0.0][0]["params"]
    assert len(no_decay) == 2 and all(p.dim() in (1, 2) for p in no_decay)


@pytest.mark.parametrize("pos", ["none", "learned"])
def test_step_reproduces_forward(pos):
    torch.manual_seed(1)
    seq_len = 12
    net = MambaLocalizer(5, 3, d_model=16, n_layers=2, d_state=4, seq_len=seq_len, pos_embedding=pos).double().eval()
    steps = 30 if pos == "none" else seq_len  # learned: defined for the window it was trained on
    x = torch.randn(2, steps, 5, dtype=torch.float64)
    with torch.no_grad():
        full = net(x)
        state = net.init_state(2, dtype=torch.float64)
        outs = []
        for t in range(steps):
            out, state = net.step(x[:, t], state)
            outs.append(out)
    torch.testing.assert_close(torch.stack(outs, 1), full, rtol=1e-10, atol=1e-10)
    if pos == "learned":
        with pytest.raises(ValueError, match="RollingWindow"):
            net.step(x[:, 0], state)


def test_rolling_window_is_batch_mode():
    torch.manual_seed(2)
    net = MambaLocalizer(5, 3, d_model=16, n_layers=1, d_state=4, seq_len=8).eval()
    stream = RollingWindow(net, 8)
    x = torch.randn(1, 20, 5)
    for t in range(20):
        out = stream(x[:, t])
    with torch.no_grad():
        torch.testing.assert_close(out, net(x[:, -8:])[:, -1])

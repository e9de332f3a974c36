"""Streaming inference: one 50 ms input row in, the position out, at constant cost per step.

A trained model answers for windows of ``seq_len`` rows (the batch-mode result for a row is the
last step of the window that ends there). Streaming gives exactly that result at every row
once ``seq_len`` rows have been seen:

* :class:`MambaWindowStream` (Mamba models): ``seq_len`` recurrent states ("slots"), one per
  window still open. Each step advances all slots by one recurrent step *as one batch*, with each
  slot's own position index, resets the slot whose window starts now and returns the slot whose
  window ends now. Cost per step: one batched Mamba step (the Mamba recurrent state), instead of
  re-running ``seq_len`` steps as the paper's pipeline does. Exact for both position-embedding
  modes, since every window starts from a zero state as in ``forward()``.
* :class:`MambaRecurrentStream` (Mamba with ``pos_embedding=none`` only): one recurrent state,
  one Mamba step per row, unbounded context. Cheapest (the target < 0.5 ms per step), but by
  design not the batch-mode result: it remembers more than ``seq_len`` rows.
* :class:`RollingStream` (any model, e.g. the bidirectional RNNs, which cannot step): keeps the
  last ``seq_len`` rows and re-runs the network on them; constant O(seq_len) cost per step.

``compile=True`` runs the per-row step through ``torch.compile`` (fused C++ loops on CPU; the
first row pays seconds of compiling); where compiling fails the stream runs eagerly with one
warning.

Both take and return unscaled values: inputs as in the CSV, positions in metres, with the
scaler stored in the model.
"""

from __future__ import annotations

import warnings
from collections import deque

import torch

from uloc.models.mamba.localizer import MambaLocalizer

STREAM_MODES = ("window", "recurrent")


def _mamba_advance(module):
    """The whole per-row step as one function of tensors (so torch.compile makes it one graph):
    (unscaled row (D,), states, keep (K, 1) or None, pos (K, d_model) or None) -> (positions
    (K, O), std (K, O) or None, new states); ``keep`` zeroes the slot that opens a window."""
    net = module.net

    def advance(x, states, keep, pos):
        h = torch.relu(net.embed(module.scale_x(x)))[None, :]
        if pos is not None:
            h = h + pos
        if keep is not None:
            states = [(hs * keep[:, :, None], conv * keep[:, :, None]) for hs, conv in states]
        h, states = net.mamba.step(h.expand(len(states[0][0]), -1), states)
        return (*module.unscale_output(net.head(torch.relu(h))), states)

    return advance


class _Stream:
    def __init__(self, module, seq_len: int | None, compile: bool = False):
        self.module = module
        self.seq_len = int(seq_len or getattr(module.net, "seq_len", 20))
        self.n = 0
        self._fn = None
        self._compile = compile

    def _call(self, fn, *args):
        """``fn(*args)``, through torch.compile when asked; eager (with one warning) if that fails."""
        if self._compile:
            try:
                if self._fn is None:
                    self._fn = torch.compile(fn, dynamic=False)
                return self._fn(*args)
            except Exception as exc:  # no C++ compiler: stream eagerly
                self._compile = False
                warnings.warn(f"stream compile failed ({type(exc).__name__}); streaming eagerly",
                              RuntimeWarning, stacklevel=3)
        return fn(*args)



class MambaWindowStream(_Stream):
    """Exact sliding-window streaming of a :class:`MambaLocalizer` (see the module docstring)."""

    def __init__(self, module, seq_len: int | None = None, compile: bool = False):
        net = module.net
        if not isinstance(net, MambaLocalizer):
            raise TypeError(f"MambaWindowStream needs a MambaLocalizer, got {type(net).__name__}")
        super().__init__(module, seq_len or net.seq_len, compile)
        self.net = net
        s = self.seq_len
        param = next(net.parameters())
        self.states = net.mamba.init_state(s, param.device, param.dtype)
        slots = torch.arange(s, device=param.device)
        # position index of every slot at step n (n mod s): slot j opens its windows at n = j (mod s)
        index = torch.stack([(n - slots) % s for n in range(s)])  # (s, s)
        self._pos = None if net.pos is None else net.pos.detach()[index]  # (s, s, d_model)
        self._keep = torch.stack([(slots != n).to(param.dtype)[:, None] for n in range(s)])  # (s, s, 1)
        self._advance = _mamba_advance(module)

    @torch.inference_mode()
    def push(self, x: torch.Tensor):
        """One unscaled input row (input_dim,) -> (position, std) of the window ending here, or
        None during the first ``seq_len - 1`` rows."""
        s, n = self.seq_len, self.n
        opening = n % s
        pos = None if self._pos is None else self._pos[opening]
        mean, std, self.states = self._call(self._advance, x, self.states, self._keep[opening], pos)
        self.n += 1
        if n < s - 1:
            return None
        closing = (n + 1) % s  # the slot opened at n - s + 1 closes its window with this row
        return mean[closing], None if std is None else std[closing]


class MambaRecurrentStream(_Stream):
    """One recurrent state, one step per row: for Mamba models without position embedding."""

    def __init__(self, module, seq_len: int | None = None, compile: bool = False):
        net = module.net
        if not isinstance(net, MambaLocalizer) or net.pos is not None:
            raise ValueError("stream mode 'recurrent' needs a Mamba model with pos_embedding=none "
                             "(a learned position embedding ties the model to its window; use mode 'window')")
        super().__init__(module, seq_len or net.seq_len, compile)
        param = next(net.parameters())
        self.states = net.mamba.init_state(1, param.device, param.dtype)
        self._advance = _mamba_advance(module)

    @torch.inference_mode()
    def push(self, x: torch.Tensor):
        """One unscaled row -> (position, std), from the first row on."""
        mean, std, self.states = self._call(self._advance, x, self.states, None, None)
        self.n += 1
        return mean[0], None if std is None else std[0]


class RollingStream(_Stream):
    """Re-runs the network on the last ``seq_len`` rows at each step."""

    def __init__(self, module, seq_len: int | None = None, compile: bool = False):
        super().__init__(module, seq_len, compile)
        self.rows: deque[torch.Tensor] = deque(maxlen=self.seq_len)

    @torch.inference_mode()
    def push(self, x: torch.Tensor):
        self.rows.append(self.module.scale_x(x))
        self.n += 1
        if len(self.rows) < self.seq_len:
            return None
        window = torch.stack(list(self.rows))[None]  # (1, S, D)
        return self.module.unscale_output(self._call(self.module.net, window)[0, -1])


def make_stream(module, seq_len: int | None = None, mode: str = "window", compile: bool = False) -> _Stream:
    """The constant-cost streamer for a trained :class:`~uloc.models.module.UWBLocalizer`:
    ``window`` (batch-mode results; Mamba: slots, others: re-run) or ``recurrent``."""
    if mode not in STREAM_MODES:
        raise ValueError(f"stream mode must be one of {'|'.join(STREAM_MODES)}, got {mode!r}")
    module.eval()
    if mode == "recurrent":
        return MambaRecurrentStream(module, seq_len, compile)
    if isinstance(module.net, MambaLocalizer):
        return MambaWindowStream(module, seq_len, compile)
    return RollingStream(module, seq_len, compile)

"""An exponential moving average (EMA) of the weights, for validation, checkpoints and test.

Lightning's ``EMAWeightAveraging`` does the work: after each optimizer step it updates
``average = decay * average + (1 - decay) * weights``, swaps the average in for each validation
(so checkpoint selection, ``callbacks.model_checkpoint``, judges the averaged weights), writes the
average as each checkpoint's ``state_dict`` (so ``test``, ``predict`` and ``export`` use it with
no change) and keeps the raw weights in the checkpoint's ``current_model_state`` for resuming,
and leaves the average in the model when training ends. This subclass only refuses arguments that
would silently train something else (Lightning accepts any decay)."""

from __future__ import annotations

from lightning.pytorch.callbacks import EMAWeightAveraging


class EMA(EMAWeightAveraging):
    def __init__(self, decay: float = 0.999, every_n_steps: int = 1, start_step: int = 0):
        if isinstance(decay, bool) or not isinstance(decay, int | float) or not 0 <= decay < 1:
            raise ValueError(f"decay must be a number in [0, 1), got {decay!r}")
        for name, value, low in (("every_n_steps", every_n_steps, 1), ("start_step", start_step, 0)):
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise ValueError(f"{name} must be a whole number >= {low}, got {value!r}")
        super().__init__(decay=float(decay), update_every_n_steps=every_n_steps, update_starting_at_step=start_step)

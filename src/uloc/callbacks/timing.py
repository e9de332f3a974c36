from __future__ import annotations

import logging
import time

import lightning as L

log = logging.getLogger("uloc")


class EpochTimer(L.Callback):
    """Logs ``train/epoch_time_s`` and ``train/windows_per_s`` (training batches only, without
    validation) every epoch, and prints one line per epoch when the progress bar is off."""

    def __init__(self):
        self._start = None
        self._elapsed = None
        self._windows = 0

    def on_train_epoch_start(self, trainer, pl_module):
        self._start = time.perf_counter()
        self._windows = 0
        self._elapsed = None

    def on_validation_start(self, trainer, pl_module):
        # validation runs inside the training epoch: stop the clock at its start
        if self._start is not None and self._elapsed is None:
            self._elapsed = time.perf_counter() - self._start

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
        self._windows += len(batch["x"])

    def on_train_epoch_end(self, trainer, pl_module):
        if self._start is None:
            return
        elapsed = self._elapsed if self._elapsed is not None else time.perf_counter() - self._start
        rate = self._windows / elapsed if elapsed > 0 else 0.0
        pl_module.log("train/epoch_time_s", elapsed, on_epoch=True)
        pl_module.log("train/windows_per_s", rate, on_epoch=True)
        if trainer.is_global_zero:
            metrics = {k: float(v) for k, v in trainer.callback_metrics.items() if k.startswith(("train/loss", "val/"))}
            extra = "  ".join(f"{k}={v:.4g}" for k, v in sorted(metrics.items()))
            log.info("epoch %d: %.1f s, %.0f windows/s  %s", trainer.current_epoch, elapsed, rate, extra)

from __future__ import annotations

import logging
import time

import lightning as L
import torch

log = logging.getLogger("uloc")


class EpochTimer(L.Callback):
    """Logs ``train/epoch_time_s`` and ``train/windows_per_s`` (training batches only, without
    validation) every epoch, and prints one line per epoch when the progress bar is off.
    Under DDP the rate is the sum over ranks and the time the slowest rank's."""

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
        if trainer.world_size > 1:  # every rank calls this hook: the collectives match
            elapsed = float(trainer.strategy.reduce(torch.tensor(elapsed, device=pl_module.device), reduce_op="max"))
            rate = float(trainer.strategy.reduce(torch.tensor(rate, device=pl_module.device), reduce_op="sum"))
        # (equal on every rank now: sync_dist's mean keeps them and Lightning quiet)
        pl_module.log("train/epoch_time_s", elapsed, on_epoch=True, sync_dist=trainer.world_size > 1)
        pl_module.log("train/windows_per_s", rate, on_epoch=True, sync_dist=trainer.world_size > 1)
        if trainer.is_global_zero:
            metrics = {k: float(v) for k, v in trainer.callback_metrics.items() if k.startswith(("train/loss", "val/"))}
            extra = "  ".join(f"{k}={v:.4g}" for k, v in sorted(metrics.items()))
            log.info("epoch %d: %.1f s, %.0f windows/s  %s", trainer.current_epoch, elapsed, rate, extra)

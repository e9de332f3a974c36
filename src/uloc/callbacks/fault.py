from __future__ import annotations

import os
import signal

import lightning as L


class FaultInjection(L.Callback):
    """Kills the process with ``signal`` at a given epoch and batch: a fault-injection tool to
    check that a run resumes from its ``last`` checkpoint (used by the tests; harmless unless
    configured, e.g. ``+callbacks.fault._target_=uloc.callbacks.FaultInjection
    +callbacks.fault.epoch=2 +callbacks.fault.batch=3``)."""

    def __init__(self, epoch: int, batch: int = 0, signal_name: str = "SIGKILL"):
        self.epoch, self.batch = int(epoch), int(batch)
        self.signal = getattr(signal, signal_name)

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
        if trainer.current_epoch == self.epoch and batch_idx == self.batch:
            os.kill(os.getpid(), self.signal)

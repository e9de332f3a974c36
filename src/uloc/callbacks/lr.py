from __future__ import annotations

import math

import lightning as L

from uloc.utils import ULocError


class StepLR(L.Callback):
    """The per-epoch learning-rate schedule, set at each epoch start from ``base_lr`` (defaults to
    the optimizer's initial lr, ``model.lr``):

    * ``schedule="step"`` (the paper's): ``base_lr * gamma ** (epoch // step_size)``;
    * ``schedule="cosine"``: from ``base_lr`` at epoch 0 down to ``min_factor * base_lr`` at the
      last epoch (``trainer.max_epochs - 1``), along half a cosine.

    Stateless (a function of the epoch), so a resumed run follows the same schedule."""

    SCHEDULES = ("step", "cosine")

    def __init__(self, step_size: int = 20, gamma: float = 0.5, base_lr: float | None = None,
                 schedule: str = "step", min_factor: float = 0.01):
        if step_size < 1:
            raise ValueError(f"step_size must be >= 1, got {step_size}")
        if schedule not in self.SCHEDULES:
            raise ValueError(f"schedule must be one of {'|'.join(self.SCHEDULES)}, got {schedule!r}")
        if not 0 <= min_factor <= 1:
            raise ValueError(f"min_factor must be in [0, 1], got {min_factor}")
        self.step_size, self.gamma, self.base_lr = int(step_size), float(gamma), base_lr
        self.schedule, self.min_factor = schedule, float(min_factor)

    def lr_at(self, epoch: int, base_lr: float, max_epochs: int | None = None) -> float:
        if self.schedule == "step":
            return base_lr * self.gamma ** (epoch // self.step_size)
        if max_epochs is None or max_epochs < 1:
            raise ULocError(f"callbacks.step_lr.schedule=cosine needs trainer.max_epochs >= 1, got {max_epochs}")
        progress = min(epoch / max(max_epochs - 1, 1), 1.0)
        return base_lr * (self.min_factor + (1 - self.min_factor) * 0.5 * (1 + math.cos(math.pi * progress)))

    def on_train_epoch_start(self, trainer, pl_module):
        for opt in trainer.optimizers:
            for group in opt.param_groups:
                base = self.base_lr if self.base_lr is not None else group.setdefault("initial_lr", group["lr"])
                group["lr"] = self.lr_at(trainer.current_epoch, base, getattr(trainer, "max_epochs", None))
        pl_module.log("train/lr", trainer.optimizers[0].param_groups[0]["lr"], on_epoch=True, on_step=False,
                    sync_dist=getattr(trainer, "world_size", 1) > 1)

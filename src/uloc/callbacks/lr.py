from __future__ import annotations

import lightning as L


class StepLR(L.Callback):
    """The paper's schedule: lr = base_lr * gamma ** (epoch // step_size), set at each epoch start.

    Stateless (a function of the epoch), so a resumed run follows the same schedule. ``base_lr``
    defaults to the optimizer's initial lr (``model.lr``)."""

    def __init__(self, step_size: int = 20, gamma: float = 0.5, base_lr: float | None = None):
        if step_size < 1:
            raise ValueError(f"step_size must be >= 1, got {step_size}")
        self.step_size, self.gamma, self.base_lr = int(step_size), float(gamma), base_lr

    def lr_at(self, epoch: int, base_lr: float) -> float:
        return base_lr * self.gamma ** (epoch // self.step_size)

    def on_train_epoch_start(self, trainer, pl_module):
        for opt in trainer.optimizers:
            for group in opt.param_groups:
                base = self.base_lr if self.base_lr is not None else group.setdefault("initial_lr", group["lr"])
                group["lr"] = self.lr_at(trainer.current_epoch, base)
        pl_module.log("train/lr", trainer.optimizers[0].param_groups[0]["lr"], on_epoch=True, on_step=False,
                    sync_dist=getattr(trainer, "world_size", 1) > 1)

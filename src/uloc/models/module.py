"""UWBLocalizer: the LightningModule shared by every network family."""

from __future__ import annotations

import logging
import warnings

import lightning as L
import torch
import torch.nn.functional as F
from torch import nn

from uloc.evaluation.scoring import UNIT_SCALE, metric_key
from uloc.metrics import GroupedRMSE, position_of_interest
from uloc.models.augment import RangeAugment
from uloc.utils import build_network

log = logging.getLogger(__name__)

__all__ = ["UNIT_SCALE", "HEADS", "UWBLocalizer", "count_parameters", "metric_key"]
#: ``point``: the paper's regression; ``gaussian``: a mean and a per-axis variance per tag
HEADS = ("point", "gaussian")


class UWBLocalizer(L.LightningModule):
    """Trains ``net`` (B, S, input_dim) -> (B, S, output_dim) on scaled targets with MSE over all
    S steps; reports the validation RMSE in ``unit`` on the last step of each window, of the tags'
    midpoint. ``test_step`` returns each window's last-step estimate and label (metres; the
    variance with a Gaussian head), which :class:`uloc.callbacks.WindowCollector` gathers for the
    task to score as any estimator's (:func:`uloc.evaluation.scoring.score`).

    ``head="gaussian"`` doubles the network's outputs: a mean and a variance (softplus) per
    output, trained with the Gaussian negative log-likelihood after ``warmup_epochs`` epochs of
    MSE on the mean (a variance fitted to a still-random mean only learns "everything is far").
    Each validation then sets ``var_scale``, the factor that puts the median of the validation
    windows' normalised squared errors z² (tag midpoint) at the χ²(d) median (variance scaling,
    fitted on held-out data, never on test; the median, because a mean is ruled by the few worst
    windows); test and predict use the scaled variances.

    All constructor arguments are plain data (the network is a ``_target_`` config), so a
    checkpoint holds only tensors and plain containers and loads with ``weights_only=True``.
    The scaler lives in buffers, so ``test``/``predict`` need no training data.
    """

    def __init__(
        self,
        net: dict,
        input_dim: int,
        output_dim: int,
        num_tags: int = 2,
        pos_dim: int = 3,
        unit: str = "m",
        lr: float = 1e-3,
        weight_decay: float = 0.0,
        name: str = "",
        compile: bool = False,
        head: str = "point",
        warmup_epochs: int = 1,
        augment: dict | None = None,
        range_inputs: int | None = None,
    ):
        super().__init__()
        if head not in HEADS:
            raise ValueError(f"head must be one of {'|'.join(HEADS)}, got {head!r}")
        if warmup_epochs < 0:
            raise ValueError(f"warmup_epochs must be >= 0, got {warmup_epochs}")
        if unit not in UNIT_SCALE:
            raise ValueError(f"unit must be one of {list(UNIT_SCALE)}, got {unit!r}")
        if num_tags * pos_dim != output_dim:
            raise ValueError(f"output_dim {output_dim} != num_tags {num_tags} * pos_dim {pos_dim}")
        self.augment = RangeAugment.from_options(augment)
        if range_inputs is not None and not 0 < range_inputs <= input_dim:
            raise ValueError(f"range_inputs must be in 1..{input_dim}, got {range_inputs}")
        self.save_hyperparameters(logger=False)
        self.net = build_network(net, input_dim=input_dim, output_dim=output_dim * (2 if head == "gaussian" else 1))
        self.register_buffer("x_min", torch.zeros(input_dim))
        self.register_buffer("x_span", torch.ones(input_dim))
        self.register_buffer("y_min", torch.zeros(output_dim))
        self.register_buffer("y_span", torch.ones(output_dim))
        if head == "gaussian":  # variance factor fitted on the validation windows (see above)
            self.register_buffer("var_scale", torch.ones(()))
        self._val_z2: list[torch.Tensor] = []
        self.val_rmse = GroupedRMSE(1)
        # torch.compile'd net, kept out of the module tree (no duplicate state_dict keys)
        self._compiled: dict[str, object] = {}

    # -- scaler -------------------------------------------------------------------------
    def set_scaler(self, state: dict[str, torch.Tensor]) -> None:
        for key in ("x_min", "x_span", "y_min", "y_span"):
            value = torch.as_tensor(state[key], dtype=torch.float32)
            getattr(self, key).copy_(value.to(getattr(self, key).device))

    def scaler_state(self) -> dict[str, torch.Tensor]:
        return {k: getattr(self, k).detach().cpu() for k in ("x_min", "x_span", "y_min", "y_span")}

    def unscale_y(self, y: torch.Tensor) -> torch.Tensor:
        return y * self.y_span + self.y_min

    def scale_x(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.x_min) / self.x_span

    @property
    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.net.parameters())

    @property
    def _distributed(self) -> bool:
        return self._trainer is not None and self.trainer.world_size > 1

    # -- steps --------------------------------------------------------------------------
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Scaled inputs (B, S, D) -> scaled outputs (B, S, O)."""
        if self.hparams.compile and not self._compiled.get("failed"):
            if "net" not in self._compiled:
                self._compiled["net"] = torch.compile(self.net)
            try:
                return self._compiled["net"](x)
            except Exception as exc:  # no C++ compiler / Triton: run eager (a real error re-raises there)
                self._compiled = {"failed": True}
                warnings.warn(f"model.compile: torch.compile failed ({type(exc).__name__}: "
                              f"{str(exc).strip().splitlines()[0][:200] if str(exc).strip() else ''}); "
                              "running the network eagerly", RuntimeWarning, stacklevel=2)
        return self.net(x)

    def split_output(self, out: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Network output -> (mean, variance or None), both scaled."""
        if self.hparams.head != "gaussian":
            return out, None
        o = self.hparams.output_dim
        return out[..., :o], F.softplus(out[..., o:]) + 1e-6

    def unscale_output(self, out: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Network output (..., O or 2O) -> positions in metres and the calibrated standard
        deviations (or None), with the scaler and variance factor stored in the model."""
        mean, var = self.split_output(out)
        return self.unscale_y(mean), None if var is None else (var * self.var_scale).sqrt() * self.y_span

    @torch.no_grad()
    def predict_positions(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Unscaled inputs (B, S, input_dim) -> positions (B, S, output_dim) in metres and the
        predicted standard deviations (or None), in evaluation mode (BatchNorm's running
        statistics, no dropout) whatever mode the module is in; the mode is restored after."""
        training = self.net.training
        self.net.eval()
        try:
            return self.unscale_output(self.net(self.scale_x(x)))
        finally:
            self.net.train(training)

    def augmented(self, x: torch.Tensor) -> torch.Tensor:
        """A training batch (scaled) with ``augment`` applied to its ranges in metres."""
        if not self.augment.active:
            return x
        n = self.hparams.range_inputs or self.hparams.input_dim
        raw = x * self.x_span + self.x_min
        return self.scale_x(self.augment(raw, n, floor=self.x_min,
                                         num_tags=self.hparams.num_tags if self.hparams.range_inputs else 1))

    def training_step(self, batch, batch_idx):
        pred, var = self.split_output(self(self.augmented(batch["x"])))
        if var is not None and self.current_epoch >= self.hparams.warmup_epochs:
            loss = F.gaussian_nll_loss(pred, batch["y"], var)
        else:
            loss = F.mse_loss(pred, batch["y"])
        if not torch.isfinite(loss):
            raise FloatingPointError(f"training loss is {loss.item()} at epoch {self.current_epoch}, batch {batch_idx}")
        self.log("train/loss", loss, on_step=False, on_epoch=True, prog_bar=True, batch_size=len(pred),
                 sync_dist=self._distributed)
        return loss

    def _last_step_positions(self, batch, calibrated: bool = True):
        mean, var = self.split_output(self(batch["x"])[:, -1])
        pred = self.unscale_y(mean)  # (B, O) metres
        target = self.unscale_y(batch["y"][:, -1])
        if var is not None:
            var = var * self.y_span**2 * (self.var_scale if calibrated else 1.0)  # metres²
        h = self.hparams
        p, q = position_of_interest(pred, h.num_tags, h.pos_dim), position_of_interest(target, h.num_tags, h.pos_dim)
        return pred, target, p, q, var

    def validation_step(self, batch, batch_idx):
        pred, target, p, q, var = self._last_step_positions(batch, calibrated=False)
        self.val_rmse.update(p, q)
        if var is not None:
            from uloc.evaluation.uncertainty import midpoint_variance

            h = self.hparams
            var_mid = midpoint_variance(var.double(), h.num_tags, h.pos_dim)
            self._val_z2.append(((p - q).double() ** 2 / var_mid.clamp_min(1e-12)).sum(1).cpu())

    def on_validation_epoch_end(self):
        if self.hparams.head == "gaussian":
            z2 = torch.cat(self._val_z2) if self._val_z2 else torch.zeros(0, dtype=torch.float64)
            if self._distributed:
                shards = [None] * torch.distributed.get_world_size()
                torch.distributed.all_gather_object(shards, z2)
                z2 = torch.cat(shards)
            if len(z2) and self.current_epoch >= self.hparams.warmup_epochs:
                from scipy import stats

                median = float(stats.chi2.ppf(0.5, self.hparams.pos_dim))
                self.var_scale.fill_(max(float(z2.median()) / median, 1e-6))
            self.log("val/var_scale", self.var_scale.float(), sync_dist=self._distributed)
            self._val_z2 = []
        value = self.val_rmse.compute()["overall"] * UNIT_SCALE[self.hparams.unit]
        # compute() already summed the states over DDP ranks; sync_dist only keeps Lightning quiet
        self.log(metric_key("val", self.hparams.unit), value.float(), prog_bar=True, sync_dist=self._distributed)
        self.val_rmse.reset()

    def test_step(self, batch, batch_idx):
        """Per window of the batch: its sequence, last row, estimate and label at the last step
        (metres), and the calibrated variance with a Gaussian head."""
        pred, target, _, _, var = self._last_step_positions(batch)
        row = {"seq": batch["seq"], "end": batch["end"], "pred": pred, "target": target}
        if var is not None:
            row["var"] = var
        return row

    def on_save_checkpoint(self, checkpoint: dict) -> None:
        # the run's config as plain data, so `test` can rebuild the data module
        if getattr(self, "uloc_config", None) is not None:
            checkpoint["uloc_config"] = self.uloc_config
        if getattr(self, "mlflow_run_id", None):
            checkpoint["uloc_mlflow_run_id"] = self.mlflow_run_id

    # -- optimisation -------------------------------------------------------------------
    def configure_optimizers(self):
        decay, no_decay = [], []
        for p in self.net.parameters():
            (no_decay if getattr(p, "_no_weight_decay", False) else decay).append(p)
        groups = [{"params": decay, "weight_decay": self.hparams.weight_decay}]
        if no_decay:
            groups.append({"params": no_decay, "weight_decay": 0.0})
        # the fused kernel (CPU and CUDA) is ~3x faster than the per-tensor loop here
        fused = all(p.dtype in (torch.float32, torch.float64) and p.device.type in ("cpu", "cuda")
                    for g in groups for p in g["params"])
        # the learning-rate schedule is a callback (uloc.callbacks.StepLR), a function of the epoch
        return torch.optim.Adam(groups, lr=self.hparams.lr, fused=fused or None)


def count_parameters(module: nn.Module) -> str:
    n = sum(p.numel() for p in module.parameters())
    return f"{n / 1e6:.2f} M" if n >= 1e5 else f"{n / 1e3:.1f} k" if n >= 1e3 else str(n)



"""UWBLocalizer: the LightningModule shared by every network family."""

from __future__ import annotations

import logging
import warnings

import lightning as L
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from uloc.metrics import GroupedRMSE, position_of_interest
from uloc.utils import build_network

log = logging.getLogger(__name__)

UNIT_SCALE = {"m": 1.0, "cm": 100.0}


def metric_key(stage: str, unit: str, sequence: str | None = None) -> str:
    """``test/rmse`` (metres) or ``test/rmse_cm`` (centimetres), optionally ``/<sequence>``."""
    key = f"{stage}/rmse" if unit == "m" else f"{stage}/rmse_{unit}"
    return key if sequence is None else f"{key}/{sequence}"


def rmse_results(out: dict, names: list[str], unit: str) -> tuple[dict[str, float], dict[str, int]]:
    """``GroupedRMSE.compute()`` (metres) -> ({metric key: value in ``unit``}, {sequence: windows}),
    overall and per sequence with windows: the keys that ``fit``, ``test`` and ``baseline`` write."""
    scale = UNIT_SCALE[unit]
    results = {metric_key("test", unit): float(out["overall"]) * scale}
    for name, value, count in zip(names, out["per_group"], out["count"], strict=True):
        if count > 0:
            results[metric_key("test", unit, name)] = float(value) * scale
    return results, {name: int(c) for name, c in zip(names, out["count"], strict=True)}


class UWBLocalizer(L.LightningModule):
    """Trains ``net`` (B, S, input_dim) -> (B, S, output_dim) on scaled targets with MSE over all
    S steps; reports RMSE in ``unit`` on the last step of each window, of the tags' midpoint.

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
    ):
        super().__init__()
        if unit not in UNIT_SCALE:
            raise ValueError(f"unit must be one of {list(UNIT_SCALE)}, got {unit!r}")
        if num_tags * pos_dim != output_dim:
            raise ValueError(f"output_dim {output_dim} != num_tags {num_tags} * pos_dim {pos_dim}")
        self.save_hyperparameters(logger=False)
        self.net = build_network(net, input_dim=input_dim, output_dim=output_dim)
        self.register_buffer("x_min", torch.zeros(input_dim))
        self.register_buffer("x_span", torch.ones(input_dim))
        self.register_buffer("y_min", torch.zeros(output_dim))
        self.register_buffer("y_span", torch.ones(output_dim))
        self.val_rmse = GroupedRMSE(1)
        self.test_rmse: GroupedRMSE | None = None
        self.test_names: list[str] = []
        self.test_results: dict[str, float] = {}
        self._test_rows: list[dict[str, torch.Tensor]] = []
        self.test_predictions: dict[str, np.ndarray] = {}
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

    def training_step(self, batch, batch_idx):
        pred = self(batch["x"])
        loss = F.mse_loss(pred, batch["y"])
        if not torch.isfinite(loss):
            raise FloatingPointError(f"training loss is {loss.item()} at epoch {self.current_epoch}, batch {batch_idx}")
        self.log("train/loss", loss, on_step=False, on_epoch=True, prog_bar=True, batch_size=len(pred))
        return loss

    def _last_step_positions(self, batch):
        pred = self.unscale_y(self(batch["x"])[:, -1])  # (B, O) metres
        target = self.unscale_y(batch["y"][:, -1])
        h = self.hparams
        return pred, target, position_of_interest(pred, h.num_tags, h.pos_dim), position_of_interest(target, h.num_tags, h.pos_dim)

    def validation_step(self, batch, batch_idx):
        _, _, p, q = self._last_step_positions(batch)
        self.val_rmse.update(p, q)

    def on_validation_epoch_end(self):
        value = self.val_rmse.compute()["overall"] * UNIT_SCALE[self.hparams.unit]
        self.log(metric_key("val", self.hparams.unit), value.float(), prog_bar=True)
        self.val_rmse.reset()

    def on_test_start(self):
        dm = getattr(self.trainer, "datamodule", None)
        self.test_names = list(dm.test_names) if dm is not None else ["test"]
        self.test_rmse = GroupedRMSE(len(self.test_names)).to(self.device)
        self._test_rows = []

    def test_step(self, batch, batch_idx):
        pred, target, p, q = self._last_step_positions(batch)
        self.test_rmse.update(p, q, batch["seq"])
        self._test_rows.append({"seq": batch["seq"].cpu(), "end": batch["end"].cpu(),
                                "pred": pred.detach().cpu(), "target": target.cpu()})

    def on_test_epoch_end(self):
        results, self.test_counts = rmse_results(self.test_rmse.compute(), self.test_names, self.hparams.unit)
        for key, value in results.items():
            self.log(key, value)
        self.test_results = results
        rows = self._test_rows
        self.test_predictions = {
            k: torch.cat([r[k] for r in rows]).numpy() for k in ("seq", "end", "pred", "target")
        } if rows else {}
        self._test_rows = []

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
        return torch.optim.Adam(groups, lr=self.hparams.lr, fused=fused or None)


def count_parameters(module: nn.Module) -> str:
    n = sum(p.numel() for p in module.parameters())
    return f"{n / 1e6:.2f} M" if n >= 1e5 else f"{n / 1e3:.1f} k" if n >= 1e3 else str(n)



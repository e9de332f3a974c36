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
from uloc.models.augment import RangeAugment
from uloc.utils import build_network

log = logging.getLogger(__name__)

UNIT_SCALE = {"m": 1.0, "cm": 100.0}
#: ``point``: the paper's regression; ``gaussian``: a mean and a per-axis variance per tag
HEADS = ("point", "gaussian")


def metric_key(stage: str, unit: str, sequence: str | None = None) -> str:
    """``test/rmse`` (metres) or ``test/rmse_cm`` (centimetres), optionally ``/<sequence>``."""
    key = f"{stage}/rmse" if unit == "m" else f"{stage}/rmse_{unit}"
    return key if sequence is None else f"{key}/{sequence}"


def rmse_results(out: dict, names: list[str], unit: str) -> tuple[dict[str, float], dict[str, int]]:
    """``GroupedRMSE.compute()`` (metres) -> ({metric key: value in ``unit``}, {sequence: windows}),
    overall and per sequence with windows: the keys that ``fit``, ``test`` and ``baseline`` write."""
    scale = UNIT_SCALE[unit]
    results = {metric_key("test", unit): float(out["overall"]) * scale}
    # torchmetrics squeezes one-element results to 0-d: one test sequence must still zip
    per_group, counts = (torch.atleast_1d(torch.as_tensor(out[k])) for k in ("per_group", "count"))
    for name, value, count in zip(names, per_group, counts, strict=True):
        if count > 0:
            results[metric_key("test", unit, name)] = float(value) * scale
    return results, {name: int(c) for name, c in zip(names, counts, strict=True)}


class UWBLocalizer(L.LightningModule):
    """Trains ``net`` (B, S, input_dim) -> (B, S, output_dim) on scaled targets with MSE over all
    S steps; reports RMSE in ``unit`` on the last step of each window, of the tags' midpoint.

    ``head="gaussian"`` doubles the network's outputs: a mean and a variance (softplus) per
    output, trained with the Gaussian negative log-likelihood after ``warmup_epochs`` epochs of
    MSE on the mean (a variance fitted to a still-random mean only learns "everything is far").
    Each validation then sets ``var_scale``, the factor that puts the median of the validation
    windows' normalised squared errors z² (tag midpoint) at the χ²(d) median (variance scaling,
    fitted on held-out data, never on test; the median, because a mean is ruled by the few worst
    windows); test and predict use the scaled variances. The test also reports NLL,
    calibration and sharpness (:mod:`uloc.evaluation.uncertainty`).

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
        predicted standard deviations (or None)."""
        return self.unscale_output(self.net(self.scale_x(x)))

    def augmented(self, x: torch.Tensor) -> torch.Tensor:
        """A training batch (scaled) with ``augment`` applied to its ranges in metres."""
        if not self.augment.active:
            return x
        n = self.hparams.range_inputs or self.hparams.input_dim
        raw = x * self.x_span + self.x_min
        return self.scale_x(self.augment(raw, n, floor=self.x_min))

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

    def on_test_start(self):
        dm = getattr(self.trainer, "datamodule", None)
        self.test_names = list(dm.test_names) if dm is not None else ["test"]
        self.test_rmse = GroupedRMSE(len(self.test_names)).to(self.device)
        self._test_rows = []

    def test_step(self, batch, batch_idx):
        pred, target, p, q, var = self._last_step_positions(batch)
        self.test_rmse.update(p, q, batch["seq"])
        row = {"seq": batch["seq"].cpu(), "end": batch["end"].cpu(), "pred": pred.detach().cpu(), "target": target.cpu()}
        if var is not None:
            row["var"] = var.detach().cpu()
        self._test_rows.append(row)

    def on_test_epoch_end(self):
        results, self.test_counts = rmse_results(self.test_rmse.compute(), self.test_names, self.hparams.unit)
        for key, value in results.items():
            self.log(key, value, sync_dist=self._distributed)
        self.test_results = results
        rows = self._test_rows
        if self._distributed:  # every rank scored a disjoint shard: gather all windows, in order
            shards = [None] * torch.distributed.get_world_size()
            torch.distributed.all_gather_object(shards, rows)
            rows = [r for shard in shards for r in shard]
            if rows:
                end = torch.cat([r["end"] for r in rows])
                order = torch.argsort(end)
                rows = [{k: torch.cat([r[k] for r in rows])[order] for k in rows[0]}]
        self.test_predictions = {k: torch.cat([r[k] for r in rows]).numpy() for k in rows[0]} if rows else {}
        self._test_rows = []
        if "var" in self.test_predictions:
            scores = self.uncertainty_scores(self.test_predictions)
            for key, value in scores.items():
                self.log(key, value, sync_dist=self._distributed)
            self.test_results.update(scores)

    def uncertainty_scores(self, pred: dict[str, np.ndarray]) -> dict[str, float]:
        """``test/nll``, ``test/cover_*`` (observed and nominal), ``test/sharpness`` of the
        tags' midpoint, from test predictions with variances."""
        from uloc.evaluation.uncertainty import gaussian_scores, midpoint_variance

        h = self.hparams
        err = (pred["pred"] - pred["target"]).reshape(len(pred["pred"]), h.num_tags, h.pos_dim).mean(axis=1)
        var = midpoint_variance(pred["var"], h.num_tags, h.pos_dim)
        return {f"test/{k}": v for k, v in gaussian_scores(err, var, UNIT_SCALE[h.unit]).items()}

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



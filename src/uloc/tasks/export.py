"""``export``: a checkpoint as a self-contained file for deployment.

The exported module maps *unscaled* input windows (B, seq_len, input_dim) to the positions at
their last step (B, output_dim) in metres (and the predicted std with a Gaussian head): the
scaler and the variance factor are baked in. Formats:

* ``export`` (default): ``torch.export`` (``model.pt2``, batch size dynamic); load with
  ``torch.export.load(path).module()``. PyTorch's current export path.
* ``torchscript``: ``torch.jit.trace`` (``model.pt``); load with ``torch.jit.load`` from Python
  or from C++ (libtorch). Deprecated by PyTorch (it warns) but still the C++ route.

The written file is loaded back and compared with the checkpoint on a batch of another size
before the command succeeds.
"""

from __future__ import annotations

import copy
import logging
from pathlib import Path

import torch
from omegaconf import DictConfig
from torch import nn

from uloc.errors import ULocError
from uloc.models.mamba.scan import SCANS
from uloc.tasks import reporting, resources
from uloc.tasks.test import data_config, load_module

log = logging.getLogger("uloc")


class ExportedLocalizer(nn.Module):
    """Unscaled windows (B, S, D) -> positions (B, O) in metres at the last step [, std (B, O)]."""

    def __init__(self, module):
        super().__init__()
        self.net = copy.deepcopy(module.net).requires_grad_(False)  # inference only
        self.gaussian = module.hparams.head == "gaussian"
        self.output_dim = int(module.hparams.output_dim)
        for key in ("x_min", "x_span", "y_min", "y_span"):
            self.register_buffer(key, getattr(module, key).detach().clone())
        scale = module.var_scale if self.gaussian else torch.ones(())
        self.register_buffer("var_scale", scale.detach().clone())

    def forward(self, x: torch.Tensor):
        out = self.net((x - self.x_min) / self.x_span)[:, -1]
        mean = out[:, : self.output_dim] * self.y_span + self.y_min
        if not self.gaussian:
            return mean
        var = nn.functional.softplus(out[:, self.output_dim :]) + 1e-6
        return mean, (var * self.var_scale).sqrt() * self.y_span


def _eager_scans(net: nn.Module) -> None:
    """Trace the plain-PyTorch scan and conv (a compiled kernel, the C++ kernel ops or an
    autograd Function cannot be traced into a portable file)."""
    for module in net.modules():
        if getattr(module, "scan_name", None) in SCANS:
            module.scan_name = "fast"


FORMATS = {"export": "model.pt2", "torchscript": "model.pt"}


def load_exported(path: str | Path, fmt: str | None = None):
    """The callable saved by :func:`export_module` (format from the suffix unless given)."""
    fmt = fmt or ("torchscript" if str(path).endswith(".pt") else "export")
    if fmt == "torchscript":
        return torch.jit.load(str(path))
    return torch.export.load(str(path)).module()


def export_module(module, seq_len: int, path: Path, fmt: str = "export", atol: float = 1e-5,
                  rtol: float = 1e-6) -> float:
    """Export, save, reload and compare on a batch of another size; returns the largest
    difference to the original (a one-line error where one exceeds ``atol + rtol * |original|``:
    the outputs are positions in metres, hundreds on a large site, where float32 itself spaces
    values 3e-5 m apart, and the exported graph may round in another order)."""
    if fmt not in FORMATS:
        raise ULocError(f"format={fmt}: choose from {', '.join(FORMATS)}")
    module.eval()
    _eager_scans(module.net)
    wrapper = ExportedLocalizer(module).eval()
    d = int(module.hparams.input_dim)
    span = module.x_span.detach()
    g = torch.Generator().manual_seed(0)

    def sample(batch):
        return module.x_min + span * torch.rand(batch, seq_len, d, generator=g)

    path.parent.mkdir(parents=True, exist_ok=True)
    with torch.no_grad():
        if fmt == "torchscript":
            torch.jit.save(torch.jit.trace(wrapper, (sample(2),), check_trace=False), str(path))
        else:
            batch = torch.export.Dim("batch", min=1)
            program = torch.export.export(wrapper, (sample(2),), dynamic_shapes={"x": {0: batch}})
            torch.export.save(program, str(path))
        loaded = load_exported(path, fmt)
        x = sample(5)  # another batch size than the one exported with
        want, got = wrapper(x), loaded(x)
    want = want if isinstance(want, tuple) else (want,)
    got = got if isinstance(got, tuple) else (got,)
    gaps = [(a - b).abs() for a, b in zip(want, got, strict=True)]
    diff = max(float(g.max()) for g in gaps)
    if any(bool((g > atol + rtol * a.abs()).any()) for g, a in zip(gaps, want, strict=True)):
        raise ULocError(f"export {path}: the exported model differs from the checkpoint by {diff:.2e} "
                        f"(more than {atol} + {rtol} x the output)")
    return diff


def export(cfg: DictConfig) -> tuple[dict[str, float], dict]:
    resources.quiet_known_warnings()
    fmt = str(cfg.format)
    if fmt not in FORMATS:
        raise ULocError(f"format={fmt}: choose from {', '.join(FORMATS)}")
    if cfg.get("recipe") is not None:
        return _export_bundle(cfg)
    ckpt, model = load_module(cfg.ckpt_path)
    seq_len = int(cfg.seq_len or data_config(cfg, ckpt).get("seq_len", 20))
    out = Path(str(cfg.out)) if cfg.get("out") else reporting.output_dir(cfg) / FORMATS[fmt]
    diff = export_module(model, seq_len, out, fmt)
    outputs = "positions and std" if model.hparams.head == "gaussian" else "positions"
    print(f"[uloc] exported {cfg.ckpt_path} -> {out} ({fmt}; input (B, {seq_len}, "
          f"{model.hparams.input_dim}) unscaled, output {outputs} (B, {model.hparams.output_dim}) in metres "
          f"at the last step); max difference to the checkpoint on a test batch {diff:.1e}", flush=True)
    return {"export/max_abs_diff": diff}, {"path": out, "model": model}


def _export_bundle(cfg: DictConfig) -> tuple[dict[str, float], dict]:
    """``export recipe=<name> ckpt_path=<learner>``: the online localizer as one folder."""
    from uloc.tasks import localizer

    if cfg.get("ckpt_path") is None:
        raise ULocError("export recipe=...: needs ckpt_path=<the learner's checkpoint>")
    loc, _, module = localizer.from_recipe(cfg.recipe, str(cfg.ckpt_path), cfg.get("recipe_dir"))
    out = Path(str(cfg.out)) if cfg.get("out") else reporting.output_dir(cfg) / "bundle"
    localizer.save_bundle(loc, out, module)
    print(f"[uloc] exported the online localizer of recipe={cfg.recipe.name} ({cfg.ckpt_path}) -> {out}: "
          f"{', '.join(localizer.FILES)}; run it with python -m uloc predict bundle={out} input=<csv> --stream",
          flush=True)
    return {}, {"path": out, "localizer": loc}

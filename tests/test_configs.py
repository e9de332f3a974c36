"""Every option of every config group composes and instantiates against its constructor."""

from __future__ import annotations

import hydra
import lightning as L
import numpy as np
import pytest
import torch
from conftest import compose_cfg

from uloc.cli import GROUPS, group_options
from uloc.data.base import UWBDataModule
from uloc.models.module import UWBLocalizer
from uloc.tasks import builders
from uloc.utils import positive

# known gaps: options that cannot instantiate on this machine (strict: they must fail here)
XFAIL = {("trainer", "gpu"): "no GPU on this machine"} if not torch.cuda.is_available() else {}
CASES = [
    pytest.param(g, o, id=f"{g}={o}", marks=[pytest.mark.xfail(strict=True, reason=XFAIL[(g, o)])] if (g, o) in XFAIL else [])
    for g in GROUPS if g != "recipe" for o in group_options(g)  # recipes: tests/test_run.py composes each
]


def test_every_group_has_options():
    for group in ("data", "model", "trainer", "callbacks", "logger", "experiment"):
        assert group_options(group), group


@pytest.mark.parametrize("group,option", CASES)
def test_option_instantiates(tmp_path, group, option):
    cfg = compose_cfg(tmp_path, [f"{group}={option}", "paths.data_dir=" + str(tmp_path)])
    dm = hydra.utils.instantiate(cfg.data, _convert_="all")
    assert isinstance(dm, UWBDataModule)
    dm.n_anchors = 10 if dm.unit == "m" else 8  # what setup() would find in the files
    model = builders.build_module(cfg.model, _FakeDims(dm))
    assert isinstance(model, UWBLocalizer)
    callbacks = builders.build_callbacks(cfg, "val/rmse")
    loggers = builders.build_loggers(cfg, {"model": "x"})
    trainer = builders.build_trainer(cfg, callbacks, loggers)
    assert isinstance(trainer, L.Trainer)


class _FakeDims:
    """Stands in for a set-up data module: the dims and scaler a model is built with."""

    def __init__(self, dm):
        self.input_dim, self.output_dim = dm.input_dim, dm.output_dim
        self.num_tags, self.pos_dim, self.unit = dm.num_tags, dm.pos_dim, dm.unit
        self._state = {"x_min": torch.zeros(self.input_dim), "x_span": torch.ones(self.input_dim),
                       "y_min": torch.zeros(self.output_dim), "y_span": torch.ones(self.output_dim)}

    def scaler_state(self):
        return self._state


def test_test_config_composes(tmp_path):
    cfg = compose_cfg(tmp_path, ["ckpt_path=x.ckpt"], config_name="test")
    assert cfg.get("data") is None and cfg.ckpt_path == "x.ckpt"


def test_positive_takes_finite_numbers_above_zero_only():
    """positive, the check behind baseline's, smooth's and breakdown's positive options:
    ints and floats > 0 (numpy's too) pass as floats; zero, negatives, inf, NaN, bools and strings get the one-line
    ``<key>=<value>: <what>`` error; null passes only where the option may be null."""
    from uloc.errors import ULocError

    assert positive(2, "gap", "seconds > 0") == 2.0
    assert positive(0.5, "gap", "seconds > 0") == 0.5
    assert positive(np.int64(3), "seconds", "seconds > 0") == 3.0  # breakdown.segment_table's numpy input
    assert positive(None, "go.sigma_road", "metres > 0, or null", optional=True) is None
    for bad in (0, -1.0, float("inf"), float("nan"), True, np.bool_(True), np.float64(0.0), "1.0", None):
        with pytest.raises(ULocError, match=rf"^go\.sigma_road={bad}: metres > 0$"):
            positive(bad, "go.sigma_road", "metres > 0")

"""Training recipes: range augmentation (what it changes, what it leaves alone, where it runs),
the cosine learning-rate schedule and the moving average of the weights."""

from __future__ import annotations

import pytest
import torch
from conftest import TINY_SIM, compose_cfg

from uloc.callbacks import StepLR
from uloc.models.augment import RangeAugment
from uloc.tasks import fit
from uloc.tasks import test as run_test
from uloc.utils import ULocError


def ranges(batch=64, steps=20, n=8, seed=12345):  # not the global seed: independent draws
    g = torch.Generator().manual_seed(seed)
    r = torch.rand(batch, steps, n, generator=g) * 40 + 1
    r[torch.rand(batch, steps, n, generator=g) < 0.3] = 0.0  # not heard
    return r


def test_off_by_default_and_options_checked():
    assert not RangeAugment().active and not RangeAugment.from_options({}).active
    with pytest.raises(ValueError, match="unknown augment"):
        RangeAugment.from_options({"dropout": 0.1})
    with pytest.raises(ValueError, match="range_dropout"):
        RangeAugment(range_dropout=1.0)
    with pytest.raises(ValueError, match="range_noise"):
        RangeAugment(range_noise=-0.1)


def test_dropout_only_drops_heard_ranges_at_the_rate():
    torch.manual_seed(0)
    x = ranges()
    out = RangeAugment(range_dropout=0.2)(x, 8)
    heard = x > 0
    assert torch.equal(out[~heard], x[~heard])  # unheard stay unheard
    dropped = heard & (out == 0)
    assert torch.equal(out[heard & ~dropped], x[heard & ~dropped])  # the rest untouched
    assert dropped.sum() / heard.sum() == pytest.approx(0.2, abs=0.02)


def test_noise_and_nlos_bias_on_heard_ranges_only():
    torch.manual_seed(0)
    x = ranges()
    heard = x > 0
    noisy = RangeAugment(range_noise=0.5)(x, 8)
    assert torch.equal(noisy[~heard], x[~heard]) and bool((noisy[heard] > 0).all())
    assert (noisy - x)[heard].std().item() == pytest.approx(0.5, rel=0.05)
    biased = RangeAugment(nlos_prob=0.1, nlos_bias=4.0)(x, 8)
    d = (biased - x)[heard]
    assert bool((d >= 0).all()) and bool((d <= 4.0).all())
    assert (d > 0).float().mean().item() == pytest.approx(0.1, abs=0.02)
    assert torch.equal(biased[~heard], x[~heard])


def test_anchor_faults_hold_for_the_whole_window_and_every_tag():
    torch.manual_seed(0)
    tags, anchors = 2, 5
    x = ranges(batch=400, n=tags * anchors)
    heard = x > 0
    per_anchor = x.view(400, 20, tags, anchors)
    dead = RangeAugment(anchor_dead=0.2)(x, tags * anchors, num_tags=tags).view(400, 20, tags, anchors)
    silent = (dead == 0).all(dim=(1, 2)) & (per_anchor > 0).any(dim=(1, 2))  # (B, A) killed anchors
    assert silent.float().mean().item() == pytest.approx(0.2, abs=0.03)
    alive = ~silent[:, None, None, :].expand_as(dead)
    assert torch.equal(dead[alive], per_anchor[alive])  # the other anchors untouched
    biased = RangeAugment(anchor_bias=0.3, anchor_bias_max=1.0)(x, tags * anchors, num_tags=tags)
    d = (biased - x).view(400, 20, tags, anchors)
    h = heard.view(400, 20, tags, anchors)
    assert torch.equal(d[~h], torch.zeros_like(d[~h]))
    for w in range(50):  # one offset per window and anchor, the same for both tags and all rows
        for a in range(anchors):
            v = d[w, :, :, a][h[w, :, :, a]]
            assert v.numel() == 0 or (v - v[0]).abs().max().item() < 1e-5
    offsets = d.masked_fill(~h, 0).abs().amax(dim=(1, 2))
    assert (offsets > 0).float().mean().item() == pytest.approx(0.3, abs=0.03)
    assert offsets.max().item() <= 1.0 + 1e-5
    with pytest.raises(ValueError, match="multiple of num_tags"):
        RangeAugment(anchor_dead=0.1)(x, 9, num_tags=2)


def test_only_range_columns_change_and_power_follows_a_drop():
    torch.manual_seed(0)
    n = 4
    r = ranges(n=n)
    fps, rss = torch.full_like(r, -80.0), torch.full_like(r, -78.0)
    x = torch.cat([r, fps, rss], dim=-1)
    floor = torch.cat([torch.zeros(n), torch.full((n,), -200.0), torch.full((n,), -200.0)])
    out = RangeAugment(range_dropout=0.3, range_noise=0.2)(x, n, floor=floor)
    dropped = (r > 0) & (out[..., :n] == 0)
    assert dropped.any()
    for k in (1, 2):  # fps, rss of dropped ranges at the "not heard" level; the others unchanged
        p = out[..., k * n:(k + 1) * n]
        assert bool((p[dropped] == -200).all()) and torch.equal(p[~dropped], x[..., k * n:(k + 1) * n][~dropped])
    assert torch.equal(x[..., :n], r)  # the input batch is not modified in place


def test_fit_with_augmentation_trains_and_never_augments_evaluation(tmp_path, monkeypatch):
    calls = []
    original = RangeAugment.__call__

    def spy(self, x, n, floor=None, num_tags=1):
        calls.append((n, num_tags))
        return original(self, x, n, floor, num_tags)

    monkeypatch.setattr(RangeAugment, "__call__", spy)
    cfg = compose_cfg(tmp_path, ["model=gru", *TINY_SIM, "logger=none", "model.augment.range_dropout=0.1",
                                 "model.augment.range_noise=0.2", "model.augment.anchor_dead=0.1"])
    metrics, objects = fit(cfg)
    model = objects["model"]
    assert len(calls) == objects["trainer"].global_step > 0  # once per training batch, never in val/test
    assert set(calls) == {(model.hparams.range_inputs, model.hparams.num_tags)}
    assert model.hparams.range_inputs == model.hparams.input_dim
    assert metrics["test/rmse"] == metrics["test/rmse"]


def test_bad_augment_option_is_one_clear_error(tmp_path):
    cfg = compose_cfg(tmp_path, ["model=gru", *TINY_SIM, "logger=none", "model.augment.range_dropout=1.5"])
    with pytest.raises(ULocError, match="range_dropout"):
        fit(cfg)


def test_cosine_schedule_values():
    cb = StepLR(schedule="cosine", min_factor=0.01)
    assert cb.lr_at(0, 1e-3, 20) == pytest.approx(1e-3)
    assert cb.lr_at(19, 1e-3, 20) == pytest.approx(1e-5)  # the last epoch
    assert cb.lr_at(10, 1e-3, 21) == pytest.approx(1e-3 * (0.01 + 0.99 * 0.5))  # halfway
    lrs = [cb.lr_at(e, 1e-3, 20) for e in range(20)]
    assert all(a > b for a, b in zip(lrs, lrs[1:], strict=False))
    with pytest.raises(ULocError, match="max_epochs"):
        cb.lr_at(3, 1e-3, -1)
    with pytest.raises(ValueError, match="schedule"):
        StepLR(schedule="linear")


@pytest.mark.parametrize("schedule", ["step", "cosine"])
def test_lr_schedule_in_fit(tmp_path, schedule):
    cfg = compose_cfg(tmp_path, ["model=gru", *TINY_SIM, "logger=none", "trainer.max_epochs=3",
                                 f"callbacks.step_lr.schedule={schedule}", "callbacks.step_lr.step_size=2",
                                 "model.lr=0.002"])
    _, objects = fit(cfg)
    lr = objects["trainer"].optimizers[0].param_groups[0]["lr"]  # set at the start of the last epoch
    assert lr == pytest.approx(0.002 * 0.5 if schedule == "step" else 0.002 * 0.01)


@pytest.mark.parametrize("decay", [0.0, 0.9])
def test_ema_checkpoints_and_tests_the_averaged_weights(tmp_path, decay):
    cfg = compose_cfg(tmp_path, ["model=gru", *TINY_SIM, "logger=none", "trainer.max_epochs=2", "callbacks=ema",
                                 f"callbacks.ema.decay={decay}"])
    metrics, objects = fit(cfg)
    ckpt = torch.load(objects["best_checkpoint"], weights_only=True)
    averaged, raw = ckpt["state_dict"], ckpt["current_model_state"]
    assert averaged.keys() == raw.keys()
    same = all(torch.equal(averaged[k], raw[k]) for k in raw)
    assert same == (decay == 0.0)  # decay 0: the average is the last weights; else it lags them
    # `test` knows nothing of the average: it reloads the checkpoint's state_dict and gets fit's numbers,
    # so fit tested (and validation judged) the averaged weights
    tcfg = compose_cfg(tmp_path / "t", [f"ckpt_path={objects['best_checkpoint']}", "logger=none",
                                        "trainer.enable_progress_bar=false", "trainer.accelerator=cpu"],
                       config_name="test")
    tmetrics, _ = run_test(tcfg)
    assert tmetrics["test/rmse"] == pytest.approx(metrics["test/rmse"], rel=1e-5)


@pytest.mark.parametrize("bad", ["callbacks.ema.decay=1.0", "callbacks.ema.decay=-0.1", "callbacks.ema.every_n_steps=0"])
def test_bad_ema_option_is_one_clear_error(tmp_path, bad):
    cfg = compose_cfg(tmp_path, ["model=gru", *TINY_SIM, "logger=none", "callbacks=ema", bad])
    with pytest.raises(ULocError, match=r"callbacks\.ema: (decay|every_n_steps) must be"):
        fit(cfg)

"""Confidence and deployment: the Gaussian head and its scores, streaming, predict, export."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
import torch
import torch.nn.functional as F
from conftest import TINY_SIM, run_cli_here

from uloc.errors import ULocError
from uloc.evaluation.uncertainty import gaussian_scores, nominal_region, reliability_curve
from uloc.models.module import UWBLocalizer
from uloc.models.streaming import (
    MambaRecurrentStream,
    MambaWindowStream,
    RollingStream,
    make_stream,
)
from uloc.tasks.export import export_module, load_exported

MAMBA = {"_target_": "uloc.models.mamba.MambaLocalizer", "d_model": 16, "n_layers": 2, "d_state": 4,
         "seq_len": 6, "scan": "fast"}
GRU = {"_target_": "uloc.models.rnn.RNNLocalizer", "cell": "gru", "bidirectional": True, "embed_dim": 16,
       "hidden": [16, 8, 8]}


def _module(net: dict, head: str = "point", **net_kw) -> UWBLocalizer:
    torch.manual_seed(0)
    m = UWBLocalizer(net={**net, **net_kw}, input_dim=5, output_dim=6, num_tags=2, pos_dim=3, head=head)
    g = torch.Generator().manual_seed(1)
    m.set_scaler({"x_min": torch.rand(5, generator=g) * 3, "x_span": 1 + torch.rand(5, generator=g) * 40,
                  "y_min": -torch.rand(6, generator=g) * 50, "y_span": 10 + torch.rand(6, generator=g) * 90})
    if head == "gaussian":
        m.var_scale.fill_(1.7)
    return m.eval()


def _rows(m: UWBLocalizer, n: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(2)
    return m.x_min + m.x_span * torch.rand(n, m.hparams.input_dim, generator=g)


def test_gaussian_scores_match_the_nominal_coverage_of_calibrated_errors():
    rng = np.random.default_rng(0)
    var = rng.uniform(0.1, 4.0, size=(40000, 3))
    err = rng.normal(size=var.shape) * np.sqrt(var)
    s = gaussian_scores(err, var)
    assert s["cover_1sigma_nominal"] == pytest.approx(0.1987, abs=1e-3)
    assert s["cover_2sigma_nominal"] == pytest.approx(0.7385, abs=1e-3)
    for k in ("cover_1sigma", "cover_2sigma", "cover_axis_1sigma"):
        assert s[k] == pytest.approx(s[f"{k}_nominal"], abs=0.01)
    nominal, observed = reliability_curve(err, var)
    assert np.abs(nominal - observed).max() < 0.015
    over = gaussian_scores(err, var / 4)  # overconfident: fewer errors inside, higher NLL
    assert over["cover_1sigma"] < s["cover_1sigma"] - 0.1 and over["nll"] > s["nll"]
    assert nominal_region(1.0, 2) == pytest.approx(0.3935, abs=1e-3)


def test_gaussian_head_doubles_outputs_and_trains_nll_after_warmup():
    m = _module(GRU, head="gaussian")
    x = torch.rand(4, 6, 5)
    out = m.net(x)
    assert out.shape == (4, 6, 12)
    mean, var = m.split_output(out)
    assert mean.shape == (4, 6, 6) and (var > 0).all()
    pos, std = m.predict_positions(m.x_min + x * m.x_span)
    assert pos.shape == std.shape == (4, 6, 6) and (std > 0).all()
    batch = {"x": x, "y": torch.rand(4, 6, 6)}
    m.train()
    m.log = lambda *a, **k: None
    m.trainer = None
    for epoch, expect_nll in ((0, False), (1, True)):
        type(m).current_epoch = property(lambda self, e=epoch: e)
        loss = m.training_step(batch, 0)
        mean, var = m.split_output(m.net(batch["x"]))
        want = F.gaussian_nll_loss(mean, batch["y"], var) if expect_nll else F.mse_loss(mean, batch["y"])
        assert float(loss) == pytest.approx(float(want), rel=1e-5)
    del type(m).current_epoch
    with pytest.raises(ValueError, match="head"):
        UWBLocalizer(net=GRU, input_dim=5, output_dim=6, head="laplace")


@pytest.mark.parametrize("pos_embedding", ["learned", "none"])
@pytest.mark.parametrize("head", ["point", "gaussian"])
def test_mamba_window_stream_equals_batch_mode_at_every_full_window(pos_embedding, head):
    m = _module(MAMBA, head=head, pos_embedding=pos_embedding)
    rows, s = _rows(m, 23), 6
    stream = make_stream(m, s)
    assert isinstance(stream, MambaWindowStream)
    outs = [stream.push(r) for r in rows]
    assert all(o is None for o in outs[: s - 1])
    windows = torch.stack([rows[i : i + s] for i in range(len(rows) - s + 1)])
    pos, std = m.predict_positions(windows)
    got = torch.stack([o[0] for o in outs[s - 1 :]])
    torch.testing.assert_close(got, pos[:, -1], atol=1e-4, rtol=1e-5)
    if head == "gaussian":
        torch.testing.assert_close(torch.stack([o[1] for o in outs[s - 1 :]]), std[:, -1], atol=1e-4, rtol=1e-5)
    # perturbing a slot's reset breaks the equality: the test can fail
    bad = make_stream(m, s)
    bad._keep = torch.ones_like(bad._keep)
    bad_out = [bad.push(r) for r in rows][s:]
    assert not torch.allclose(torch.stack([o[0] for o in bad_out]), pos[1:, -1], atol=1e-3)


def test_recurrent_stream_equals_forward_over_the_whole_sequence():
    m = _module(MAMBA, pos_embedding="none")
    rows = _rows(m, 30)
    stream = make_stream(m, mode="recurrent")
    assert isinstance(stream, MambaRecurrentStream)
    got = torch.stack([stream.push(r)[0] for r in rows])
    pos, _ = m.predict_positions(rows[None])
    torch.testing.assert_close(got, pos[0], atol=1e-4, rtol=1e-5)
    with pytest.raises(ValueError, match="pos_embedding=none"):
        make_stream(_module(MAMBA, pos_embedding="learned"), mode="recurrent")


def test_rolling_stream_for_models_that_cannot_step():
    m = _module(GRU)
    rows, s = _rows(m, 15), 6
    stream = make_stream(m, s)
    assert isinstance(stream, RollingStream)
    got = torch.stack([o[0] for o in (stream.push(r) for r in rows) if o is not None])
    windows = torch.stack([rows[i : i + s] for i in range(len(rows) - s + 1)])
    torch.testing.assert_close(got, m.predict_positions(windows)[0][:, -1], atol=1e-5, rtol=1e-5)


def test_the_export_check_allows_rounding_relative_to_the_outputs(tmp_path, monkeypatch):
    """The export check accepts an exported model that differs by float32 rounding relative to
    its outputs (positions of hundreds of metres), and refuses one 1 mm off with a one-line error."""
    import uloc.tasks.export as ex

    m = _module(MAMBA, head="gaussian")
    with torch.no_grad():
        m.y_min.add_(300.0)  # a large site: positions around 300 m
    real = ex.load_exported

    def perturbed(change):
        def load(path, fmt="export"):
            model = real(path, fmt)
            return lambda x: tuple(change(o) for o in model(x))
        return load

    monkeypatch.setattr(ex, "load_exported", perturbed(lambda o: o * (1 + 5e-7)))
    assert ex.export_module(m, 6, tmp_path / "a.pt2") > 1e-5  # beyond an absolute 1e-5, within rounding
    monkeypatch.setattr(ex, "load_exported", perturbed(lambda o: o + 1e-3))
    with pytest.raises(ULocError, match="differs from the checkpoint"):
        ex.export_module(m, 6, tmp_path / "b.pt2")


@pytest.mark.parametrize("fmt", ["export", "torchscript"])
@pytest.mark.parametrize("net,head", [(MAMBA, "point"), (MAMBA, "gaussian"), (GRU, "gaussian")])
def test_export_equals_the_original(tmp_path, net, head, fmt):
    m = _module(net, head=head)
    path = tmp_path / ("model.pt" if fmt == "torchscript" else "model.pt2")
    assert export_module(m, 6, path, fmt) <= 1e-5
    loaded = load_exported(path)
    x = torch.stack([_rows(m, 6) for _ in range(7)])  # (7, 6, 5), unscaled
    got = loaded(x)
    pos, std = m.predict_positions(x)
    if head == "gaussian":
        torch.testing.assert_close(got[0], pos[:, -1], atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(got[1], std[:, -1], atol=1e-5, rtol=1e-5)
    else:
        torch.testing.assert_close(got, pos[:, -1], atol=1e-5, rtol=1e-5)


def _uloc(cwd, *args):
    """``python -m uloc <args>`` run in this process (``run_cli_here``: the interpreter's ~10 s of
    imports saved per call; test_fit runs the same tasks as real processes)."""
    return run_cli_here(list(args), cwd)


@pytest.mark.slow
def test_predict_batch_and_stream_reproduce_the_test_rmse(tmp_path):
    res = _uloc(tmp_path, "fit", "model=mamba", *TINY_SIM, "model.net.pos_embedding=learned", "logger=none",
                "hydra.run.dir=run")
    assert res.returncode == 0, res.stderr[-3000:]
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    best = next((tmp_path / "run" / "checkpoints").glob("best-*.ckpt"))
    csv = tmp_path / "run" / "sim_data" / "sim" / "slamprior" / "sim_test_1_packed.csv"
    batch = _uloc(tmp_path, "predict", f"ckpt_path={best}", f"input={csv}", "out=batch.csv")
    assert batch.returncode == 0, batch.stderr[-3000:]
    stream = _uloc(tmp_path, "predict", f"ckpt_path={best}", f"input={csv}", "--stream", "out=stream.csv")
    assert stream.returncode == 0, stream.stderr[-3000:]
    want = metrics["test/rmse/sim_test_1"]
    for out in (batch, stream):
        line = next(ln for ln in out.stdout.splitlines() if "RMSE against the file's labels" in ln)
        assert float(line.split(":")[-1].split()[0]) == pytest.approx(want, abs=2e-3)
    b, s = pd.read_csv(tmp_path / "batch.csv"), pd.read_csv(tmp_path / "stream.csv")
    assert {"t", "pred_pt0x", "pred_pt1z", "pred_midx"} <= set(b.columns)
    assert len(s) == len(pd.read_csv(csv)) - 19 and s.full_window.sum() == len(b)
    shared = s[s.full_window == 1].drop(columns="full_window").reset_index(drop=True)
    pd.testing.assert_frame_equal(shared, b, check_exact=False, atol=1e-4)
    assert "per-row latency" in stream.stdout
    missing = _uloc(tmp_path, "predict", f"ckpt_path={best}", "input=nope.csv")
    assert missing.returncode == 1 and missing.stderr.strip().splitlines()[-1] == "uloc: error: input nope.csv: file not found"


@pytest.mark.slow
def test_gaussian_head_on_simulated_data_is_calibrated_within_10_points(tmp_path):
    """Known noise (the simulator's): a short NLL fit with the validation variance factor puts
    the test errors' ±1σ-per-axis coverage within 10 points of the nominal 68.3 %."""
    res = _uloc(tmp_path, "fit", "data=sim", "model=gru", "model.head=gaussian", "trainer.max_epochs=6",
                "trainer.enable_progress_bar=false", "trainer.accelerator=cpu", "logger=none", "hydra.run.dir=run")
    assert res.returncode == 0, res.stderr[-3000:]
    m = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert abs(m["test/cover_axis_1sigma"] - m["test/cover_axis_1sigma_nominal"]) < 0.10, m
    assert m["test/sharpness"] > 0 and np.isfinite(m["test/nll"])
    assert (tmp_path / "run" / "plots" / "reliability.png").is_file()
    pred = pd.read_csv(tmp_path / "run" / "predictions.csv")
    assert {"std_pt0x", "std_pt1z"} <= set(pred.columns) and (pred.std_pt0x > 0).all()


def test_seed_ensemble_scores_its_spread_and_the_mixture():
    from uloc.evaluation.ensemble import seed_ensemble

    rng = np.random.default_rng(0)
    n = 4000
    truth = rng.uniform(-50, 50, size=(n, 3))
    base = {"sequence": np.where(np.arange(n) < n // 2, "a", "b"), "t": np.arange(n) * 0.05}
    frames = []
    for _ in range(5):  # each seed: truth + a seed error of std 1 per axis, the same for both tags
        noise = rng.normal(size=(n, 3))
        cols = dict(base)
        for tag in (0, 1):
            for j, ax in enumerate("xyz"):
                cols[f"pred_pt{tag}{ax}"] = truth[:, j] + noise[:, j]
                cols[f"label_pt{tag}{ax}"] = truth[:, j]
                cols[f"std_pt{tag}{ax}"] = np.full(n, 0.5)
        frames.append(pd.DataFrame(cols))
    metrics, curves = seed_ensemble(frames)
    # the mean of 5 seeds has error std 1/sqrt(5) per axis
    assert metrics["ensemble/rmse"] == pytest.approx(np.sqrt(3 / 5), rel=0.05)
    assert {"ensemble/rmse/a", "ensemble/rmse/b"} <= set(metrics)
    # the spread (std 1 per axis) over-covers the ensemble mean's error (std 0.45)
    assert metrics["ensemble/spread/cover_axis_1sigma"] > 0.9
    assert metrics["ensemble/spread/sharpness"] == pytest.approx(1.0, rel=0.05)
    # mixture variance: the heads' midpoint variance (0.5² / 2) + the seeds' variance (ddof 0: 4/5)
    assert metrics["ensemble/mixture/sharpness"] == pytest.approx(np.sqrt(0.125 + 0.8), rel=0.05)
    assert {"seed ensemble (spread)", "seed ensemble (mixture)", "Gaussian head (seeds pooled)"} == set(curves)
    with pytest.raises(ValueError, match="other test windows"):
        seed_ensemble([frames[0], frames[1].iloc[1:]])
    # seeds that agree exactly on some windows (a fused run's geometry): no spread scores there
    same = [f.copy() for f in frames]
    for f in same[1:]:
        f.iloc[:10, f.columns.get_loc("pred_pt0x"):] = same[0].iloc[:10, same[0].columns.get_loc("pred_pt0x"):].values
    metrics, curves = seed_ensemble(same)
    assert "ensemble/rmse" in metrics and not any(k.startswith("ensemble/spread/") for k in metrics)
    assert "ensemble/mixture/nll" in metrics and "seed ensemble (spread)" not in curves


@pytest.mark.slow
def test_seed_sweep_compares_the_gaussian_head_with_the_seed_ensemble(tmp_path):
    res = _uloc(tmp_path, "fit", "-m", "model=gru", "model.head=gaussian", *TINY_SIM, "trainer.max_epochs=2",
                "seed=0,1", "hydra.sweep.dir=sweep")
    assert res.returncode == 0, res.stderr[-3000:]
    md = (tmp_path / "sweep" / "aggregate.md").read_text()
    assert "## Seed ensemble" in md and "## Uncertainty" in md
    assert "Gaussian head, mean over seeds" in md and "seed ensemble: spread of the seeds" in md
    assert "seed ensemble: mixture" in md
    assert (tmp_path / "sweep" / "reliability_gru_slamprior_both.png").is_file()


def test_predict_positions_is_in_evaluation_mode_whatever_the_module_mode():
    """A module left in training mode (as fit leaves it) predicts as in evaluation mode: the
    BiGRU's BatchNorm uses its running statistics, and the module's mode is kept."""
    m = _module(GRU)
    x = _rows(m, 12).reshape(2, 6, -1)
    want, _ = m.predict_positions(x)
    m.train()
    got, _ = m.predict_positions(x)
    assert m.training and m.net.training
    torch.testing.assert_close(got, want)

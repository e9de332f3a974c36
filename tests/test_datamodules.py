from __future__ import annotations

import numpy as np
import pytest

from uloc.data.mcd import MCDDataModule
from uloc.data.readers import read_mcd_csv
from uloc.data.sim import write_sim_dataset
from uloc.errors import ULocError
from uloc.evaluation.estimates import Estimates
from uloc.evaluation.scoring import score


@pytest.fixture
def root(tmp_path):
    return write_sim_dataset(tmp_path, {"tr0": 400, "tr1": 300, "te0": 200}, seed=5)


def make(root, **kw):
    kw.setdefault("train", ["tr0", "tr1"])
    kw.setdefault("test", ["te0"])
    return MCDDataModule(root=str(root), subdir="sim", **kw)


def test_scaler_sees_training_rows_only(root):
    dm = make(root, val_fraction=0.25)
    dm.setup("fit")
    tr = [read_mcd_csv(root / "sim" / "slamprior" / f"{n}_packed.csv") for n in ("tr0", "tr1")]
    train_rows = [s.slice(0, int(round(len(s) * 0.75))) for s in tr]
    ranges = np.concatenate([s.ranges.reshape(len(s), -1) for s in train_rows])
    pos = np.concatenate([s.pos.reshape(len(s), -1) for s in train_rows])
    assert np.allclose(dm.x_scaler.min, ranges.min(0)) and np.allclose(dm.x_scaler.max, ranges.max(0))
    assert np.allclose(dm.y_scaler.min, pos.min(0)) and np.allclose(dm.y_scaler.max, pos.max(0))
    # the test and validation rows reach outside the training range: not in the scaler
    test = dm.splits["test"]
    assert (test.y.max(0) > dm.y_scaler.max).any() or (test.y.min(0) < dm.y_scaler.min).any()


def test_validation_is_held_out_tail(root):
    dm = make(root, val_fraction=0.2)
    dm.setup("fit")
    train, val = dm.splits["train"], dm.splits["val"]
    assert val.names == ["tr0:val", "tr1:val"]
    # no training row time appears in validation
    assert not set(train.t.tolist()) & set(val.t.tolist())
    assert len(val.starts) > 0


def test_holdout_region_drops_training_rows_inside_it(root):
    """data.holdout_region: no training or validation row (nor window) has its midpoint in the
    disc, the rows outside are all kept (split at the disc), and the coverage scores count the
    test rows in the disc's core as uncovered; bad values fail in one line."""
    plain = make(root)
    plain.setup("fit")
    mid = plain.midpoints(plain.splits["train"].y)
    center = np.median(plain.midpoints(plain.splits["test"].y)[:, :2], axis=0)  # a disc about the test path
    radius = 1.5 * float(np.hypot(*(mid[:, :2] - center).T).min())
    dm = make(root, holdout_region={"center": center.tolist(), "radius": radius}, coverage_radius=0.1 * radius)
    dm.setup("fit")
    for role in ("train", "val"):
        split, ref = dm.splits[role], plain.splits[role]
        d = np.hypot(*(dm.midpoints(split.y)[:, :2] - center).T)
        assert (d > radius).all()
        d_ref = np.hypot(*(plain.midpoints(ref.y)[:, :2] - center).T)
        assert len(split.y) == int((d_ref > radius).sum())  # every row outside is kept
        ends = split.starts + dm.seq_len - 1
        assert (split.row_seq[split.starts] == split.row_seq[ends]).all()  # no window crosses a cut
    assert any(":" in n for n in dm.splits["train"].names)
    test = dm.splits["test"]
    tmid = dm.midpoints(test.y)
    core = np.hypot(*(tmid[:, :2] - center).T) < radius - dm.coverage_radius
    every_row = Estimates.of_split("labels", dm, test.y, ends=np.arange(len(test.y)))
    scores = score(every_row, dm)
    assert core.any() and scores["test/frac_uncovered"] >= core.mean()
    for bad in ({"center": [0.0], "radius": 5.0}, {"center": [0.0, 0.0], "radius": 0.0}, {"radius": 5.0}):
        with pytest.raises(ULocError, match="data.holdout_region"):
            make(root, holdout_region=bad)


def test_one_tag_ablation_dims(root):
    dm = make(root, tags="tag1")
    dm.setup("fit")
    assert (dm.input_dim, dm.output_dim) == (10, 3)
    seq = read_mcd_csv(root / "sim" / "slamprior" / "tr0_packed.csv")
    assert np.allclose(dm.splits["train"].x[:5], seq.ranges[:5, 1])
    dm2 = make(root, features="ranges+power")
    dm2.setup("fit")
    assert dm2.input_dim == 60


def test_label_source_switch(root):
    a, b = make(root, label_source="slamprior"), make(root, label_source="gndtruth")
    a.setup("fit")
    b.setup("fit")
    assert np.allclose(a.splits["train"].x, b.splits["train"].x)
    assert not np.allclose(a.splits["train"].y, b.splits["train"].y)


def test_missing_sequences(root):
    dm = make(root, train=["tr0", "absent"], on_missing="skip")
    dm.setup("fit")
    assert dm.splits["train"].names == ["tr0"]
    dm = make(root, train=["tr0", "absent"], optional=["absent"])
    dm.setup("fit")
    assert dm.splits["train"].names == ["tr0"]
    with pytest.raises(ULocError, match="absent.*not found"):
        make(root, train=["tr0", "absent"]).setup("fit")
    with pytest.raises(ULocError, match="no test sequences"):
        make(root, test=["absent"], optional=["absent"]).setup("fit")


def test_missing_root_message(tmp_path):
    with pytest.raises(ULocError) as info:
        make(tmp_path / "nowhere").setup("fit")
    msg = str(info.value)
    assert "nowhere" in msg and "ULOC_DATA_DIR" in msg and "data.root" in msg
    (tmp_path / "empty").mkdir()
    with pytest.raises(ULocError, match="no MCD data in"):
        make(tmp_path / "empty").setup("fit")


def test_test_split_needs_no_training_data(root):
    dm = make(root)
    dm.setup("fit")
    state = dm.scaler_state()
    other = make(root, train=["not_there"])
    other.set_scaler(state)
    other.setup("test")
    assert np.allclose(other.x_scaler.min, dm.x_scaler.min)
    assert len(other.splits["test"].starts) == len(dm.splits["test"].starts)


def test_batches_are_windows(root):
    dm = make(root, seq_len=6)
    dm.setup("fit")
    batch = next(iter(dm.test_dataloader()))
    split = dm.splits["test"]
    x = dm.x_scaler.transform(split.x)
    start = int(split.starts[0])
    assert batch["x"].shape[1:] == (6, 20)
    assert np.allclose(batch["x"][0].numpy(), x[start:start + 6])
    assert int(batch["end"][0]) == start + 5

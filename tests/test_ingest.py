"""Bag ingestion: synthetic bags (both message variants, bz2 chunks), a round trip from a
published packed CSV, and broken inputs."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from uloc.data.ingest import ingest
from uloc.data.readers import MCD_COLUMNS, read_mcd_csv
from uloc.errors import ULocError

NODE2 = """uint8 role
uint8 id
float32 dis
float32 fp_rssi
float32 rx_rssi
"""
FRAME3 = """{header}uint8 role
uint8 id
uint32 local_time
uint32 system_time
float32 voltage
nlink_parser/LinktrackNode2[] nodes
"""
MSGTYPE = "nlink_parser/msg/LinktrackNodeframe3"


def typestore(header: bool):
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    types = {}
    types.update(get_types_from_msg(NODE2, "nlink_parser/msg/LinktrackNode2"))
    types.update(get_types_from_msg(FRAME3.format(header="std_msgs/Header header\n" if header else ""), MSGTYPE))
    ts.register(types)
    return ts


def write_bag(path: Path, messages, header: bool = True, bz2: bool = False, extra_topic: bool = False):
    """messages: list of (t, tag, [(role, id, dis, fp, rx), ...])."""
    from rosbags.rosbag1 import Writer

    ts = typestore(header)
    Frame = ts.types[MSGTYPE]
    Node = ts.types["nlink_parser/msg/LinktrackNode2"]
    Header = ts.types["std_msgs/msg/Header"]
    Time = ts.types["builtin_interfaces/msg/Time"]
    writer = Writer(path)
    if bz2:
        writer.set_compression(Writer.CompressionFormat.BZ2)
    with writer:
        conns = {k: writer.add_connection(f"/ltp_tag{k}/nlnf3", MSGTYPE, typestore=ts) for k in (0, 1)}
        if extra_topic:
            other = writer.add_connection("/other", "std_msgs/msg/String", typestore=ts)
            writer.write(other, 1, ts.serialize_ros1(ts.types["std_msgs/msg/String"](data="x"), "std_msgs/msg/String"))
        for t, tag, nodes in messages:
            ns = int(round(t * 1e9))
            kw = {"header": Header(seq=0, stamp=Time(sec=ns // 10**9, nanosec=ns % 10**9), frame_id="")} if header else {}
            msg = Frame(**kw, role=2, id=tag, local_time=0, system_time=0, voltage=5.0,
                        nodes=[Node(role=r, id=i, dis=d, fp_rssi=f, rx_rssi=x) for r, i, d, f, x in nodes])
            # the bag record time is 3 ms after the stamp: a header-less bag is timed by it
            writer.write(conns[tag], ns + (0 if header else 3_000_000), ts.serialize_ros1(msg, MSGTYPE))
    return path


def write_poses(path: Path, t, p, q):
    rows = np.column_stack([np.arange(len(t)), t, p, q])
    np.savetxt(path, rows, delimiter=",", header="num,t,x,y,z,qx,qy,qz,qw", comments="", fmt="%.9f")
    return path


def f32(x):
    return float(np.float32(x))


@pytest.mark.parametrize("header,bz2", [(True, False), (False, False), (True, True)])
def test_synthetic_bag_cell_by_cell(tmp_path, header, bz2):
    t0 = 1700000000.0
    messages = [
        (t0 + 0.000, 0, [(1, 3, 12.25, -80.5, -78.0), (1, 7, 40.5, -90.0, -85.5), (2, 1, 5.0, -70, -70)]),
        (t0 + 0.010, 1, [(1, 3, 12.75, -81.0, -79.0)]),
        (t0 + 0.050, 0, [(1, 3, 12.5, -80.0, -77.5)]),
        (t0 + 0.058, 0, [(1, 3, 99.0, -99.0, -99.0)]),  # duplicate in the bin: farther from centre
        (t0 + 0.200, 1, [(1, 9, 7.0, -75.0, -74.0)]),  # after a gap
        (t0 + 0.250, 1, [(2, 4, 3.0, -60.0, -60.0)]),  # a tag node only: a row without ranges
        (t0 + 9.000, 0, [(1, 0, 1.0, -60.0, -60.0)]),  # outside the pose span
    ]
    bag = write_bag(tmp_path / "uwb.bag", messages, header=header, bz2=bz2)
    pt = np.array([t0 - 1, t0 + 1])
    poses = write_poses(tmp_path / "pose.csv", pt, np.array([[0.0, 0, 0], [10.0, 0, 0]]),
                        np.array([[0, 0, 0, 1.0], [0, 0, 0, 1.0]]))
    out = tmp_path / "out.csv"
    summary = ingest(bag, poses, out)
    lines = out.read_text().splitlines()
    assert lines[0] == "# " + ",".join(MCD_COLUMNS)
    got = np.array([[float(c) for c in ln.split(",")] for ln in lines[1:]])
    dt = 0.0 if header else 0.003
    expected_t = [t0 + dt, t0 + 0.050 + dt, t0 + 0.200 + dt]
    assert got.shape == (3, 67)
    np.testing.assert_allclose(got[:, 0], expected_t, rtol=0, atol=1e-6)
    seq = read_mcd_csv(out)
    x = 5.0 * (np.array(expected_t) - pt[0])  # body moves 10 m in 2 s
    np.testing.assert_allclose(seq.pos[:, 0, 0], x + 0.4, atol=1e-6)
    np.testing.assert_allclose(seq.pos[:, 1, 0], x - 0.4, atol=1e-6)
    want = np.zeros((3, 2, 10, 3))
    want[..., 0], want[..., 1:] = 0.0, -200.0
    want[0, 0, 3] = [f32(12.25), f32(-80.5), f32(-78.0)]
    want[0, 0, 7] = [f32(40.5), f32(-90.0), f32(-85.5)]
    want[0, 1, 3] = [f32(12.75), f32(-81.0), f32(-79.0)]
    want[1, 0, 3] = [f32(12.5), f32(-80.0), f32(-77.5)]
    want[2, 1, 9] = [f32(7.0), f32(-75.0), f32(-74.0)]
    np.testing.assert_array_equal(got[:, 7:].reshape(3, 2, 10, 3), want)
    assert summary.rows_written == 3 and summary.duplicates == 1
    assert summary.dropped_no_range == 1 and summary.dropped_outside_poses == 1
    assert summary.ignored_nodes == 2 and summary.ranges[(0, 3)] == 2


def test_round_trip_from_published_csv(tmp_path, real_root):
    src = read_mcd_csv(real_root / "mcd" / "gndtruth" / "ntu_day_02_packed.csv")
    n = 300
    t, pos, ranges, power = src.t[:n], src.pos[:n], src.ranges[:n], src.power[:n]
    messages = []
    for i in range(n):
        for k in (0, 1):
            nodes = [(1, a, float(ranges[i, k, a]), float(power[i, k, a, 0]), float(power[i, k, a, 1]))
                     for a in range(10) if ranges[i, k, a] > 0]
            if nodes:
                messages.append((t[i] + 0.001 * k, k, nodes))
    bag = write_bag(tmp_path / "rt.bag", messages, header=True, bz2=True)
    # a body pose per row: the tags' midpoint, heading along tag 1 -> tag 0 (levers +-0.4 m on x)
    mid = pos.mean(axis=1)
    d = pos[:, 0] - pos[:, 1]
    yaw = np.arctan2(d[:, 1], d[:, 0])
    pitch = -np.arcsin(np.clip(d[:, 2] / np.linalg.norm(d, axis=1), -1, 1))
    q = Rotation.from_euler("ZY", np.column_stack([yaw, pitch])).as_quat()
    poses = write_poses(tmp_path / "pose_inW.csv", t, mid, q)
    out = tmp_path / "rt.csv"
    ingest(bag, poses, out)
    back = read_mcd_csv(out)
    assert len(back) == n
    np.testing.assert_allclose(back.t, t, atol=1e-6)
    np.testing.assert_array_equal(back.ranges, ranges.astype(np.float32).astype(np.float64))
    np.testing.assert_array_equal(back.power, power.astype(np.float32).astype(np.float64))
    # the published tags are 0.80028 m apart, the default levers 0.80 m: each tag within 1.4e-4 m
    np.testing.assert_allclose(back.pos, pos, atol=2e-4)


def test_broken_bags(tmp_path):
    t0 = 1700000000.0
    good = write_bag(tmp_path / "good.bag", [(t0 + 0.05 * i, 0, [(1, 2, 10.0, -80, -80)]) for i in range(200)])
    poses = write_poses(tmp_path / "p.csv", np.array([t0 - 1, t0 + 20]), np.zeros((2, 3)),
                        np.array([[0, 0, 0, 1.0]] * 2))
    data = good.read_bytes()
    (tmp_path / "cut.bag").write_bytes(data[: len(data) // 2])
    with pytest.raises(ULocError, match=r"cut\.bag: cannot read it"):
        ingest(tmp_path / "cut.bag", poses, tmp_path / "o.csv")
    (tmp_path / "junk.bag").write_bytes(b"#ROSBAG V2.0\n" + bytes(range(256)) * 4)
    with pytest.raises(ULocError, match=r"junk\.bag: cannot read it"):
        ingest(tmp_path / "junk.bag", poses, tmp_path / "o.csv")
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    with Writer(tmp_path / "other.bag") as w:
        c = w.add_connection("/chatter", "std_msgs/msg/String", typestore=ts)
        w.write(c, 1, ts.serialize_ros1(ts.types["std_msgs/msg/String"](data="hi"), "std_msgs/msg/String"))
    with pytest.raises(ULocError, match=r"other\.bag: no UWB topics.*/chatter"):
        ingest(tmp_path / "other.bag", poses, tmp_path / "o.csv")
    with pytest.raises(ULocError, match="file not found"):
        ingest(tmp_path / "absent.bag", poses, tmp_path / "o.csv")
    (tmp_path / "bad_pose.csv").write_text("1,2,3\n4,5,6\n")
    with pytest.raises(ULocError, match="expected 8 columns"):
        ingest(good, tmp_path / "bad_pose.csv", tmp_path / "o.csv")


def test_cli_ingest(tmp_path):
    from conftest import run_cli_here

    t0 = 1700000000.0
    write_bag(tmp_path / "a.bag", [(t0 + 0.05 * i, i % 2, [(1, 4, 10.0 + i, -80, -80)]) for i in range(40)])  # read through the folder
    poses = write_poses(tmp_path / "p.csv", np.array([t0 - 1, t0 + 20]), np.zeros((2, 3)),
                        np.array([[0, 0, 0, 1.0]] * 2))
    res = run_cli_here(["ingest", f"bag={tmp_path}", f"poses={poses}", f"out={tmp_path / 'o.csv'}",
                   f"hydra.run.dir={tmp_path / 'run'}"], tmp_path)
    assert res.returncode == 0, res.stderr[-2000:]
    assert "rows written: 40" in res.stdout and "4: 20/20" in res.stdout
    assert len(read_mcd_csv(tmp_path / "o.csv")) == 40
    res = run_cli_here(["ingest", f"bag={tmp_path / 'nope.bag'}", f"poses={poses}", f"out={tmp_path / 'o2.csv'}",
                   f"hydra.run.dir={tmp_path / 'run2'}"], tmp_path)
    assert res.returncode != 0 and "Traceback" not in res.stderr
    assert [ln for ln in res.stderr.splitlines() if ln.startswith("uloc: error:")] == [
        f"uloc: error: bag={tmp_path / 'nope.bag'}: file not found"]
    help_text = run_cli_here(["ingest", "--help"], tmp_path).stdout
    for option in ("bag=", "poses=", "out=", "tag_topics", "anchor_ids", "anchor_roles", "bin_s", "levers.0"):
        assert option in help_text

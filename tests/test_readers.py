from __future__ import annotations

import numpy as np
import pytest

from uloc.data.readers import MCD_COLUMNS, read_mcd_csv, read_ronet_csv
from uloc.data.sim import write_sim_dataset
from uloc.errors import DataFormatError

HEADER = "# " + ",".join(MCD_COLUMNS) + "\n"


def good_row(t: float) -> list[str]:
    row = [f"{t:.4f}", "1", "2", "0.3", "1.8", "2", "0.3"]
    for _ in range(20):
        row += ["12.5", "-80", "-78"]
    return row


def write(path, lines: list[str], header: bool = True):
    path.write_text((HEADER if header else "") + "".join(lines))
    return path


def rows(n: int = 5) -> list[list[str]]:
    return [good_row(100.0 + 0.05 * i) for i in range(n)]


def as_lines(table) -> list[str]:
    return [",".join(r) + "\n" for r in table]


def test_reads_good_file(tmp_path):
    seq = read_mcd_csv(write(tmp_path / "x_packed.csv", as_lines(rows())))
    assert seq.name == "x"
    assert seq.ranges.shape == (5, 2, 10) and seq.pos.shape == (5, 2, 3) and seq.power.shape == (5, 2, 10, 2)
    assert np.allclose(seq.ranges, 12.5) and np.allclose(seq.power[..., 0], -80)
    assert np.allclose(seq.pos[:, 1], [1.8, 2, 0.3])


def test_sim_files_roundtrip(tmp_path):
    root = write_sim_dataset(tmp_path, {"s": 200}, seed=1)
    seq = read_mcd_csv(root / "sim" / "gndtruth" / "s_packed.csv")
    assert len(seq) > 150
    lever = np.linalg.norm(seq.pos[:, 0] - seq.pos[:, 1], axis=1)
    assert np.allclose(lever, 0.8, atol=1e-4)
    assert ((seq.ranges == 0) | (seq.ranges > 0)).all() and (seq.ranges > 0).any()


def _expect(path, *fragments):
    with pytest.raises(DataFormatError) as info:
        read_mcd_csv(path)
    message = str(info.value)
    assert str(path) in message
    for fragment in fragments:
        assert fragment in message, message
    assert "\n" not in message


def test_wrong_column_count(tmp_path):
    table = rows()
    table[2] = table[2][:-1]
    _expect(write(tmp_path / "a.csv", as_lines(table)), "line 4", "expected 67 columns, found 66")


def test_too_many_columns(tmp_path):
    table = rows()
    table[1] = table[1] + ["1.0"]
    _expect(write(tmp_path / "a.csv", as_lines(table)), "line 3", "found 68")


def test_text_in_numeric_cell(tmp_path):
    table = rows()
    table[3][8] = "abc"
    _expect(write(tmp_path / "a.csv", as_lines(table)), "line 5", "column 9", "not a number", "'abc'")


@pytest.mark.parametrize("bad", ["nan", "inf", "-inf", "NaN"])
def test_non_finite(tmp_path, bad):
    table = rows()
    table[1][7] = bad
    _expect(write(tmp_path / "a.csv", as_lines(table)), "line 3", "column 8", "non-finite")


def test_empty_cell(tmp_path):
    table = rows()
    table[0][5] = ""
    _expect(write(tmp_path / "a.csv", as_lines(table)), "line 2", "column 6", "not a number")


def test_decreasing_time(tmp_path):
    table = rows()
    table[3][0] = "100.0"
    _expect(write(tmp_path / "a.csv", as_lines(table)), "line 5", "decreasing")


def test_duplicate_time(tmp_path):
    table = rows()
    table[2][0] = table[1][0]
    _expect(write(tmp_path / "a.csv", as_lines(table)), "line 4", "duplicate")


def test_empty_file(tmp_path):
    path = tmp_path / "a.csv"
    path.write_text("")
    _expect(path, "empty file")


def test_header_only(tmp_path):
    _expect(write(tmp_path / "a.csv", []), "no data rows")


def test_missing_header(tmp_path):
    _expect(write(tmp_path / "a.csv", as_lines(rows()), header=False), "line 1", "header")


def test_binary_garbage(tmp_path):
    path = tmp_path / "a.csv"
    path.write_bytes(HEADER.encode() + bytes(range(256)) * 10)
    _expect(path, "binary")


def test_negative_range(tmp_path):
    table = rows()
    table[2][7 + 3] = "-4.0"
    _expect(write(tmp_path / "a.csv", as_lines(table)), "line 4", "negative range")


def test_missing_file(tmp_path):
    _expect(tmp_path / "nope.csv", "file not found")


def test_ronet_reader(tmp_path):
    path = tmp_path / "r.csv"
    path.write_text("1,2,3,4,5,6,7,8,0.5,-0.5\n1,2,3,4,5,6,7,8.5,0.6,-0.4\n")
    seq = read_ronet_csv(path)
    assert seq.ranges.shape == (2, 1, 8) and seq.pos.shape == (2, 1, 2)
    assert np.allclose(seq.pos[1, 0], [0.6, -0.4]) and np.allclose(np.diff(seq.t), 0.05)
    path.write_text("1,2,3,4,5,6,7,8,0.5\n")
    with pytest.raises(DataFormatError, match=r"r\.csv, line 1: expected 10 columns, found 9"):
        read_ronet_csv(path)


def test_uint32_error_code_is_no_range(tmp_path, caplog):
    path = tmp_path / "r.csv"
    path.write_text("1,2,3,4,4294967.295,6,7,8,0.5,-0.5\n1,2,3,4,5,6,7,8.5,0.6,-0.4\n")
    seq = read_ronet_csv(path)
    assert seq.ranges[0, 0, 4] == 0.0 and seq.ranges[1, 0, 4] == 5.0
    assert "error code" in caplog.text
    path.write_text("1,2,3,4,4294960.0,6,7,8,0.5,-0.5\n")
    with pytest.raises(DataFormatError, match="implausible range"):
        read_ronet_csv(path)

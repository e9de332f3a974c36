"""The bad-input corpus: every case exits non-zero with one line naming the file or option and
the problem, without a traceback (the CLI's ``main`` run in this process; test_fit runs the same
paths as real processes); property tests: the reader and the windowing raise nothing but the
project's own error type."""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
import pytest
from conftest import run_cli, run_cli_here
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from uloc.data.readers import MCD_COLUMNS, read_mcd_csv, read_ronet_csv
from uloc.data.sim import write_sim_dataset
from uloc.data.windows import make_windows
from uloc.errors import ULocError


@pytest.fixture(scope="module")
def clean_root(tmp_path_factory):
    return write_sim_dataset(tmp_path_factory.mktemp("root"), {"a": 300, "b": 200}, seed=4)


def corrupt(lines: list[str], case: str) -> tuple[list[str] | bytes, str]:
    """The file's new content and a fragment the error must contain."""
    body = list(lines)
    cells = body[5].split(",")
    if case == "columns":
        body[5] = ",".join(cells[:-2])
        return body, "line 6: expected 67 columns, found 65"
    if case == "text":
        cells[10] = "n/a"
        body[5] = ",".join(cells)
        return body, "line 6: column 11: not a number: 'n/a'"
    if case in ("nan", "inf"):
        cells[8] = case
        body[5] = ",".join(cells)
        return body, "non-finite"
    if case == "negative":
        idx = next(i for i in range(7, 67, 3) if float(cells[i]) > 0)
        cells[idx] = "-3.5"
        body[5] = ",".join(cells)
        return body, "line 6: negative range -3.5"
    if case == "duplicate_t":
        body[5] = ",".join([body[4].split(",")[0], *cells[1:]])
        return body, "line 6: time not strictly increasing (duplicate"
    if case == "decreasing_t":
        body[5] = ",".join([str(float(cells[0]) - 100), *cells[1:]])
        return body, "line 6: time not strictly increasing (decreasing"
    if case == "empty":
        return [], "empty file"
    if case == "binary":
        return bytes(np.random.default_rng(0).integers(0, 256, 5000, dtype=np.uint8)), "binary"
    if case == "huge_value":  # a range of 1e9 m (a "1 GB" number)
        idx = next(i for i in range(7, 67, 3) if float(cells[i]) > 0)
        cells[idx] = "1000000000.0"
        body[5] = ",".join(cells)
        return body, "line 6: implausible range 1e+09"
    raise AssertionError(case)


CASES = ["columns", "text", "nan", "inf", "negative", "duplicate_t", "decreasing_t", "empty", "binary", "huge_value"]


def run_uloc(verb, args, cwd, env_extra=None):
    return run_cli_here([verb, "logger=none", *args], cwd, env_extra)


def run_fit(args, cwd, env_extra=None):
    return run_uloc("fit", args, cwd, env_extra)


def one_error_line(res) -> str:
    assert res.returncode != 0
    assert "Traceback" not in res.stderr, res.stderr[-3000:]
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    errors = [ln for ln in lines if ln.startswith("uloc: error:")]
    assert len(errors) == 1, res.stderr[-3000:]
    return errors[0]


@pytest.mark.parametrize("case", CASES)
def test_corrupt_csv_case(tmp_path, clean_root, case):
    root = tmp_path / "root"
    import shutil

    shutil.copytree(clean_root, root)
    path = root / "sim" / "slamprior" / "a_packed.csv"
    content, fragment = corrupt(path.read_text().splitlines(), case)
    if isinstance(content, bytes):
        path.write_bytes(content)
    else:
        path.write_text("\n".join(content) + ("\n" if content else ""))
    res = run_fit(["data=mcd", "+data.subdir=sim", "data.train=[a]", "data.test=[b]", "data.optional=[]",
                   f"hydra.run.dir={tmp_path / 'run'}"], tmp_path, {"ULOC_DATA_DIR": str(root)})
    line = one_error_line(res)
    assert str(path) in line and fragment in line, line


@pytest.mark.parametrize("args,fragment", [
    (["model=nosuchmodel"], "model=nosuchmodel: unknown model option"),
    (["data=nosuchdata"], "data=nosuchdata: unknown data option"),
    (["data=sim", "trainer.max_epochs=many"], "trainer.max_epochs='many': expected int"),
    (["data=sim", "data.batch_size=1.5"], "data.batch_size=1.5: expected int"),
    (["data=sim", "data.tags=tag7"], "data.tags must be one of"),
    (["data=sim", "model.nonsense=3"], "nonsense"),
])
def test_bad_option(tmp_path, args, fragment):
    line = one_error_line(run_fit([*args, f"hydra.run.dir={tmp_path / 'run'}"], tmp_path))
    assert fragment in line, line


@pytest.mark.parametrize("args,fragment", [
    (["method=kalman"], "method=kalman: choose from go, multilateration"),
    (["go.outlier_gate=null"], "go.map_start needs go.outlier_gate"),
    (["go.init_gaps=spline"], "go.init_gaps=spline: choose hold or interpolate"),
    (["n_jobs=0"], "n_jobs=0: the number of processes for the test sequences"),
    (["n_jobs=two"], "n_jobs=two: the number of processes"),
])
def test_bad_baseline_option(tmp_path, args, fragment):
    line = one_error_line(run_uloc("baseline", ["data=sim", *args, f"hydra.run.dir={tmp_path / 'run'}"], tmp_path))
    assert fragment in line, line


def _bad_result_files(tmp_path: Path, case: str) -> tuple[list[str], str]:
    """aggregate's arguments for a bad ``files=`` case and a fragment the error must contain."""
    import json

    good = tmp_path / "r_seed0.json"
    good.write_text(json.dumps({"command": "fit seed=0", "metrics": {"test/rmse": 1.0}}))
    bad = tmp_path / "r_seed1.json"
    if case == "missing":
        return [f"files={tmp_path / 'nosuch.json'}"], f"{tmp_path / 'nosuch.json'}: no such result file"
    if case == "no_match":
        return [f"files={tmp_path}/zz*.json"], "no file matches"
    if case == "malformed":
        bad.write_text('{"metrics": {"test/rmse": 1.0')
        return [f"files={tmp_path}/r_seed*.json"], f"{bad}: not a result file (JSONDecodeError"
    if case == "no_metrics":
        bad.write_text(json.dumps([1, 2]))
        return [f"files={bad}"], f"{bad}: not a result file (no 'metrics' object)"
    if case == "text_metric":
        bad.write_text(json.dumps({"metrics": {"test/rmse": "1.0"}}))
        return [f"files={bad}"], f"{bad}: metric test/rmse is not a number"
    if case == "same_seed":
        bad = tmp_path / "other" / "r_seed0.json"
        bad.parent.mkdir()
        bad.write_text(json.dumps({"command": "fit seed=0", "metrics": {"test/rmse": 2.0}}))
        return [f"files=[{good},{bad}]"], f"{bad}: seed 0 of r is also {good}"
    if case == "seed_disagrees":
        bad.write_text(json.dumps({"command": "fit seed=3", "metrics": {"test/rmse": 2.0}}))
        return [f"files={bad}"], f"{bad}: the seed differs between its command (3) and its name (1)"
    if case == "filter":
        return [f"files={good}", "model_name=gru"], "model_name=gru: a filter of the store's runs"
    if case == "empty_list":
        return ["files=[]"], "files=[]: expected a path or glob"
    if case.startswith("merge"):
        other = tmp_path / "q_seed0.json"
        other.write_text(json.dumps({"command": "fit seed=0", "metrics": {"test/rmse": 2.0}}))
        if case == "merge_same_seed":  # seed 0 twice in one column
            return [f"files=[{good},{other}]", "merge={rq: [r, q]}"], f"{other}: seed 0 of rq is also {good}"
        if case == "merge_absent":
            return [f"files={good}", "merge={rq: [r, zz]}"], "merge names zz, but no result file of that group"
        if case == "merge_not_a_list":
            return [f"files={good}", "merge={rq: r}"], "merge={rq: r}: expected a name and a list"
        if case == "merge_twice":
            return [f"files=[{good},{other}]", "merge={a: [r], b: [r, q]}"], "group r is merged into both a and b"
        if case == "merge_no_files":
            return ["merge={rq: [r, q]}"], "merge=: joins groups of result files, so it needs files="
    raise AssertionError(case)


@pytest.mark.parametrize("case", ["missing", "no_match", "malformed", "no_metrics", "text_metric", "same_seed",
                                  "seed_disagrees", "filter", "empty_list", "merge_same_seed", "merge_absent",
                                  "merge_not_a_list", "merge_twice", "merge_no_files"])
def test_bad_result_files(tmp_path, case):
    args, fragment = _bad_result_files(tmp_path, case)
    line = one_error_line(run_cli_here(["aggregate", *args, f"hydra.run.dir={tmp_path / 'agg'}"], tmp_path))
    assert fragment in line, line


def test_sequence_named_but_absent(tmp_path, clean_root):
    line = one_error_line(run_fit(["data=mcd", "+data.subdir=sim", "data.train=[a,zzz]", "data.test=[b]",
                                   f"hydra.run.dir={tmp_path / 'run'}"], tmp_path, {"ULOC_DATA_DIR": str(clean_root)}))
    assert "data.train: sequence(s) zzz not found" in line


def test_debug_flag_shows_traceback(tmp_path):
    res = run_cli(["fit", "data=mcd", "logger=none", f"hydra.run.dir={tmp_path / 'run'}"], tmp_path,
                  {"ULOC_DEBUG": "1", "ULOC_DATA_DIR": str(tmp_path / "absent")})
    assert res.returncode != 0 and "Traceback" in res.stderr


# -- property tests ---------------------------------------------------------------------------

HEADER = "# " + ",".join(MCD_COLUMNS) + "\n"
cell = st.one_of(st.floats(allow_nan=True, allow_infinity=True).map(repr),
                 st.integers(-10**12, 10**12).map(str), st.text(max_size=6), st.just(""))


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(rows=st.lists(st.lists(cell, min_size=60, max_size=70), max_size=6), header=st.booleans())
def test_mcd_reader_raises_only_its_own_error(rows, header):
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "x_packed.csv"
        path.write_text((HEADER if header else "") + "".join(",".join(r) + "\n" for r in rows))
        try:
            seq = read_mcd_csv(path)
        except ULocError as exc:
            assert str(path) in str(exc)
        else:
            assert np.isfinite(seq.ranges).all() and (np.diff(seq.t) > 0).all()


@settings(max_examples=150, deadline=None)
@given(data=st.binary(max_size=600))
def test_readers_on_random_bytes(data):
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "x.csv"
        path.write_bytes(data)
        for reader in (read_mcd_csv, read_ronet_csv):
            try:
                reader(path)
            except ULocError:
                pass


@settings(max_examples=150, deadline=None)
@given(t=st.lists(st.floats(allow_nan=True, allow_infinity=True), max_size=40),
       seq_len=st.integers(-3, 30), min_anchors=st.integers(-2, 5))
def test_windowing_raises_only_its_own_error(t, seq_len, min_anchors):
    heard = np.arange(len(t)) % 3
    try:
        out = make_windows(np.asarray(t, dtype=float), heard, seq_len, min_anchors)
    except ULocError:
        return
    assert out.dtype == np.int64 and (out >= 0).all() and (out <= max(len(t) - seq_len, 0)).all()

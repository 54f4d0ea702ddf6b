"""Trace files (harness.recording): format, exact values, reproducible bytes, partial files."""
from __future__ import annotations

import math
import struct
from pathlib import Path

import numpy as np
import pytest

from harness.errors import RecordingError
from harness.naming import partial_path
from harness.recording import (CsvTraceWriter, MemoryTrace, Stop, format_value, read_trace,
                               read_trace_info)
from harness.runner import run_scenario
from harness.scenarios import load_scenario


@pytest.fixture(scope="module")
def cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("fmu_cache_rec")


def test_values_round_trip_exactly(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    bits = rng.integers(0, 2**63 - 1, size=2000, dtype=np.int64)
    xs = [struct.unpack("<d", struct.pack("<q", int(b)))[0] for b in bits]
    xs = [x for x in xs if math.isfinite(x)]
    xs += [0.0, -0.0, 5e-324, 1.7976931348623157e308, 0.1, 1 / 3, float("nan"),
           float("inf"), -float("inf")]
    w = CsvTraceWriter(tmp_path / "x.csv")
    w.begin(["time", "x", "n"])
    for i, x in enumerate(xs):
        w.write([i * 1e-3, x, i * 7 - 3])
    w.close()
    back = read_trace(tmp_path / "x.csv")
    assert list(back) == ["time", "x", "n"]
    got = back["x"]
    for a, b in zip(xs, got):
        assert (math.isnan(a) and math.isnan(b)) or struct.pack("<d", a) == struct.pack("<d", b)
    assert np.array_equal(back["n"], np.arange(len(xs)) * 7 - 3)
    assert format_value(3) == "3" and format_value(0.1) == "0.1"


def test_header_is_quoted_with_time_first(tmp_path: Path) -> None:
    w = CsvTraceWriter(tmp_path / "h.csv")
    w.begin(["time", "plant.theta[1]", 'odd"name'])
    w.write([0.0, 1.5, 2])
    w.close()
    lines = (tmp_path / "h.csv").read_text().split("\n")
    # a comment line with the package versions first, then the quoted header
    assert lines[0].startswith("# versions: numpy ") and "pythonfmu" in lines[0]
    assert lines[1] == '"time","plant.theta[1]","odd""name"'
    assert lines[2] == "0.0,1.5,2" and lines[3] == ""
    assert list(read_trace(tmp_path / "h.csv")) == ["time", "plant.theta[1]", 'odd"name']
    with pytest.raises(RecordingError, match="first column must be 'time'"):
        CsvTraceWriter(tmp_path / "bad.csv").begin(["t", "x"])


def test_flushed_rows_survive_a_writer_that_never_closes(tmp_path: Path) -> None:
    path = tmp_path / "crash.csv"
    w = CsvTraceWriter(path, flush_every=10)
    w.begin(["time", "x"])
    for k in range(25):
        w.write([k * 1e-3, float(k)])
    # no close: what a killed process leaves (the last 5 rows are still buffered), under
    # the partial name, and no file under the final one
    assert not path.exists() and w.partial == tmp_path / "crash.partial.csv"
    back, partial = read_trace_info(w.partial)
    assert len(back["time"]) == 20 and np.array_equal(back["x"], np.arange(20))
    assert "partial trace: no end marker" in partial
    w.close()
    assert not w.partial.exists()
    back, partial = read_trace_info(path)
    assert len(back["time"]) == 25 and partial == ""


def test_a_stopped_trace_is_marked_and_keeps_its_rows(tmp_path: Path) -> None:
    path = tmp_path / "stopped.csv"
    path.write_text('"time","x"\n0.0,9.0\n')        # an older complete trace: kept
    w = CsvTraceWriter(path, flush_every=1000)
    w.begin(["time", "x"])
    for k in range(7):
        w.write([k * 1e-3, float(k)])
    w.close(Stop(6, 0.006, 100, "controller FMU failed:\n  it said so"))
    assert path.read_text() == '"time","x"\n0.0,9.0\n' and w.partial == partial_path(path)
    lines = w.partial.read_text().split("\n")
    assert lines[-2] == ("# partial trace: stopped at step 6 of 100 (t = 0.006 s), last row "
                         "t = 0.006 s: controller FMU failed: it said so") and lines[-1] == ""
    back, partial = read_trace_info(w.partial)
    assert np.array_equal(back["x"], np.arange(7.0))
    assert partial == ("partial trace: stopped at step 6 of 100 (t = 0.006 s), last row "
                       "t = 0.006 s: controller FMU failed: it said so")
    assert np.array_equal(read_trace(w.partial)["x"], back["x"])   # readable as a trace
    w2 = CsvTraceWriter(tmp_path / "init.csv")
    w2.begin(["time", "x"])
    w2.close(Stop(None, None, 100, "plant FMU failed during initialisation"))
    assert read_trace_info(w2.partial)[1].startswith(
        "partial trace: stopped during initialisation, before step 0, no rows: plant FMU failed")


def test_a_cut_last_line_is_dropped_other_damage_raises(tmp_path: Path) -> None:
    p = tmp_path / "cut.csv"
    p.write_text('"time","x"\n0.0,1.0\n0.001,2.0\n0.002,3')
    back, partial = read_trace_info(p)
    assert np.array_equal(back["x"], [1.0, 2.0]) and "the last line (4) is cut off" in partial
    p.write_text('"time","x"\n0.0,1.0\n0.001\n0.002,3.0\n')
    with pytest.raises(RecordingError, match="line 3"):
        read_trace(p)
    p.write_text('"time","x","x"\n0.0,1.0,2.0\n')
    with pytest.raises(RecordingError, match="duplicate"):
        read_trace(p)


def test_same_seed_gives_byte_identical_files(tmp_path: Path, cache: Path) -> None:
    scn = load_scenario("plant_multisine").with_overrides({"duration": 1.0})
    a = run_scenario(scn, tmp_path / "a.csv", progress=False, cache_dir=cache)
    b = run_scenario(scn, tmp_path / "b.csv", progress=False, cache_dir=cache)
    other = run_scenario(scn.with_overrides({"seed": 8}), tmp_path / "c.csv", progress=False,
                         cache_dir=cache)
    assert (tmp_path / "a.csv").read_bytes() == (tmp_path / "b.csv").read_bytes()
    assert (tmp_path / "a.csv").read_bytes() != (tmp_path / "c.csv").read_bytes()
    # the file holds exactly what the run computed (memory copy = file)
    back = read_trace(tmp_path / "a.csv")
    assert list(back) == list(a.traces)
    for name in back:
        assert np.array_equal(back[name], a.traces[name]), name
    assert a.result.rows == 1001 and other.result.rows == 1001 and b.csv_path is not None


def test_memory_trace_arrays() -> None:
    m = MemoryTrace()
    m.begin(["time", "a"])
    m.write([0.0, 1.0])
    m.write([0.5, 2.0])
    arr = m.arrays()
    assert np.array_equal(arr["time"], [0.0, 0.5]) and np.array_equal(arr["a"], [1.0, 2.0])

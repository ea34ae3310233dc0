"""The HDF5 run store: layout, provenance, streaming, statuses, kill -9 survival, bench state."""

from __future__ import annotations

import json
import math
import os
import random
import re
import shutil
import signal
import subprocess
import sys
import threading
from pathlib import Path

import h5py
import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from labctl import __version__
from labctl.core.benchstate import BenchState, emulated_bench_id, fpga_bench_id
from labctl.core.errors import InputError
from labctl.core.jsonable import to_jsonable
from labctl.core.store.hdf5 import SCHEMA_VERSION, check_units, py_value
from labctl.core.store.reader import entry_from_run, list_runs, open_run
from labctl.core.store.writer import RunAborted, RunStore
from tests.helpers.children import default_signals

ROOT = Path(__file__).resolve().parents[1]
WRITER = ROOT / "tests" / "helpers" / "kill_writer.py"
NAME_RE = re.compile(r"^\d{8}T\d{6}\.\d{3}Z-[a-z][a-z0-9_-]*-[0-9a-f]{6}\.h5$")


def _text(value: object) -> str:
    return value.decode() if isinstance(value, bytes) else str(value)


def _all_datasets(f: h5py.File) -> list[h5py.Dataset]:
    out: list[h5py.Dataset] = []

    def visit(group: h5py.Group) -> None:
        for key in group:
            if not isinstance(group.get(key, getlink=True), h5py.HardLink):
                continue
            obj = group[key]
            if isinstance(obj, h5py.Group):
                visit(obj)
            else:
                out.append(obj)

    visit(f)
    return out


@pytest.fixture
def store(tmp_path: Path) -> RunStore:
    return RunStore(tmp_path / "runs")


def _full_run(store: RunStore) -> Path:
    run = store.create("map", params={"k": 11, "gains": np.array([1.0, 0.8, 0.6]),
                                      "label": "énergie"},
                       bench={"name": "emu", "stator": {"r_in": 0.05}}, seed=42,
                       command_line=["labctl", "map", "--k", "11"], bench_id="emu-0123456789")
    phi2 = np.linspace(0, 2 * np.pi, 5)
    phi3 = np.linspace(0, 2 * np.pi, 7)
    twr = np.add.outer(np.sin(phi2), np.cos(phi3)) ** 2
    with run:
        s = run.stream("captures", {"u": "1", "twr": "1", "A_f": "m"}, signal="twr", axes=["u"])
        for i in range(4):
            s.append(u=i / 4, twr=i / 10, A_f=complex(i, -i) * 1e-6)
        run.write_nxdata("twr_map", signal=("twr", twr, "1"),
                         axes=[("phi2", phi2, "rad"), ("phi3", phi3, "rad")],
                         extra=[("amplitude", 2 * twr, "m")], default=True,
                         attrs={"normalisation": "physical"})
        run.set_results({"twr_min": 0.01, "minima": [[1.0, 2.0]], "fit": {"s": 0.3}},
                        key=["twr_min"])
    return run.path


# --------------------------------------------------------------------------------------------
# layout and provenance
# --------------------------------------------------------------------------------------------
def test_file_name_and_lazy_directory(tmp_path: Path) -> None:
    out = tmp_path / "a" / "runs"
    store = RunStore(out)
    assert not out.exists()  # created lazily
    names = set()
    for _ in range(30):
        run = store.create("scan")
        run.close()
        assert run.path.parent == out and NAME_RE.match(run.path.name), run.path.name
        assert ":" not in run.path.name
        names.add(run.path.name)
    assert len(names) == 30


def test_provenance_round_trip(store: RunStore) -> None:
    path = _full_run(store)
    rec = open_run(path)
    assert rec.status == "success" and rec.message == ""
    assert rec.procedure == "map"
    assert rec.params == {"k": 11, "gains": [1.0, 0.8, 0.6], "label": "énergie"}
    assert rec.bench == {"name": "emu", "stator": {"r_in": 0.05}}
    assert rec.bench_id == "emu-0123456789"
    assert rec.seed == 42
    assert rec.labctl_version == __version__
    assert rec.command_line == ["labctl", "map", "--k", "11"]
    assert rec.schema_version == SCHEMA_VERSION
    assert rec.h5py_version == h5py.version.version
    assert rec.hdf5_version == h5py.version.hdf5_version
    assert rec.start_utc is not None and rec.end_utc is not None
    assert rec.start_utc.tzinfo is not None and rec.end_utc >= rec.start_utc
    assert rec.duration == pytest.approx((rec.end_utc - rec.start_utc).total_seconds())
    assert rec.results["fit"] == {"s": 0.3} and rec.key_values() == {"twr_min": 0.01}
    assert rec.groups() == ["captures", "twr_map"] and rec.default == "twr_map"


def test_nexus_layout_and_units(store: RunStore) -> None:
    path = _full_run(store)
    with h5py.File(path, "r") as f:  # plain h5py, nothing from labctl
        assert _text(f.attrs["NX_class"]) == "NXroot" and _text(f.attrs["default"]) == "entry"
        e = f["entry"]
        assert _text(e.attrs["NX_class"]) == "NXentry"
        assert int(e.attrs["labctl_schema_version"]) == SCHEMA_VERSION
        g = e[_text(e.attrs["default"])]
        assert _text(g.attrs["NX_class"]) == "NXdata"
        assert _text(g.attrs["signal"]) == "twr"
        assert [_text(a) for a in g.attrs["axes"]] == ["phi2", "phi3"]
        assert int(g.attrs["phi2_indices"]) == 0 and int(g.attrs["phi3_indices"]) == 1
        assert [_text(a) for a in g.attrs["auxiliary_signals"]] == ["amplitude"]
        assert g["twr"].shape == (5, 7) and _text(g["phi3"].attrs["units"]) == "rad"
        assert _text(e["start_time"].asstr()[()]).endswith("+00:00")
        assert json.loads(e["parameters/json"].asstr()[()])["k"] == {"value": 11, "units": "1"}
        assert int(e["parameters"].attrs["k"]) == 11
        assert float(e["results"].attrs["fit.s"]) == 0.3
        assert _text(e["program_name"].attrs["configuration"]) == "labctl map --k 11"
        datasets = _all_datasets(f)
        numeric = [d for d in datasets if d.dtype.kind in "biufc"]
        text = [d for d in datasets if d.dtype.kind not in "biufc"]
        assert numeric and text
        for d in numeric:  # every numeric dataset carries SI units
            assert "units" in d.attrs, d.name
            check_units(_text(d.attrs["units"]), d.name)
        assert all(d.dtype.kind == "S" for d in text)  # text: fixed-length strings only
        assert _text(e["duration"].attrs["units"]) == "s"


def test_stream_round_trip_and_types(store: RunStore) -> None:
    with store.create("sweep") as run:
        s = run.stream("captures", {"u": "1", "X": ("V", complex), "wave": "V", "ok": "1"})
        assert s.points == 0
        s.append(u=0.5, X=1 + 2j, wave=np.arange(4.0), ok=True)
        s.append_many({"u": [0.1, 0.2], "X": [1j, 2j], "wave": np.ones((2, 4)),
                       "ok": [False, True]})
        s.append_many(u=[], X=[], wave=np.empty((0, 4)), ok=[])  # no-op
        assert s.points == 3
        with pytest.raises(ValueError, match="missing columns"):
            s.append(u=1.0, X=0j, wave=np.zeros(4))
        with pytest.raises(ValueError, match="per-point shape"):
            s.append(u=1.0, X=0j, wave=np.zeros(5), ok=True)
        with pytest.raises(TypeError, match="complex"):
            s.append(u=1j, X=0j, wave=np.zeros(4), ok=True)
        assert s.points == 3  # refused points leave nothing behind
    rec = open_run(run.path)
    d = rec.data("captures")
    assert rec.points("captures") == 3
    np.testing.assert_array_equal(d["u"], [0.5, 0.1, 0.2])
    np.testing.assert_array_equal(d["X"], [1 + 2j, 1j, 2j])
    assert d["wave"].shape == (3, 4) and d["ok"].dtype == bool
    assert rec.units("captures") == {"u": "1", "X": "V", "wave": "V", "ok": "1"}
    assert rec.nxdata["captures"].signal == "u" and rec.nxdata["captures"].axes == ["."]


def test_write_nxdata_validation(store: RunStore) -> None:
    with store.create("map") as run:
        with pytest.raises(ValueError, match="does not fit"):
            run.write_nxdata("m", signal=("z", np.zeros((3, 4)), "1"),
                             axes=[("a", np.zeros(4), "rad")])
        with pytest.raises(ValueError, match="not SI.*'rad'"):
            run.write_nxdata("m", signal=("z", np.zeros(3), "deg"))
        with pytest.raises(ValueError, match="units"):
            run.write_nxdata("m", signal=("z", np.zeros(3), ""))
        with pytest.raises(ValueError, match="reserved"):
            run.write_nxdata("results", signal=("z", np.zeros(3), "1"))
        with pytest.raises(ValueError, match="repeat"):
            run.write_nxdata("m", signal=("z", np.zeros(3), "1"), axes=[("z", np.zeros(3), "1")])
        run.write_nxdata("m", signal=("z", np.zeros(3), "1"))
        with pytest.raises(ValueError, match="already has"):
            run.write_nxdata("m", signal=("z", np.zeros(3), "1"))
        run.write_nxdata("m", signal=("z", np.ones(3), "1"), overwrite=True)
        # a 2-D coordinate with the signal's full shape is allowed
        grid = np.zeros((2, 3))
        run.write_nxdata("g", signal=("z", grid, "1"), axes=[("x", grid, "m")])
    rec = open_run(run.path)
    np.testing.assert_array_equal(rec.data("m")["z"], np.ones(3))
    assert rec.default == "m" and not rec.notes
    with h5py.File(run.path) as f:
        assert list(f["entry/g"].attrs["x_indices"]) == [0, 1]


def test_big_arrays_compressed_and_exact(store: RunStore) -> None:
    rng = np.random.default_rng(1)
    z = rng.normal(size=(200, 300))
    with store.create("map") as run:
        run.write_nxdata("big", signal=("z", z, "1"))
    with h5py.File(run.path) as f:
        assert f["entry/big/z"].compression == "gzip"
    np.testing.assert_array_equal(open_run(run.path).data("big")["z"], z)


# --------------------------------------------------------------------------------------------
# statuses
# --------------------------------------------------------------------------------------------
def test_status_failed_keeps_message(store: RunStore) -> None:
    run = store.create("tune")
    with pytest.raises(ZeroDivisionError), run:
        run.stream("p", {"x": "1"}).append(x=1.0)
        raise ZeroDivisionError("gain went to zero")
    rec = open_run(run.path)
    assert rec.status == "failed" and rec.message == "ZeroDivisionError: gain went to zero"
    assert rec.points("p") == 1 and rec.end_utc is not None


def test_status_aborted_on_ctrl_c_and_labctl_error_failed(store: RunStore) -> None:
    run = store.create("scan")
    with pytest.raises(KeyboardInterrupt), run:
        raise KeyboardInterrupt
    assert open_run(run.path).status == "aborted"
    run = store.create("scan")
    with pytest.raises(InputError), run:
        raise InputError("bad --k", hint="use 11")
    rec = open_run(run.path)
    assert rec.status == "failed" and "bad --k" in rec.message and "use 11" in rec.message


def test_status_system_exit(store: RunStore) -> None:
    for code, expected in ((0, "success"), (130, "aborted"), (3, "failed")):
        run = store.create("scan")
        with pytest.raises(SystemExit), run:
            raise SystemExit(code)
        assert open_run(run.path).status == expected


def test_sigterm_handler_installed_only_inside_and_restored(store: RunStore) -> None:
    before = signal.getsignal(signal.SIGTERM)
    run = store.create("scan")
    with run:
        assert signal.getsignal(signal.SIGTERM) is not before
    assert signal.getsignal(signal.SIGTERM) is before
    assert issubclass(RunAborted, KeyboardInterrupt)


def test_close_twice_and_closed_run_refuses_writes(store: RunStore) -> None:
    run = store.create("scan")
    s = run.stream("p", {"x": "1"})
    run.close("aborted", "operator stop")
    run.close()  # no-op
    assert run.status == "aborted"
    with pytest.raises(RuntimeError, match="closed"):
        s.append(x=1.0)
    with pytest.raises(RuntimeError, match="closed"):
        run.set_results({})
    assert open_run(run.path).message == "operator stop"


def test_live_run_in_this_process_reads_running(store: RunStore) -> None:
    run = store.create("scan")
    s = run.stream("p", {"x": "m"})
    s.append(x=1.0)
    rec = open_run(run.path)
    assert rec.status == "running" and rec.points("p") == 1
    run.close()
    assert open_run(run.path).status == "success"


# --------------------------------------------------------------------------------------------
# results, links, files
# --------------------------------------------------------------------------------------------
def test_results_json_nan_complex_and_merge(store: RunStore) -> None:
    with store.create("map") as run:
        run.set_results({"twr": float("nan"), "A": 1 + 2j, "n": np.int64(3),
                         "arr": np.arange(3), "long": "x" * 5000})
        run.set_results({"extra": True}, merge=True)
    rec = open_run(run.path)
    assert rec.results == {"twr": None, "A": {"re": 1.0, "im": 2.0}, "n": 3, "arr": [0, 1, 2],
                           "long": "x" * 5000, "extra": True}
    with h5py.File(run.path) as f:
        attrs = f["entry/results"].attrs
        assert math.isnan(attrs["twr"]) and attrs["A"] == 1 + 2j and "long" not in attrs
    with store.create("map") as run2:
        with pytest.raises(TypeError, match="results"):
            run2.set_results({"bad": object()})


def test_key_results_default_skips_echoed_params(store: RunStore) -> None:
    with store.create("map", params={"k": 11, "line": {"s2": 0.3}}) as run:
        run.set_results({"procedure": "map", "k": 11, "line": {"s2": 0.3}, "note": "text",
                         "twr_min": 0.01, "a": 1, "b": 2, "c": 3})
        run.add_file(store.out_dir / "f.png", role="figure")
        run.add_file(store.out_dir / "f.png", role="figure-data")  # same file: one record
    rec = open_run(run.path)
    assert rec.key_values() == {"twr_min": 0.01, "a": 1, "b": 2, "c": 3}
    assert [(f.role, f.path.name) for f in rec.files] == [("figure-data", "f.png")]


def test_links_relative_absolute_external_and_moved(tmp_path: Path) -> None:
    store = RunStore(tmp_path / "runs")
    with store.create("calibrate") as cal:
        cal.set_results({"c2": 0.5})
    run = store.create("sweep", links={"calibration": cal.path})
    with run:
        run.link("plant_model", tmp_path / "nowhere.h5")  # a missing target is still recorded
        run.add_file(tmp_path / "runs" / "fig.png", role="figure")
    rec = open_run(run.path)
    assert rec.links["calibration"] == cal.path and rec.links["calibration"].exists()
    assert rec.files[0].role == "figure" and rec.files[0].path.name == "fig.png"
    with h5py.File(run.path) as f:  # viewers can follow the external link
        assert _text(f["entry/links/calibration"].attrs["procedure"]) == "calibrate"
    moved = tmp_path / "moved"
    shutil.copytree(tmp_path / "runs", moved)
    shutil.rmtree(tmp_path / "runs")
    rec = open_run(moved / run.path.name)
    assert rec.links["calibration"] == moved / cal.path.name  # relative path still works


# --------------------------------------------------------------------------------------------
# reading bad files
# --------------------------------------------------------------------------------------------
def test_open_run_errors_name_the_path(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="not found") as exc:
        open_run(tmp_path / "missing.h5")
    assert str(tmp_path / "missing.h5") in str(exc.value)
    (tmp_path / "text.h5").write_text("not hdf5")
    with pytest.raises(InputError, match="not an HDF5 file"):
        open_run(tmp_path / "text.h5")
    with pytest.raises(InputError, match="directory"):
        open_run(tmp_path)
    with h5py.File(tmp_path / "foreign.h5", "w") as f:
        f["x"] = 1
    with pytest.raises(InputError, match="not a labctl run"):
        open_run(tmp_path / "foreign.h5")


def test_list_runs_sorted_and_never_crashes(tmp_path: Path) -> None:
    store = RunStore(tmp_path)
    paths = []
    for proc in ("resonance", "calibrate", "sweep"):
        with store.create(proc) as run:
            pass
        paths.append(run.path)
    (tmp_path / "19990101T000000.000Z-junk-000000.h5").write_bytes(b"\x00" * 100)
    (tmp_path / "empty.h5").write_bytes(b"")
    with h5py.File(tmp_path / "foreign.h5", "w") as f:
        f["x"] = 1
    # truncated copy of a real run: HDF5 cannot open it
    data = paths[0].read_bytes()
    (tmp_path / "99999999T000000.000Z-cut-000000.h5").write_bytes(data[: len(data) // 3])
    (tmp_path / "notes.txt").write_text("ignored")
    recs = list_runs(tmp_path)
    assert len(recs) == 7
    good = [r for r in recs if r.status == "success"]
    assert [r.procedure for r in good] == ["resonance", "calibrate", "sweep"]
    bad = {r.path.name: r for r in recs if r.status == "unreadable"}
    assert len(bad) == 4 and all(r.message for r in bad.values())
    assert "not a labctl run" in bad["foreign.h5"].message
    assert recs[0].path.name.startswith("19990101T")  # sorted by the time in the name
    with pytest.raises(InputError, match="not found"):
        list_runs(tmp_path / "nope")


def test_store_refuses_unusable_out(tmp_path: Path) -> None:
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(InputError, match="not a directory"):
        RunStore(f)
    with pytest.raises(InputError, match="cannot create"):
        RunStore(f / "sub").create("scan")
    with pytest.raises(ValueError, match="procedure name"):
        RunStore(tmp_path).create("Bad Name")
    with pytest.raises(TypeError, match="params"):
        RunStore(tmp_path / "r").create("scan", params={"x": object()})
    assert not (tmp_path / "r").exists() or not list((tmp_path / "r").glob("*.h5"))


# --------------------------------------------------------------------------------------------
# kill -9 and SIGTERM, in a subprocess
# --------------------------------------------------------------------------------------------
def _writer(out: Path, *args: str) -> tuple[subprocess.Popen, Path]:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, str(WRITER), str(out), *args], env=env,
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                            preexec_fn=default_signals)
    first = proc.stdout.readline().split()
    assert first and first[0] == "path", first
    return proc, Path(first[1])


def _check_killed(path: Path, n: int) -> None:
    with h5py.File(path, "r") as f:  # plain h5py, default locking, no SWMR
        e = f["entry"]
        assert _text(e.attrs["status"]) == "running"
        assert "end_time" not in e
        if n:
            assert e["captures/u"].shape[0] >= n
    rec = open_run(path)
    assert rec.status == "incomplete" and "did not finish" in rec.message
    assert rec.end_utc is None and rec.procedure == "killtest" and rec.seed == 7
    assert rec.notes == []
    m = rec.points("captures")
    assert m >= n
    d = rec.data("captures")
    np.testing.assert_array_equal(d["u"], np.arange(m))
    np.testing.assert_array_equal(d["twr"], np.arange(m) / 2)
    np.testing.assert_array_equal(d["A_f"], np.arange(m) * (1 + 1j))
    if m:
        np.testing.assert_array_equal(d["vec"], np.arange(m)[:, None] + np.arange(3.0))


@pytest.mark.parametrize("mixed", [False, True])
def test_kill_9_at_random_moments_leaves_readable_file(tmp_path: Path, mixed: bool) -> None:
    rng = random.Random(20260509 + mixed)
    for trial in range(3):
        out = tmp_path / f"t{trial}"
        proc, path = _writer(out, *(["--mixed"] if mixed else []))
        n = rng.randint(0, 40)
        for _ in range(n):
            assert proc.stdout.readline().startswith("point")
        if rng.random() < 0.5:  # sometimes kill between lines, not right after one
            threading.Event().wait(rng.random() * 0.005)
        proc.kill()
        proc.wait(timeout=10)
        proc.stdout.close()
        proc.stdin.close()
        _check_killed(path, n)
        assert [r.status for r in list_runs(out)] == ["incomplete"]


def test_sigterm_marks_run_aborted(tmp_path: Path) -> None:
    proc, path = _writer(tmp_path, "--delay", "0.01")
    for _ in range(3):
        proc.stdout.readline()
    proc.send_signal(signal.SIGTERM)
    proc.wait(timeout=10)
    proc.stdout.close()
    proc.stdin.close()
    rec = open_run(path)
    assert rec.status == "aborted" and "SIGTERM" in rec.message
    assert rec.points("captures") >= 3 and rec.end_utc is not None


def test_live_run_in_other_process_reads_running_then_incomplete(tmp_path: Path) -> None:
    proc, path = _writer(tmp_path, "--hold")
    try:
        rec = open_run(path)
        assert rec.status == "running" and rec.procedure == "killtest"
        assert [r.status for r in list_runs(tmp_path)] == ["running"]
    finally:
        proc.kill()
        proc.wait(timeout=10)
        proc.stdout.close()
        proc.stdin.close()
    assert open_run(path).status == "incomplete"


# --------------------------------------------------------------------------------------------
# bench state
# --------------------------------------------------------------------------------------------
def test_bench_state_set_get_and_file(tmp_path: Path) -> None:
    state = BenchState(tmp_path, "emu-0123456789")
    assert state.get("calibration") is None and state.roles() == []
    src = tmp_path / "cal.h5"
    entry = state.set("calibration", {"c2": np.float64(0.52), "s": [0.3, 0.4]}, source=src)
    got = state.get("calibration")
    assert got == entry and got["c2"] == 0.52 and got["source"] == str(src)
    assert "time" in got and state.roles() == ["calibration"]
    data = json.loads(state.path.read_text())
    assert state.path == tmp_path / "bench-state" / "emu-0123456789.json"
    assert data["bench_id"] == "emu-0123456789" and data["entries"]["calibration"]["c2"] == 0.52
    assert not [p for p in state.path.parent.iterdir() if p.suffix == ".tmp"]
    with pytest.raises(ValueError, match="reserved"):
        state.set("calibration", {"source": "x"}, source=src)


def test_bench_state_errors(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="bench id"):
        BenchState(tmp_path, "../etc")
    state = BenchState(tmp_path, "abc")
    state.path.parent.mkdir(parents=True)
    state.path.write_text("{not json")
    with pytest.raises(InputError, match="not valid") as exc:
        state.get("calibration")
    assert str(state.path) in str(exc.value)


def test_bench_state_concurrent_writers_lose_nothing(tmp_path: Path) -> None:
    def writer(role: str) -> None:
        st_ = BenchState(tmp_path, "bench1")
        for i in range(15):
            st_.set(role, {"i": i}, source=tmp_path / f"{role}.h5")

    threads = [threading.Thread(target=writer, args=(r,)) for r in ("a", "b", "c")]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    state = BenchState(tmp_path, "bench1")
    assert {r: state.get(r)["i"] for r in "abc"} == {"a": 14, "b": 14, "c": 14}


def test_provide_updates_state_only_on_success_and_override(tmp_path: Path) -> None:
    store = RunStore(tmp_path)
    state = store.bench_state("emu-aaaa")
    failed = store.create("calibrate")
    with pytest.raises(RuntimeError), failed:
        failed.provide("calibration", {"c2": 9.0}, state)
        raise RuntimeError("capture timeout")
    assert state.get("calibration") is None  # a failed run never changes the bench state
    with store.create("calibrate") as cal:
        cal.provide("calibration", {"c2": 0.5}, state)
    assert state.get("calibration")["c2"] == 0.5
    assert Path(state.get("calibration")["source"]) == cal.path
    with store.create("calibrate") as cal2:
        cal2.provide("calibration", {"c2": 0.7}, state)
    # a later procedure reads the current value, or an explicit --calibration RUN
    with store.create("sweep") as sweep:
        assert sweep.use("calibration", state)["c2"] == 0.7
        assert sweep.use("calibration", state, override=cal.path)["c2"] == 0.5
        assert sweep.use("plant_model", state) is None
        with pytest.raises(InputError, match="no current plant_model"):
            sweep.use("plant_model", state, required=True)
        with pytest.raises(InputError, match="not 'success'"):
            sweep.use("calibration", state, override=failed.path)
        with pytest.raises(InputError, match="provides no 'controller'"):
            sweep.use("controller", state, override=cal.path)
    rec = open_run(sweep.path)
    assert rec.links["calibration"] == cal.path  # the last use() of the role wins
    assert open_run(cal.path).provides == {"calibration": {"c2": 0.5}}
    assert entry_from_run(cal2.path, "calibration")["source"] == str(cal2.path)


def test_bench_ids() -> None:
    a = emulated_bench_id({"gains": [1, 0.8, 0.6], "noise": {"sigma": 1e-3}}, seed=1)
    b = emulated_bench_id({"noise": {"sigma": 1e-3}, "gains": [1, 0.8, 0.6]}, seed=1)
    c = emulated_bench_id({"gains": [1, 0.8, 0.6], "noise": {"sigma": 1e-3}}, seed=2)
    assert a == b != c and re.fullmatch(r"emu-[0-9a-f]{10}", a)
    assert emulated_bench_id({"seed": 5}, 1) == emulated_bench_id({}, 1)  # seed argument wins
    assert fpga_bench_id(" SN 12/34 ") == "SN_12_34"
    with pytest.raises(InputError):
        fpga_bench_id("  ")


def test_emulated_bench_id_agrees_with_config() -> None:
    config = pytest.importorskip("labctl.core.config")
    params = {"seed": 3, "actuators": {"gains": [1.0, 0.8, 0.6]}}
    assert config.EmulatorSpec(params, params).bench_id == emulated_bench_id(params, 3)
    # the id names the section as written: filled-in defaults do not change it
    loaded = config.parse_bench("[emulator]\nseed = 3\n[emulator.actuators]\n"
                                "gains = [1.0, 0.8, 0.6]\n", "x.toml")
    assert loaded.emulator.bench_id == emulated_bench_id(params, 3)


# --------------------------------------------------------------------------------------------
# properties
# --------------------------------------------------------------------------------------------
_json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**53), 2**53)
    | st.floats(allow_nan=False, allow_infinity=False) | st.text(max_size=20),
    lambda inner: st.lists(inner, max_size=4)
    | st.dictionaries(st.text(min_size=1, max_size=8), inner, max_size=4),
    max_leaves=12,
)


_FIXTURE_OK = [HealthCheck.function_scoped_fixture]  # tmp_path is shared; files are removed


@settings(max_examples=25, deadline=None, suppress_health_check=_FIXTURE_OK)
@given(results=st.dictionaries(st.text(min_size=1, max_size=10), _json_values, max_size=6))
@example(results={"\x00": 0, "a\x00b": "x\x00y"})   # HDF5 names are C strings: JSON only
def test_results_round_trip_property(tmp_path: Path, results: dict) -> None:
    with RunStore(tmp_path).create("prop") as run:
        run.set_results(results)
    assert open_run(run.path).results == to_jsonable(results) == results
    run.path.unlink()


@settings(max_examples=15, deadline=None, suppress_health_check=_FIXTURE_OK)
@given(chunks=st.lists(st.integers(0, 40), min_size=1, max_size=5), seed=st.integers(0, 99))
def test_stream_append_many_equals_concatenation(tmp_path: Path, chunks: list[int],
                                                 seed: int) -> None:
    rng = np.random.default_rng(seed)
    blocks = [rng.normal(size=(m, 2)) for m in chunks]
    with RunStore(tmp_path).create("prop") as run:
        s = run.stream("p", {"x": "m", "y": "s"})
        for b in blocks:
            if len(b) == 1:
                s.append(x=b[0, 0], y=b[0, 1])
            else:
                s.append_many(x=b[:, 0], y=b[:, 1])
    want = np.concatenate(blocks)
    d = open_run(run.path).data("p")
    assert open_run(run.path).points("p") == len(want)
    np.testing.assert_array_equal(np.column_stack([d["x"], d["y"]]) if len(want)
                                  else np.empty((0, 2)), want)
    run.path.unlink()


def test_bench_time_is_the_device_clock_between_start_and_close(tmp_path: Path) -> None:
    """A run timed by the bench records the device-clock seconds from its start to its close
    (an emulator's differ from the wall clock's duration); a clock that fails at the close
    (a lost link) costs the bench time only, not the status; files without it read None."""

    ticks = iter([100.0, 103.25])
    store = RunStore(tmp_path)
    with store.create("sweep") as run:
        run.time_bench(lambda: next(ticks))
    rec = open_run(run.path)
    assert rec.status == "success" and rec.bench_time_s == pytest.approx(3.25)
    with h5py.File(run.path, "r") as f:
        assert py_value(f["entry/bench_time"].attrs["units"]) == "s"

    def lost() -> float:
        raise OSError("link lost")

    clocks = iter([5.0])
    with store.create("sweep") as run2:
        run2.time_bench(lambda: next(clocks) if clocks.__length_hint__() else lost())
    rec2 = open_run(run2.path)
    assert rec2.status == "success" and rec2.bench_time_s is None
    assert rec2.summary()["bench_time_s"] is None


def test_software_versions_are_the_installed_distributions() -> None:
    # found without importlib.metadata (its import costs every run file ~0.1 s), same answer
    import importlib.metadata
    import subprocess
    import sys

    from labctl.core.store.writer import distribution_version

    for name in ("scipy", "numpy", "h5py"):
        assert distribution_version(name) == importlib.metadata.version(name)
    assert distribution_version("no_such_package_here") == "not installed"
    code = ("import sys\nfrom labctl.core.store.writer import distribution_version\n"
            "v = distribution_version('scipy')\n"
            "print(v, 'scipy' in sys.modules, 'importlib.metadata' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.split()
    assert out == [importlib.metadata.version("scipy"), "False", "False"]

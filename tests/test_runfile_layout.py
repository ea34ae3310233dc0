"""The run-file layout script: two runs of a procedure agree; planted changes are found."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np

from labctl.core.store.writer import RunStore
from tests.helpers.runfile_layout import main

ROOT = Path(__file__).resolve().parents[1]


def small_procedure(out: Path, points: int, *, speed_units: str = "rad/s") -> Path:
    """A run like a procedure's: a stream of ``points`` rows (as many as time allowed), a
    complete NXdata group, results, a link and an attached file."""
    store = RunStore(out)
    with store.create("resonance") as cal:
        cal.provide("resonance", {"freq_hz": 28000.0})
    run = store.create("demo", params={"points": points}, bench={"name": "test"}, seed=points,
                       command_line=["labctl", "demo", str(out)])
    with run:
        s = run.stream("captures", {"u": "1", "speed": speed_units, "z": ("m", complex, (3,))},
                       signal="speed", axes=["u"])
        for i in range(points):
            s.append(u=i / 10, speed=0.5 * i, z=np.full(3, 1e-6j * i))
        f = np.linspace(27e3, 29e3, 11)
        run.write_nxdata("response", signal=("amplitude", np.abs(np.sin(f)), "m"),
                         axes=[("freq", f, "Hz")], default=True)
        run.set_results({"peak_Hz": 28000.0 + points, "note": f"{points} points"})
        run.use("resonance", None, override=cal.path)
        figure = out / f"{run.path.stem}-fig.png"
        figure.write_bytes(b"png")
        run.add_file(figure)
    return run.path


def test_two_runs_of_a_procedure_have_the_same_layout(tmp_path: Path, capsys) -> None:
    small_procedure(tmp_path / "before", points=5)
    small_procedure(tmp_path / "after", points=8)  # another length, time, id, seed, results
    assert main([str(tmp_path / "before"), str(tmp_path / "after")]) == 0
    out = capsys.readouterr().out
    assert "demo: " in out and "same layout" in out and "difference" not in out
    assert "/entry/captures/z: stream length 5 -> 8" in out  # said, but not a difference


def test_planted_differences_are_reported(tmp_path: Path, capsys) -> None:
    small_procedure(tmp_path / "before", points=5)
    path = small_procedure(tmp_path / "after", points=5, speed_units="1")
    with h5py.File(path, "a") as f:
        f["entry/response"].attrs["extra"] = 1.0
        del f["entry/response/freq"]
        f["entry/response/freq"] = np.zeros(12)
        f["entry/response/freq"].attrs["units"] = "Hz"
    assert main([str(tmp_path / "before"), str(tmp_path / "after")]) == 1
    out = capsys.readouterr().out
    assert "demo: " in out and "DIFFERENT" in out
    assert "difference: /entry/captures/speed: units 'rad/s' -> '1'" in out
    assert "difference: /entry/response: attributes only after: extra" in out
    assert "difference: /entry/response/freq: shape (11,) -> (12,)" in out
    assert "resonance: " in out and "resonance: DIFFERENT" not in out


def test_a_missing_procedure_is_a_difference_and_the_module_runs(tmp_path: Path) -> None:
    small_procedure(tmp_path / "before", points=3)
    (tmp_path / "after").mkdir()
    res = subprocess.run([sys.executable, "-m", "tests.helpers.runfile_layout",
                          str(tmp_path / "before"), str(tmp_path / "after")],
                         cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert res.returncode == 1
    assert "demo: DIFFERENT: a run only before" in res.stdout

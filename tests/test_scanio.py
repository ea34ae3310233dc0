"""labctl.core.scanio: the UFF / CSV adapter (pyuff kept behind it) and its refusal of bad files."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from labctl.core.errors import InputError
from labctl.core.scanio import (
    Node,
    ScanRecord,
    parse_unit,
    read_csv,
    read_scan,
    write_csv,
    write_uff,
)


def _nodes(n: int = 6, r: float = 0.06) -> list[Node]:
    th = 2 * np.pi * np.arange(n) / n
    return [Node(i + 1, r * math.cos(t), r * math.sin(t), 0.001 * i) for i, t in enumerate(th)]


@pytest.mark.parametrize(
    ("label", "spec", "quantity", "scale", "per"),
    [("m/s", 0, "velocity", 1.0, ""), ("mm/s", 0, "velocity", 1e-3, ""),
     ("um", 0, "displacement", 1e-6, ""), ("µm", 0, "displacement", 1e-6, ""),
     ("m/s^2", 0, "acceleration", 1.0, ""), ("m/s²", 0, "acceleration", 1.0, ""),
     ("m/s/V", 0, "velocity", 1.0, "V"), ("NONE", 11, "velocity", 1.0, ""),
     ("NONE", 8, "displacement", 1.0, ""), ("", 0, "unknown", 1.0, "")])
def test_parse_unit(label: str, spec: int, quantity: str, scale: float, per: str) -> None:
    u = parse_unit(label, spec)
    assert (u.quantity, u.per) == (quantity, per)
    assert u.scale == pytest.approx(scale)


@pytest.mark.parametrize("label", ["furlong/s", "m/s/s/s", "m/h"])
def test_parse_unit_refuses_unknown_labels(label: str) -> None:
    with pytest.raises(InputError, match="not understood|more than"):
        parse_unit(label)


@pytest.mark.parametrize(("node_dataset", "binary"), [(15, False), (2411, False), (2411, True)])
def test_uff_round_trip_time_and_frf(tmp_path: Path, node_dataset: int, binary: bool) -> None:
    nodes = _nodes()
    rng = np.random.default_rng(0)
    t = np.arange(64) * 2e-6  # 2e-6 s survives the 5-digit abscissa increment exactly
    recs = [ScanRecord(n.id, "time", t, rng.normal(size=t.size), parse_unit("mm/s"), "u=0.25",
                       0.25) for n in nodes]
    f = 28000.0 + 50.0 * np.arange(-8, 9)
    recs += [ScanRecord(n.id, "frf", f, rng.normal(size=f.size) + 1j * rng.normal(size=f.size),
                        parse_unit("m/s/V"), "u=-1", -1.0) for n in nodes]
    p = write_uff(tmp_path / "s.uff", nodes, recs, node_dataset=node_dataset, binary=binary)
    sf = read_scan(p)
    assert sf.format == "uff" and sf.node_source == str(node_dataset)
    assert sf.settings() == ["u=0.25", "u=-1"]
    tol = 2e-6 if node_dataset == 15 else 1e-15  # dataset 15 keeps 6 significant digits
    for n in nodes:
        got = sf.nodes[n.id]
        assert (got.x, got.y, got.z) == pytest.approx((n.x, n.y, n.z), rel=tol, abs=1e-12)
    assert len(sf.records) == len(recs)
    for a, b in zip(recs, sf.records, strict=True):
        assert (b.point, b.kind, b.setting, b.u) == (a.point, a.kind, a.setting, a.u)
        np.testing.assert_allclose(b.data, a.data, rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(b.abscissa, a.abscissa, rtol=1e-5)
        assert b.unit.key == a.unit.key


def test_uff_spectrum_kind_and_units_164(tmp_path: Path) -> None:
    """pyuff cannot write function type 12: the adapter patches record 6; dataset 164 in mm
    gives coordinates in metres on reading."""
    nodes = _nodes()
    f = np.arange(32) * 1000.0
    recs = [ScanRecord(n.id, "spectrum", f, np.exp(1j * np.arange(32.0)), parse_unit("m/s"))
            for n in nodes]
    p = write_uff(tmp_path / "s.uff", nodes, recs, units_164="mm", window="hann")
    assert "6.00000E+01" in p.read_text()  # written in mm
    sf = read_scan(p)
    assert {r.kind for r in sf.records} == {"spectrum"}
    assert {r.window for r in sf.records} == {"hann"}
    assert sf.nodes[1].x == pytest.approx(0.06, rel=1e-6)


def test_csv_round_trip_phasor_and_time(tmp_path: Path) -> None:
    nodes = _nodes()
    vals = [(n.id, complex(i, -2 * i), 0.1, 0.5) for i, n in enumerate(nodes)]
    p = write_csv(tmp_path / "a.csv", nodes, vals, units="um", freq_hz=28000.0)
    sf = read_scan(p)
    assert sf.format == "csv" and sf.meta["freq_hz"] == "28000"
    assert [r.kind for r in sf.records] == ["phasor"] * 6
    assert sf.records[3].data[0] == 3 - 6j and sf.records[3].sigma == 0.1
    assert sf.records[3].u == 0.5 and sf.records[0].unit.scale == 1e-6
    samples = [np.sin(np.arange(8) + i) for i in range(6)]
    vals = [(n.id, 0j, None, u) for n, u in zip(nodes, [0, 0, 0, 1, 1, 1], strict=True)]
    p = write_csv(tmp_path / "t.csv", nodes[:3] + nodes[:3],
                  [(1, 0j, None, 0.0), (2, 0j, None, 0.0), (3, 0j, None, 0.0),
                   (1, 0j, None, 1.0), (2, 0j, None, 1.0), (3, 0j, None, 1.0)],
                  units="m/s", time=(1e-6, samples))
    sf = read_scan(p)
    assert sf.settings() == ["u=0", "u=1"]
    np.testing.assert_allclose(sf.records[4].data, samples[4], rtol=1e-8)
    np.testing.assert_allclose(sf.records[4].abscissa, 1e-6 * np.arange(8))


# --- bad files: each names the file and, where it applies, the point -----------------------


def _time_uff(tmp_path: Path, name: str = "s.uff") -> Path:
    nodes = _nodes()
    t = np.arange(16) * 2e-6
    recs = [ScanRecord(n.id, "time", t, np.cos(3e5 * t + n.id), parse_unit("m/s")) for n in nodes]
    return write_uff(tmp_path / name, nodes, recs)


def test_truncated_uff_is_refused(tmp_path: Path) -> None:
    p = _time_uff(tmp_path)
    raw = p.read_bytes()
    p.write_bytes(raw[: int(len(raw) * 0.7)])
    with pytest.raises(InputError, match="truncated") as e:
        read_scan(p)
    assert str(p) in str(e.value)


def test_corrupt_uff_names_the_data_set(tmp_path: Path) -> None:
    p = _time_uff(tmp_path)
    text = p.read_text().splitlines(keepends=True)
    i = next(j for j, line in enumerate(text) if line.startswith("   ") and "e-0" in line
             and j > 20)
    text[i] = "   garbage here, not numbers at all" + " " * 45 + "\n"
    p.write_text("".join(text))
    with pytest.raises(InputError, match=r"corrupt|cannot be read") as e:
        read_scan(p)
    assert str(p) in str(e.value) and "data set" in str(e.value)


def test_nan_in_uff_names_the_point(tmp_path: Path) -> None:
    p = _time_uff(tmp_path)
    lines = p.read_text().splitlines(keepends=True)
    # Third data set (point 2): replace its first value by NaN.
    starts = [j for j, line in enumerate(lines) if line.startswith("    58")]
    j = starts[1] + 12
    lines[j] = f"{'nan':>20s}" + lines[j][20:]
    p.write_text("".join(lines))
    with pytest.raises(InputError, match="NaN") as e:
        read_scan(p)
    assert "point 2" in str(e.value) and str(p) in str(e.value)


def test_csv_bad_values_name_line_and_point(tmp_path: Path) -> None:
    p = tmp_path / "a.csv"
    p.write_text("# units: m\npoint,x,y,z,re,im\n1,0.06,0,0,1,0\n7,0.06,0.001,0,nan,0\n")
    with pytest.raises(InputError, match="point 7.*NaN"):
        read_csv(p)
    p.write_text("# units: m\npoint,x,re,im\n1,0.06,1,0\n")
    with pytest.raises(InputError, match="missing coordinates"):
        read_csv(p)
    p.write_text("# units: m\npoint,x,y,z,re,im\n1,0.06,0,0,1,0\n1,0.06,0,0,1,0\n")
    with pytest.raises(InputError, match="point 1 appears twice"):
        read_csv(p)
    p.write_text("# units: m\npoint,x,y,z,re,im\n1,0.06,0,0,1\n")
    with pytest.raises(InputError, match="line 3.*fields"):
        read_csv(p)


def test_missing_and_empty_files(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="no such scan file"):
        read_scan(tmp_path / "nope.uff")
    (tmp_path / "e.uff").write_text("")
    with pytest.raises(InputError, match="empty"):
        read_scan(tmp_path / "e.uff")


def test_tab_separated_ascii_export(tmp_path: Path) -> None:
    p = tmp_path / "a.txt"
    p.write_text("# units: mm\n# coord_units: mm\npoint\tx\ty\tz\tre\tim\n"
                 "1\t60\t0\t0\t1.5\t-2\n2\t0\t60\t0\t0.5\t0\n")
    sf = read_scan(p)
    assert sf.nodes[2].y == pytest.approx(0.06)
    assert sf.records[0].data[0] == 1.5 - 2j and sf.records[0].unit.scale == 1e-3

"""`labctl scan FILE...`, `labctl scan process FILE...` and `labctl scan synth`: JSON, run
files, figures, the documented example file, and bad input (exit 2, file/point named)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from labctl.cli.app import app
from labctl.core.scanio import Node, ScanRecord, parse_unit, write_uff
from labctl.core.store.reader import open_run

from .conftest import ROOT, run_labctl

runner = CliRunner()


def _invoke(*args: str) -> tuple[int, str, str]:
    r = runner.invoke(app, list(args))
    return r.exit_code, r.stdout, r.stderr


def _synth(tmp_path: Path, name: str, *args: str) -> dict:
    code, out, err = _invoke("scan", "synth", "-o", str(tmp_path / name), "--json", *args)
    assert code == 0, err
    return json.loads(out)


def test_synth_then_both_spellings_agree(tmp_path: Path) -> None:
    truth = _synth(tmp_path, "a.uff", "--u", "-1,0.5", "--noise", "0.01",
                   "--contamination", "10:0.03", "--radii", "0.06,0.07", "--points", "40")
    assert [t["u"] for t in truth["truth"]] == [-1.0, 0.5]
    f = str(tmp_path / "a.uff")
    out = str(tmp_path / "runs")
    # The plain spelling in a subprocess (as a user types it): stdout is the JSON only.
    res = run_labctl("scan", f, "--json", "--out", out, "--figure-format", "svg")
    assert res.returncode == 0, res.stderr
    a = json.loads(res.stdout)
    code, stdout, err = _invoke("scan", "process", f, "--json", "--out", out)
    assert code == 0, err
    b = json.loads(stdout)
    for sa, sb, t in zip(a["settings"], b["settings"], truth["truth"], strict=True):
        assert sa["u"] == sb["u"] == t["u"]
        assert sa["twr"] == pytest.approx(sb["twr"], rel=1e-12)
        for r in sa["radii"]:
            for key in ("k_dominant", "contamination_pct", "twr", "swr_inv", "direction"):
                assert key in r
            assert r["k_dominant"] == 11 and r["direction"] == t["direction"]
            assert abs(r["twr"] - t["twr"]) <= 4 * r["twr_sigma"] + r["twr_floor"]
            assert 2.0 < r["contamination_pct"] < 5.0
    assert len(a["model"]["comparison"]) == 2
    rec = open_run(a["run_file"])
    assert {"points", "spectra", "rings", "twr_u"} <= set(rec.groups())
    d = rec.data("points")
    assert d["W"].dtype.kind == "c" and d["W"].size == 2 * 2 * 37
    assert rec.units("spectra")["B"] == "m"
    figs = [Path(p) for p in a["figures"]]
    assert {p.suffix for p in figs} == {".svg", ".csv"} and all(p.exists() for p in figs)
    assert any("twr-u" in p.name for p in figs)


def test_several_files_with_u_in_file_order(tmp_path: Path) -> None:
    truth = _synth(tmp_path, "b.csv", "--u", "0.2,-0.7", "--kind", "phasor", "--split",
                   "--radii", "0.06", "--points", "36")
    files = truth["files"]
    assert [Path(p).name for p in files] == ["b-0.csv", "b-1.csv"]
    code, out, err = _invoke("scan", *files, "--u", "0.2,-0.7", "--json",
                             "--out", str(tmp_path / "runs"))
    assert code == 0, err
    s = json.loads(out)["settings"]
    assert [x["u"] for x in s] == [0.2, -0.7]
    assert [x["direction"] for x in s] == [t["direction"] for t in truth["truth"]]


def test_example_file_in_docs_recovers_its_planted_truth(tmp_path: Path) -> None:
    ex = ROOT / "docs" / "examples" / "scan-example.csv"
    m = re.search(r"planted truth u=(\S+) twr=(\S+) direction=(\S+)", ex.read_text())
    assert m, "the example states its planted truth"
    code, out, err = _invoke("scan", str(ex), "--json", "--out", str(tmp_path))
    assert code == 0, err
    s = json.loads(out)["settings"][0]
    assert s["u"] == float(m.group(1)) and s["direction"] == int(m.group(3))
    assert abs(s["twr"] - float(m.group(2))) <= 4 * s["twr_sigma"] + 0.01
    assert "docs/scan.md" in ex.read_text()
    assert (ROOT / "docs" / "scan.md").exists()


def _bad(tmp_path: Path, name: str, text: str | bytes) -> str:
    p = tmp_path / name
    p.write_bytes(text if isinstance(text, bytes) else text.encode())
    return str(p)


@pytest.mark.parametrize("case", ["auto", "truncated", "nan", "coords", "units", "annulus",
                                  "coverage", "u_count"])
def test_bad_input_exits_2_naming_file_and_point(tmp_path: Path, case: str) -> None:
    args: list[str] = []
    want = ""
    if case == "auto":
        t = _synth(tmp_path, "a.uff", "--kind", "auto", "--radii", "0.06", "--points", "30")
        f, want = t["files"][0], "point 1 holds an auto-spectrum"
    elif case == "truncated":
        t = _synth(tmp_path, "t.uff", "--radii", "0.06", "--points", "30")
        raw = Path(t["files"][0]).read_bytes()
        f, want = _bad(tmp_path, "t2.uff", raw[: len(raw) // 2]), "truncated"
    elif case == "nan":
        f = _bad(tmp_path, "n.csv", "# units: m\npoint,x,y,z,re,im\n1,0.06,0,0,1,0\n"
                 "2,0.06,0.01,0,NaN,1\n")
        want = "point 2"
    elif case == "coords":
        f = _bad(tmp_path, "c.csv", "# units: m\npoint,re,im\n1,1,0\n")
        want = "missing coordinates"
    elif case == "units":
        th = 2 * np.pi * np.arange(30) / 30
        nodes = [Node(i + 1, 0.06 * np.cos(a), 0.06 * np.sin(a), 0.0) for i, a in enumerate(th)]
        t = np.arange(64) * 2e-6
        recs = [ScanRecord(n.id, "time", t, np.cos(2 * np.pi * 28000 * t - 11 * a),
                           parse_unit("mm/s" if n.id == 9 else "m/s"))
                for n, a in zip(nodes, th, strict=True)]
        f = str(write_uff(tmp_path / "mixed.uff", nodes, recs))
        args, want = ["--freq", "28000"], "mixed units: point 1 is in m/s (velocity), point 9"
    elif case == "annulus":
        f = _bad(tmp_path, "o.csv", "# units: m\n# freq_Hz: 28000\npoint,x,y,z,re,im\n"
                 + "".join(f"{i},0.09,{i * 1e-3},0,1,0\n" for i in range(1, 4)))
        want = "off the annulus"
    elif case == "coverage":
        t = _synth(tmp_path, "h.csv", "--kind", "phasor", "--radii", "0.06", "--points", "40",
                   "--arc-deg", "180", "--dropped", "0")
        f, want = t["files"][0], "cannot be separated from k +- 1"
    else:
        t = _synth(tmp_path, "q.csv", "--kind", "phasor", "--radii", "0.06", "--points", "30")
        f, args, want = t["files"][0], ["--u", "0,1"], "--u has 2 value(s)"
    code, out, err = _invoke("scan", f, *args, "--out", str(tmp_path / "runs"))
    assert code == 2, (case, err)
    assert out == ""  # nothing on stdout
    assert want in err and Path(f).name in err, err
    assert "Traceback" not in err
    assert not (tmp_path / "runs").exists()  # refused before any run file is made


def test_bad_options_exit_2() -> None:
    for args, frag in ((["--centre", "1"], "--centre"), (["--freq", "-5"], "--freq"),
                       (["--window", "kaiser"], "--window"), (["--k", "12"], "k")):
        code, _, err = _invoke("scan", str(ROOT / "docs/examples/scan-example.csv"), *args)
        assert code == 2 and frag in err, (args, err)
    code, _, err = _invoke("scan", "synth", "-o", "x.uff", "--contamination", "10=0.1")
    assert code == 2 and "--contamination" in err


def test_group_help_shows_both_spellings() -> None:
    code, out, _ = _invoke("scan", "--help")
    assert code == 0 and "labctl scan FILE..." in out and "synth" in out
    code, out, _ = _invoke("scan", "process", "--help")
    assert code == 0 and "--theta0-deg" in out and "--centre" in out


def test_synth_and_scan_share_the_model_defaults_and_print_them(tmp_path: Path) -> None:
    """Issue 15: `scan synth` planted the bench's gains (1, 0.8, 0.6) while `scan` compared
    with gains 1,1,1 (model TWR 0 against a measured 0.144); the "all" row printed a
    direction without the "not significant" brackets the radii have."""
    truth = _synth(tmp_path, "m.uff", "--u", "-1,0,1", "--radii", "0.06,0.07", "--points",
                   "36")
    code, out, err = _invoke("scan", str(tmp_path / "m.uff"), "--out", str(tmp_path / "r"))
    assert code == 0, err
    assert "gains 1,0.8,0.6" in err and "phase lags" in err
    all_rows = [ln.split() for ln in err.splitlines() if re.match(r"\s*[+-]\d\s+all\b", ln)]
    assert [r[0] for r in all_rows] == ["-1", "+0", "+1"]
    assert all_rows[1][-1].startswith("(") and not all_rows[0][-1].startswith("(")
    code, out, err = _invoke("scan", str(tmp_path / "m.uff"), "--json", "--out",
                             str(tmp_path / "r"))
    model = json.loads(out)["model"]
    assert model["gains"] == truth["gains"] == [1.0, 0.8, 0.6]
    for row, t in zip(model["comparison"], truth["truth"], strict=True):
        assert row["twr_model"] == pytest.approx(t["twr"], abs=1e-6)
    code, out, err = _invoke("scan", "synth", "-o", str(tmp_path / "n.uff"))
    assert code == 0 and "planted model:" in err and "gains 1,0.8,0.6" in err, err


def test_the_fig11_surface_is_the_fit_through_the_scanned_points(tmp_path: Path) -> None:
    # the surface's Re W per radius band, read back from its CSV, passes through the scan's
    # own points (their Re W, stored in the run file) within the planted 1 % noise
    import csv

    truth = _synth(tmp_path, "s.csv", "--u", "-1,1", "--noise", "0.01")
    out = tmp_path / "runs"
    code, stdout, err = _invoke("scan", *truth["files"], "--json", "--out", str(out))
    assert code == 0, err
    data = json.loads(stdout)
    csv_file = next(Path(p) for p in data["figures"] if p.endswith("-surface.csv"))
    assert Path(str(csv_file)[:-4] + ".png").exists()
    rows = [r for r in csv.reader(ln for ln in csv_file.read_text().splitlines()
                                  if not ln.startswith("#"))][1:]
    table = np.array(rows, float)                       # setting, radius, theta, re_w
    pts = open_run(data["run_file"]).data("points")
    peak = np.max(np.abs(pts["W"]))
    checked = 0
    for setting in np.unique(table[:, 0]):
        for radius in np.unique(table[table[:, 0] == setting, 1]):
            band = table[(table[:, 0] == setting) & (table[:, 1] == radius)]
            mine = (pts["setting"] == setting) & (np.abs(pts["r"] - radius) < 1e-3)
            assert mine.sum() >= 8
            got = np.interp(pts["theta"][mine] % (2 * np.pi), band[:, 2], band[:, 3],
                            period=2 * np.pi)
            assert np.max(np.abs(got - pts["W"][mine].real)) < 0.05 * peak
            checked += 1
    assert checked >= 2

"""`labctl report`: one self-contained HTML page from run files (figures inline, numbers)."""

from __future__ import annotations

import base64
import json
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from labctl.core.store.writer import RunStore

from .conftest import run_labctl


def make_run(out, procedure, results, figure=True, key=None, bench_id="emu-test",
             bench=None, figure_name="fig"):
    run = RunStore(out).create(procedure, params={}, bench=bench or {}, bench_id=bench_id)
    with run:
        if figure:
            from labctl.cli import plots

            stem = run.path.with_name(run.path.stem + "-" + figure_name)
            for f in plots.curves(stem, "png", [0.0, 1.0], [([0.0, 1.0], "y")],
                                  xlabel="x", ylabel="y", title=procedure):
                run.add_file(f, role="figure" if f.suffix != ".csv" else "figure-data")
        run.set_results(results, key=key)
    return run.path


def tune_and_step(out, settling_s: float) -> tuple:
    """A tune run (with its comparison table) and a step test, each with a figure."""
    tune = make_run(out, "tune", {"compensation": "deadzone", "crossover_hz": 0.3,
                                  "comparison": [{"controller": "tune (measured)",
                                                  "overshoot_pct": 1.5,
                                                  "settling_time_s": 3.7}]},
                    key=["compensation", "crossover_hz"])
    step = make_run(out, "step-test", {"overshoot_pct": 4.25, "settling_time_s": settling_s},
                    key=["overshoot_pct", "settling_time_s"])
    return tune, step


def test_report_embeds_figures_and_numbers(tmp_path) -> None:
    tune, step = tune_and_step(tmp_path / "runs", float("nan"))
    page = tmp_path / "r.html"
    res = run_labctl("report", str(tune), str(step), "--output", str(page), "--json")
    assert res.returncode == 0, res.stderr
    data = json.loads(res.stdout)
    assert data["report"] == str(page)
    html = page.read_text()
    imgs = re.findall(r"src='data:image/png;base64,([A-Za-z0-9+/=]+)'", html)
    assert len(imgs) == 2
    assert base64.b64decode(imgs[0])[:8] == b"\x89PNG\r\n\x1a\n"     # real PNGs, inline
    assert "<code>overshoot_pct</code></th><td class='num value'>4.25</td>" in html
    assert "<td>n/a</td>" in html                                     # NaN shown as n/a
    assert "deadzone" in html and "tune (measured)" in html
    assert "src='runs/" not in html and "file:" not in html          # nothing external


def test_report_of_a_directory_takes_the_latest_of_each_procedure(tmp_path) -> None:
    out = tmp_path / "runs"
    make_run(out, "step-test", {"overshoot_pct": 9.0}, figure=False, key=["overshoot_pct"])
    make_run(out, "tune", {"crossover_hz": 0.2}, figure=False, key=["crossover_hz"])
    make_run(out, "step-test", {"overshoot_pct": 1.0}, figure=False, key=["overshoot_pct"])
    res = run_labctl("report", str(out), "--json")
    assert res.returncode == 0, res.stderr
    runs = json.loads(res.stdout)["runs"]
    assert [r["procedure"] for r in runs] == ["tune", "step-test"]   # session order
    assert runs[1]["rows"] == [["overshoot_pct", "1"]]


def test_report_of_nothing_usable_is_an_input_error(tmp_path) -> None:
    (tmp_path / "empty").mkdir()
    res = run_labctl("report", str(tmp_path / "empty"))
    assert res.returncode == 2 and "no successful run" in res.stderr
    res = run_labctl("report", str(tmp_path / "missing.h5"))
    assert res.returncode == 2


def test_report_embeds_only_files_inside_the_run_directory(tmp_path) -> None:
    """A run file naming ../secret.png or an absolute path does not carry it away (issue 14)."""
    from typer.testing import CliRunner

    from labctl.cli.app import app

    out = tmp_path / "runs"
    secret = tmp_path / "secret.png"
    secret.write_bytes(b"\x89PNG\r\n\x1a\nSECRET-BYTES")
    run = RunStore(out).create("map", params={}, bench={}, bench_id="emu-test")
    with run:
        run.add_file(secret, role="figure")                  # ../secret.png from the run
        run.add_file(out / ".." / "secret.png", role="figure")
        run.set_results({"x": 1.0})
    page = tmp_path / "r.html"
    res = CliRunner().invoke(app, ["report", str(run.path), "--output", str(page)])
    assert res.exit_code == 0, res.stderr
    html = page.read_text()
    assert base64.b64encode(secret.read_bytes()).decode() not in html
    assert "outside the run&#x27;s directory" in html or "outside the run's directory" in html


def test_report_page_structure_header_units_uncertainties_captions_warnings(tmp_path) -> None:
    """Issue 15: the page is the record of a session: a header with the bench id and the
    labctl version, every key number with units and +-, captions that say what a figure
    shows (not its file name), and a warning when runs come from two benches."""
    from html.parser import HTMLParser

    from labctl import __version__

    out = tmp_path / "runs"
    a = {"name": "bench A", "stator": {"k": 11}}
    sweep = make_run(out, "sweep", {"physical": {"c0_Nm": 3.1e-6, "c0_sigma_Nm": 7e-8,
                                                 "c1_Nms": 1.5e-5, "c1_sigma_Nms": 1.4e-7},
                                    "points": 15},
                     key=["physical.c0_Nm", "physical.c1_Nms", "points"], bench=a,
                     figure_name="speed-u")
    b = {"name": "bench B", "stator": {"k": 12}}
    res_ = make_run(out, "resonance", {"operating_hz": 28035.0, "split_hz": 20.0},
                    key=["operating_hz", "split_hz"], bench_id="emu-other", bench=b,
                    figure_name="response")
    page = tmp_path / "r.html"
    r = run_labctl("report", str(sweep), str(res_), "-o", str(page), "--json")
    assert r.returncode == 0, r.stderr
    assert "different benches" in r.stderr                       # said on the terminal too

    class Page(HTMLParser):
        def __init__(self) -> None:
            super().__init__()
            self.stack: list[tuple[str, dict]] = []
            self.rows: list[dict[str, str]] = []
            self.captions: list[str] = []
            self.warnings: list[str] = []
            self.header: dict[str, str] = {}
            self._cell: str | None = None
            self._text = ""

        def handle_starttag(self, tag, attrs) -> None:
            attrs = dict(attrs)
            if tag == "tr":
                self.stack.append(("tr", attrs))
                self._row: dict[str, str] = {}
            if tag in ("td", "th", "figcaption", "p"):
                self._cell, self._text = attrs.get("class") or tag, ""
                self._tag = tag

        def handle_data(self, data) -> None:
            if self._cell is not None:
                self._text += data

        def handle_endtag(self, tag) -> None:
            if tag in ("td", "th", "figcaption", "p") and self._cell is not None:
                if tag == "figcaption":
                    self.captions.append(self._text)
                elif tag == "p" and self._cell == "warning":
                    self.warnings.append(self._text)
                elif tag in ("td", "th"):
                    self._row[self._cell] = self._text
                self._cell = None
            if tag == "tr" and self.stack:
                _, attrs = self.stack.pop()
                if attrs.get("class") == "number":
                    self.rows.append(self._row)
                elif set(self._row) == {"th", "td"}:
                    self.header.setdefault(self._row["th"], self._row["td"])

    p = Page()
    p.feed(page.read_text())
    assert "emu-test" in p.header["bench id"] and "emu-other" in p.header["bench id"]
    assert p.header["labctl (this report)"] == __version__
    assert __version__ in p.header["labctl (runs)"] and "numpy" in p.header["software"]
    assert p.header["generated"][:4].isdigit()
    # every key number (summary and sections) has a value, units and a +- cell
    assert len(p.rows) == 2 * 5
    for row in p.rows:
        assert row["num value"] and row["units"] and row["num sigma"].startswith("\u00b1 ")
    c0 = [row for row in p.rows if "physical.c0_Nm" in row["th"]]
    assert c0 and all(row["units"] == "N m" and "7e-08" in row["num sigma"] for row in c0)
    hz = [row for row in p.rows if "operating_hz" in row["th"]]
    assert hz and all(row["units"] == "Hz" and "operating frequency" in row["th"] for row in hz)
    # captions say what is shown (and the paper figure), the file name only as a reference
    assert any("Steady rotor speed against u" in c and "Fig. 14" in c for c in p.captions)
    assert any(c.startswith("Resonance search") for c in p.captions)
    assert any("different benches" in w and "emu-other" in w for w in p.warnings)
    assert any("different bench files or configurations" in w for w in p.warnings)


CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


def _screenshot(page: Path, png: Path, tmp: Path) -> np.ndarray:
    """Render ``page`` in headless Chromium (1200 x 1600 viewport) and return its RGB pixels
    (floats in [0, 1])."""
    import matplotlib.image

    assert CHROMIUM is not None
    png.unlink(missing_ok=True)
    res = subprocess.run(
        [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
         f"--user-data-dir={tmp / 'chromium-profile'}", f"--screenshot={png}",
         "--window-size=1200,1600", page.resolve().as_uri()],
        capture_output=True, text=True, timeout=60)
    assert res.returncode == 0 and png.exists(), res.stderr[-2000:]
    pixels = matplotlib.image.imread(png)                # PNG: floats in [0, 1], RGB(A)
    assert pixels.shape[:2] == (1600, 1200)
    return pixels[..., :3]


@pytest.mark.skipif(CHROMIUM is None, reason="no chromium or chromium-browser on PATH (the "
                    "Debian package `chromium`); CI does not install it")
def test_report_renders_in_headless_chromium_not_blank(tmp_path) -> None:
    """Issue 15: the report as a browser shows it. Where Chromium is installed (it is not in
    CI's install: there this test skips), a page of three runs is rendered headless and the
    screenshot must not be blank: many distinct colours, a fair share of non-white pixels,
    and the figures' line colour (matplotlib's C0 blue), so the inline PNGs were decoded and
    drawn, not only the text. A blank page, an empty file or Chromium's "file not found"
    page fails (the blue is in no page without the figures)."""
    from typer.testing import CliRunner

    from labctl.cli.app import app

    out = tmp_path / "runs"
    runs = [make_run(out, "resonance", {"operating_hz": 28035.0, "split_hz": 20.0},
                     key=["operating_hz", "split_hz"], figure_name="response"),
            make_run(out, "sweep", {"physical": {"c0_Nm": 3.1e-6, "c0_sigma_Nm": 7e-8}},
                     key=["physical.c0_Nm"], figure_name="speed-u"),
            make_run(out, "step-test", {"overshoot_pct": 4.25, "settling_time_s": 3.1},
                     key=["overshoot_pct", "settling_time_s"], figure_name="step")]
    page = tmp_path / "report.html"
    res = CliRunner().invoke(app, ["report", *map(str, runs), "--output", str(page)])
    assert res.exit_code == 0, res.stderr

    rgb = _screenshot(page, tmp_path / "report.png", tmp_path)
    q = np.round(rgb * 255).astype(np.int32)
    colours = np.unique(q[..., 0] << 16 | q[..., 1] << 8 | q[..., 2])
    non_white = float((rgb.min(axis=-1) < 0.9).mean())
    c0_blue = np.array([0x1f, 0x77, 0xb4]) / 255
    blue = int((np.abs(rgb - c0_blue).max(axis=-1) < 0.08).sum())
    assert len(colours) >= 50, f"{len(colours)} distinct colours: a blank page?"
    assert 0.02 < non_white < 0.9, f"{non_white:.1%} non-white pixels"
    assert blue >= 200, f"{blue} pixels of the figures' line colour: figures not drawn?"

"""`labctl report --pdf`: the same record as the HTML page, as A4 pages."""

from __future__ import annotations

import json
import math
import re

from labctl.cli.reportpdf import LINES_PER_PAGE, text_lines

from .conftest import run_labctl
from .test_report import make_run, tune_and_step


def _pages(pdf: bytes) -> int:
    # matplotlib writes each page object uncompressed
    return len(re.findall(rb"/Type /Page\b", pdf))


def test_pdf_beside_the_page_with_every_number_and_one_page_per_figure(tmp_path) -> None:
    tune, step = tune_and_step(tmp_path / "runs", 2.5)
    page = tmp_path / "session.html"
    res = run_labctl("report", str(tune), str(step), "--output", str(page), "--pdf", "--json")
    assert res.returncode == 0, res.stderr
    data = json.loads(res.stdout)
    pdf = tmp_path / "session.pdf"
    assert data["pdf"] == str(pdf) and page.exists()
    raw = pdf.read_bytes()
    assert raw.startswith(b"%PDF")
    rows = text_lines(data["runs"], "t", list(data["header"].items()), data["warnings"])
    assert data["pdf_pages"] == _pages(raw) == math.ceil(len(rows) / LINES_PER_PAGE) + 2
    text = "\n".join(line for _, line in rows)
    # every key number, with its uncertainty column and units, and the comparison row
    assert re.search(r"step-test\s+overshoot\s+4\.25 \+- not estimated\s+%", text), text
    assert "tune (measured)" in text and "overshoot 1.5 %, settling 3.7 s" in text
    assert "bench id" in text and "labctl (this report)" in text


def test_an_unwritable_pdf_is_a_clear_error(tmp_path) -> None:
    out = tmp_path / "runs"
    run = make_run(out, "step-test", {"overshoot_pct": 1.0}, figure=False,
                   key=["overshoot_pct"])
    (tmp_path / "r.pdf").mkdir()                       # the PDF's name is taken by a folder
    res = run_labctl("report", str(run), "--output", str(tmp_path / "r.html"), "--pdf")
    assert res.returncode == 2 and "--pdf" in res.stderr and "cannot write it" in res.stderr
    assert "Traceback" not in res.stderr
    assert (tmp_path / "r.html").exists()             # the page written first stays


def test_a_fits_uncertainties_beside_its_fields_are_the_numbers_plus_minus() -> None:
    from labctl.cli.commands.report import sigma_of
    results = {"fit": {"pole_freq_hz": 3.7, "gain": 1.1, "zeros_above_poles": True,
                       "sigma": {"pole_freq_hz": 0.012, "gain": 0.003}},
               "physical": {"c0_Nm": 3e-6, "c0_sigma_Nm": 1.5e-7},
               "line": {"s2": 0.41, "c2": 1.12}, "line_sigma": {"s2": 3.4e-4}}
    assert sigma_of(results, "fit.pole_freq_hz") == 0.012
    assert sigma_of(results, "fit.gain") == 0.003
    assert sigma_of(results, "fit.zeros_above_poles") is None
    assert sigma_of(results, "physical.c0_Nm") == 1.5e-7
    assert sigma_of(results, "line.s2") == 3.4e-4 and sigma_of(results, "line.c2") is None

"""`labctl report`: one self-contained HTML page from run files (figures inline, numbers)."""

from __future__ import annotations

import base64
import json
import re

from labctl.core.store.writer import RunStore

from .conftest import run_labctl


def make_run(out, procedure, results, figure=True, key=None):
    run = RunStore(out).create(procedure, params={}, bench={}, bench_id="emu-test")
    with run:
        if figure:
            from labctl.cli import plots

            stem = run.path.with_name(run.path.stem + "-fig")
            for f in plots.curves(stem, "png", [0.0, 1.0], [([0.0, 1.0], "y")],
                                  xlabel="x", ylabel="y", title=procedure):
                run.add_file(f, role="figure" if f.suffix != ".csv" else "figure-data")
        run.set_results(results, key=key)
    return run.path


def test_report_embeds_figures_and_numbers(tmp_path) -> None:
    out = tmp_path / "runs"
    tune = make_run(out, "tune", {"compensation": "deadzone", "crossover_hz": 0.3,
                                  "comparison": [{"controller": "tune (measured)",
                                                  "overshoot_pct": 1.5,
                                                  "settling_time_s": 3.7}]},
                    key=["compensation", "crossover_hz"])
    step = make_run(out, "step-test", {"overshoot_pct": 4.25, "settling_time_s": float("nan")},
                    key=["overshoot_pct", "settling_time_s"])
    page = tmp_path / "r.html"
    res = run_labctl("report", str(tune), str(step), "--output", str(page), "--json")
    assert res.returncode == 0, res.stderr
    data = json.loads(res.stdout)
    assert data["report"] == str(page)
    html = page.read_text()
    imgs = re.findall(r"src='data:image/png;base64,([A-Za-z0-9+/=]+)'", html)
    assert len(imgs) == 2
    assert base64.b64decode(imgs[0])[:8] == b"\x89PNG\r\n\x1a\n"     # real PNGs, inline
    assert "<th>overshoot_pct</th><td>4.25</td>" in html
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

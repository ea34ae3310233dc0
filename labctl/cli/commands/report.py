"""``labctl report RUN...``: one self-contained HTML page of a bench session.

Figures are embedded as base64 PNG (data URIs: the page is one file that can be mailed),
key numbers go in tables. A directory stands for the latest successful run of each
procedure in it, in the order of a bench session.
"""

from __future__ import annotations

from pathlib import Path

import typer

from labctl.cli.commands.common import JSON_OPTION
from labctl.cli.commands.guard import guarded

#: the order of a bench session (unknown procedures follow, by start time)
SESSION_ORDER = ("resonance", "calibrate", "sweep", "tf", "tune", "step-test", "move")
#: the numbers shown per procedure (dotted paths into the results), beyond the key results
DETAILS = {
    "resonance": ("operating_hz",),
    "calibrate": ("line.s2", "line.c2", "line.s3", "line.c3"),
    "sweep": ("dead_zone_u", "physical.c0_Nm", "physical.c1_Nms", "physical.c2_Nms2"),
    "tf": ("fit.gain", "fit.pole_freq_hz", "fit.pole_damping", "fit.zero_freq_hz",
           "fit.zero_damping", "fit.real_pole_rad_s", "fit.rms_mag_db", "plant_stored"),
    "tune": ("compensation", "crossover_hz", "kp", "ki", "kd", "gain_margin_db",
             "phase_margin_deg"),
    "step-test": ("rise_time_s", "overshoot_pct", "settling_time_s",
                  "steady_state_error_counts", "peak_abs_u"),
}


def _lookup(results: dict, path: str):
    cur = results
    for part in path.split("."):
        if not isinstance(cur, dict) or part not in cur:
            return None
        cur = cur[part]
    return cur


def _value(v) -> str:
    import math

    if isinstance(v, float):
        return "n/a" if not math.isfinite(v) else f"{v:.5g}"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    if v is None:
        return "n/a"
    return str(v)


def select_runs(paths: list[Path]) -> list:
    """Run records for the arguments: files as given, a directory as the latest successful
    run of each procedure (session order).

    Raises
    ------
    InputError
        A path that is neither a run file nor a directory holding one.
    """
    from labctl.core.errors import InputError
    from labctl.core.store.reader import list_runs, open_run

    out = []
    for p in paths:
        if p.is_dir():
            latest: dict[str, object] = {}
            for rec in list_runs(p):
                if rec.status == "success" and rec.procedure:
                    latest[rec.procedure] = rec          # sorted by start: the last wins
            if not latest:
                raise InputError(f"{p} holds no successful run file",
                                 hint="`labctl runs list DIR` shows what is there")
            order = {name: i for i, name in enumerate(SESSION_ORDER)}
            out.extend(sorted(latest.values(), key=lambda r: (
                order.get(r.procedure, len(order)), r.start_utc)))
        else:
            out.append(open_run(p))
    return out


def run_section(rec) -> dict:
    """What the page shows of one run: title, table rows, figures (PNG paths)."""
    rows = []
    seen = set()
    for k, v in rec.key_values().items():
        rows.append((k, _value(v)))
        seen.add(k)
    for k in DETAILS.get(rec.procedure or "", ()):
        if k not in seen:
            v = _lookup(rec.results, k)
            if v is not None:
                rows.append((k, _value(v)))
    if rec.procedure == "calibrate":
        rows.extend(calibrate_rows(rec.results))
    from labctl.core.paths import inside

    # a run file is data: only figures in its own directory are read into the page (it
    # could name any .png or .svg, absolute or ../, and the page would carry it away)
    run_dir = Path(rec.path).parent
    figures = [a.path for a in rec.files if a.role == "figure"]
    return {"name": rec.name, "procedure": rec.procedure, "status": rec.status,
            "start": rec.start_utc.isoformat() if rec.start_utc else None,
            "rows": rows, "figures": [str(f) for f in figures if inside(f, run_dir)],
            "outside": [str(f) for f in figures if not inside(f, run_dir)],
            "comparison": rec.results.get("comparison") if rec.procedure == "tune" else None}


def calibrate_rows(results: dict) -> list[tuple[str, str]]:
    """A calibration's TWR at u = +-1: estimate and bound of the truth side by side, and the
    bound's dominant source; "no bound" for calibrations stored before bounds existed."""
    rows = []
    bound = results.get("twr_bound_at")
    terms = results.get("bound_terms") or {}
    for end in ("-1", "1"):
        est = _lookup(results, f"twr_at.{end}")
        if bound is None or bound.get(end) is None:
            why = _lookup(results, "bound.why_none")
            b = "no bound" + (f" ({why})" if why else "")
        else:
            b = f"{_value(bound[end])} (dominant: {terms.get(end, {}).get('dominant', '?')})"
        rows.append((f"TWR at u = {end}: estimate / bound", f"{_value(est)} / {b}"))
    return rows


def _png_data(path: Path) -> tuple[str, str] | None:
    """(mime, base64) of a figure: PNG as is, SVG as is; other formats are linked only."""
    import base64

    if not path.exists():
        return None
    kind = {".png": "image/png", ".svg": "image/svg+xml"}.get(path.suffix.lower())
    if kind is None:
        return None
    return kind, base64.b64encode(path.read_bytes()).decode("ascii")


def render_html(sections: list[dict], title: str) -> str:
    """The page: one section per run, a table of numbers and the figures inline."""
    from html import escape

    parts = [f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>{escape(title)}"
             "</title><style>body{font-family:sans-serif;max-width:60em;margin:auto}"
             "table{border-collapse:collapse;margin:0.5em 0}td,th{border:1px solid #bbb;"
             "padding:2px 8px;text-align:left}img{max-width:100%}</style></head><body>",
             f"<h1>{escape(title)}</h1>"]
    for s in sections:
        parts.append(f"<h2>{escape(str(s['procedure']))}: {escape(s['name'])}</h2>")
        parts.append(f"<p>status {escape(s['status'])}, started {escape(str(s['start']))}</p>")
        parts.append("<table>" + "".join(f"<tr><th>{escape(k)}</th><td>{escape(v)}</td></tr>"
                                         for k, v in s["rows"]) + "</table>")
        if s.get("comparison"):
            cols = ("controller", "overshoot_pct", "settling_time_s",
                    "steady_state_error_counts", "rise_time_s", "iae_rad_s")
            parts.append("<table><tr>" + "".join(f"<th>{c}</th>" for c in cols) + "</tr>"
                         + "".join("<tr>" + "".join(f"<td>{escape(_value(r.get(c)))}</td>"
                                                     for c in cols) + "</tr>"
                                   for r in s["comparison"]) + "</table>")
        for f in s["figures"]:
            data = _png_data(Path(f))
            if data:
                parts.append(f"<figure><img alt='{escape(Path(f).name)}' "
                             f"src='data:{data[0]};base64,{data[1]}'>"
                             f"<figcaption>{escape(Path(f).name)}</figcaption></figure>")
            else:
                parts.append(f"<p>figure: {escape(f)} (not embedded)</p>")
        for f in s.get("outside", ()):
            parts.append(f"<p>figure: {escape(f)} (not embedded: outside the run's "
                         "directory)</p>")
    parts.append("</body></html>")
    return "\n".join(parts)


def report_command(
    runs: list[Path] = typer.Argument(..., help="Run files, or directories (the latest "
                                      "successful run of each procedure in them)."),
    output: Path | None = typer.Option(None, "--output", "-o", help="HTML file to write "
                                       "(default: report-<time>.html next to the first run)."),
    json_out: bool = JSON_OPTION,
) -> None:
    """Assemble a session's figures and key numbers into one self-contained HTML page."""
    import datetime as dt

    from labctl.cli.console import emit_json, err
    from labctl.core.paths import write_text

    recs = select_runs(list(runs))
    sections = [run_section(r) for r in recs]
    stamp = dt.datetime.now(dt.timezone.utc).strftime("%Y%m%dT%H%M%SZ")
    target = output or Path(recs[0].path).parent / f"report-{stamp}.html"
    write_text("--output", target, render_html(sections, f"labctl session report ({stamp})"))
    summary = {"report": str(target), "runs": sections}
    if json_out:
        emit_json(summary)
        return
    for s in sections:
        nums = ", ".join(f"{k} {v}" for k, v in s["rows"][:5])
        err.print(f"[bold]{s['procedure']}[/bold] ({s['status']}): {nums}", soft_wrap=True)
        for f in s["figures"]:
            err.print(f"    figure: {f}")
    err.print(f"report: {target}")


def register(app: typer.Typer) -> None:
    app.command("report")(guarded(report_command))

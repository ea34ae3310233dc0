"""``labctl report RUN...``: one self-contained HTML page of a bench session.

Figures are embedded as base64 PNG (data URIs: the page is one file that can be mailed),
key numbers go in tables. A directory stands for the latest successful run of each
procedure in it, in the order of a bench session.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import typer

from labctl.cli.commands.common import JSON_OPTION
from labctl.cli.commands.guard import guarded

#: the order of a bench session (unknown procedures follow, by start time)
SESSION_ORDER = ("resonance", "calibrate", "calibrate-hold", "calibrate-refine", "sweep", "tf",
                 "tune", "step-test", "move")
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


#: readable names of result keys (dotted paths); others read as the key without its unit
LABELS = {
    "operating_hz": "operating frequency", "split_hz": "doublet split",
    "q_factors": "Q factors", "line.s2": "control line s2", "line.c2": "control line c2",
    "line.s3": "control line s3", "line.c3": "control line c3",
    "twr_at.-1": "TWR at u = -1", "twr_at.1": "TWR at u = +1",
    "max_twr_error": "largest |TWR - ideal| along the path", "drifted": "drifted",
    "dead_zone_u": "dead zone (u)", "physical.c0_Nm": "Coulomb friction c0",
    "physical.c1_Nms": "viscous friction c1", "physical.c2_Nms2": "quadratic friction c2",
    "points": "points", "fit.gain": "plant gain", "fit.pole_freq_hz": "torsional pole",
    "fit.pole_damping": "pole damping", "fit.zero_freq_hz": "torsional zero",
    "fit.zero_damping": "zero damping", "fit.real_pole_rad_s": "real pole",
    "fit.rms_mag_db": "RMS magnitude misfit", "plant_stored": "plant stored",
    "bias_speed_rad_s": "bias speed", "compensation": "friction compensation",
    "crossover_hz": "crossover", "gain_margin_db": "gain margin",
    "phase_margin_deg": "phase margin", "rise_time_s": "rise time",
    "overshoot_pct": "overshoot", "settling_time_s": "settling time",
    "steady_state_error_counts": "steady-state error", "final_error_counts": "final error",
    "peak_abs_u": "peak |u|", "passed": "criteria met", "final_rad": "final angle",
    "within": "within tolerance", "torque_at_plus1_Nm": "torque at SWR^-1 = +1",
    "max_error_estimate": "largest solver error estimate",
}
#: unit suffix of a result name -> units shown (SI as stored; counts and % as measured)
SUFFIX_UNITS = (
    ("_rad_s", "rad/s"), ("_nms2", "N m s^2"), ("_nms", "N m s"), ("_nm", "N m"),
    ("_hz", "Hz"), ("_rad", "rad"), ("_s", "s"), ("_m", "m"), ("_n", "N"),
    ("_pct", "%"), ("_deg", "deg"), ("_db", "dB"), ("_counts", "counts"), ("_u", "1"),
)
#: figure name (after the run's stem) -> caption, with the paper figure it reproduces
CAPTIONS = {
    "response": "Resonance search: ring response against drive frequency, doublet fit",
    "twr-u": "TWR and SWR^-1 along u on the control path (cf. Fig. 13)",
    "speed-u": "Steady rotor speed against u, dead zone and Eq. 29 fit (cf. Fig. 14)",
    "speed-swr": "Steady speed against SWR^-1 with the proxy fits (cf. Fig. 15)",
    "torque-speed": "Film torque against speed: Eq. 29 in physical units",
    "bode": "Plant frequency response u -> angle with the 4th-order fit (cf. Fig. 16)",
    "step": "Closed-loop position step response (cf. Fig. 17)",
    "twr-map": "TWR over the drive phases (phi2, phi3) (cf. Fig. 5; unequal forces Fig. 8)",
    "amplitude-map": "Wave amplitude over the drive phases (cf. Fig. 6; unequal forces "
                     "Fig. 8)",
    "surface": "Scanned vibration over the annulus, (theta, r) (cf. Fig. 11)",
    "circumference": "Scanned wave around the circumference per radius (cf. Fig. 11)",
    "complex-plane": "Scan points in the complex plane (cf. Fig. 12)",
    "twr-swr": "TWR and SWR^-1 along u (cf. Fig. 7a; unequal forces Fig. 9a)",
    "amplitude": "Wave amplitude along the path (cf. Fig. 7b; unequal forces Fig. 9b)",
    "torque-curve": "Squeeze-film torque against SWR^-1 (cf. Fig. 4)",
    "lift-curve": "Squeeze-film lift against gap, equilibrium with the rotor's weight",
}

#: numbers a run chose or counted rather than measured: no uncertainty to estimate
EXACT = {"tune": ("crossover_hz", "kp", "ki", "kd"), "sweep": ("points",),
         "calibrate": ("measurements",), "step-test": ("peak_abs_u",)}
#: numbers that describe a fit, not a measured quantity: they have no uncertainty
STATISTICS = {"tf": ("fit.rms_mag_db", "fit.rms_phase_deg", "fit.chi2_red")}
#: a result whose uncertainty statement is a one-sided bound of the truth stored beside it
BOUNDS = {"twr_at": ("twr_bound_at", ("bound.confidence", "confidence"))}


def label(key: str) -> str:
    """A result key as a reader names it."""
    if key in LABELS:
        return LABELS[key]
    last = key.rsplit(".", 1)[-1]
    for suffix, _ in SUFFIX_UNITS:
        if last.lower().endswith(suffix) and len(last) > len(suffix):
            last = last[: -len(suffix)]
            break
    head = key.rsplit(".", 1)[0] + " " if "." in key else ""
    return (head + last).replace("_", " ")


#: results whose units their name does not say
KEY_UNITS = {"line.s2": "pi rad", "line.c2": "pi rad", "line.s3": "pi rad",
             "line.c3": "pi rad", "kp": "1/rad", "ki": "1/(rad s)", "kd": "s/rad"}


def units_of(key: str, value) -> str:
    """Units of a result: its name's unit suffix, "1" for another number, "" for text."""
    if isinstance(value, bool) or not isinstance(value, (int, float, list, tuple)):
        return ""
    if key in KEY_UNITS:
        return KEY_UNITS[key]
    low = key.rsplit(".", 1)[-1].lower()
    for suffix, units in SUFFIX_UNITS:
        if low.endswith(suffix):
            return units
    return "1"


def sigma_of(results: dict, key: str):
    """The standard uncertainty stored next to a result (``c0_sigma_Nm`` for ``c0_Nm``,
    ``twr_sigma`` for ``twr``, ``x_sigma``, ``sigma.x`` beside a fit's ``x``,
    ``line_sigma.s2`` for ``line.s2``), or None when the run did not estimate one."""
    parent, _, last = key.rpartition(".")
    holder = _lookup(results, parent) if parent else results
    if not isinstance(holder, dict):
        return None
    candidates = [f"{last}_sigma", f"sigma_{last}"]
    for suffix, _ in SUFFIX_UNITS:
        if last.lower().endswith(suffix) and len(last) > len(suffix):
            stem, tail = last[: -len(suffix)], last[-len(suffix):]
            candidates += [f"{stem}_sigma{tail}", f"{stem}_sigma"]
    for c in candidates:
        v = holder.get(c)
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            return v
    # a fit's uncertainties as a dict beside its fields (tf: fit.sigma.pole_freq_hz), or
    # beside the dict that holds them (calibrate: line_sigma.s2 for line.s2)
    beside = _lookup(results, parent + "_sigma") if parent else None
    for sigmas in (holder.get("sigma"), beside):
        v = sigmas.get(last) if isinstance(sigmas, dict) else None
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            return v
    return None


def caption(run_path: str, figure: str, procedure: str) -> str:
    """A figure's caption: what it shows (and the paper figure), from its name."""
    stem, name = Path(run_path).stem, Path(figure).stem
    what = name[len(stem) + 1:] if name.startswith(stem + "-") else name
    return f"{CAPTIONS.get(what, what.replace('-', ' '))} ({procedure} run)"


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


def _number_rows(rec) -> list[dict]:
    """The run's key numbers: key, label, value, uncertainty, units. A scan's are the TWR
    of each setting (not the geometry its first results are)."""
    if rec.procedure == "scan":
        return [{"key": f"settings.{i}.twr",
                 "label": "TWR" + (f" at u = {st['u']:+g}" if st.get("u") is not None
                                   else f" of setting {i}"),
                 "value": _value(st.get("twr")), "sigma": st.get("twr_sigma"), "units": "1"}
                for i, st in enumerate(rec.results.get("settings") or [])]
    keys = list(rec.key_values())
    keys += [k for k in DETAILS.get(rec.procedure or "", ()) if k not in keys
             and _lookup(rec.results, k) is not None]
    rows = []
    for k in keys:
        v = _lookup(rec.results, k)
        rows.append({"key": k, "label": label(k), "value": _value(v),
                     "sigma": sigma_of(rec.results, k), "units": units_of(k, v),
                     "range": range_of(rec.results, k),
                     "resolution": resolution_of(rec.results, k),
                     "bound": bound_of(rec.results, k),
                     "exact": k in EXACT.get(rec.procedure or "", ()),
                     "statistic": k in STATISTICS.get(rec.procedure or "", ())})
    return rows


def _stem_tail(key: str) -> tuple[str, str] | None:
    """A result name split before its unit suffix (``rise_time``, ``_s``), or None."""
    for suffix, _ in SUFFIX_UNITS:
        if key.lower().endswith(suffix) and len(key) > len(suffix):
            return key[: -len(suffix)], key[-len(suffix):]
    return None


def range_of(results: dict, key: str) -> list | None:
    """The interval stored for a reading: ``final_error_range_counts`` for
    ``final_error_counts`` (what the quantised count allows), ``rise_time_range_s`` for
    ``rise_time_s``; None if there is none."""
    split = _stem_tail(key)
    if split is None:
        return None
    r = _lookup(results, f"{split[0]}_range{split[1]}")
    return r if isinstance(r, list) and len(r) == 2 else None


def resolution_of(results: dict, key: str) -> float | None:
    """The half-width a grid allows a reading (``dead_zone.resolution_u`` for
    ``dead_zone_u``: the edges lie within it), or None."""
    split = _stem_tail(key)
    if split is None:
        return None
    for name in (f"{split[0]}.resolution{split[1]}", f"{split[0]}_resolution{split[1]}"):
        v = _lookup(results, name)
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            return float(v)
    return None


def bound_of(results: dict, key: str) -> tuple[float, float | None] | None:
    """The stored bound of the truth for an estimate (``twr_bound_at.-1`` for
    ``twr_at.-1``) and its confidence, or None (older runs have no bound)."""
    parent, _, last = key.rpartition(".")
    if parent not in BOUNDS:
        return None
    where, confs = BOUNDS[parent]
    b = _lookup(results, f"{where}.{last}")
    if not isinstance(b, (int, float)) or isinstance(b, bool):
        return None
    c = next((v for v in (_lookup(results, x) for x in confs) if v is not None), None)
    return float(b), (float(c) if isinstance(c, (int, float)) else None)


def uncertainty_text(n: dict) -> str:
    """The +- column of a key number: its standard uncertainty; the interval the readings
    allow; a grid's resolution; the bound of the truth (one-sided); "exact" for chosen or
    counted values; "fit statistic"; "not estimated" for a measured number without any of
    these (older run files); "-" for text and flags."""
    if n.get("sigma") is not None:
        return _value(n["sigma"])
    if n.get("range") is not None:
        lo, hi = n["range"]
        top = "unbounded" if hi is None else _value(hi)
        return f"range {_value(lo)} to {top}"
    if n.get("resolution") is not None:
        edges = "edges " if n["value"].startswith("[") else ""
        return f"{edges}within {_value(n['resolution'])} (grid resolution)"
    if n.get("bound") is not None:
        b, conf = n["bound"]
        return f"true value <= {_value(b)}" + (f" ({conf:.0%} bound)" if conf else "")
    if n.get("exact"):
        return "exact"
    if n.get("statistic"):
        return "fit statistic"
    return "not estimated" if n["units"] else "-"


def run_section(rec) -> dict:
    """What the page shows of one run: title, table rows, figures (PNG paths)."""
    numbers = _number_rows(rec)
    if rec.procedure in ("calibrate", "calibrate-refine"):
        # the estimate and the bound of the truth side by side (a text row: the bound is
        # the uncertainty statement, not a +- of the estimate)
        numbers += [{"key": "twr_bound_at", "label": label, "value": value, "sigma": None,
                     "units": ""} for label, value in calibrate_rows(rec.results)]
    if rec.procedure in ("calibrate", "sweep") and (gap := gap_text(rec.results)):
        numbers.append({"key": "gap_at", "label": "levitation gap (film model)",
                        "value": gap, "sigma": None, "units": ""})
    rows = [(n["key"], n["value"]) for n in numbers]
    from labctl.core.paths import inside

    # a run file is data: only figures in its own directory are read into the page (it
    # could name any .png or .svg, absolute or ../, and the page would carry it away)
    run_dir = Path(rec.path).parent
    figures = [a.path for a in rec.files if a.role == "figure"]
    for n in numbers:
        n["uncertainty"] = uncertainty_text(n)
    inline = [str(f) for f in figures if inside(f, run_dir)]
    return {"name": rec.name, "procedure": rec.procedure, "status": rec.status,
            "start": rec.start_utc.isoformat() if rec.start_utc else None,
            "path": str(rec.path), "bench_id": rec.bench_id, "rows": rows,
            "numbers": numbers, "figures": inline,
            "captions": [caption(str(rec.path), f, str(rec.procedure)) for f in inline],
            "outside": [str(f) for f in figures if not inside(f, run_dir)],
            "comparison": rec.results.get("comparison") if rec.procedure == "tune" else None}


def session_header(recs: list, generated: str) -> list[tuple[str, str]]:
    """The page's header rows: bench(es), configuration, versions, FPGA, dates."""
    from labctl import __version__

    def joined(values) -> str:
        seen = list(dict.fromkeys(v for v in values if v))
        return "; ".join(seen) or "n/a"

    starts = [r.start_utc for r in recs if r.start_utc]
    ends = [r.end_utc or r.start_utc for r in recs if r.end_utc or r.start_utc]
    return [
        ("bench id", joined(r.bench_id for r in recs)),
        ("bench", joined(str(r.bench.get("name") or r.bench.get("source") or "")
                         for r in recs)),
        ("labctl (runs)", joined(r.labctl_version for r in recs)),
        ("labctl (this report)", __version__),
        ("software", joined(", ".join(f"{k} {v}" for k, v in r.software.items())
                            for r in recs)),
        ("FPGA", joined(" ".join(f"{k} {r.fpga[k]}" for k in ("model", "firmware", "protocol")
                                 if k in r.fpga) for r in recs)),
        ("runs", f"{len(recs)}, from {min(starts).isoformat() if starts else 'n/a'} to "
                 f"{max(ends).isoformat() if ends else 'n/a'} (UTC)"),
        ("generated", generated),
    ]


def mixed_warnings(recs: list) -> list[str]:
    """Warnings for a page that mixes benches or bench configurations: numbers from two
    benches side by side read as one session otherwise."""
    import json

    out = []
    ids: dict[str, list[str]] = {}
    for r in recs:
        ids.setdefault(r.bench_id or "unknown", []).append(r.path.name)
    if len(ids) > 1:
        out.append("these runs come from different benches: " + "; ".join(
            f"{b}: {', '.join(names)}" for b, names in ids.items()))
    confs: dict[str, list[str]] = {}
    for r in recs:
        if r.bench:  # the simulator's runs carry no bench description
            confs.setdefault(json.dumps(r.bench, sort_keys=True), []).append(r.path.name)
    if len(confs) > 1:
        out.append("these runs come from different bench files or configurations: "
                   + "; ".join(f"{', '.join(names)}" for names in confs.values())
                   + " (compare them with `labctl runs show`)")
    return out


def gap_text(results: dict) -> str | None:
    """The levitation gap of a calibration (at u = -1, 0, 1, with the range of the truth)
    or a sweep (its range along u); None for runs that store none."""
    from labctl.cli.gapmodel import gap_line

    return gap_line(results)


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


_STYLE = ("body{font-family:sans-serif;max-width:60em;margin:auto}"
          "table{border-collapse:collapse;margin:0.5em 0}td,th{border:1px solid #bbb;"
          "padding:2px 8px;text-align:left}td.num{text-align:right}img{max-width:100%}"
          ".warning{background:#fff3cd;border:1px solid #e0a800;padding:0.5em}"
          "code{color:#555;font-size:85%}")


def _numbers_table(rows: list[dict], with_procedure: bool = False) -> str:
    """Key numbers with their uncertainty and units (the raw key kept small)."""
    from html import escape

    head = (("<th>procedure</th>" if with_procedure else "")
            + "<th>quantity</th><th>value</th><th>&plusmn;</th><th>units</th>")
    body = []
    for n in rows:
        sig = n["uncertainty"]
        body.append("<tr class='number'>"
                    + (f"<td>{escape(str(n.get('procedure')))}</td>" if with_procedure else "")
                    + f"<th>{escape(n['label'])} <code>{escape(n['key'])}</code></th>"
                    f"<td class='num value'>{escape(n['value'])}</td>"
                    f"<td class='num sigma'>&plusmn; {escape(sig)}</td>"
                    f"<td class='units'>{escape(n['units'] or '-')}</td></tr>")
    return f"<table><tr>{head}</tr>" + "".join(body) + "</table>"


def _section_html(i: int, s: dict) -> list[str]:
    from html import escape

    parts = [f"<h2 id='run-{i}'>{escape(str(s['procedure']))}: {escape(s['name'])}</h2>",
             f"<p>status {escape(s['status'])}, started {escape(str(s['start']))}, bench "
             f"{escape(str(s.get('bench_id')))}</p>", _numbers_table(s["numbers"])]
    if s.get("comparison"):
        cols = ("controller", "overshoot_pct", "settling_time_s",
                "steady_state_error_counts", "rise_time_s", "iae_rad_s")
        parts.append("<table><tr>" + "".join(
            f"<th>{escape(label(c))} ({escape(units_of(c, 0.0))})</th>" if c != "controller"
            else "<th>controller</th>" for c in cols) + "</tr>"
            + "".join("<tr>" + "".join(f"<td>{escape(_value(r.get(c)))}</td>" for c in cols)
                      + "</tr>" for r in s["comparison"]) + "</table>")
    for f in s["figures"]:
        data = _png_data(Path(f))
        cap = caption(s["path"], f, str(s["procedure"]))
        if data:
            parts.append(f"<figure><img alt='{escape(cap)}' "
                         f"src='data:{data[0]};base64,{data[1]}'>"
                         f"<figcaption>{escape(cap)} <code>{escape(Path(f).name)}</code>"
                         "</figcaption></figure>")
        else:
            parts.append(f"<p>figure: {escape(cap)}: {escape(f)} (not embedded)</p>")
    for f in s.get("outside", ()):
        parts.append(f"<p>figure: {escape(f)} (not embedded: outside the run's directory)</p>")
    return parts


def render_html(sections: list[dict], title: str, header: list[tuple[str, str]] = (),
                warnings: list[str] = ()) -> str:
    """The page: header (bench, versions, dates), warnings, contents, a summary of every
    key number with units and uncertainty, then one section per run with its figures."""
    from html import escape

    parts = [f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>{escape(title)}"
             f"</title><style>{_STYLE}</style></head><body>", f"<h1>{escape(title)}</h1>"]
    if header:
        parts.append("<table class='header'>" + "".join(
            f"<tr><th>{escape(k)}</th><td>{escape(v)}</td></tr>" for k, v in header)
            + "</table>")
    parts += [f"<p class='warning'>warning: {escape(w)}</p>" for w in warnings]
    parts.append("<h2>Contents</h2><ol class='toc'>" + "".join(
        f"<li><a href='#run-{i}'>{escape(str(s['procedure']))}: {escape(s['name'])}</a></li>"
        for i, s in enumerate(sections)) + "</ol>")
    parts.append("<h2>Summary</h2>" + _numbers_table(
        [{**n, "procedure": s["procedure"]} for s in sections for n in s["numbers"]],
        with_procedure=True))
    for i, s in enumerate(sections):
        parts += _section_html(i, s)
    parts.append("</body></html>")
    return "\n".join(parts)


def report_command(
    runs: list[Path] = typer.Argument(..., help="Run files, or directories (the latest "
                                      "successful run of each procedure in them)."),
    output: Path | None = typer.Option(None, "--output", "-o", help="HTML file to write "
                                       "(default: report-<time>.html next to the first run)."),
    pdf: bool = typer.Option(False, "--pdf", help="Also write the report as a PDF (A4) beside "
                             "the HTML page, same name with .pdf."),
    json_out: bool = JSON_OPTION,
) -> None:
    """Assemble a session's figures and key numbers into one self-contained HTML page."""
    import datetime as dt

    from labctl.cli.console import emit_json, err, warn
    from labctl.core.paths import write_text

    recs = select_runs(list(runs))
    sections = [run_section(r) for r in recs]
    now = dt.datetime.now(dt.timezone.utc)
    stamp = now.strftime("%Y%m%dT%H%M%SZ")
    target = output or Path(recs[0].path).parent / f"report-{stamp}.html"
    header, warnings = session_header(recs, now.isoformat(timespec="seconds")), \
        mixed_warnings(recs)
    title = f"labctl session report ({stamp})"
    write_text("--output", target, render_html(sections, title, header, warnings))
    summary: dict[str, Any] = {"report": str(target), "runs": sections,
                               "header": dict(header), "warnings": warnings}
    if pdf:
        from labctl.cli.reportpdf import render_pdf
        from labctl.core.paths import write_error

        pdf_path = target.with_suffix(".pdf")
        summary["pdf"] = str(pdf_path)
        try:
            summary["pdf_pages"] = render_pdf(pdf_path, sections, title, header, warnings)
        except OSError as exc:
            raise write_error("--pdf", pdf_path, exc) from exc
    for w in warnings:
        warn(w)
    if json_out:
        emit_json(summary)
        return
    for s in sections:
        nums = ", ".join(f"{k} {v}" for k, v in s["rows"][:5])
        err.print(f"[bold]{s['procedure']}[/bold] ({s['status']}): {nums}", soft_wrap=True)
        for f in s["figures"]:
            err.print(f"    figure: {f}")
    err.print(f"report: {target}")
    if pdf:
        err.print(f"pdf: {summary['pdf']} ({summary['pdf_pages']} pages)")


def register(app: typer.Typer) -> None:
    app.command("report")(guarded(report_command))

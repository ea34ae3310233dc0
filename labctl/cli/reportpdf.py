"""The session report as a PDF (A4 pages): the same header, warnings, summary, sections and
figures as the HTML page, for a lab notebook or an e-mail. It draws the sections that
labctl/cli/commands/report.py assembles (numbers with their uncertainty text, figures with
their captions) and imports nothing of it.

Drawn with matplotlib's PdfPages: matplotlib is already the figures' dependency, and the
figures are its own PNGs; an HTML-to-PDF library would need a browser engine or a CSS
renderer for a page this plain. Text is set in a monospaced font so the tables line up.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

A4 = (8.27, 11.69)      # inches
LINES_PER_PAGE = 62
_TOP, _LEFT, _STEP = 0.95, 0.06, 0.0145   # figure fractions


def number_line(n: dict, with_procedure: bool = False) -> str:
    """One key number as a text row: quantity, value +- uncertainty, units (the section's
    ``numbers`` as the report's ``run_section`` makes them)."""
    proc = f"{str(n.get('procedure')):11.11s} " if with_procedure else ""
    return f"{proc}{n['label'][:38]:38s} {n['value'][:16]:>16s} +- " \
           f"{n['uncertainty'][:16]:16s} {n['units'] or '-'}"


def text_lines(sections: Sequence[dict], title: str, header: Sequence[tuple[str, str]],
               warnings: Sequence[str]) -> list[tuple[str, str]]:
    """The report's text as (style, line) rows, style one of title, head, warn, text."""
    rows: list[tuple[str, str]] = [("title", title), ("text", "")]
    rows += [("text", f"{k:22s} {v}") for k, v in header]
    rows += [("warn", f"warning: {w}") for w in warnings]
    rows += [("text", ""), ("head", "Summary"),
             ("text", f"{'procedure':11s} {'quantity':38s} {'value':>16s}    "
                      f"{'+-':16s} units")]
    rows += [("text", number_line({**n, "procedure": s["procedure"]}, True))
             for s in sections for n in s["numbers"]]
    for s in sections:
        rows += [("text", ""), ("head", f"{s['procedure']}: {s['name']}"),
                 ("text", f"status {s['status']}, started {s['start']}, bench "
                          f"{s.get('bench_id')}")]
        rows += [("text", number_line(n)) for n in s["numbers"]]
        for r in s.get("comparison") or ():
            rows.append(("text", f"  {str(r.get('controller')):24s} overshoot "
                                 f"{_num(r.get('overshoot_pct'))} %, settling "
                                 f"{_num(r.get('settling_time_s'))} s, error "
                                 f"{_num(r.get('steady_state_error_counts'))} counts"))
    return rows


def _num(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.5g}" if math.isfinite(v) else "n/a"
    return "n/a" if v is None else str(v)


def render_pdf(path: Path, sections: Sequence[dict], title: str,
               header: Sequence[tuple[str, str]] = (), warnings: Sequence[str] = ()) -> int:
    """Write the report to ``path``; returns the number of pages.

    Text pages first (header, warnings, summary, each run's numbers), then one page per
    figure (PNG only: what the HTML page embeds), with its caption.
    """
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.image as mpimg
    from matplotlib.backends.backend_pdf import PdfPages
    from matplotlib.figure import Figure

    style: dict[str, dict[str, Any]] = {
        "title": dict(size=13, weight="bold"), "head": dict(size=10, weight="bold"),
        "warn": dict(size=7.5, color="#a05a00"), "text": dict(size=7.5)}
    rows = text_lines(sections, title, header, warnings)
    pages = 0
    with PdfPages(path) as pdf:
        for start in range(0, len(rows), LINES_PER_PAGE):
            fig = Figure(figsize=A4)
            for i, (kind, line) in enumerate(rows[start:start + LINES_PER_PAGE]):
                fig.text(_LEFT, _TOP - i * _STEP, line, family="monospace", va="top",
                         **style[kind])
            pdf.savefig(fig)
            pages += 1
        for s in sections:
            for f, cap in zip(s["figures"], s["captions"], strict=True):
                p = Path(f)
                if p.suffix.lower() != ".png" or not p.exists():
                    continue
                fig = Figure(figsize=A4)
                ax = fig.add_axes((0.06, 0.15, 0.88, 0.78))
                ax.imshow(mpimg.imread(p))
                ax.set_axis_off()
                fig.text(0.5, 0.1, f"{cap}\n{p.name}",
                         ha="center", va="top", size=8, wrap=True)
                pdf.savefig(fig)
                pages += 1
        info = pdf.infodict()
        info["Title"] = title
        info["Creator"] = "labctl report"
    return pages

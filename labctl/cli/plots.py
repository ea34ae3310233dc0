"""Figures for papers: matplotlib (Agg) with labelled axes, units and colour bars.

Every figure is written next to its run file together with a CSV of exactly the plotted data,
so a reader can re-plot it in their own tool. Phases are plotted in units of pi, as in the paper.
"""

from __future__ import annotations

import contextlib
import csv
import io
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

FORMATS = ("png", "svg", "pdf")


class _Figures:
    """The part of ``matplotlib.pyplot`` labctl's figures use (``subplots``, ``figure``,
    ``rcParams``, ``close``), on ``matplotlib.figure.Figure`` with an Agg canvas: figures are
    only ever saved to files, and pyplot's import and figure registry cost every command
    for nothing."""

    #: plt.subplots' keywords that go to the subplots (the rest make the figure)
    _SUBPLOT_KW = ("sharex", "sharey", "squeeze", "width_ratios", "height_ratios",
                   "subplot_kw", "gridspec_kw")

    def __init__(self) -> None:
        import matplotlib
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        self.rcParams = matplotlib.rcParams
        self._figure, self._canvas = Figure, FigureCanvasAgg

    def figure(self, **kwargs: Any) -> Any:
        """A new figure (``pyplot.figure``'s keywords) on its own Agg canvas."""
        fig = self._figure(**kwargs)
        self._canvas(fig)
        return fig

    def subplots(self, nrows: int = 1, ncols: int = 1, **kwargs: Any) -> tuple[Any, Any]:
        """``pyplot.subplots``: a figure and its axes."""
        sub = {k: kwargs.pop(k) for k in self._SUBPLOT_KW if k in kwargs}
        fig = self.figure(**kwargs)
        return fig, fig.subplots(nrows, ncols, **sub)

    @staticmethod
    def close(fig: Any) -> None:
        """Nothing to release: no pyplot registry holds the figure."""


def pyplot() -> Any:
    """The figure factory of every labctl figure (:class:`_Figures`, pyplot's interface)."""
    return _Figures()


def with_ext(stem: Path, ext: str) -> Path:
    # Run names contain dots (milliseconds), so Path.with_suffix would cut them: append instead.
    return stem.parent / f"{stem.name}.{ext}"


def check_format(fmt: str) -> str:
    """Validate a ``--figure-format`` value."""
    from labctl.core.errors import InputError

    fmt = fmt.lower().lstrip(".")
    if fmt not in FORMATS:
        raise InputError(f"--figure-format {fmt!r} is not supported",
                         hint=f"use one of: {', '.join(FORMATS)}")
    return fmt


def csv_text(header: Sequence[str], columns: Sequence[np.ndarray], comment: str = "") -> str:
    """Equal-length columns as CSV text; ``comment`` lines start with '#'."""
    cols = [np.asarray(c).ravel() for c in columns]
    fh = io.StringIO(newline="")
    for line in comment.splitlines():
        fh.write(f"# {line}\n")
    w = csv.writer(fh)
    w.writerow(header)
    if cols and all(c.dtype.kind in "fiub" for c in cols) and len({c.size for c in cols}) == 1:
        # numbers only (nothing to quote): one %-format per row, as csv.writer would write
        # them (floats %.12g, integers and booleans as str), several times faster
        fmt = ",".join("%.12g" if c.dtype.kind == "f" else "%s" for c in cols)
        fh.writelines(fmt % row + "\r\n" for row in zip(*(c.tolist() for c in cols), strict=True))
        return fh.getvalue()
    for row in zip(*cols, strict=True):
        w.writerow([f"{v:.12g}" if isinstance(v, (float, np.floating)) else v for v in row])
    return fh.getvalue()


def write_csv(path: Path, header: Sequence[str], columns: Sequence[np.ndarray],
              comment: str = "") -> Path:
    """Write equal-length columns as CSV; ``comment`` lines start with '#'."""
    write_file(path, csv_text(header, columns, comment).encode("utf-8"))
    return path


def save(fig: Any, stem: Path, fmt: str, header: Sequence[str],
         columns: Sequence[np.ndarray], comment: str = "") -> list[Path]:
    """Lay out, write and close ``fig`` as ``<stem>.<fmt>``, with the plotted data as
    ``<stem>.csv`` beside it; returns both paths."""
    import matplotlib
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    own_layout = fig.get_layout_engine() is not None
    if not own_layout:                      # a figure laid out by its own engine keeps it
        fig.tight_layout()
    out = with_ext(stem, fmt)
    image = io.BytesIO()
    rc = matplotlib.rcParams
    if (fmt == "png" and not own_layout and isinstance(fig.canvas, FigureCanvasAgg)
            and rc["savefig.bbox"] is None and rc["savefig.dpi"] == "figure"
            and rc["savefig.facecolor"] == rc["savefig.edgecolor"] == "auto"
            and not rc["savefig.transparent"]):
        # the PNG savefig writes with the default savefig settings (the figure's dpi and
        # colours, no tight box), without its second draw: savefig draws a figure whose
        # layout was ever set (tight_layout leaves a placeholder) once with rendering off
        # before the real draw, and the legends' "best" place and the ticks are laid out
        # twice. Tests compare the bytes with savefig's.
        fig.canvas.print_png(image)
    else:
        fig.savefig(image, format=fmt)
    write_file(out, image.getvalue())
    return [out, write_csv(with_ext(stem, "csv"), header, columns, comment=comment)]


def write_file(path: Path, data: bytes) -> None:
    """Write a figure or table next to its run file, if the disk has room for it and more.

    A full disk is a StorageError naming the path, and the file is written only if the run
    file's reserve for its close stays free on the disk too (rendered in memory first, so its
    size is known): a figure must not take the space the run needs to record its status. A
    half-written file is removed: a truncated PNG next to the run would look like data.
    """
    from labctl.core.errors import STORAGE_ERRNOS, StorageError
    from labctl.core.store.space import CLOSE_RESERVE, SLACK, room

    left, limit = room(path.parent, 0)
    if len(data) + CLOSE_RESERVE + SLACK > left:
        raise StorageError(f"cannot write {path}: no room for {len(data) / 1024:.0f} KiB "
                           f"under {limit} (the run file keeps a reserve to close)",
                           hint="free disk space; the run file keeps the measured points")
    try:
        with open(path, "wb") as fh:
            fh.write(data)
    except OSError as exc:
        if exc.errno not in STORAGE_ERRNOS:
            raise
        with contextlib.suppress(OSError):
            path.unlink()
        raise StorageError(f"cannot write {path}: {exc.strerror}",
                           hint="free disk space; the run file keeps the measured points") \
            from None


def phase_map(stem: Path, fmt: str, phi2: np.ndarray, phi3: np.ndarray, values: np.ndarray,
              *, label: str, title: str, paths: Sequence[tuple[np.ndarray, np.ndarray, str]] = (),
              points: Sequence[tuple[float, float, str]] = (), cmap: str = "viridis",
              vmin: float | None = None, vmax: float | None = None) -> list[Path]:
    """A map over (phi2, phi3) like the paper's Figs. 5, 6, 8, plus its CSV.

    ``values`` is indexed ``[i2, i3]`` (phi2 along x, phi3 along y). ``paths`` are drawn dashed
    (the control path, as in the paper); ``points`` are marked and labelled.
    """
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(5.6, 4.6), dpi=150)
    mesh = ax.pcolormesh(phi2 / np.pi, phi3 / np.pi, np.asarray(values).T, shading="nearest",
                         cmap=cmap, vmin=vmin, vmax=vmax, rasterized=True)
    bar = fig.colorbar(mesh, ax=ax)
    bar.set_label(label)
    for p2, p3, name in paths:
        ax.plot(np.mod(p2, 2 * np.pi) / np.pi, np.mod(p3, 2 * np.pi) / np.pi, "--", color="w",
                lw=1.6, label=name)
        ax.plot(np.mod(p2, 2 * np.pi) / np.pi, np.mod(p3, 2 * np.pi) / np.pi, "--", color="k",
                lw=0.8)
    for p2, p3, name in points:
        x, y = np.mod(p2 / np.pi, 2.0), np.mod(p3 / np.pi, 2.0)
        ax.plot(x, y, "o", ms=6, mfc="none", mec="r", mew=1.5)
        # labels lean into the map near its right and top edges (they were cut there)
        right, top = x > 1.5, y > 1.8
        ax.annotate(name, (x, y), textcoords="offset points",
                    xytext=(-5 if right else 5, -9 if top else 5),
                    ha="right" if right else "left", va="top" if top else "bottom",
                    color="r", fontsize=7)
    ax.set_xlabel(r"$\varphi_2$ ($\pi$ rad)")   # the value times pi rad, not "phi/pi (rad/pi)"
    ax.set_ylabel(r"$\varphi_3$ ($\pi$ rad)")
    ax.set_xlim(0, 2)
    ax.set_ylim(0, 2)
    ax.set_aspect("equal")
    ax.set_title(wrapped(title), fontsize=9)
    if paths:
        ax.legend(loc="upper right", fontsize=7, framealpha=0.8)
    g2, g3 = np.meshgrid(phi2, phi3, indexing="ij")
    return save(fig, stem, fmt, ["phi2_rad", "phi3_rad", label], [g2, g3, np.asarray(values)],
                comment=title)


def wrapped(title: str, width: int = 72) -> str:
    """A figure title on as many lines as it needs (a long one was cut at the figure's
    edges)."""
    import textwrap

    return "\n".join(textwrap.wrap(title, width, break_long_words=False)) or title


def curves(stem: Path, fmt: str, x: np.ndarray, series: Sequence[tuple[np.ndarray, str]],
           *, xlabel: str, ylabel: str, title: str, panels: Sequence[int] | None = None,
           panel_labels: Sequence[str] = (), styles: Sequence[str] | None = None,
           log: bool = False, marks: Sequence[tuple[float, str]] = ()) -> list[Path]:
    """Curves against one x axis (Figs. 7, 9, 13), optionally in stacked panels, plus a CSV.

    ``panels[i]`` puts series i in panel ``panels[i]``; ``panel_labels`` are the y labels;
    ``log`` makes both axes logarithmic; ``marks`` are (x, label) vertical lines.
    """
    plt = pyplot()
    panels = list(panels) if panels is not None else [0] * len(series)
    npanel = max(panels) + 1
    fig, axes = plt.subplots(npanel, 1, figsize=(5.6, 2.4 + 1.8 * npanel), dpi=150,
                             sharex=True, squeeze=False)
    for i, (y, name) in enumerate(series):
        ax = axes[panels[i], 0]
        style = styles[i] if styles else "-"
        ax.plot(x, y, style, label=name, lw=1.4)
    for j in range(npanel):
        ax = axes[j, 0]
        if log:
            ax.set_xscale("log")
            ax.set_yscale("log")
        for xm, name in marks:
            ax.axvline(xm, color="r", lw=0.9, ls=":", label=name)
        ax.set_ylabel(panel_labels[j] if j < len(panel_labels) else ylabel)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7)
    axes[-1, 0].set_xlabel(xlabel)
    axes[0, 0].set_title(wrapped(title), fontsize=9)
    return save(fig, stem, fmt, [xlabel] + [name for _, name in series],
                [x] + [y for y, _ in series], comment=title)


def response_figure(stem: Path, fmt: str, freqs: np.ndarray, data: np.ndarray,
                    model_freqs: np.ndarray, model: np.ndarray, names: Sequence[str],
                    modal_freqs: Sequence[float], *, title: str) -> list[Path]:
    """Frequency responses (magnitude and phase) with the fitted model and the modal lines."""
    plt = pyplot()
    fig, (ax_m, ax_p) = plt.subplots(2, 1, figsize=(6.0, 5.6), dpi=150, sharex=True)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for j, name in enumerate(names):
        c = colours[j % len(colours)]
        ax_m.semilogy(freqs, np.abs(data[:, j]), "o", ms=3, color=c, label=name)
        ax_m.semilogy(model_freqs, np.abs(model[:, j]), "-", lw=1, color=c)
        ax_p.plot(freqs, np.angle(data[:, j]), "o", ms=3, color=c)
        ax_p.plot(model_freqs, np.angle(model[:, j]), "-", lw=1, color=c)
    for f in modal_freqs:
        for ax in (ax_m, ax_p):
            ax.axvline(f, color="k", ls="--", lw=0.8)
    ax_m.set_ylabel("|response| (m per unit drive)")
    ax_p.set_ylabel("phase (rad)")
    ax_p.set_xlabel("drive frequency (Hz)")
    ax_m.set_title(wrapped(title), fontsize=9)
    ax_m.legend(fontsize=7)
    for ax in (ax_m, ax_p):
        ax.grid(True, alpha=0.3)
    cols = [freqs]
    header = ["freq_Hz"]
    for j, name in enumerate(names):
        cols += [data[:, j].real, data[:, j].imag]
        header += [f"Re {name} (m)", f"Im {name} (m)"]
    return save(fig, stem, fmt, header, cols, comment=title)

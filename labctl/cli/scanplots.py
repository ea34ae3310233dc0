"""Figures of ``labctl scan``: Fig. 11 (the vibration over the annulus as a surface in
(theta, r), and along the circumference per radius), Fig. 12 (complex plane with the fitted
ellipse) and Fig. 13 (TWR(u), SWR^-1(u) against the model).

Each figure is written with a CSV of exactly the plotted data in long form
(``series, ..., x, y``), like :mod:`labctl.cli.plots`. Angles are plotted in units of pi;
amplitudes in micrometres (the CSVs keep SI metres).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from labctl.cli.plots import pyplot, save, wrapped

__all__ = ["MAX_PANELS", "circumference_figure", "complex_plane_figure", "surface_figure",
           "twr_u_figure"]

#: Settings shown per figure (evenly chosen when there are more).
MAX_PANELS = 6


def _pick(n: int) -> list[int]:
    if n <= MAX_PANELS:
        return list(range(n))
    return sorted({int(round(v)) for v in np.linspace(0, n - 1, MAX_PANELS)})


def _title(s: Any) -> str:
    lab = f"u = {s.u:+.3g}" if s.u is not None else (s.label or Path(s.file).name)
    return f"{lab}: TWR {s.twr:.3f}, SWR$^{{-1}}$ {s.swr_inv:+.3f}"


def _grid(n: int, plt: Any, size: tuple[float, float]) -> tuple[Any, np.ndarray]:
    cols = 1 if n == 1 else 2
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(size[0] * cols, size[1] * rows), dpi=150,
                             squeeze=False)
    for ax in axes.ravel()[n:]:
        ax.set_visible(False)
    return fig, axes.ravel()


def circumference_figure(stem: Path, fmt: str, settings: Sequence[Any], units: str = "m"
                         ) -> list[Path]:
    """Fig. 11: the snapshot ``Re W(theta)`` (t = 0) and the envelope ``|W(theta)|`` along the
    circumference, unwrapped over theta in [0, 2 pi), per radius; points measured, lines the
    fitted wavenumber expansion. One panel per setting (at most ``MAX_PANELS``)."""
    plt = pyplot()
    idx = _pick(len(settings))
    fig, axes = _grid(len(idx), plt, (5.6, 2.8))
    scale, ulab = (1e6, "um") if units == "m" else (1.0, units)
    rows: dict[str, list[Any]] = {k: [] for k in ("setting", "radius_m", "series", "theta_rad",
                                                   "value")}
    fine = np.linspace(0, 2 * np.pi, 529)  # 24 points per wavelength for k = 11
    for ax, i in zip(axes, idx, strict=False):
        s = settings[i]
        for j, rf in enumerate(s.rings):
            col = f"C{j % 10}"
            lab = f"r = {1e3 * rf.radius:.1f} mm"
            ax.plot(rf.theta / np.pi, rf.W.real * scale, "o", ms=2.5, color=col, label=lab)
            mdl = rf.model(fine)
            ax.plot(fine / np.pi, mdl.real * scale, "-", lw=0.8, color=col)
            ax.plot(fine / np.pi, np.abs(mdl) * scale, "--", lw=0.7, color=col, alpha=0.7)
            for name, th, val in (("measured_re", rf.theta, rf.W.real),
                                  ("model_re", fine, mdl.real), ("model_abs", fine, np.abs(mdl))):
                rows["setting"] += [i] * th.size
                rows["radius_m"] += [rf.radius] * th.size
                rows["series"] += [name] * th.size
                rows["theta_rad"] += list(th)
                rows["value"] += list(val)
        ax.set_xlim(0, 2)
        ax.set_xlabel(r"$\theta$ / $\pi$ (rad/$\pi$)")
        ax.set_ylabel(f"Re W ({ulab})")
        ax.set_title(_title(s), fontsize=8)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=6, loc="upper right")
    fig.suptitle("Vibration along the circumference\n(points: Re W; lines: fit; dashed: |W|)",
                 fontsize=9)
    return save(fig, stem, fmt, list(rows), [np.asarray(v) for v in rows.values()],
                comment=f"Fig. 11 data; value in {units} (SI), theta in rad")


def radial_bands(radii: Sequence[float]) -> np.ndarray:
    """Band edges (m) around scan radii: midway between neighbours, the outer edges half a
    spacing beyond the first and last (2 mm either side of a single radius)."""
    r = np.sort(np.asarray(radii, float))
    half = np.diff(r) / 2 if r.size > 1 else np.array([2e-3])
    return np.concatenate([[r[0] - half[0]], r[:-1] + half, [r[-1] + half[-1]]])


def surface_figure(stem: Path, fmt: str, settings: Sequence[Any], units: str = "m"
                   ) -> list[Path]:
    """Fig. 11 as the paper draws it: the snapshot ``Re W(theta, r)`` (t = 0) over the annulus,
    each scan radius's fitted expansion filling its band of r (the scan has a few radii; the
    surface does not interpolate between them), the measured points dotted. One polar panel
    per setting (at most ``MAX_PANELS``), one colour scale for all."""
    plt = pyplot()
    idx = _pick(len(settings))
    cols = 1 if len(idx) == 1 else 2
    rows_n = math.ceil(len(idx) / cols)
    # constrained layout: polar axes, one shared colour bar and a suptitle, which
    # tight_layout cannot place
    fig = plt.figure(figsize=(4.2 * cols + 0.8, 4.0 * rows_n), dpi=150, layout="constrained")
    scale, ulab = (1e6, "um") if units == "m" else (1.0, units)
    theta = np.linspace(0, 2 * np.pi, 529)
    mid = 0.5 * (theta[1:] + theta[:-1])
    rows: dict[str, list[Any]] = {k: [] for k in ("setting", "radius_m", "theta_rad",
                                                   "re_w")}
    surfaces = []
    for i in idx:
        rings = sorted(settings[i].rings, key=lambda rf: rf.radius)
        z = np.array([rf.model(mid).real for rf in rings])
        surfaces.append((i, rings, z))
        for rf, zr in zip(rings, z, strict=True):
            rows["setting"] += [i] * mid.size
            rows["radius_m"] += [rf.radius] * mid.size
            rows["theta_rad"] += list(mid)
            rows["re_w"] += list(zr)
    vmax = max(float(np.max(np.abs(z))) for _, _, z in surfaces) * scale or 1.0
    mesh = None
    for n, (i, rings, z) in enumerate(surfaces):
        ax = fig.add_subplot(rows_n, cols, n + 1, projection="polar")
        edges = radial_bands([rf.radius for rf in rings])
        mesh = ax.pcolormesh(theta, edges * 1e3, z * scale, cmap="RdBu_r", vmin=-vmax,
                             vmax=vmax, shading="flat")
        for rf in rings:
            ax.plot(rf.theta, np.full(rf.theta.size, rf.radius * 1e3), ".", ms=1.5,
                    color="k")
        ax.set_ylim(0, edges[-1] * 1e3)
        ax.set_yticks([rf.radius * 1e3 for rf in rings])
        ax.set_yticklabels([f"{rf.radius * 1e3:.0f} mm" for rf in rings], fontsize=6)
        ax.tick_params(axis="x", labelsize=6)
        ax.set_title(_title(settings[i]), fontsize=8)
    if mesh is not None:
        fig.colorbar(mesh, ax=fig.axes, shrink=0.6, label=f"Re W ({ulab})")
    fig.suptitle("Vibration over the annulus (Re W at t = 0; dots: scan points)", fontsize=9)
    return save(fig, stem, fmt, list(rows), [np.asarray(v) for v in rows.values()],
                comment=f"Fig. 11 surface: the fitted Re W per radius band; re_w in {units} "
                        "(SI), theta in rad")


def _ellipse_xy(e: Any, n: int = 361) -> tuple[np.ndarray, np.ndarray]:
    t = np.linspace(0, 2 * np.pi, n)
    c, s = math.cos(e.angle), math.sin(e.angle)
    x = e.semi_major * np.cos(t)
    y = e.semi_minor * np.sin(t)
    return e.center[0] + c * x - s * y, e.center[1] + s * x + c * y


def complex_plane_figure(stem: Path, fmt: str, settings: Sequence[Any], units: str = "m"
                         ) -> list[Path]:
    """Fig. 12: Im W against Re W along the ring with the direct ellipse fit (Halir-Flusser,
    solid) and the k-doublet ellipse of the least-squares A_f, A_b (dashed), per radius."""
    plt = pyplot()
    idx = _pick(len(settings))
    fig, axes = _grid(len(idx), plt, (3.6, 3.4))
    scale, ulab = (1e6, "um") if units == "m" else (1.0, units)
    rows: dict[str, list[Any]] = {k: [] for k in ("setting", "radius_m", "series", "re", "im")}
    th = np.linspace(0, 2 * np.pi, 361)
    for ax, i in zip(axes, idx, strict=False):
        s = settings[i]
        for j, rf in enumerate(s.rings):
            col = f"C{j % 10}"
            ax.plot(rf.W.real * scale, rf.W.imag * scale, "o", ms=2.5, color=col,
                    label=f"r = {1e3 * rf.radius:.1f} mm")
            # The k doublet alone, A_f e^{-ik theta} + A_b e^{ik theta}, traces the ellipse
            # once per wavelength: parametrise by phi = k theta over one turn.
            d = rf.A_f * np.exp(-1j * th) + rf.A_b * np.exp(1j * th)
            ax.plot(d.real * scale, d.imag * scale, "--", lw=0.8, color=col)
            series = [("measured", rf.W), ("ls_doublet", d)]
            if rf.ellipse is not None:
                ex, ey = _ellipse_xy(rf.ellipse)
                ax.plot(ex * scale, ey * scale, "-", lw=1.0, color=col)
                series.append(("ellipse_fit", ex + 1j * ey))
            for name, z in series:
                rows["setting"] += [i] * z.size
                rows["radius_m"] += [rf.radius] * z.size
                rows["series"] += [name] * z.size
                rows["re"] += list(np.real(z))
                rows["im"] += list(np.imag(z))
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel(f"Re W ({ulab})")
        ax.set_ylabel(f"Im W ({ulab})")
        ax.set_title(_title(s), fontsize=8)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=6, loc="upper right")
    fig.suptitle("Complex amplitude along the ring\nellipse fit (solid), LS doublet (dashed)",
                 fontsize=9)
    return save(fig, stem, fmt, list(rows), [np.asarray(v) for v in rows.values()],
                comment=f"Fig. 12 data; re, im in {units} (SI)")


def twr_u_figure(stem: Path, fmt: str, settings: Sequence[Any], model: dict[str, Any] | None,
                 title: str) -> list[Path]:
    """Fig. 13: measured TWR(u) and SWR^-1(u) (per-setting means, 1-sigma error bars; small
    markers per radius) against the wave model along the control line."""
    plt = pyplot()
    u = np.array([s.u for s in settings], dtype=float)
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(5.6, 5.2), dpi=150, sharex=True)
    rows: dict[str, list[Any]] = {k: [] for k in ("series", "u", "value", "sigma")}

    def add(name: str, x: Any, y: Any, e: Any) -> None:
        x, y, e = np.atleast_1d(x), np.atleast_1d(y), np.atleast_1d(e)
        rows["series"] += [name] * x.size
        rows["u"] += list(x)
        rows["value"] += list(y)
        rows["sigma"] += list(e)

    for ax, key, lab in ((a1, "twr", "TWR (1)"), (a2, "swr_inv", "SWR$^{-1}$ (1)")):
        if model is not None:
            ax.plot(model["u"], model[key], "-", color="k", lw=1.2, label="model")
            add(f"model_{key}", model["u"], model[key], np.full(len(model["u"]), np.nan))
        y = np.array([getattr(s, key) for s in settings])
        e = np.array([getattr(s, key + "_sigma") for s in settings])
        ax.errorbar(u, y, yerr=np.where(np.isfinite(e), e, 0), fmt="o", ms=4, capsize=2,
                    color="C3", label="measured")
        add(f"measured_{key}", u, y, e)
        for s in settings:
            rv = [getattr(rf, key) for rf in s.rings]
            ax.plot([s.u] * len(rv), rv, ".", ms=2, color="C0", alpha=0.6)
            add(f"radius_{key}", [s.u] * len(rv), rv, [getattr(rf, key + "_sigma")
                                                       for rf in s.rings])
        ax.set_ylabel(lab)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7)
    a1.set_title(wrapped(title), fontsize=9)
    a2.set_xlabel("u (1)")
    return save(fig, stem, fmt, list(rows), [np.asarray(v) for v in rows.values()],
                comment=title)

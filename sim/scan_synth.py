"""Synthetic laser-vibrometer scans of the modelled ring, with planted truth.

The ring responds in the plain modal model of :mod:`labctl.core.waves` (``modal_response``: equal
modal receptances, actuator gains and lags), scaled to metres by ``amplitude_m``; optional
contamination adds other circumferential wavenumbers. Each scan point at (r, theta) then
"measures" ``W(theta) = A_f e^{-ik theta} + A_b e^{ik theta} + sum_m c_m e^{-i m theta}`` the
way a Polytec PSV would record it (velocity by default):

* ``time``: the velocity signal ``Re(i w W e^{i w t})`` sampled from the generator's trigger
  (t = 0 at phase 0 of actuator 1's drive) plus white noise;
* ``frf``: velocity per drive voltage (reference 1 V at phase 0) on a frequency grid around the
  drive, with a single-mode resonance shape and noise per line;
* ``cross``: the same times the reference amplitude;
* ``spectrum``: the amplitude-normalised, Hann-windowed FFT of the triggered time signal (the
  drive may sit between bins);
* ``auto``: ``|spectrum|^2`` (no phase: for refusal tests);
* ``phasor``: the complex displacement amplitude itself (CSV).

``noise`` is relative: the standard error of each point's complex amplitude,
``sqrt(E|dW|^2)``, is ``noise`` times the peak amplitude ``|A_f| + |A_b|``, whatever the
format (time noise per sample is scaled so that the sine fit has that error).

``labctl scan synth`` is the command-line front end. This module is simulator code: the
processing (``procedures/scan.py``) never imports it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from labctl.core.errors import InputError
from labctl.core.scanio import Node, ScanRecord, UnitInfo, parse_unit, write_csv, write_uff
from labctl.core.wavemap import EQ27, Line
from labctl.core.waves import ActuatorModel, check_wavenumber, modal_response, wave_amplitudes
from labctl.core.waves import direction as wave_direction
from labctl.core.waves import swr_inv as wave_swr_inv
from labctl.core.waves import twr as wave_twr

__all__ = ["SynthScan", "SynthSpec", "SettingTruth", "surface_from_truth", "synthesize",
           "synthesize_surfaces", "write_scan"]

KINDS = ("time", "frf", "cross", "spectrum", "auto", "phasor")


@dataclass(frozen=True)
class SynthSpec:
    """What to synthesise.

    Attributes
    ----------
    k : int
        Working wavenumber.
    u : sequence of float
        Control values, one setting each, mapped to phases by ``line``. Ignored if ``phases``
        is given.
    phases : sequence of (phi2, phi3), optional
        Drive phases (rad) per setting instead of u (phi1 = 0).
    line : Line
        Control line for u (default Eq. 27).
    gains, phase_lags : sequence of 3 float
        Actuator gains and lags (rad) of the modelled bench.
    amplitude_m : float
        Physical modal amplitude (m) per unit normalised force (scale of the model).
    radii : sequence of float
        Scan radii (m).
    points_per_ring : int
        Points per radius before dropping.
    arc : float
        Angular extent covered by the points (rad, 2 pi = whole ring).
    theta_start : float
        Stator angle of the first point (rad).
    centre : (float, float)
        Ring centre in scan coordinates (m).
    theta0 : float
        Scan-coordinate angle of actuator 1 (rad).
    dropped : int
        Points removed at random per radius (invalid PSV points).
    noise : float
        Standard error of each point's complex amplitude relative to the peak amplitude.
    contamination : dict of int -> float
        Signed wavenumber m (> 0 toward +theta) -> amplitude relative to the peak amplitude;
        phases random. E.g. ``{10: 0.05, -12: 0.03}``.
    kind : str
        ``time``, ``frf``, ``cross``, ``spectrum``, ``auto`` or ``phasor``.
    quantity : str
        ``velocity`` (PSV default), ``displacement`` or ``acceleration``.
    freq_hz : float
        Drive frequency (Hz).
    sample_rate_hz : float
        Sampling rate of time data (Hz).
    samples : int
        Samples per time record.
    seed : int
    """

    k: int = 11
    u: Sequence[float] = (0.0,)
    phases: Sequence[tuple[float, float]] | None = None
    line: Line = EQ27
    gains: Sequence[float] = (1.0, 1.0, 1.0)
    phase_lags: Sequence[float] = (0.0, 0.0, 0.0)
    amplitude_m: float = 1e-6
    radii: Sequence[float] = (0.055, 0.0625, 0.070)
    points_per_ring: int = 48
    arc: float = 2 * math.pi
    theta_start: float = 0.0
    centre: tuple[float, float] = (0.0, 0.0)
    theta0: float = 0.0
    dropped: int = 3
    noise: float = 0.01
    contamination: dict[int, float] = field(default_factory=dict)
    kind: str = "time"
    quantity: str = "velocity"
    freq_hz: float = 28000.0
    sample_rate_hz: float = 500e3
    samples: int = 500
    seed: int = 0


@dataclass(frozen=True)
class SettingTruth:
    """The planted truth of one setting (physical metres, at every radius: R(r) = 1)."""

    u: float | None
    phi2: float
    phi3: float
    A_f: complex
    A_b: complex
    twr: float
    swr_inv: float
    direction: int
    contamination: dict[int, complex]

    @property
    def contamination_pct(self) -> float:
        """RMS share of the response outside |m| = k, in % (as ``procedures.scan`` reports)."""
        c = sum(abs(v) ** 2 for v in self.contamination.values())
        tot = abs(self.A_f) ** 2 + abs(self.A_b) ** 2 + c
        return 100.0 * math.sqrt(c / tot) if tot > 0 else math.nan


@dataclass(frozen=True)
class SynthScan:
    """A synthetic scan: nodes, records (all settings, in order) and the truth per setting."""

    spec: SynthSpec
    nodes: list[Node]
    records: list[ScanRecord]
    truth: list[SettingTruth]


def _unit(kind: str, quantity: str) -> UnitInfo:
    base = {"displacement": "m", "velocity": "m/s", "acceleration": "m/s^2"}[quantity]
    if kind in ("frf", "cross"):
        u = parse_unit(base + "/V")
        return u
    if kind == "auto":
        return UnitInfo(quantity, 1.0, base, "", base)
    return parse_unit(base)


def synthesize(spec: SynthSpec) -> SynthScan:
    """Build a synthetic scan with known truth.

    Raises
    ------
    InputError
        For invalid parameters.
    """
    _check(spec)
    rng = np.random.default_rng(spec.seed)
    act = ActuatorModel(tuple(spec.gains), tuple(spec.phase_lags))
    if spec.phases is not None:
        ph = [(float(a), float(b)) for a, b in spec.phases]
        us: list[float | None] = [None] * len(ph)
    else:
        us = [float(v) for v in spec.u]
        p2, p3 = spec.line.phases(np.asarray(us, dtype=float))
        ph = list(zip(np.atleast_1d(p2).tolist(), np.atleast_1d(p3).tolist(), strict=True))
    surfaces = []
    for phi2, phi3 in ph:
        C, S = modal_response(np.array([0.0, phi2, phi3]), spec.k, actuators=act)
        A_f, A_b = (complex(z) * spec.amplitude_m for z in wave_amplitudes(C, S))
        surfaces.append({spec.k: A_f, -spec.k: A_b})
    return _synthesize(spec, rng, us, ph, surfaces)


def _check(spec: SynthSpec) -> None:
    check_wavenumber(3, spec.k)
    if spec.kind not in KINDS:
        raise InputError(f"synthetic scan kind {spec.kind!r} is not one of {', '.join(KINDS)}")
    if spec.quantity not in ("velocity", "displacement", "acceleration"):
        raise InputError(f"quantity {spec.quantity!r}: use velocity, displacement or "
                         "acceleration")
    if not (spec.points_per_ring >= 4 and 0 <= spec.dropped < spec.points_per_ring):
        raise InputError("points_per_ring must be >= 4 and dropped < points_per_ring")
    if not spec.noise >= 0:
        raise InputError(f"noise must be >= 0, got {spec.noise}")


def surface_from_truth(truth: dict[str, Any], k: int) -> dict[int, complex]:
    """The emulator's true surface as ``{m: B_m}`` with ``W(theta) = sum B_m e^{-i m theta}``
    (m signed, > 0 toward +theta; physical metres, phase referenced to actuator 1's drive).

    ``truth`` is :meth:`sim.emulator.Emulator.truth`: the k doublet's C, S, the uniform
    amplitude and the (C, S) of the k-1 and k+1 doublets; ``C cos m theta + S sin m theta``
    is ``(C + iS)/2 e^{-i m theta} + (C - iS)/2 e^{+i m theta}``.
    """
    out: dict[int, complex] = {0: complex(truth["uniform"])}
    cont = [complex(c) for c in truth["contamination"]]
    for m, (C, S) in ((k, (complex(truth["C"]), complex(truth["S"]))),
                      (k - 1, (cont[0], cont[1])), (k + 1, (cont[2], cont[3]))):
        out[m] = (C + 1j * S) / 2.0
        out[-m] = (C - 1j * S) / 2.0
    return out


def synthesize_surfaces(spec: SynthSpec, surfaces: Sequence[dict[int, complex]],
                        us: Sequence[float | None]) -> SynthScan:
    """A synthetic vibrometer scan of given surfaces (one setting each), e.g. the emulator's
    true surface (:func:`surface_from_truth`) along a calibrated path.

    Parameters
    ----------
    spec : SynthSpec
        Geometry, noise, kind and quantity (its ``u``, ``phases``, ``line``, ``gains``,
        ``amplitude_m`` and ``contamination`` are not used: the surfaces are given).
    surfaces : sequence of dict int -> complex
        Per setting ``{m: B_m}``, m, physical metres.
    us : sequence of float or None
        The control value of each setting (its label ``u=...``).
    """
    _check(spec)
    if len(surfaces) != len(us):
        raise InputError("one control value per surface")
    rng = np.random.default_rng(spec.seed)
    return _synthesize(spec, rng, list(us), [(math.nan, math.nan)] * len(us),
                       [dict(s) for s in surfaces])


def _synthesize(spec: SynthSpec, rng: np.random.Generator, us: list[float | None],
                ph: list[tuple[float, float]], surfaces: list[dict[int, complex]]
                ) -> SynthScan:
    """Points, records and truth of each setting's surface ``{m: B_m}`` (the k pair is
    the truth's A_f, A_b; every other m is contamination)."""
    omega = 2 * math.pi * spec.freq_hz
    unit = _unit(spec.kind, spec.quantity)
    # Geometry: the same points for every setting (one PSV scan grid), a few dropped per ring.
    nodes: list[Node] = []
    thetas: list[float] = []
    nid = 1
    for r in spec.radii:
        n = spec.points_per_ring
        th = spec.theta_start + spec.arc * np.arange(n) / n
        keep = np.sort(rng.choice(n, n - spec.dropped, replace=False))
        for t in th[keep]:
            a = t + spec.theta0  # scan-coordinate angle (counter-clockwise about +z)
            nodes.append(Node(nid, spec.centre[0] + r * math.cos(a),
                              spec.centre[1] + r * math.sin(a), 0.0))
            thetas.append(float(t))
            nid += 1
    theta = np.array(thetas)
    records: list[ScanRecord] = []
    truth: list[SettingTruth] = []
    multi = len(ph) > 1
    for i, (phi2, phi3) in enumerate(ph):
        surf = surfaces[i]
        A_f, A_b = complex(surf.get(spec.k, 0j)), complex(surf.get(-spec.k, 0j))
        peak = abs(A_f) + abs(A_b)
        cont = {m: complex(c) for m, c in surf.items() if abs(m) != spec.k}
        cont.update({int(m): complex(a * peak * np.exp(1j * rng.uniform(0, 2 * math.pi)))
                     for m, a in spec.contamination.items()})
        W = A_f * np.exp(-1j * spec.k * theta) + A_b * np.exp(1j * spec.k * theta)
        for m, c in cont.items():
            W = W + c * np.exp(-1j * m * theta)
        sig = spec.noise * peak
        u = us[i]
        label = (f"u={u:.6g}" if u is not None else f"phi2={phi2:.6g},phi3={phi3:.6g}") \
            if multi or u is not None else ""
        truth.append(SettingTruth(u, phi2, phi3, A_f, A_b, float(wave_twr(A_f, A_b)),
                                  float(wave_swr_inv(A_f, A_b)),
                                  int(wave_direction(A_f, A_b)), cont))
        records += _records(spec, W, sig, omega, unit, label, u, rng, nodes)
    return SynthScan(spec, nodes, records, truth)


def _records(spec: SynthSpec, W: np.ndarray, sig: float, omega: float, unit: UnitInfo,
             label: str, u: float | None, rng: np.random.Generator,
             nodes: list[Node]) -> list[ScanRecord]:
    # Measured quantity phasor: V = i w W, A = -w^2 W.
    fac = {"displacement": 1.0, "velocity": 1j * omega, "acceleration": -omega ** 2}[
        spec.quantity]
    Q = W * fac
    qsig = sig * abs(fac)
    out: list[ScanRecord] = []
    n = spec.samples
    t = np.arange(n) / spec.sample_rate_hz
    df = 50.0
    fgrid = spec.freq_hz + df * np.arange(-40, 41)
    for j, node in enumerate(nodes):
        q = Q[j]
        if spec.kind == "phasor":
            noise = qsig / math.sqrt(2) * complex(rng.normal(), rng.normal())
            out.append(ScanRecord(node.id, "phasor", None, np.array([q + noise]), unit, label,
                                  u, qsig, 3, None, j))
        elif spec.kind in ("time", "spectrum", "auto"):
            # Per-sample rms s gives sigma = 2 s / sqrt(N) for the sine fit (docs/waves.md).
            s = qsig * math.sqrt(n) / 2.0
            x = np.real(q * np.exp(1j * omega * t)) + s * rng.normal(size=n)
            if spec.kind == "time":
                out.append(ScanRecord(node.id, "time", t, x, unit, label, u, None, 3, None, j))
            else:
                w = np.hanning(n)
                X = np.fft.rfft(x * w) * 2.0 / w.sum()
                f = np.fft.rfftfreq(n, 1.0 / spec.sample_rate_hz)
                if spec.kind == "auto":
                    X = np.abs(X) ** 2
                out.append(ScanRecord(node.id, spec.kind, f, X, unit, label, u, None, 3,
                                      "hann", j))
        else:
            # Single-mode resonance shape, Q = 200, normalised to 1 at the drive frequency.
            qf = 200.0
            shape = 1.0 / (1 - (fgrid / spec.freq_hz) ** 2 + 1j * fgrid / (qf * spec.freq_hz))
            shape = shape / shape[40]
            ref = 1.0 if spec.kind == "frf" else 10.0  # cross spectrum: X R*, R = 10 V
            H = q * shape * ref + qsig * ref / math.sqrt(2) * (
                rng.normal(size=fgrid.size) + 1j * rng.normal(size=fgrid.size))
            out.append(ScanRecord(node.id, spec.kind, fgrid, H, unit, label, u, None, 3, None,
                                  j))
    return out


def write_scan(scan: SynthScan, path: str | Path, *, fmt: str | None = None,
               split: bool = False, node_dataset: int = 15, binary: bool = False
               ) -> list[Path]:
    """Write a synthetic scan as UFF (default) or CSV.

    Parameters
    ----------
    scan : SynthScan
    path : path
        Output file; ``.csv`` selects CSV unless ``fmt`` says otherwise.
    fmt : str, optional
        ``uff`` or ``csv``.
    split : bool
        One file per setting (``<stem>-<i>.<ext>``, in setting order) instead of one file
        holding all (settings labelled ``u=...`` in ID line 4 / a ``u`` CSV column).
    node_dataset : int
        15 or 2411 for the node coordinates (UFF).
    binary : bool
        Write binary 58b data sets (UFF).

    Returns
    -------
    list of Path
        The files written, in setting order.
    """
    p = Path(path)
    fmt = (fmt or ("csv" if p.suffix.lower() == ".csv" else "uff")).lower()
    if fmt not in ("uff", "csv"):
        raise InputError(f"format {fmt!r}: use uff or csv")
    labels: list[str] = []
    for r in scan.records:
        if r.setting not in labels:
            labels.append(r.setting)
    groups = [[r for r in scan.records if r.setting == lab] for lab in labels]
    if split and len(groups) > 1:
        targets = [p.with_name(f"{p.stem}-{i}{p.suffix}") for i in range(len(groups))]
    else:
        targets, groups = [p], [scan.records]
    out = []
    for target, recs in zip(targets, groups, strict=True):
        if fmt == "uff":
            write_uff(target, scan.nodes, recs, node_dataset=node_dataset, binary=binary,
                      window="hann" if scan.spec.kind in ("spectrum", "auto") else None)
        else:
            _write_csv(scan, target, recs)
        out.append(target)
    return out


def _write_csv(scan: SynthScan, target: Path, recs: list[ScanRecord]) -> None:
    spec = scan.spec
    if spec.kind not in ("phasor", "time"):
        raise InputError(f"CSV holds complex amplitudes or time samples, not {spec.kind!r} data",
                         hint="use --kind phasor or --kind time with a .csv output")
    nodes = {n.id: n for n in scan.nodes}
    truth = "; ".join(f"u={t.u} twr={t.twr:.4f} direction={t.direction:+d}"
                      for t in scan.truth)
    comment = (f"synthetic scan (labctl scan synth): k = {spec.k}, noise {spec.noise}, "
               f"{spec.dropped} dropped per radius\nplanted truth {truth}")
    vals: list[tuple[int, complex, float | None, float | None]] = []
    samples: list[Any] = []
    for r in recs:
        if spec.kind == "phasor":
            vals.append((r.point, complex(r.data[0]), r.sigma, r.u))
        else:
            vals.append((r.point, 0j, None, r.u))
            samples.append(r.data)
    write_csv(target, nodes, vals, units=recs[0].unit.label, freq_hz=spec.freq_hz,
              comment=comment,
              time=(1.0 / spec.sample_rate_hz, samples) if spec.kind == "time" else None)


def bench_actuators(emulator_params: dict[str, Any] | None) -> tuple[list[float], list[float]]:
    """Actuator gains and phase lags (deg) of an emulated bench's ``[actuators]``, else the
    ideal bench's (gains 1, no lags)."""
    act = (emulator_params or {}).get("actuators", {})
    return list(act.get("gains", [1.0] * 3)), list(act.get("phase_lags_deg", [0.0] * 3))


def truth_rows(scan: SynthScan) -> list[dict[str, Any]]:
    """The planted truth per setting (JSON-able): u, phases, A_f, A_b, TWR, SWR^-1,
    direction, contamination (%)."""
    return [{"u": t.u, "phi2": t.phi2, "phi3": t.phi3, "A_f": t.A_f, "A_b": t.A_b,
             "twr": t.twr, "swr_inv": t.swr_inv, "direction": t.direction,
             "contamination_pct": t.contamination_pct} for t in scan.truth]


def synth_summary(scan: SynthScan, written: Sequence[Path], gains: Sequence[float],
                  phase_lags_deg: Sequence[float]) -> dict[str, Any]:
    """What ``labctl scan synth`` reports: the files written, the spec, the truth."""
    spec = scan.spec
    return {"procedure": "scan-synth", "files": [str(p) for p in written], "k": spec.k,
            "kind": spec.kind, "quantity": spec.quantity, "noise": spec.noise,
            "gains": gains, "phase_lags_deg": phase_lags_deg, "freq_Hz": spec.freq_hz,
            "points": len(scan.nodes), "truth": truth_rows(scan)}

"""The levitation-gap model a command hands to the procedures: a film table, the bench's mass.

The lift comes from a lift/torque table of the Reynolds solver (``sim/table.py``): the shipped
one for the default stator (r 50-75 mm, k = 11, air), else the file of ``--film-table``
(``labctl sim table -o FILE``); a table made for another geometry is refused. Only the CLI
layer may import ``sim``; procedures get :class:`procedures.gap.GapModel`.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

#: the fluid the tables are solved for (docs/simulator.md), Pa s and Pa
NOMINAL_FLUID = {"mu": 1.81e-5, "pa": 101325.0}


def film_table(stator: dict[str, Any], path: Path | None) -> Any:
    """The lift/torque table for the bench's stator (``sim.table.FilmTable``).

    Raises
    ------
    InputError
        The file is not a table, or the table (the shipped one without ``path``) was made
        for another geometry: the message says which attribute and how to make one.
    """
    from labctl.core.errors import InputError
    from sim.table import FilmTable, default_table

    table = FilmTable.load(path) if path is not None else default_table()
    geometry = {"r_in": stator["r_in_m"], "r_out": stator["r_out_m"], "k": stator["k"]}
    try:
        table.check_matches(geometry, NOMINAL_FLUID)
    except InputError as exc:
        if path is not None:
            raise
        raise InputError(
            "the shipped film table fits the default stator only (r_in 0.05 m, r_out 0.075 m, "
            f"k 11): {exc.message}",
            hint=f"make a table for this stator, `labctl sim table --r-in {stator['r_in_m']:g} "
                 f"--r-out {stator['r_out_m']:g} --k {stator['k']} -o FILE`, and pass "
                 "--film-table FILE") from None
    return table


def gap_model(table: Any, mass_kg: float, freq_hz: float):  # -> procedures.gap.GapModel
    """The lift balance at ``freq_hz``: the table's lift (NaN outside its gaps, +inf in its
    excluded corner of near-touching crests), the rotor mass, the gaps covered (m)."""
    import numpy as np

    from procedures.gap import GapModel

    scale = math.sqrt(freq_hz / table.freq)  # gaps at freq_hz that map onto the table's

    def film(af_m: Any, ab_m: Any, gap_m: Any) -> tuple[Any, Any]:
        lift, torque = table.forces(af_m, ab_m, gap_m, freq_hz=freq_hz, outside="nan")
        af, ab, gap = np.broadcast_arrays(np.abs(np.asarray(af_m)), np.abs(np.asarray(ab_m)),
                                          np.asarray(gap_m, float))
        corner = (af + ab > table.closure_max * gap) & (gap / scale >= table.h0[0]) \
            & (gap / scale <= table.h0[-1])
        return np.where(np.isnan(lift) & corner, np.inf, lift), torque

    # the table's gap h_eq = gap sqrt(f_table / f) (sim.table's similarity): gap = h_eq scale
    lo = float(table.h0[0]) * scale * (1 + 1e-9)
    hi = float(table.h0[-1]) * scale * (1 - 1e-9)
    return GapModel(film, float(mass_kg), (lo, hi), str(table.path))


def tolerances(loaded: Any, freq_hz: float, doublet: Any):  # -> procedures.gap.GapTolerances
    """The bench file's stated tolerances for the gap's range (99 %)."""
    from procedures.gap import GapTolerances, contamination_common
    from procedures.twrbound import contamination_coupling

    st, sens = loaded.config.stator, loaded.config.sensors
    t = float(st["contamination_tolerance"])
    common = contamination_common(t, freq_hz, doublet)
    mix = contamination_coupling(t, freq_hz, doublet)
    known = math.isfinite(common) and math.isfinite(mix)
    return GapTolerances(gain=float(sens["gain_tolerance"]),
                         contamination_common=common if known else math.nan,
                         contamination_mix=mix if known else math.nan,
                         confidence=0.99, k=int(st["k"]))


def table_or_note(loaded: Any, path: Path | None, gap_um: float | None) -> tuple[Any, str]:
    """The film table for a command that shows the gap, or None and why (a note); refused
    (InputError) when the gap is asked for (``gap_um``) and there is no table for it."""
    from labctl.core.errors import InputError

    if gap_um is not None and not (math.isfinite(gap_um) and gap_um > 0):
        raise InputError(f"--gap-um {gap_um:g}: a gap must be > 0 um")
    try:
        return film_table(dict(loaded.config.stator), path), ""
    except InputError as exc:
        if gap_um is not None or path is not None:
            raise
        return None, f"{exc.message} ({exc.hint})"


def print_gap(summ: dict[str, Any], err: Any) -> None:
    """The gap lines of ``calibrate`` and ``bench info`` (stderr)."""
    from procedures.gap import format_gap

    at, rng = summ.get("gap_at"), summ.get("gap_range_at") or {}
    if not at:
        err.print(f"levitation gap: unknown ({summ.get('gap_note')})")
        return
    parts = [f"u = {k}: {format_gap(at[k], *(rng.get(k) or (None, None)))}"
             for k in ("-1", "0", "1")]
    err.print(f"levitation gap (film model, rotor {summ['rotor_mass_kg']:g} kg; 99 % range "
              f"of the truth): {', '.join(parts)}")
    terms = summ.get("gap_terms") or {}
    if terms:
        err.print("  amplitude error behind the range: " + ", ".join(
            f"{n} {v * 100:.1f} %" if v is not None else f"{n} not known (no resonance: "
            "run `labctl resonance`), left out" for n, v in terms.items())
            + f" ({summ.get('gap_dominant')} dominates)")
    lvl, req = summ.get("level_rms_m"), summ.get("gap_request_m")
    if lvl is not None:
        err.print(f"  drive level: RMS wave amplitude {lvl * 1e6:.3f} um along the path"
                  + (f" (levelled for --gap-um {req * 1e6:g})" if req else ""))


def stored_gap(loaded: Any, entry: dict[str, Any] | None, path: Path | None) -> dict[str, Any]:
    """The gap of a stored calibration, from its verified waves (nothing is driven): the
    summary of :func:`procedures.gap.summary`, with ``gap_note`` saying why when unknown."""
    from procedures.gap import gaps_from_entry, summary

    level = (entry or {}).get("level") or {}
    rms, req = level.get("rms_m"), level.get("gap_request_m")
    rms = math.nan if rms is None else float(rms)
    if entry is None:
        return summary(None, rms, req, None, "no calibration")
    table, note = table_or_note(loaded, path, None)
    if table is None:
        return summary(None, rms, req, None, note)
    st = loaded.config.stator
    freq = float(entry.get("freq_hz") or st["nominal_freq_Hz"])
    doublet = entry.get("doublet")
    model = gap_model(table, loaded.config.rotor["mass_kg"], freq)
    est = gaps_from_entry(model, entry, tolerances(
        loaded, freq, tuple(tuple(d) for d in doublet) if doublet else None))
    return summary(est, rms, req, model, "" if est is not None else
                   "the calibration stores no verified waves (made by an earlier labctl): "
                   "re-run `labctl calibrate`")


def gap_line(results: dict[str, Any]) -> str | None:
    """One line of text for the gap a run stored: a calibration's ``gap_at`` (with the range
    of the truth), a sweep's ``gap_range_m``; None when it stored neither."""
    from procedures.gap import format_gap

    at, rng = results.get("gap_at"), results.get("gap_range_at") or {}
    if at:
        return ", ".join(f"u = {k}: {format_gap(at.get(k), *(rng.get(k) or (None, None)))}"
                         for k in ("-1", "0", "1"))
    span = results.get("gap_range_m")
    if span:
        return f"{span[0] * 1e6:.1f}..{span[1] * 1e6:.1f} um along the swept u"
    return None

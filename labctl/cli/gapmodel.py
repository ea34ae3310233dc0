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
        corner = (af + ab > table.closure_max * gap) & (gap * scale >= table.h0[0]) \
            & (gap * scale <= table.h0[-1])
        return np.where(np.isnan(lift) & corner, np.inf, lift), torque

    lo = float(table.h0[0]) / scale * (1 + 1e-9)
    hi = float(table.h0[-1]) / scale * (1 - 1e-9)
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

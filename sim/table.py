"""Lift/torque tables of the squeeze-film solver, and their interpolation (the emulator's film).

Public API
----------
:class:`TableSpec` what to tabulate; :func:`table_points` the solver calls it needs;
:func:`compute_table` runs them (local processes or a Dask cluster); :func:`write_table`
stores the HDF5 file; :class:`FilmTable` loads one (``FilmTable.load(path)``) and interpolates
``forces(af_m, ab_m, gap_m) -> (lift_N, torque_Nm)``; :func:`default_table` is the cached table
shipped for the default bench (``sim/data/film_table_default.h5``).

The grid
--------
Three axes: the mean gap ``h0`` (log-spaced), the peak gap closure ``c = (|A_f| + |A_b|) / h0``
and the signed inverse standing-wave ratio ``s = (|A_f| - |A_b|) / (|A_f| + |A_b|)``
(docs/waves.md),
i.e. ``A_f / h0 = c (1 + s) / 2`` and ``A_b / h0 = c (1 - s) / 2`` (both stored too). In the
``(A_f/h0, A_b/h0)`` plane this is the triangle ``A_f + A_b <= c_max h0`` mapped onto a
rectangle, so no node sits where the gap closes: the excluded corner is ``A_f + A_b > c_max h0``
(default ``c_max = 0.9``; beyond it the table grid's own error passes 1 %, solve()'s default
grid stops converging near 0.95 and the rotor touches the crests at 1). Queries there are
refused (or NaN with ``outside="nan"``).
Only ``s >= 0`` is solved: swapping A_f and A_b keeps the lift and reverses the torque, a
symmetry the discretisation keeps exactly (tests/test_squeeze.py).

Nodes: ``c_i = (i - 1/2) c_max / (n_c - 1/2)`` and ``s_j = (j - 1/2) / (n_s - 1/2)``, so that
mirrored about 0 (see below) each axis is uniformly spaced; ``c = 0`` and ``s = 0`` need no node.

Interpolation
-------------
Tensor-product cubic splines (not-a-knot) of two normalised, slowly varying functions:

* ``lift = p_a A F_inf(a, b) S_L(h0) * L_hat``, with ``A`` the annulus area,
  ``F_inf = sqrt(1 + 1.5 (a^2 + b^2)) <1 / sqrt(1 - e(theta)^2)>_theta - 1`` the
  infinite-squeeze-number mean gauge pressure (``e(theta) = |a e^{-ik theta} + b e^{ik theta}|``
  is the local amplitude; ``P H`` is constant in time at each point and ``<H^3 P^2> = 1 + 1.5
  (a^2 + b^2)`` in the interior), ``= (2/pi) K(m) / sqrt(1 - (a - b)^2)`` with
  ``m = 4ab / (1 - (a - b)^2)``; and ``S_L = s_k^2 / (1 + s_k^2)`` the strip theory's
  dependence on the strip squeeze number ``s_k = 12 mu omega / (p_a h0^2 kappa^2)``,
  ``kappa = k / r_mean``. ``F_inf`` takes out the blow-up as the crest nears the rotor.
* ``torque = p_a A r_mean (h0 kappa / 4) (a^2 - b^2) S_T(h0) * T_hat``, ``S_T = s_k/(1 + s_k^2)``
  (the strip shear of docs/simulator.md). Torque is odd under the swap and even in each
  amplitude, so it is divisible by ``a^2 - b^2``; ``T_hat`` is smooth and even in ``s``.

``L_hat`` and ``T_hat`` are even in ``c`` (the forces depend on ``|A|^2``) and in ``s`` (the
swap), so their splines in ``c`` and ``s`` are built on the nodes mirrored about 0: the
interpolant is even there, and exact zeros (no wave, no torque of a standing wave) come out
exactly. In ``log h0`` the spline is not-a-knot on the nodes. Accuracy against direct solves at
off-grid points: docs/simulator.md ("Lift/torque table") and tests/test_film_table.py.

Phases: the period-averaged lift and torque depend only on ``|A_f|`` and ``|A_b|``. With
``A_f = |A_f| e^{i alpha}``, ``A_b = |A_b| e^{i beta}`` the shift ``t -> t - (alpha + beta) /
(2 omega)``, ``theta -> theta + (alpha - beta) / (2k)`` makes both real; period averages and
integrals over the (axisymmetric) annulus do not change under time shifts and rotations
(a direct solve with complex amplitudes agrees to the steady-state tolerance, tests).

Frequency: the nondimensional problem depends on the gap only through
``sigma = 12 mu omega r_out^2 / (p_a h0^2)``, lift is ``p_a r_out^2`` times a function of
(sigma, A/h0) and torque ``h0 p_a r_out^2 / 2`` times one. A drive frequency ``f`` other than the
table's ``f_t`` is therefore exact by similarity: ``h_eq = h sqrt(f_t / f)`` at the same ``A/h``,
torque scaled by ``h / h_eq`` (``forces(..., freq_hz=f)``).

Only numpy at module level (scipy and h5py are imported where used).
"""

from __future__ import annotations

import functools
import math
import os
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from labctl.core.errors import CriterionNotMet, InputError

TABLE_FORMAT = "labctl-film-table"
TABLE_FORMAT_VERSION = 1
#: the table shipped in the package for the default bench
DEFAULT_TABLE = Path(__file__).resolve().parent / "data" / "film_table_default.h5"

#: solver grid of the tables: finer than solve()'s default in theta and time, because the
#: table is made once and used everywhere (<= ~1 % at the corners of the range, see the docs)
TABLE_NR, TABLE_NTH, TABLE_NSTEPS = 32, 32, 64

#: relative tolerance of check_matches on float attributes
MATCH_RTOL = 1e-6


@dataclass(frozen=True)
class TableSpec:
    """What to tabulate: geometry, fluid, solver grid and table axes (SI units).

    Attributes
    ----------
    r_in, r_out : float
        Annulus radii, m.
    k : int
        Nodal diameters (>= 1).
    freq : float
        Excitation frequency, Hz.
    mu, pa : float
        Gas viscosity (Pa s) and ambient pressure (Pa).
    nr, nth, nsteps : int
        Solver grid: radial intervals, theta nodes per wavelength, time steps per period.
    tol : float
        Periodic-steady-state tolerance of every solve.
    h0_min, h0_max : float
        Gap range, m (log-spaced nodes).
    h0_points, amp_points, swr_points : int
        Nodes in h0, in the closure c and in SWR^-1 (s >= 0).
    closure_max : float
        Largest peak closure (|A_f| + |A_b|) / h0 tabulated (< 1: the gap must not close).
    """

    r_in: float = 0.05
    r_out: float = 0.075
    k: int = 11
    freq: float = 28000.0
    mu: float = 1.81e-5
    pa: float = 101325.0
    nr: int = TABLE_NR
    nth: int = TABLE_NTH
    nsteps: int = TABLE_NSTEPS
    tol: float = 1e-9
    h0_min: float = 5e-6
    h0_max: float = 200e-6
    h0_points: int = 15
    amp_points: int = 8
    swr_points: int = 6
    closure_max: float = 0.9

    def validate(self) -> None:
        """Raise :class:`InputError` naming the first bad field."""
        for name in ("r_in", "r_out", "freq", "mu", "pa", "tol", "h0_min", "h0_max",
                     "closure_max"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise InputError(f"table {name} = {v!r} must be a finite positive number",
                                 hint="SI units: metres, Hz, Pa s, Pa")
        if self.r_in >= self.r_out:
            raise InputError(f"table r_in = {self.r_in:g} m must be smaller than r_out = "
                             f"{self.r_out:g} m")
        if isinstance(self.k, bool) or not isinstance(self.k, int) or self.k < 1:
            raise InputError(f"table k = {self.k!r} must be an integer >= 1",
                             hint="the table splits the wave into A_f and A_b, which needs k >= 1")
        if self.h0_min >= self.h0_max:
            raise InputError(f"table h0_min = {self.h0_min:g} m must be below h0_max = "
                             f"{self.h0_max:g} m")
        if not self.closure_max < 1.0:
            raise InputError(f"table closure_max = {self.closure_max:g} must be < 1 (at 1 the "
                             "wave crest touches the rotor)", hint="use 0.9 (the default)")
        for name, lo in (("h0_points", 4), ("amp_points", 3), ("swr_points", 3)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= 200:
                raise InputError(f"table {name} = {v!r} must be an integer in [{lo}, 200]",
                                 hint="cubic interpolation needs at least 4 nodes per axis "
                                      "(3 for the mirrored amplitude axes)")
        for name in ("nr", "nth", "nsteps"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise InputError(f"table {name} = {v!r} must be a positive integer")

    def axes(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(h0 nodes m, closure nodes, SWR^-1 nodes), see the module docstring."""
        h0 = np.geomspace(self.h0_min, self.h0_max, self.h0_points)
        c = (np.arange(1, self.amp_points + 1) - 0.5) * self.closure_max / (self.amp_points - 0.5)
        s = (np.arange(1, self.swr_points + 1) - 0.5) / (self.swr_points - 0.5)
        c[-1], s[-1] = self.closure_max, 1.0  # exact end points (no rounding past the range)
        return h0, c, s


def amplitudes(c: Any, s: Any) -> tuple[np.ndarray, np.ndarray]:
    """(A_f/h0, A_b/h0) of closure ``c`` and SWR^-1 ``s`` (broadcast)."""
    c = np.asarray(c, dtype=float)
    s = np.asarray(s, dtype=float)
    return 0.5 * c * (1.0 + s), 0.5 * c * (1.0 - s)


def table_points(spec: TableSpec) -> list[dict[str, Any]]:
    """Keyword arguments of :func:`sim.squeeze.solve` for every table node.

    Each dict also carries ``index`` = (i_h0, i_c, i_s). Ordered expensive first (small gaps,
    large closure) so that parallel runs do not end on one long solve.
    """
    spec.validate()
    h0, c, s = spec.axes()
    pts = []
    for i, h in enumerate(h0):
        for j, cj in enumerate(c):
            for m, sm in enumerate(s):
                a, b = amplitudes(cj, sm)
                pts.append({"index": (i, j, m), "r_in": spec.r_in, "r_out": spec.r_out,
                            "h0": float(h), "af": float(a) * float(h), "ab": float(b) * float(h),
                            "k": spec.k, "freq": spec.freq, "mu": spec.mu, "pa": spec.pa,
                            "nr": spec.nr, "nth": spec.nth, "nsteps": spec.nsteps,
                            "tol": spec.tol})
    pts.sort(key=lambda p: (p["index"][0], -p["index"][1]))
    return pts


def table_chains(spec: TableSpec) -> list[list[dict[str, Any]]]:
    """The table's nodes in chains of neighbours, each solved in order with warm starts.

    Two chains per gap (the solver grid depends on the gap only through sigma, so a chain
    shares its grid): the lower and the upper half of the closure nodes, each snaking through
    (closure, SWR^-1) so that each node starts from its neighbour's periodic state
    (:func:`solve_chain`). Halves rather than whole gaps so that the units are small enough to
    keep two workers busy to the end (a unit is ~1/30 of the table; the extra cold start costs
    ~2 %); the upper halves (larger closures, more periods) come first, so that no long unit
    starts last. The chains, not the nodes, are the units of parallel work, so that serial,
    local-process and Dask runs compute exactly the same table.
    """
    by_gap: dict[int, list[dict[str, Any]]] = {}
    for p in table_points(spec):
        by_gap.setdefault(p["index"][0], []).append(p)
    split = (spec.amp_points + 1) // 2
    upper, lower = [], []
    for i in sorted(by_gap):
        pts = by_gap[i]
        pts.sort(key=lambda p: (p["index"][1],
                                p["index"][2] if p["index"][1] % 2 == 0 else -p["index"][2]))
        lower.append([p for p in pts if p["index"][1] < split])
        upper.append([p for p in pts if p["index"][1] >= split])
    return [c for c in upper + lower if c]


def solve_entry(point: Mapping[str, Any], initial: Any = None) -> tuple[dict[str, Any], Any]:
    """Solve one table node, optionally warm-started from a neighbour's ``SqueezeResult``.

    Returns (the node's record, the solver result or None when it failed). The record has
    ``index``, ``lift_N``, ``torque_Nm``, ``error_lift``, ``error_torque``, ``periods``,
    ``wall_s``, ``ok`` and, when the solver failed, ``error`` (the message).
    """
    from sim.squeeze import SolverDidNotConverge, solve

    kw = {key: v for key, v in point.items() if key != "index"}
    out: dict[str, Any] = {"index": tuple(point["index"])}
    try:
        r = solve(**kw, error_estimate=True, initial=initial)
    except (SolverDidNotConverge, InputError) as exc:
        nan = float("nan")
        out.update(ok=False, error=exc.message, lift_N=nan, torque_Nm=nan, error_lift=nan,
                   error_torque=nan, periods=-1, wall_s=nan)
        return out, None
    out.update(ok=True, lift_N=r.lift_N, torque_Nm=r.torque_Nm, error_lift=r.error_lift,
               error_torque=r.error_torque, periods=r.periods, wall_s=r.wall_s)
    return out, r


def solve_chain(chain: list[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """Solve a chain of neighbouring nodes in order, each warm-started from the previous
    solution (module level: picklable for processes and Dask workers).

    A warm start changes only where the iterations begin: each node is the same fixed point
    to the solver's tolerance as a cold solve (1e-9 on Q per period; measured against cold
    solves in docs/simulator.md). A failed node restarts the chain cold.
    """
    results = []
    previous = None
    for point in chain:
        record, previous = solve_entry(point, previous)
        results.append(record)
    return results


def _run_local(chains: list[list[dict]], workers: int,
               progress: Callable[[int], None]) -> list[dict]:
    if workers <= 0:
        workers = os.cpu_count() or 1
    workers = max(1, min(workers, len(chains)))
    if workers == 1:
        results = []
        for chain in chains:
            results.extend(solve_chain(chain))
            progress(len(chain))
        return results
    from concurrent.futures import ProcessPoolExecutor, as_completed

    results = []
    with ProcessPoolExecutor(max_workers=workers) as pool:
        futures = [pool.submit(solve_chain, chain) for chain in chains]
        for fut in as_completed(futures):
            done = fut.result()
            results.extend(done)
            progress(len(done))
    return results


def dask_missing_error() -> InputError:
    """The error for ``--scheduler`` without dask.distributed installed."""
    return InputError("--scheduler needs dask.distributed, which is not installed",
                      hint="install it with `pip install dask distributed` (here: "
                           "`.venv/bin/pip install dask distributed`, the same as the "
                           "dask 'distributed' extra); the workers need labctl installed "
                           "too")


def _run_dask(chains: list[list[dict]], scheduler: Any,
              progress: Callable[[int], None]) -> list[dict]:
    try:
        from dask.distributed import Client, as_completed
    except ImportError:
        raise dask_missing_error() from None
    own = not hasattr(scheduler, "submit")  # an address (or a cluster), not a Client
    try:
        client = Client(scheduler, timeout=20) if own else scheduler
    except (OSError, TimeoutError) as exc:
        raise InputError(f"--scheduler {scheduler}: cannot connect to the Dask scheduler "
                         f"({type(exc).__name__}: {exc})",
                         hint="start one with `dask scheduler` and workers with "
                              "`dask worker tcp://HOST:8786`, or omit --scheduler") from None
    try:
        # pure=False: every node is a distinct solve (no deduplication by argument hashing)
        futures = client.map(solve_chain, chains, pure=False)
        results = []
        for fut in as_completed(futures):
            done = fut.result()
            results.extend(done)
            progress(len(done))
        return results
    finally:
        if own:
            client.close()


@dataclass
class TableData:
    """A computed table (SI units), before it is written to HDF5."""

    spec: TableSpec
    h0: np.ndarray
    closure: np.ndarray
    swr_inv: np.ndarray
    lift: np.ndarray          # (n_h0, n_c, n_s), N
    torque: np.ndarray        # N m
    error_lift: np.ndarray    # relative Richardson estimates of the solver
    error_torque: np.ndarray
    periods: np.ndarray
    wall_s: np.ndarray
    failures: list[dict] = field(default_factory=list)
    wall_total_s: float = 0.0


def compute_table(spec: TableSpec, *, workers: int = 0, scheduler: Any = None,
                  progress: Callable[[int], None] | None = None) -> TableData:
    """Solve every node of the table.

    Parameters
    ----------
    spec : TableSpec
    workers : int
        Local worker processes (0 = one per core, 1 = serial in this process); ignored with a
        scheduler.
    scheduler : str or dask.distributed.Client, optional
        Dask scheduler address (``tcp://HOST:PORT``) or a connected client: run the nodes on
        that cluster instead of local processes.
    progress : callable, optional
        Called with the number of nodes just finished after each chain (half the closure
        nodes of one gap, :func:`table_chains`).

    Returns
    -------
    TableData
        ``failures`` lists the nodes the solver refused or could not converge (their values
        are NaN); :func:`write_table` refuses an incomplete table.
    """
    chains = table_chains(spec)
    tick = progress or (lambda n: None)
    t0 = time.perf_counter()
    if scheduler is None:
        results = _run_local(chains, workers, tick)
    else:
        results = _run_dask(chains, scheduler, tick)
    h0, c, s = spec.axes()
    shape = (h0.size, c.size, s.size)
    arrays = {name: np.full(shape, np.nan) for name in
              ("lift_N", "torque_Nm", "error_lift", "error_torque", "wall_s")}
    periods = np.full(shape, -1, dtype=np.int64)
    failures = []
    for r in results:
        idx = tuple(r["index"])
        for name, arr in arrays.items():
            arr[idx] = r[name]
        periods[idx] = r["periods"]
        if not r["ok"]:
            failures.append({"h0": float(h0[idx[0]]), "closure": float(c[idx[1]]),
                             "swr_inv": float(s[idx[2]]), "error": r["error"]})
    return TableData(spec, h0, c, s, arrays["lift_N"], arrays["torque_Nm"],
                     arrays["error_lift"], arrays["error_torque"], periods, arrays["wall_s"],
                     failures, time.perf_counter() - t0)


def write_table(data: TableData, path: str | os.PathLike, *, command: str = "") -> Path:
    """Write the table to HDF5 (atomically: a temporary file renamed into place).

    Layout: datasets ``h0`` (m), ``closure``, ``swr_inv``, ``af_over_h0``, ``ab_over_h0``
    (``1``), ``lift`` (N), ``torque`` (N m), ``error_lift``, ``error_torque`` (1),
    ``periods``, ``wall_s`` (s), each with a ``units`` attribute; root attributes: the
    geometry (``r_in``, ``r_out`` m, ``k``, ``freq`` Hz), the fluid (``mu`` Pa s, ``pa`` Pa),
    the solver grid (``nr``, ``nth``, ``nsteps``, ``tol``), ``solver_version``, the axes
    (``h0_min`` ... ``closure_max`` and the node arrays ``axis_h0``, ``axis_closure``,
    ``axis_swr_inv``), ``format``, ``format_version``, ``created``, ``command``.
    """
    import datetime

    import h5py

    from sim.squeeze import SOLVER_VERSION

    if data.failures:
        first = data.failures[0]
        raise CriterionNotMet(
            f"{len(data.failures)} table node(s) failed, e.g. h0 = {first['h0']:g} m, closure "
            f"{first['closure']:g}, SWR^-1 {first['swr_inv']:g}: {first['error']}",
            hint="lower --closure-max or refine the solver grid (--nr/--nth/--nsteps)")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    spec = data.spec
    af, ab = amplitudes(data.closure[:, None], data.swr_inv[None, :])
    with h5py.File(tmp, "w") as f:
        attrs = f.attrs
        attrs["format"] = TABLE_FORMAT
        attrs["format_version"] = TABLE_FORMAT_VERSION
        attrs["solver_version"] = SOLVER_VERSION
        for key, value in asdict(spec).items():
            attrs[key] = value
        attrs["units"] = ("r_in, r_out, h0_min, h0_max: m; freq: Hz; mu: Pa s; pa: Pa; "
                          "closure, swr_inv: 1")
        attrs["axes"] = np.array(["h0", "closure", "swr_inv"], dtype=h5py.string_dtype())
        attrs["axis_h0"] = data.h0
        attrs["axis_closure"] = data.closure
        attrs["axis_swr_inv"] = data.swr_inv
        attrs["created"] = datetime.datetime.now(datetime.timezone.utc).isoformat(
            timespec="seconds")
        attrs["command"] = command
        attrs["wall_total_s"] = data.wall_total_s
        attrs["description"] = (
            "Period-averaged squeeze-film lift (Eq. 20) and torque (Eq. 21, stationary rotor, "
            "positive toward +theta) from sim.squeeze.solve at every (h0, closure, swr_inv): "
            "A_f = closure (1 + swr_inv) h0 / 2, A_b = closure (1 - swr_inv) h0 / 2. "
            "swr_inv < 0 follows by symmetry (lift even, torque odd). Interpolate with "
            "sim.table.FilmTable.")
        for name, arr, units in (("h0", data.h0, "m"), ("closure", data.closure, "1"),
                                 ("swr_inv", data.swr_inv, "1"), ("af_over_h0", af, "1"),
                                 ("ab_over_h0", ab, "1"), ("lift", data.lift, "N"),
                                 ("torque", data.torque, "N m"),
                                 ("error_lift", data.error_lift, "1"),
                                 ("error_torque", data.error_torque, "1"),
                                 ("periods", data.periods, "1"), ("wall_s", data.wall_s, "s")):
            ds = f.create_dataset(name, data=arr)
            ds.attrs["units"] = units
        f["lift"].attrs["long_name"] = "period-averaged lift, Eq. 20"
        f["torque"].attrs["long_name"] = "period-averaged torque on a stationary rotor, Eq. 21"
        f["error_lift"].attrs["long_name"] = "solver's relative Richardson error estimate"
        f["error_torque"].attrs["long_name"] = "solver's relative Richardson error estimate"
    os.replace(tmp, path)
    return path


# ---------------------------------------------------------------------------------------------
# interpolation


def infinite_sigma_gauge(a: Any, b: Any) -> np.ndarray:
    """Interior mean gauge pressure / p_a at infinite squeeze number, amplitudes a, b (of h0).

    ``sqrt(1 + 1.5 (a^2 + b^2)) (2/pi) K(m) / sqrt(1 - (a - b)^2) - 1``,
    ``m = 4ab / (1 - (a - b)^2)`` (module docstring); ``= sqrt((1 + 1.5 e^2)/(1 - e^2)) - 1``
    for one travelling wave (docs/simulator.md, "Theory anchors"). Requires ``a + b < 1``.
    """
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    den = 1.0 - (a - b) ** 2
    m = 4.0 * a * b / den
    mean_inv_h = (2.0 / math.pi) * ellipk(m) / np.sqrt(den)
    return np.sqrt(1.0 + 1.5 * (a * a + b * b)) * mean_inv_h - 1.0


class _Geometry:
    """The analytic factors the interpolated functions are normalised by."""

    def __init__(self, r_in: float, r_out: float, k: int, freq: float, mu: float, pa: float):
        self.pa = pa
        self.area = math.pi * (r_out**2 - r_in**2)
        self.r_mean = 0.5 * (r_in + r_out)
        self.kappa = k / self.r_mean
        self.c_s = 12.0 * mu * 2.0 * math.pi * freq / (pa * self.kappa**2)  # s_k = c_s / h0^2

    def lift_scale(self, h0: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        sk = self.c_s / h0**2
        return self.pa * self.area * infinite_sigma_gauge(a, b) * sk**2 / (1.0 + sk**2)

    def torque_scale(self, h0: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        sk = self.c_s / h0**2
        return (self.pa * self.area * self.r_mean * 0.25 * h0 * self.kappa * (a * a - b * b)
                * sk / (1.0 + sk**2))


def ellipk(m: Any) -> np.ndarray:
    """Complete elliptic integral of the first kind K(m), parameter m = k^2 in [0, 1).

    ``pi / (2 AGM(1, sqrt(1 - m)))``: the arithmetic-geometric mean converges quadratically,
    so a few iterations reach rounding (agrees with ``scipy.special.ellipk`` to 1e-15
    relative, tests/test_film_table.py). Computed here because importing scipy.special costs
    a bench command ~0.3 s at start-up; m >= 1 gives inf, as scipy's does.
    """
    m = np.asarray(m, dtype=float)
    a = np.ones_like(m)
    with np.errstate(invalid="ignore"):
        b = np.sqrt(1.0 - m)
    for _ in range(60):
        if np.all(np.abs(a - b) <= 4e-16 * a):
            break
        a, b = 0.5 * (a + b), np.sqrt(a * b)
    with np.errstate(divide="ignore"):
        return np.where(m < 1.0, math.pi / (2.0 * a), np.inf)


def _not_a_knot(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Second derivatives of the not-a-knot cubic splines through the cardinal data.

    Returns ``M`` (n, n), column j the second derivatives at the nodes of the spline through
    ``y = e_j``, and the interval widths. Continuity of the second derivative at the interior
    nodes, and of the third at ``x[1]`` and ``x[-2]`` (not-a-knot), as scipy's CubicSpline;
    ``n >= 4``.
    """
    n = x.size
    if n < 4:
        raise ValueError(f"a not-a-knot cardinal spline needs >= 4 nodes, got {n}")
    h = np.diff(x)
    lhs = np.zeros((n, n))
    rhs = np.zeros((n, n))
    eye = np.eye(n)
    for i in range(1, n - 1):
        lhs[i, i - 1:i + 2] = h[i - 1], 2.0 * (h[i - 1] + h[i]), h[i]
        rhs[i] = 6.0 * ((eye[i + 1] - eye[i]) / h[i] - (eye[i] - eye[i - 1]) / h[i - 1])
    lhs[0, :3] = h[1], -(h[0] + h[1]), h[0]
    lhs[-1, -3:] = h[-1], -(h[-2] + h[-1]), h[-2]
    return np.linalg.solve(lhs, rhs), h


def _cardinal(nodes: np.ndarray, mirrored: bool):
    """Callable x -> weights (len(x), len(nodes)) of the cubic spline through ``nodes``.

    The not-a-knot cubic spline (as ``scipy.interpolate.CubicSpline(bc_type="not-a-knot")``,
    to which tests/test_film_table.py compares it; outside the nodes the end cubics
    extrapolate). With ``mirrored`` the spline is built on ``-nodes[::-1], nodes`` with even
    data, so the interpolant is even in x; the weights of the mirrored nodes are folded back.
    Built with numpy alone: importing scipy.interpolate costs a bench command ~0.4 s.
    """
    n = nodes.size
    full = np.concatenate([-nodes[::-1], nodes]) if mirrored else np.asarray(nodes, float)
    second, h = _not_a_knot(full)
    eye = np.eye(full.size)

    def spline(x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=float)
        i = np.clip(np.searchsorted(full, x, side="right") - 1, 0, full.size - 2)
        hi = h[i][:, None]
        a = (full[i + 1][:, None] - x[:, None]) / hi
        b = 1.0 - a
        return (a * eye[i] + b * eye[i + 1]
                + ((a**3 - a) * second[i] + (b**3 - b) * second[i + 1]) * hi**2 / 6.0)

    if mirrored:
        def weights(x: np.ndarray) -> np.ndarray:
            w = spline(x)
            return w[:, n:] + w[:, :n][:, ::-1]
        return weights
    return spline


def _match_value(mapping: Mapping[str, Any], names: Iterable[str]) -> Any:
    for name in names:
        if name in mapping:
            return mapping[name]
    return None


#: bench-side names accepted by check_matches for each table attribute
_ALIASES = {"r_in": ("r_in", "r_in_m"), "r_out": ("r_out", "r_out_m"), "k": ("k",),
            "freq": ("freq", "freq_hz", "nominal_freq_Hz", "freq_Hz"),
            "mu": ("mu", "mu_air", "viscosity_Pa_s"), "pa": ("pa", "p_a", "ambient_Pa")}
_UNITS = {"r_in": "m", "r_out": "m", "k": "", "freq": "Hz", "mu": "Pa s", "pa": "Pa"}


class FilmTable:
    """A loaded lift/torque table and its interpolant (see the module docstring).

    Attributes
    ----------
    path : Path
    attrs : dict
        The file's root attributes (geometry, fluid, grid, solver version, axes).
    h0, closure, swr_inv : ndarray
        The axes (m, 1, 1).
    lift, torque : ndarray
        The tabulated values (N, N m), shape (n_h0, n_closure, n_swr_inv).
    error_lift, error_torque : ndarray
        The solver's relative error estimates at the nodes.
    """

    def __init__(self, path: Path, attrs: dict[str, Any], arrays: dict[str, np.ndarray]):
        self.path = path
        self.attrs = attrs
        self.h0 = arrays["h0"]
        self.closure = arrays["closure"]
        self.swr_inv = arrays["swr_inv"]
        self.lift = arrays["lift"]
        self.torque = arrays["torque"]
        self.error_lift = arrays["error_lift"]
        self.error_torque = arrays["error_torque"]
        self.r_in = float(attrs["r_in"])
        self.r_out = float(attrs["r_out"])
        self.k = int(attrs["k"])
        self.freq = float(attrs["freq"])
        self.mu = float(attrs["mu"])
        self.pa = float(attrs["pa"])
        self.solver_version = str(attrs["solver_version"])
        self.closure_max = float(attrs["closure_max"])
        self._geo = _Geometry(self.r_in, self.r_out, self.k, self.freq, self.mu, self.pa)
        h = self.h0[:, None, None]
        a, b = amplitudes(self.closure[None, :, None], self.swr_inv[None, None, :])
        self._lift_hat = self.lift / self._geo.lift_scale(h, a, b)
        self._torque_hat = self.torque / self._geo.torque_scale(h, a, b)
        self._lift_flat = self._lift_hat.reshape(self.h0.size, -1)
        self._torque_flat = self._torque_hat.reshape(self.h0.size, -1)
        self._w_h = _cardinal(np.log(self.h0), mirrored=False)
        self._w_c = _cardinal(self.closure, mirrored=True)
        self._w_s = _cardinal(self.swr_inv, mirrored=True)

    # -- loading ------------------------------------------------------------------------------

    @classmethod
    def load(cls, path: str | os.PathLike) -> FilmTable:
        """Read a table written by :func:`write_table`; :class:`InputError` if it is not one."""
        import h5py

        path = Path(path)
        if not path.is_file():
            raise InputError(f"film table {path}: no such file",
                             hint="generate one with `labctl sim table -o FILE`")
        try:
            with h5py.File(path, "r") as f:
                attrs = {key: _plain(v) for key, v in f.attrs.items()}
                arrays = {name: np.asarray(f[name][()]) for name in
                          ("h0", "closure", "swr_inv", "lift", "torque", "error_lift",
                           "error_torque")}
        except (OSError, KeyError) as exc:
            raise InputError(f"film table {path}: not a readable lift/torque table ({exc})",
                             hint="generate one with `labctl sim table -o FILE`") from None
        if attrs.get("format") != TABLE_FORMAT:
            raise InputError(f"film table {path}: attribute 'format' is "
                             f"{attrs.get('format')!r}, not {TABLE_FORMAT!r}")
        if int(attrs.get("format_version", -1)) != TABLE_FORMAT_VERSION:
            raise InputError(f"film table {path}: format_version {attrs.get('format_version')}"
                             f" is not {TABLE_FORMAT_VERSION}", hint="regenerate the table")
        shape = (arrays["h0"].size, arrays["closure"].size, arrays["swr_inv"].size)
        if arrays["lift"].shape != shape or arrays["torque"].shape != shape:
            raise InputError(f"film table {path}: lift/torque shape {arrays['lift'].shape} does "
                             f"not match the axes {shape}")
        if not (np.all(np.isfinite(arrays["lift"])) and np.all(np.isfinite(arrays["torque"]))):
            raise InputError(f"film table {path}: contains NaN/inf entries",
                             hint="regenerate the table")
        return cls(path, attrs, arrays)

    # -- checks ------------------------------------------------------------------------------

    def check_matches(self, geometry: Mapping[str, Any],
                      fluid: Mapping[str, Any] | None = None) -> None:
        """Refuse the table unless its geometry and fluid are the bench's.

        Parameters
        ----------
        geometry : mapping
            ``r_in``, ``r_out`` (m), ``k``, ``freq`` (Hz); the bench's ``[stator]`` names
            (``r_in_m``, ``r_out_m``, ``nominal_freq_Hz``) are accepted too. Keys that are
            absent are not checked, but ``r_in``, ``r_out`` and ``k`` are required.
        fluid : mapping, optional
            ``mu`` (Pa s) and ``pa`` (Pa) (also ``mu_air``/``viscosity_Pa_s``,
            ``p_a``/``ambient_Pa``); absent keys are not checked.

        Raises
        ------
        InputError
            Naming the first attribute that does not match (relative tolerance 1e-6).
        """
        merged = {**(fluid or {}), **geometry}
        for attr in ("r_in", "r_out", "k", "freq", "mu", "pa"):
            value = _match_value(merged, _ALIASES[attr])
            if value is None:
                if attr in ("r_in", "r_out", "k"):
                    raise InputError(f"film table check: the bench gives no {attr} "
                                     f"(keys tried: {', '.join(_ALIASES[attr])})")
                continue
            mine = getattr(self, attr)
            if attr == "k":
                ok = int(value) == mine and float(value) == int(value)
            else:
                ok = math.isclose(float(value), mine, rel_tol=MATCH_RTOL)
            if not ok:
                unit = _UNITS[attr]
                raise InputError(
                    f"film table {self.path}: attribute '{attr}' = {mine:g} {unit} does not "
                    f"match the bench's {attr} = {float(value):g} {unit}".replace("  ", " "),
                    hint=f"generate a table for this bench: labctl sim table "
                         f"--{attr.replace('_', '-')} {float(value):g} ... -o FILE "
                         "(docs/simulator.md)")

    def covers(self, af_m: Any, ab_m: Any, gap_m: Any, *, freq_hz: float | None = None
               ) -> np.ndarray:
        """Boolean array: True where the query lies inside the table (no extrapolation)."""
        h_eq, a, b = self._reduce(af_m, ab_m, gap_m, freq_hz)
        return self._inside(h_eq, a + b)

    def _inside(self, h_eq: np.ndarray, c: np.ndarray) -> np.ndarray:
        slack = 1e-9
        return ((h_eq >= self.h0[0] * (1 - slack)) & (h_eq <= self.h0[-1] * (1 + slack))
                & (c <= self.closure_max * (1 + slack)) & np.isfinite(h_eq) & np.isfinite(c))

    def _reduce(self, af_m, ab_m, gap_m, freq_hz):
        af = np.abs(np.asarray(af_m, dtype=complex))
        ab = np.abs(np.asarray(ab_m, dtype=complex))
        gap = np.asarray(gap_m, dtype=float)
        af, ab, gap = np.broadcast_arrays(af, ab, gap)
        with np.errstate(divide="ignore", invalid="ignore"):
            # a non-positive gap is reported as a gap outside the range, not as a closure
            a = np.where(gap > 0, af / gap, 0.0)
            b = np.where(gap > 0, ab / gap, 0.0)
        if freq_hz is None:
            h_eq = gap.astype(float)
        else:
            if not (math.isfinite(freq_hz) and freq_hz > 0):
                raise InputError(f"freq_hz = {freq_hz!r} must be a positive frequency in Hz")
            h_eq = gap * math.sqrt(self.freq / float(freq_hz))
        return h_eq, a, b

    # -- interpolation -----------------------------------------------------------------------

    def forces(self, af_m: Any, ab_m: Any, gap_m: Any, *, freq_hz: float | None = None,
               outside: str = "raise") -> tuple[Any, Any]:
        """Interpolated period-averaged lift and torque.

        Parameters
        ----------
        af_m, ab_m : complex or array_like
            Forward / backward wave amplitudes, m (phases do not matter, module docstring).
        gap_m : float or array_like
            Mean gap h0, m. Broadcast against the amplitudes.
        freq_hz : float, optional
            Drive frequency (default: the table's); other frequencies by exact similarity.
        outside : {"raise", "nan"}
            Queries outside the table (gap outside [h0_min, h0_max] after the frequency
            similarity, or (|A_f| + |A_b|) / gap > closure_max): raise :class:`InputError`, or
            return NaN there (so a caller can fall back to another model).

        Returns
        -------
        lift_N, torque_Nm : float or ndarray
            Eq. 20 (N, > 0 pushes the rotor away) and Eq. 21 (N m, stationary rotor, positive
            toward +theta): scalars for scalar input.
        """
        if outside not in ("raise", "nan"):
            raise InputError(f"outside = {outside!r} must be 'raise' or 'nan'")
        h_eq, a, b = self._reduce(af_m, ab_m, gap_m, freq_hz)
        shape = h_eq.shape
        h_eq, a, b = h_eq.ravel(), a.ravel(), b.ravel()
        c = a + b
        inside = self._inside(h_eq, c)
        if not np.all(inside) and outside == "raise":
            i = int(np.argmin(inside))
            if not (math.isfinite(h_eq[i]) and math.isfinite(c[i])):
                raise InputError("af_m, ab_m and gap_m must be finite numbers (m); got NaN or "
                                 "inf", hint="check the wave amplitudes and the gap")
            gap_i = float(np.broadcast_to(np.asarray(gap_m, dtype=float), shape).ravel()[i])
            if not self.h0[0] * (1 - 1e-9) <= h_eq[i] <= self.h0[-1] * (1 + 1e-9):
                scaled = "" if freq_hz is None else f" (equivalent {h_eq[i]:.4g} m at the " \
                                                     f"table's {self.freq:g} Hz)"
                raise InputError(f"gap_m = {gap_i:.4g} m{scaled} is outside the film table's "
                                 f"range {self.h0[0]:.4g}..{self.h0[-1]:.4g} m ({self.path})",
                                 hint="pass outside='nan' to get NaN there, or generate a "
                                      "table with a wider --h0-min/--h0-max")
            raise InputError(f"(|af| + |ab|) / gap = {c[i]:.4g} exceeds the film table's "
                             f"closure_max {self.closure_max:g} (the wave crest nearly "
                             f"touches the rotor; {self.path})",
                             hint="reduce the amplitude or raise the gap; outside='nan' gives "
                                  "NaN there")
        lift = np.full(h_eq.shape, np.nan)
        torque = np.full(h_eq.shape, np.nan)
        if np.any(inside):
            hi, ai, bi = h_eq[inside], a[inside], b[inside]
            ci = ai + bi
            with np.errstate(invalid="ignore", divide="ignore"):
                si = np.where(ci > 0, (ai - bi) / ci, 0.0)
            # clip into the node span: the end points are exact nodes, slack is rounding only
            xh = np.clip(np.log(hi), math.log(self.h0[0]), math.log(self.h0[-1]))
            wh = self._w_h(xh)
            wc = self._w_c(np.minimum(ci, self.closure_max))
            ws = self._w_s(np.abs(si))
            # contract the gap axis with one matrix product, then the two amplitude axes
            wcs = (wc[:, :, None] * ws[:, None, :]).reshape(wc.shape[0], -1)
            l_hat = np.sum((wh @ self._lift_flat) * wcs, axis=1)
            t_hat = np.sum((wh @ self._torque_flat) * wcs, axis=1)
            lift[inside] = l_hat * self._geo.lift_scale(hi, ai, bi)
            torque_eq = t_hat * self._geo.torque_scale(hi, ai, bi)
            gap_flat = np.broadcast_to(np.asarray(gap_m, dtype=float), shape).ravel()[inside]
            torque[inside] = torque_eq * (gap_flat / hi)  # similarity: torque ~ h0 at fixed sigma
        lift = lift.reshape(shape)
        torque = torque.reshape(shape)
        if lift.ndim == 0:
            return float(lift), float(torque)
        return lift, torque

    def summary(self) -> dict[str, Any]:
        """JSON-ready description: geometry, fluid, grid, axes, solver error estimates."""
        keys = ("r_in", "r_out", "k", "freq", "mu", "pa", "nr", "nth", "nsteps", "tol",
                "h0_min", "h0_max", "h0_points", "amp_points", "swr_points", "closure_max",
                "solver_version", "created", "command")
        out = {key: self.attrs.get(key) for key in keys}
        out.update(path=str(self.path), max_error_lift=float(np.max(self.error_lift)),
                   max_error_torque=float(np.max(self.error_torque)))
        return out


def _plain(value: Any) -> Any:
    """h5py attribute -> plain Python (numpy scalars, bytes)."""
    if isinstance(value, bytes):
        return value.decode()
    if isinstance(value, np.ndarray):
        if value.dtype.kind in "OSU":
            return [v.decode() if isinstance(v, bytes) else str(v) for v in value.tolist()]
        return value
    if isinstance(value, np.generic):
        return value.item()
    return value


def offgrid_points(table: FilmTable, n: int, seed: int = 0) -> list[tuple[float, float, float]]:
    """``n`` query points (h0 m, closure, SWR^-1) midway between nodes in every axis.

    Cell midpoints are where spline interpolation errs most; cells are drawn at random
    (reproducible with ``seed``), the closure cell from the nodes above the first one.
    """
    rng = np.random.default_rng(seed)
    log_h = np.log(table.h0)
    out = []
    for _ in range(n):
        i = int(rng.integers(0, table.h0.size - 1))
        j = int(rng.integers(0, table.closure.size - 1))
        m = int(rng.integers(0, table.swr_inv.size - 1))
        out.append((float(np.exp(0.5 * (log_h[i] + log_h[i + 1]))),
                    float(0.5 * (table.closure[j] + table.closure[j + 1])),
                    float(0.5 * (table.swr_inv[m] + table.swr_inv[m + 1]))))
    return out


def compare_with_solver(table: FilmTable, points: Iterable[tuple[float, float, float]],
                        workers: int = 1) -> list[dict[str, float]]:
    """Interpolated against direct solves (on the table's own solver grid) at ``points``.

    Parameters
    ----------
    table : FilmTable
    points : iterable of (h0 m, closure, SWR^-1)
    workers : int
        Local processes for the solves (1 = serial).

    Returns
    -------
    list of dict
        ``h0``, ``closure``, ``swr_inv``, ``lift_N``, ``torque_Nm`` (direct), ``lift_table``,
        ``torque_table``, ``err_lift``, ``err_torque`` (relative, table / direct - 1).
    """
    pts = list(points)
    entries = []
    for idx, (h, c, s) in enumerate(pts):
        a, b = amplitudes(c, s)
        entries.append({"index": (idx,), "r_in": table.r_in, "r_out": table.r_out, "h0": h,
                        "af": float(a) * h, "ab": float(b) * h, "k": table.k,
                        "freq": table.freq, "mu": table.mu, "pa": table.pa,
                        "nr": int(table.attrs["nr"]), "nth": int(table.attrs["nth"]),
                        "nsteps": int(table.attrs["nsteps"]), "tol": float(table.attrs["tol"])})
    # independent points: one-node chains (cold solves)
    solved = sorted(_run_local([[e] for e in entries], workers, lambda n: None),
                    key=lambda r: r["index"])
    rows = []
    for e, r in zip(entries, solved, strict=True):
        lift_t, torque_t = table.forces(e["af"], e["ab"], e["h0"])
        rows.append({"h0": e["h0"], "closure": (e["af"] + e["ab"]) / e["h0"],
                     "swr_inv": (e["af"] - e["ab"]) / (e["af"] + e["ab"]),
                     "lift_N": r["lift_N"], "torque_Nm": r["torque_Nm"], "lift_table": lift_t,
                     "torque_table": torque_t, "err_lift": lift_t / r["lift_N"] - 1.0,
                     "err_torque": torque_t / r["torque_Nm"] - 1.0})
    return rows


@functools.lru_cache(maxsize=1)
def default_table() -> FilmTable:
    """The table shipped for the default bench (r 50-75 mm, k = 11, 28 kHz, air), loaded once.

    Callers must still :meth:`FilmTable.check_matches` it against their bench.
    """
    return FilmTable.load(DEFAULT_TABLE)

"""Reading and writing laser-vibrometer scans: the one adapter around pyuff and the CSV format.

Everything else in labctl sees plain dataclasses (:class:`ScanFile`, :class:`ScanRecord`,
:class:`Node`), never pyuff dictionaries. Two formats:

* **Universal File Format** (Polytec PSV exports), read and written with ``pyuff`` (2.5.x):
  dataset 58 / 58b "function at nodal DOF" (record 6: function type, response node and
  direction; records 7-8: abscissa; record 9: ordinate units), node coordinates from dataset 15
  or 2411, optional units from dataset 164.
* **CSV** (``docs/scan.md``): ``#`` metadata lines, one header row, then one row per point with
  ``point, x, y, z`` followed by either the complex amplitude at the drive frequency
  (``re, im``, optional ``sigma``) or the time samples ``s0, s1, ...``.

Function types (record 6 field 1) and what they mean for wave decomposition:

====  ==================  ===========================================================
1     time response       accepted: a PSV records each point triggered by the generator
3     cross spectrum      accepted: phase relative to the reference channel
4     FRF                 accepted: phase relative to the reference channel
12    spectrum            accepted if complex (triggered acquisition keeps the phase)
2, 9  auto spectrum, PSD  refused: magnitudes only, no phase reference
====  ==================  ===========================================================

Units: ordinate unit labels are parsed into a quantity (displacement, velocity, acceleration)
and a factor to SI; coordinates are metres unless dataset 164 (or the CSV ``coord_units``) says
otherwise. Every problem with a file raises :class:`~labctl.core.errors.InputError` naming the file
and, where it applies, the point (node) and the data set.

pyuff and numpy are imported inside the functions (this module may be imported cheaply).
"""

from __future__ import annotations

import csv
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from labctl.core.errors import InputError

__all__ = [
    "FUNC_KINDS",
    "Node",
    "ScanFile",
    "ScanRecord",
    "UnitInfo",
    "parse_unit",
    "read_csv",
    "read_scan",
    "read_uff",
    "write_csv",
    "write_uff",
]

#: UFF record 6 function type -> the kind of data it holds.
FUNC_KINDS = {0: "general", 1: "time", 2: "auto", 3: "cross", 4: "frf", 5: "transmissibility",
              6: "coherence", 9: "psd", 12: "spectrum"}
#: Kinds whose phase is referenced to the drive (usable for wave decomposition).
PHASE_KINDS = ("time", "spectrum", "frf", "cross", "phasor")
#: Largest magnitude a scan value may have: squares of sums of values this size stay finite
#: (a value of 1e308 overflowed the fit into an internal error), and no vibrometer measures
#: anything near it in any unit.
MAX_ABS_VALUE = 1e150
NO_PHASE = {"auto": "an auto-spectrum", "psd": "a power spectral density",
             "coherence": "a coherence"}

_LENGTH = {"m": 1.0, "mm": 1e-3, "um": 1e-6, "µm": 1e-6, "μm": 1e-6, "nm": 1e-9, "cm": 1e-2,
           "in": 0.0254}
#: Units an FRF / cross spectrum may be referenced to (record 10): voltage, force, current,
#: pressure.
_REFERENCE_UNITS = ("V", "N", "A", "Pa")
_QUANTITY_BY_POWER = {0: "displacement", 1: "velocity", 2: "acceleration"}
_SPEC_QUANTITY = {8: "displacement", 11: "velocity", 12: "acceleration"}
_SI_LABEL = {"displacement": "m", "velocity": "m/s", "acceleration": "m/s^2"}


@dataclass(frozen=True)
class UnitInfo:
    """A parsed ordinate unit.

    Attributes
    ----------
    quantity : str
        ``"displacement"``, ``"velocity"``, ``"acceleration"`` or ``"unknown"``.
    scale : float
        Factor to SI: value_SI = scale * value_file.
    si_label : str
        SI unit of the numerator (``m``, ``m/s``, ``m/s^2``; ``1`` when unknown).
    per : str
        Denominator unit of an FRF / cross spectrum (e.g. ``"V"``), ``""`` if none.
    label : str
        The label as written in the file.
    """

    quantity: str
    scale: float
    si_label: str
    per: str = ""
    label: str = ""

    @property
    def key(self) -> tuple[str, float, str]:
        """What two records must share to be in the same units."""
        return (self.quantity, round(self.scale, 15), self.per)

    @property
    def si_units(self) -> str:
        """Full SI units of the ordinate, e.g. ``m/s/V``."""
        return self.si_label + (f"/{self.per}" if self.per else "")


def parse_unit(label: str | None, spec_type: int = 0) -> UnitInfo:
    """Parse an ordinate unit label such as ``m/s``, ``mm/s``, ``um``, ``m/s^2``, ``m/s/V``.

    Parameters
    ----------
    label : str or None
        The unit text (``"NONE"`` or empty when absent).
    spec_type : int
        UFF specific data type (8 displacement, 11 velocity, 12 acceleration) used when the
        label is absent; the value is then taken as SI.

    Returns
    -------
    UnitInfo
        ``quantity == "unknown"`` when neither label nor data type say what the data are.

    Raises
    ------
    InputError
        For a label that is present but not understood.
    """
    text = (label or "").strip()
    if text.upper() in ("", "NONE"):
        q = _SPEC_QUANTITY.get(int(spec_type), "unknown")
        return UnitInfo(q, 1.0, _SI_LABEL.get(q, "1"), "", text)
    t = text.replace(" ", "").replace("²", "^2").replace("**", "^").replace("s2", "s^2")
    parts = t.split("/")
    length = parts[0]
    if length not in _LENGTH:
        raise InputError(f"unit {text!r} is not understood",
                         hint="use a length (m, mm, um, nm) optionally per s, s^2 and a "
                         "reference unit, e.g. m/s, mm/s, m/s^2, m/s/V")
    power = 0
    rest = parts[1:]
    per = ""
    while rest:
        p = rest.pop(0)
        if p == "s":
            power += 1
        elif p in ("s^2",):
            power += 2
        elif not rest and p in _REFERENCE_UNITS:
            per = p
        else:
            raise InputError(f"unit {text!r} is not understood",
                             hint="e.g. m/s, mm/s, um, m/s^2, m/s/V")
    if power > 2:
        raise InputError(f"unit {text!r}: more than s^2 in the denominator")
    q = _QUANTITY_BY_POWER[power]
    return UnitInfo(q, _LENGTH[length], _SI_LABEL[q], per, text)


@dataclass(frozen=True)
class Node:
    """A measurement point with coordinates in metres (scan coordinate system)."""

    id: int
    x: float
    y: float
    z: float


@dataclass(frozen=True)
class ScanRecord:
    """One measured function at one point (a UFF 58 data set or a CSV row).

    Attributes
    ----------
    point : int
        Response node id.
    kind : str
        ``time``, ``spectrum``, ``frf``, ``cross``, ``phasor`` (CSV complex amplitude) or a
        refused kind (``auto``, ``psd``, ...).
    abscissa : ndarray or None
        Time (s) for ``time``, frequency (Hz) for spectra; None for ``phasor``.
    data : ndarray
        Real samples (time), complex lines (spectra), or a 1-element complex array (phasor),
        in the file's units (multiply by ``unit.scale`` for SI).
    unit : UnitInfo
    setting : str
        Label of the actuator-phase setting the record belongs to ("" if the file holds one).
    u : float or None
        Control value parsed from the setting label (``u=0.5``), if any.
    sigma : float or None
        Standard error ``sqrt(E|dX|^2)`` of a phasor given in the file (file units), if any.
    direction : int
        UFF response direction (3 = +Z, -3 = -Z; CSV: 3).
    window : str or None
        Window named in the ID lines (``hann``, ``flattop``, ``rect``), for spectra.
    index : int
        Position of the data set in the file (0-based, UFF) or the CSV line number.
    """

    point: int
    kind: str
    abscissa: Any
    data: Any
    unit: UnitInfo
    setting: str = ""
    u: float | None = None
    sigma: float | None = None
    direction: int = 3
    window: str | None = None
    index: int = 0


@dataclass(frozen=True)
class ScanFile:
    """A whole scan file.

    Attributes
    ----------
    path : Path
    format : str
        ``"uff"`` or ``"csv"``.
    records : list of ScanRecord
        In file order.
    nodes : dict of int -> Node
        Coordinates in metres.
    node_source : str
        ``"15"``, ``"2411"`` or ``"csv"``.
    meta : dict
        Other metadata (CSV ``#`` keys, e.g. ``freq_Hz``).
    """

    path: Path
    format: str
    records: list[ScanRecord]
    nodes: dict[int, Node]
    node_source: str
    meta: dict[str, str] = field(default_factory=dict)

    def settings(self) -> list[str]:
        """Setting labels in order of first appearance."""
        out: list[str] = []
        for r in self.records:
            if r.setting not in out:
                out.append(r.setting)
        return out


_U_RE = re.compile(r"\bu\s*[=:]\s*([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)")


def _parse_u(label: str) -> float | None:
    m = _U_RE.search(label or "")
    return float(m.group(1)) if m else None


def _window_from(texts: list[str]) -> str | None:
    # Whole words only: "direction" contains "rect".
    joined = " ".join(t.lower() for t in texts)
    if re.search(r"\bflat[ _-]?top\b", joined):
        return "flattop"
    if re.search(r"\bhann(ing)?\b", joined):
        return "hann"
    if re.search(r"\b(rect|rectangular|uniform|boxcar)\b", joined):
        return "rect"
    return None


# --------------------------------------------------------------------------------------------
# reading
# --------------------------------------------------------------------------------------------


def read_scan(path: str | Path) -> ScanFile:
    """Read a scan file, UFF or CSV (told apart by content, not by extension).

    Raises
    ------
    InputError
        If the file is missing, unreadable, truncated or inconsistent (message names it).
    """
    p = Path(path)
    try:
        head = p.read_bytes()[:4096]
    except FileNotFoundError:
        raise InputError(f"{p}: no such scan file") from None
    except OSError as exc:
        raise InputError(f"{p}: cannot read ({exc})") from None
    if not head.strip():
        raise InputError(f"{p}: the file is empty")
    first = head.lstrip(b"\r\n").split(b"\n", 1)[0].strip()
    if first == b"-1":
        return read_uff(p)
    return read_csv(p)


def _uff_blocks(path: Path, raw: bytes) -> None:
    """Refuse a truncated UFF: every data set must end with its ``-1`` line."""
    tags = [m.start() for m in re.finditer(rb"(?m)^    -1[ \t]*\r?$", raw)]
    if len(tags) % 2:
        last = tags[-1]
        ds = raw[last:].split(b"\n")[1].strip()[:6].decode("ascii", "replace") if \
            len(raw[last:].split(b"\n")) > 1 else "?"
        raise InputError(f"{path}: truncated or corrupt UFF file: the last data set (type "
                         f"{ds or '?'}, starting at byte {last}) has no closing '-1' line",
                         hint="export the scan again; the file was cut short")


def read_uff(path: str | Path) -> ScanFile:
    """Read a Polytec / UFF scan: datasets 58 (58b), 15 or 2411, and 164 (units).

    Refused kinds (auto-spectra, PSD) are returned as records of that kind; the processing
    refuses them with the reason. Records of in-plane directions (|dir| != 3) are skipped.

    Raises
    ------
    InputError
        Truncated or corrupt file, data sets pyuff cannot parse, NaN values, length mismatch
        between record 7 and the data, no node coordinates (message names file and data set).
    """
    import numpy as np
    import pyuff

    p = Path(path)
    raw = p.read_bytes()
    _uff_blocks(p, raw)
    try:
        uff = pyuff.UFF(str(p))
        types = [int(t) for t in uff.get_set_types()]
    except Exception as exc:  # pyuff raises bare Exception
        raise InputError(f"{p}: not a readable UFF file ({exc})") from None
    if not types:
        raise InputError(f"{p}: no UFF data sets found",
                         hint="a UFF file is a sequence of blocks delimited by '    -1' lines")
    nodes: dict[int, Node] = {}
    node_source = ""
    length_factor = 1.0
    sets: list[tuple[int, dict]] = []
    for i, t in enumerate(types):
        if t not in (15, 2411, 58, 164):
            continue
        try:
            d = uff.read_sets(i)
        except Exception as exc:
            raise InputError(f"{p}: data set {i} (type {t}) is corrupt and cannot be read "
                             f"({exc})", hint="export the scan again") from None
        sets.append((i, d))
        if t == 164:
            try:
                length_factor = float(d["length"])
            except (KeyError, TypeError, ValueError):
                raise InputError(f"{p}: data set {i} (units, 164) has no length factor") \
                    from None
            if not (math.isfinite(length_factor) and length_factor > 0):
                raise InputError(f"{p}: data set {i} (units, 164): bad length factor "
                                 f"{length_factor}")
    for i, d in sets:
        if d.get("type") not in (15, 2411):
            continue
        ids = np.asarray(d.get("node_nums", []), dtype=float)
        xyz = [np.asarray(d.get(c, []), dtype=float) for c in ("x", "y", "z")]
        if not (ids.size == xyz[0].size == xyz[1].size == xyz[2].size) or ids.size == 0:
            raise InputError(f"{p}: data set {i} (nodes, {d['type']}) is incomplete")
        for j, nid in enumerate(ids.astype(int)):
            c = [float(a[j]) / length_factor for a in xyz]
            if not all(math.isfinite(v) for v in c):
                raise InputError(f"{p}: point {nid}: coordinates contain NaN or infinity "
                                 f"(data set {i})")
            nodes[int(nid)] = Node(int(nid), *c)
        node_source = node_source or str(d["type"])
    records: list[ScanRecord] = []
    for i, d in sets:
        if d.get("type") != 58:
            continue
        records.append(_record_from_58(p, i, d, np))
    if not records:
        raise InputError(f"{p}: no function data (UFF data set 58) in the file",
                         hint="export the scan's time, spectrum or FRF data as UFF 58")
    return ScanFile(p, "uff", records, nodes, node_source, {})


def _record_from_58(p: Path, i: int, d: dict, np: Any) -> ScanRecord:
    node = int(d.get("rsp_node", 0))
    where = f"{p}: point {node} (data set {i})"
    ftype = int(d.get("func_type", 0))
    kind = FUNC_KINDS.get(ftype, f"type{ftype}")
    data = d.get("data")
    x = d.get("x")
    if data is None or x is None:
        raise InputError(f"{where}: no data values")
    data = np.asarray(data)
    x = np.asarray(x, dtype=float)
    n_decl = int(d.get("num_pts", data.size))
    if data.size != n_decl or x.size != data.size:
        raise InputError(f"{where}: record 7 declares {n_decl} values but {data.size} were "
                         "read: the data set is truncated or corrupt",
                         hint="export the scan again")
    if not np.all(np.isfinite(data)) or not np.all(np.isfinite(x)):
        bad = int(np.count_nonzero(~np.isfinite(data)))
        raise InputError(f"{where}: {bad} value(s) are NaN or infinite",
                         hint="the vibrometer marks invalid points so; remove the point from "
                         "the export or re-measure it")
    if data.size and float(np.max(np.abs(data))) > MAX_ABS_VALUE:
        raise InputError(f"{where}: a value of magnitude {float(np.max(np.abs(data))):g} is "
                         f"too large to be measured (|value| > {MAX_ABS_VALUE:g})",
                         hint="the export is corrupt or in the wrong units")
    try:
        unit = parse_unit(d.get("ordinate_axis_units_lab"), int(d.get("ordinate_spec_data_type",
                                                                      0)))
    except InputError as exc:
        raise InputError(f"{where}: {exc.message}", hint=exc.hint) from None
    den = str(d.get("orddenom_axis_units_lab", "NONE")).strip()
    if kind in ("frf", "cross") and den.upper() not in ("", "NONE") and not unit.per:
        unit = UnitInfo(unit.quantity, unit.scale, unit.si_label, den, unit.label + "/" + den)
    setting = str(d.get("id4", "")).strip()
    setting = "" if setting.upper() == "NONE" else setting
    window = _window_from([str(d.get(f"id{j}", "")) for j in range(1, 6)])
    if kind == "time":
        if np.iscomplexobj(data):
            raise InputError(f"{where}: time data must be real, got complex values")
        data = data.astype(float)
    return ScanRecord(point=node, kind=kind, abscissa=x, data=data, unit=unit, setting=setting,
                      u=_parse_u(setting), direction=int(d.get("rsp_dir", 3)), window=window,
                      index=i)


def read_csv(path: str | Path) -> ScanFile:
    """Read the labctl scan CSV format (see ``docs/scan.md``).

    Metadata lines ``# key: value`` (keys: ``kind`` = ``phasor``/``time``, ``units``,
    ``coord_units``, ``freq_Hz``, ``dt_s``, ``t0_s``, ``u``), one header row, one row per
    point: ``point, [u,] x, y, z, re, im[, sigma]`` or ``point, [u,] x, y, z, s0, s1, ...``.

    Raises
    ------
    InputError
        Naming the file, the line and the point for every malformed value.
    """
    import numpy as np

    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError:
        raise InputError(f"{p}: neither a UFF file nor a UTF-8 CSV file",
                         hint="give a Polytec UFF export or a CSV as documented in "
                         "docs/scan.md") from None
    meta: dict[str, str] = {}
    rows: list[tuple[int, list[str]]] = []
    header: list[str] | None = None
    delim = ","
    for lineno, line in enumerate(text.splitlines(), start=1):
        s = line.strip()
        if not s:
            continue
        if s.startswith("#"):
            m = re.match(r"#\s*([A-Za-z_][A-Za-z0-9_]*)\s*[:=]\s*(.*)$", s)
            if m and header is None:
                meta[m.group(1).lower()] = m.group(2).strip()
            continue
        if header is None:
            # Comma, tab or semicolon separated (ASCII exports are often tab separated).
            delim = "\t" if "\t" in s and "," not in s else ";" if ";" in s and "," not in s \
                else ","
        fields = next(csv.reader([s], delimiter=delim))
        if header is None:
            header = [f.strip().lower() for f in fields]
            continue
        rows.append((lineno, [f.strip() for f in fields]))
    if header is None:
        raise InputError(f"{p}: no header row", hint="see docs/scan.md for the CSV format")
    need = ["point", "x", "y", "z"]
    missing = [c for c in need if c not in header]
    if missing:
        raise InputError(f"{p}: header has no column(s) {missing}: missing coordinates",
                         hint="the header must start 'point,x,y,z' (docs/scan.md)")
    kind = meta.get("kind", "phasor" if "re" in header else "time").lower()
    if kind not in ("phasor", "time"):
        raise InputError(f"{p}: '# kind: {kind}' must be 'phasor' or 'time'")
    try:
        unit = parse_unit(meta.get("units"), 0)
    except InputError as exc:
        raise InputError(f"{p}: '# units': {exc.message}", hint=exc.hint) from None
    coord = meta.get("coord_units", "m").strip()
    if coord not in _LENGTH:
        raise InputError(f"{p}: '# coord_units: {coord}' is not a length unit (m, mm, um)")
    cscale = _LENGTH[coord]
    idx = {c: header.index(c) for c in header}
    if kind == "phasor":
        for c in ("re", "im"):
            if c not in idx:
                raise InputError(f"{p}: phasor CSV needs columns 're' and 'im'")
        dt = t0 = math.nan  # a phasor CSV has no time axis
    else:
        sample_cols = [j for j, c in enumerate(header) if re.fullmatch(r"s\d+", c)]
        if len(sample_cols) < 4:
            raise InputError(f"{p}: time CSV needs sample columns s0, s1, ... (at least 4)")
        try:
            dt = float(meta["dt_s"])
        except (KeyError, ValueError):
            raise InputError(f"{p}: time CSV needs '# dt_s: <sample interval in s>'") from None
        if not (math.isfinite(dt) and dt > 0):
            raise InputError(f"{p}: '# dt_s' must be a positive sample interval, got {dt}")
        t0 = float(meta.get("t0_s", 0.0))
    file_u = _parse_u("u=" + meta["u"]) if "u" in meta else None
    nodes: dict[int, Node] = {}
    records: list[ScanRecord] = []
    seen: set[tuple[str, int]] = set()
    for lineno, f in rows:
        where = f"{p}: line {lineno}"
        if len(f) != len(header):
            raise InputError(f"{where}: {len(f)} fields but the header has {len(header)}",
                             hint="the file may be truncated")
        try:
            pid = int(f[idx["point"]])
        except ValueError:
            raise InputError(f"{where}: point id {f[idx['point']]!r} is not an integer") from None
        where = f"{p}: line {lineno}, point {pid}"

        def num(col: str, j: int | None = None, where: str = where, f: list[str] = f) -> float:
            s = f[idx[col]] if j is None else f[j]
            if s == "":
                raise InputError(f"{where}: column {col} is empty (missing value)")
            try:
                v = float(s)
            except ValueError:
                raise InputError(f"{where}: column {col}: {s!r} is not a number") from None
            if not math.isfinite(v):
                raise InputError(f"{where}: column {col} is NaN or infinite",
                                 hint="remove invalid points from the export or re-measure")
            if abs(v) > MAX_ABS_VALUE:
                raise InputError(f"{where}: column {col}: {s} is too large to be a measured "
                                 f"value (|value| > {MAX_ABS_VALUE:g})",
                                 hint="the export is corrupt or in the wrong units")
            return v

        xyz = [num(c) * cscale for c in ("x", "y", "z")]
        setting = ""
        u = file_u
        if "u" in idx:
            u = num("u")
            setting = f"u={u:g}"
        if (setting, pid) in seen:
            raise InputError(f"{where}: point {pid} appears twice"
                             + (f" for {setting}" if setting else ""),
                             hint="each point once per setting; add a 'u' column to hold "
                             "several settings in one file")
        seen.add((setting, pid))
        if pid in nodes and math.dist((nodes[pid].x, nodes[pid].y, nodes[pid].z), xyz) > 1e-9:
            raise InputError(f"{where}: point {pid} appears with different coordinates")
        nodes[pid] = Node(pid, *xyz)
        if kind == "phasor":
            val = np.array([complex(num("re"), num("im"))])
            sig = num("sigma") if "sigma" in idx else None
            records.append(ScanRecord(pid, "phasor", None, val, unit, setting, u, sig, 3, None,
                                      lineno))
        else:
            samples = np.array([num(header[j], j) for j in sample_cols])
            t = t0 + dt * np.arange(samples.size)
            records.append(ScanRecord(pid, "time", t, samples, unit, setting, u, None, 3, None,
                                      lineno))
    if not records:
        raise InputError(f"{p}: no data rows")
    return ScanFile(p, "csv", records, nodes, "csv", meta)


# --------------------------------------------------------------------------------------------
# writing
# --------------------------------------------------------------------------------------------

_KIND_FUNC = {"time": 1, "auto": 2, "cross": 3, "frf": 4, "psd": 9, "spectrum": 12}


def write_uff(path: str | Path, nodes: list[Node], records: list[ScanRecord], *,
              node_dataset: int = 15, binary: bool = False, units_164: str | None = None,
              window: str | None = None) -> Path:
    """Write a scan as UFF: the nodes (dataset 15 or 2411) then one dataset 58 per record.

    Parameters
    ----------
    path : path
        Output file (overwritten).
    nodes : list of Node
        Coordinates in metres.
    records : list of ScanRecord
        ``kind`` in time/spectrum/frf/cross/auto/psd; the setting label goes to ID line 4
        (``u=0.5``), the unit label to record 9 (and the FRF denominator to record 10).
    node_dataset : int
        15 (single precision, 5 digits) or 2411 (double precision).
    binary : bool
        Write 58b (binary) instead of ASCII 58.
    units_164 : str, optional
        Write a dataset 164 with this length unit (``"mm"``): coordinates are then written in
        it. Default: no 164, metres.
    window : str, optional
        Window name for ID line 5 (``hann``...), read back into ``ScanRecord.window``.
    """
    import numpy as np
    import pyuff

    p = Path(path)
    if p.exists():
        p.unlink()
    uff = pyuff.UFF(str(p))
    lf = 1.0 if units_164 is None else 1.0 / _LENGTH[units_164]
    sets: list[dict] = []
    if units_164 is not None:
        sets.append({"type": 164, "units_code": 5 if units_164 == "mm" else 1,
                     "units_description": units_164, "temp_mode": 2, "length": lf,
                     "force": 1.0, "temp": 1.0, "temp_offset": 273.15})
    ids = np.array([n.id for n in nodes], dtype=int)
    xs = np.array([n.x for n in nodes]) * lf
    ys = np.array([n.y for n in nodes]) * lf
    zs = np.array([n.z for n in nodes]) * lf
    zeros = np.zeros(ids.size, dtype=int)
    if node_dataset == 15:
        sets.append(pyuff.prepare_15(node_nums=ids, def_cs=zeros, disp_cs=zeros, color=zeros,
                                     x=xs, y=ys, z=zs))
    elif node_dataset == 2411:
        sets.append(pyuff.prepare_2411(node_nums=ids, def_cs=zeros, disp_cs=zeros,
                                       color=zeros, x=xs, y=ys, z=zs))
    else:
        raise ValueError("node_dataset must be 15 or 2411")
    patch: list[int] = []  # positions of spectrum records (pyuff cannot write func_type 12)
    for r in records:
        ft = _KIND_FUNC[r.kind]
        if ft == 12:
            patch.append(len(sets))
        x = np.asarray(r.abscissa, dtype=float)
        is_time = r.kind == "time"
        d = {
            "type": 58, "binary": int(binary), "func_type": 0 if ft == 12 else ft,
            "rsp_node": int(r.point), "rsp_dir": int(r.direction), "ref_node": 0,
            "ref_dir": 0, "data": np.asarray(r.data), "x": x, "abscissa_spacing": 1,
            "id1": "labctl scan synth", "id4": r.setting or "NONE",
            "id5": f"window={window}" if window else "NONE",
            "abscissa_spec_data_type": 17 if is_time else 18,
            "abscissa_axis_units_lab": "s" if is_time else "Hz",
            "ordinate_spec_data_type": {"displacement": 8, "velocity": 11,
                                        "acceleration": 12}.get(r.unit.quantity, 0),
            "ordinate_axis_units_lab": (r.unit.label.split("/" + r.unit.per)[0]
                                        if r.unit.per else r.unit.label) or "NONE",
            "orddenom_spec_data_type": 13 if r.unit.per else 0,
            "orddenom_axis_units_lab": r.unit.per or "NONE",
        }
        sets.append(d)
    # pyuff re-scans the whole file after every data set it writes (quadratic in the number
    # of points); skip that while writing and refresh once at the end.
    uff.refresh = lambda: True
    try:
        uff.write_sets(sets, mode="overwrite")
    except Exception as exc:  # pragma: no cover - pyuff's bare Exception
        raise InputError(f"{p}: cannot write UFF ({exc})") from None
    finally:
        del uff.refresh
    if patch:
        _patch_func_type(p, patch, 12, binary)
    return p


def _patch_func_type(p: Path, positions: list[int], ftype: int, binary: bool) -> None:
    """Set record 6 field 1 (function type) of the data sets at ``positions``."""
    raw = bytearray(p.read_bytes())
    starts = [m.start() for m in re.finditer(rb"(?m)^    -1[ \t]*\r?$", raw)][0::2]
    for pos in positions:
        s = starts[pos]
        lines = raw[s:].split(b"\n", 8)
        off = s + sum(len(x) + 1 for x in lines[:7])  # record 6 is line 8 of the block
        raw[off:off + 5] = b"%5i" % ftype
    p.write_bytes(bytes(raw))


def write_csv(path: str | Path, nodes: dict[int, Node] | list[Node],
              values: list[tuple[int, complex, float | None, float | None]], *,
              units: str = "m", freq_hz: float | None = None, comment: str = "",
              time: tuple[float, list[Any]] | None = None) -> Path:
    """Write the labctl scan CSV (``docs/scan.md``).

    Parameters
    ----------
    path : path
    nodes : mapping or list of Node
        Coordinates (m).
    values : list of (point, amplitude, sigma, u)
        Complex amplitude at the drive frequency per point (``units``); sigma and u may be
        None. Ignored when ``time`` is given (then only point and u are used).
    units : str
        Unit label of the amplitudes or samples (``m``, ``m/s``, ...).
    freq_hz : float, optional
        Drive frequency written as ``# freq_Hz``.
    comment : str
        Free text lines written as ``#`` comments.
    time : (dt_s, samples), optional
        Write time samples instead: ``samples[i]`` is the array for ``values[i]``.
    """
    p = Path(path)
    nd = nodes if isinstance(nodes, dict) else {n.id: n for n in nodes}
    has_u = any(v[3] is not None for v in values) and \
        len({v[3] for v in values}) > 1
    has_sigma = time is None and any(v[2] is not None for v in values)
    with open(p, "w", newline="", encoding="utf-8") as fh:
        fh.write("# labctl scan CSV, format 1 (docs/scan.md)\n")
        for line in comment.splitlines():
            fh.write(f"# {line}\n" if not re.match(r"[A-Za-z_]\w*\s*:", line)
                     else f"#  {line}\n")
        fh.write(f"# kind: {'time' if time else 'phasor'}\n")
        fh.write(f"# units: {units}\n# coord_units: m\n")
        if freq_hz is not None:
            fh.write(f"# freq_Hz: {freq_hz:.10g}\n")
        if time:
            fh.write(f"# dt_s: {time[0]:.12g}\n# t0_s: 0\n")
        if not has_u and values and values[0][3] is not None:
            fh.write(f"# u: {values[0][3]:.10g}\n")
        w = csv.writer(fh)
        head = ["point"] + (["u"] if has_u else []) + ["x", "y", "z"]
        if time:
            head += [f"s{j}" for j in range(len(time[1][0]))]
        else:
            head += ["re", "im"] + (["sigma"] if has_sigma else [])
        w.writerow(head)
        for i, (pid, amp, sig, u) in enumerate(values):
            n = nd[pid]
            row: list[Any] = [pid] + ([f"{u:.10g}"] if has_u else []) + \
                [f"{n.x:.9g}", f"{n.y:.9g}", f"{n.z:.9g}"]
            if time:
                row += [f"{v:.9g}" for v in time[1][i]]
            else:
                row += [f"{amp.real:.9g}", f"{amp.imag:.9g}"]
                if has_sigma:
                    row.append(f"{sig:.6g}" if sig is not None else "")
            w.writerow(row)
    return p

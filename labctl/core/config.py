"""Bench description files (TOML): schema, validation, and how a command finds its bench.

A bench file has these sections (every key optional unless marked required):

``[stator]``     geometry and working mode the user knows (k, n, radii, nominal frequency).
``[ports]``      pyserial URLs of the devices (a real bench).
``[limits]``     safety limits, enforced by the drivers.
``[rotor]``      nominal rotor values (mass, inertia).
``[controller]`` position-loop defaults.
``[sensors]``    stated tolerances of the vibration sensors (the calibration's TWR bound).
``[emulator]``   planted physics of an emulated bench. Goes to the emulator and nowhere else:
                 :class:`BenchConfig` (what procedures receive) has no field for it.

A file with ``[emulator]`` and no ``[ports]`` is an emulated bench; one with ``[ports]`` is a
real bench; both at once is an error. Unknown keys, wrong types and out-of-range values are
errors naming the file and the key. This module is the one validator of a bench file: the
ranges of the FPGA's documented limits (:mod:`labctl.core.fpgalimits`) and the checks of the
``[emulator]`` section that need several keys at once (:func:`check_emulator`) included.
"""

from __future__ import annotations

import difflib
import math
import sys
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from labctl.core.errors import ConfigError, InputError
from labctl.core.fpgalimits import D_FILTER_HZ, DRIVE_FREQ_HZ, LOOP_GAIN_MAX, LOOP_RATE_HZ

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

DEFAULT_BENCH_FILE = Path("labctl.toml")
BUILTIN_BENCH = Path(__file__).resolve().parents[1] / "data" / "emulated-bench.toml"


@dataclass(frozen=True)
class Key:
    """One key of the schema: its type, default, unit, range and meaning."""

    kind: str  # "float", "int", "str", "bool", "floats" (list of float)
    default: Any
    doc: str
    units: str = ""
    min: float | None = None
    max: float | None = None
    length: int | None = None  # for lists; None = any; -1 = the bench's n
    open_min: bool = False  # min is exclusive


# Sections of the bench file. The emulator's keys are planted physics: their defaults are the
# paper's bench with the imperfections documented in docs/bench.md.
SCHEMA: dict[str, dict[str, Key | dict[str, Key]]] = {
    "stator": {
        "k": Key("int", 11, "working mode: nodal diameters of the doublet", min=1, max=200),
        # three: the sensor conversion (Eq. 26), the influence fit and the control path are
        # built for three actuators with a sensor above each (parse_bench says so for n != 3)
        "n": Key("int", 3, "number of equally spaced actuators (and sensors above them); "
                 "only 3 is supported", min=3, max=3),
        "r_in_m": Key("float", 0.050, "inner radius of the annulus", "m", min=0, open_min=True),
        "r_out_m": Key("float", 0.075, "outer radius of the annulus", "m", min=0, open_min=True),
        "thickness_m": Key("float", 0.005, "annulus thickness", "m", min=0, open_min=True),
        "nominal_freq_Hz": Key("float", 28000.0, "nominal drive frequency", "Hz",
                               min=DRIVE_FREQ_HZ[0], max=DRIVE_FREQ_HZ[1]),
        "contamination_tolerance": Key("float", 0.01, "stated largest k-1 modal response "
                                       "relative to the working doublet's resonant gain (rms "
                                       "over the ring; the three sensors cannot see it), used "
                                       "by the calibration's TWR bound", "1", min=0, max=0.2),
    },
    "sensors": {
        "gain_tolerance": Key("float", 0.01, "stated rms relative gain error of each vibration "
                              "sensor (independent per sensor; the sensors cannot see it), "
                              "used by the calibration's TWR bound", "1", min=0, max=0.2),
    },
    "ports": {
        "fpga": Key("str", None, "pyserial URL of the FPGA board (required on a real bench)"),
        "amplifiers": Key("str", None, "pyserial URL of the amplifier rack, if separate"),
    },
    "limits": {
        "max_drive": Key("float", 0.8, "largest drive amplitude per channel, fraction of full "
                         "scale", "1", min=0, max=1, open_min=True),
        "full_scale_V": Key("float", 200.0, "amplifier output amplitude at full scale", "V",
                            min=0, open_min=True),
        "max_slew_per_s": Key("float", 5.0, "largest change of drive amplitude per second, "
                              "fraction of full scale per second", "1/s", min=0, open_min=True),
        "max_speed_rad_s": Key("float", 30.0, "rotor over-speed trip", "rad/s", min=0,
                               open_min=True),
    },
    "rotor": {
        "mass_kg": Key("float", 0.030, "rotor mass", "kg", min=0, open_min=True),
        "inertia_kg_m2": Key("float", 8.4e-5, "rotor moment of inertia about its axis",
                             "kg m^2", min=0, open_min=True),
    },
    "controller": {
        # defaults: the paper-like hand-tuned PID of docs/control.md (overshoot and a friction
        # steady-state error, as in the paper's Fig. 17); `labctl tune` designs a better one
        "kp": Key("float", 2.0, "proportional gain", "1/rad", min=0, max=LOOP_GAIN_MAX),
        "ki": Key("float", 0.5, "integral gain", "1/(rad s)", min=0, max=LOOP_GAIN_MAX),
        "kd": Key("float", 1.5, "derivative gain", "s/rad", min=0, max=LOOP_GAIN_MAX),
        "derivative_filter_Hz": Key("float", 50.0, "derivative low-pass corner (below "
                                    "loop_rate_Hz / 2)", "Hz", min=D_FILTER_HZ[0],
                                    max=D_FILTER_HZ[1]),
        "loop_rate_Hz": Key("float", 1000.0, "position-loop rate on the FPGA", "Hz",
                            min=LOOP_RATE_HZ[0], max=LOOP_RATE_HZ[1]),
        "u_limit": Key("float", 1.0, "output limit |u|", "1", min=0, max=1, open_min=True),
    },
    "emulator": {
        "seed": Key("int", 0, "seed of the emulator's random generators", min=0),
        "actuators": {
            "gains": Key("floats", [1.0, 0.8, 0.6], "per-actuator force gain g_r", "1", min=0,
                         length=-1),
            "phase_lags_deg": Key("floats", [0.0, 0.0, 0.0], "per-actuator phase lag: actuator "
                                  "r applies g_r F_r cos(w t - phi_r - lag_r)", "deg",
                                  min=-180, max=180, length=-1),
        },
        # Planted physics of sim/plant.py; docs/bench.md ("The emulator's physics") derives
        # the defaults.
        "ring": {
            "freq_offset_Hz": Key("float", 35.0, "mean natural frequency of the k doublet minus "
                                  "stator.nominal_freq_Hz", "Hz", min=-5000, max=5000),
            "split_Hz": Key("float", 20.0, "natural frequency of the second (sine-like) doublet "
                            "mode minus the first's", "Hz", min=-2000, max=2000),
            "q_factor": Key("float", 700.0, "quality factor Q = 1/(2 zeta) of both doublet "
                            "modes", "1", min=10, max=1e5),
            "orientation_deg": Key("float", 2.0, "mechanical angle of the first doublet mode's "
                                   "antinode (mode shape cos k(theta - psi))", "deg",
                                   min=-180, max=180),
            "modal_gain_m": Key("float", 8e-6, "physical modal amplitude at resonance per "
                                "unit generalised force (T normalisation, drive amplitudes in "
                                "full-scale units, gain 1)", "m", min=0, open_min=True),
            "uniform_freq_Hz": Key("float", 24000.0, "natural frequency of the uniform (k = 0) "
                                   "mode", "Hz", min=100, max=500000),
            "uniform_q": Key("float", 300.0, "quality factor of the uniform mode", "1", min=1,
                             max=1e5),
            "contamination": Key("floats", [0.005, -0.005], "quasi-static response of the "
                                 "k-1 and k+1 doublets relative to the working doublet's "
                                 "resonant gain (sign: in phase / in antiphase with the force)",
                                 "1", min=-0.5, max=0.5, length=2),
            "drift_Hz_per_s": Key("float", 0.0, "drift of every ring natural frequency "
                                  "(thermal), linear in emulated time", "Hz/s", min=-100,
                                  max=100),
        },
        "sensors": {
            "gain_error": Key("float", 0.005, "rms relative gain error of the vibration "
                              "sensors (one fixed draw per sensor from the seed)", "1", min=0,
                              max=0.5),
            "noise_m": Key("float", 2e-8, "rms magnitude of the complex noise of a capture over "
                           "ONE drive period; falls as 1/sqrt(N) for N periods", "m", min=0),
            "encoder_bits": Key("int", 14, "encoder resolution: 2^bits counts per revolution",
                                min=8, max=24),
        },
        "amplifiers": {
            "gain_V": Key("float", 200.0, "amplifier output amplitude at full-scale drive", "V",
                          min=0, open_min=True),
            "v_max_V": Key("float", 250.0, "rated output amplitude", "V", min=0, open_min=True),
            "current_A_per_V": Key("float", 0.001, "load current amplitude per output volt "
                                   "(Langevin transducer at resonance)", "A/V", min=0),
            "overcurrent_A": Key("float", 0.5, "over-current trip threshold per channel", "A",
                                 min=0, open_min=True),
        },
        "rotor": {
            "mass_kg": Key("float", 0.030, "true rotor mass (levitation: F_L(h) = m g)", "kg",
                           min=0, open_min=True),
            "inertia_kg_m2": Key("float", 8.4e-5, "true total moment of inertia J1 + J2", "kg m^2",
                                 min=0, open_min=True),
            "c0_Nm": Key("float", 3e-6, "bearing Coulomb friction torque (Eq. 29's c0)", "N m",
                         min=0),
            "stiction_Nm": Key("float", 4.5e-6, "bearing breakaway torque (>= c0_Nm: the dead "
                               "zone of Fig. 14)", "N m", min=0),
            "c1_Nms": Key("float", 1.5e-5, "linear (viscous, air Couette) drag coefficient",
                          "N m s/rad", min=0),
            "c2_Nms2": Key("float", 5e-6, "quadratic (aerodynamic) drag coefficient",
                           "N m s^2/rad^2", min=0),
            "initial_angle_rad": Key("float", 0.0, "rotor angle at power-up", "rad",
                                     min=-1e4, max=1e4),
            "touchdown_gap_m": Key("float", 5e-6, "smallest gap the rotor can float at; below "
                                   "it the rotor rests on the stator", "m", min=0,
                                   open_min=True),
            "contact_friction": Key("float", 0.3, "friction coefficient rotor-stator when "
                                    "touched down", "1", min=0, max=2),
        },
        "torsion": {
            "pole_freq_Hz": Key("float", 3.7, "torsional pole pair (two-inertia mode) natural "
                                "frequency", "Hz", min=0.1, max=200),
            "pole_damping": Key("float", 0.03, "damping ratio of the pole pair", "1", min=0,
                                max=1),
            "zero_freq_Hz": Key("float", 8.0, "complex zero pair of u -> encoder angle; 0 = the "
                                "encoder reads the hub inertia J2 (no complex zero); must be >= "
                                "sqrt(1 - inertia_ratio) * pole_freq_Hz", "Hz", min=0,
                                max=10000),
            "inertia_ratio": Key("float", 0.3, "J2 / (J1 + J2): hub (bearing, axle, encoder "
                                 "magnet) share of the inertia; the film drives J1 (the disk)",
                                 "1", min=0.01, max=0.99),
        },
        "film": {
            "viscosity_Pa_s": Key("float", 1.81e-5, "dynamic viscosity of the air film",
                                  "Pa s", min=0, open_min=True),
            "ambient_Pa": Key("float", 101325.0, "ambient pressure p_a", "Pa", min=0,
                              open_min=True),
        },
        "firmware": {
            "loop_rest": Key("bool", True, "the FPGA has protocol 1.1's loop rest band and "
                             "loop end (capability loop_rest); false emulates a 1.0 firmware"),
            "op_watchdog": Key("bool", True, "the FPGA's watchdog also runs during long "
                               "operations (capability op_watchdog); false emulates a "
                               "firmware that holds it while an operation runs"),
            "track": Key("bool", True, "the FPGA has the frequency tracker (capability "
                         "track: configure_tracking, track_status); false emulates a "
                         "firmware without it"),
        },
        "faults": {
            "corrupt_rate": Key("float", 0.0, "fraction of reply bytes flipped on the wire "
                                "from power-up", "1", min=0, max=1),
            "corrupt_request_rate": Key("float", 0.0, "fraction of request bytes (host to "
                                        "device) flipped on the wire from power-up", "1",
                                        min=0, max=1),
            "encoder_lost": Key("bool", False, "no encoder signal from power-up"),
            "dead_channel": Key("int", 0, "amplifier channel dead from power-up (0: none)",
                                min=0, max=64),
        },
    },
}


@dataclass(frozen=True)
class BenchConfig:
    """What procedures and drivers may know about a bench (never the planted physics)."""

    source: str
    emulated: bool
    stator: dict[str, Any]
    ports: dict[str, Any]
    limits: dict[str, Any]
    rotor: dict[str, Any]
    controller: dict[str, Any]
    name: str = ""
    sensors: dict[str, Any] = field(default_factory=dict)

    def describe(self) -> dict[str, Any]:
        """A JSON-able description for run files (no emulator section)."""
        return {
            "source": self.source,
            "emulated": self.emulated,
            "name": self.name,
            "stator": self.stator,
            "ports": self.ports,
            "limits": self.limits,
            "rotor": self.rotor,
            "controller": self.controller,
            "sensors": self.sensors,
        }


@dataclass(frozen=True)
class EmulatorSpec:
    """The ``[emulator]`` section, for the emulator only.

    ``params`` holds every key with defaults filled in (what the emulator plants); ``written``
    the section as the file wrote it, which names the bench.
    """

    params: dict[str, Any] = field(default_factory=dict)
    written: dict[str, Any] = field(default_factory=dict)

    @property
    def seed(self) -> int:
        return int(self.params.get("seed", 0))

    @property
    def bench_id(self) -> str:
        """Stable id of an emulated bench: a hash of its ``[emulator]`` section and seed.

        The section as written (not the filled-in defaults), so that a new default in a later
        labctl does not orphan a bench's stored calibration.
        """
        from labctl.core.benchstate import emulated_bench_id

        return emulated_bench_id(self.written, self.seed)


@dataclass(frozen=True)
class LoadedBench:
    config: BenchConfig
    emulator: EmulatorSpec | None
    explicit: dict[str, set[str]]  # keys the file set, per section path (for `bench check`)


def _suggest(name: str, options: list[str]) -> str | None:
    close = difflib.get_close_matches(name, options, n=1)
    return f"did you mean '{close[0]}'?" if close else None


def _check_value(path: str, key: str, spec: Key, value: Any, n: int) -> Any:
    def bad(msg: str, hint: str | None = None) -> ConfigError:
        return ConfigError(msg, path=path, key=key, hint=hint)

    if spec.kind == "str":
        if not isinstance(value, str) or not value:
            raise bad(f"expected a non-empty string, got {value!r}")
        return value
    if spec.kind == "bool":
        if not isinstance(value, bool):
            raise bad(f"expected true or false, got {value!r}")
        return value
    if spec.kind == "floats":
        if not isinstance(value, list):
            raise bad(f"expected a list of numbers, got {value!r}")
        want = n if spec.length == -1 else spec.length
        if want is not None and len(value) != want:
            raise bad(f"expected {want} values (one per actuator), got {len(value)}")
        return [_check_number(bad, spec, v, float) for v in value]
    if spec.kind == "int":
        return _check_number(bad, spec, value, int)
    return _check_number(bad, spec, value, float)


def _check_number(bad: Any, spec: Key, value: Any, kind: type) -> Any:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise bad(f"expected a number, got {value!r}")
    if kind is int and not isinstance(value, int):
        raise bad(f"expected a whole number, got {value!r}")
    if not math.isfinite(value):
        raise bad(f"must be finite, got {value!r}")
    unit = f" {spec.units}" if spec.units and spec.units != "1" else ""
    if spec.min is not None and (value <= spec.min if spec.open_min else value < spec.min):
        rel = ">" if spec.open_min else ">="
        raise bad(f"{value!r} is out of range: must be {rel} {spec.min}{unit}")
    if spec.max is not None and value > spec.max:
        raise bad(f"{value!r} is out of range: must be <= {spec.max}{unit}")
    return kind(value)


def _validate_table(path: str, prefix: str, schema: dict[str, Any], table: dict[str, Any],
                    n: int, explicit: dict[str, set[str]]) -> dict[str, Any]:
    """Fill defaults and validate one (sub)table, recursing into sub-sections."""
    out: dict[str, Any] = {}
    for key in table:
        if key not in schema:
            where = f"{prefix}.{key}" if prefix else key
            raise ConfigError("unknown key", path=path, key=where,
                              hint=_suggest(key, list(schema)) or
                              f"known keys here: {', '.join(schema)}")
    for key, spec in schema.items():
        where = f"{prefix}.{key}" if prefix else key
        if isinstance(spec, dict):
            sub = table.get(key, {})
            if not isinstance(sub, dict):
                raise ConfigError("expected a table (section)", path=path, key=where)
            out[key] = _validate_table(path, where, spec, sub, n, explicit)
        elif key in table:
            explicit.setdefault(prefix, set()).add(key)
            out[key] = _check_value(path, where, spec, table[key], n)
        else:
            out[key] = list(spec.default) if isinstance(spec.default, list) else spec.default
            if spec.kind == "floats" and spec.length == -1 and len(out[key]) != n:
                out[key] = [spec.default[0]] * n if key != "phase_lags_deg" else [0.0] * n
    return out


def parse_bench(text: str, source: str) -> LoadedBench:
    """Validate the text of a bench file; ``source`` names it in messages."""
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"not valid TOML: {exc}", path=source) from None
    top_keys = set(SCHEMA) | {"name"}
    for key in raw:
        if key not in top_keys:
            raise ConfigError("unknown section", path=source, key=key,
                              hint=_suggest(key, sorted(top_keys)) or
                              f"sections are: {', '.join(sorted(top_keys))}")
    has_ports, has_emu = "ports" in raw, "emulator" in raw
    if has_ports and has_emu:
        raise ConfigError("a bench file has either [ports] (a real bench) or [emulator] (an "
                          "emulated bench), not both", path=source,
                          hint="split it into two files")
    if not has_ports and not has_emu:
        raise ConfigError("the file names no [ports] and has no [emulator] section, so it "
                          "describes no bench", path=source,
                          hint="add [ports] fpga = \"/dev/ttyUSB0\" for hardware, or an "
                          "[emulator] section for an emulated bench")
    name = raw.get("name", "")
    if not isinstance(name, str):
        raise ConfigError("expected a string", path=source, key="name")
    explicit: dict[str, set[str]] = {}
    sections: dict[str, dict[str, Any]] = {}
    stator_raw = raw.get("stator", {})
    if not isinstance(stator_raw, dict):
        raise ConfigError("expected a table (section)", path=source, key="stator")
    n_raw = stator_raw.get("n", 3)
    if isinstance(n_raw, int) and not isinstance(n_raw, bool) and n_raw > 3:
        raise ConfigError(f"n = {n_raw} actuators is not supported: the sensor-to-wave "
                          "conversion (Eq. 26), the calibration's influence fit and the "
                          "control path are built for three actuators with a sensor above "
                          "each", path=source, key="stator.n",
                          hint="use n = 3; a bench with more actuators needs its own "
                          "calibration model (docs/calibration.md)")
    sections["stator"] = _validate_table(source, "stator", SCHEMA["stator"], stator_raw, 3,
                                         explicit)
    n = sections["stator"]["n"]
    for sec in ("ports", "limits", "rotor", "controller", "sensors", "emulator"):
        sub = raw.get(sec, {})
        if not isinstance(sub, dict):
            raise ConfigError("expected a table (section)", path=source, key=sec)
        if sec == "emulator" and not has_emu:
            continue
        sections[sec] = _validate_table(source, sec, SCHEMA[sec], sub, n, explicit)
    st = sections["stator"]
    if st["r_in_m"] >= st["r_out_m"]:
        raise ConfigError(f"r_in_m = {st['r_in_m']} m must be smaller than r_out_m = "
                          f"{st['r_out_m']} m", path=source, key="stator.r_in_m")
    from labctl.core.waves import check_wavenumber  # light: numpy only

    try:
        check_wavenumber(n, st["k"])
    except Exception as exc:
        raise ConfigError(str(exc), path=source, key="stator.k") from None
    ctl = sections["controller"]
    if ctl["derivative_filter_Hz"] >= ctl["loop_rate_Hz"] / 2:
        raise ConfigError(f"{ctl['derivative_filter_Hz']!r} is out of range: must be below "
                          f"loop_rate_Hz / 2 = {ctl['loop_rate_Hz'] / 2:g} Hz (the FPGA's "
                          "Nyquist frequency)", path=source,
                          key="controller.derivative_filter_Hz")
    if has_emu:
        try:
            check_emulator(sections["emulator"], st)
        except InputError as exc:
            raise ConfigError(exc.message, path=source, hint=exc.hint) from None
    for key, url in sections.get("ports", {}).items():
        _check_port_url(source, f"ports.{key}", url)
    if has_ports and not sections["ports"].get("fpga"):
        raise ConfigError("a real bench needs the FPGA's port", path=source, key="ports.fpga",
                          hint='e.g. fpga = "/dev/ttyUSB0" or "socket://127.0.0.1:5025"')
    config = BenchConfig(
        source=source, emulated=has_emu, name=name, stator=st, ports=sections["ports"],
        limits=sections["limits"], rotor=sections["rotor"], controller=sections["controller"],
        sensors=sections["sensors"],
    )
    emulator = EmulatorSpec(sections["emulator"], dict(raw["emulator"])) if has_emu else None
    return LoadedBench(config, emulator, explicit)


def _check_port_url(source: str, key: str, url: Any) -> None:
    """Refuse a port URL that would make pyserial write a file the bench file names.

    pyserial's ``spy://`` handler truncates and writes the file of its ``file=`` option: a
    bench file is configuration, and configuration should not choose files labctl writes
    (the global ``--wire-log FILE`` logs every frame, with the run recording where).
    """
    if not isinstance(url, str) or not url.lower().startswith("spy://"):
        return
    from urllib.parse import parse_qs, urlsplit

    if "file" in {k.lower() for k in parse_qs(urlsplit(url).query, keep_blank_values=True)}:
        raise ConfigError("a spy:// URL may not name a file (pyserial would truncate and "
                          "write it)", path=source, key=key,
                          hint="drop ?file=...; log the frames with `labctl --wire-log FILE`")


def check_emulator(params: Mapping[str, Any], stator: Mapping[str, Any]) -> None:
    """The checks of an ``[emulator]`` section that need several keys (and the stator) at once.

    ``params`` is the section with defaults filled (``EmulatorSpec.params``), ``stator`` the
    bench's ``[stator]`` table. :func:`parse_bench` runs them on every bench file; the
    emulator's plant (``sim.plant.plant_params``) builds only from a section they accept.

    Raises
    ------
    InputError
        A combination the plant cannot build: actuator lists of the wrong length, a dead
        channel the rack does not have, a doublet frequency <= 0 Hz, stiction below Coulomb
        friction, or a zero frequency the two-inertia model cannot produce.
    """
    from labctl.core.waves import check_wavenumber  # light: numpy only

    n = int(stator.get("n", 3))
    check_wavenumber(n, int(stator.get("k", 11)))
    act = params.get("actuators", {})
    gains, lags = act.get("gains", [1.0] * n), act.get("phase_lags_deg", [0.0] * n)
    if len(gains) != n or len(lags) != n:
        raise InputError(f"emulator.actuators: {len(gains)} gains and {len(lags)} phase lags "
                         f"for n = {n} actuators", hint="give one value per actuator")
    dead = int(params.get("faults", {}).get("dead_channel", 0))
    if dead > n:
        raise InputError(f"emulator.faults.dead_channel = {dead}: the bench has {n} amplifier "
                         f"channels", hint=f"give a channel 1..{n}, or 0 for none")
    ring, rot, tor = params["ring"], params["rotor"], params["torsion"]
    f0 = float(stator.get("nominal_freq_Hz", 28000.0)) + ring["freq_offset_Hz"]
    f1, f2 = f0 - ring["split_Hz"] / 2.0, f0 + ring["split_Hz"] / 2.0
    if min(f1, f2) <= 0:
        raise InputError(f"emulator.ring: doublet frequencies {f1:g}, {f2:g} Hz must be > 0")
    if rot["stiction_Nm"] < rot["c0_Nm"]:
        raise InputError(f"emulator.rotor.stiction_Nm = {rot['stiction_Nm']:g} N m is below "
                         f"c0_Nm = {rot['c0_Nm']:g} N m",
                         hint="the breakaway torque is at least the Coulomb friction")
    fz = float(tor["zero_freq_Hz"])
    if fz == 0.0:
        return
    # the plant's own formulas (sim/plant.py), so both agree at the boundary to the last bit
    J = float(rot["inertia_kg_m2"])
    ratio = float(tor["inertia_ratio"])
    j1, j2 = J * (1.0 - ratio), J * ratio
    wp = 2.0 * math.pi * tor["pole_freq_Hz"]
    k_t = wp * wp * j1 * j2 / J
    wz = 2.0 * math.pi * fz
    if 1.0 - k_t / (wz * wz * j2) < 0.0:
        fz_min = tor["pole_freq_Hz"] * math.sqrt(1.0 - ratio)
        raise InputError(
            f"emulator.torsion.zero_freq_Hz = {fz:g} Hz is below {fz_min:.4g} Hz, the "
            "lowest zero of the two-inertia model (encoder on the disk) for this "
            "pole_freq_Hz and inertia_ratio",
            hint="raise zero_freq_Hz, or set it to 0 for an encoder on the hub (no zero)")


#: Command-line options that reach an FPGA command: the documented range each must respect
#: (:mod:`labctl.core.fpgalimits`) and its units. Checked before the bench is opened, so a
#: refusal names the option the user typed, not the protocol field it would have become.
OPTION_RANGES: dict[str, tuple[tuple[float, float], str, str]] = {
    "--freq": (DRIVE_FREQ_HZ, "Hz", "the FPGA's drive-frequency range"),
    "--centre": (DRIVE_FREQ_HZ, "Hz", "the FPGA's drive-frequency range"),
    "--rate": (LOOP_RATE_HZ, "Hz", "the FPGA's loop-rate range"),
    "--kp": ((0.0, LOOP_GAIN_MAX), "1/rad", "the FPGA's gain range"),
    "--ki": ((0.0, LOOP_GAIN_MAX), "1/(rad s)", "the FPGA's gain range"),
    "--kd": ((0.0, LOOP_GAIN_MAX), "s/rad", "the FPGA's gain range"),
    "--d-filter": (D_FILTER_HZ, "Hz", "the FPGA's derivative-filter range"),
}


def check_options(values: Mapping[str, float | None]) -> None:
    """Refuse option values outside the FPGA's documented ranges (:data:`OPTION_RANGES`).

    Parameters
    ----------
    values
        Option name (``"--freq"``, ``"--kp"``, ...) -> the value given, or None if not given.

    Raises
    ------
    InputError
        Naming the first option out of range, its value, the range and its units; also a
        ``--d-filter`` at or above half the ``--rate`` (the loop's Nyquist frequency).
    """
    for option, value in values.items():
        if value is None:
            continue
        (lo, hi), units, what = OPTION_RANGES[option]
        if not (math.isfinite(value) and lo <= value <= hi):
            raise InputError(f"{option} {value:g}: outside {what}, {lo:g}..{hi:g} {units}",
                             hint=f"give {option} between {lo:g} and {hi:g} {units}")
    rate, corner = values.get("--rate"), values.get("--d-filter")
    if rate is not None and corner is not None and corner >= rate / 2:
        raise InputError(f"--d-filter {corner:g} Hz must be below --rate / 2 = {rate / 2:g} Hz "
                         "(the loop's Nyquist frequency)")


def check_drive_band(what: str, lo_hz: float, hi_hz: float) -> None:
    """Refuse a band of drive frequencies that leaves the FPGA's documented range.

    Parameters
    ----------
    what
        The options that set the band, as the user wrote them (``--centre 1200 --span 1000``).
    lo_hz, hi_hz
        The band's ends, Hz.

    Raises
    ------
    InputError
        Naming ``what``, the band and the range.
    """
    lo, hi = DRIVE_FREQ_HZ
    if not (lo <= lo_hz and hi_hz <= hi):
        raise InputError(f"{what}: the band {lo_hz:g}..{hi_hz:g} Hz leaves the FPGA's "
                         f"drive-frequency range, {lo:g}..{hi:g} Hz",
                         hint="move the centre or narrow the span")


def check_against_device(loaded: LoadedBench, n_channels: int) -> None:
    """What :func:`parse_bench` cannot know offline: the bench file against the device.

    Parameters
    ----------
    loaded
        The bench file, validated.
    n_channels
        Drive channels the FPGA reports (``identify``).

    Raises
    ------
    ConfigError
        ``stator.n`` differs from the channels the FPGA drives (every path, capture and
        calibration would have the wrong shape).
    """
    n = int(loaded.config.stator["n"])
    if n != int(n_channels):
        raise ConfigError(f"{n} actuators, but the FPGA drives {n_channels} channels",
                          path=loaded.config.source, key="stator.n",
                          hint=f"set n = {n_channels} (one actuator per channel)")


def load_bench_file(path: Path) -> LoadedBench:
    """Read and validate a bench file; errors name the file and key."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError("no such file", path=str(path),
                          hint="give an existing bench TOML with --bench, or leave --bench "
                          "out to use the built-in emulated bench") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"cannot read: {exc}", path=str(path)) from None
    return parse_bench(text, str(path))


def resolve_bench(path: Path | None) -> LoadedBench:
    """The bench a command runs on: ``--bench``, else ./labctl.toml, else the built-in one."""
    if path is not None:
        return load_bench_file(path)
    if DEFAULT_BENCH_FILE.exists():
        return load_bench_file(DEFAULT_BENCH_FILE)
    loaded = load_bench_file(BUILTIN_BENCH)
    return LoadedBench(
        BenchConfig(**{**loaded.config.__dict__, "source": "built-in emulated bench"}),
        loaded.emulator, loaded.explicit)


def explain(loaded: LoadedBench) -> list[dict[str, Any]]:
    """Every key of the bench with its value, origin (file/default), unit and meaning."""
    rows: list[dict[str, Any]] = []
    cfg = loaded.config
    values: dict[str, Any] = {
        "stator": cfg.stator, "ports": cfg.ports, "limits": cfg.limits, "rotor": cfg.rotor,
        "controller": cfg.controller, "sensors": cfg.sensors,
    }
    if loaded.emulator is not None:
        values["emulator"] = loaded.emulator.params

    def walk(prefix: str, schema: dict[str, Any], vals: dict[str, Any]) -> None:
        for key, spec in schema.items():
            where = f"{prefix}.{key}"
            if isinstance(spec, dict):
                walk(where, spec, vals.get(key, {}))
                continue
            origin = "file" if key in loaded.explicit.get(prefix, set()) else "default"
            rows.append({"key": where, "value": vals.get(key), "origin": origin,
                         "units": spec.units, "meaning": spec.doc})

    for sec, vals in values.items():
        if sec == "ports" and loaded.emulator is not None:
            continue
        walk(sec, SCHEMA[sec], vals)
    return rows

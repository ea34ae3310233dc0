"""The Bench: everything a bench TOML names, opened together, kept alive, always left safe.

Procedures see the :class:`drivers.interface.Bench` protocol (``bench.fpga``,
``bench.amplifiers``, ``bench.encoder``, ``bench.limits``, ``bench.config``,
``bench.bench_id``, ``bench.calibration``) and never the emulator. :class:`SerialBench` is
the implementation over pyserial URLs, a context manager::

    with SerialBench(config) as bench:
        bench.load_calibration(entry)          # the bench's current calibration, if any
        bench.amplifiers.enable()
        bench.fpga.frequency_hz = 28e3
        bench.fpga.output_enable(True)
        bench.fpga.set_drive([0.5, 0.4, 0.3], [0, 2.1, 4.2])   # ramped at the slew limit
        cap = bench.fpga.capture_sensors(n_periods=280, repeats=10)

Opening: every port is opened (a second process is refused by the transport's lock),
every device identified (the FPGA's serial number is the bench id of the run store; a
device that does not answer is named with its port), the amplifier rack's gain and rating
read into the limits, the watchdogs set and a drive left on by someone else ramped down.
A keep-alive thread per link sends ``get_position`` + ``status`` and ``amp_status`` every
quarter watchdog period (a request restarts the device watchdog), also while a long
operation runs (the transport's wait for it does not hold the link); it also watches the
rotor speed, the amplifier faults and a watchdog that fired during the session, and trips
the bench (outputs and amplifiers off at once) on any of them.

Calibration: the FPGA forgets its control path at power-up, so the caller that knows the
bench's current calibration (the CLI's bench context reads it from the run store's bench
state, keyed by :attr:`SerialBench.bench_id`) hands it to :meth:`SerialBench.load_calibration`
once the bench is open. The drivers never read the run store.

Read-only (``read_only=True``, for ``labctl bench info``): the devices are identified and
read (``identify``, ``status``, ``amp_status``, ``get_position``) and nothing else is sent:
no watchdog, no ramp of a drive left on, no keep-alive, no shutdown on close; any request
that could start something is refused.

Closing (normal exit, exception, Ctrl-C/SIGINT, SIGTERM): abort any long operation, ramp
the drive to zero at the slew limit, outputs off, amplifiers off. SIGINT raises
KeyboardInterrupt and SIGTERM :class:`BenchTerminated` (a SystemExit with code 143) in the
main thread, so the ``with`` block unwinds through the shutdown; the previous handlers are
restored on close. Further signals during the (bounded) shutdown are ignored. Handlers are
installed only when the bench is opened in the main thread. If the process is killed
(SIGKILL) the device watchdog switches the outputs off within its time, also during a long
operation on a device with capability ``op watchdog``; on one without it, captures and
(protocol 1.1) loop runs go as operations of at most 1 s, so at most that much later.
"""

from __future__ import annotations

import copy
import logging
import os
import re
import signal
import threading
import time
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

import drivers.protocol as P
from drivers.amplifiers import AmplifierFault, Amplifiers
from drivers.descriptors import record
from drivers.encoder import Encoder
from drivers.fpga import UNGUARDED_CAPTURE_S, ControlPath, Fpga, Identity
from drivers.limits import Limits
from drivers.transport import (
    DEFAULT_RETRIES,
    DEFAULT_TIMEOUT,
    LinkError,
    PortBusyError,
    Transport,
    is_labctl_process,
    lock_holders,
)
from labctl.core.benchstate import fpga_bench_id
from labctl.core.errors import HardwareError, InputError, LabctlError

if TYPE_CHECKING:  # pragma: no cover
    from labctl.core.config import BenchConfig

log = logging.getLogger("labctl.bench")

#: Default watchdog time set on every device while the bench is open, s.
DEFAULT_WATCHDOG_S = 2.0


class BenchTerminated(SystemExit):
    """Raised in the main thread by SIGTERM while a bench is open (exit code 143)."""

    def __init__(self, signum: int = signal.SIGTERM) -> None:
        super().__init__(128 + int(signum))


def open_transport(role: str, url: str, **kwargs: Any) -> Transport:
    """Open one device's link; errors name the device and its port.

    Raises
    ------
    PortBusyError, HardwareError, InputError
        As :class:`Transport`, with ``role`` (e.g. ``"FPGA (ports.fpga)"``) in the message.
    """
    try:
        return Transport(url, **kwargs)
    except LabctlError as exc:
        named = copy.copy(exc)          # keeps what it carries (PortBusyError.holder_pid)
        named.message = f"{role}: {exc.message}"
        named.args = (named.message,)
        raise named from None


def identify(transport: Transport, role: str) -> Identity:
    """``identify`` one device; a device that does not answer is named with its port."""
    try:
        ident = record(Identity, transport.request("identify"))
    except LinkError as exc:
        raise HardwareError(f"{role} on {transport.url} does not answer: {exc.message}",
                            hint="check that it is powered and connected to that port "
                                 "(`labctl bench check` shows the ports of the bench TOML)"
                            ) from None
    except P.ProtocolError as exc:
        raise HardwareError(f"{role} on {transport.url} answers, but not in the labctl "
                            f"protocol: {exc.message}") from None
    if ident.proto_major != P.PROTOCOL_MAJOR:
        raise HardwareError(f"{role} on {transport.url} speaks protocol {ident.protocol}; "
                            f"labctl speaks {P.PROTOCOL_MAJOR}.{P.PROTOCOL_MINOR}",
                            hint="update labctl or the device firmware")
    return ident


class SerialBench:
    """The bench over pyserial URLs; see the module docstring.

    Parameters
    ----------
    config : BenchConfig
        The bench description: ``limits``, ``controller``, and ``ports`` unless the URLs
        are given here.
    fpga_url, amplifiers_url : str, optional
        Override ``config.ports`` (an emulated bench passes the emulator's URL). Without an
        amplifier URL the rack is the FPGA's (capability ``amplifier``).
    read_only : bool
        Only identify and read the devices (see the module docstring).
    wire_log : path, optional
        Log every frame of every link to this file (``--wire-log``).
    timeout, retries : float, int
        Transport settings.
    watchdog_s : float
        Watchdog time set on every device while open, s.
    keepalive : bool
        Run the keep-alive threads (tests of the watchdog switch it off).
    handle_signals : bool
        Install the SIGINT/SIGTERM handlers while open (main thread only).
    lock_dir : path
        Where the transports' port locks live.
    """

    def __init__(self, config: BenchConfig, *, fpga_url: str | None = None,
                 amplifiers_url: str | None = None, read_only: bool = False,
                 wire_log: str | Path | None = None, timeout: float = DEFAULT_TIMEOUT,
                 retries: int = DEFAULT_RETRIES, watchdog_s: float = DEFAULT_WATCHDOG_S,
                 keepalive: bool = True, handle_signals: bool = True,
                 lock_dir: str | Path = "/tmp") -> None:
        self.config = config
        ports = dict(config.ports or {})
        url = fpga_url or ports.get("fpga")
        self.amplifiers_url = amplifiers_url if fpga_url else (amplifiers_url
                                                               or ports.get("amplifiers"))
        if not url:
            raise InputError(f"bench {config.source}: no FPGA port",
                             hint='add [ports] fpga = "/dev/ttyUSB0" to the bench TOML')
        self.fpga_url: str = url
        self.read_only = read_only
        self._tkw: dict[str, Any] = dict(timeout=timeout, retries=retries, wire_log=wire_log,
                                         lock_dir=lock_dir)
        self.watchdog_s = float(watchdog_s)
        self._keepalive_on = keepalive and not read_only
        self._handle_signals = handle_signals
        self.limits = Limits.from_config(config.limits or {})
        self.transports: list[Transport] = []
        self.calibration: dict[str, Any] | None = None
        self.notes: list[str] = []
        self.bench_id = ""
        self._fault: LabctlError | None = None
        self._closing = False
        self._is_open = False
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._old_handlers: dict[int, Any] = {}
        self.fpga: Fpga
        self.amplifiers: Amplifiers
        self.encoder: Encoder

    # ------------------------------------------------------------------ open / close
    def __enter__(self) -> SerialBench:
        return self.open()

    def __exit__(self, exc_type: Any, exc: BaseException | None, tb: Any) -> None:
        self.close(exc)

    def open(self) -> SerialBench:
        """Open, identify and prepare every device (see the module docstring)."""
        if self._is_open:
            return self
        self._install_signals()
        try:
            self._open()
        except BaseException as exc:
            self.close(exc)
            raise
        self._is_open = True
        return self

    def _open(self) -> None:
        ft = open_transport("FPGA (ports.fpga)", self.fpga_url, **self._tkw)
        self.transports.append(ft)
        ident = identify(ft, "the FPGA")
        if not ident.has(P.CAP_DRIVE):
            raise HardwareError(f"the device on {ft.url} ({ident.model}) has no drive "
                                "capability: it is not the FPGA board",
                                hint="check [ports] fpga in the bench TOML")
        self.fpga = Fpga(ft, limits=self.limits, identity=ident)
        self.bench_id = fpga_bench_id(ident.serial)
        if self.amplifiers_url:
            at = open_transport("amplifier rack (ports.amplifiers)", self.amplifiers_url,
                                **self._tkw)
            self.transports.append(at)
            aid = identify(at, "the amplifier rack")
            if not aid.has(P.CAP_AMPLIFIER):
                raise HardwareError(f"the device on {at.url} ({aid.model}) is not an "
                                    "amplifier rack", hint="check [ports] amplifiers")
            self.amplifier_identity: Identity | None = aid
        else:
            if not ident.has(P.CAP_AMPLIFIER):
                raise HardwareError(
                    f"the bench names no amplifier port and the FPGA on {ft.url} has no "
                    "amplifier capability", hint="add [ports] amplifiers to the bench TOML")
            at = ft
            self.amplifier_identity = None
        self.amplifiers = Amplifiers(at, limits=self.limits)
        try:
            ast = self.amplifiers.status()
        except LinkError as exc:
            raise HardwareError(f"the amplifier rack on {at.url} does not answer: "
                                f"{exc.message}") from None
        self.limits = self.limits.with_amplifier(ast.gain_v, ast.v_max)
        if ast.gain_v > 0 and abs(ast.gain_v / self.limits.full_scale_V - 1) > 0.05:
            self.notes.append(
                f"the amplifier rack reports {ast.gain_v:g} V at full scale, the bench TOML "
                f"says limits.full_scale_V = {self.limits.full_scale_V:g} V: drive amplitudes "
                f"are limited to {self.limits.max_amplitude:.4g} of full scale so the output "
                f"stays within {self.limits.max_voltage_V:g} V")
        self.fpga.limits = self.amplifiers.limits = self.limits
        self.encoder = Encoder(self.fpga, limits=self.limits, on_overspeed=self._trip)
        for dev in (self.fpga, self.amplifiers, self.encoder):
            dev.guard = self._guard
        self.fpga.describe_amp_fault = lambda: self.amplifiers.status().describe_faults()
        if not self.fpga.has_op_watchdog:
            uncut = "modulations" + ("" if self.fpga.has_loop_rest else " and loop runs")
            self.notes.append(
                f"the FPGA (firmware {self.fpga.identity.firmware}) holds its watchdog while "
                "an operation runs (no capability op watchdog): captures"
                + (" and loop runs" if self.fpga.has_loop_rest else "")
                + f" go as operations of at most {UNGUARDED_CAPTURE_S:g} s; {uncut} cannot "
                "be cut, so a host that dies during one leaves the outputs on until it ends "
                "(then "
                f"{self.watchdog_s:g} s)")
        if self.read_only:
            if self.fpga.sync().outputs_enabled:
                self.notes.append("the FPGA's outputs are on (left as they are: read-only)")
            return
        for t in self.transports:
            t.request("set_watchdog", timeout_s=self.watchdog_s)
        if self.fpga.has_tracking:
            # a tracker left on by an earlier host: every command starts untracked (a
            # resonance or a calibration's identification must hold the frequency it sets)
            self.fpga.configure_tracking(None)
        st = self.fpga.sync()
        if st.outputs_enabled:
            # someone left the drive on: its amplitude is unknown, ramp down from full scale
            self.notes.append("the FPGA's outputs were on at opening: ramped to zero")
            if st.op_state == P.OpState.RUNNING:
                ft.request("abort")
            self.fpga.assume_drive(np.ones(self.fpga.n_channels))
            self.fpga.ramp_to_zero()
            self.fpga.outputs_off()
        if self._keepalive_on:
            self._start_keepalive()

    # ------------------------------------------------------------------ calibration
    def load_calibration(self, entry: Mapping[str, Any]) -> dict[str, Any] | None:
        """Load a calibration into the FPGA's control path and keep its description.

        Parameters
        ----------
        entry : mapping
            The bench's current calibration as the bench state holds it (``line``,
            optional ``amplitudes``/``table``, ``source`` run file, ``time``).

        Returns
        -------
        dict or None
            :attr:`calibration`: ``source``, ``time``, ``line``, ``path_crc`` (hex),
            ``path_points``, ``amplitude_range``; None (and a note) for an entry without a
            control line.
        """
        if "line" not in entry:
            self.notes.append(f"the current calibration ({entry.get('source')}) has no "
                              "control line: no control path loaded")
            return None
        source = str(entry.get("source", ""))
        path = self.fpga.load_calibration(entry, source=source)
        self.calibration = _calibration_summary(entry, path)
        return self.calibration

    def describe_calibration(self, entry: Mapping[str, Any]) -> dict[str, Any]:
        """What :meth:`load_calibration` would load for ``entry``, and whether the FPGA holds
        it now: its ``status.path_crc`` against the path's CRC (reads ``status`` only).

        Returns
        -------
        dict
            As :attr:`calibration` (``line`` None, no path, for an entry without a control
            line), plus ``fpga_path_crc`` (hex, ``"00000000"``: no path) and ``loaded``.
        """
        held = self.fpga.status().path_crc
        out: dict[str, Any] = {"source": str(entry.get("source", "")), "time": entry.get("time"),
                               "line": None, "path_crc": None}
        if "line" in entry:
            out = _calibration_summary(entry, self.fpga.calibration_path(
                entry, source=out["source"]))
        out.update(fpga_path_crc=f"{held:08x}", loaded=out["path_crc"] == f"{held:08x}")
        return out

    def close(self, exc: BaseException | None = None) -> None:
        """Shut down (abort, ramp to zero, outputs off, amplifiers off) and close the ports.

        On a normal exit a failed shutdown raises HardwareError; after an exception it is
        logged, so the original error is the one reported.
        """
        self._closing = True
        try:
            self._stop.set()
            for th in self._threads:
                th.join(timeout=5 * float(self._tkw["timeout"]) + 1)
            self._threads.clear()
            opened = getattr(self, "fpga", None) is not None
            failed = self.safe_off() if opened and not self.read_only else []
        finally:
            for t in self.transports:
                try:
                    t.close()
                except Exception:  # pragma: no cover - closing a dead port
                    log.exception("closing %s", t.url)
            self.transports.clear()
            self._is_open = False
            self._restore_signals()
        if failed:
            text = ("could not leave the bench safe: " + "; ".join(failed)
                    + f". The device watchdog switches the outputs off within "
                    f"{self.watchdog_s:g} s of silence")
            if exc is None:
                raise HardwareError(text, hint="run `labctl bench off`, and check the links")
            log.error("%s", text)

    def safe_off(self) -> list[str]:
        """Abort any long operation, ramp the drive to zero, outputs off, amplifiers off.

        Every step is tried even if an earlier one failed. Returns the failures (empty when
        everything answered).
        """
        failed: list[str] = []
        fpga = self.fpga

        def step(what: str, fn: Any) -> bool:
            try:
                fn()
                return True
            except (LabctlError, OSError) as exc:
                failed.append(f"{what}: {exc}")
                log.warning("bench shutdown: %s failed: %s", what, exc)
                return False

        ft = fpga.transport
        step("abort", lambda: ft.request("abort"))
        if fpga.outputs_on:
            step("ramp to zero", fpga.ramp_down_from_worst)
        step("outputs off", lambda: ft.request("output_enable", enable=False))
        fpga.note_outputs_off()
        if fpga.tracking is not None:
            step("tracker off", lambda: fpga.configure_tracking(None))
        amps = getattr(self, "amplifiers", None)
        if amps is not None:
            step("amplifiers off", lambda: amps.transport.request("amp_enable", enable=False))
        return failed

    # ------------------------------------------------------------------ faults
    def _guard(self, cmd: str, fields: Mapping[str, Any]) -> None:
        if self.read_only:
            raise InputError(f"{cmd}: the bench is open read-only", hint="open it without "
                             "read_only to drive it")
        # the shutdown itself (ramp to zero) must get through after a trip
        if self._fault is not None and not self._closing:
            raise self._fault

    def check(self) -> None:
        """Raise the fault that tripped the bench (over-speed, amplifier fault, lost link)."""
        if self._fault is not None:
            raise self._fault

    def _trip(self, text: str, fault: LabctlError | None = None) -> None:
        """Outputs and amplifiers off at once (no ramp: this is an emergency)."""
        if self._fault is None:
            self._fault = fault or HardwareError(text)
        log.error("bench tripped: %s", text)
        for t, cmd in ((self.fpga.transport, "output_enable"),
                       (self.amplifiers.transport, "amp_enable")):
            try:
                t.request(cmd, enable=False)
            except LabctlError as exc:
                log.error("trip: %s on %s failed: %s", cmd, t.url, exc)
        self.fpga.note_outputs_off()

    # ------------------------------------------------------------------ keep-alive
    def _start_keepalive(self) -> None:
        period = min(0.5, self.watchdog_s / 4)
        shared = self.amplifiers.transport is self.fpga.transport
        jobs = [("fpga", self._ping_fpga_and_amps if shared else self._ping_fpga)]
        if not shared:
            jobs.append(("amplifiers", self._ping_amps))
        for name, job in jobs:
            th = threading.Thread(target=self._keepalive, args=(job, period),
                                  name=f"labctl-keepalive-{name}", daemon=True)
            th.start()
            self._threads.append(th)

    def _keepalive(self, job: Any, period: float) -> None:
        while not self._stop.wait(period):
            if self._fault is not None or self._closing:
                continue
            try:
                job()
            except (AmplifierFault, HardwareError) as exc:
                if self._closing:
                    return
                if isinstance(exc, LinkError):
                    self._fault = HardwareError(f"keep-alive: {exc.message}", hint=exc.hint)
                    log.error("keep-alive failed: %s", exc)
                elif self._fault is None:
                    self._trip(exc.message, exc)

    def _ping_fpga(self) -> None:
        if self.fpga.identity.has(P.CAP_ENCODER):
            self.encoder.read()          # traffic for the watchdog + the over-speed check
        st = self.fpga.transport.request("status")
        if st["watchdog_tripped"] and self.fpga.outputs_on and not self._closing:
            # output_enable(1) cleared the flag: it fired during this session, and every
            # value measured from then on would be of a bench switched off
            self._trip(f"the FPGA's watchdog switched its outputs off: no valid request "
                       f"reached it for {self.watchdog_s:g} s (a failing link, or this "
                       "process stalled)")

    def _ping_amps(self) -> None:
        self.amplifiers.check()

    def _ping_fpga_and_amps(self) -> None:
        self._ping_fpga()
        self._ping_amps()

    # ------------------------------------------------------------------ signals
    def _install_signals(self) -> None:
        if not self._handle_signals or threading.current_thread() is not threading.main_thread():
            return
        for sig in (signal.SIGINT, signal.SIGTERM):
            self._old_handlers[sig] = signal.getsignal(sig)
            signal.signal(sig, self._on_signal)

    def _restore_signals(self) -> None:
        for sig, old in self._old_handlers.items():
            signal.signal(sig, old if old is not None else signal.SIG_DFL)
        self._old_handlers.clear()

    def _on_signal(self, signum: int, frame: Any) -> None:
        if self._closing:
            log.warning("signal %d during the bench shutdown ignored: switching off", signum)
            return
        if signum == signal.SIGINT:
            raise KeyboardInterrupt
        raise BenchTerminated(signum)

    # ------------------------------------------------------------------ info
    def info(self) -> dict[str, Any]:
        """Every device the bench names, with identity and state, and the calibration."""
        fpga = self.fpga.describe()
        amps = self.amplifiers.describe()
        amps["shared_with_fpga"] = self.amplifier_identity is None
        if self.amplifier_identity is not None:
            a = self.amplifier_identity
            amps.update(model=a.model, serial=a.serial, firmware=a.firmware,
                        protocol=a.protocol)
        enc: dict[str, Any] = {"present": self.fpga.identity.has(P.CAP_ENCODER)}
        if enc["present"]:
            pos = self.encoder.read()
            enc.update(counts=pos.counts, angle_rad=pos.theta_rad, encoder_ok=pos.encoder_ok,
                       cpr=self.fpga.encoder_cpr)
        lim = self.limits
        return {
            "bench": self.config.name, "source": self.config.source,
            "emulated": self.config.emulated, "bench_id": self.bench_id,
            "fpga": fpga, "amplifiers": amps, "encoder": enc,
            "calibration": self.calibration,
            "limits": {"max_drive": lim.max_drive, "full_scale_V": lim.full_scale_V,
                       "max_slew_per_s": lim.max_slew_per_s,
                       "max_speed_rad_s": lim.max_speed_rad_s,
                       "max_amplitude": lim.max_amplitude, "max_voltage_V": lim.max_voltage_V},
            "notes": list(self.notes),
        }

    def __repr__(self) -> str:
        return f"SerialBench({self.fpga_url!r}, bench_id={self.bench_id!r})"


def _calibration_summary(entry: Mapping[str, Any], path: ControlPath) -> dict[str, Any]:
    return {"source": str(entry.get("source", "")), "time": entry.get("time"),
            "line": dict(entry["line"]), "path_crc": f"{path.crc():08x}",
            "path_points": path.n_points,
            "amplitude_range": [float(path.amplitudes.min()), float(path.amplitudes.max())],
            # the frequency tracker's reference (None: a calibration stored without one)
            "tracking": entry.get("tracking")}


#: How long ``labctl bench off`` waits for a SIGTERMed holder of the port to let it go, s.
TERM_WAIT_S = 1.0
#: ... and after SIGKILL, s.
KILL_WAIT_S = 1.0
#: What the user must do when the bench cannot be switched off from here.
ESTOP_HINT = ("press the bench's hardware emergency stop (or switch the amplifier rack's "
              "mains off) now")


def stop_port_holder(err: PortBusyError, url: str, *, term_wait_s: float = TERM_WAIT_S,
                     kill_wait_s: float = KILL_WAIT_S) -> str:
    """Stop the labctl process that holds ``url`` (``err`` from opening it), to switch the
    bench off in its place: SIGTERM (it ramps down, disables the amplifiers and closes its
    run as ``aborted``), then SIGKILL if the lock is still held after ``term_wait_s``.

    The pid the lock file names must really hold the lock (``/proc/locks``) and run labctl
    (its command line); no other process is ever signalled.

    Returns
    -------
    str
        What was done, for the user (``"stopped labctl process 4242 (SIGTERM, 0.31 s)"``).

    Raises
    ------
    HardwareError
        The holder is unknown, not labctl, this process, or still holds the port after
        SIGKILL; the message says why.
    """
    pid, path = err.holder_pid, err.lock_file
    if pid is None or path is None:
        raise HardwareError(f"port {url} is held by a process labctl cannot name: "
                            f"{err.message}", hint=ESTOP_HINT)
    if pid == os.getpid():
        raise HardwareError(f"port {url} is held by this very process (pid {pid})",
                            hint=ESTOP_HINT)
    holders = lock_holders(path)
    if holders is None:
        raise HardwareError(f"port {url}: cannot check that pid {pid} holds its lock {path} "
                            "(no /proc/locks): not signalled", hint=ESTOP_HINT)
    if pid not in holders:
        raise HardwareError(f"port {url}: its lock file {path} names pid {pid}, which does "
                            f"not hold the lock (held by {sorted(holders) or 'nobody'}): not "
                            "signalled", hint=ESTOP_HINT)
    if not is_labctl_process(pid):
        raise HardwareError(f"port {url} is held by pid {pid}, which is not a labctl "
                            "process: not signalled", hint=ESTOP_HINT)
    t0 = time.monotonic()
    for sig, wait in ((signal.SIGTERM, term_wait_s), (signal.SIGKILL, kill_wait_s)):
        log.info("bench off: sending %s to labctl process %d, which holds %s",
                    sig.name, pid, url)
        try:
            os.kill(pid, sig)
        except ProcessLookupError:
            pass                       # it has just ended: its lock goes with it
        except PermissionError:
            raise HardwareError(f"port {url} is held by labctl process {pid}, which this "
                                "user may not signal (another user's)",
                                hint=ESTOP_HINT) from None
        t_end = time.monotonic() + wait
        while time.monotonic() < t_end:
            if pid not in (lock_holders(path) or set()):
                return (f"stopped labctl process {pid}, which held {url} ({sig.name}, "
                        f"{time.monotonic() - t0:.2f} s)")
            time.sleep(0.02)
    raise HardwareError(f"labctl process {pid} still holds {url} after SIGTERM and SIGKILL",
                        hint=ESTOP_HINT)


def emergency_off(fpga_url: str, amplifiers_url: str | None = None, *,
                  timeout: float = 0.5, retries: int = 3, wire_log: str | Path | None = None,
                  lock_dir: str | Path = "/tmp", take_over: bool = False) -> dict[str, Any]:
    """Outputs off and amplifiers disabled at once (``labctl bench off``), no ramp.

    Sends ``output_enable(0)`` first (the fastest way to stop the drive; it also ends a
    running operation), then ``amp_enable(0)``, then ``abort``, and reads back ``status`` /
    ``amp_status`` to confirm. Every device is tried even if another does not answer.

    Parameters
    ----------
    take_over : bool
        A port held by another labctl process: stop that process first
        (:func:`stop_port_holder`) and switch off in its place. Otherwise the port is
        reported busy.

    Returns
    -------
    dict
        Per device: port and the confirmed state; ``stopped``: what was done to the
        processes that held a port (empty if none).

    Raises
    ------
    HardwareError
        Naming every device (and port) that did not confirm, after trying them all.
    """
    kw = dict(timeout=timeout, retries=retries, wire_log=wire_log, lock_dir=lock_dir)
    out: dict[str, Any] = {"stopped": []}
    problems: list[str] = []
    links: list[Transport] = []

    def open_one(role: str, url: str) -> Transport | None:
        try:
            try:
                t = open_transport(role, url, **kw)
            except PortBusyError as exc:
                if not take_over:
                    raise
                out["stopped"].append(stop_port_holder(exc, url))
                t = open_transport(role, url, **kw)
        except LabctlError as exc:
            problems.append(str(exc.message))
            return None
        links.append(t)
        return t

    try:
        ft = open_one("FPGA (ports.fpga)", fpga_url)
        at = open_one("amplifier rack (ports.amplifiers)", amplifiers_url) \
            if amplifiers_url else ft
        if ft is not None:
            try:
                ft.request("output_enable", enable=False)
                if at is ft:
                    ft.request("amp_enable", enable=False)
                ft.request("abort")
                st = ft.request("status")
                out["fpga"] = {"port": ft.url, "outputs_enabled": bool(st["outputs_enabled"])}
                if st["outputs_enabled"]:
                    problems.append(f"the FPGA on {ft.url} still reports its outputs on")
            except LabctlError as exc:
                problems.append(f"the FPGA on {ft.url}: {exc.message}")
        if at is not None:
            try:
                if at is not ft:
                    at.request("amp_enable", enable=False)
                ast = at.request("amp_status")
                out["amplifiers"] = {"port": at.url, "enabled": bool(ast["enabled"])}
                if ast["enabled"]:
                    problems.append(f"the amplifier rack on {at.url} still reports itself "
                                    "enabled")
            except LabctlError as exc:
                problems.append(f"the amplifier rack on {at.url}: {exc.message}")
    finally:
        for t in links:
            t.close()
    if problems:
        text = "; ".join(problems)
        held = re.search(r"held by pid (\d+)", text)
        hint = (f"process {held.group(1)} holds the port and runs the bench: Ctrl-C it or "
                f"`kill -TERM {held.group(1)}` (it ramps the outputs down and disables the "
                f"amplifiers); if the bench is driven, {ESTOP_HINT}") if held else ESTOP_HINT
        raise HardwareError("bench off incomplete: " + text, hint=hint)
    return out

"""How a position loop ends (protocol 1.1, ``configure_rest``), judged by the emulator's truth.

A 1.0 loop leaves the drive at its last u when ``run_loop`` ends; with a friction
compensation that u turns the rotor on while the host reads the log. ZERO drops u to 0 at
the end; HOLD keeps the loop closed on its last reference until the next drive command, and
a following ``run_loop`` continues its state. On a 1.0 firmware the host zeroes u itself
when the device reports the end.
"""

from __future__ import annotations

import contextlib
import math

import pytest

from drivers import LoopSettings, RestSettings, SerialBench
from labctl.core.config import BUILTIN_BENCH, parse_bench
from labctl.core.store.writer import RunStore
from procedures.calibrate import CalibrateParams, calibrate
from procedures.capture import energise
from procedures.closedloop import configure, lasting_position, release, run_closed

FREQ = 28035.0
COUNT = 2 * math.pi / 16384
#: a loop whose u at rest is well above breakaway: a stale u would turn the rotor
PUSHY = dict(kp=0.5, ki=0.0, kd=0.6, d_filter_hz=2.0, deadzone=0.1, dz_band=1e-4)


@contextlib.contextmanager
def emulated(extra: str = ""):
    from sim.emulator import start_emulator

    loaded = parse_bench(BUILTIN_BENCH.read_text() + extra, "b.toml")
    with start_emulator(loaded.emulator, loaded.config.stator, port="tcp") as h, \
            SerialBench(loaded.config, fpga_url=h.url, handle_signals=False) as bench:
        yield bench, h


@pytest.fixture(scope="module")
def calibration(tmp_path_factory):
    """The built-in ring's calibration (u = 0 is its point of no torque)."""
    with emulated() as (bench, _h):
        run = RunStore(tmp_path_factory.mktemp("cal")).create("calibrate", params={},
                                                              bench={})
        with run:
            res = calibrate(bench, run, CalibrateParams(freq_hz=FREQ, settle_s=0.05,
                                                        verify_points=3))
    return {**res.calibration_entry(), "freq_hz": FREQ, "source": "test"}


@pytest.fixture
def bench_on(calibration):
    @contextlib.contextmanager
    def on(extra: str = ""):
        with emulated(extra) as (bench, h):
            bench.load_calibration(calibration)
            bench.fpga.frequency_hz = FREQ
            energise(bench)
            yield bench, h
    return on


def short_step(bench, mode: int) -> None:
    bench.fpga.configure_loop(LoopSettings.from_controller(bench.config.controller, **PUSHY))
    bench.fpga.configure_rest(RestSettings(end_mode=mode))
    bench.fpga.ramp_to_u(0.0)
    bench.fpga.run_loop([(0.0, 0.0), (0.05, 0.0), (0.05, 0.2)], 0.6, relative=True)


def angle_counts(h) -> float:
    return h.truth()["angle_rad"] / COUNT


def test_keep_leaves_a_stale_u_that_drives_the_rotor_and_zero_does_not(bench_on) -> None:
    with bench_on() as (bench, h):
        short_step(bench, 0)                            # KEEP, protocol 1.0's end
        h.settle(0.2)
        keep = h.truth()
        short_step(bench, 1)                            # ZERO
        h.settle(0.2)
        zero = h.truth()
    stiction = keep["params"]["stiction"]
    assert abs(keep["drive"]["u"]) >= 0.09              # the dead-zone offset, left on
    assert abs(keep["film_torque_Nm"]) > stiction        # it drives the rotor on
    assert zero["drive"]["u"] == 0.0
    assert abs(zero["film_torque_Nm"]) < 0.1 * abs(keep["film_torque_Nm"])


def test_hold_keeps_the_loop_closed_until_the_next_drive_command(bench_on) -> None:
    with bench_on() as (bench, h):
        short_step(bench, 2)                            # HOLD
        t0 = h.truth()["time_s"]
        h.settle(0.4)                                   # idle time: the held loop ticks
        t1 = h.truth()
        assert t1["time_s"] - t0 >= 0.4 - 1e-9
        assert t1["drive"]["mode"] == "path"
        release(bench)                                  # ramp_to_u(0): ends the hold
        assert h.truth()["drive"]["u"] == 0.0


def test_a_held_loop_continues_into_the_next_run_without_a_reset(bench_on) -> None:
    with bench_on() as (bench, h):
        end = configure(bench, dict(LoopSettings.from_controller(
            bench.config.controller).__dict__, kp=0.5, ki=0.2, kd=0.6, d_filter_hz=2.0))
        assert end.how == "hold"
        bench.fpga.ramp_to_u(0.0)
        target = h.truth()["angle_rad"] + 0.3
        first = run_closed(bench, [(0.0, target)], 0.5, end, relative=False)
        second = run_closed(bench, [(0.0, target)], 0.5, end, relative=False)
        # the second chunk starts where the first left off: no jump of u at the boundary
        # (a fresh law would restart with I = 0 and the derivative state cleared)
        jump = abs(float(second.u[0]) - float(first.u[-1]))
        assert jump < 0.05, (float(first.u[-1]), float(second.u[0]))
        release(bench)
        final = lasting_position(bench)
        assert final.settled and not h.truth()["outputs_enabled"]
        assert final.counts == h.truth()["encoder_counts"]


def test_a_1_0_firmware_is_ended_by_the_host(bench_on) -> None:
    with bench_on("\n[emulator.firmware]\nloop_rest = false\n") as (bench, h):
        assert not bench.fpga.has_loop_rest
        assert "loop rest" not in bench.fpga.identity.capability_names
        from labctl.core.errors import HardwareError

        with pytest.raises(HardwareError, match="no loop rest band"):
            bench.fpga.configure_rest(RestSettings())
        loop = dict(LoopSettings.from_controller(bench.config.controller).__dict__, **PUSHY,
                    rest_band=1.5 * COUNT, rest_exit=4 * COUNT)
        end = configure(bench, loop)
        assert end.how == "host" and any("protocol 1.0" in n for n in end.notes)
        bench.fpga.ramp_to_u(0.0)
        run_closed(bench, [(0.0, 0.0), (0.05, 0.0), (0.05, 0.2)], 0.6, end, relative=True)
        assert h.truth()["drive"]["u"] == 0.0           # zeroed before the log was read


BENCH_B = "\n[emulator.torsion]\npole_freq_Hz = 3.7\nzero_freq_Hz = 3.2\n"


@pytest.mark.parametrize("land_s, bound", [(0.0, None), (2.0, 0.08)])
def test_the_drive_goes_off_slowly_enough_for_the_rotor_to_land_in_place(
        bench_on, land_s: float, bound: float | None) -> None:
    """A drive switched off at the slew limit leaves a transient travelling wave in the
    ring as it falls; the twist it gives the disk at touchdown stays. On bench B the encoder
    sees the disk: the slew-limited ramp moves it ~0.45 counts, the 2 s ramp < 0.08."""
    with bench_on(BENCH_B) as (bench, h):
        bench.fpga.ramp_to_u(0.0)
        h.settle(1.5)                # lift-off rings the hub's twist out; the film holds none
        before = angle_counts(h)
        t0 = h.truth()["time_s"]
        final = lasting_position(bench, land_s=land_s)
        took = h.truth()["time_s"] - t0           # device time: the host waits on the device
        shift = angle_counts(h) - before
    assert not h.truth()["outputs_enabled"] and final.settled
    if bound is None:
        assert abs(shift) > 0.2, shift         # the fast ramp's shift: what LAND_S avoids
    else:
        assert abs(shift) < bound, shift
        assert took >= land_s



def test_a_1_0_loop_ended_away_from_u0_is_zeroed_and_its_log_still_read(bench_on) -> None:
    """The host's end of a 1.0 loop ramps u to 0 at the slew limit while the log is read.
    Waiting for that ramp is a device operation: started before the read, it made the
    loop's log unreadable (NO_DATA: not the last operation). And the host must take the
    drive the loop left as the ramp's start, or it skips the ramp (a jump of the drive)."""
    with bench_on("\n[emulator.firmware]\nloop_rest = false\n") as (bench, h):
        end = configure(bench, dict(LoopSettings.from_controller(bench.config.controller)
                                    .__dict__, **PUSHY))
        bench.fpga.ramp_to_u(0.0)
        ramps: list[float] = []
        set_drive = bench.fpga.set_drive
        bench.fpga.set_drive = lambda *a, **kw: ramps.append(set_drive(*a, **kw)) or ramps[-1]
        # ended 20 ms after a 0.2 rad step: the loop's u is still far from 0
        log = run_closed(bench, [(0.0, 0.0), (0.05, 0.0), (0.05, 0.2)], 0.07, end,
                         relative=True)
        assert abs(float(log.u[-1])) > 0.05, "the loop must end away from u = 0"
        assert len(log.counts) >= 60
        truth = h.truth()["drive"]
        assert truth["u"] == 0.0 and truth["mode"] == "path"
        assert not bench.fpga.status().ramping
        assert len(ramps) == 1 and ramps[0] > 0      # ramped from where the loop left it


def test_a_ramp_not_waited_for_is_superseded_by_the_next_drive(bench_on) -> None:
    """``ramp_to_u(u, wait=False)`` leaves the path's u to :meth:`finish_ramp`; a drive
    commanded in between replaces it, and a later ``finish_ramp`` must not switch the drive
    back to the path."""
    with bench_on() as (bench, h):
        bench.fpga.ramp_to_u(0.0)
        bench.fpga.ramp_to_u(0.6, wait=False)
        assert h.truth()["drive"]["mode"] == "direct"        # ramping, not yet on the path
        bench.fpga.ramp_to_zero()
        bench.fpga.finish_ramp()
        drive = h.truth()["drive"]
        assert drive["mode"] == "direct" and not any(drive["amplitude"]), drive

"""The FPGA's loop law: the one implementation the emulator and the controller design share."""

from __future__ import annotations

import math

import pytest

from drivers.looplaw import LoopLaw

BASE = dict(rate_hz=1000.0, kp=2.0, ki=0.0, kd=0.0, d_filter_hz=50.0, antiwindup=1, kaw=0.0,
            u_min=-1.0, u_max=1.0, deadzone=0.0, dz_band=0.05, kff_v=0.0, u_bias=0.0)


def test_proportional_and_saturation() -> None:
    law = LoopLaw(BASE, 0.0)
    assert law.tick(0.1, 0.0) == pytest.approx(0.2)
    assert law.tick(2.0, 0.0) == 1.0 and law.tick(-2.0, 0.0) == -1.0


def test_clamp_antiwindup_freezes_the_integrator_while_saturated() -> None:
    law = LoopLaw({**BASE, "kp": 10.0, "ki": 5.0}, 0.0)
    for _ in range(1000):
        law.tick(1.0, 0.0)          # saturated for 1 s, error pushing further
    assert law.integ == pytest.approx(5.0 * 1.0 * 1e-3)  # only the first, unsaturated tick
    free = LoopLaw({**BASE, "kp": 10.0, "ki": 5.0, "antiwindup": 0}, 0.0)
    for _ in range(1000):
        free.tick(1.0, 0.0)
    assert free.integ == pytest.approx(5.0, rel=1e-9)


def test_filtered_derivative_on_the_measurement_and_dead_zone() -> None:
    law = LoopLaw({**BASE, "kp": 0.0, "kd": 1.0}, 0.0)
    a = math.exp(-2 * math.pi * 50.0 * 1e-3)
    u = law.tick(1.0, 1e-3)          # theta moved 1 mrad in one tick: 1 rad/s
    assert u == pytest.approx(-(1 - a) * 1.0)
    dz = LoopLaw({**BASE, "deadzone": 0.1, "dz_band": 0.01}, 0.0)
    assert dz.tick(0.05, 0.0) == pytest.approx(0.1 + 0.1)   # beyond the band: + deadzone
    assert dz.tick(0.0025, 0.0) == pytest.approx(0.005 + 0.1 * 0.5)  # inside: linear blend

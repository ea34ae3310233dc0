"""``labctl move`` targets: shortest way to an angle in [0, 360), multi-turn, relative."""

from __future__ import annotations

import math

import pytest

from labctl.core.errors import InputError
from procedures.move import MoveParams, plan_target

D = math.radians


@pytest.mark.parametrize("current_deg, to_deg, expected_deg", [
    (0.0, 30.0, 30.0),
    (43154.0, 90.0, 43154.0 + 136.0),       # 43154 = 119 turns + 314: 90 is 136 deg on
    (350.0, 10.0, 370.0),                   # across zero, forward
    (10.0, 350.0, -10.0),                   # across zero, backward
    (0.0, 180.0, 180.0),                    # the tie goes +
    (90.0, 270.0, 270.0),                   # the tie goes + from anywhere
    (-725.0, 0.0, -720.0),
    (0.0, 720.0, 0.0),                      # --to-deg is taken modulo 360
])
def test_to_is_the_shortest_way_and_ties_go_plus(current_deg, to_deg, expected_deg) -> None:
    assert math.degrees(plan_target(D(current_deg), D(to_deg), "to")) == pytest.approx(
        expected_deg, abs=1e-9)


def test_absolute_and_by() -> None:
    assert plan_target(D(43154.0), D(90.0), "absolute") == pytest.approx(D(90.0))
    assert plan_target(D(43154.0), D(-30.0), "by") == pytest.approx(D(43124.0))
    with pytest.raises(InputError):
        plan_target(0.0, 0.0, "sideways")


def test_validation_refuses_a_tolerance_below_one_count() -> None:
    MoveParams(1.0, tolerance_rad=2 * math.pi / 16384).validate(16384)   # one count: ok
    with pytest.raises(InputError, match="below one encoder count"):
        MoveParams(1.0, tolerance_rad=D(0.01)).validate(16384)
    with pytest.raises(InputError, match="--timeout"):
        MoveParams(1.0, timeout_s=0.0).validate(16384)
    with pytest.raises(InputError, match="finite"):
        MoveParams(math.nan).validate(16384)


def test_cli_refuses_a_tolerance_below_one_count_and_leaves_no_run(tmp_path) -> None:
    from .conftest import run_labctl

    res = run_labctl("move", "--by-deg", "1", "--tolerance-deg", "0.001", "--out",
                     str(tmp_path))
    assert res.returncode == 2 and "below one encoder count" in res.stderr
    assert "Traceback" not in res.stderr and not list(tmp_path.glob("*.h5"))
    both = run_labctl("move", "--by-deg", "1", "--to-deg", "3", "--out", str(tmp_path))
    assert both.returncode == 2 and "exactly one of --to-deg and --by-deg" in both.stderr


@pytest.mark.parametrize("e, tol_counts, within", [(2, 2.0, True), (-1, 2.0, True),
                                                    (-2, 2.9, False), (-2, 3.0, True),
                                                    (1, 1.0, True), (0, 1.0, True),
                                                    (3, 2.99, False)])
def test_within_means_the_true_error_is_within_the_tolerance(e: int, tol_counts: float,
                                                             within: bool) -> None:
    from procedures.closedloop import Lasting
    from procedures.move import MoveResult

    q = 2 * math.pi / 16384
    res = MoveResult(0.0, 0.0, 100, 100, 1.0, Lasting(100 - e, 0.0, True, 0.5), 16384)
    assert res.within(tol_counts * q * (1 + 1e-12)) is within


def test_an_exact_half_turn_goes_plus_and_near_half_turns_the_short_way() -> None:
    """The tie at exactly 180 deg either way goes +; 170 deg back stays back (docs: the
    shortest way, ties +)."""
    assert plan_target(math.pi, 0.0, "to") == pytest.approx(2 * math.pi)   # d = -pi exactly
    assert plan_target(0.0, math.pi, "to") == pytest.approx(math.pi)
    back = math.radians(170.0)
    assert plan_target(0.0, -back, "to") == pytest.approx(-back)


@pytest.mark.parametrize("timeout_s, ok", [(0.5, True), (3600.0, True), (3600.5, False),
                                           (0.0, False)])
def test_timeout_range_is_zero_exclusive_to_an_hour(timeout_s: float, ok: bool) -> None:
    params = MoveParams(0.0, timeout_s=timeout_s)
    if ok:
        params.validate(16384)
    else:
        with pytest.raises(InputError):
            params.validate(16384)


def test_a_too_fine_tolerance_is_told_the_smallest_one() -> None:
    with pytest.raises(InputError) as exc:
        MoveParams(0.0, tolerance_rad=math.radians(0.01)).validate(16384)
    assert exc.value.hint is not None and "0.0220" in exc.value.hint   # 360/16384 deg


def test_a_worst_error_equal_to_the_tolerance_is_within() -> None:
    from procedures.closedloop import Lasting
    from procedures.move import MoveResult

    # cpr 4: one count is exactly pi/2, so the comparison is exact in floating point
    res = MoveResult(0.0, 0.0, 10, 10, 1.0, Lasting(9, 0.0, True, 0.5), 4)
    assert res.within(math.pi / 2)
    assert not res.within(math.nextafter(math.pi / 2, 0.0))

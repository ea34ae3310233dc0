"""`labctl tf` on the emulator: sine dwell through the drivers, judged by the planted truth.

The procedure sees a Bench; the test alone reads ``handle.truth()["params"]`` (planted
torsional pole / zero frequencies, drag coefficients). Two planted plants: zeros above the
poles (the emulator's default, 3.7 / 8 Hz) and below (a notch, then the peak: 4.5 / 3.3 Hz).
A 20-bit encoder is planted so that most of the band can reach the count target; the
default 14-bit encoder is exercised by the CLI test (frequencies flagged).
"""

from __future__ import annotations

import contextlib
import json
import math
from pathlib import Path

import h5py
import numpy as np
import pytest

from drivers.bench import SerialBench
from labctl.cli.benchctx import emulated_or_real
from labctl.core.config import parse_bench
from labctl.core.errors import InputError
from labctl.core.store.writer import RunStore
from procedures.calibrate import CalibrateParams, calibrate
from procedures.capture import energise
from procedures.tf import TfParams, demodulate, measure_tf

from .conftest import run_labctl

BASE = """
[emulator]
seed = 3
[emulator.ring]
freq_offset_Hz = 0.0
split_Hz = 0.0
[emulator.sensors]
encoder_bits = 20
"""
ABOVE = BASE  # default torsion: poles 3.7 Hz, zeros 8 Hz (above)
BELOW = BASE + """
[emulator.torsion]
pole_freq_Hz = 4.5
zero_freq_Hz = 3.3
inertia_ratio = 0.5
"""
FAST = dict(points=8, settle_tc=4.0, min_window_s=3.0)


@contextlib.contextmanager
def emulated(text: str, out: Path):
    loaded = parse_bench(text, "test-bench.toml")
    with emulated_or_real(loaded, quiet=True) as (url, _amp, handle), \
            SerialBench(loaded.config, fpga_url=url, handle_signals=False) as bench:
        yield bench, handle


def measure(text: str, out: Path, **kw):
    with emulated(text, out) as (bench, handle):
        run = RunStore(out).create("calibrate", params={}, bench={}, bench_id=bench.bench_id)
        with run:
            cal = calibrate(bench, run, CalibrateParams(freq_hz=28000.0, settle_s=0.05,
                                                        verify_points=5))
        bench.fpga.load_calibration(cal.calibration_entry())
        bench.fpga.frequency_hz = 28000.0
        run = RunStore(out).create("tf", params={}, bench={}, bench_id=bench.bench_id)
        with run:
            res = measure_tf(bench, run, TfParams(**{**FAST, **kw}))
        truth = dict(handle.truth()["params"])
        truth["gain"] = true_gain(bench, handle, res.u0, truth["inertia"])
        # the steady speed at the bias, once every transient has died (1/a ~ 2 s)
        bench.fpga.ramp_to_u(res.u0)
        handle.settle(20.0)
        truth["bias_speed"] = handle.truth()["speed_rad_s"]
        bench.fpga.ramp_to_zero()
        return res, truth, run.path


def true_gain(bench, handle, u0: float, inertia: float, du: float = 0.05) -> float:
    """K of the truth: the film torque's slope in u at the bias over the rotor's inertia,
    rad/s^2 per u (the film torque depends on the ring's waves, not on the rotor's speed)."""
    energise(bench)
    torque = []
    for u in (u0 - du, u0 + du):
        bench.fpga.ramp_to_u(u)
        handle.settle(0.3)                   # the ring settles in ~10 ms (Q ~ 700)
        torque.append(handle.truth()["film_torque_Nm"])
    bench.fpga.ramp_to_zero()
    return (torque[1] - torque[0]) / (2 * du) / inertia


@pytest.fixture(scope="module")
def above(tmp_path_factory):
    return measure(ABOVE, tmp_path_factory.mktemp("above"))


@pytest.fixture(scope="module")
def below(tmp_path_factory):
    return measure(BELOW, tmp_path_factory.mktemp("below"))


@pytest.mark.parametrize("case", ["above", "below"])
def test_planted_resonance_and_antiresonance_within_3_percent(case, request) -> None:
    res, truth, _ = request.getfixturevalue(case)
    m = res.fit.model
    assert m.pole_freq_hz == pytest.approx(truth["pole_freq"], rel=0.03)
    assert m.zero_freq_hz == pytest.approx(truth["zero_freq"], rel=0.03)
    assert (m.zero_freq_hz > m.pole_freq_hz) == (case == "above")
    # the quoted uncertainties are honest to within the model's systematic error
    assert abs(m.pole_freq_hz - truth["pole_freq"]) <= max(5 * res.fit.sigma["pole_freq_hz"],
                                                           0.005 * truth["pole_freq"])
    # zero damping set by the hub damping, within a fifth
    assert m.zero_damping == pytest.approx(truth["zero_damping"], rel=0.2)


@pytest.mark.parametrize("case", ["above", "below"])
def test_bias_speed_real_pole_is_linearised_drag(case, request) -> None:
    res, truth, _ = request.getfixturevalue(case)
    w0 = res.bias_speed_rad_s
    assert w0 > 0.2
    a_true = (truth["c1"] + 2 * truth["c2"] * abs(w0)) / truth["inertia"]
    assert res.fit.model.real_pole_rad_s == pytest.approx(a_true, rel=0.15)
    # K = (dM/du)/J: the low-frequency asymptote the data follow
    lo = res.points[0]
    k_data = abs(lo.demod.g) * abs((2j * math.pi * lo.freq_hz)
                                   * (2j * math.pi * lo.freq_hz + res.fit.model.real_pole_rad_s))
    assert res.fit.model.gain == pytest.approx(k_data, rel=0.05)
    # ... and the truth's, at the tightness reached (measured within 0.1 %): the film
    # torque's slope at the bias over the inertia
    assert res.fit.model.gain == pytest.approx(truth["gain"], rel=0.01), truth["gain"]


@pytest.mark.parametrize("case", ["above", "below"])
def test_bias_speed_within_its_uncertainty(case, request) -> None:
    res, truth, _ = request.getfixturevalue(case)
    sigma = res.bias_speed_sigma_rad_s
    assert 0 < sigma < 0.02 * res.bias_speed_rad_s
    assert abs(res.bias_speed_rad_s - truth["bias_speed"]) <= 3 * sigma, (
        res.bias_speed_rad_s, truth["bias_speed"], sigma)
    assert res.summary()["bias_speed_sigma_rad_s"] == sigma


def test_amplitude_choice_and_flags(above) -> None:
    res, _truth, _ = above
    for p in res.points:
        assert p.amp_u <= p.max_amp_u * (1 + 1e-9)
        assert p.swing <= 0.5
        rel = p.demod.sigma_g / abs(p.demod.g)
        if p.resolved:   # the count target, or known to 1 % all the same
            assert p.span_counts >= 20 or rel <= 0.01
        else:  # only allowed at the largest amplitude the limits give
            assert p.amp_u == pytest.approx(p.max_amp_u, rel=1e-3)
            assert p.span_counts < 20 and rel > 0.01
    # the low band is resolved without hitting any limit, near the aim (1.5 x 20 counts)
    assert all(p.resolved and p.span_counts < 160 for p in res.points[:4])
    # linear there: harmonics at the per-mille level
    assert max(p.demod.h2 for p in res.points[:4]) < 0.02
    s = res.summary()
    assert s["unresolved_hz"] == [p.freq_hz for p in res.points if not p.resolved]


def test_run_file_has_raw_logs_and_points(above) -> None:
    res, _truth, path = above
    with h5py.File(path, "r") as f:
        e = f["entry"]
        assert int(e["points"].attrs["points"]) == len(res.points)
        log = e["loop_log"]
        n = int(log.attrs["points"])
        assert n > 10_000
        assert set(np.unique(log["point"][:n])) == set(range(len(res.points)))
        assert e["loop_log/counts"].attrs["units"] in (b"1", "1")
        assert "spin_up" in e
    entry = res.plant_entry()
    assert entry["num"] == pytest.approx(res.fit.model.coefficients()[0])
    assert entry["params"]["pole_freq_hz"] == res.fit.model.pole_freq_hz


def test_demodulate_recovers_a_planted_phasor_with_drift_and_transient() -> None:
    rng = np.random.default_rng(4)
    f = 2.0
    t = np.arange(0, 12, 1e-3)
    x = 3e-4 * np.exp(-0.7j)
    u = 0.05 * np.sin(2 * np.pi * f * t)
    noise = 2e-6
    theta = (0.3 + 1.1 * t + 0.02 * np.exp(-0.4 * t)
             + (x * np.exp(2j * np.pi * f * t)).real + noise * rng.standard_normal(t.size))
    d = demodulate(t, theta, u, f, discard_s=2.0)
    assert d.decay_rate == pytest.approx(0.4, rel=0.05)
    assert d.n_periods == 20
    assert abs(d.u - (-0.05j)) < 1e-12          # sin = Re(-i e^{iwt})
    g_true = x / (-0.05j)
    assert abs(d.g - g_true) < 5 * d.sigma_g
    # the quoted uncertainty is the white-noise one: sigma sqrt(2/N) / |U| per component
    expect = noise * math.sqrt(2 / (10 / 1e-3)) / 0.05
    assert d.sigma_g == pytest.approx(expect, rel=0.1)
    # and it is the real scatter (Monte Carlo over the noise)
    errs = []
    for _ in range(40):
        th = theta + noise * rng.standard_normal(t.size)
        errs.append(demodulate(t, th, u, f, discard_s=2.0).g - g_true)
    errs = np.array(errs)
    scatter = math.sqrt((np.var(errs.real) + np.var(errs.imag)) / 2)
    assert scatter == pytest.approx(expect, rel=0.3)   # the added noise alone scatters
    with pytest.raises(InputError, match="whole periods"):
        demodulate(t, theta, u, f, discard_s=11.5)


def test_params_refused_with_clear_messages() -> None:
    with pytest.raises(InputError, match="loop rate"):
        TfParams(f_max_hz=80.0).validate(1000.0)
    with pytest.raises(InputError, match="dead zone"):
        TfParams(u0=0.0).validate(1000.0)
    with pytest.raises(InputError, match="beyond"):
        TfParams(u0=0.9, max_amp=0.3).validate(1000.0)
    TfParams().validate(1000.0)


BENCH_CLI = """
[emulator]
seed = 1
[emulator.ring]
freq_offset_Hz = 0.0
split_Hz = 0.0
"""


def test_cli_no_calibration_and_out_of_range(tmp_path: Path) -> None:
    bench = tmp_path / "b.toml"
    bench.write_text(BENCH_CLI)
    res = run_labctl("tf", "--bench", str(bench), "--out", str(tmp_path / "runs"))
    assert res.returncode == 2, res.stderr
    assert "labctl calibrate" in res.stderr and "--nominal" in res.stderr
    res = run_labctl("tf", "--bench", str(bench), "--fmax", "200", "--nominal")
    assert res.returncode == 2 and "loop rate" in res.stderr, res.stderr


def test_cli_nominal_stores_plant_and_figure(tmp_path: Path) -> None:
    bench = tmp_path / "b.toml"
    bench.write_text(BENCH_CLI)
    out = tmp_path / "runs"
    res = run_labctl("tf", "--bench", str(bench), "--out", str(out), "--nominal", "--json",
                     "--points", "6", "--fmax", "10", "--settle", "4")
    assert res.returncode == 0, res.stderr
    data = json.loads(res.stdout)
    assert data["fit"]["pole_freq_hz"] == pytest.approx(3.7, rel=0.03)
    assert data["bias_speed_rad_s"] > 0.2
    # the default 14-bit encoder cannot resolve the anti-resonance region: flagged
    assert data["unresolved_hz"]
    assert len(data["transfer_function"]["den"]) == 6    # s (s + a)(pole pair)(lag)
    for fig in data["figures"]:
        assert Path(fig).exists()
    state = json.loads(next((out / "bench-state").glob("*.json")).read_text())
    plant = state["entries"]["plant"]
    assert Path(plant["source"]).name == Path(data["run_file"]).name
    assert plant["num"] == pytest.approx(data["transfer_function"]["num"])
    assert plant["params"]["pole_freq_hz"] == pytest.approx(data["fit"]["pole_freq_hz"])


# --- the planned grid (issue 15, Fig. 16): backbone, pilot fit, clusters at the pairs ---

@pytest.fixture(scope="module")
def planned_above(tmp_path_factory):
    return measure(ABOVE, tmp_path_factory.mktemp("planned_above"), points=20,
                   grid="planned")


@pytest.fixture(scope="module")
def planned_below(tmp_path_factory):
    return measure(BELOW, tmp_path_factory.mktemp("planned_below"), points=20,
                   grid="planned")


@pytest.mark.parametrize("case", ["planned_above", "planned_below"])
def test_planned_grid_puts_points_at_the_planted_pairs(case, request) -> None:
    res, truth, path = request.getfixturevalue(case)
    f = res.freqs_hz
    stages = np.array([p.stage for p in res.points])
    assert list(np.bincount(stages, minlength=3)) == [10, 5, 5], res.notes
    # judged by the planted pairs: a point at the resonance peak (within half a half-power
    # half-bandwidth of the planted hub damping), three within 1.5 of them
    fp, bp = truth["pole_freq"], truth["pole_damping"] * truth["pole_freq"]
    fz, bz = truth["zero_freq"], truth["zero_damping"] * truth["zero_freq"]
    assert np.min(np.abs(f - fp)) <= 0.5 * bp, f
    assert np.sum(np.abs(f - fp) <= 1.5 * bp) >= 3, f
    assert np.sum(np.abs(f - fz) <= 1.0 * bz) >= 2, f
    # the log grid of the same band puts none at the peak
    log = np.geomspace(0.3, 30.0, 20)
    assert np.min(np.abs(log - fp)) > bp
    # the fit: the truth inside the stated uncertainty, and the pole resolved sharply
    m, s = res.fit.model, res.fit.sigma
    assert abs(m.pole_freq_hz - fp) <= max(5 * s["pole_freq_hz"], 0.001 * fp)
    # statistically sharp (10-20 ppm measured; the log grid's 8 points: ~100 ppm), the
    # stated uncertainty then set by the model floor
    assert res.sigma_statistical["pole_freq_hz"] <= 4e-5 * fp
    assert s["pole_freq_hz"] == pytest.approx(math.hypot(
        res.sigma_statistical["pole_freq_hz"], 1.5e-4 * m.pole_freq_hz))
    assert m.zero_freq_hz == pytest.approx(fz, rel=0.03)
    assert res.pilot is not None and res.pilot["source"].startswith("pilot")
    # reported in ascending frequency; measured order and stage kept in the summary
    assert np.all(np.diff(f) > 0)
    summ = res.summary()
    assert sorted(p["dwell"] for p in summ["points"]) == list(range(20))
    assert {p["stage"] for p in summ["points"]} == {"backbone", "pole", "zero"}
    assert summ["grid_pilot"]["pole_freq_hz"] == pytest.approx(fp, rel=0.01)
    with h5py.File(path, "r") as fh:
        n = int(fh["entry/points"].attrs["points"])
        assert list(np.bincount(fh["entry/points/stage"][:n], minlength=3)) == [10, 5, 5]


def linearised_pair(truth: dict, w0: float) -> tuple[float, float]:
    """The torsional pair of the planted two-inertia rotor linearised at the bias speed w0:
    the disk's drag ``c1 + 2 c2 |w0|`` damps the mode beyond the hub damping. Hz, 1."""
    j1, j2, k, c = truth["j1"], truth["j2"], truth["k_t"], truth["c_t"]
    d = truth["c1"] + 2 * truth["c2"] * abs(w0)
    a = np.array([[0, 1, 0, 0], [-k / j1, -(c + d) / j1, k / j1, c / j1], [0, 0, 0, 1],
                  [k / j2, c / j2, -k / j2, -c / j2]])
    ev = [e for e in np.linalg.eigvals(a) if e.imag > 1]
    return abs(ev[0]) / (2 * math.pi), -ev[0].real / abs(ev[0])


@pytest.mark.parametrize("case", ["planned_above", "planned_below"])
def test_pole_pair_truth_inside_its_uncertainty(case, request) -> None:
    """The sharper grid must not make the uncertainty dishonest: the linearised plant's
    pair within 3 sigma (at U0 <= 0.3 the u -> torque curvature biased the damping by
    0.4 %, 6 sigma: hence the default --max-amp 0.15)."""
    res, truth, _ = request.getfixturevalue(case)
    f_true, z_true = linearised_pair(truth, res.bias_speed_rad_s)
    m, s = res.fit.model, res.fit.sigma
    assert abs(m.pole_freq_hz - f_true) <= 3 * s["pole_freq_hz"], (m.pole_freq_hz, f_true)
    assert abs(m.pole_damping - z_true) <= 3 * s["pole_damping"], (m.pole_damping, z_true)


def test_planned_points_flagged_only_at_the_largest_amplitude(planned_above) -> None:
    res, _truth, _ = planned_above
    for p in res.points:
        assert p.amp_u <= p.max_amp_u * (1 + 1e-9)
        if not p.resolved:
            assert p.amp_u == pytest.approx(p.max_amp_u, rel=1e-3)
            assert p.demod.sigma_g > 0.01 * abs(p.demod.g)


def _fake_fit(**kw):
    from types import SimpleNamespace

    from procedures.frf_fit import FrfModel

    sigma = {"pole_freq_hz": 0.001, "zero_freq_hz": 0.05}
    sigma.update(kw.pop("sigma", {}))
    return SimpleNamespace(model=FrfModel(**{"gain": 1.0, "pole_freq_hz": 3.7,
                                             "pole_damping": 0.03, "zero_freq_hz": 8.0,
                                             "zero_damping": 0.06, **kw}), sigma=sigma)


def test_plan_clusters_offsets_split_and_fallbacks() -> None:
    from procedures.tf import cluster_offsets, plan_clusters

    assert list(cluster_offsets(5, 2.5)) == [-2.5, -1.0, 0.0, 1.0, 2.5]
    assert list(cluster_offsets(4, 2.0)) == [-2.0, -1.0, 1.0, 2.0]
    assert list(cluster_offsets(1, 2.0)) == [0.0]
    params = TfParams(points=20)
    assert params.planned and params.frequencies().size == 10
    f, st, pilot, notes = plan_clusters(_fake_fit(), params, 50.0)
    assert list(np.bincount(st, minlength=3)) == [0, 5, 5] and not notes
    b = 0.03 * 3.7
    assert np.allclose(np.sort(f[st == 1]), 3.7 + b * np.array([-2.5, -1, 0, 1, 2.5]))
    assert np.allclose(np.sort(f[st == 2]), 8.0 + 0.48 * np.array([-2, -1, 0, 1, 2]))
    assert np.all(np.diff(f) >= 0) and pilot["zero_freq_hz"] == 8.0
    # an unsure pilot widens the cluster: b = 2 sigma
    f, st, _, _ = plan_clusters(_fake_fit(sigma={"pole_freq_hz": 0.2}), params, 50.0)
    assert np.ptp(f[st == 1]) == pytest.approx(2 * 2.5 * 0.4)
    # a zero pair outside the band or too uncertain: every point to the pole, said
    for fit in (_fake_fit(zero_freq_hz=40.0), _fake_fit(sigma={"zero_freq_hz": 3.0}),
                _fake_fit(zero_freq_hz=0.0)):
        f, st, pilot, notes = plan_clusters(fit, params, 50.0)
        assert list(st) == [1] * 10 and "zero pair" in notes[0]
        assert "zero_freq_hz" not in pilot
    # no pilot: the prior's pole, said
    f, st, pilot, notes = plan_clusters(None, TfParams(points=20, pole_freq_hz=4.2), 50.0)
    assert np.median(f) == pytest.approx(4.2) and pilot["source"].startswith("prior")
    assert "prior 4.2 Hz" in notes[0]
    # kept inside the band (and below the loop's limit)
    f, _, _, _ = plan_clusters(_fake_fit(pole_freq_hz=0.31, pole_damping=0.5), params, 50.0)
    assert f.min() >= 0.3
    f, _, _, _ = plan_clusters(_fake_fit(zero_freq_hz=7.9, zero_damping=0.5), params, 8.0)
    assert f.max() <= 8.0


def test_grid_choice_and_its_limits() -> None:
    assert TfParams(points=11).frequencies().size == 11          # too few: log-spaced
    assert not TfParams(points=11).planned
    assert TfParams(points=20, grid="log").frequencies().size == 20
    explicit = TfParams(freqs_hz=(1.0, 2.0, 3.0))
    assert not explicit.planned and explicit.total_points() == 3
    assert TfParams(points=21).frequencies().size == 11 and TfParams(points=21).total_points() == 21
    with pytest.raises(InputError, match="--grid 'dense'"):
        TfParams(grid="dense").validate(1000.0)

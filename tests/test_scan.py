"""procedures.scan: per-point phasors, wavenumber least squares, TWR / direction, uncertainty,
coverage and geometry checks, and round trips through synthetic scans with planted truth."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from labctl.core.errors import InputError
from labctl.core.scanio import Node, ScanFile, ScanRecord, parse_unit, read_scan, write_uff
from labctl.core.wavemap import EQ27, ideal_twr
from labctl.core.waves import phasor_fit
from procedures.scan import Geometry, fit_ring, group_radii, point_amplitude, process_scan
from sim.scan_synth import SynthSpec, synthesize, write_scan

K = 11
GEOM = Geometry()


def _ring(rng: np.random.Generator, n: int = 48, drop: int = 0, arc: float = 2 * np.pi,
          A_f: complex = 1.0, A_b: complex = 0.3j, cont: dict | None = None,
          noise: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    th = arc * np.arange(n) / n
    th = th[np.sort(rng.choice(n, n - drop, replace=False))]
    W = A_f * np.exp(-1j * K * th) + A_b * np.exp(1j * K * th)
    for m, c in (cont or {}).items():
        W = W + c * np.exp(-1j * m * th)
    W = W + noise / math.sqrt(2) * (rng.normal(size=th.size) + 1j * rng.normal(size=th.size))
    return th, W, np.full(th.size, noise if noise > 0 else np.nan)


# --- conventions -----------------------------------------------------------------------------


def test_forward_wave_from_time_signals_is_direction_plus_one() -> None:
    """w = W0 cos(k theta - w t) (docs/waves.md: travels toward +theta) sampled as time series
    at each point, through phasor_fit and the ring fit: A_f = W0, A_b = 0, direction +1."""
    omega = 2 * np.pi * 28000.0
    t = np.arange(200) * 2e-6
    th = 2 * np.pi * np.arange(40) / 40 + 0.01
    W = np.array([phasor_fit(t, 2e-6 * np.cos(K * a - omega * t), omega).X for a in th])
    fit = fit_ring(th, W, np.full(th.size, np.nan), K)
    assert fit.A_f == pytest.approx(2e-6, abs=1e-15)
    assert abs(fit.A_b) < 1e-15
    assert fit.direction == 1 and fit.swr_inv == pytest.approx(1.0)
    assert fit.C == pytest.approx(2e-6) and fit.S == pytest.approx(-2e-6j)  # C = W0, S = -iW0


def test_exact_recovery_with_gaps_and_contamination() -> None:
    rng = np.random.default_rng(1)
    cont = {10: 0.05 * np.exp(0.3j), -12: 0.03j, 0: 0.02}
    th, W, s = _ring(rng, n=40, drop=5, cont=cont)
    fit = fit_ring(th, W, s, K)
    got = dict(zip(fit.m.tolist(), fit.B, strict=True))
    assert got[K] == pytest.approx(1.0, abs=1e-10) and got[-K] == pytest.approx(0.3j, abs=1e-10)
    for m, c in cont.items():
        assert got[m] == pytest.approx(c, abs=1e-10)
    assert fit.twr == pytest.approx(0.3, abs=1e-10) and fit.direction == 1
    planted = 100 * math.sqrt(sum(abs(c) ** 2 for c in cont.values())
                              / (1 + 0.09 + sum(abs(c) ** 2 for c in cont.values())))
    assert fit.contamination_pct == pytest.approx(planted, rel=1e-8)
    assert {m for m, _ in fit.contaminants} == {10, -12, 0}
    assert fit.k_dominant == K


def test_least_squares_beats_naive_projection_on_unequal_spacing() -> None:
    """With dropped points the plain projection sum W e^{+-ik theta}/N leaks k +- 1 into A_f /
    A_b; the least-squares fit separates them (independent check of why it is used)."""
    rng = np.random.default_rng(7)
    th, W, s = _ring(rng, n=36, drop=6, A_f=1.0, A_b=0.0, cont={10: 0.2, -12: 0.2j})
    naive_b = np.mean(W * np.exp(-1j * K * th))
    fit = fit_ring(th, W, s, K)
    assert abs(naive_b) > 0.01  # the naive estimate sees a spurious backward wave
    assert abs(fit.A_b) < 1e-10 and fit.twr < 1e-10


def test_uncertainty_matches_scatter() -> None:
    """Reported sigma_f / sigma_b / twr_sigma against the scatter over 300 noisy rings."""
    rng = np.random.default_rng(3)
    th0, _, _ = _ring(rng, n=45, drop=4)
    est = []
    for _ in range(300):
        W = np.exp(-1j * K * th0) + 0.4 * np.exp(1j * K * th0)
        W = W + 0.05 / math.sqrt(2) * (rng.normal(size=th0.size) + 1j * rng.normal(size=th0.size))
        f = fit_ring(th0, W, np.full(th0.size, 0.05), K)
        est.append((f.A_f, f.A_b, f.twr, f.sigma_f, f.sigma_b, f.twr_sigma))
    e = np.array(est)
    sf = np.sqrt(np.mean(np.abs(e[:, 0] - 1.0) ** 2))
    sb = np.sqrt(np.mean(np.abs(e[:, 1] - 0.4) ** 2))
    assert np.mean(e[:, 3].real) == pytest.approx(sf, rel=0.15)
    assert np.mean(e[:, 4].real) == pytest.approx(sb, rel=0.15)
    assert np.mean(e[:, 5].real) == pytest.approx(np.std(e[:, 2].real), rel=0.2)
    assert np.mean(e[:, 2].real) == pytest.approx(0.4, abs=3 * np.std(e[:, 2].real) / 17)


def test_unweighted_fit_estimates_noise_from_residual() -> None:
    rng = np.random.default_rng(4)
    th, W, _ = _ring(rng, n=60, noise=0.02)
    f = fit_ring(th, W, np.full(th.size, np.nan), K)
    assert math.isnan(f.chi2_red)
    assert f.sigma_f == pytest.approx(0.02 / math.sqrt(60), rel=0.35)


def test_partial_coverage_is_refused_and_gaps_widen_uncertainty() -> None:
    rng = np.random.default_rng(5)
    th, W, s = _ring(rng, n=40, arc=np.pi, noise=0.01)
    with pytest.raises(InputError, match=r"cannot be separated from k \+- 1"):
        fit_ring(th, W, s, K, where="ring A")
    full = fit_ring(*_ring(rng, n=40, noise=0.01), K)
    gap = fit_ring(*_ring(rng, n=40, arc=1.8 * np.pi, noise=0.01), K)
    assert gap.vif > 2 and gap.sigma_f > 1.3 * full.sigma_f
    assert any("widen the uncertainty" in w for w in gap.warnings)
    with pytest.raises(InputError, match="only 20 points"):
        fit_ring(*_ring(rng, n=20), K)


def test_group_radii_and_geometry() -> None:
    r = np.array([0.055, 0.0551, 0.0625, 0.0549, 0.07, 0.0626])
    assert group_radii(r, 0.5e-3).tolist() == [0, 0, 1, 0, 2, 1]
    g = Geometry(centre=(0.01, -0.02), theta0=math.radians(30))
    rr, th = g.polar([0.01 + 0.06 * math.cos(math.radians(40))],
                     [-0.02 + 0.06 * math.sin(math.radians(40))])
    assert rr[0] == pytest.approx(0.06) and th[0] == pytest.approx(math.radians(10))
    gm = Geometry(centre=(0.01, -0.02), theta0=math.radians(30), clockwise=True)
    assert gm.polar([0.01 + 0.06 * math.cos(math.radians(40))],
                    [-0.02 + 0.06 * math.sin(math.radians(40))])[1][0] == \
        pytest.approx(math.radians(350))


# --- per point -------------------------------------------------------------------------------


def test_point_amplitude_quantities_agree() -> None:
    """Displacement, velocity and acceleration records of the same motion give one W."""
    omega = 2 * np.pi * 28000.0
    t = np.arange(300) * 2e-6
    W = (1.0 - 0.5j) * 1e-6
    out = []
    for q, fac, unit in (("displacement", 1, "um"), ("velocity", 1j * omega, "mm/s"),
                         ("acceleration", -omega ** 2, "m/s^2")):
        scale = parse_unit(unit).scale
        x = np.real(W * fac * np.exp(1j * omega * t)) / scale
        rec = ScanRecord(1, "time", t, x, parse_unit(unit))
        out.append(point_amplitude(rec, 28000.0)[0])
        assert rec.unit.quantity == q
    np.testing.assert_allclose(out, [W] * 3, rtol=1e-9)
    neg = ScanRecord(1, "time", t, np.real(W * np.exp(1j * omega * t)) / 1e-6, parse_unit("um"),
                     direction=-3)
    assert point_amplitude(neg, 28000.0)[0] == pytest.approx(-W)


def test_spectrum_window_correction_off_bin() -> None:
    """Hann-windowed line spectrum with the drive 0.3 bin off: the corrected line gives the
    amplitude (the uncorrected bin is 5.7% low; an assumed rectangular window is wrong)."""
    n, fs = 500, 500e3
    f0 = 28300.0  # bins are 1 kHz: 0.3 bin off
    t = np.arange(n) / fs
    W = 2e-6 * np.exp(0.4j)
    x = np.real(W * np.exp(2j * np.pi * f0 * t))
    w = np.hanning(n)
    S = np.fft.rfft(x * w) * 2 / w.sum()
    f = np.fft.rfftfreq(n, 1 / fs)
    rec = ScanRecord(1, "spectrum", f, S, parse_unit("m"), window="hann")
    X, _, _ = point_amplitude(rec, f0)
    assert abs(X) == pytest.approx(abs(W), rel=0.01)
    assert abs(S[28]) < 0.96 * abs(W)
    Xr, _, _ = point_amplitude(ScanRecord(1, "spectrum", f, S, parse_unit("m"), window="rect"),
                               f0)
    assert abs(abs(Xr) - abs(W)) > 0.03 * abs(W)


# --- synthetic round trips -------------------------------------------------------------------


def _planted(truth, gains=(1.0, 1.0, 1.0), lags=(0.0, 0.0, 0.0)) -> tuple[float, int]:
    """TWR and direction of a synthetic setting from first principles, independent of
    ``labctl.core.waves`` (which both the synthesiser and the processing use): three point
    forces ``g_r e^{-i(phi_r + lag_r)}`` at 0, 120, 240 deg on a ring of wavenumber K give
    ``W = sum_r p_r cos(K (theta - theta_r)) = A_f e^{-iK theta} + A_b e^{iK theta}`` with
    ``A_f = 1/2 sum p_r e^{iK theta_r}``, ``A_b = 1/2 sum p_r e^{-iK theta_r}``."""
    th = 2 * math.pi * np.arange(3) / 3
    p = np.asarray(gains) * np.exp(-1j * (np.array([0.0, truth.phi2, truth.phi3])
                                          + np.asarray(lags)))
    af, ab = abs(0.5 * np.sum(p * np.exp(1j * K * th))), abs(0.5 * np.sum(p * np.exp(-1j * K * th)))
    return min(af, ab) / max(af, ab), (1 if af > ab else -1)


def _files(tmp_path: Path, spec: SynthSpec, name: str = "s.uff", **kw) -> list[ScanFile]:
    return [read_scan(p) for p in write_scan(synthesize(spec), tmp_path / name, **kw)]


@pytest.mark.parametrize("noise", [0.003, 0.01, 0.03, 0.1])
def test_round_trip_recovers_planted_twr_and_direction(tmp_path: Path, noise: float) -> None:
    """Across noise levels, |TWR - truth| <= 4 sigma + floor per radius; the direction is
    right whenever the truth is clearly travelling (TWR < 0.8)."""
    spec = SynthSpec(u=(-1, -0.6, -0.2, 0.3, 0.7, 1), gains=(1, 0.8, 0.6),
                     phase_lags=(0, 0.1, -0.05), kind="phasor", noise=noise, seed=11,
                     contamination={10: 0.02, -13: 0.01})
    scan = synthesize(spec)
    res = process_scan(_files(tmp_path, spec, "s.csv"), k=K, geometry=GEOM)
    for s, truth in zip(res.settings, scan.truth, strict=True):
        planted, direction = _planted(truth, spec.gains, spec.phase_lags)
        assert truth.twr == pytest.approx(planted, abs=1e-12)
        for rf in s.rings:
            assert abs(rf.twr - planted) <= 4 * rf.twr_sigma + rf.twr_floor, (noise, s.u)
            if planted < 0.8:
                assert rf.direction == direction
            assert rf.k_dominant == K
        assert s.u == truth.u


def test_round_trip_time_uff_two_files_frequency_and_model(tmp_path: Path) -> None:
    """Time data at an off-nominal frequency in two files (one per u, --u in file order); the
    estimated frequency, the amplitudes in metres and the ideal-bench model comparison."""
    spec = SynthSpec(u=(-0.5, 1.0), kind="time", noise=0.01, freq_hz=28003.7, seed=2,
                     radii=(0.06,), points_per_ring=40, dropped=2, samples=400)
    scan = synthesize(spec)
    files = _files(tmp_path, spec, split=True)
    assert len(files) == 2
    res = process_scan(files, k=K, geometry=GEOM, u=[-0.5, 1.0])
    for s, truth in zip(res.settings, scan.truth, strict=True):
        assert s.freq_hz == pytest.approx(28003.7, abs=1.0) and s.freq_source == "estimated"
        rf = s.rings[0]
        assert abs(rf.A_f) == pytest.approx(abs(truth.A_f), abs=4 * rf.sigma_f)
        assert abs(rf.A_b) == pytest.approx(abs(truth.A_b), abs=4 * rf.sigma_b + 1e-9)
        assert abs(rf.twr - truth.twr) <= 4 * rf.twr_sigma + rf.twr_floor
    at = res.model["at_u"]
    np.testing.assert_allclose(at["twr"], ideal_twr(np.array([-0.5, 1.0])), atol=1e-9)
    meas = np.array([s.twr for s in res.settings])
    sig = np.array([s.twr_sigma for s in res.settings])
    assert np.all(np.abs(meas - at["twr"]) <= 4 * sig + 0.01)  # equal gains: model holds
    assert res.model["line"]["s2"] == pytest.approx(EQ27.s2)


@pytest.mark.parametrize("kind", ["frf", "cross", "spectrum"])
def test_round_trip_line_data(tmp_path: Path, kind: str) -> None:
    spec = SynthSpec(u=(0.6,), gains=(1, 0.8, 0.6), kind=kind, noise=0.01, seed=5,
                     radii=(0.065,), freq_hz=28300.0 if kind == "spectrum" else 28000.0)
    truth = synthesize(spec).truth[0]
    res = process_scan(_files(tmp_path, spec), k=K, geometry=GEOM,
                       freq_hz=None if kind == "spectrum" else 28000.0)
    rf = res.settings[0].rings[0]
    assert abs(rf.twr - truth.twr) <= 4 * rf.twr_sigma + rf.twr_floor + 0.005
    assert rf.direction == truth.direction
    if kind == "spectrum":  # window-corrected amplitude in metres
        assert abs(rf.A_f) + abs(rf.A_b) == pytest.approx(abs(truth.A_f) + abs(truth.A_b),
                                                          rel=0.03)
    assert res.settings[0].units == {"frf": "m/V", "cross": "m V", "spectrum": "m"}[kind]


def test_contamination_is_measured(tmp_path: Path) -> None:
    spec = SynthSpec(u=(1.0,), kind="phasor", noise=0.005, seed=8,
                     contamination={10: 0.05, -12: 0.03})
    truth = synthesize(spec).truth[0]
    res = process_scan(_files(tmp_path, spec, "c.csv"), k=K, geometry=GEOM)
    for rf in res.settings[0].rings:
        debiased = math.sqrt(max(rf.contamination_pct ** 2 - rf.contamination_floor_pct ** 2, 0))
        assert debiased == pytest.approx(truth.contamination_pct, abs=0.6)
        assert [m for m, _ in rf.contaminants[:2]] == [10, -12]
        assert rf.twr == pytest.approx(truth.twr, abs=4 * rf.twr_sigma + rf.twr_floor)


def test_rotated_and_offset_scan_coordinates(tmp_path: Path) -> None:
    """theta0 and the centre come from the geometry: a scan rotated by 37 deg about a centre
    at (3, -2) mm gives the same waves; mirroring (clockwise) reverses the direction."""
    spec = SynthSpec(u=(0.5,), kind="phasor", noise=0.002, seed=9, centre=(0.003, -0.002),
                     theta0=math.radians(37))
    truth = synthesize(spec).truth[0]
    files = _files(tmp_path, spec, "r.csv")
    g = Geometry(centre=(0.003, -0.002), theta0=math.radians(37))
    rf = process_scan(files, k=K, geometry=g).settings[0].rings[0]
    assert rf.A_f == pytest.approx(truth.A_f, abs=4 * rf.sigma_f)
    assert rf.A_b == pytest.approx(truth.A_b, abs=4 * rf.sigma_b)
    mirrored = process_scan(files, k=K, geometry=Geometry(centre=g.centre, theta0=g.theta0,
                                                          clockwise=True))
    assert mirrored.settings[0].rings[0].direction == -truth.direction
    with pytest.raises(InputError, match="do not lie on circles about the centre"):
        process_scan(files, k=K, geometry=Geometry())  # wrong centre: radii smeared


def test_points_off_the_annulus(tmp_path: Path) -> None:
    spec = SynthSpec(u=(0.5,), kind="phasor", noise=0.01, seed=1, radii=(0.06,))
    scan = synthesize(spec)
    nodes = list(scan.nodes)
    nodes[4] = Node(nodes[4].id, 0.02, 0.0, 0.0)  # on the hub, not the ring
    sf = ScanFile(Path("x.csv"), "csv", scan.records, {n.id: n for n in nodes}, "csv",
                  {"freq_hz": "28000"})
    with pytest.raises(InputError, match=r"x.csv.*off the annulus.*5 \(r = 20.00 mm\)"):
        process_scan([sf], k=K, geometry=GEOM)
    res = process_scan([sf], k=K, geometry=GEOM, drop_off_annulus=True)
    assert res.settings[0].rings[0].n_points == 44
    assert any("ignored" in w for w in res.warnings)


def test_refused_inputs(tmp_path: Path) -> None:
    spec = SynthSpec(u=(0.5,), kind="auto", radii=(0.06,), points_per_ring=30, dropped=0)
    with pytest.raises(InputError, match="point 1 holds an auto-spectrum.*magnitudes alone"):
        process_scan(_files(tmp_path, spec), k=K, geometry=GEOM)
    # mixed units in one file
    spec = SynthSpec(u=(0.5,), kind="phasor", radii=(0.06,), points_per_ring=30, dropped=0)
    scan = synthesize(spec)
    recs = list(scan.records)
    r = recs[7]
    recs[7] = ScanRecord(r.point, r.kind, r.abscissa, r.data * 1e3, parse_unit("mm/s"),
                         r.setting, r.u, r.sigma)
    sf = ScanFile(Path("m.csv"), "csv", recs, {n.id: n for n in scan.nodes}, "csv",
                  {"freq_hz": "28000"})
    with pytest.raises(InputError, match="m.csv.*mixed units.*point 8 in mm/s"):
        process_scan([sf], k=K, geometry=GEOM)
    # missing coordinates
    sf = ScanFile(Path("n.uff"), "uff", scan.records,
                  {n.id: n for n in scan.nodes if n.id != 12}, "15", {})
    with pytest.raises(InputError, match="n.uff.*point 12 has no coordinates in dataset 15"):
        process_scan([sf], k=K, geometry=GEOM, freq_hz=28000.0)
    # --u count
    sf = ScanFile(Path("n.uff"), "uff", scan.records, {n.id: n for n in scan.nodes}, "15", {})
    with pytest.raises(InputError, match="--u has 2 value"):
        process_scan([sf], k=K, geometry=GEOM, u=[0.1, 0.2], freq_hz=28000.0)


def test_uff_without_nodes_is_refused(tmp_path: Path) -> None:
    t = np.arange(16) * 2e-6
    recs = [ScanRecord(i, "time", t, np.cos(1e5 * t), parse_unit("m/s")) for i in (1, 2)]
    p = write_uff(tmp_path / "nn.uff", [Node(99, 0.06, 0, 0)], recs)
    with pytest.raises(InputError, match="point 1 has no coordinates"):
        process_scan([read_scan(p)], k=K, geometry=GEOM, freq_hz=28000.0)


def test_slightly_wrong_centre_is_reported(tmp_path: Path) -> None:
    """A 0.3 mm centre error keeps the circles together (within the radius tolerance) but is
    reported with the centre the points fit."""
    spec = SynthSpec(u=(0.5,), kind="phasor", noise=0.002, seed=3, centre=(0.0003, 0.0),
                     radii=(0.06,), dropped=0)
    res = process_scan(_files(tmp_path, spec, "w.csv"), k=K, geometry=GEOM)
    assert any("centred at (0.30, 0.00) mm" in w and "--centre" in w for w in res.warnings)
    ok = process_scan(_files(tmp_path, spec, "w.csv"), k=K,
                      geometry=Geometry(centre=(0.0003, 0.0)))
    assert not ok.warnings


@settings(max_examples=40, deadline=None)
@given(af=st.complex_numbers(max_magnitude=2, allow_nan=False, allow_infinity=False),
       ab=st.complex_numbers(max_magnitude=2, allow_nan=False, allow_infinity=False),
       n=st.integers(34, 80), drop=st.integers(0, 4), seed=st.integers(0, 2 ** 16),
       rot=st.floats(0, 2 * np.pi))
def test_property_noise_free_rings_are_recovered_exactly(af: complex, ab: complex, n: int,
                                                          drop: int, seed: int,
                                                          rot: float) -> None:
    assume(abs(af) + abs(ab) > 1e-3)
    rng = np.random.default_rng(seed)
    th = rot + 2 * np.pi * np.sort(rng.choice(n, n - drop, replace=False)) / n
    W = af * np.exp(-1j * K * th) + ab * np.exp(1j * K * th)
    fit = fit_ring(th, W, np.full(th.size, np.nan), K)
    assert fit.A_f == pytest.approx(af, abs=1e-9) and fit.A_b == pytest.approx(ab, abs=1e-9)
    if abs(abs(af) - abs(ab)) > 1e-6:
        assert fit.direction == (1 if abs(af) > abs(ab) else -1)

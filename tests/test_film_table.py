"""Lift/torque tables (sim/table.py, `labctl sim table`) and the shipped default table."""

from __future__ import annotations

import json
import math
from pathlib import Path

import h5py
import numpy as np
import pytest

from labctl.core.errors import CriterionNotMet, InputError
from sim import table as ft
from sim.squeeze import SOLVER_VERSION, solve

ROOT = Path(__file__).resolve().parents[1]
BENCH = {"k": 11, "r_in_m": 0.050, "r_out_m": 0.075, "nominal_freq_Hz": 28000.0}
# a small, coarse table: cheap (36 solves, < 1 s) and enough to test the machinery
SMALL = ft.TableSpec(h0_min=20e-6, h0_max=80e-6, h0_points=4, amp_points=3, swr_points=3,
                     nr=16, nth=12, nsteps=32, closure_max=0.6)
SMALL_ARGS = ["--h0-min", "20e-6", "--h0-max", "80e-6", "--h0-points", "4", "--amp-points",
              "3", "--swr-points", "3", "--nr", "16", "--nth", "12", "--nsteps", "32",
              "--closure-max", "0.6"]


@pytest.fixture(scope="module")
def small(tmp_path_factory) -> ft.FilmTable:
    data = ft.compute_table(SMALL, workers=1)
    path = ft.write_table(data, tmp_path_factory.mktemp("tab") / "small.h5", command="test")
    return ft.FilmTable.load(path)


def _node_amps(t: ft.FilmTable, i: int, j: int, m: int) -> tuple[float, float, float]:
    a, b = ft.amplitudes(t.closure[j], t.swr_inv[m])
    return float(a) * t.h0[i], float(b) * t.h0[i], float(t.h0[i])


# ---------------------------------------------------------------------------------------------
# grid and analytic pieces


def test_axes_mirror_to_uniform_grids_and_end_exactly() -> None:
    h0, c, s = ft.TableSpec().axes()
    assert h0[0] == 5e-6 and h0[-1] == pytest.approx(200e-6, rel=1e-15)
    assert np.allclose(np.diff(np.log(h0)), math.log(40) / 14)
    for nodes, top in ((c, 0.9), (s, 1.0)):
        full = np.concatenate([-nodes[::-1], nodes])
        assert np.allclose(np.diff(full), np.diff(full)[0])  # uniform across 0
        assert nodes[-1] == top and nodes[0] > 0
    a, b = ft.amplitudes(c[:, None], s[None, :])
    assert np.all(a + b <= 0.9 + 1e-15) and np.all(a >= b)


def test_infinite_sigma_gauge_matches_notes_and_quadrature() -> None:
    # one travelling wave: the gauge of docs/simulator.md 0.01255, 0.0508, 0.1168, 0.3540 p_a
    got = ft.infinite_sigma_gauge(np.array([0.1, 0.2, 0.3, 0.5]), 0.0)
    assert np.allclose(got, [0.01255, 0.0508, 0.1168, 0.3540], atol=6e-5)
    assert ft.infinite_sigma_gauge(0.0, 0.3) == pytest.approx(float(got[2]), rel=1e-14)
    # mixed waves: the elliptic form equals the theta average it replaces
    phi = 2 * np.pi * np.arange(4096) / 4096
    for a, b in ((0.3, 0.2), (0.45, 0.45), (0.6, 0.25)):
        e2 = a * a + b * b + 2 * a * b * np.cos(phi)
        direct = math.sqrt(1 + 1.5 * (a * a + b * b)) * np.mean(1 / np.sqrt(1 - e2)) - 1
        assert ft.infinite_sigma_gauge(a, b) == pytest.approx(direct, rel=1e-10)


def test_ellipk_agrees_with_scipy_to_rounding() -> None:
    from scipy.special import ellipk
    m = np.concatenate([np.linspace(0.0, 1.0 - 1e-12, 2001), [1.0 - 1e-15, 0.5]])
    assert np.max(np.abs(ft.ellipk(m) / ellipk(m) - 1.0)) < 2e-15
    assert ft.ellipk(0.0) == pytest.approx(math.pi / 2, rel=1e-15)
    assert ft.ellipk(1.0) == math.inf


@pytest.mark.parametrize("mirrored", [False, True])
@pytest.mark.parametrize("n", [4, 6, 15])
def test_cardinal_weights_are_scipys_not_a_knot_spline(n: int, mirrored: bool) -> None:
    from scipy.interpolate import CubicSpline
    rng = np.random.default_rng(n)
    nodes = np.sort(rng.uniform(0.1, 2.0, n))
    full = np.concatenate([-nodes[::-1], nodes]) if mirrored else nodes
    # inside the span, at the nodes, and a little outside (the end cubics extrapolate)
    x = np.concatenate([rng.uniform(full[0], full[-1], 300), full,
                        [full[0] - 0.05, full[-1] + 0.05]])
    ref = CubicSpline(full, np.eye(full.size), bc_type="not-a-knot")(x)
    if mirrored:
        ref = ref[:, n:] + ref[:, :n][:, ::-1]
    got = ft._cardinal(nodes, mirrored)(x)
    assert np.max(np.abs(got - ref)) < 1e-10
    # through the nodes: the weights are the identity there
    assert np.allclose(ft._cardinal(nodes, mirrored)(nodes), np.eye(n), atol=1e-12)


def test_cardinal_needs_four_nodes() -> None:
    with pytest.raises(ValueError, match=">= 4 nodes"):
        ft._cardinal(np.array([0.1, 0.2, 0.3]), mirrored=False)


def test_an_emulated_bench_starts_without_scipy_special_or_interpolate() -> None:
    # each labctl command on an emulated bench starts one; these two imports cost it ~0.7 s
    code = ("import sys; from sim.table import default_table; t = default_table(); "
            "t.forces(1e-6, 0.5e-6, 20e-6); "
            "print(sorted(m for m in sys.modules if m.startswith(('scipy.special', "
            "'scipy.interpolate'))))")
    import subprocess
    import sys
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=ROOT, check=True).stdout
    assert out.strip() == "[]"


# ---------------------------------------------------------------------------------------------
# the file and the interpolant (small table)


def test_file_records_geometry_fluid_grid_version_axes_and_units(small) -> None:
    with h5py.File(small.path) as f:
        attrs = dict(f.attrs)
        for key, value in (("r_in", 0.05), ("r_out", 0.075), ("k", 11), ("freq", 28000.0),
                           ("mu", 1.81e-5), ("pa", 101325.0), ("nr", 16), ("nth", 12),
                           ("nsteps", 32), ("closure_max", 0.6), ("h0_points", 4)):
            assert attrs[key] == value, key
        assert attrs["solver_version"] == SOLVER_VERSION
        assert np.array_equal(attrs["axis_h0"], f["h0"][()])
        units = {name: f[name].attrs["units"] for name in f}
        assert units["lift"] == "N" and units["torque"] == "N m" and units["h0"] == "m"
        assert units["closure"] == units["swr_inv"] == units["af_over_h0"] == "1"
        assert f["lift"].shape == (4, 3, 3)
        af = f["af_over_h0"][()]
        ab = f["ab_over_h0"][()]
        assert np.allclose(af + ab, f["closure"][()][:, None])


def test_forces_reproduce_the_nodes_exactly(small) -> None:
    for i, j, m in ((0, 0, 0), (1, 2, 1), (3, 1, 2), (2, 2, 2)):
        lift, torque = small.forces(*_node_amps(small, i, j, m))
        assert lift == pytest.approx(small.lift[i, j, m], rel=1e-12)
        assert torque == pytest.approx(small.torque[i, j, m], rel=1e-12)


def test_symmetries_zeros_phases_and_broadcasting(small) -> None:
    h = 33e-6
    lift_fb, torque_fb = small.forces(5e-6, 2e-6, h)
    lift_bf, torque_bf = small.forces(2e-6, 5e-6, h)
    assert lift_fb == lift_bf and torque_fb == -torque_bf and torque_fb > 0
    assert small.forces(3e-6, 3e-6, h)[1] == 0.0          # standing wave: no torque
    assert small.forces(0.0, 0.0, h) == (0.0, 0.0)        # no wave: no force
    # only |A_f|, |A_b| count (phases: module docstring, checked on the solver below)
    assert small.forces(5e-6 * 1j, 2e-6 * np.exp(2j), h) == (lift_fb, torque_fb)
    lift, torque = small.forces(np.array([5e-6, 2e-6]), np.array([[2e-6], [5e-6]]), h)
    assert lift.shape == torque.shape == (2, 2)
    assert lift[0, 0] == pytest.approx(lift_fb, rel=1e-14)
    assert torque[1, 1] == pytest.approx(-torque_fb, rel=1e-14)
    # the amplitude splines are even: no kink at SWR^-1 = 0 or at zero amplitude
    eps = 1e-12
    assert small.forces(3e-6 + eps, 3e-6, h)[1] == pytest.approx(
        -small.forces(3e-6 - eps, 3e-6, h)[1], rel=1e-5)


def test_outside_the_table_is_refused_or_nan(small) -> None:
    with pytest.raises(InputError, match="gap_m = 1e-05 m is outside"):
        small.forces(1e-6, 0.0, 10e-6)
    with pytest.raises(InputError, match="closure_max 0.6"):
        small.forces(15e-6, 5e-6, 30e-6)
    lift, torque = small.forces(np.array([1e-6, 1e-6, 25e-6]), 0.0,
                                np.array([10e-6, 30e-6, 30e-6]), outside="nan")
    assert np.isnan(lift[0]) and np.isfinite(lift[1]) and np.isnan(torque[2])
    assert small.covers(np.array([1e-6, 1e-6, 25e-6]), 0.0,
                        np.array([10e-6, 30e-6, 30e-6])).tolist() == [False, True, False]
    with pytest.raises(InputError, match="gap_m = -3e-05 m is outside"):
        small.forces(1e-6, 0.0, -30e-6)
    with pytest.raises(InputError, match="finite"):
        small.forces(float("nan"), 0.0, 30e-6)


def test_frequency_similarity_is_exact_on_the_solver_and_used_by_the_table(small) -> None:
    f2, h, a = 30000.0, 40e-6, 8e-6
    h_eq = h * math.sqrt(28000.0 / f2)  # same sigma at the table's frequency
    grid = {"nr": 16, "nth": 12, "nsteps": 32, "error_estimate": False}
    direct = solve(0.05, 0.075, h, a, 0.3 * a, 11, f2, **grid)
    scaled = solve(0.05, 0.075, h_eq, a * h_eq / h, 0.3 * a * h_eq / h, 11, 28000.0, **grid)
    assert direct.lift_N == pytest.approx(scaled.lift_N, rel=1e-9)
    assert direct.torque_Nm == pytest.approx(scaled.torque_Nm * h / h_eq, rel=1e-9)
    lift, torque = small.forces(a, 0.3 * a, h, freq_hz=f2)
    lift_eq, torque_eq = small.forces(a * h_eq / h, 0.3 * a * h_eq / h, h_eq)
    assert lift == pytest.approx(lift_eq, rel=1e-12)
    assert torque == pytest.approx(torque_eq * h / h_eq, rel=1e-12)
    assert lift == pytest.approx(direct.lift_N, rel=0.05)  # small coarse table: loose


def test_phases_of_the_amplitudes_do_not_change_the_solver_forces() -> None:
    grid = {"nr": 16, "nth": 16, "nsteps": 32, "error_estimate": False}
    real = solve(0.05, 0.075, 30e-6, 6e-6, 2e-6, 11, 28000.0, **grid)
    phased = solve(0.05, 0.075, 30e-6, 6e-6 * np.exp(0.7j), 2e-6 * np.exp(-2.1j), 11,
                   28000.0, **grid)
    # exact in the continuum; observed 1e-9 (the steady-state tolerance) on this grid
    assert phased.lift_N == pytest.approx(real.lift_N, rel=1e-7)
    assert phased.torque_Nm == pytest.approx(real.torque_Nm, rel=1e-7)


def test_check_matches_names_the_mismatching_attribute(small) -> None:
    small.check_matches(BENCH, {"mu": 1.81e-5, "pa": 101325.0})
    small.check_matches({"r_in": 0.05, "r_out": 0.075, "k": 11, "freq": 28000.0})
    for geo, fluid, word in (({**BENCH, "r_out_m": 0.08}, None, "'r_out'"),
                             ({**BENCH, "k": 13}, None, "'k'"),
                             ({**BENCH, "nominal_freq_Hz": 27000.0}, None, "'freq'"),
                             (BENCH, {"mu": 1.9e-5}, "'mu'"),
                             (BENCH, {"p_a": 90000.0}, "'pa'"),
                             ({"k": 11, "r_out_m": 0.075}, None, "r_in")):
        with pytest.raises(InputError, match=word):
            small.check_matches(geo, fluid)


def test_bad_files_and_incomplete_tables_are_refused(small, tmp_path) -> None:
    with pytest.raises(InputError, match="no such file"):
        ft.FilmTable.load(tmp_path / "missing.h5")
    other = tmp_path / "other.h5"
    with h5py.File(other, "w") as f:
        f["x"] = 1.0
    with pytest.raises(InputError, match="not a readable"):
        ft.FilmTable.load(other)
    (tmp_path / "text.h5").write_text("not hdf5")
    with pytest.raises(InputError, match="not a readable"):
        ft.FilmTable.load(tmp_path / "text.h5")
    data = ft.compute_table(ft.TableSpec(h0_min=20e-6, h0_max=30e-6, h0_points=4,
                                         amp_points=3, swr_points=3, nr=16, nth=12,
                                         nsteps=32, closure_max=0.9), workers=1)
    assert data.failures  # this coarse time grid cannot reach closure 0.9
    with pytest.raises(CriterionNotMet, match="failed"):
        ft.write_table(data, tmp_path / "bad.h5")
    assert not (tmp_path / "bad.h5").exists()
    with pytest.raises(InputError, match="closure_max"):
        ft.TableSpec(closure_max=1.0).validate()
    with pytest.raises(InputError, match="k"):
        ft.TableSpec(k=0).validate()


# ---------------------------------------------------------------------------------------------
# parallel back ends


def test_local_processes_give_the_serial_table(small) -> None:
    data = ft.compute_table(SMALL, workers=2)
    assert np.array_equal(data.lift, small.lift) and np.array_equal(data.torque, small.torque)


def test_dask_local_cluster_gives_the_same_table(small) -> None:
    distributed = pytest.importorskip("dask.distributed")
    with distributed.LocalCluster(n_workers=1, threads_per_worker=2, processes=False,
                                  dashboard_address=None) as cluster:
        data = ft.compute_table(SMALL, scheduler=cluster.scheduler_address)
    assert not data.failures
    assert np.array_equal(data.lift, small.lift) and np.array_equal(data.torque, small.torque)


def test_cli_table_through_a_dask_scheduler(labctl, tmp_path, small) -> None:
    distributed = pytest.importorskip("dask.distributed")
    out = tmp_path / "dask.h5"
    with distributed.LocalCluster(n_workers=1, threads_per_worker=2, processes=False,
                                  protocol="tcp", host="127.0.0.1",
                                  dashboard_address=None) as cluster:
        p = labctl("sim", "table", "-o", str(out), *SMALL_ARGS, "--scheduler",
                   cluster.scheduler_address, "--json")
    assert p.returncode == 0, p.stderr
    assert "Dask cluster" in p.stderr and "tcp://127.0.0.1" in p.stderr
    assert np.array_equal(ft.FilmTable.load(out).lift, small.lift)


# ---------------------------------------------------------------------------------------------
# the command


def test_cli_table_writes_the_file_and_json(labctl, tmp_path, small) -> None:
    out = tmp_path / "t.h5"
    p = labctl("sim", "table", "-o", str(out), *SMALL_ARGS, "--workers", "1", "--json")
    assert p.returncode == 0, p.stderr
    summary = json.loads(p.stdout)
    assert summary["solves"] == 36 and summary["path"] == str(out)
    assert summary["solver_version"] == SOLVER_VERSION
    assert summary["command"].startswith("labctl sim table -o")
    t = ft.FilmTable.load(out)
    assert np.array_equal(t.lift, small.lift)


def test_cli_table_out_is_a_directory_and_the_old_use_is_explained(labctl, tmp_path) -> None:
    """Issue 15: `--out` is a directory as for every command; the file is -o/--output."""
    p = labctl("sim", "table", "--out", str(tmp_path / "t.h5"), *SMALL_ARGS)
    assert p.returncode == 2, p.stderr
    assert "--out is the directory" in p.stderr and f"-o {tmp_path / 't.h5'}" in p.stderr
    assert "Traceback" not in p.stderr and not (tmp_path / "t.h5").exists()
    from labctl.cli.commands.sim import _table_path

    assert _table_path(None, tmp_path / "d") == tmp_path / "d" / "film_table.h5"
    assert _table_path(Path("mine.h5"), tmp_path / "d") == tmp_path / "d" / "mine.h5"
    assert _table_path(tmp_path / "abs.h5", Path(".")) == tmp_path / "abs.h5"


def test_cli_defaults_are_the_table_spec_defaults() -> None:
    import inspect

    from labctl.cli.commands.sim import table_command

    spec = ft.TableSpec()
    params = inspect.signature(table_command.__wrapped__).parameters
    for name in ("h0_points", "amp_points", "swr_points", "h0_min", "h0_max", "closure_max",
                 "r_in", "r_out", "k", "freq", "mu", "pa", "nr", "nth", "nsteps"):
        assert params[name].default.default == getattr(spec, name), name


@pytest.mark.parametrize("args, word", [
    (["--scheduler", "localhost"], "tcp://HOST:PORT"),
    (["--closure-max", "1.2"], "closure_max"),
    (["--h0-points", "2"], "h0_points"),
    (["--k", "0"], "k = 0"),
])
def test_cli_table_bad_input_exit_2(labctl, tmp_path, args, word) -> None:
    p = labctl("sim", "table", "-o", str(tmp_path / "x.h5"), *args)
    assert p.returncode == 2, p.stderr
    assert word in p.stderr and "Traceback" not in p.stderr


def test_cli_scheduler_without_dask_says_how_to_install(labctl, tmp_path) -> None:
    fake = tmp_path / "fake"
    (fake / "dask").mkdir(parents=True)
    (fake / "dask" / "__init__.py").write_text("raise ImportError('dask hidden by the test')\n")
    p = labctl("sim", "table", "-o", str(tmp_path / "x.h5"), "--scheduler",
               "tcp://127.0.0.1:8786", env={"PYTHONPATH": f"{fake}:{ROOT}"})
    assert p.returncode == 2
    assert "pip install dask distributed" in p.stderr


# ---------------------------------------------------------------------------------------------
# the shipped table


@pytest.fixture(scope="module")
def shipped() -> ft.FilmTable:
    return ft.default_table()


def test_shipped_table_is_for_the_default_bench_and_small(shipped) -> None:
    assert ft.default_table() is shipped  # cached
    assert shipped.path == ft.DEFAULT_TABLE and shipped.path.stat().st_size < 2_000_000
    import tomllib

    bench = tomllib.loads((ROOT / "labctl" / "data" / "emulated-bench.toml").read_text())
    shipped.check_matches(bench["stator"], {"mu": 1.81e-5, "pa": 101325.0})
    assert shipped.solver_version == SOLVER_VERSION, "solver changed: regenerate the table"
    assert shipped.h0[0] == pytest.approx(5e-6) and shipped.h0[-1] == pytest.approx(200e-6)
    assert shipped.closure_max == 0.9
    assert shipped.attrs["command"].startswith("labctl sim table")
    # the solver's own error estimates at every node
    assert np.max(shipped.error_lift) < 0.02 and np.max(shipped.error_torque) < 0.02


@pytest.mark.parametrize("index", [(8, 7, 5), (7, 3, 2), (11, 0, 0)])
def test_shipped_entries_recomputed_with_the_solver(shipped, index) -> None:
    i, j, m = index
    af, ab, h = _node_amps(shipped, i, j, m)
    a = shipped.attrs
    r = solve(a["r_in"], a["r_out"], h, af, ab, a["k"], a["freq"], mu=a["mu"], pa=a["pa"],
              nr=a["nr"], nth=a["nth"], nsteps=a["nsteps"], tol=a["tol"],
              error_estimate=False)
    assert r.lift_N == pytest.approx(shipped.lift[index], rel=1e-6)
    assert r.torque_Nm == pytest.approx(shipped.torque[index], rel=1e-6)


def test_shipped_table_interpolation_against_direct_solves_off_grid(shipped) -> None:
    """Cell midpoints in all three axes (the splines' worst place), moderate gaps for speed.

    docs/simulator.md has the same comparison over the whole range (60 points).
    """
    pts = [(float(np.sqrt(shipped.h0[7] * shipped.h0[8])), 0.5 * sum(shipped.closure[6:8]),
            0.5 * sum(shipped.swr_inv[4:6])),
           (float(np.sqrt(shipped.h0[9] * shipped.h0[10])), 0.5 * sum(shipped.closure[2:4]),
            0.5 * sum(shipped.swr_inv[0:2])),
           (float(np.sqrt(shipped.h0[12] * shipped.h0[13])), 0.5 * sum(shipped.closure[0:2]),
            0.5 * sum(shipped.swr_inv[2:4]))]
    rows = ft.compare_with_solver(shipped, pts)
    for row in rows:
        assert abs(row["err_lift"]) < 5e-3, row
        assert abs(row["err_torque"]) < 5e-3, row


def test_default_table_import_does_not_slow_the_cli() -> None:
    # labctl/cli/commands/sim.py imports sim.table only inside the command body
    src = (ROOT / "labctl" / "cli" / "commands" / "sim.py").read_text()
    top = src.split("\n@app.command")[0]
    assert "sim.table" not in top and "import numpy" not in top

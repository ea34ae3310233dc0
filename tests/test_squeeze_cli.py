"""``labctl sim``: option names, JSON keys, exit codes, run files."""

from __future__ import annotations

import json

import pytest

COARSE = ["--nr", "16", "--nth", "12", "--nsteps", "32"]


def test_sim_solve_json_has_the_fixed_keys_and_a_run_file(labctl, tmp_path) -> None:
    p = labctl("sim", "solve", "--r-in", "0.05", "--r-out", "0.075", "--h0", "20e-6",
               "--af", "2e-6", "--ab", "0", "--k", "11", "--freq", "28000", "--mu", "1.81e-5",
               "--pa", "101325", "--nr", "16", "--nth", "12", "--out", str(tmp_path / "r"),
               "--json")
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)
    for key in ("lift_N", "torque_Nm", "mean_gauge_Pa", "converged", "wall_s", "run_file"):
        assert key in out
    assert out["converged"] is True
    assert out["lift_N"] > 0 and out["torque_Nm"] > 0
    assert out["grid"]["nr"] == 16
    # the computation is recorded as every other one is (issue 15)
    from labctl.core.store.reader import open_run

    rec = open_run(out["run_file"])
    assert rec.procedure == "sim-solve" and rec.status == "success"
    assert rec.path.parent == tmp_path / "r"
    assert rec.params["h0"] == 20e-6 and rec.param_units["h0"] == "m"
    assert rec.param_units["mu"] == "Pa s" and rec.results["torque_Nm"] == out["torque_Nm"]


@pytest.mark.parametrize("args, word", [
    (["--h0", "1e-6"], "gap closes"),
    (["--mu", "0"], "mu"),
    (["--r-in", "0.1"], "r_in"),
    (["--nth", "3"], "nth"),
])
def test_sim_solve_bad_input_exit_2(labctl, args, word) -> None:
    p = labctl("sim", "solve", *args)
    assert p.returncode == 2
    assert word in p.stderr
    assert "Traceback" not in p.stderr


def test_torque_curve_is_antisymmetric_and_writes_files(labctl, tmp_path) -> None:
    p = labctl("sim", "torque-curve", "--points", "5", *COARSE, "--out", str(tmp_path),
               "--workers", "1", "--json")
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)
    t = [row["torque_Nm"] for row in out["curve"]]
    assert [row["swr_inv"] for row in out["curve"]] == [-1.0, -0.5, 0.0, 0.5, 1.0]
    assert t[0] == pytest.approx(-t[-1]) and t[1] == pytest.approx(-t[3])
    assert t[3] == pytest.approx(0.5 * t[4], rel=0.02)  # ~ |A_f|^2 - |A_b|^2 = a^2 SWR^-1
    assert abs(t[2]) < 1e-6 * t[4]
    suffixes = {f.rsplit(".", 1)[-1] for f in out["figures"]}
    assert suffixes == {"png", "csv"}
    assert list(tmp_path.glob("*.h5"))


def test_lift_curve_finds_the_equilibrium_gap(labctl, tmp_path) -> None:
    p = labctl("sim", "lift-curve", "--mass", "0.2", "--points", "4", "--h-min", "10e-6",
               "--h-max", "80e-6", *COARSE, "--out", str(tmp_path), "--workers", "1", "--json")
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)
    lifts = [row["lift_N"] for row in out["curve"]]
    assert all(b < a for a, b in zip(lifts, lifts[1:], strict=False))
    assert 10e-6 < out["h_equilibrium_m"] < 80e-6
    assert out["stiffness_N_per_m"] > 0
    p2 = labctl("sim", "lift-curve", "--mass", "0.2", "--h-min", "1e-6")
    assert p2.returncode == 2 and "h-min" in p2.stderr

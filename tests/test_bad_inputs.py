"""A corpus of bad inputs: each gets its exit code, one ``error:`` line, an optional ``hint:``.

Bad input exits 2, a port that is not there exits 3; no traceback, no "internal error", and
the error line names what the user gave (the option or the TOML key), never the protocol
field it would have become. Every bench file of the corpus is refused alike by
``labctl bench check`` and by a command that would run on it: one validator (issue 14).
In-process (``CliRunner``), so the whole corpus costs a few seconds.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from labctl.cli.app import app

EMU = "[emulator]\nseed = 1\n"

#: name -> (bench TOML, the text the error line must contain)
BENCH_FILES: dict[str, tuple[str, str]] = {
    "zero_freq": (EMU + "[emulator.torsion]\nzero_freq_Hz = 1.0\n", "zero_freq_Hz"),
    "nominal_150k": ("[stator]\nnominal_freq_Hz = 150000.0\n" + EMU, "nominal_freq_Hz"),
    "nominal_low": ("[stator]\nnominal_freq_Hz = 10.0\n" + EMU, "nominal_freq_Hz"),
    "dead_channel_9": (EMU + "[emulator.faults]\ndead_channel = 9\n", "dead_channel"),
    "dead_channel_neg": (EMU + "[emulator.faults]\ndead_channel = -1\n", "dead_channel"),
    "unknown_section": (EMU + "[stater]\nk = 11\n", "stater"),
    "unknown_key": (EMU + "[emulator.ring]\nq = 5\n", "emulator.ring.q"),
    "not_toml": ("[emulator\nseed = 1\n", "not valid TOML"),
    "no_bench": ("name = \"x\"\n", "describes no bench"),
    "both": ("[ports]\nfpga = \"/dev/null\"\n" + EMU, "not both"),
    "no_fpga_port": ("[ports]\namplifiers = \"/dev/ttyUSB1\"\n", "ports.fpga"),
    "empty_port": ("[ports]\nfpga = \"\"\n", "ports.fpga"),
    "port_not_str": ("[ports]\nfpga = 5\n", "ports.fpga"),
    "spy_file": ("[ports]\nfpga = \"spy://socket://127.0.0.1:5025?file=/tmp/victim\"\n",
                 "ports.fpga"),
    "k_zero": ("[stator]\nk = 0\n" + EMU, "stator.k"),
    "k_float": ("[stator]\nk = 11.5\n" + EMU, "stator.k"),
    "n_two": ("[stator]\nn = 2\n" + EMU, "stator.n"),
    "gain_tolerance_negative": ("[sensors]\ngain_tolerance = -0.01\n" + EMU,
                                "sensors.gain_tolerance"),
    "contamination_tolerance_big": ("[stator]\ncontamination_tolerance = 0.5\n" + EMU,
                                    "stator.contamination_tolerance"),
    "radii_swapped": ("[stator]\nr_in_m = 0.08\nr_out_m = 0.05\n" + EMU, "r_in_m"),
    "radius_negative": ("[stator]\nr_in_m = -0.01\n" + EMU, "stator.r_in_m"),
    "max_drive_2": ("[limits]\nmax_drive = 2.0\n" + EMU, "limits.max_drive"),
    "max_drive_str": ("[limits]\nmax_drive = \"high\"\n" + EMU, "limits.max_drive"),
    "mass_zero": ("[rotor]\nmass_kg = 0.0\n" + EMU, "rotor.mass_kg"),
    "kp_negative": ("[controller]\nkp = -1.0\n" + EMU, "controller.kp"),
    "loop_rate_huge": ("[controller]\nloop_rate_Hz = 1e6\n" + EMU, "controller.loop_rate_Hz"),
    "d_filter_nyquist": ("[controller]\nderivative_filter_Hz = 600.0\nloop_rate_Hz = 1000.0\n"
                         + EMU, "derivative_filter_Hz"),
    "section_not_table": ("limits = 5\n" + EMU, "limits"),
    "gains_length": (EMU + "[emulator.actuators]\ngains = [1.0, 1.0]\n", "gains"),
    "gains_not_list": (EMU + "[emulator.actuators]\ngains = 1.0\n", "gains"),
    "q_too_low": (EMU + "[emulator.ring]\nq_factor = 1.0\n", "q_factor"),
    "stiction_below_c0": (EMU + "[emulator.rotor]\nstiction_Nm = 1e-7\n", "stiction_Nm"),
    "corrupt_rate_2": (EMU + "[emulator.faults]\ncorrupt_rate = 2.0\n", "corrupt_rate"),
    "encoder_bits": (EMU + "[emulator.sensors]\nencoder_bits = 40\n", "encoder_bits"),
    "seed_negative": ("[emulator]\nseed = -1\n", "seed"),
    "loop_rest_str": (EMU + "[emulator.firmware]\nloop_rest = \"yes\"\n", "loop_rest"),
}

#: (argv, exit code, text the error line must contain); {tmp} is the test's directory
COMMANDS: list[tuple[str, int, str]] = [
    # options that reach an FPGA command name the option, not the protocol field
    ("calibrate --freq -28000", 2, "--freq -28000"),
    ("calibrate --freq 200000", 2, "--freq 200000"),
    ("calibrate --freq nan", 2, "--freq nan"),
    ("resonance --centre 500", 2, "--centre 500"),
    ("resonance --centre 1200 --span 1000", 2, "--centre 1200 --span 1000"),
    ("resonance --centre 99900", 2, "--centre 99900 --span 1000"),
    ("step-test --rate 0", 2, "--rate 0"),
    ("step-test --kp -1", 2, "--kp -1"),
    ("step-test --ki 1e9", 2, "--ki"),
    ("step-test --d-filter 0", 2, "--d-filter 0"),
    ("step-test --rate 1000 --d-filter 600", 2, "--d-filter 600"),
    ("tf --kp -0.5 --closed-loop", 2, "--kp -0.5"),
    # options checked by the procedures' parameters
    ("calibrate --drive 2", 2, "--drive 2"),
    ("calibrate --verify-points 0", 2, "--verify-points 0"),
    ("calibrate --figure-format bmp", 2, "--figure-format"),
    ("resonance --span -100", 2, "--span -100"),
    ("resonance --drive 5", 2, "--drive 5"),
    ("sweep --points 1 --nominal", 2, "--points 1"),
    ("sweep --u-min 0.5 --u-max -0.5 --nominal", 2, "--u-min 0.5"),
    ("sweep --u-min -1.5 --nominal", 2, "--u-min -1.5"),
    ("sweep --window 0 --nominal", 2, "--window"),
    ("sweep --rate 1e9 --nominal", 2, "--rate"),
    ("sweep --order sideways --nominal", 2, "--order"),
    ("sweep --stop-speed -1 --nominal", 2, "--stop-speed"),
    ("sweep --calibration {tmp}/none.h5 --nominal", 2, "--calibration"),
    ("sweep --resume {tmp}/none.h5", 2, "none.h5"),
    ("tf --freqs 0,1", 2, "frequencies"),
    ("tf --freqs a,b", 2, "--freqs"),
    ("tune --phase-margin -5", 2, "--phase-margin -5"),
    ("step-test --hold -1", 2, "--hold"),
    ("step-test --step-deg x", 2, "--step-deg"),
    ("move --to-deg nan", 2, "--to-deg nan"),
    ("move --by-deg inf", 2, "--by-deg inf"),
    ("move --to-deg 10 --tolerance-deg 0", 2, "--tolerance-deg 0"),
    ("step-test --step-deg 1e9", 2, "--step-deg"),
    ("calibrate --check --check-twr -1", 2, "--check-twr -1"),
    ("calibrate --check --check-amplitude nan", 2, "--check-amplitude nan"),
    ("map --k 0", 2, "k = 0"),
    ("map --n 2", 2, "n = 2"),
    ("map --gains 1,2", 2, "--gains"),
    ("map --gains 1,-1,1", 2, "--gains"),
    ("map --phase-lags-deg 1,2", 2, "--phase-lags-deg"),
    ("map --resolution 1", 2, "resolution"),
    ("map --line 1,2,3", 2, "line"),
    ("path --points 0", 2, "--points 0"),
    ("emulate --tcp-port 99999999", 2, "--tcp-port"),
    # usage errors (click's own) in the same form
    ("resonance --points 1", 2, "--points"),
    ("map --resolution x", 2, "--resolution"),
    ("sweep --points", 2, "--points"),
    ("frobnicate", 2, "frobnicate"),
    # files the user names
    ("scan {tmp}/none.csv", 2, "none.csv"),
    ("scan {tmp}/huge.csv", 2, "too large"),
    ("scan {tmp}/notes.txt", 2, "notes.txt"),
    ("runs show {tmp}/none.h5", 2, "none.h5"),
    ("runs show {tmp}/notes.txt", 2, "notes.txt"),
    ("runs list {tmp}/nodir", 2, "nodir"),
    ("runs repair {tmp}/notes.txt", 2, "notes.txt"),
    ("report {tmp}/none.h5", 2, "none.h5"),
    ("report {tmp}/runs -o /proc/r.html", 2, "--output /proc/r.html"),
    ("report {tmp}/runs -o /dev/full", 3, "--output /dev/full"),
    ("bench check {tmp}/none.toml", 2, "none.toml"),
    ("--wire-log /proc/x.log bench info", 2, "--wire-log /proc/x.log"),
    ("--wire-log {tmp} bench info", 2, "--wire-log"),
    ("--wire-log /dev/full bench info", 3, "--wire-log /dev/full"),
    # a port that is not there: a hardware fault
    ("bench info --bench {tmp}/missing-port.toml", 3, "/dev/labctl-no-such-port"),
    ("bench info --bench {tmp}/refused-port.toml", 3, "127.0.0.1:1"),
]


@pytest.fixture(scope="module")
def corpus_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("corpus")
    for name, (text, _) in BENCH_FILES.items():
        (d / f"{name}.toml").write_text(text)
    (d / "missing-port.toml").write_text("[ports]\nfpga = \"/dev/labctl-no-such-port\"\n")
    (d / "refused-port.toml").write_text("[ports]\nfpga = \"socket://127.0.0.1:1\"\n")
    (d / "notes.txt").write_text("not a run file\n")
    from labctl.core.store.writer import RunStore

    with RunStore(d / "runs").create("map", params={}, bench={}, command_line=[]) as run:
        run.set_results({"x": 1.0})
    # a valid scan CSV with one sample too large to be measured
    res = CliRunner().invoke(app, ["scan", "synth", "-o", str(d / "scan.csv")])
    assert res.exit_code == 0, res.stderr
    lines = (d / "scan.csv").read_text().splitlines()
    row = next(i for i, line in enumerate(lines) if line[:1].isdigit())
    fields = lines[row].split(",")
    fields[-1] = "1e308"
    lines[row] = ",".join(fields)
    (d / "huge.csv").write_text("\n".join(lines) + "\n")
    return d


def _check(argv: list[str], code: int, needle: str, cwd: Path) -> str:
    """Run ``labctl ARGV``; assert the exit code and the one error line; return the line."""
    import os

    old = Path.cwd()
    os.chdir(cwd)  # run files of commands that start go to cwd/runs
    try:
        res = CliRunner().invoke(app, argv)
    finally:
        os.chdir(old)
    err = res.stderr
    lines = err.splitlines()
    errors = [i for i, line in enumerate(lines) if line.startswith("error:")]
    assert res.exit_code == code, (argv, res.exit_code, err, res.exception)
    assert "Traceback" not in err and "internal error" not in err, (argv, err)
    assert len(errors) == 1, (argv, err)
    after = [line for line in lines[errors[0] + 1:] if line.strip()]
    assert len(after) <= 1 and all(line.startswith("  hint: ") for line in after), (argv, err)
    assert needle in lines[errors[0]], (argv, needle, lines[errors[0]])
    return lines[errors[0]]


@pytest.mark.parametrize("name", sorted(BENCH_FILES))
def test_bench_file_refused_alike_by_check_and_by_commands(corpus_dir: Path, name: str
                                                           ) -> None:
    path = corpus_dir / f"{name}.toml"
    needle = BENCH_FILES[name][1]
    by_check = _check(["bench", "check", str(path)], 2, needle, corpus_dir)
    by_command = _check(["sweep", "--bench", str(path), "--nominal"], 2, needle, corpus_dir)
    assert by_check == by_command


@pytest.mark.parametrize(("command", "code", "needle"), COMMANDS,
                         ids=[c[0] for c in COMMANDS])
def test_bad_command_line(corpus_dir: Path, tmp_path: Path, command: str, code: int,
                          needle: str) -> None:
    argv = command.replace("{tmp}", str(corpus_dir)).split()
    line = _check(argv, code, needle, tmp_path)
    for field in ("freq_hz", "rate_hz", "d_filter_hz", "set_frequency", "configure_loop"):
        assert field not in line, line        # protocol names never reach the user
    if code == 2:
        assert not list(tmp_path.glob("runs/*.h5")) or command.startswith(
            ("calibrate --drive", "calibrate --verify", "sweep --calibration")), list(
                tmp_path.glob("runs/*.h5"))


def test_corpus_size() -> None:
    assert len(BENCH_FILES) + len(COMMANDS) >= 60


def test_four_actuators_refused_when_the_bench_file_is_loaded(tmp_path: Path) -> None:
    """n = 4 used to pass `bench check` and fail deep inside resonance/calibrate with
    "set_drive amplitudes: expected 4 values": it is refused at load, with the reason."""
    for text in ("[stator]\nn = 4\n[ports]\nfpga = \"socket://127.0.0.1:1\"\n",
                 "[stator]\nn = 4\n[emulator]\nseed = 1\n"):
        bench = tmp_path / "four.toml"
        bench.write_text(text)
        for cmd in (["bench", "check", str(bench)], ["resonance", "--bench", str(bench)],
                    ["calibrate", "--bench", str(bench)]):
            res = CliRunner().invoke(app, cmd)
            assert res.exit_code == 2, (cmd, res.output)
            assert "stator.n" in res.output and "three actuators" in res.output, res.output
            assert "Traceback" not in res.output

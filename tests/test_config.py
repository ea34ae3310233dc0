"""Bench files: validation errors name the file and the key; emulator truth stays separate."""

from __future__ import annotations

from pathlib import Path

import pytest

from labctl.core.config import (
    BUILTIN_BENCH,
    BenchConfig,
    explain,
    load_bench_file,
    parse_bench,
    resolve_bench,
)
from labctl.core.errors import ConfigError

EMU = """
[emulator]
seed = 3
[emulator.actuators]
gains = [1.0, 0.9, 0.7]
"""


def test_builtin_bench_is_valid_and_emulated() -> None:
    loaded = load_bench_file(BUILTIN_BENCH)
    assert loaded.config.emulated
    assert loaded.emulator is not None
    assert loaded.emulator.params["actuators"]["gains"] == [1.0, 0.8, 0.6]
    assert loaded.config.stator["k"] == 11


def test_procedures_config_has_no_emulator_truth() -> None:
    loaded = parse_bench(EMU, "x.toml")
    described = loaded.config.describe()
    assert "emulator" not in described
    assert not hasattr(loaded.config, "emulator")
    assert "gains" not in repr(loaded.config)
    assert "emulator" not in {f for f in BenchConfig.__dataclass_fields__}


def test_defaults_filled_and_explained() -> None:
    loaded = parse_bench(EMU, "x.toml")
    assert loaded.emulator.params["actuators"]["phase_lags_deg"] == [0.0, 0.0, 0.0]
    rows = {r["key"]: r for r in explain(loaded)}
    assert rows["emulator.actuators.gains"]["origin"] == "file"
    assert rows["emulator.actuators.phase_lags_deg"]["origin"] == "default"
    assert rows["stator.r_in_m"]["units"] == "m"


def test_bench_id_depends_on_planted_physics_and_seed() -> None:
    a = parse_bench(EMU, "a").emulator.bench_id
    b = parse_bench(EMU.replace("seed = 3", "seed = 4"), "b").emulator.bench_id
    c = parse_bench(EMU.replace("0.9", "0.91"), "c").emulator.bench_id
    assert a == parse_bench(EMU, "again").emulator.bench_id
    assert len({a, b, c}) == 3 and a.startswith("emu-")


@pytest.mark.parametrize(
    ("text", "fragment"),
    [
        (EMU + "\n[ports]\nfpga = '/dev/ttyUSB0'\n", "not both"),
        ("[limits]\nmax_drive = 0.5\n", "describes no bench"),
        (EMU + "\n[rotor]\nmas_kg = 1\n", "key 'rotor.mas_kg': unknown key"),
        (EMU + "\n[rotor]\nmass_kg = -1\n", "key 'rotor.mass_kg'"),
        (EMU + "\n[rotor]\nmass_kg = 'heavy'\n", "expected a number"),
        (EMU + "\n[limits]\nmax_drive = 1.5\n", "out of range"),
        (EMU.replace("[1.0, 0.9, 0.7]", "[1.0, 0.9]"), "expected 3 values"),
        (EMU + "\n[stator]\nk = 12\n", "key 'stator.k'"),
        (EMU + "\n[stator]\nr_in_m = 0.08\n", "must be smaller"),
        ("[ports]\namplifiers = 'loop://'\n", "key 'ports.fpga'"),
        ("[emulatr]\nseed = 1\n", "did you mean 'emulator'"),
        ("[emulator\n", "not valid TOML"),
    ],
)
def test_bad_files_name_file_and_key(text: str, fragment: str) -> None:
    with pytest.raises(ConfigError) as info:
        parse_bench(text, "bench.toml")
    assert "bench.toml" in str(info.value)
    assert fragment in str(info.value)


def test_missing_file_is_a_config_error(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="no such file"):
        load_bench_file(tmp_path / "nope.toml")


def test_resolve_prefers_local_labctl_toml(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    assert resolve_bench(None).config.source == "built-in emulated bench"
    (tmp_path / "labctl.toml").write_text(EMU)
    assert resolve_bench(None).config.source == "labctl.toml"


def test_docs_bench_md_lists_every_key() -> None:
    from labctl.core.config import SCHEMA

    doc = (Path(__file__).resolve().parents[1] / "docs" / "bench.md").read_text()

    def walk(prefix: str, schema: dict):
        for key, spec in schema.items():
            if isinstance(spec, dict):
                yield from walk(f"{prefix}.{key}", spec)
            else:
                yield f"{prefix}.{key}"

    missing = [k for sec, sch in SCHEMA.items() for k in walk(sec, sch) if f"`{k}`" not in doc]
    assert missing == []


def test_docs_real_bench_example_is_valid() -> None:
    import re

    doc = (Path(__file__).resolve().parents[1] / "docs" / "bench.md").read_text()
    for block in re.findall(r"```toml\n(.*?)```", doc, flags=re.S):
        assert parse_bench(block, "docs/bench.md").config is not None

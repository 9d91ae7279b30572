"""Config loading: frozen dataclasses from TOML, every bad value named with file, key and range."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import pytest

from pipeline.config import DEFAULT_CONFIG, RunConfig, load_config
from pipeline.params import ConfigError, build, param, section, to_dict, with_command_line


@dataclass(frozen=True)
class Inner:
    gain: float = param(1.0, lo=0.0, hi=10.0, doc="servo gain")
    mode: str = param("pd", choices=("pd", "ff"))


@dataclass(frozen=True)
class Outer:
    count: int = param(3, lo=1, hi=100)
    offset_m: tuple[float, float, float] = param((0.0, 0.0, 0.0), lo=-1.0, hi=1.0)
    enabled: bool = param(True)
    inner: Inner = section(Inner)


def test_defaults_and_values_are_built_frozen():
    cfg = build(Outer, {"count": 5, "inner": {"gain": 2}})
    assert cfg.count == 5 and cfg.inner.gain == 2.0 and isinstance(cfg.inner.gain, float)
    assert cfg.inner.mode == "pd"
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.count = 1  # type: ignore[misc]


@pytest.mark.parametrize("table, words", [
    ({"cuont": 5}, ["unknown key cuont", "known keys: count"]),
    ({"count": 0}, ["count = 0", "[1, 100]"]),
    ({"count": 2.5}, ["count must be an integer"]),
    ({"inner": {"gain": 11.0}}, ["inner.gain = 11.0", "servo gain", "[0.0, 10.0]"]),
    ({"inner": {"mode": "pid"}}, ["inner.mode", "'pd', 'ff'"]),
    ({"offset_m": [0, 0]}, ["offset_m must have 3 elements"]),
    ({"offset_m": [0, 0, 2]}, ["offset_m[2] = 2.0"]),
    ({"enabled": "yes"}, ["enabled must be true or false"]),
    ({"inner": 3}, ["[inner] must be a table"]),
])
def test_bad_values_name_key_file_and_range(table, words):
    with pytest.raises(ConfigError) as err:
        build(Outer, table, source="my.toml")
    message = str(err.value)
    assert "my.toml" in message
    for word in words:
        assert word in message


def test_command_line_values_override_one_section_and_are_validated():
    cfg = build(Outer, {"count": 5, "inner": {"gain": 2.0}})
    changed = with_command_line(cfg, "inner", {"mode": "ff", "gain": None})   # None: option not given
    assert changed.inner == Inner(gain=2.0, mode="ff") and changed.count == 5 and cfg.inner.mode == "pd"
    with pytest.raises(ConfigError, match=r"the command line: inner\.gain = 11\.0 .*\[0\.0, 10\.0\]"):
        with_command_line(cfg, "inner", {"gain": 11.0})


def test_default_config_file_loads_and_round_trips():
    cfg = load_config()
    assert isinstance(cfg, RunConfig)
    assert build(RunConfig, to_dict(cfg)) == cfg
    assert load_config(DEFAULT_CONFIG) == cfg


def test_missing_and_malformed_files(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("seed = [1,\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(bad)
    unknown = tmp_path / "unknown.toml"
    unknown.write_text("sede = 3\n")
    with pytest.raises(ConfigError, match=r"unknown\.toml: unknown key sede"):
        load_config(unknown)

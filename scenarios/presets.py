"""Scenario presets shipped with counterdrone (``scenarios/presets/**/*.toml``).

A preset's name is its path below ``presets/`` without the suffix (``hover``,
``thesis/ch6-model1``); ``resolve`` also accepts a path to any scenario file.
"""

from __future__ import annotations

from pathlib import Path

from sim_bridge.scenario import Scenario, ScenarioError, load_scenario

PRESET_DIR = Path(__file__).parent / "presets"


def preset_names() -> list[str]:
    """Every preset, sorted."""
    return sorted(p.relative_to(PRESET_DIR).with_suffix("").as_posix()
                  for p in PRESET_DIR.rglob("*.toml"))


def resolve(name_or_path: str) -> Scenario:
    """Load a preset by name, or a scenario file by path."""
    p = PRESET_DIR / f"{name_or_path}.toml"
    if p.is_file():
        return load_scenario(p)
    q = Path(name_or_path)
    if q.suffix == ".toml" and q.is_file():
        return load_scenario(q)
    raise ScenarioError(f"unknown scenario {name_or_path!r}: not a preset "
                        f"({', '.join(preset_names())}) nor a .toml file")

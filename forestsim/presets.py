"""World presets: named sets of world switches laid over a policy's own world.

``paper`` (the default) changes nothing: the world a policy was trained in, the paper's
simple geometric forest, so every earlier figure stays reproducible. ``field`` turns on what
the paper's real forest had and its simulator lacked, at the levels its preset file gives
with a reason each. A preset is a YAML mapping of world sections
(:class:`forestsim.sim.config.WorldConfig`); a name is a file in ``forestsim/configs/presets``,
anything ending in ``.yaml`` a file of the user's.
"""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

PRESET_DIR = Path(__file__).parent / "configs" / "presets"
DEFAULT_PRESET = "paper"


class PresetError(ValueError):
    """A preset that does not exist or does not parse: one line naming it."""


def preset_names() -> list[str]:
    return sorted(p.stem for p in PRESET_DIR.glob("*.yaml"))


def preset_path(name: str) -> Path:
    if name.endswith((".yaml", ".yml")):
        path = Path(name)
        if not path.is_file():
            raise PresetError(f"preset file not found: {path}")
        return path
    path = PRESET_DIR / f"{name}.yaml"
    if not path.is_file():
        raise PresetError(f"unknown preset {name!r} (known: {', '.join(preset_names())}, "
                          "or a .yaml file)")
    return path


def load_preset(name: str) -> dict[str, Any]:
    """The preset's world sections (``{}`` for ``paper``)."""
    import yaml

    path = preset_path(name)
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as e:
        raise PresetError(f"{path}: not valid YAML ({str(e).splitlines()[0]})") from None
    if not isinstance(data, dict) or not all(isinstance(v, (dict, int, float, bool))
                                             for v in data.values()):
        raise PresetError(f"{path}: a preset is a mapping of world sections")
    return data


def apply_preset(world: dict[str, Any], preset: dict[str, Any]) -> dict[str, Any]:
    """``world`` (a ``WorldConfig`` dict) with the preset's keys set section by section. An
    ``estimate`` section naming a ``preset`` replaces the world's, so the estimate preset's
    values are not overridden by the zeros a policy's metadata spells out."""
    out = copy.deepcopy(dict(world))
    for section, values in preset.items():
        if not isinstance(values, dict):
            out[section] = values
        elif "preset" in values or not isinstance(out.get(section), dict):
            out[section] = copy.deepcopy(values)
        else:
            out[section] = {**out[section], **copy.deepcopy(values)}
    return out


__all__ = ["DEFAULT_PRESET", "PRESET_DIR", "PresetError", "apply_preset", "load_preset",
           "preset_names", "preset_path"]

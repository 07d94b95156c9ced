"""Configuration: stage parameters from their declared defaults, a TOML preset and `--set`.

A preset (`workflows/<name>.toml` or any TOML file) has one table per stage, plus `[run]`
for the method::

    [run]
    method = "gs"

    [sfm]
    matcher = "exhaustive"

`--set stage.param=value` overrides it; the value is parsed as TOML (`3`, `0.5`, `true`,
`"text"`) and falls back to a plain string. The configuration is a plain dict
{section: {param: value}}; `plan` (pipeline.core.dag) validates every section it uses
against the stage's parameter dataclass before anything runs.
"""

from __future__ import annotations

import tomllib
from pathlib import Path

from .errors import InputError

WORKFLOWS_DIR = Path(__file__).resolve().parent.parent.parent / "workflows"


def find_preset(name_or_path: str) -> Path:
    """A TOML path, or the name of a preset in workflows/ (`fast` -> workflows/fast.toml)."""
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists():
        if not p.is_file():
            raise InputError(f"config file {p} does not exist")
        return p
    candidate = WORKFLOWS_DIR / f"{name_or_path}.toml"
    if candidate.is_file():
        return candidate
    names = sorted(q.stem for q in WORKFLOWS_DIR.glob("*.toml") if q.stem != "batch") if WORKFLOWS_DIR.is_dir() else []
    raise InputError(f"unknown preset {name_or_path!r}: give a .toml path or one of {', '.join(names) or '(none)'}")


def read_toml(path: Path) -> dict:
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except tomllib.TOMLDecodeError as e:
        raise InputError(f"config file {path}: {e}") from None
    except OSError as e:
        raise InputError(f"config file {path}: {e.strerror}") from None


def parse_set(item: str) -> tuple[str, str, object]:
    """'stage.param=value' -> (stage, param, value)."""
    if "=" not in item or "." not in item.split("=", 1)[0]:
        raise InputError(f"--set {item!r}: expected stage.param=value")
    lhs, raw = item.split("=", 1)
    stage, param = lhs.strip().split(".", 1)
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    return stage, param, value


def merge(base: dict, override: dict) -> dict:
    out = {k: dict(v) if isinstance(v, dict) else v for k, v in base.items()}
    for k, v in override.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = {**out[k], **v}
        else:
            out[k] = dict(v) if isinstance(v, dict) else v
    return out


def build_config(preset: str | None, sets: tuple[str, ...] = (), flags: dict | None = None) -> dict:
    """Effective configuration: workflows/default.toml, the preset, flags
    {(section, param): value or None}, then --set items."""
    cfg: dict = {}
    default = WORKFLOWS_DIR / "default.toml"
    if default.is_file():
        cfg = read_toml(default)
    if preset:
        cfg = merge(cfg, read_toml(find_preset(preset)))
    for (stage, param), value in (flags or {}).items():
        if value is not None:
            cfg = merge(cfg, {stage: {param: value}})
    for item in sets:
        stage, param, value = parse_set(item)
        cfg = merge(cfg, {stage: {param: value}})
    return cfg

"""Configuration: stage parameters from dataclass defaults, a TOML preset and `--set` flags.

A preset (`workflows/<name>.toml` or any TOML file) has one table per stage::

    [sfm]
    matcher = "exhaustive"

`--set stage.param=value` overrides it; the value is parsed as TOML (`3`, `0.5`, `true`,
`"text"`) and falls back to a plain string. Unknown stages or parameters are input errors.
"""

from __future__ import annotations

import dataclasses
import tomllib
import typing
from pathlib import Path

from .errors import InputError

WORKFLOWS_DIR = Path(__file__).resolve().parent.parent / "workflows"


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
    names = sorted(q.stem for q in WORKFLOWS_DIR.glob("*.toml")) if WORKFLOWS_DIR.is_dir() else []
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


def _coerce(stage: str, name: str, typ, value):
    origin = typing.get_origin(typ)
    if typ is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "false", "1", "0", "yes", "no"):
            return value.lower() in ("true", "1", "yes")
    elif typ is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        if isinstance(value, float) and value.is_integer():
            return int(value)
    elif typ is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
    elif typ is str:
        if isinstance(value, str):
            return value
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return str(value)
    elif origin is tuple:
        (inner, *_) = typing.get_args(typ)
        if isinstance(value, str):
            value = [v for v in value.replace(",", " ").split()]
        if isinstance(value, (list, tuple)):
            return tuple(_coerce(stage, name, inner, v) for v in value)
    elif origin is typing.Literal:
        if value in typing.get_args(typ):
            return value
        raise InputError(f"{stage}.{name} = {value!r}: expected one of {', '.join(map(repr, typing.get_args(typ)))}")
    else:
        return value
    raise InputError(f"{stage}.{name} = {value!r}: expected {getattr(typ, '__name__', typ)}")


def build_params(stage: str, params_type, values: dict):
    """Instantiate the frozen parameter dataclass of `stage` from `values` (validated)."""
    hints = typing.get_type_hints(params_type)
    fields = {f.name for f in dataclasses.fields(params_type)}
    unknown = sorted(set(values) - fields)
    if unknown:
        raise InputError(
            f"unknown parameter {stage}.{unknown[0]}; {stage} takes: {', '.join(sorted(fields)) or '(no parameters)'}"
        )
    kwargs = {k: _coerce(stage, k, hints[k], v) for k, v in values.items()}
    try:
        params = params_type(**kwargs)
    except (ValueError, TypeError) as e:
        raise InputError(f"{stage}: {e}") from None
    return params


def params_dict(params) -> dict:
    """Parameters as plain JSON values (tuples become lists)."""
    return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(params).items()}

"""Stage parameters: declared once, as frozen dataclasses whose fields carry their own
description and bounds.

    @dataclass(frozen=True)
    class DepthParams(Params):
        num_depths: int = param(160, "plane-sweep hypotheses, uniform in inverse depth", ge=8)
        backend: Literal["auto", "cpu", "colmap"] = param("auto", "cpu: torch plane sweep; ...")

`build_params` turns the values of a preset or `--set` into such a dataclass, coercing
TOML values to the field's type and checking `Literal` choices and the bounds, with a
message that names `stage.param`, the value and what is allowed. `describe` lists the
fields for `ibr params`; `default_toml` writes workflows/default.toml from them.
"""

from __future__ import annotations

import dataclasses
import textwrap
import typing
from dataclasses import dataclass

from .errors import InputError

_BOUNDS = ("ge", "gt", "le", "lt")


def param(default, help: str, *, ge=None, gt=None, le=None, lt=None):
    """A dataclass field with a one-line description and optional numeric bounds
    (ge: >=, gt: >, le: <=, lt: <)."""
    meta = {"help": help}
    for name, bound in zip(_BOUNDS, (ge, gt, le, lt)):
        if bound is not None:
            meta[name] = bound
    return dataclasses.field(default=default, metadata=meta)


class ParamError(ValueError):
    """A parameter value outside what is allowed; build_params names the stage."""

    def __init__(self, name: str, value, allowed: str):
        self.name, self.value, self.allowed = name, value, allowed
        super().__init__(f"{name} = {value!r}: {allowed}")


@dataclass(frozen=True)
class Params:
    """Base of every stage's parameters: checks the declared bounds on construction.
    Subclasses with cross-field rules define `check()` and raise ParamError there."""

    def __post_init__(self):
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, (int, float)) and not isinstance(value, bool):
                allowed = _bounds_text(f.metadata)
                if allowed and not _within(value, f.metadata):
                    raise ParamError(f.name, value, f"expected {allowed}")
        self.check()

    def check(self) -> None:
        """Rules between fields; raise ParamError."""


def _within(value, meta) -> bool:
    return not (
        ("ge" in meta and not value >= meta["ge"])
        or ("gt" in meta and not value > meta["gt"])
        or ("le" in meta and not value <= meta["le"])
        or ("lt" in meta and not value < meta["lt"])
    )


def _bounds_text(meta) -> str:
    ops = {"ge": ">=", "gt": ">", "le": "<=", "lt": "<"}
    return " and ".join(f"{ops[k]} {meta[k]}" for k in _BOUNDS if k in meta)


def type_name(typ) -> str:
    """'int', 'float', 'str', 'bool', "'a' | 'b'" for a Literal, 'list of int'."""
    origin = typing.get_origin(typ)
    if origin is typing.Literal:
        return " | ".join(repr(a) for a in typing.get_args(typ))
    if origin is tuple:
        return f"list of {type_name(typing.get_args(typ)[0])}"
    return getattr(typ, "__name__", str(typ))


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
        raise InputError(f"{stage}.{name} = {value!r}: expected one of {type_name(typ)}")
    else:
        return value
    raise InputError(f"{stage}.{name} = {value!r}: expected {type_name(typ)}")


def build_params(stage: str, params_type, values: dict):
    """Instantiate the frozen parameter dataclass of `stage` from `values` (validated)."""
    hints = typing.get_type_hints(params_type)
    fields = {f.name for f in dataclasses.fields(params_type)}
    if not isinstance(values, dict):
        raise InputError(f"configuration [{stage}] must be a table of parameters, not {values!r}")
    unknown = sorted(set(values) - fields)
    if unknown:
        raise InputError(
            f"unknown parameter {stage}.{unknown[0]}; {stage} takes: {', '.join(sorted(fields)) or '(no parameters)'}"
        )
    kwargs = {k: _coerce(stage, k, hints[k], v) for k, v in values.items()}
    try:
        return params_type(**kwargs)
    except ParamError as e:
        raise InputError(f"{stage}.{e}") from None
    except (ValueError, TypeError) as e:
        raise InputError(f"{stage}: {e}") from None


def params_dict(params) -> dict:
    """Parameters as plain JSON values (tuples become lists)."""
    return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(params).items()}


@dataclass(frozen=True)
class ParamInfo:
    name: str
    type: str
    default: object
    help: str


def describe(params_type) -> list[ParamInfo]:
    """Every field of a parameter dataclass: name, type, default and description (with
    its bounds)."""
    hints = typing.get_type_hints(params_type)
    out = []
    for f in dataclasses.fields(params_type):
        default = list(f.default) if isinstance(f.default, tuple) else f.default
        help_text = f.metadata.get("help", "")
        bounds = _bounds_text(f.metadata)
        if bounds:
            help_text += f" ({bounds})"
        out.append(ParamInfo(f.name, type_name(hints[f.name]), default, help_text))
    return out


def toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    return str(v)


def toml_section(name: str, params_type, values: dict | None = None) -> str:
    """One `[name]` table: each parameter under its description as a comment."""
    lines = [f"[{name}]"]
    for info in describe(params_type):
        text = info.help + (f"; one of {info.type}" if "|" in info.type else "")
        for line in textwrap.wrap(text, 88):
            lines.append(f"# {line}")
        value = info.default if values is None else values.get(info.name, info.default)
        lines.append(f"{info.name} = {toml_value(value)}")
    return "\n".join(lines) + "\n"

"""Every stage and method this installation knows.

Stages: the shared ones (pipeline.stages.SHARED_STAGES: ingest, sfm, split, depth, path,
video, evaluate) and each method's proxy stage and extra stages. Methods: each subpackage
of pipeline/methods/ with a module-level `METHOD`, packages that declare an `ibr.methods`
entry point, and any passed to `register` (tests, notebooks). Discovery imports only the
method packages' `__init__` and their stage declarations, never a renderer or a kernel.
"""

from __future__ import annotations

import importlib
import pkgutil
from importlib.metadata import entry_points

from .errors import InputError
from .stage import Method, Stage

_discovered: dict[str, Method] | None = None
_registered: dict[str, Method] = {}

# The stages a plain `ibr run` ends with (the check of the training views' fit first, so
# that its warning comes before the video), and the one `--eval` adds.
FIT_STAGE = "fit"
FINAL_STAGE = "video"
EVAL_STAGE = "evaluate"


def _discover() -> dict[str, Method]:
    global _discovered
    if _discovered is None:
        from .. import methods as package

        found: dict[str, Method] = {}
        for info in sorted(pkgutil.iter_modules(package.__path__), key=lambda i: i.name):
            module = importlib.import_module(f"{package.__name__}.{info.name}")
            m = getattr(module, "METHOD", None)
            if isinstance(m, Method):
                found[m.name] = m
        for ep in entry_points(group="ibr.methods"):
            m = ep.load()
            if isinstance(m, Method) and m.name not in found:
                found[m.name] = m
        _discovered = found
    return _discovered


def methods() -> dict[str, Method]:
    """Method name -> declaration."""
    return {**_discover(), **_registered}


def register(method: Method) -> Method:
    """Add a method (and its stages) for the rest of this process."""
    taken = set(stages())
    for st in (method.proxy, *method.stages):
        if st.name in taken and stages().get(st.name) is not st:
            raise ValueError(f"stage {st.name!r} of method {method.name!r} is already registered")
    if method.name in methods():
        raise ValueError(f"method {method.name!r} is already registered")
    _registered[method.name] = method
    return method


def unregister(name: str) -> None:
    _registered.pop(name, None)


def get_method(name: str) -> Method:
    ms = methods()
    if name not in ms:
        raise InputError(f"unknown method {name!r}; methods: {', '.join(ms)}")
    return ms[name]


def stages() -> dict[str, Stage]:
    """Stage name -> declaration: the shared stages, then each method's."""
    from ..stages import SHARED_STAGES

    out = {s.name: s for s in SHARED_STAGES}
    for m in methods().values():
        for st in (m.proxy, *m.stages):
            out.setdefault(st.name, st)
    return out


def dependency_order(all_stages: dict[str, Stage]) -> list[str]:
    """Every stage name, each after the stages it needs (PROXY / RENDERER ignored)."""
    order: list[str] = []

    def visit(name: str) -> None:
        if name in order or name not in all_stages:
            return
        for dep in all_stages[name].needs:
            visit(dep)
        order.append(name)

    tail = (FIT_STAGE, "path", FINAL_STAGE, EVAL_STAGE)  # the stages after the proxy, listed last
    for name in all_stages:
        if name not in tail:
            visit(name)
    for name in tail:
        visit(name)
    return order


DEFAULT_TOML_HEADER = """\
# The default parameters of every stage, generated from their declarations by
# `ibr params --toml > workflows/default.toml` (a test keeps it in step). Copy this file,
# edit, and pass it with --config FILE.toml; `ibr params STAGE` describes a stage's.
"""


def default_toml() -> str:
    """workflows/default.toml: `[run]`, then every stage's parameters in dependency order,
    each under its description."""
    from .params import toml_section
    from .run import RunParams

    all_stages = stages()
    sections = [toml_section("run", RunParams)]
    sections += [toml_section(name, all_stages[name].params) for name in dependency_order(all_stages)]
    return DEFAULT_TOML_HEADER + "\n" + "\n".join(sections)

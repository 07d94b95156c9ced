"""The layout's rules, read from the source: no import cycles; renderers read plain data and
never import a stage; stages never import a renderer; the shared stages know no method;
orchestration (pipeline.core) knows no stage or method except through the registry."""

from __future__ import annotations

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = ROOT / "pipeline"


def module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def imports(path: Path, top_level_only: bool) -> set[str]:
    """Absolute names of the pipeline modules `path` imports."""
    tree = ast.parse(path.read_text())
    mod = module_name(path)
    package = mod if path.name == "__init__.py" else mod.rsplit(".", 1)[0]
    nodes = tree.body if top_level_only else list(ast.walk(tree))
    out = set()
    for node in nodes:
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if target.startswith("pipeline"):
                out.add(target)
                out.update(f"{target}.{a.name}" for a in node.names)
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names if a.name.startswith("pipeline"))
        elif isinstance(node, ast.If) and top_level_only:  # `if TYPE_CHECKING:` imports are not real
            continue
    return out


MODULES = {module_name(p): p for p in PACKAGE.rglob("*.py")}


def resolve(names: set[str]) -> set[str]:
    return {n for n in names if n in MODULES}


def test_no_import_cycles_at_module_level():
    graph = {m: resolve(imports(p, top_level_only=True)) - {m} for m, p in MODULES.items()}
    # a package's __init__ importing its own submodules is how packages re-export, not a cycle
    for m in graph:
        graph[m] = {d for d in graph[m] if not (MODULES[m].name == "__init__.py" and d.startswith(m + "."))}
    state: dict[str, int] = {}

    def visit(m, stack):
        state[m] = 1
        for d in graph[m]:
            if state.get(d) == 1:
                raise AssertionError("import cycle: " + " -> ".join(stack[stack.index(d):] + [d]) if d in stack else d)
            if d not in state:
                visit(d, stack + [d])
        state[m] = 2

    for m in graph:
        if m not in state:
            visit(m, [m])


RENDERER = re.compile(r"^pipeline\.methods\.\w+\.render(\.|$)")
STAGE = re.compile(r"^pipeline\.(stages(\.|$)|methods\.\w+\.stage(\.|$))")


def test_renderers_never_import_stages_and_stages_never_import_renderers():
    for m, p in MODULES.items():
        deps = imports(p, top_level_only=False)
        if RENDERER.match(m):
            bad = {d for d in deps if STAGE.match(d)}
            assert not bad, f"{m} (a renderer) imports {bad}"
        if STAGE.match(m):
            bad = {d for d in deps if RENDERER.match(d)}
            assert not bad, f"{m} (a stage) imports a renderer: {bad}"


def test_shared_stages_know_no_method_and_core_knows_neither():
    for m, p in MODULES.items():
        deps = imports(p, top_level_only=False)
        if m.startswith("pipeline.stages"):
            assert not {d for d in deps if d.startswith("pipeline.methods")}, f"{m} imports a method"
        if m.startswith("pipeline.core") and m != "pipeline.core.registry":
            bad = {d for d in deps if d.startswith(("pipeline.methods", "pipeline.stages"))}
            assert not bad, f"{m} imports {bad}; only the registry may find stages and methods"

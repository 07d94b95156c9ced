"""The plan of a run and its execution against the cache.

`plan` resolves the stages a run's targets need (expanding PROXY and RENDERER with the
run's method), validates every stage's parameters and computes every key, all before
anything runs. `execute` then takes each planned stage from the cache when its artifact
is published and intact, and runs it otherwise.

A key is the sha256 of the stage's name, version, parameters, its inputs' keys and its
fingerprint (pipeline.core.cache.stage_key): it changes exactly when one of them does.
"""

from __future__ import annotations

import errno
import json
import os
import platform
import shutil
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from .cache import Artifact, Cache, folder_size, stage_key
from .errors import IbrError, InputError, StageFailed, StageInterrupted
from .params import build_params, params_dict
from . import signals
from .isolate import pause_for_fault_tests
from .progress import StageProgress
from .stage import PROXY, RENDERER, Method, Stage, StageContext


@dataclass
class PlannedStage:
    """A stage with its parameters and key, ready to run or to take from the cache.
    input_keys: stage name -> key of each input."""

    stage: Stage
    params: object
    key: str
    input_keys: dict[str, str]
    fingerprint: object = None


@dataclass
class StageRecord:
    """What happened to one planned stage in a run."""

    stage: str
    key: str
    computed: bool
    seconds: float
    size: int = 0
    warnings: list[str] = field(default_factory=list)


def inputs_of(stage: Stage, method: Method | None, params=None) -> list[str]:
    """The real stage names `stage` needs, PROXY and RENDERER expanded with `method`; with
    its `params`, only those Stage.needs_for says they read."""
    needs = stage.needs
    if params is not None and stage.needs_for is not None:
        needs = tuple(stage.needs_for(params))
        if not set(needs) <= set(stage.needs):
            raise RuntimeError(f"stage {stage.name}: needs_for names {sorted(set(needs) - set(stage.needs))}, which are not among its needs")
    out: list[str] = []
    for dep in needs:
        if dep in (PROXY, RENDERER):
            if method is None:
                raise InputError(f"stage {stage.name} needs a method's proxy: pass --method")
            names = [method.proxy.name] if dep == PROXY else list(method.renderer_stages)
        else:
            names = [dep]
        out.extend(n for n in names if n not in out)
    return out


def resolve_order(stages: dict[str, Stage], targets: list[str], method: Method | None,
                  params_of: Callable[[str], object] | None = None) -> list[str]:
    """Stage names needed for `targets` (stage names or PROXY), in dependency order;
    params_of(name), where given, gives each stage's parameters for its needs_for."""
    order: list[str] = []
    visiting: set[str] = set()

    def visit(name: str) -> None:
        if name == PROXY:
            if method is None:
                raise InputError("this run needs a proxy: pass --method")
            name = method.proxy.name
        if name in order:
            return
        if name not in stages:
            raise InputError(f"stage {name!r} is not part of this version of ibr; stages: {', '.join(stages)}")
        if name in visiting:
            raise RuntimeError(f"stage dependency cycle through {name}")
        visiting.add(name)
        for dep in inputs_of(stages[name], method, params_of(name) if params_of else None):
            visit(dep)
        visiting.discard(name)
        order.append(name)

    for t in targets:
        visit(t)
    return order


def validate_config(stages: dict[str, Stage], config: dict) -> dict[str, object]:
    """Every stage section of `config` built into its parameter dataclass (validated).
    Unknown sections are input errors; `[run]` is the run's own (pipeline.core.run)."""
    out = {}
    for name, section in config.items():
        if name == "run":
            continue
        if name not in stages:
            raise InputError(f"configuration names unknown stage {name!r}; stages: {', '.join(stages)}")
        out[name] = build_params(name, stages[name].params, section)
    return out


def params_lookup(stages: dict[str, Stage], config: dict) -> Callable[[str], object]:
    """name -> that stage's parameter dataclass under `config`: every section validated
    now, a stage without one given its defaults when first asked (resolve_order's
    params_of)."""
    built = validate_config(stages, config)

    def params_of(name: str):
        if name not in built:
            built[name] = build_params(name, stages[name].params, {})
        return built[name]

    return params_of


def plan(
    stages: dict[str, Stage],
    targets: list[str],
    config: dict,
    source: Path | None,
    method: Method | None = None,
) -> list[PlannedStage]:
    """Parameters and keys of every stage the targets need. Computes no stage; every
    parameter is validated before any fingerprint (which may hash the photos) is taken."""
    params_of = params_lookup(stages, config)
    order = resolve_order(stages, targets, method, params_of)
    params = {name: params_of(name) for name in order}
    planned: dict[str, PlannedStage] = {}
    for name in order:
        st = stages[name]
        input_keys = {dep: planned[dep].key for dep in inputs_of(st, method, params[name])}
        fp = st.fingerprint(source, params[name], method) if st.fingerprint else None
        key = stage_key(name, st.version, params_dict(params[name]), input_keys, fp)
        planned[name] = PlannedStage(st, params[name], key, input_keys, fp)
    return list(planned.values())


def library_versions() -> dict:
    out = {"python": platform.python_version()}
    for mod in ("numpy", "pycolmap", "torch", "open3d", "cv2"):
        try:
            m = __import__(mod)
            out[mod] = getattr(m, "__version__", "?")
        except Exception:  # noqa: BLE001 - versions are informative only
            pass
    return out


def execute(
    steps: list[PlannedStage],
    cache: Cache,
    source: Path | None,
    method: Method | None = None,
    show_progress: bool = True,
    verify: bool = False,
) -> tuple[list[StageRecord], dict[str, Artifact]]:
    """Run each planned stage unless its artifact is cached and intact (sizes and times
    checked, every file re-hashed with `verify`). Hold the lock."""
    cache.sweep()  # what a killed run left unpublished
    records: list[StageRecord] = []
    artifacts: dict[str, Artifact] = {}
    for step in steps:
        name = step.stage.name
        t0 = time.perf_counter()
        art, reason = cache.lookup(name, step.key, deep=verify)
        if art is not None:
            rec = StageRecord(name, step.key, False, time.perf_counter() - t0, 0, art.meta.get("warnings", []))
        else:
            if reason not in ("", "not computed"):
                StageProgress(name).warn(f"cached artifact {step.key[:12]} is damaged ({reason}); recomputing")
            art, rec = run_stage(step, cache, artifacts, source=source, method=method, show_progress=show_progress)
        artifacts[name] = art
        records.append(rec)
    return records, artifacts


def run_stage(
    step: PlannedStage,
    cache: Cache,
    artifacts: dict[str, Artifact],
    *,
    source: Path | None,
    method: Method | None,
    show_progress: bool,
) -> tuple[Artifact, StageRecord]:
    """Run one stage into a temporary folder and publish it under its key. Nothing is
    published when it fails or is interrupted; a full disk is an input error."""
    name = step.stage.name
    signals.install()  # a native library imported by an earlier stage may have taken SIGTERM
    inputs = {dep: artifacts[dep] for dep in step.input_keys}
    check_space(step, cache, inputs, source)
    progress = StageProgress(name, enabled=show_progress)
    tmp = cache.begin(name)
    ctx = StageContext(
        stage=name,
        params=step.params,
        inputs=inputs,
        out=tmp,
        progress=progress,
        source=source,
        method=method,
        fingerprint=step.fingerprint,
        scratch=cache.resume_dir(name, step.key),
    )
    t0 = time.perf_counter()
    try:
        if step.stage.isolated and os.environ.get("IBR_ISOLATE", "1") != "0":  # IBR_ISOLATE=0: in process (debugging)
            from .isolate import run_in_child

            data = run_in_child(step.stage, ctx)
        else:
            data = step.stage.run(ctx) or {}
        # the window the kill tests aim at: the files written, not yet published
        pause_for_fault_tests("IBR_FAULT_PAUSE", name)
    except BaseException as e:
        progress.close()
        cache.discard(tmp)
        if isinstance(e, KeyboardInterrupt):
            raise StageInterrupted(name, getattr(e, "signum", 2)) from e
        if isinstance(e, SystemExit):
            raise
        if isinstance(e, OSError) and e.errno == errno.ENOSPC:
            e = InputError(f"no space left on the device of {cache.root} while {name} wrote {e.filename or tmp}; free some space and run again")
        if not isinstance(e, IbrError):
            e.ibr_traceback = traceback.format_exc()  # type: ignore[attr-defined]
        raise StageFailed(name, e) from e
    progress.close()
    seconds = time.perf_counter() - t0
    fp = step.fingerprint
    meta = {
        "version": step.stage.version,
        "params": params_dict(step.params),
        "inputs": step.input_keys,
        "source": fp if fp is None or len(json.dumps(fp)) < 100_000 else "(large)",
        "seconds": round(seconds, 3),
        "warnings": progress.warnings,
        "tasks": progress.timings,
        "libraries": library_versions(),
        "data": data,
    }
    try:
        art = cache.publish(name, step.key, tmp, meta)
    except OSError as e:
        cache.discard(tmp)
        if e.errno == errno.ENOSPC:
            raise StageFailed(name, InputError(f"no space left on the device of {cache.root} while {name} was published; free some space and run again")) from None
        raise
    shutil.rmtree(ctx.scratch, ignore_errors=True)
    return art, StageRecord(name, step.key, True, seconds, folder_size(art.path), progress.warnings)


SPACE_MARGIN = 2 * 2**20  # bytes kept free beyond a stage's estimate
DEFAULT_SPACE = 4 * 2**20  # what a stage without its own estimate is taken to write, beyond a quarter of its inputs


def check_space(step: PlannedStage, cache: Cache, inputs: dict[str, Artifact], source: Path | None) -> None:
    """Refuse to start a stage whose estimated output does not fit on the workdir's disk."""
    est = step.stage.space
    need = est(inputs, step.params, source) if est else DEFAULT_SPACE + sum(folder_size(a.path) for a in inputs.values()) // 4
    cache.root.mkdir(parents=True, exist_ok=True)
    free = shutil.disk_usage(cache.root).free
    if free < need + SPACE_MARGIN:
        raise StageFailed(step.stage.name, InputError(
            f"no space left for {step.stage.name} in {cache.root}: it needs about {need / 2**20:.0f} MB, "
            f"{free / 2**20:.0f} MB are free; free some space and run again (finished stages are kept)"
        ))


def method_scoped(stage: Stage, method: Method | None) -> bool:
    """Whether a stage's output belongs to the run's method (its proxy, and what renders
    it), so that its exports go to out/<method>/ and two methods do not overwrite them."""
    return method is not None and (stage is method.proxy or any(n in (PROXY, RENDERER) for n in stage.needs))


def export_outputs(steps: list[PlannedStage], artifacts: dict[str, Artifact], out_dir: Path, method: Method | None = None) -> list[Path]:
    """Copy each stage's declared exports into <workdir>/out/, those of the method's stages
    into out/<method>/. Returns the paths written."""
    written = []
    for step in steps:
        base = out_dir / method.name if method_scoped(step.stage, method) else out_dir
        for rel, dest in step.stage.exports:
            src = artifacts[step.stage.name].file(rel)
            if not src.exists():
                continue
            target = base / dest
            try:
                target.parent.mkdir(parents=True, exist_ok=True)
                if src.is_dir():
                    if target.exists():
                        shutil.rmtree(target)
                    shutil.copytree(src, target)
                else:
                    tmp = target.with_name(target.name + ".part")
                    shutil.copyfile(src, tmp)
                    tmp.replace(target)
            except OSError as e:
                raise InputError(f"cannot write {target}: {e.strerror or e}; the cache is intact") from None
            written.append(target)
    return written


def write_run_json(out_dir: Path, config: dict, records: list[StageRecord]) -> Path:
    """<out_dir>/run.json: the effective configuration and every stage key used."""
    doc = {
        "finished": time.time(),
        "config": config,
        "stages": [
            {"stage": r.stage, "key": r.key, "computed": r.computed, "seconds": round(r.seconds, 3)} for r in records
        ],
    }
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        path = out_dir / "run.json"
        tmp = path.with_name("run.json.part")
        tmp.write_text(json.dumps(doc, indent=2))
        tmp.replace(path)
    except OSError as e:
        raise InputError(f"cannot write {out_dir / 'run.json'}: {e.strerror or e}; the cache is intact") from None
    return path


def effective_config(steps: list[PlannedStage], method: Method | None) -> dict:
    return {"method": method.name if method else None, "params": {s.stage.name: params_dict(s.params) for s in steps}}

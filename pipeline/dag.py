"""Stages, the plan of a run, and its execution against the cache.

A stage is declared once (`Stage`): a name, a version (bump it when the output's meaning
changes), a frozen parameter dataclass, the stages it needs and a `run(ctx)` function
that reads its inputs' artifacts and writes files into `ctx.out`. A stage may name the
symbolic input ``"proxy"``, which the run's method resolves (planar, mesh, ldi, gaussians).
"""

from __future__ import annotations

import json
import platform
import shutil
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from .cache import Artifact, Cache, folder_size, stage_key
from .config import build_params, params_dict
from .errors import IbrError, InputError, StageFailed
from .progress import StageProgress

PROXY = "proxy"


@dataclass(frozen=True)
class Stage:
    """Declaration of one stage.

    fingerprint(source, params, method) -> JSON value: what outside the cache decides the
    output (ingest: the photos' hashes; video/evaluate: the method's renderer version).
    exports: (file in the artifact, path under <workdir>/out/) copied after each run.
    """

    name: str
    version: str
    params: type
    needs: tuple[str, ...]
    run: Callable[["StageContext"], dict | None]
    summary: str = ""
    fingerprint: Callable[[Path, object, str | None], object] | None = None
    exports: tuple[tuple[str, str], ...] = ()


@dataclass
class StageContext:
    """What `Stage.run` gets.

    params: the stage's parameter dataclass. inputs: artifacts of the needed stages, by
    stage name (and by "proxy" for the method's proxy). out: the (temporary) folder to
    write into. source: the photo folder, for source stages. run(...) may return a dict
    of small metadata, stored as artifact.json's "data".
    """

    stage: str
    params: object
    inputs: dict[str, Artifact]
    out: Path
    source: Path | None
    progress: StageProgress
    method: str | None = None  # the run's method (planar, mesh, ldi, gs)
    proxy: str | None = None  # its proxy stage (planar, mesh, ldi, gaussians)
    fingerprint: object = None  # what Stage.fingerprint returned for this run (in the key)
    scratch: Path | None = None  # survives an interrupted run of this key (checkpoints); deleted on publish

    def warn(self, message: str) -> None:
        self.progress.warn(message)

    def info(self, message: str) -> None:
        self.progress.info(message)


@dataclass
class PlannedStage:
    stage: Stage
    params: object
    key: str
    inputs: dict[str, str]  # input role -> stage name
    input_keys: dict[str, str]  # stage name -> key
    fingerprint: object = None


@dataclass
class StageRecord:
    stage: str
    key: str
    computed: bool
    seconds: float
    size: int = 0
    warnings: list[str] = field(default_factory=list)


def resolve_order(stages: dict[str, Stage], targets: list[str], proxy: str | None) -> list[str]:
    """Stage names needed for `targets`, in dependency order."""
    order: list[str] = []
    visiting: set[str] = set()

    def visit(name: str) -> None:
        if name == PROXY:
            if proxy is None:
                raise InputError("this run needs a proxy: pass --method")
            name = proxy
        if name in order:
            return
        if name not in stages:
            raise InputError(f"stage {name!r} is not part of this version of ibr")
        if name in visiting:
            raise RuntimeError(f"stage dependency cycle through {name}")
        visiting.add(name)
        for dep in stages[name].needs:
            visit(dep)
        visiting.discard(name)
        order.append(name)

    for t in targets:
        visit(t)
    return order


def plan(
    stages: dict[str, Stage],
    targets: list[str],
    config: dict,
    source: Path | None,
    proxy: str | None = None,
) -> list[PlannedStage]:
    """Parameters and keys of every stage the targets need. Computes no stage."""
    planned: dict[str, PlannedStage] = {}
    for name in resolve_order(stages, targets, proxy):
        st = stages[name]
        params = build_params(name, st.params, config.get(name, {}))
        roles = {dep: (proxy if dep == PROXY else dep) for dep in st.needs}
        input_keys = {real: planned[real].key for real in roles.values()}
        fp = st.fingerprint(source, params, proxy) if st.fingerprint else None
        key = stage_key(name, st.version, params_dict(params), input_keys, fp)
        planned[name] = PlannedStage(st, params, key, roles, input_keys, fp)
    return list(planned.values())


def _versions() -> dict:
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
    method: str | None = None,
    show_progress: bool = True,
    proxy: str | None = None,
) -> tuple[list[StageRecord], dict[str, Artifact]]:
    """Run each planned stage unless its artifact is cached and intact. Hold the lock."""
    records: list[StageRecord] = []
    artifacts: dict[str, Artifact] = {}
    for step in steps:
        name = step.stage.name
        t0 = time.perf_counter()
        art, reason = cache.lookup(name, step.key)
        if art is not None:
            rec = StageRecord(name, step.key, False, time.perf_counter() - t0, 0, art.meta.get("warnings", []))
        else:
            if reason not in ("", "not computed"):
                StageProgress(name).warn(f"cached artifact {step.key[:12]} is damaged ({reason}); recomputing")
            art, rec = _run_stage(step, cache, artifacts, source, method, proxy, show_progress)
        artifacts[name] = art
        records.append(rec)
    return records, artifacts


def _run_stage(step, cache, artifacts, source, method, proxy, show_progress):
    name = step.stage.name
    inputs = {role: artifacts[real] for role, real in step.inputs.items()}
    inputs.update({real: artifacts[real] for real in step.inputs.values()})
    tmp = cache.begin(name)
    progress = StageProgress(name, enabled=show_progress)
    scratch = cache.resume_dir(name, step.key)
    ctx = StageContext(name, step.params, inputs, tmp, source, progress, method, proxy, step.fingerprint, scratch)
    t0 = time.perf_counter()
    try:
        data = step.stage.run(ctx) or {}
    except BaseException as e:
        progress.close()
        cache.discard(tmp)
        if isinstance(e, (KeyboardInterrupt, SystemExit)):
            raise
        if not isinstance(e, IbrError):
            e.ibr_traceback = traceback.format_exc()  # type: ignore[attr-defined]
        raise StageFailed(name, e) from e
    progress.close()
    seconds = time.perf_counter() - t0
    meta = {
        "version": step.stage.version,
        "params": params_dict(step.params),
        "inputs": step.input_keys,
        "source": step.fingerprint if step.fingerprint is None or len(json.dumps(step.fingerprint)) < 100_000 else "(large)",
        "seconds": round(seconds, 3),
        "warnings": progress.warnings,
        "libraries": _versions(),
        "data": data,
    }
    art = cache.publish(name, step.key, tmp, meta)
    shutil.rmtree(scratch, ignore_errors=True)
    return art, StageRecord(name, step.key, True, seconds, folder_size(art.path), progress.warnings)


def export_outputs(steps: list[PlannedStage], artifacts: dict[str, Artifact], out_dir: Path) -> list[Path]:
    """Copy each stage's declared exports into <workdir>/out/. Returns the paths written."""
    written = []
    for step in steps:
        for rel, dest in step.stage.exports:
            src = artifacts[step.stage.name].file(rel)
            if not src.exists():
                continue
            target = out_dir / dest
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
    """<workdir>/out/run.json: the effective configuration and every stage key used."""
    doc = {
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


def effective_config(steps: list[PlannedStage], method: str | None) -> dict:
    return {"method": method, "params": {s.stage.name: params_dict(s.params) for s in steps}}

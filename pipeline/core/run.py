"""One capture through the DAG: what `ibr run`, `ibr compare` and `ibr batch` call.

photos -> plan (every parameter validated, every key computed) -> workdir lock -> execute
(cached or computed, stage by stage) -> out/run.json and the stages' exports.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from .cache import Artifact, Cache, WorkdirLock
from .dag import StageRecord, effective_config, execute, export_outputs, plan, validate_config, write_run_json
from .errors import InputError
from .memory import keep_freed_memory
from .params import Params, build_params, param
from .registry import EVAL_STAGE, FINAL_STAGE, FIT_STAGE, get_method, methods, stages
from .workdir import check_workdir


@dataclass(frozen=True)
class RunParams(Params):
    """The `[run]` table of a configuration."""

    method: str = param("gs", "the image-based-rendering method (`ibr methods` lists them)")


def run_params(cfg: dict) -> RunParams:
    return build_params("run", RunParams, cfg.get("run", {}))


def targets_for(until: str | None, with_eval: bool) -> list[str]:
    """The stages a run ends with: `until` (a stage, or a method for its proxy stage), else
    the training views' fit and the video; plus evaluate with `with_eval`."""
    if until:
        all_stages, all_methods = stages(), methods()
        if until not in all_stages and until not in all_methods:
            raise InputError(f"--until {until!r}: no such stage; stages: {', '.join(all_stages)}")
        targets = [all_methods[until].proxy.name if until in all_methods else until]
    else:
        targets = [FIT_STAGE, FINAL_STAGE]
    if with_eval:
        targets.append(EVAL_STAGE)
    return targets


def run_pipeline(
    photos: Path,
    workdir: Path,
    cfg: dict,
    until: str | None = None,
    with_eval: bool = False,
    wait_lock: float = 0.0,
    show_progress: bool = True,
    verify: bool = False,
) -> tuple[list[StageRecord], dict[str, Artifact]]:
    """Plan and run one capture. Returns the stage records and the artifacts by stage.
    verify: re-hash every cached file before it is used (sizes are always checked)."""
    keep_freed_memory()
    method = get_method(run_params(cfg).method)
    all_stages = stages()
    validate_config(all_stages, cfg)
    workdir = check_workdir(workdir, photos)
    steps = plan(all_stages, targets_for(until, with_eval), cfg, photos, method)
    cache = Cache(workdir)
    with WorkdirLock(workdir, wait_lock):
        records, artifacts = execute(steps, cache, photos, method, show_progress, verify)
        out = workdir / "out"
        config = {"photos": str(photos), "method": method.name, "proxy_stage": method.proxy.name, **effective_config(steps, method)}
        write_run_json(out / method.name, config, records)
        write_run_json(out, config, records)
        export_outputs(steps, artifacts, out, method)
        latest_outputs(out, method.name)
    return records, artifacts


LATEST = ("flythrough.mp4", "metrics.json")


def latest_outputs(out: Path, method: str) -> None:
    """out/flythrough.mp4 and out/metrics.json: copies of the last run's method's."""
    import shutil

    for name in LATEST:
        src = out / method / name
        if src.is_file():
            tmp = out / f".{name}.part"
            try:
                shutil.copyfile(src, tmp)
                tmp.replace(out / name)
            except OSError as e:
                raise InputError(f"cannot write {out / name}: {e.strerror or e}; the cache is intact") from None

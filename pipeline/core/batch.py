"""`ibr batch`: many captures, each through the same DAG as `ibr run`, in its own workdir.

A batch file (TOML, see workflows/batch.toml)::

    [defaults]                 # applies to every job unless the job overrides it
    methods = ["gs"]           # default: the default method (ibr params run)
    preset = "default"
    eval = true
    workdir_root = "ibr-batch" # job workdirs: <workdir_root>/<job name>
    set = { "path.duration" = 4 }

    [[jobs]]
    name = "kitchen"
    photos = "captures/kitchen"
    methods = ["planar", "gs"]
    set = { "path.kind" = "orbit" }

Relative paths are relative to the batch file. Jobs run on a local process pool, or on a
Dask cluster (`--scheduler tcp://host:8786`, `pip install 'ibr[cluster]'`), one task per
job. A failed job is reported with its error and does not stop the others; the cache makes
a second submission of the same batch compute nothing.
"""

from __future__ import annotations

import json
import os
import time
import tomllib
import traceback
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import asdict, dataclass, field
from pathlib import Path

from .errors import IbrError, InputError
from .registry import methods as known_methods
from .run import RunParams

JOB_KEYS = {"name", "photos", "methods", "preset", "set", "eval", "workdir"}
DEFAULT_KEYS = {"methods", "preset", "set", "eval", "workdir_root"}


@dataclass
class Job:
    name: str
    photos: str
    methods: list[str]
    workdir: str
    preset: str | None = None
    sets: dict = field(default_factory=dict)
    eval: bool = True

    def set_args(self) -> tuple[str, ...]:
        return tuple(f"{k}={json.dumps(v) if isinstance(v, str) else _toml_value(v)}" for k, v in sorted(self.sets.items()))


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    return json.dumps(v)


def load_batch(path: Path) -> list[Job]:
    """Parse and validate a batch file; every problem names the entry it is in."""
    path = Path(path)
    try:
        doc = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(f"batch file {path} does not exist") from None
    except tomllib.TOMLDecodeError as e:
        raise InputError(f"batch file {path}: {e}") from None
    base = path.resolve().parent
    defaults = doc.get("defaults", {})
    if not isinstance(defaults, dict):
        raise InputError(f"batch file {path}: [defaults] must be a table")
    unknown = set(defaults) - DEFAULT_KEYS
    if unknown:
        raise InputError(f"batch file {path}: [defaults] has unknown key {sorted(unknown)[0]!r}; allowed: {', '.join(sorted(DEFAULT_KEYS))}")
    extra = set(doc) - {"defaults", "jobs"}
    if extra:
        raise InputError(f"batch file {path}: unknown top-level entry {sorted(extra)[0]!r} (expected [defaults] and [[jobs]])")
    jobs_doc = doc.get("jobs")
    if not isinstance(jobs_doc, list) or not jobs_doc:
        raise InputError(f"batch file {path}: no [[jobs]] entries")
    root = (base / defaults.get("workdir_root", "ibr-batch")).resolve()
    jobs, names, used_workdirs = [], set(), {}
    for i, entry in enumerate(jobs_doc):
        where = f"batch file {path}: jobs[{i}]"
        if not isinstance(entry, dict):
            raise InputError(f"{where}: must be a table")
        if "name" in entry:
            where += f" ({entry['name']!r})"
        unknown = set(entry) - JOB_KEYS
        if unknown:
            raise InputError(f"{where}: unknown key {sorted(unknown)[0]!r}; allowed: {', '.join(sorted(JOB_KEYS))}")
        if "photos" not in entry or not isinstance(entry["photos"], str):
            raise InputError(f"{where}: 'photos' (a folder path) is missing")
        photos = (base / entry["photos"]).resolve()
        name = entry.get("name", photos.name)
        if not isinstance(name, str) or not name or "/" in name:
            raise InputError(f"{where}: 'name' must be a non-empty string without '/'")
        if name in names:
            raise InputError(f"{where}: job name {name!r} is used twice")
        names.add(name)
        methods = entry.get("methods", defaults.get("methods", [RunParams().method]))
        if isinstance(methods, str):
            methods = [methods]
        if not isinstance(methods, list) or not methods or not all(isinstance(m, str) for m in methods):
            raise InputError(f"{where}: 'methods' must be a list of method names")
        unknown_methods = [m for m in methods if m not in known_methods()]
        if unknown_methods:
            raise InputError(f"{where}: unknown method {unknown_methods[0]!r}; methods: {', '.join(known_methods())}")
        sets = {**defaults.get("set", {}), **entry.get("set", {})}
        for k in sets:
            if "." not in k:
                raise InputError(f"{where}: set key {k!r} must be stage.param")
        workdir = (base / entry["workdir"]).resolve() if "workdir" in entry else root / name
        if root != workdir and root not in workdir.parents:
            raise InputError(f"{where}: workdir {workdir} is outside workdir_root {root}")
        if str(workdir) in used_workdirs:
            raise InputError(f"{where}: workdir {workdir} is also the workdir of job {used_workdirs[str(workdir)]!r}; give each job its own")
        used_workdirs[str(workdir)] = name
        jobs.append(
            Job(name, str(photos), methods, str(workdir), entry.get("preset", defaults.get("preset")), sets, bool(entry.get("eval", defaults.get("eval", True))))
        )
    return jobs


def run_job(job: dict) -> dict:
    """Run one job (all its methods) in this process. Never raises: errors are reported."""
    from .config import build_config
    from .run import run_pipeline

    j = Job(**job)
    t0 = time.perf_counter()
    result = {"name": j.name, "photos": j.photos, "workdir": j.workdir, "methods": {}, "status": "done", "error": None}
    try:
        for m in j.methods:
            cfg = build_config(j.preset, j.set_args(), {("run", "method"): m})
            records, arts = run_pipeline(Path(j.photos), Path(j.workdir), cfg, with_eval=j.eval, wait_lock=600.0, show_progress=False)
            entry = {"computed": [r.stage for r in records if r.computed], "keys": {r.stage: r.key for r in records}}
            video = Path(j.workdir) / "out" / m / "flythrough.mp4"  # each method's outputs are kept in out/<method>/
            if "video" in arts and video.is_file():
                entry["video"] = str(video)
            if "evaluate" in arts:
                entry["metrics"] = arts["evaluate"].data  # {heldout, novel: {psnr, ssim, count} | None}
            result["methods"][m] = entry
        from ..report import write_report

        report = write_report(Path(j.workdir))
        result["report"] = str(report) if report else None
    except IbrError as e:
        result.update(status="failed", error=str(e))
    except Exception as e:  # noqa: BLE001 - reported in the summary
        result.update(status="failed", error=f"{type(e).__name__}: {e}", traceback=traceback.format_exc())
    result["seconds"] = round(time.perf_counter() - t0, 2)
    return result


def default_workers() -> int:
    """One worker per 2 cores and per 6 GiB of memory, at least 1."""
    cores = os.cpu_count() or 1
    try:
        mem_gib = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    except (ValueError, OSError):
        mem_gib = 8.0
    return max(1, min(cores // 2 or 1, int(mem_gib // 6)))


def run_local(jobs: list[Job], workers: int, retry: int = 0, on_done=None) -> list[dict]:
    """Jobs on a local process pool. A worker that dies fails (or retries) its jobs only."""
    import multiprocessing as mp

    pending = {j.name: (j, 0) for j in jobs}
    results: dict[str, dict] = {}
    while pending:
        with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn")) as pool:
            futs = {pool.submit(run_job, asdict(j)): (j, tries) for j, tries in pending.values()}
            for fut in as_completed(futs):
                j, tries = futs[fut]
                try:
                    res = fut.result()
                except BrokenProcessPool:  # a worker died: every job still in the pool lands here
                    res = {"name": j.name, "photos": j.photos, "workdir": j.workdir, "methods": {}, "status": "failed", "error": "worker process died", "seconds": None}
                if res["status"] == "failed" and tries < retry:
                    pending[j.name] = (j, tries + 1)  # resubmitted on a fresh pool
                    continue
                res["attempts"] = tries + 1
                results[j.name] = res
                pending.pop(j.name)
                if on_done:
                    on_done(res)
    return [results[j.name] for j in jobs]


def run_dask(jobs: list[Job], address: str, retry: int = 0, on_done=None) -> list[dict]:
    """One Dask task per job on the scheduler at `address`. Jobs with a method that wants a
    GPU (Method.wants_gpu) ask for a "GPU" resource when some worker offers one
    (`dask worker --resources GPU=1`)."""
    from .registry import methods
    try:
        from distributed import Client, as_completed as dask_completed
    except ImportError:
        raise InputError("--scheduler needs Dask: pip install 'ibr[cluster]'") from None
    try:
        client = Client(address, timeout=20)
    except (OSError, TimeoutError) as e:
        raise InputError(f"cannot reach the Dask scheduler at {address}: {e}") from None
    try:
        workers = client.scheduler_info().get("workers", {}).values()
        has_gpu = any("GPU" in (w.get("resources") or {}) for w in workers)
        futs = {}
        for j in jobs:
            wants_gpu = any(m in methods() and methods()[m].wants_gpu for m in j.methods)
            resources = {"GPU": 1} if has_gpu and wants_gpu else None
            fut = client.submit(run_job, asdict(j), key=f"ibr-job-{j.name}-{time.time_ns()}", pure=False, retries=retry, resources=resources)
            futs[fut] = j
        results = {}
        for fut in dask_completed(list(futs)):
            j = futs[fut]
            try:
                res = fut.result()
            except Exception as e:  # noqa: BLE001 - a killed worker, beyond Dask's retries
                res = {"name": j.name, "photos": j.photos, "workdir": j.workdir, "methods": {}, "status": "failed", "error": f"{type(e).__name__}: {e}", "seconds": None}
            results[j.name] = res
            if on_done:
                on_done(res)
        return [results[j.name] for j in jobs]
    finally:
        client.close()


def write_summary(path: Path, results: list[dict]) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".part")
    tmp.write_text(json.dumps({"jobs": results}, indent=1))
    tmp.replace(path)
    return path

"""The `ibr` command line.

Exit codes: 0 done, 2 bad input or usage, 1 internal error. Every error message names
the stage it came from and the cause.
"""

from __future__ import annotations

import json
import sys
import time
import traceback
from pathlib import Path

import click
from rich.markup import escape
from rich.table import Table

from . import __version__
from .core.cache import Cache, WorkdirLock, folder_size
from .core.config import build_config
from .core.dag import StageRecord
from .core.errors import IbrError, InputError, StageFailed
from .core.progress import console
from .core.run import run_pipeline
from .core.workdir import check_workdir, default_workdir, last_run, resolve_existing


def _fail(e: BaseException, verbose: bool) -> int:
    if isinstance(e, StageFailed):
        cause = e.cause
        if isinstance(cause, IbrError):
            console.print(f"[red]ibr: {e.stage}:[/] {escape(str(cause))}")
        else:
            console.print(f"[red]ibr: internal error in stage {e.stage}:[/] {type(cause).__name__}: {escape(str(cause))}")
            tb = getattr(cause, "ibr_traceback", None)
            if verbose and tb:
                console.print(tb, markup=False)
            elif tb:
                console.print("[dim](run with --verbose for the traceback)[/]")
        return e.exit_code
    if isinstance(e, IbrError):
        console.print(f"[red]ibr:[/] {escape(str(e))}")
        return e.exit_code
    console.print(f"[red]ibr: internal error:[/] {type(e).__name__}: {escape(str(e))}")
    if verbose:
        console.print(traceback.format_exc(), markup=False)
    return 1


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="ibr")
def cli():
    """ibr: a folder of photos -> structure from motion -> an IBR proxy -> a fly-through MP4."""


def _summary_table(records: list[StageRecord]) -> Table:
    t = Table(title="stages", title_justify="left", show_edge=False)
    t.add_column("stage")
    t.add_column("key")
    t.add_column("result")
    t.add_column("seconds", justify="right")
    t.add_column("size", justify="right")
    for r in records:
        t.add_row(r.stage, r.key[:12], "computed" if r.computed else "cached", f"{r.seconds:.2f}", _human(r.size) if r.computed else "")
    return t


def _human(n: int) -> str:
    for unit in ("B", "KB", "MB", "GB"):
        if n < 1024 or unit == "GB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return str(n)


@cli.command()
@click.argument("photos", type=click.Path(path_type=Path))
@click.option("--workdir", "-w", type=click.Path(path_type=Path), help="cache and outputs [default: ./ibr-work/<photo folder name>]")
@click.option("--method", "-m", type=str, help="the method (`ibr methods` lists them)")
@click.option("--config", "-c", "preset", help="a workflows/ preset name (default, fast, quality) or a .toml file")
@click.option("--set", "sets", multiple=True, metavar="STAGE.PARAM=VALUE", help="override one stage parameter (repeatable)")
@click.option("--until", help="stop after this stage (e.g. sfm)")
@click.option("--eval", "with_eval", is_flag=True, help="also score the held-out views (PSNR/SSIM)")
@click.option("--max-size", type=int, help="downscale photos so the longest side is at most this many pixels")
@click.option("--camera-model", help="COLMAP camera model (e.g. PINHOLE, SIMPLE_RADIAL, OPENCV)")
@click.option("--intrinsics", help="known intrinsics fx,fy,cx,cy in pixels, or a K.txt file")
@click.option("--wait-lock", type=float, default=0.0, show_default=True, help="seconds to wait for a workdir locked by another run")
@click.option("--verify", is_flag=True, help="re-hash every cached file before using it (sizes are always checked)")
@click.option("--verbose", "-v", is_flag=True, help="show tracebacks of internal errors")
def run(photos, workdir, method, preset, sets, until, with_eval, max_size, camera_model, intrinsics, wait_lock, verify, verbose):
    """Run the pipeline on PHOTOS: a folder of photos, a video, or a COLMAP project (images/ and sparse/0/)."""
    t0 = time.perf_counter()
    try:
        if not photos.exists():
            raise InputError(f"photo folder {photos} does not exist")
        workdir = workdir or default_workdir(photos)
        flags = {
            ("run", "method"): method,
            ("ingest", "max_size"): max_size,
            ("sfm", "camera_model"): camera_model,
            ("sfm", "intrinsics"): str(Path(intrinsics).resolve()) if intrinsics and Path(intrinsics).is_file() else intrinsics,
        }
        cfg = build_config(preset, sets, flags)
        records, artifacts = run_pipeline(photos, workdir, cfg, until, with_eval, wait_lock, verify=verify)
        if "video" in artifacts or "evaluate" in artifacts:
            from .report import write_report

            write_report(workdir)
    except Exception as e:  # noqa: BLE001 - turned into an exit code
        sys.exit(_fail(e, verbose))
    console.print(_summary_table(records))
    n = sum(r.computed for r in records)
    console.print(f"{n} of {len(records)} stages computed in {time.perf_counter() - t0:.1f} s; workdir {workdir}")
    _print_outputs(workdir, artifacts)


def _metrics_table(metrics: dict) -> Table:
    t = Table(title=f"{metrics.get('method')}: view quality", title_justify="left", show_edge=False)
    for col in ("views", "count", "PSNR (dB)", "SSIM"):
        t.add_column(col)
    for kind in ("heldout", "novel"):
        m = metrics.get(kind)
        if m:
            t.add_row(kind, str(m["count"]), f"{m['psnr']:.2f}", f"{m['ssim']:.4f}")
    return t


def _print_outputs(workdir: Path, artifacts: dict) -> None:
    if "evaluate" in artifacts:
        console.print(_metrics_table(json.loads(artifacts["evaluate"].file("metrics.json").read_text())))
    out = workdir / "out"
    for name in ("flythrough.mp4", "metrics.json", "report.html"):
        if (out / name).is_file() and (name == "report.html" or "video" in artifacts or "evaluate" in artifacts):
            console.print(f"[green]{name}:[/] {out / name}")
    if "sfm" in artifacts:
        console.print(f"[green]sfm model:[/] {artifacts['sfm'].file('sparse/0')} (copy in {out / 'sparse' / '0'})")


@cli.command()
@click.argument("photos", type=click.Path(path_type=Path))
@click.option("--methods", required=True, help="comma-separated methods, e.g. planar,mesh,ldi,gs")
@click.option("--workdir", "-w", type=click.Path(path_type=Path), help="[default: ./ibr-work/<photo folder name>]")
@click.option("--config", "-c", "preset", help="a workflows/ preset or a .toml file")
@click.option("--set", "sets", multiple=True, metavar="STAGE.PARAM=VALUE")
@click.option("--wait-lock", type=float, default=0.0)
@click.option("--verbose", "-v", is_flag=True)
def compare(photos, methods, workdir, preset, sets, wait_lock, verbose):
    """Run several methods on one capture (shared stages once): a metrics table and a side-by-side MP4."""
    from .core.compare import side_by_side, write_table
    from .report import write_compare, write_report
    from .stages.path import load_path

    try:
        if not photos.exists():
            raise InputError(f"photo folder {photos} does not exist")
        names = [m.strip() for m in methods.split(",") if m.strip()]
        if not names:
            raise InputError("--methods: name at least one method")
        workdir = check_workdir(workdir or default_workdir(photos), photos)
        rows, videos, fps = [], [], 30.0
        for m in names:
            t0 = time.perf_counter()
            cfg = build_config(preset, sets, {("run", "method"): m})
            records, arts = run_pipeline(photos, workdir, cfg, with_eval=True, wait_lock=wait_lock)
            metrics = json.loads(arts["evaluate"].file("metrics.json").read_text())
            rows.append({"method": m, "heldout": metrics["heldout"], "novel": metrics["novel"], "seconds": time.perf_counter() - t0,
                         "computed": [r.stage for r in records if r.computed]})
            videos.append((m, arts["video"].file("flythrough.mp4")))
            fps = load_path(arts["path"])[1]["fps"]
        out = workdir / "out"
        md, js = write_table(out, rows)
        mp4 = out / "compare.mp4"
        side_by_side(videos, mp4, fps)
        write_report(workdir)
        page = write_compare(workdir, names, mp4)
    except Exception as e:  # noqa: BLE001
        sys.exit(_fail(e, verbose))
    console.print(md.read_text(), markup=False)
    console.print(f"[green]table:[/] {md} and {js}\n[green]side by side:[/] {mp4}\n[green]page:[/] {page}")


@cli.command()
@click.argument("workdir", type=click.Path(path_type=Path))
@click.option("--json", "as_json", is_flag=True, help="machine-readable output")
def status(workdir, as_json):
    """Show the stages of the last run in WORKDIR (or a photo folder's default workdir)."""
    try:
        wd = resolve_existing(workdir)
        cache = Cache(wd)
        run_doc = last_run(wd) or {"stages": []}
        rows = []
        listed = set()
        for s in run_doc["stages"]:
            state, detail = cache.verify(s["stage"], s["key"], deep=True)
            path = cache.path(s["stage"], s["key"])
            meta = {}
            if state != "missing":
                try:
                    meta = json.loads((path / "artifact.json").read_text())
                except (OSError, json.JSONDecodeError):
                    pass
            rows.append(
                {
                    "stage": s["stage"],
                    "key": s["key"],
                    "cached": state == "ok",
                    "state": state,
                    "detail": detail,
                    "size": folder_size(path) if path.exists() else 0,
                    "seconds": meta.get("seconds"),
                }
            )
            listed.add((s["stage"], s["key"]))
        others = [a for a in cache.entries() if (a.stage, a.key) not in listed]
    except Exception as e:  # noqa: BLE001
        sys.exit(_fail(e, False))
    if as_json:
        click.echo(json.dumps({"workdir": str(wd), "stages": rows, "other_artifacts": len(others)}, indent=2))
        return
    t = Table(title=f"{wd}", title_justify="left", show_edge=False)
    for col in ("stage", "key", "state", "seconds", "size"):
        t.add_column(col)
    for r in rows:
        state = r["state"] if r["state"] != "corrupt" else f"[red]corrupt: {r['detail']}[/]"
        t.add_row(r["stage"], r["key"][:12], state, "" if r["seconds"] is None else f"{r['seconds']:.2f}", _human(r["size"]))
    console.print(t)
    if others:
        console.print(f"{len(others)} other artifact(s) in the cache (earlier parameters); `ibr clean` removes them")


@cli.command()
@click.argument("workdir", type=click.Path(path_type=Path))
@click.option("--stage", help="remove only this stage's artifacts")
def clean(workdir, stage):
    """Delete cached artifacts in WORKDIR (all, or one stage's)."""
    try:
        wd = resolve_existing(workdir)
        with WorkdirLock(wd):
            n = Cache(wd).remove(stage)
    except Exception as e:  # noqa: BLE001
        sys.exit(_fail(e, False))
    console.print(f"removed {n} artifact(s) from {wd / 'cache'}" + (f" (stage {stage})" if stage else ""))


@cli.command()
@click.argument("out", type=click.Path(path_type=Path))
@click.option("--views", type=int, default=32, show_default=True)
@click.option("--novel", type=int, default=8, show_default=True, help="novel test views off the capture path")
@click.option("--size", default="480x360", show_default=True, help="WxH")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--scene", type=click.Choice(["room", "object"]), default="room", show_default=True,
              help="room: objects before three walls; object: a printed box on white, all round at two heights")
@click.option("--path", "camera_path", type=click.Choice(["arc", "random", "forward"]), default="arc", show_default=True,
              help="room cameras: an arc in capture order, random unordered viewpoints, or a forward-facing grid")
@click.option("--alpha", is_flag=True, help="object scene: the photos as RGBA cut-outs of the box (masks)")
def sample(out, views, novel, size, seed, scene, camera_path, alpha):
    """Write a synthetic capture (photos, true cameras, depth, novel views) to OUT."""
    from sample_data_gen import generate, generate_object
    from sample_data_gen.scene import parse_size

    try:
        w, h = parse_size(size)
    except ValueError as e:
        raise click.BadParameter(str(e), param_hint="--size")
    if alpha and scene != "object":
        raise click.BadParameter("cut-outs are made of the object scene only (--scene object)", param_hint="--alpha")
    t0 = time.perf_counter()
    if scene == "object":
        generate_object(out, views=views, novel=novel, width=w, height=h, seed=seed, alpha=alpha)
    else:
        generate(out, views=views, novel=novel, width=w, height=h, seed=seed, path=camera_path)
    console.print(f"sample capture: {views} views + {novel} novel views at {w}x{h} in {out} ({time.perf_counter() - t0:.1f} s)")


def _model_dir(path: Path) -> Path:
    """A COLMAP model folder, or the sfm model of a workdir's last run."""
    if (path / "cameras.bin").is_file() or (path / "cameras.txt").is_file():
        return path
    if (path / "sparse" / "0" / "cameras.bin").is_file():
        return path / "sparse" / "0"
    wd = resolve_existing(path)
    doc = last_run(wd) or {"stages": []}
    for s in doc["stages"]:
        if s["stage"] == "sfm":
            return Cache(wd).path("sfm", s["key"]) / "sparse" / "0"
    raise InputError(f"{path}: no sfm model (not a COLMAP model folder, nor a workdir whose last run reached sfm)")


@cli.command("eval-poses")
@click.argument("model", type=click.Path(path_type=Path))
@click.argument("gt", type=click.Path(path_type=Path))
@click.option("--json", "as_json", is_flag=True)
def eval_poses_cmd(model, gt, as_json):
    """Pose errors of a workdir's (or a model folder's) cameras against GT cameras JSON."""
    from .io.colmap import model_cameras
    from .eval.poses import load_gt_cameras, pose_errors

    try:
        res = pose_errors(model_cameras(_model_dir(model)), load_gt_cameras(gt))
    except Exception as e:  # noqa: BLE001
        sys.exit(_fail(e, False))
    if as_json:
        click.echo(json.dumps(res, indent=2))
        return
    for k in ("registered", "total", "median_rotation_deg", "max_rotation_deg", "median_relative_rotation_deg", "median_center_error", "median_center_error_rel"):
        v = res[k]
        click.echo(f"{k:26s} {v:.6g}" if isinstance(v, float) else f"{k:26s} {v}")


@cli.command()
@click.argument("batch_file", type=click.Path(path_type=Path))
@click.option("--workers", "-j", type=int, help="local pool size [default: from cores and memory]")
@click.option("--scheduler", help="a running Dask scheduler, e.g. tcp://host:8786 (one task per job)")
@click.option("--retry", type=int, default=0, show_default=True, help="retry a failed job this many times")
def batch(batch_file, workers, scheduler, retry):
    """Run every job of a batch file (see workflows/batch.toml): a summary table and batch.json."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from .core.batch import default_workers, load_batch, run_dask, run_local, write_summary

    try:
        jobs = load_batch(batch_file)
        if workers is not None and workers < 1:
            raise InputError("--workers must be >= 1")
        if retry < 0:
            raise InputError("--retry must be >= 0")
        with Progress(TextColumn("batch"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), console=console, transient=True) as prog:
            task = prog.add_task("jobs", total=len(jobs))

            def done(res):
                prog.advance(task)
                mark = "[green]done[/]" if res["status"] == "done" else f"[red]failed:[/] {res['error']}"
                console.print(f"{res['name']}: {mark}")

            if scheduler:
                results = run_dask(jobs, scheduler, retry, done)
            else:
                results = run_local(jobs, workers or default_workers(), retry, done)
        summary = write_summary(Path(jobs[0].workdir).parent / "batch.json", results)
    except Exception as e:  # noqa: BLE001
        sys.exit(_fail(e, False))
    t = Table(title="batch", title_justify="left", show_edge=False)
    for col in ("job", "status", "seconds", "computed", "held-out PSNR", "output / error"):
        t.add_column(col)
    for r in results:
        methods = r.get("methods", {})
        computed = sum(len(m["computed"]) for m in methods.values())
        psnr = ", ".join(f"{k} {m['metrics']['heldout']['psnr']:.2f}" for k, m in methods.items() if m.get("metrics") and m["metrics"]["heldout"])
        out = ", ".join(m.get("video", "") for m in methods.values()) if r["status"] == "done" else r["error"]
        t.add_row(r["name"], r["status"], "" if r.get("seconds") is None else f"{r['seconds']:.1f}", str(computed), psnr, out)
    console.print(t)
    console.print(f"summary: {summary}")
    if any(r["status"] != "done" for r in results):
        sys.exit(1)


@cli.command("eval-depth")
@click.argument("workdir", type=click.Path(path_type=Path))
@click.argument("gt_depth_dir", type=click.Path(path_type=Path))
@click.option("--gt-cameras", type=click.Path(path_type=Path), help="[default: GT_DEPTH_DIR/../ground_truth_cameras.json]")
@click.option("--json", "as_json", is_flag=True)
def eval_depth_cmd(workdir, gt_depth_dir, gt_cameras, as_json):
    """Depth accuracy of a workdir's depth stage against true depth maps (<stem>.npy, metres)."""
    from .eval.depth import depth_errors
    from .eval.poses import load_gt_cameras
    from .stages.depth import read_depth

    try:
        wd = resolve_existing(workdir)
        doc = last_run(wd) or {"stages": []}
        key = next((s["key"] for s in doc["stages"] if s["stage"] == "depth"), None)
        if key is None:
            raise InputError(f"{wd}: the last run has no depth stage (run with --until depth or a mesh/ldi method)")
        dmaps = read_depth(Cache(wd).load("depth", key))
        cams, depths = dmaps.cameras, dmaps.depths
        gt = load_gt_cameras(gt_cameras or Path(gt_depth_dir).parent / "ground_truth_cameras.json")
        res = depth_errors(cams, depths, gt, gt_depth_dir)
    except Exception as e:  # noqa: BLE001
        sys.exit(_fail(e, False))
    if as_json:
        click.echo(json.dumps(res, indent=2))
        return
    for k in ("accuracy_1pct", "completeness", "median_rel_error", "views"):
        click.echo(f"{k:18s} {res[k]:.4g}" if isinstance(res[k], float) else f"{k:18s} {res[k]}")


@cli.command()
@click.argument("workdir", type=click.Path(path_type=Path))
def report(workdir):
    """(Re)write WORKDIR/out/report.html from the artifacts of its runs; computes nothing."""
    from .report import write_report

    try:
        wd = resolve_existing(workdir)
        page = write_report(wd)
        if page is None:
            raise InputError(f"{wd}: no method has run here (out/<method>/run.json); run `ibr run` first")
    except Exception as e:  # noqa: BLE001
        sys.exit(_fail(e, False))
    console.print(f"[green]report:[/] {page}")


@cli.command()
@click.argument("workdir", type=click.Path(path_type=Path))
@click.option("--port", type=int, default=8080, show_default=True, help="0: any free port")
@click.option("--host", default="127.0.0.1", show_default=True)
def view(workdir, port, host):
    """Serve a 3D viewer of WORKDIR's last run (cameras, points, proxy, path) with a camera-path editor."""
    try:
        wd = resolve_existing(workdir)
        from .viewer.server import Viewer

        viewer = Viewer(wd, port=port, host=host)
    except Exception as e:  # noqa: BLE001
        sys.exit(_fail(e, False))
    console.print(f"[green]viewer:[/] {viewer.url} ({viewer.shown['cameras']} cameras, proxy: {viewer.shown['proxy'] or 'none'}); Ctrl-C stops it")
    try:
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        viewer.stop()


@cli.command("methods")
def methods_cmd():
    """List the methods: name, the stages a run of it computes, and what it is."""
    from .core.dag import resolve_order
    from .core.registry import methods, stages
    from .core.run import targets_for

    t = Table(title="methods (ibr run PHOTOS --method NAME)", title_justify="left", show_edge=False)
    for col in ("method", "stages", "what it is"):
        t.add_column(col)
    all_stages = stages()
    for m in methods().values():
        order = resolve_order(all_stages, targets_for(None, False), m)
        t.add_row(m.name, " -> ".join(order), m.help + (" [GPU]" if m.wants_gpu else ""))
    console.print(t)


@cli.command("params")
@click.argument("stage", required=False)
@click.option("--toml", "as_toml", is_flag=True, help="print every default as TOML (workflows/default.toml)")
def params_cmd(stage, as_toml):
    """Describe the parameters of STAGE (or of every stage): name, type, default, meaning."""
    from .core.params import describe, toml_value
    from .core.registry import default_toml, dependency_order, stages
    from .core.run import RunParams

    if as_toml:
        click.echo(default_toml(), nl=False)
        return
    all_stages = stages()
    declared = {"run": RunParams, **{n: all_stages[n].params for n in dependency_order(all_stages)}}
    if stage is not None and stage not in declared:
        console.print(f"[red]ibr:[/] unknown stage {stage!r}; stages: {', '.join(declared)}")
        sys.exit(2)
    import textwrap

    for name in [stage] if stage else list(declared):
        summary = all_stages[name].summary if name in all_stages else "the run itself"
        click.echo(f"[{name}] {summary}")
        for info in describe(declared[name]):
            click.echo(f"  {name}.{info.name} = {toml_value(info.default)}  ({info.type})")
            click.echo(textwrap.fill(info.help, 88, initial_indent="      ", subsequent_indent="      "))
        click.echo()


def _interrupted(e: BaseException | None) -> int:
    """The one line for an interrupted run; returns the exit status (128 + the signal)."""
    signum = getattr(e, "signum", 2)
    stage = getattr(e, "stage", None)
    name = "SIGTERM" if signum == 15 else "Ctrl-C"
    where = f" during stage {stage}; nothing of it was published" if stage else ""
    console.print(
        f"[red]ibr: interrupted by {name}{where}.[/] The workdir is unlocked; run the same command again to resume "
        "(finished stages are reused, Gaussian training goes on from its last checkpoint)."
    )
    return 128 + signum


def main() -> None:
    import pycolmap  # noqa: F401 - imported first: it installs a SIGTERM handler that signals.install() replaces

    from .core import signals

    signals.install()
    try:
        rv = cli.main(standalone_mode=False)
    except click.exceptions.Abort as e:  # click turns KeyboardInterrupt into Abort
        sys.exit(_interrupted(e.__cause__))
    except KeyboardInterrupt as e:
        sys.exit(_interrupted(e))
    except click.ClickException as e:
        e.show()
        sys.exit(e.exit_code)
    except click.exceptions.Exit as e:
        sys.exit(e.exit_code)
    sys.exit(rv if isinstance(rv, int) else 0)


if __name__ == "__main__":
    main()

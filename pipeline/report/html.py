"""The HTML report of a workdir (`out/report.html`) and the comparison page of several
methods (`out/compare.html`): one self-contained page each, its images and videos in the
method folders beside it, so it opens from disk with no network.

A method's section: the fly-through video, the view-quality table (held-out and novel
views, per view and mean), each held-out view as photo | render | error, the training
views' fit, for Gaussians the loss and count over the iterations, the stage table and the
effective configuration. The page starts with the cameras, the sparse points and the
fly-through seen from above and from the side, and a table of every method.
"""

from __future__ import annotations

import json
import time
from html import escape
from pathlib import Path

import cv2
import numpy as np

from .data import CameraMap, MethodRun, camera_map, method_runs
from .svg import Frame, line_chart

CSS = """
body { font-family: system-ui, sans-serif; margin: 24px; color: #222; max-width: 1280px; }
h1 { font-size: 22px; } h2 { font-size: 18px; margin-top: 32px; border-bottom: 1px solid #ddd; }
h3 { font-size: 15px; margin-top: 20px; }
table { border-collapse: collapse; font-size: 13px; margin: 8px 0; }
td, th { border: 1px solid #ddd; padding: 3px 8px; text-align: right; }
th { background: #f4f4f4; } td.l, th.l { text-align: left; }
.row { display: flex; gap: 12px; flex-wrap: wrap; align-items: flex-start; }
.row figure { margin: 0; } figcaption { font-size: 12px; color: #555; }
img.view { max-width: 400px; height: auto; border: 1px solid #ccc; }
video { max-width: 100%; border: 1px solid #ccc; background: #000; }
pre { background: #f8f8f8; padding: 8px; font-size: 12px; overflow: auto; max-height: 400px; }
.warn { color: #a05000; }
.note { color: #555; }
"""

# Records whether each video can play and any script error, for the browser test.
SCRIPT = """
window.ibrErrors = [];
window.addEventListener('error', e => { window.ibrErrors.push(String(e.message)); document.body.dataset.errors = window.ibrErrors.length; });
for (const v of document.querySelectorAll('video')) {
  v.addEventListener('canplay', () => { v.dataset.state = 'canplay'; });
  v.addEventListener('error', () => { v.dataset.state = 'error ' + (v.error ? v.error.code : ''); });
}
"""

COLORS = {"points": "#9a9a9a", "train": "#1f77b4", "test": "#d62728", "path": "#2ca02c"}


def _human(n: int | None) -> str:
    if n is None:
        return "gone"
    for unit in ("B", "KB", "MB", "GB"):
        if n < 1024 or unit == "GB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return str(n)


def camera_figures(cmap: CameraMap) -> tuple[str, str]:
    """Top (x, y) and side (x, z) views of the cameras, points and path."""
    out = []
    for axes, title, ylab in (((0, 1), "cameras and path from above", "y"), ((0, 2), "cameras and path from the side", "z (up)")):
        a, b = axes
        # the frame holds the cameras, the path and the bulk of the points (not far outliers)
        bulk = cmap.points[:, [a, b]]
        if len(bulk) > 20:
            lo, hi = np.percentile(bulk, 5, axis=0), np.percentile(bulk, 95, axis=0)
            bulk = np.array([lo, hi])
        f = Frame.around(np.concatenate([cmap.train[:, [a, b]], cmap.test[:, [a, b]], cmap.path[:, [a, b]], bulk]), 520, 400)
        f.axes("x (scene radius = 1)", ylab)
        inside = np.all((cmap.points[:, [a, b]] >= f.lo) & (cmap.points[:, [a, b]] <= f.hi), axis=1)
        f.points(cmap.points[inside][:, [a, b]], COLORS["points"], 1.0, 0.5)
        for cams, dirs, key in ((cmap.train, cmap.train_dirs, "train"), (cmap.test, cmap.test_dirs, "test")):
            if len(cams):
                f.arrows(cams[:, [a, b]], cams[:, [a, b]] + 0.12 * dirs[:, [a, b]], COLORS[key], 1.2)
                f.points(cams[:, [a, b]], COLORS[key], 2.6, 0.9)
        if len(cmap.path):
            f.polyline(cmap.path[:, [a, b]], COLORS["path"], 2.0)
            f.points(cmap.path[:1, [a, b]], COLORS["path"], 4.0, 1.0)
            f.label(cmap.path[:1, [a, b]], "start", COLORS["path"])
        f.legend([(COLORS["train"], "training views"), (COLORS["test"], "held-out views"), (COLORS["path"], "fly-through"), (COLORS["points"], "sparse points")])
        out.append(f.svg(title))
    return out[0], out[1]


def _heat(err: np.ndarray) -> np.ndarray:
    """(H, W) mean absolute error in [0, 1] -> (H, W, 3) BGR turbo, 0.25 at the top."""
    return cv2.applyColorMap(np.clip(err / 0.25 * 255, 0, 255).astype(np.uint8), cv2.COLORMAP_TURBO)


def held_out_triplets(run: MethodRun, files: Path) -> list[dict]:
    """Each held-out view's photo, render and error map as JPEGs in `files`, from the
    evaluate stage's rendered | true pairs."""
    art = run.artifacts.get("evaluate")
    metrics = run.metrics or {}
    rows = {r["name"]: r for r in ((metrics.get("heldout") or {}).get("per_image") or [])}
    if art is None or not art.file("eval").is_dir():
        return []
    files.mkdir(parents=True, exist_ok=True)
    out = []
    for pair_path in sorted(art.file("eval").glob("heldout_*.png")):
        pair = cv2.imread(str(pair_path))
        w = pair.shape[1] // 2
        render, photo = pair[:, :w], pair[:, w:]
        err = np.abs(render.astype(np.float32) - photo.astype(np.float32)).mean(axis=2) / 255.0
        stem = pair_path.stem[len("heldout_"):]
        for tag, img in (("photo", photo), ("render", render), ("error", _heat(err))):
            cv2.imwrite(str(files / f"{stem}_{tag}.jpg"), img, [cv2.IMWRITE_JPEG_QUALITY, 85])
        name = next((n for n in rows if n.rsplit(".", 1)[0] == stem), stem)
        out.append({"stem": stem, "name": name, **{k: rows.get(name, {}).get(k) for k in ("psnr", "ssim")}})
    return out


def _metrics_table(metrics: dict | None) -> str:
    if not metrics:
        return "<p>No evaluation in this run (<code>ibr run ... --eval</code> adds one).</p>"
    html = ['<table><tr><th class="l">views</th><th class="l">view</th><th>PSNR (dB)</th><th>SSIM</th><th>empty share</th></tr>']
    for kind in ("heldout", "novel"):
        m = metrics.get(kind)
        if not m:
            continue
        for r in m["per_image"]:
            html.append(f'<tr><td class="l">{kind}</td><td class="l">{escape(r["name"])}</td><td>{r["psnr"]:.2f}</td><td>{r["ssim"]:.4f}</td><td>{r.get("empty_share", 0):.1%}</td></tr>')
        html.append(f'<tr><th class="l">{kind}</th><th class="l">mean of {m["count"]}</th><th>{m["psnr"]:.2f}</th><th>{m["ssim"]:.4f}</th><th></th></tr>')
    html.append("</table>")
    return "".join(html)


def _stage_table(run: MethodRun) -> str:
    html = ['<table><tr><th class="l">stage</th><th class="l">key</th><th class="l">result</th><th>seconds</th><th>size</th></tr>']
    for s in run.stages:
        html.append(
            f'<tr><td class="l">{s["stage"]}</td><td class="l"><code>{s["key"][:12]}</code></td>'
            f'<td class="l">{"computed" if s["computed"] else "cached"}</td><td>{s["seconds"]:.2f}</td><td>{_human(s["size"])}</td></tr>'
        )
    html.append("</table>")
    return "".join(html)


def _fit_section(fit: dict | None) -> str:
    if not fit:
        return ""
    bad = fit.get("suspect") or []
    rows = sorted(fit["views"], key=lambda r: r["psnr"])[:5]
    worst = ", ".join(f'{escape(r["name"])} {r["psnr"]:.1f} dB' for r in rows)
    how = "left out of the blend" if any(r.get("left_out") for r in fit["views"]) else "as trained"
    text = f'<p>Training views rendered {how}: median {fit["median_psnr"]:.1f} dB; the worst: {worst}.</p>'
    if bad:
        text += f'<p class="warn">Suspect poses (far below the median): {", ".join(escape(b) for b in bad)}</p>'
    return "<h3>Fit of the training views</h3>" + text


def _history_section(run: MethodRun) -> str:
    proxy = run.artifacts.get(run.run["config"].get("proxy_stage", "gaussians"))
    if proxy is None or not proxy.file("history.json").is_file():
        return ""
    h = json.loads(proxy.file("history.json").read_text())
    if not h["iteration"]:
        return ""
    loss = line_chart(h["iteration"], [("loss", "#1f77b4", h["loss"])], 520, 260, "iteration", "training loss", "training loss")
    count = line_chart(h["iteration"], [("Gaussians", "#ff7f0e", h["count"])], 520, 260, "iteration", "Gaussians", "Gaussian count")
    return f'<h3>Training</h3><div class="row">{loss}{count}</div>'


def method_section(run: MethodRun, out: Path) -> str:
    """The HTML of one method; its image files go to out/<method>/report_files/."""
    rel = run.out_dir.relative_to(out).as_posix()
    parts = [f'<h2 id="{escape(run.method)}">{escape(run.method)}</h2>']
    video = run.out_dir / "flythrough.mp4"
    if video.is_file():
        parts.append(f'<video controls preload="auto" src="{rel}/flythrough.mp4" type="video/mp4"></video>')
    parts.append("<h3>View quality</h3>" + _metrics_table(run.metrics))
    triplets = held_out_triplets(run, run.out_dir / "report_files")
    if triplets:
        parts.append("<h3>Held-out views: photo | render | error (mean absolute, 0.25 at the top)</h3>")
        for t in triplets:
            score = f' {t["psnr"]:.2f} dB' if t["psnr"] is not None else ""
            figs = "".join(
                f'<figure><img class="view" src="{rel}/report_files/{t["stem"]}_{tag}.jpg" alt="{tag} {escape(t["name"])}"><figcaption>{tag}</figcaption></figure>'
                for tag in ("photo", "render", "error")
            )
            parts.append(f'<p><b>{escape(t["name"])}</b>{score}</p><div class="row">{figs}</div>')
    parts.append(_fit_section(run.fit))
    parts.append(_history_section(run))
    parts.append("<h3>Stages</h3>" + _stage_table(run))
    cfg = json.dumps(run.run["config"], indent=1)
    parts.append(f"<details><summary>Effective configuration</summary><pre>{escape(cfg)}</pre></details>")
    return "\n".join(parts)


def _summary_table(runs: list[MethodRun]) -> str:
    html = ['<table><tr><th class="l">method</th><th>held-out PSNR</th><th>SSIM</th><th>novel PSNR</th><th>SSIM</th><th>stage seconds</th></tr>']
    for r in runs:
        m = r.metrics or {}
        h, n = m.get("heldout") or {}, m.get("novel") or {}
        cell = lambda d, k, f: (f % d[k]) if k in d else "-"  # noqa: E731
        html.append(
            f'<tr><td class="l"><a href="#{escape(r.method)}">{escape(r.method)}</a></td><td>{cell(h, "psnr", "%.2f")}</td><td>{cell(h, "ssim", "%.4f")}</td>'
            f'<td>{cell(n, "psnr", "%.2f")}</td><td>{cell(n, "ssim", "%.4f")}</td><td>{r.seconds:.1f}</td></tr>'
        )
    html.append("</table>")
    return "".join(html)


def _camera_section(run: MethodRun) -> str:
    from ..stages.path import load_path
    from ..stages.sfm import read_sfm
    from ..stages.split import read_split

    arts = run.artifacts
    if not all(k in arts for k in ("sfm", "split", "path")):
        return ""
    sfm = read_sfm(arts["sfm"])
    top, side = camera_figures(camera_map(sfm, read_split(arts["split"]), load_path(arts["path"])[0]))
    return f'<h2>Cameras and fly-through</h2><div class="row">{top}{side}</div>' + _look_alike_note(sfm.report.get("look_alike"))


def _look_alike_note(check: dict | None) -> str:
    """A warning naming the nearby photos that disagree (sfm's look-alike check), if any;
    a note where the stage put photos on the other side and mapped them again."""
    if not check:
        return ""
    moved = sorted({n for r in (check.get("mend") or {}).get("rounds", []) if r.get("kept") for n in r["photos_moved"]})
    mended = (
        f'<p class="note">{len(moved)} photos were put on the other side of a scene that looks alike from several sides '
        f"({escape(', '.join(moved[:8]))}{' ...' if len(moved) > 8 else ''}) and mapped again without the matches across the sides.</p>"
        if moved else ""
    )
    if not check.get("conflicts"):
        return mended
    pairs = ", ".join(f'{escape(c["photos"][0])} / {escape(c["photos"][1])} ({c["disagreement"]:.0%})' for c in check["conflicts"][:8])
    more = " ..." if len(check["conflicts"]) > 8 else ""
    return (
        f'<p class="warn">Suspect poses: {len(check["conflicts"])} pairs of nearby photos look different where the model says they '
        f"see the same surface ({pairs}{more}); the scene may look alike from several sides and some photos be placed on the wrong side.</p>"
    ) + mended


def _page(title: str, body: str) -> str:
    return (
        f'<!doctype html><html lang="en"><head><meta charset="utf-8"><title>{escape(title)}</title>'
        f"<style>{CSS}</style></head><body>{body}<script>{SCRIPT}</script></body></html>"
    )


def _write(path: Path, text: str) -> Path:
    tmp = path.with_name(path.name + ".part")
    tmp.write_text(text)
    tmp.replace(path)
    return path


def write_report(workdir: Path) -> Path | None:
    """Write out/report.html for every method the workdir has run; None when it has none."""
    out = Path(workdir) / "out"
    runs = method_runs(workdir)
    if not runs:
        return None
    latest = max(runs, key=lambda r: r.run.get("finished", 0))
    photos = escape(str(latest.run["config"].get("photos", "")))
    body = [
        f"<h1>ibr report: {photos}</h1>",
        f'<p>Workdir <code>{escape(str(Path(workdir).resolve()))}</code>, written {time.strftime("%Y-%m-%d %H:%M")}. '
        f"Latest run: <b>{escape(latest.method)}</b>.</p>",
        _summary_table(runs),
        _camera_section(latest),
    ]
    body += [method_section(r, out) for r in runs]
    return _write(out / "report.html", _page(f"ibr report: {latest.run['config'].get('photos', '')}", "\n".join(body)))


def write_compare(workdir: Path, methods: list[str], video: Path | None) -> Path:
    """out/compare.html: the table, the side-by-side video, and per held-out view one row
    of every method's render beside the photo."""
    out = Path(workdir) / "out"
    runs = [r for r in method_runs(workdir) if r.method in methods]
    body = ["<h1>ibr compare</h1>", _summary_table(runs)]
    if video is not None and video.is_file():
        body.append(f'<video controls preload="auto" src="{video.relative_to(out).as_posix()}" type="video/mp4"></video>')
    per_method = {r.method: {t["stem"]: t for t in held_out_triplets(r, r.out_dir / "report_files")} for r in runs}
    stems = sorted(set().union(*[set(v) for v in per_method.values()])) if per_method else []
    if stems:
        body.append("<h2>Held-out views</h2>")
    for stem in stems:
        first = next(r for r in runs if stem in per_method[r.method])
        cells = [f'<figure><img class="view" src="{first.out_dir.relative_to(out).as_posix()}/report_files/{stem}_photo.jpg"><figcaption>photo</figcaption></figure>']
        for r in runs:
            t = per_method[r.method].get(stem)
            if t:
                score = f' {t["psnr"]:.2f} dB' if t["psnr"] is not None else ""
                cells.append(f'<figure><img class="view" src="{r.out_dir.relative_to(out).as_posix()}/report_files/{stem}_render.jpg">'
                             f"<figcaption>{escape(r.method)}{score}</figcaption></figure>")
        body.append(f'<h3>{escape(stem)}</h3><div class="row">{"".join(cells)}</div>')
    return _write(out / "compare.html", _page("ibr compare", "\n".join(body)))

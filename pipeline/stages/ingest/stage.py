"""ingest: find the photos (or a video's frames), store them, hash them, read their EXIF.

Inputs (pipeline.stages.ingest.sources): a folder of photos, a folder holding `images/`
(the sample capture's layout, with `novel/` and `ground_truth_cameras.json` for
evaluation), a COLMAP project (`images/` + `sparse/0/`), or a video. Photos are stored as
their original bytes where nothing needs converting (photos.py); a video's frames are the
sharpest of evenly spaced windows (video.py), named in capture order. Each photo's focal
length from EXIF (pipeline.io.exif) is recorded for sfm.

Output: `images/<name>`, `manifest.json` (one entry per photo: name, source file, sha256,
sizes, focal_px or null), and when present `colmap_model/`, `ground_truth_cameras.json`,
`novel/images/*.png` + `novel/ground_truth_cameras.json`. Photos with an alpha channel are
stored composited over white and give `masks/<name>.png` (uint8, 255 opaque; then every
photo has one).
"""

from __future__ import annotations

import json
import logging
import shutil
from dataclasses import dataclass
from pathlib import Path

from ...core.cache import Artifact, sha256_file
from ...core.errors import InputError
from ...core.params import Params, param
from ...core.stage import Stage, StageContext
from ...io.exif import read_exif_focal
from .background import detect_background
from .photos import decode_rgb8, plan_storage, store_photo, write_image, write_mask
from .sources import HEIC_SUFFIXES, IMAGE_SUFFIXES, MODEL_FILES, Source, find_source, photo_files
from .video import sharpest_frames

MIN_IMAGES = 3
MASKS = "masks"  # masks/<photo name>.png, COLMAP's naming for feature masks


@dataclass(frozen=True)
class IngestParams(Params):
    max_size: int = param(0, "longest side in pixels after downscaling; 0 keeps the original size", ge=0)
    video_frames: int = param(0, "frames taken from a video, spread evenly in time, each the sharpest of its window; 0: 2.5 per second of video, or one per tenth of the image's width the view moves where that is more, 12 to 150", ge=0)
    jpeg_quality: int = param(95, "quality of the JPEGs written for video frames and for photos that must be converted", ge=50, le=100)


def _heic_available() -> bool:
    try:
        import pillow_heif

        pillow_heif.register_heif_opener()
        return True
    except ImportError:
        return False


def fingerprint(source_path: Path, params: IngestParams, method=None) -> dict:
    """Content of the source that decides the output: names and sha256 of every file."""
    src = find_source(source_path)
    if src.video is not None:
        return {"video": [src.video.name, sha256_file(src.video)]}
    fp = {"images": [[p.name, sha256_file(p)] for p in photo_files(src.images)]}
    if src.colmap_model is not None:
        fp["colmap_model"] = [[p.name, sha256_file(p)] for p in sorted(src.colmap_model.iterdir()) if p.name in MODEL_FILES]
    if src.gt_cameras is not None:
        fp["gt_cameras"] = sha256_file(src.gt_cameras)
    if src.novel is not None:
        fp["novel"] = [[p.name, sha256_file(p)] for p in photo_files(src.novel / "images")]
        fp["novel_cameras"] = sha256_file(src.novel / "ground_truth_cameras.json")
    return fp


def _unique(stem: str, suffix: str, used: set[str]) -> str:
    name, i = f"{stem}{suffix}", 1
    while name in used:
        name, i = f"{stem}_{i}{suffix}", i + 1
    used.add(name)
    return name


def _usable_candidates(ctx: StageContext, src: Source) -> list[Path]:
    """The photo files of the source, HEIC left out (with a warning) where it cannot be read."""
    if src.ignored_videos:
        ctx.warn(
            f"{src.root} holds photos and {len(src.ignored_videos)} video(s) ({', '.join(v.name for v in src.ignored_videos[:3])}); "
            "using the photos (give the video file itself to use the video)"
        )
    candidates = photo_files(src.images)
    if not _heic_available():
        skipped_heic = [c.name for c in candidates if c.suffix.lower() in HEIC_SUFFIXES]
        if skipped_heic:
            ctx.warn(f"skipping {len(skipped_heic)} HEIC file(s) (install pillow-heif to read them): {', '.join(skipped_heic)}")
        candidates = [c for c in candidates if c.suffix.lower() not in HEIC_SUFFIXES]
    if not candidates:
        raise InputError(f"no photos in {src.images} (looked for {', '.join(sorted(IMAGE_SUFFIXES))})")
    return candidates


def _focal_entry(path: Path, width: int, height: int, ignored: list[str]) -> dict:
    focal = read_exif_focal(path, width, height)
    if focal.ignored:
        ignored.append(f"{path.name} ({focal.ignored})")
    return {"focal_px": focal.focal_px, "focal_source": focal.source or None}


def _ingest_photos(ctx: StageContext, src: Source, candidates: list[Path], out_images: Path) -> tuple[list, list, list]:
    """Store each photo once (original bytes where possible). Returns (entries, duplicates,
    unreadable)."""
    p: IngestParams = ctx.params
    seen: dict[str, str] = {}
    # the plan hashed every photo for the key already; hash again only what it did not see
    planned = dict(ctx.fingerprint["images"]) if ctx.fingerprint else {}
    used: set[str] = set()
    # an imported COLMAP model was made from the stored pixels, so leave EXIF alone there
    apply_exif = src.colmap_model is None
    entries, duplicates, unreadable, ignored_focal = [], [], [], []
    for path in ctx.progress.track(candidates, "storing photos"):
        digest = planned.get(path.name) or sha256_file(path)
        if digest in seen:
            duplicates.append([path.name, seen[digest]])
            ctx.warn(f"{path.name} is identical to {seen[digest]}; using it once")
            continue
        try:
            plan = plan_storage(path, apply_exif, p.max_size)
            name = _unique(path.stem, plan.suffix, used)
            stored = store_photo(path, out_images / name, plan, p.max_size, p.jpeg_quality, apply_exif)
        except InputError:
            raise
        except Exception as e:  # noqa: BLE001 - any decoder failure means "unreadable"
            unreadable.append([path.name, str(e)])
            ctx.warn(f"skipping unreadable image {path.name}: {e}")
            continue
        seen[digest] = path.name
        if stored.alpha is not None:
            write_mask(out_images.parent / MASKS / f"{stored.name}.png", stored.alpha)
        entries.append(
            {
                "name": stored.name,
                "source": path.name,
                "sha256": digest,
                "width": stored.width,
                "height": stored.height,
                "source_width": stored.source_width,
                "source_height": stored.source_height,
                "original_bytes": stored.original_bytes,
                **_focal_entry(path, stored.width, stored.height, ignored_focal),
            }
        )
    if ignored_focal:
        ctx.warn(
            f"EXIF focal length ignored for {len(ignored_focal)} photo(s), which start from the default focal length: "
            + "; ".join(ignored_focal[:5]) + (" ..." if len(ignored_focal) > 5 else "")
        )
    masks = out_images.parent / MASKS
    if masks.is_dir():
        _complete_masks(entries, masks)
        ctx.info(f"{sum(e['has_alpha'] for e in entries)} photo(s) with an alpha channel: stored over white, their alpha kept as masks")
    return entries, duplicates, unreadable


def _complete_masks(entries: list[dict], masks: Path) -> None:
    """Every photo gets a mask once one has (opaque ones: all 255), so that every stage can
    rely on one per photo; entries record `mask` and whether the photo had alpha."""
    import numpy as np

    for e in entries:
        f = masks / f"{e['name']}.png"
        e["has_alpha"] = f.is_file()
        if not e["has_alpha"]:
            write_mask(f, np.full((e["height"], e["width"]), 255, np.uint8))
        e["mask"] = f"{MASKS}/{f.name}"


def _ingest_video(ctx: StageContext, video: Path, out_images: Path) -> tuple[list, dict]:
    """The video's frames as JPEGs `frame_<index>.jpg` (capture order). Returns (entries,
    the video's description for the manifest)."""
    from .photos import resize_longest
    from .video import probe

    p: IngestParams = ctx.params
    logging.getLogger("imageio_ffmpeg").setLevel(logging.ERROR)  # its size warning for rotated videos
    meta = probe(video)
    task = ctx.progress.task(f"picking the sharpest frames of {video.name}", None)
    entries = []
    for frame in sharpest_frames(video, p.video_frames, progress=task.advance):
        rgb = resize_longest(frame.rgb, p.max_size)
        name = f"frame_{frame.index:06d}.jpg"
        write_image(out_images / name, rgb, p.jpeg_quality)
        h, w = rgb.shape[:2]
        entries.append({
            "name": name, "source": f"{video.name}#{frame.index}", "sha256": None, "width": int(w), "height": int(h),
            "source_width": int(frame.rgb.shape[1]), "source_height": int(frame.rgb.shape[0]), "original_bytes": False,
            "focal_px": None, "focal_source": None, "time_s": round(frame.time, 4), "sharpness": round(frame.sharpness, 2),
        })
    task.done()
    if len(entries) < MIN_IMAGES:
        raise InputError(f"video {video}: only {len(entries)} usable frame(s); at least {MIN_IMAGES} are needed")
    info = {"file": video.name, "fps": meta.get("fps"), "duration_s": meta.get("duration"), "size": list(meta["size"]), "rotate": meta.get("rotate", 0)}
    return entries, info


def _copy_extras(src: Source, out: Path, manifest: dict) -> None:
    """The imported COLMAP model, the true cameras and the novel views, where present."""
    if src.colmap_model is not None:
        dst = out / "colmap_model"
        dst.mkdir()
        for f in sorted(src.colmap_model.iterdir()):
            if f.name in MODEL_FILES:
                shutil.copyfile(f, dst / f.name)
    if src.gt_cameras is not None:
        shutil.copyfile(src.gt_cameras, out / "ground_truth_cameras.json")
        manifest["ground_truth_cameras"] = "ground_truth_cameras.json"
    if src.novel is not None:
        nov = out / "novel"
        (nov / "images").mkdir(parents=True)
        for f in photo_files(src.novel / "images"):
            write_image(nov / "images" / f"{f.stem}.png", decode_rgb8(f))
        shutil.copyfile(src.novel / "ground_truth_cameras.json", nov / "ground_truth_cameras.json")
        manifest["novel"] = "novel"


def run(ctx: StageContext) -> dict:
    src = find_source(ctx.source)
    out_images = ctx.out / "images"
    out_images.mkdir()
    duplicates, unreadable, video = [], [], None
    if src.video is not None:
        entries, video = _ingest_video(ctx, src.video, out_images)
        kind = "video"
    else:
        entries, duplicates, unreadable = _ingest_photos(ctx, src, _usable_candidates(ctx, src), out_images)
        kind = "colmap" if src.colmap_model is not None else "photos"
    if len(entries) < MIN_IMAGES:
        detail = f"; {len(unreadable)} unreadable" if unreadable else ""
        raise InputError(f"only {len(entries)} usable photo(s) in {src.images}{detail}; at least {MIN_IMAGES} are needed")
    manifest = {
        "source_kind": kind,
        "images": entries,
        "duplicates": duplicates,
        "unreadable": unreadable,
        "sizes": sorted({(e["width"], e["height"]) for e in entries}),
    }
    if video is not None:
        manifest["video"] = video
    bg = detect_background([out_images / e["name"] for e in entries])
    if bg is not None:
        manifest["background"] = {"rgb": list(bg.rgb), "share": bg.share, "plain": bg.plain}
        if bg.plain:
            ctx.info(f"plain background detected along the photos' borders: RGB {tuple(round(v, 2) for v in bg.rgb)}")
    _copy_extras(src, ctx.out, manifest)
    (ctx.out / "manifest.json").write_text(json.dumps(manifest, indent=1))
    with_focal = sum(e["focal_px"] is not None for e in entries)
    ctx.info(
        f"{len(entries)} {'frames' if video else 'photos'}" + (f", {len(duplicates)} duplicate(s)" if duplicates else "")
        + (f", {len(unreadable)} unreadable" if unreadable else "") + (f", {with_focal} with an EXIF focal length" if with_focal else "")
    )
    return {"num_images": len(entries), "source_kind": kind}


def space_needed(inputs, params: IngestParams, source: Path | None) -> int:
    """About 1.2 x the input files (photos are kept or re-encoded at about their size)."""
    src = find_source(source)
    files = [src.video] if src.video is not None else photo_files(src.images)
    return int(1.2 * sum(f.stat().st_size for f in files))


STAGE = Stage(
    name="ingest",
    version="4",
    params=IngestParams,
    needs=(),
    run=run,
    summary="find the photos or a video's sharpest frames, store them (original bytes where possible), read EXIF focal lengths, hash",
    fingerprint=fingerprint,
    space=space_needed,
)


@dataclass(frozen=True)
class Photo:
    """One ingested photo: `name` in the artifact's images/, `source` its file name in the
    photo folder (or `<video>#<frame index>`), sizes in pixels (after downscaling, and of
    the original), and its EXIF focal length in pixels of the stored photo (None: none)."""

    name: str
    source: str
    width: int
    height: int
    source_width: int
    source_height: int
    focal_px: float | None = None
    mask: str | None = None


@dataclass(frozen=True)
class Manifest:
    """The typed contents of an ingest artifact. source_kind: "photos", "video" (frames in
    capture order) or "colmap" (a COLMAP project whose model sfm imports). duplicates,
    unreadable: [file, reason or twin]. background: the plain background colour (RGB in
    [0, 1]) detected along the photos' borders, or None."""

    artifact: Artifact
    source_kind: str
    photos: list[Photo]
    duplicates: list
    unreadable: list
    sizes: list[tuple[int, int]]
    has_ground_truth: bool
    has_novel: bool
    background: tuple[float, float, float] | None = None

    def image_path(self, name: str) -> Path:
        return self.artifact.file(f"images/{name}")

    @property
    def masks_dir(self) -> Path | None:
        """masks/ (`<photo name>.png` for every photo) when photos had alpha, else None."""
        return self.artifact.file(MASKS) if any(ph.mask for ph in self.photos) else None

    @property
    def images_dir(self) -> Path:
        return self.artifact.file("images")

    @property
    def colmap_model(self) -> Path | None:
        """The imported COLMAP model folder, for source_kind "colmap"."""
        return self.artifact.file("colmap_model") if self.source_kind == "colmap" else None

    @property
    def ground_truth_cameras(self) -> Path | None:
        """The capture's true cameras JSON (sample captures, benchmarks), if it had one."""
        return self.artifact.file("ground_truth_cameras.json") if self.has_ground_truth else None

    def novel_views(self) -> list[tuple[str, Path]]:
        """(name in the true-cameras JSON, image path) of the capture's novel test views."""
        if not self.has_novel:
            return []
        names = json.loads(self.artifact.file("novel/ground_truth_cameras.json").read_text())
        return [(n, self.artifact.file(f"novel/images/{n.rsplit('.', 1)[0]}.png")) for n in names]

    @property
    def novel_cameras(self) -> Path | None:
        return self.artifact.file("novel/ground_truth_cameras.json") if self.has_novel else None


def read_manifest(artifact: Artifact) -> Manifest:
    doc = json.loads(artifact.file("manifest.json").read_text())
    return Manifest(
        artifact=artifact,
        source_kind=doc["source_kind"],
        photos=[
            Photo(e["name"], e["source"], e["width"], e["height"], e["source_width"], e["source_height"], e.get("focal_px"), e.get("mask"))
            for e in doc["images"]
        ],
        duplicates=doc["duplicates"],
        unreadable=doc["unreadable"],
        sizes=[tuple(s) for s in doc["sizes"]],
        has_ground_truth="ground_truth_cameras" in doc,
        has_novel="novel" in doc,
        background=tuple(doc["background"]["rgb"]) if doc.get("background", {}).get("plain") else None,
    )

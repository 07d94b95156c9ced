"""ingest: find the photos, decode them to 8-bit RGB PNGs, content-hash them.

Source folders accepted (`find_source`):
- a folder of photos (jpg, jpeg, png, tif, tiff; heic/heif when pillow-heif is installed),
- a folder holding `images/` (the sample capture's layout; `novel/` and
  `ground_truth_cameras.json` beside it are kept for evaluation),
- a COLMAP project: `images/` plus `sparse/0/` (or `sparse/`); its model is imported by sfm.

Output: `images/<stem>.png`, `manifest.json`, and when present `colmap_model/`,
`ground_truth_cameras.json`, `novel/images/*.png` + `novel/ground_truth_cameras.json`.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from PIL import Image, ImageOps

from ..core.cache import Artifact, sha256_file
from ..core.errors import InputError
from ..core.params import Params, param
from ..core.stage import Stage, StageContext

IMAGE_SUFFIXES = {".jpg", ".jpeg", ".png", ".tif", ".tiff"}
HEIC_SUFFIXES = {".heic", ".heif"}
MODEL_FILES = ("cameras.bin", "images.bin", "points3D.bin", "cameras.txt", "images.txt", "points3D.txt", "rigs.bin", "frames.bin")
MIN_IMAGES = 3


def _heic_available() -> bool:
    try:
        import pillow_heif

        pillow_heif.register_heif_opener()
        return True
    except ImportError:
        return False


@dataclass(frozen=True)
class IngestParams(Params):
    max_size: int = param(0, "longest side in pixels after downscaling; 0 keeps the original size", ge=0)


@dataclass(frozen=True)
class Source:
    root: Path
    images: Path
    colmap_model: Path | None
    gt_cameras: Path | None
    novel: Path | None


def find_source(path: Path) -> Source:
    """Classify a PHOTOS argument. Raises InputError when it is not a readable folder."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"photo folder {path} does not exist")
    if not path.is_dir():
        raise InputError(f"{path} is not a folder of photos")
    images = path
    if (path / "images").is_dir() and not _candidates(path):
        images = path / "images"
    model = None
    for cand in (path / "sparse" / "0", path / "sparse"):
        if (cand / "cameras.bin").is_file() or (cand / "cameras.txt").is_file():
            model = cand
            break
    gt = path / "ground_truth_cameras.json"
    novel = path / "novel"
    return Source(
        path,
        images,
        model,
        gt if gt.is_file() else None,
        novel if (novel / "images").is_dir() and (novel / "ground_truth_cameras.json").is_file() else None,
    )


def _candidates(folder: Path) -> list[Path]:
    suffixes = IMAGE_SUFFIXES | HEIC_SUFFIXES
    return sorted((p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in suffixes), key=lambda p: p.name)


def fingerprint(source_path: Path, params: IngestParams, method=None) -> dict:
    """Content of the source that decides the output: names and sha256 of every file."""
    src = find_source(source_path)
    fp = {"images": [[p.name, sha256_file(p)] for p in _candidates(src.images)]}
    if src.colmap_model is not None:
        fp["colmap_model"] = [[p.name, sha256_file(p)] for p in sorted(src.colmap_model.iterdir()) if p.name in MODEL_FILES]
    if src.gt_cameras is not None:
        fp["gt_cameras"] = sha256_file(src.gt_cameras)
    if src.novel is not None:
        fp["novel"] = [[p.name, sha256_file(p)] for p in _candidates(src.novel / "images")]
        fp["novel_cameras"] = sha256_file(src.novel / "ground_truth_cameras.json")
    return fp


def decode_rgb8(path: Path, apply_exif: bool = True) -> np.ndarray:
    """Decode any supported photo to an (H, W, 3) uint8 RGB array.

    EXIF orientation is applied; 16-bit data is scaled (x / 257), grayscale is
    replicated, alpha is dropped, palettes are expanded. Raises ValueError/OSError
    on unreadable files.
    """
    if path.suffix.lower() in (".png", ".tif", ".tiff"):
        # Pillow truncates 16-bit RGB; OpenCV keeps it. (PNG/TIFF orientation tags are rare.)
        raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED | cv2.IMREAD_IGNORE_ORIENTATION)
        if raw is not None and raw.dtype == np.uint16 and raw.ndim == 3:
            rgb = cv2.cvtColor(raw[..., :3], cv2.COLOR_BGR2RGB)
            return np.round(rgb.astype(np.float32) / 257.0).astype(np.uint8)
    with Image.open(path) as im:
        im.load()
        if apply_exif:
            im = ImageOps.exif_transpose(im)
        if im.mode in ("I;16", "I;16B", "I;16L", "I"):
            a = np.asarray(im, dtype=np.float64)
            peak = 65535.0 if im.mode.startswith("I;16") or a.max() > 255 else 255.0
            g = np.clip(np.round(a * 255.0 / peak), 0, 255).astype(np.uint8)
            return np.repeat(g[..., None], 3, axis=2)
        if im.mode == "F":
            a = np.asarray(im, dtype=np.float64)
            g = np.clip(np.round(a * (255.0 if a.max() <= 1.0 else 1.0)), 0, 255).astype(np.uint8)
            return np.repeat(g[..., None], 3, axis=2)
        if im.mode == "P" and "transparency" in im.info:
            im = im.convert("RGBA")
        if im.mode != "RGB":
            im = im.convert("RGB")
        return np.asarray(im, dtype=np.uint8).copy()


def _resize_longest(img: np.ndarray, max_size: int) -> np.ndarray:
    h, w = img.shape[:2]
    if max_size <= 0 or max(h, w) <= max_size:
        return img
    s = max_size / max(h, w)
    size = (max(1, round(w * s)), max(1, round(h * s)))
    return cv2.resize(img, size, interpolation=cv2.INTER_AREA)


def _write_png(path: Path, rgb: np.ndarray) -> None:
    if not cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 1]):
        raise OSError(f"could not write {path}")


def _unique_name(stem: str, used: set[str]) -> str:
    name, i = f"{stem}.png", 1
    while name in used:
        name, i = f"{stem}_{i}.png", i + 1
    used.add(name)
    return name


def _usable_candidates(ctx: StageContext, folder: Path) -> list[Path]:
    """The photo files of `folder`, HEIC left out (with a warning) where it cannot be read."""
    candidates = _candidates(folder)
    if not _heic_available():
        skipped_heic = [c.name for c in candidates if c.suffix.lower() in HEIC_SUFFIXES]
        if skipped_heic:
            ctx.warn(f"skipping {len(skipped_heic)} HEIC file(s) (install pillow-heif to read them): {', '.join(skipped_heic)}")
        candidates = [c for c in candidates if c.suffix.lower() not in HEIC_SUFFIXES]
    if not candidates:
        raise InputError(f"no photos in {folder} (looked for {', '.join(sorted(IMAGE_SUFFIXES))})")
    return candidates


def _ingest_photos(ctx: StageContext, src: Source, candidates: list[Path], out_images: Path) -> tuple[list, list, list]:
    """Decode, downscale and write each photo once. Returns (entries, duplicates, unreadable)."""
    p: IngestParams = ctx.params
    seen: dict[str, str] = {}
    # the plan hashed every photo for the key already; hash again only what it did not see
    planned = dict(ctx.fingerprint["images"]) if ctx.fingerprint else {}
    used: set[str] = set()
    entries, duplicates, unreadable = [], [], []
    for path in ctx.progress.track(candidates, "decoding photos"):
        digest = planned.get(path.name) or sha256_file(path)
        if digest in seen:
            duplicates.append([path.name, seen[digest]])
            ctx.warn(f"{path.name} is identical to {seen[digest]}; using it once")
            continue
        try:
            # An imported COLMAP model was made from the stored pixels, so leave EXIF alone there.
            rgb = decode_rgb8(path, apply_exif=src.colmap_model is None)
        except Exception as e:  # noqa: BLE001 - any decoder failure means "unreadable"
            unreadable.append([path.name, str(e)])
            ctx.warn(f"skipping unreadable image {path.name}: {e}")
            continue
        seen[digest] = path.name
        h0, w0 = rgb.shape[:2]
        rgb = _resize_longest(rgb, p.max_size)
        name = _unique_name(path.stem, used)
        _write_png(out_images / name, rgb)
        entries.append(
            {
                "name": name,
                "source": path.name,
                "sha256": digest,
                "width": int(rgb.shape[1]),
                "height": int(rgb.shape[0]),
                "source_width": int(w0),
                "source_height": int(h0),
            }
        )
    return entries, duplicates, unreadable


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
        for f in _candidates(src.novel / "images"):
            _write_png(nov / "images" / f"{f.stem}.png", decode_rgb8(f))
        shutil.copyfile(src.novel / "ground_truth_cameras.json", nov / "ground_truth_cameras.json")
        manifest["novel"] = "novel"


def run(ctx: StageContext) -> dict:
    src = find_source(ctx.source)
    candidates = _usable_candidates(ctx, src.images)
    out_images = ctx.out / "images"
    out_images.mkdir()
    entries, duplicates, unreadable = _ingest_photos(ctx, src, candidates, out_images)
    if len(entries) < MIN_IMAGES:
        detail = f"; {len(unreadable)} unreadable" if unreadable else ""
        raise InputError(f"only {len(entries)} usable photo(s) in {src.images}{detail}; at least {MIN_IMAGES} are needed")
    manifest = {
        "source_kind": "colmap" if src.colmap_model is not None else "photos",
        "images": entries,
        "duplicates": duplicates,
        "unreadable": unreadable,
        "sizes": sorted({(e["width"], e["height"]) for e in entries}),
    }
    _copy_extras(src, ctx.out, manifest)
    (ctx.out / "manifest.json").write_text(json.dumps(manifest, indent=1))
    ctx.info(f"{len(entries)} photos" + (f", {len(duplicates)} duplicate(s)" if duplicates else "") + (f", {len(unreadable)} unreadable" if unreadable else ""))
    return {"num_images": len(entries), "source_kind": manifest["source_kind"]}


STAGE = Stage(
    name="ingest",
    version="1",
    params=IngestParams,
    needs=(),
    run=run,
    summary="decode photos to 8-bit RGB PNGs, apply EXIF orientation, hash",
    fingerprint=fingerprint,
)


@dataclass(frozen=True)
class Photo:
    """One ingested photo: `name` in the artifact's images/, `source` its file name in the
    photo folder, sizes in pixels (after downscaling, and of the original)."""

    name: str
    source: str
    sha256: str
    width: int
    height: int
    source_width: int
    source_height: int


@dataclass(frozen=True)
class Manifest:
    """The typed contents of an ingest artifact. source_kind: "photos" or "colmap" (a
    COLMAP project whose model sfm imports). duplicates, unreadable: [file, reason or twin]."""

    artifact: Artifact
    source_kind: str
    photos: list[Photo]
    duplicates: list
    unreadable: list
    sizes: list[tuple[int, int]]
    has_ground_truth: bool
    has_novel: bool

    def image_path(self, name: str) -> Path:
        return self.artifact.file(f"images/{name}")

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
        photos=[Photo(**e) for e in doc["images"]],
        duplicates=doc["duplicates"],
        unreadable=doc["unreadable"],
        sizes=[tuple(s) for s in doc["sizes"]],
        has_ground_truth="ground_truth_cameras" in doc,
        has_novel="novel" in doc,
    )

"""Cut-outs (photos with an alpha channel): stored over white with their masks, SfM
features kept inside them, the masks undistorted with the photos, and the Gaussians
trained on random backgrounds behind them."""

import json

import cv2
import numpy as np
from PIL import Image

from pipeline.core.cache import Cache
from pipeline.core.config import build_config
from pipeline.core.run import run_pipeline

BAND = 60  # px of each photo's left edge made transparent


def _rgba_copy(capture, out):
    """The capture's photos as RGBA PNGs, the left BAND columns transparent (their colour
    kept, as cut-out tools do)."""
    (out / "images").mkdir(parents=True)
    for f in sorted((capture / "images").iterdir()):
        rgb = np.asarray(Image.open(f).convert("RGB"))
        alpha = np.full(rgb.shape[:2], 255, np.uint8)
        alpha[:, :BAND] = 0
        alpha[:, BAND] = 128
        Image.fromarray(np.dstack([rgb, alpha])).save(out / "images" / f.name)
    return out


def test_photos_with_alpha_are_stored_over_white_with_masks(tmp_path):
    photos = tmp_path / "p"
    photos.mkdir()
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (40, 50, 3), dtype=np.uint8)
    alpha = np.full((40, 50), 255, np.uint8)
    alpha[:, :10] = 0
    alpha[:, 10] = 128
    Image.fromarray(np.dstack([rgb, alpha])).save(photos / "a.png")
    for name in ("b.jpg", "c.jpg"):
        Image.fromarray(rng.integers(0, 256, (40, 50, 3), dtype=np.uint8)).save(photos / name, quality=95)
    _, arts = run_pipeline(photos, tmp_path / "w", build_config(None, (), {}), until="ingest", show_progress=False)
    art = arts["ingest"]
    manifest = json.loads(art.file("manifest.json").read_text())
    entries = {e["name"]: e for e in manifest["images"]}
    assert {n: e["has_alpha"] for n, e in entries.items()} == {"a.png": True, "b.jpg": False, "c.jpg": False}
    stored = cv2.cvtColor(cv2.imread(str(art.file("images/a.png"))), cv2.COLOR_BGR2RGB).astype(int)
    assert (stored[:, :10] == 255).all()  # transparent: white
    assert (stored[:, 11:] == rgb[:, 11:]).all()  # opaque: the colour as it was
    half = np.round(rgb[:, 10].astype(float) * 128 / 255 + 255 * 127 / 255)
    assert np.abs(stored[:, 10] - half).max() <= 1  # over white in between
    mask = cv2.imread(str(art.file(entries["a.png"]["mask"])), cv2.IMREAD_UNCHANGED)
    assert mask.dtype == np.uint8 and (mask == alpha).all()
    # the photos without alpha get opaque masks, so every photo has one
    assert (cv2.imread(str(art.file(entries["b.jpg"]["mask"])), cv2.IMREAD_UNCHANGED) == 255).all()


def test_cutouts_through_sfm_and_gaussians(small_capture, tmp_path):
    photos = _rgba_copy(small_capture, tmp_path / "cutouts")
    wd = tmp_path / "w"
    cfg = build_config(None, ("gaussians.iterations=20", "gaussians.densify_from=100"), {("run", "method"): "gs"})
    records, _ = run_pipeline(photos, wd, cfg, until="gaussians", show_progress=False)
    keys = {r.stage: r.key for r in records}
    sfm = Cache(wd).path("sfm", keys["sfm"])
    assert len(json.loads((sfm / "report.json").read_text())["registered"]) == 12
    import pycolmap

    raw = pycolmap.Reconstruction(str(sfm / "raw_sparse" / "0"))
    xs = np.concatenate([[p.xy[0] for p in im.points2D] for im in raw.images.values()])
    assert len(xs) > 1000 and xs.min() > BAND - 2  # no features where the photos are transparent
    for f in sorted((sfm / "images").iterdir()):
        photo = cv2.imread(str(f))
        mask = cv2.imread(str(sfm / "masks" / f"{f.name}.png"), cv2.IMREAD_UNCHANGED)
        assert mask is not None and mask.shape == photo.shape[:2]
        # undistorted with the photo: the transparent band stays transparent, the rest opaque
        assert mask[:, : BAND - 4].max() < 20 and mask[:, BAND + 4 :].min() > 235
    gs = json.loads((Cache(wd).path("gaussians", keys["gaussians"]) / "gaussians.json").read_text())
    assert gs["masks"] is True and gs["training_background"] == "random"

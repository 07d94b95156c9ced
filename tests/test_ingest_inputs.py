"""Real inputs (issue 16): photos kept as they are, EXIF focal lengths, videos, and their
failure paths."""

from __future__ import annotations

import json
import math
import shutil
import subprocess

import cv2
import numpy as np
import pytest
from click.testing import CliRunner
from PIL import Image

from pipeline.cli import cli
from pipeline.core.config import build_config
from pipeline.core.run import run_pipeline
from pipeline.io.exif import FULL_FRAME_DIAGONAL_MM, focal_from_exif, read_exif_focal

EXIF_IFD = 0x8769


def _photo(seed: int, w=64, h=48) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


def _jpeg(path, rgb, **exif_tags):
    exif = Image.Exif()
    for tag, value in exif_tags.items():
        if tag == "orientation":
            exif[0x0112] = value
        else:
            exif.get_ifd(EXIF_IFD)[{"f35": 0xA405, "f_mm": 0x920A, "xres": 0xA20E, "unit": 0xA210, "exif_w": 0xA002, "exif_h": 0xA003}[tag]] = value
    Image.fromarray(rgb).save(path, quality=92, exif=exif)


def _ingest(photos, workdir, *sets):
    _, arts = run_pipeline(photos, workdir, build_config(None, sets, {}), until="ingest", show_progress=False)
    return json.loads(arts["ingest"].file("manifest.json").read_text()), arts["ingest"]


# -- photos kept as they are ------------------------------------------------------------


def test_photos_are_kept_byte_for_byte_or_converted_once(tmp_path):
    photos = tmp_path / "p"
    photos.mkdir()
    for i in range(3):
        _jpeg(photos / f"a{i}.jpg", _photo(i, 320, 240))
    _jpeg(photos / "rotated.jpg", _photo(7, 320, 240), orientation=6)
    cv2.imwrite(str(photos / "plain.png"), _photo(8))
    cv2.imwrite(str(photos / "deep.png"), (np.random.default_rng(9).random((48, 64, 3)) * 65535).astype(np.uint16))
    Image.fromarray(_photo(10)).save(photos / "scan.tif")
    manifest, art = _ingest(photos, tmp_path / "w")
    by_source = {e["source"]: e for e in manifest["images"]}
    for name in ("a0.jpg", "a1.jpg", "a2.jpg", "plain.png"):
        e = by_source[name]
        assert e["original_bytes"] and e["name"] == name
        assert art.file("images/" + name).read_bytes() == (photos / name).read_bytes()
    rot = by_source["rotated.jpg"]
    assert not rot["original_bytes"] and rot["name"] == "rotated.jpg" and (rot["width"], rot["height"]) == (240, 320)
    stored = cv2.imread(str(art.file("images/rotated.jpg")))
    assert stored.shape == (320, 240, 3)
    assert by_source["deep.png"]["name"] == "deep.png" and not by_source["deep.png"]["original_bytes"]
    assert cv2.imread(str(art.file("images/deep.png")), cv2.IMREAD_UNCHANGED).dtype == np.uint8
    assert by_source["scan.tif"]["name"] == "scan.png", "a lossless source is converted to PNG"
    jpegs_in = sum((photos / n).stat().st_size for n in ("a0.jpg", "a1.jpg", "a2.jpg", "rotated.jpg"))
    jpegs_out = sum(art.file("images/" + by_source[n]["name"]).stat().st_size for n in ("a0.jpg", "a1.jpg", "a2.jpg", "rotated.jpg"))
    assert jpegs_out <= 1.2 * jpegs_in, (jpegs_out, jpegs_in)


def test_a_converted_name_does_not_clash_with_a_kept_one(tmp_path):
    photos = tmp_path / "p"
    photos.mkdir()
    cv2.imwrite(str(photos / "x.png"), _photo(1))
    Image.fromarray(_photo(2)).save(photos / "x.tif")
    cv2.imwrite(str(photos / "y.png"), _photo(3))
    manifest, _ = _ingest(photos, tmp_path / "w")
    assert sorted(e["name"] for e in manifest["images"]) == ["x.png", "x_1.png", "y.png"]


def test_a_truncated_jpeg_is_unreadable_not_kept(tmp_path):
    photos = tmp_path / "p"
    photos.mkdir()
    for i in range(3):
        _jpeg(photos / f"a{i}.jpg", _photo(i, 320, 240))
    data = (photos / "a0.jpg").read_bytes()
    (photos / "cut.jpg").write_bytes(data[: len(data) // 2])
    manifest, art = _ingest(photos, tmp_path / "w")
    assert [u[0] for u in manifest["unreadable"]] == ["cut.jpg"]
    assert not art.file("images/cut.jpg").exists()


# -- EXIF focal lengths -----------------------------------------------------------------


def test_focal_from_35mm_equivalent_and_from_the_focal_plane():
    f = focal_from_exif({0xA405: 28}, 4032, 3024, (4032, 3024))
    assert f.source == "35mm" and f.focal_px == pytest.approx(28 * math.hypot(4032, 3024) / FULL_FRAME_DIAGONAL_MM)
    # 4.25 mm lens, 1/1.7" sensor: 4032 px over 7.6 mm -> 530.5 px/mm; downscaled to 1008 px
    tags = {0x920A: 4.25, 0xA20E: 4032 / 0.76, 0xA210: 3, 0xA002: 4032, 0xA003: 3024}
    f = focal_from_exif(tags, 1008, 756, (4032, 3024))
    assert f.source == "focal_plane" and f.focal_px == pytest.approx(4.25 * 4032 / 7.6 / 4, rel=1e-9)
    assert focal_from_exif({}, 640, 480, (640, 480)).focal_px is None
    zero = focal_from_exif({0xA405: 0}, 640, 480, (640, 480))
    assert zero.focal_px is None and "FocalLengthIn35mmFilm is 0" in zero.ignored
    absurd = focal_from_exif({0xA405: 5000}, 640, 480, (640, 480))
    assert absurd.focal_px is None and "plausible" in absurd.ignored
    no_plane = focal_from_exif({0x920A: 4.2}, 640, 480, (640, 480))
    assert no_plane.focal_px is None and "without a focal-plane resolution" in no_plane.ignored
    both = focal_from_exif({0xA405: 0, **tags}, 1008, 756, (4032, 3024))
    assert both.source == "focal_plane", "a zero 35 mm value does not hide a usable focal plane"


def test_exif_focal_reaches_the_manifest_with_warnings_for_bad_values(tmp_path):
    photos = tmp_path / "p"
    photos.mkdir()
    _jpeg(photos / "good.jpg", _photo(0, 320, 240), f35=26)
    _jpeg(photos / "absurd.jpg", _photo(1, 320, 240), f35=9000)
    _jpeg(photos / "none.jpg", _photo(2, 320, 240))
    _jpeg(photos / "weird.jpg", _photo(3, 320, 240), f_mm=0.0)
    manifest, art = _ingest(photos, tmp_path / "w")
    focal = {e["source"]: e["focal_px"] for e in manifest["images"]}
    assert focal["good.jpg"] == pytest.approx(read_exif_focal(photos / "good.jpg", 320, 240).focal_px)
    assert focal["good.jpg"] == pytest.approx(26 * 400 / FULL_FRAME_DIAGONAL_MM)
    assert focal["absurd.jpg"] is None and focal["none.jpg"] is None and focal["weird.jpg"] is None
    warnings = " ".join(art.meta["warnings"])
    assert "EXIF focal length ignored for 2 photo(s)" in warnings and "absurd.jpg" in warnings and "weird.jpg" in warnings
    assert "none.jpg" not in warnings


@pytest.mark.slow
def test_exif_focal_lengths_become_camera_priors_one_camera_each(small_capture, tmp_path):
    """The small capture as JPEGs with the true 35 mm equivalent in EXIF, but half of them
    claiming another lens: two cameras, each starting from its EXIF focal length."""
    truth = json.loads((small_capture / "ground_truth_cameras.json").read_text())
    photos = tmp_path / "jpegs"
    photos.mkdir()
    for i, (name, cam) in enumerate(sorted(truth.items())):
        rgb = cv2.cvtColor(cv2.imread(str(small_capture / "images" / name)), cv2.COLOR_BGR2RGB)
        f35 = cam["K"][0][0] * FULL_FRAME_DIAGONAL_MM / math.hypot(cam["width"], cam["height"])
        _jpeg(photos / name.replace(".png", ".jpg"), rgb, f35=round(f35 if i % 2 == 0 else 1.05 * f35))
    _, arts = run_pipeline(photos, tmp_path / "w", build_config(None, (), {}), until="sfm", show_progress=False)
    report = json.loads(arts["sfm"].file("report.json").read_text())
    assert len(report["cameras"]) == 2, "two EXIF focal lengths of one size: two cameras"
    true_f = truth["view_000.png"]["K"][0][0]
    assert len(report["registered"]) == 12
    assert all(abs(c["params"][0] - true_f) < 0.03 * true_f for c in report["cameras"]), report["cameras"]


# -- videos -------------------------------------------------------------------------------


def _video(path, frames, fps=10.0):
    from pipeline.io.video import Mp4Writer

    h, w = frames[0].shape[:2]
    with Mp4Writer(path, w, h, fps, crf=12) as writer:
        for f in frames:
            writer.write(f)
    return path


def _ffmpeg(*args):
    import imageio_ffmpeg

    subprocess.run([imageio_ffmpeg.get_ffmpeg_exe(), "-y", "-loglevel", "error", *map(str, args)], check=True)


@pytest.fixture(scope="module")
def clip(small_capture, tmp_path_factory):
    """The small capture's 12 views as a 7.2 s video at 10 fps (each view for 6 frames, a
    blurred copy of it for the first 3)."""
    frames = []
    for p in sorted((small_capture / "images").glob("*.png")):
        rgb = cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2RGB)
        frames += [cv2.GaussianBlur(rgb, (9, 9), 3)] * 3 + [rgb] * 3
    return _video(tmp_path_factory.mktemp("clip") / "clip.mp4", frames)


def test_a_video_gives_sharp_frames_in_capture_order(clip, tmp_path):
    manifest, art = _ingest(clip, tmp_path / "w", "ingest.video_frames=12")
    assert manifest["source_kind"] == "video" and manifest["video"]["file"] == "clip.mp4"
    names = [e["name"] for e in manifest["images"]]
    assert len(names) == 12 and names == sorted(names), "capture order is name order"
    times = [e["time_s"] for e in manifest["images"]]
    assert all(b > a for a, b in zip(times, times[1:]))
    # every window of 6 frames holds 3 blurred and 3 sharp ones: the sharp ones are chosen
    assert all(int(n[6:12]) % 6 >= 3 for n in names), names
    sizes = {(e["width"], e["height"]) for e in manifest["images"]}
    assert sizes == {(320, 240)}
    again, _ = run_pipeline(clip, tmp_path / "w", build_config(None, ("ingest.video_frames=8",), {}), until="ingest", show_progress=False)
    assert again[0].computed, "the frame count is part of the key"


def _pan(path, shift_px, frames=20, w=320, h=240, fps=10.0):
    """A video of a random texture sliding `shift_px` pixels a frame to the left."""
    rng = np.random.default_rng(0)
    texture = cv2.GaussianBlur(rng.integers(0, 256, (h, w + shift_px * frames, 3), dtype=np.uint8), (5, 5), 1.5)
    return _video(path, [np.ascontiguousarray(texture[:, i * shift_px : i * shift_px + w]) for i in range(frames)], fps)


def test_the_view_s_motion_is_measured_in_image_widths(tmp_path):
    from pipeline.stages.ingest.video import image_motion, probe

    for shift in (0, 8, 24):
        path = _pan(tmp_path / f"pan{shift}.mp4", shift)
        # 19 steps of `shift` px across a 320 px wide image
        assert image_motion(path, probe(path)) == pytest.approx(19 * shift / 320, abs=0.02)


def test_a_fast_sweep_gets_more_frames_than_its_length_asks_for():
    from pipeline.stages.ingest.video import MAX_AUTO_FRAMES, MIN_AUTO_FRAMES, auto_count

    assert auto_count(10.0, 300) == 25  # 2.5 a second where the view moves slowly
    assert auto_count(10.0, 300, motion=1.0) == 25
    assert auto_count(10.0, 300, motion=6.0) == 60  # a frame every tenth of the width
    assert auto_count(2.0, 300) == MIN_AUTO_FRAMES
    assert auto_count(10.0, 40, motion=6.0) == 40  # never more than the video has
    assert auto_count(100.0, 3000, motion=50.0) == MAX_AUTO_FRAMES


def test_a_fast_sweep_is_ingested_with_a_frame_per_tenth_of_its_width(tmp_path):
    # 20 frames at 10 fps, 26 px a frame: 1.54 widths in 2 s, so 16 frames, not the 12 that
    # 2 s of video would get
    manifest, _ = _ingest(_pan(tmp_path / "sweep.mp4", 26), tmp_path / "w")
    assert len(manifest["images"]) == 16


def test_a_portrait_phone_video_gives_portrait_frames(clip, tmp_path):
    rotated = tmp_path / "portrait.mov"
    _ffmpeg("-display_rotation", "90", "-i", clip, "-c", "copy", rotated)
    manifest, art = _ingest(rotated, tmp_path / "w", "ingest.video_frames=4")
    assert {(e["width"], e["height"]) for e in manifest["images"]} == {(240, 320)}
    first = cv2.imread(str(art.file("images/" + manifest["images"][0]["name"])))
    assert first.shape == (320, 240, 3)


def test_a_folder_holding_one_video_and_the_mixed_folder_rule(clip, tmp_path):
    only = tmp_path / "only"
    only.mkdir()
    shutil.copyfile(clip, only / "walk.mp4")
    manifest, _ = _ingest(only, tmp_path / "w1", "ingest.video_frames=5")
    assert manifest["source_kind"] == "video" and len(manifest["images"]) == 5
    mixed = tmp_path / "mixed"
    mixed.mkdir()
    shutil.copyfile(clip, mixed / "walk.mp4")
    for i in range(3):
        _jpeg(mixed / f"p{i}.jpg", _photo(i, 320, 240))
    manifest, art = _ingest(mixed, tmp_path / "w2")
    assert manifest["source_kind"] == "photos" and len(manifest["images"]) == 3
    assert any("using the photos" in w and "walk.mp4" in w for w in art.meta["warnings"])
    shutil.copyfile(clip, only / "second.mp4")
    res = CliRunner().invoke(cli, ["run", str(only), "--workdir", str(tmp_path / "w3"), "--until", "ingest"])
    assert res.exit_code == 2 and "2 videos and no photos" in res.output


@pytest.mark.parametrize("case", ["garbage", "empty", "two_frames"])
def test_broken_videos_are_input_errors_naming_the_file(case, clip, tmp_path):
    bad = tmp_path / f"{case}.mp4"
    if case == "garbage":
        bad.write_bytes(b"not a video" * 100)
    elif case == "empty":
        bad.write_bytes(b"")
    else:
        _video(bad, [_photo(1, 64, 48), _photo(2, 64, 48)])
    res = CliRunner().invoke(cli, ["run", str(bad), "--workdir", str(tmp_path / "w"), "--until", "ingest"])
    assert res.exit_code == 2, res.output
    assert str(bad) in " ".join(res.output.split()).replace(" ", "") or bad.name in res.output
    assert ("cannot decode" in res.output) if case != "two_frames" else ("at least 3" in res.output)


@pytest.mark.slow
def test_a_video_runs_through_sfm_with_sequential_matching(clip, tmp_path):
    sets = ("ingest.video_frames=12", "sfm.matcher=sequential")
    _, arts = run_pipeline(clip, tmp_path / "w", build_config(None, sets, {}), until="sfm", show_progress=False)
    report = json.loads(arts["sfm"].file("report.json").read_text())
    assert len(report["registered"]) == 12 and report["matcher"].startswith("sequential")


# -- a plain background -------------------------------------------------------------------


def test_a_plain_background_is_detected_and_a_room_is_not(small_capture, tmp_path):
    from pipeline.render import BACKGROUND, background_rgb
    from pipeline.stages.ingest.background import detect_background
    from sample_data_gen import generate_object

    obj = generate_object(tmp_path / "object", views=6, novel=0, width=160, height=120)
    bg = detect_background(sorted((obj / "images").iterdir()))
    assert bg.plain and min(bg.rgb) > 0.9
    room = detect_background(sorted((small_capture / "images").iterdir()))
    assert not room.plain
    manifest, art = _ingest(obj, tmp_path / "w")
    assert manifest["background"]["plain"]
    from pipeline.stages.ingest import read_manifest

    detected = read_manifest(art).background
    assert np.allclose(background_rgb("auto", detected), detected) and np.allclose(background_rgb("auto", None), BACKGROUND)
    assert np.allclose(background_rgb("black", detected), 0) and np.allclose(background_rgb("white", None), 1)

"""Multi-view stereo: the COLMAP format, accuracy on a textured plane, textureless regions,
and a view without source views."""

import json

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.geometry.camera import Camera, intrinsics, look_at
from pipeline.io.colmap_dense import read_colmap_array, write_colmap_array
from pipeline.stages.depth.mvs import SweepOptions, geometric_filter, normals_from_depth, plane_sweep
from pipeline.stages.depth.sources import greedy_sources, median_angle, ray_cosines


def test_colmap_bin_roundtrip_and_pycolmap_reads_it(tmp_path):
    import pycolmap

    a = np.random.default_rng(0).random((5, 7)).astype(np.float32)
    write_colmap_array(tmp_path / "d.bin", a)
    assert np.array_equal(read_colmap_array(tmp_path / "d.bin"), a)
    dm = pycolmap.DepthMap()
    dm.read(str(tmp_path / "d.bin"))
    assert np.array_equal(dm.to_array(), a)
    n = np.random.default_rng(1).random((5, 7, 3)).astype(np.float32)
    write_colmap_array(tmp_path / "n.bin", n)
    assert np.array_equal(read_colmap_array(tmp_path / "n.bin"), n)


W, H = 160, 120
K = intrinsics(150, 150, W / 2, H / 2)
PLANE_Z = 5.0


def _texture(seed=0, size=512):
    rng = np.random.default_rng(seed)
    tex = np.zeros((size, size), np.float32)
    for cells, amp in ((8, 1.0), (32, 0.7), (128, 0.5)):
        tex += amp * cv2.resize(rng.random((cells, cells), dtype=np.float32), (size, size), interpolation=cv2.INTER_CUBIC)
    tex = (tex - tex.min()) / (tex.max() - tex.min())
    tex[200:320, 200:320] = 0.5  # a constant-colour (textureless) patch
    return tex


def _render_plane(cam: Camera, tex: np.ndarray, extent=8.0) -> np.ndarray:
    """Gray image of the plane z = PLANE_Z textured over [-extent/2, extent/2]^2."""
    rays = cam.pixel_rays()
    c = cam.center
    t = (PLANE_Z - c[2]) / rays[..., 2]
    p = c + rays * t[..., None]
    u = ((p[..., 0] / extent + 0.5) * tex.shape[1] - 0.5).astype(np.float32)
    v = ((p[..., 1] / extent + 0.5) * tex.shape[0] - 0.5).astype(np.float32)
    return cv2.remap(tex, u, v, cv2.INTER_LINEAR)


def _cam(x):
    eye = np.array([x, 0.0, 0.0])
    R = look_at(eye, np.array([x * 0.3, 0.0, PLANE_Z]), np.array([0, -1.0, 0]))
    return Camera(K, R, -R @ eye, W, H, f"c{x}")


@pytest.mark.parametrize("levels", [0, 1])
def test_plane_sweep_is_accurate_and_leaves_textureless_regions_empty(levels):
    tex = _texture()
    cams = [_cam(x) for x in (0.0, -0.6, 0.6, -1.2)]
    imgs = [_render_plane(c, tex) for c in cams]
    ref = cams[0]
    opt = SweepOptions(num_depths=96, levels=levels)
    assert (opt.coarse(H, W) is None) == (levels == 0)
    steps = []
    depth, ncc = plane_sweep(ref, imgs[0], list(zip(cams[1:], imgs[1:])), (3.0, 9.0), opt, progress=steps.append)
    assert sum(steps) == opt.hypotheses(H, W)
    true = PLANE_Z / ref.pixel_rays()[..., 2]  # z-depth of the plane along each ray
    true = (ref.pixel_rays() * true[..., None]) @ ref.R.T  # camera-frame points
    true_z = true[..., 2]
    # the textureless patch, as seen in the reference view (away from its edges by a window)
    rays = ref.pixel_rays()
    p = ref.center + rays * ((PLANE_Z - ref.center[2]) / rays[..., 2])[..., None]
    tu = (p[..., 0] / 8.0 + 0.5) * 512
    tv = (p[..., 1] / 8.0 + 0.5) * 512
    flat = (tu > 210) & (tu < 310) & (tv > 210) & (tv < 310)
    assert flat.sum() > 200
    assert np.count_nonzero(depth[flat]) <= 0.02 * flat.sum(), "textureless region must be filtered, not filled"
    textured = (~flat) & (depth > 0)
    rel = np.abs(depth[textured] - true_z[textured]) / true_z[textured]
    assert textured.mean() > 0.5
    assert np.mean(rel < 0.01) > 0.9


def test_a_point_two_of_five_sources_see_gets_its_depth():
    # the reference and two sources see the textured plane; three sources see another
    # texture there (the point hidden from them by something in front)
    tex, other = _texture(0), _texture(1)
    cams = [_cam(x) for x in (0.0, -0.6, 0.6, -1.2, 1.2, -0.3)]
    imgs = [_render_plane(c, tex) for c in cams[:3]] + [_render_plane(c, other) for c in cams[3:]]
    ref = cams[0]
    rays = ref.pixel_rays()
    true_z = ((rays * ((PLANE_Z - ref.center[2]) / rays[..., 2])[..., None]) @ ref.R.T)[..., 2]
    right = {}
    for scored in (2, 3):
        opt = SweepOptions(num_depths=96, levels=1, scored_sources=scored)
        depth, _ = plane_sweep(ref, imgs[0], list(zip(cams[1:], imgs[1:])), (3.0, 9.0), opt)
        right[scored] = np.mean((depth > 0) & (np.abs(depth - true_z) < 0.01 * true_z))
    assert right[2] > 0.75
    assert right[3] < 0.5 * right[2]  # the mean of three always takes a source that sees the other texture


@given(st.floats(2.0, 20.0), st.floats(-1.5, 1.5), st.floats(-0.5, 0.5))
@settings(max_examples=20, deadline=None)
def test_the_per_pixel_warp_at_one_depth_is_the_plane_warp(depth, x, y):
    """A finer level's per-pixel sampling, every pixel at the same inverse depth, gives the
    plane sweep's cost on that plane (away from the image border, where the two
    treat a window reaching outside the source differently)."""
    from pipeline.stages.depth.mvs import _box, _Source

    tex = _texture()
    ref, src = _cam(0.0), _cam(x)
    src = Camera(src.K, src.R, src.t + np.array([0.0, y, 0.0]), W, H, "s")
    r, img = _render_plane(ref, tex), _render_plane(src, tex)
    k = 7
    mu_r = _box(r, k)
    std_r = np.sqrt(np.maximum(_box(r * r, k) - mu_r * mu_r, 0))
    s = _Source(ref, src, img)
    plane = s.plane_cost(ref, r, mu_r, std_r, depth, k)
    pixel = s.pixel_cost(r, mu_r, std_r, np.full((H, W), 1.0 / depth, np.float32), k)
    inner = (slice(k, H - k), slice(k, W - k))
    assert np.mean(np.abs(plane[inner] - pixel[inner]) < 1e-3) > 0.99


def test_geometric_filter_drops_inconsistent_depths():
    cams = {n: _cam(x) for n, x in (("a", 0.0), ("b", 0.6), ("c", -0.6))}
    depths = {}
    for n, c in cams.items():
        rays = c.pixel_rays()
        t = (PLANE_Z - c.center[2]) / rays[..., 2]
        cam_pts = (rays * t[..., None]) @ c.R.T
        depths[n] = cam_pts[..., 2].astype(np.float32)  # R (X - C): the offset from the centre
    noisy = depths["a"].copy()
    noisy[40:60, 40:60] *= 1.2  # wrong by 20 %
    depths["a"] = noisy
    nb = {n: [o for o in cams if o != n] for n in cams}
    out, counts, _ = geometric_filter(cams, depths, nb, 1.0, 0.01, 2)
    assert np.all(out["a"][42:58, 42:58] == 0)
    assert np.mean(out["a"][80:, 100:] > 0) > 0.9
    n = normals_from_depth(cams["a"], out["a"])
    good = np.linalg.norm(n, axis=-1) > 0.5
    # the plane z = 5 seen by camera a: normals face the camera
    assert np.all(n[good][:, 2] < 0)


def test_view_without_sources_is_skipped_with_a_warning(small_run, tmp_path, monkeypatch):
    import shutil

    from pipeline.core.config import build_config
    from pipeline.core.run import run_pipeline
    from pipeline.stages.depth import stage as depth_stage

    photos, wd, _ = small_run
    wd2 = tmp_path / "w"
    shutil.copytree(wd, wd2)
    real = depth_stage.select_sources

    def lonely(*args):
        out = real(*args)
        out["view_001.png"] = []
        return out

    monkeypatch.setattr(depth_stage, "select_sources", lonely)
    monkeypatch.setenv("IBR_ISOLATE", "0")  # the patch lives in this process
    cfg = build_config(None, ("depth.scale=0.5", "depth.num_depths=48"), {})
    records, arts = run_pipeline(photos, wd2, cfg, until="depth", show_progress=False)
    art = arts["depth"]
    assert any("view_001.png: no usable source views" in w for w in art.meta["warnings"])
    assert not art.file("stereo/depth_maps/view_001.png.geometric.bin").exists()
    maps = list(art.file("stereo/depth_maps").glob("*.geometric.bin"))
    assert len(maps) == 9  # 10 training views, one without sources
    info = json.loads(art.file("depth.json").read_text())
    assert info["views"]["view_001.png"]["skipped"] is True
    assert info["kept_share"] > 0.2 and art.file("fused.ply").stat().st_size > 0
    assert len(list(art.file("preview").glob("*.png"))) == 9


@given(st.integers(1, 7), st.integers(0, 6), st.integers(0, 10_000))
@settings(max_examples=40, deadline=None)
def test_mean_of_smallest_is_the_mean_of_the_n_smallest(s, drop, seed):
    from pipeline.stages.depth.mvs import mean_of_smallest

    n = max(1, s - drop)
    rng = np.random.default_rng(seed)
    costs = [rng.random((4, 5)).astype(np.float32) * 2 for _ in range(s)]
    expect = np.sort(np.stack(costs), axis=0)[:n].mean(axis=0)
    assert np.allclose(mean_of_smallest(costs, n), expect, atol=1e-6)


def test_plane_homography_maps_a_plane_point_between_the_views():
    from pipeline.stages.depth.mvs import plane_homography

    ref, src = _cam(0.0), _cam(0.6)
    X_ref = np.array([0.4, -0.3, 4.0])  # a point on the plane z = 4 in ref's camera frame
    uv_ref = ref.K @ X_ref / X_ref[2] - np.array([0.5, 0.5, 0])  # OpenCV pixel convention
    Xw = ref.R.T @ (X_ref - ref.t)
    uv_src, _ = src.project(Xw[None])
    m = plane_homography(ref, src, 4.0) @ np.array([uv_ref[0], uv_ref[1], 1.0])
    assert np.allclose(m[:2] / m[2], uv_src[0] - 0.5, atol=1e-9)


def test_depth_maps_say_how_many_views_confirm_each_depth(small_depth_run):
    """read_depth carries the consistency counts; `confirmed` keeps the depths that at
    least that many views confirm (what the LDI asks for), and every kept depth has the
    stage's own minimum."""
    from conftest import SMALL_DEPTH
    from pipeline.core.config import build_config
    from pipeline.core.run import run_pipeline
    from pipeline.stages.depth import read_depth

    # the depth artifact as the fixture made it (cached), not the workdir's last run: other
    # modules' tests run other methods in the same workdir
    photos, wd = small_depth_run
    _, arts = run_pipeline(photos, wd, build_config(None, SMALL_DEPTH, {}), until="depth", show_progress=False)
    maps = read_depth(arts["depth"])
    assert maps.consistent is not None and set(maps.consistent) == set(maps.depths)
    assert maps.seen_through is not None and set(maps.seen_through) == set(maps.depths)
    for n, d in maps.depths.items():
        assert maps.seen_through[n].shape == d.shape and not np.any(maps.seen_through[n][d == 0])
        count = maps.consistent[n]
        assert count.shape == d.shape
        assert np.all(count[d > 0] >= 2)  # depth.min_consistent
        strict = maps.confirmed(n, 3)
        assert np.array_equal(strict > 0, (d > 0) & (count >= 3))
        assert np.array_equal(strict[strict > 0], d[strict > 0])
    assert sum(np.count_nonzero(maps.confirmed(n, 3)) for n in maps.depths) < sum(np.count_nonzero(d) for d in maps.depths.values())
    # some views' maps only: the same maps, confirmed against all the artifact's views
    some = sorted(maps.depths)[:2]
    part = read_depth(arts["depth"], names=some + ["not_a_view.png"])
    assert sorted(part.depths) == some and set(part.cameras) == set(some) and part.views == len(maps.depths)
    for n in some:
        assert np.array_equal(part.depths[n], maps.depths[n])
        assert np.array_equal(part.confirmed(n, 3), maps.confirmed(n, 3))


def test_neighbours_see_through_a_depth_in_front_of_the_surface_only():
    """A patch of camera a's depths pulled 20 % towards it floats in front of the plane the
    other cameras see beyond it: both see through it. Pushed 20 % behind the plane, the
    others' plane hides it (no evidence either way): none does."""
    from pipeline.stages.depth.mvs import _compare_with_neighbours

    cams = {n: _cam(x) for n, x in (("a", 0.0), ("b", 0.6), ("c", -0.6))}
    depths = {}
    for n, c in cams.items():
        rays = c.pixel_rays()
        t = (PLANE_Z - c.center[2]) / rays[..., 2]
        depths[n] = ((rays * t[..., None]) @ c.R.T)[..., 2].astype(np.float32)
    nb = {n: [o for o in cams if o != n] for n in cams}
    for factor, expected in ((0.8, 2), (1.2, 0)):
        moved = dict(depths)
        moved["a"] = depths["a"].copy()
        moved["a"][40:60, 40:60] *= factor
        consistent, through = _compare_with_neighbours(cams, moved, nb, 1.0, 0.01)
        assert np.all(through["a"][42:58, 42:58] == expected)
        assert np.all(consistent["a"][42:58, 42:58] == 0)
        assert np.mean(through["a"][80:, 100:] == 0) > 0.99  # the plane itself: nobody sees through
        assert np.mean(consistent["a"][80:, 100:] == 2) > 0.9


def test_confirmed_leaves_out_depths_seen_through():
    from pipeline.stages.depth.stage import DepthMaps

    d = np.full((1, 3), 5.0, np.float32)
    counts = np.full((1, 3), 4, np.uint8)
    through = np.array([[0, 1, 2]], np.uint8)
    maps = DepthMaps(None, {}, {"a": d, "b": d, "c": d, "d": d, "e": d}, {k: counts for k in "abcde"}, {k: through for k in "abcde"})
    assert np.array_equal(maps.confirmed("a", 2, 0) > 0, through == 0)
    assert np.array_equal(maps.confirmed("a", 2, 1) > 0, through <= 1)
    assert np.all(maps.confirmed("a", 2) > 0)  # not asked: seen-through depths stay


def test_confirmed_asks_no_more_views_than_there_are():
    """With 3 depth maps a depth can be confirmed by 2 other views at most: asking for 4
    keeps what both confirm, not nothing."""
    from pipeline.stages.depth.stage import DepthMaps

    d = np.full((2, 3), 5.0, np.float32)
    counts = np.array([[0, 1, 2], [2, 1, 0]], np.uint8)
    maps = DepthMaps(None, {}, {"a": d, "b": d, "c": d}, {"a": counts, "b": counts, "c": counts})
    assert np.array_equal(maps.confirmed("a", 4) > 0, counts >= 2)
    assert np.array_equal(maps.confirmed("a", 1) > 0, counts >= 1)
    assert np.array_equal(DepthMaps(None, {}, {"a": d}, None).confirmed("a", 4), d)
    # one of the three maps read: still confirmed against the other two
    one = DepthMaps(None, {}, {"a": d}, {"a": counts}, views=3)
    assert np.array_equal(one.confirmed("a", 4), maps.confirmed("a", 4))


FRONT_Z = 3.5  # a square in front of the plane: x, y in [-0.6, 0.6]


def _render_two_planes(cam: Camera, back: np.ndarray, front: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(H, W, 3) RGB in [0, 1] and the true z-depth of the plane z = PLANE_Z (textured
    `back`, tinted blue) behind a square at z = FRONT_Z (textured `front`, tinted red)."""
    rays = cam.pixel_rays()
    c = cam.center

    def hit(z, extent, tex):
        t = (z - c[2]) / rays[..., 2]
        p = c + rays * t[..., None]
        u = ((p[..., 0] / extent + 0.5) * tex.shape[1] - 0.5).astype(np.float32)
        v = ((p[..., 1] / extent + 0.5) * tex.shape[0] - 0.5).astype(np.float32)
        return p, cv2.remap(tex, u, v, cv2.INTER_LINEAR)

    pb, gb = hit(PLANE_Z, 8.0, back)
    pf, gf = hit(FRONT_Z, 1.2, front)
    on_front = (np.abs(pf[..., 0]) < 0.6) & (np.abs(pf[..., 1]) < 0.6)
    rgb = np.where(on_front[..., None], gf[..., None] * [1.0, 0.35, 0.3], gb[..., None] * [0.3, 0.45, 1.0])
    p = np.where(on_front[..., None], pf, pb)
    z = ((p - c) @ cam.R.T)[..., 2]
    return rgb.astype(np.float32), z


def test_the_edge_pass_keeps_a_foreground_from_spreading_onto_the_background():
    """A square window straddling the square's outline matches at the square's depth, so
    the sweep puts the background pixels beside it at the square's depth (a band about
    half a window wide); the edge pass, weighing each window by colour likeness to its
    centre, gives most of them back."""
    back, front = _texture(1), _texture(2)
    front[200:320, 200:320] = front[:120, :120]  # no textureless patch on the square
    cams = [_cam(x) for x in (0.0, -0.6, 0.6, -1.2, 1.2)]
    shots = [_render_two_planes(c, back, front) for c in cams]
    gray = [cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY) for rgb, _ in shots]
    (rgb, true_z), ref = shots[0], cams[0]
    sources = list(zip(cams[1:], gray[1:]))

    def widened(edges: bool):
        opt = SweepOptions(num_depths=96, levels=1, edges=edges)
        depth, _ = plane_sweep(ref, gray[0], sources, (2.5, 8.0), opt, guide=rgb)
        behind = (true_z > 4.5) & (depth > 0)
        # background pixels given the square's depth, and how much of the map is right
        return np.count_nonzero(behind & (np.abs(depth - true_z) > 0.1 * true_z)), np.mean(np.abs(depth - true_z)[depth > 0] < 0.01 * true_z[depth > 0])

    (spread_before, right_before), (spread_after, right_after) = widened(False), widened(True)
    assert spread_before > 40, spread_before  # the sweep does widen the square
    assert spread_after < 0.3 * spread_before, (spread_before, spread_after)
    assert right_after >= right_before - 0.005, (right_before, right_after)


def test_sources_take_a_view_of_the_points_the_best_scored_views_miss():
    # 1000 of the reference's points in the middle, seen by four far views (A), and 60 at
    # its frame's edge, seen only by a nearer view (B, half the weight) and the last A
    middle, edge = np.arange(1000), np.arange(1000, 1060)
    seen = [middle, middle, middle, edge, np.concatenate([middle, edge[:30]])]
    sees = np.zeros((5, 1060), bool)
    for row, points in zip(sees, seen):
        row[points] = True
    weights = np.array([1.0, 1.0, 1.0, 0.5, 0.9])
    a1, a2, a3, b, a4 = range(5)
    # while every point still lacks a source, the best scored come first, as by score alone
    assert greedy_sources(sees, weights, 3, 3) == [a1, a2, a3]
    # the middle seen by as many as the sweep's best half asks for, the edge's view is next
    assert greedy_sources(sees, weights, 4, 2) == [a1, a2, b, a4]
    assert greedy_sources(sees, weights, 9, 2)[-1] == a3
    assert greedy_sources(sees[:0], weights[:0], 5, 3) == []


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_median_triangulation_angle_matches_the_angles_of_each_pair(seed):
    # the sources' median angle from matrix products and sorted cosines is the median of
    # the angles between the rays themselves, over each view's own points
    rng = np.random.default_rng(seed)
    points = rng.normal(0, 1, (int(rng.integers(1, 40)), 3)) + [0, 0, 5]
    centers = rng.normal(0, 0.5, (int(rng.integers(1, 6)), 3))
    mask = rng.random((len(centers), len(points))) < 0.6
    mask[:, 0] = True
    got = median_angle(ray_cosines(points, centers), mask)
    for row, c in enumerate(centers):
        a, b = points[mask[row]], points[mask[row]] - c
        cos = np.sum(a * b, 1) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))
        assert got[row] == pytest.approx(np.median(np.degrees(np.arccos(np.clip(cos, -1, 1)))), abs=1e-6)

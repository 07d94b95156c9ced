"""Gaussian training: densification (clone, split, prune, cap), the opacity reset and its
schedule, the learning-rate schedule, checkpoint round trips, .ply layout, and a fit."""

import math

import numpy as np
import pytest
import torch

from pipeline.geometry.camera import Camera, intrinsics, look_at
from pipeline.methods.gs.model import init_from_points, read_ply, write_ply
from pipeline.methods.gs.rasterize import rasterization
from pipeline.methods.gs.train import TrainConfig, Trainer

W, H = 64, 48


def cameras(n=6):
    K = intrinsics(60.0, 60.0, W / 2, H / 2)
    out = []
    for i in range(n):
        a = 2 * math.pi * i / n
        eye = np.array([2.5 * math.sin(a), -0.3, -2.5 * math.cos(a)])
        R = look_at(eye, np.zeros(3), np.array([0.0, -1.0, 0.0]))
        out.append(Camera(K, R, -R @ eye, W, H, f"v{i}"))
    return out


def true_scene(seed=0, n=80):
    g = torch.Generator().manual_seed(seed)
    return {
        "means": torch.randn(n, 3, generator=g) * 0.35,
        "quats": torch.randn(n, 4, generator=g),
        "scales": torch.rand(n, 3, generator=g) * 0.08 + 0.03,
        "opac": torch.rand(n, generator=g) * 0.5 + 0.5,
        "rgb": torch.rand(n, 3, generator=g),
    }


def photos(cams, s):
    out = []
    for c in cams:
        img, _, _ = rasterization(
            s["means"], s["quats"], s["scales"], s["opac"], s["rgb"], torch.tensor(c.world_to_camera, dtype=torch.float32),
            torch.tensor(c.K, dtype=torch.float32), W, H, background=torch.full((3,), 0.5), backend="cpu",
        )
        out.append(img.numpy())
    return out


def tiny_trainer(config: TrainConfig, n=3):
    pts = np.array([[0.0, 0.0, 0.0], [0.3, 0.0, 0.0], [0.0, 0.3, 0.0], [0.0, 0.0, 0.3], [0.2, 0.2, 0.2]])[: max(n, 4)]
    g = init_from_points(pts, np.full((len(pts), 3), 128, np.uint8), config.sh_degree)
    cams = cameras(2)
    return Trainer(config, g, cams, [np.zeros((H, W, 3), np.float32)] * 2, extent=1.0, background=np.zeros(3))


def test_densify_clones_small_splits_large_and_prunes_transparent():
    t = tiny_trainer(TrainConfig(sh_degree=1))
    with torch.no_grad():
        t.params["log_scales"][0] = math.log(0.005)  # small: cloned
        t.params["log_scales"][1] = math.log(0.2)  # large: split in two
        t.params["opacity_logits"][2] = -8.0  # opacity 0.0003: pruned
        t.params["opacity_logits"][3] = 0.0
    t.grad_accum[:] = torch.tensor([1e-3, 1e-3, 0.0, 0.0])
    t.grad_count[:] = 1
    parent_mean = t.params["means"][1].detach().clone()
    res = t.densify_and_prune(prune_large=False)
    assert res == {"cloned": 1, "split": 1, "count": 4 + 1 + 2 - 1 - 1}
    scales = torch.exp(t.params["log_scales"]).max(dim=-1).values
    assert torch.isclose(scales, torch.tensor(0.2 / 1.6)).sum() == 2, "two children with scale / 1.6"
    assert torch.isclose(scales, torch.tensor(0.005)).sum() == 2, "the small one and its clone"
    children = t.params["means"][torch.isclose(scales, torch.tensor(0.2 / 1.6))]
    assert ((children - parent_mean).norm(dim=-1) < 1.0).all()
    for k, p in t.params.items():
        assert t.opt.m[k].shape == p.shape and t.opt.v[k].shape == p.shape
    assert t.grad_accum.shape[0] == 5 and float(t.grad_accum.sum()) == 0


def test_densify_respects_the_gaussian_cap():
    t = tiny_trainer(TrainConfig(sh_degree=0, max_gaussians=5))
    with torch.no_grad():
        t.params["log_scales"][:] = math.log(0.005)
    t.grad_accum[:] = torch.tensor([1e-3, 2e-3, 3e-3, 0.0])
    t.grad_count[:] = 1
    res = t.densify_and_prune(prune_large=False)
    assert res["count"] == 5 and res["cloned"] == 1
    means = t.params["means"].detach()
    assert (means == means[2]).all(dim=-1).sum() == 2, "the largest gradient is the one cloned"


def test_opacity_reset_fires_on_schedule():
    # gsplat 1.5.3's reset condition never holds (an operator-precedence bug); ours must.
    cfg = TrainConfig(sh_degree=0, opacity_reset_every=3, densify_from=100, densify_until=1000, iterations=10)
    t = tiny_trainer(cfg)
    with torch.no_grad():
        t.params["opacity_logits"][:] = 4.0
    for _ in range(2):
        t.train_step()
    assert torch.sigmoid(t.params["opacity_logits"]).min() > 0.5
    t.train_step()
    assert torch.sigmoid(t.params["opacity_logits"]).max() <= 0.01 + 1e-6
    assert float(t.opt.m["opacity_logits"].abs().max()) == 0


def test_position_learning_rate_decays_exponentially_with_the_extent():
    cfg = TrainConfig(iterations=100, lr_means=1e-3, lr_means_final=1e-5)
    t = tiny_trainer(cfg)
    t.extent = 2.0
    assert t._lrs(0)["means"] == pytest.approx(2e-3)
    assert t._lrs(50)["means"] == pytest.approx(2e-4)
    assert t._lrs(100)["means"] == pytest.approx(2e-5)


def test_sh_degree_and_resolution_schedules():
    cfg = TrainConfig(iterations=100, sh_degree=3, sh_increase_every=10, coarse_levels=2, coarse_until=0.5)
    t = tiny_trainer(cfg)
    assert [t.sh_degree(s) for s in (0, 9, 10, 25, 99)] == [0, 0, 1, 2, 3]
    assert [t.level(s) for s in (0, 24, 25, 49, 50, 99)] == [2, 2, 1, 1, 0, 0]
    assert t.pyramids[0][2][2:] == (16, 12)


def test_checkpoint_state_resumes_bit_identically():
    s = true_scene()
    cams = cameras()
    imgs = photos(cams, s)
    cfg = TrainConfig(sh_degree=1, sh_increase_every=3, densify_from=2, densify_every=3, densify_until=20, iterations=20)
    pts = s["means"].numpy() + 0.05

    def fresh():
        return Trainer(cfg, init_from_points(pts, np.full((len(pts), 3), 100, np.uint8), 1), cams, imgs, 2.75, np.full(3, 0.5))

    a = fresh()
    for _ in range(5):
        a.train_step()
    state = {k: np.array(v) for k, v in a.state().items()}
    for _ in range(6):
        a.train_step()
    b = fresh()
    b.load_state(state)
    for _ in range(6):
        b.train_step()
    assert a.count == b.count
    for k in a.params:
        assert torch.equal(a.params[k], b.params[k]), k


def test_training_fits_a_small_scene():
    s = true_scene()
    cams = cameras(8)
    imgs = photos(cams, s)
    rng = np.random.default_rng(0)
    pts = s["means"].numpy() + rng.normal(0, 0.05, s["means"].shape)
    cfg = TrainConfig(iterations=600, sh_degree=0, densify_from=50, densify_every=50, densify_until=450, opacity_reset_every=0, lr_sh0=1e-2)
    t = Trainer(cfg, init_from_points(pts, np.full((len(pts), 3), 128, np.uint8), 0), cams, imgs, 2.75, np.full(3, 0.5))

    def psnr():
        errs = []
        with torch.no_grad():
            for i in range(len(cams)):
                img, _, _ = t.render(i)
                errs.append(float(((img - t.pyramids[i][0][0]) ** 2).mean()))
        return -10 * math.log10(np.mean(errs))

    before = psnr()
    while t.step < cfg.iterations:
        t.train_step()
    after = psnr()
    assert after > before + 8 and after > 30, (before, after)


def test_ply_round_trip_in_the_inria_layout(tmp_path):
    from plyfile import PlyData

    g = init_from_points(np.random.default_rng(1).normal(size=(20, 3)), np.full((20, 3), 200, np.uint8), 3)
    g["shN"] = torch.randn_like(g["shN"])
    g["quats"] = torch.randn_like(g["quats"])
    write_ply(tmp_path / "p.ply", g)
    names = PlyData.read(str(tmp_path / "p.ply"))["vertex"].data.dtype.names
    assert names[:9] == ("x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2")
    assert names[9:54] == tuple(f"f_rest_{i}" for i in range(45))
    assert names[54:] == ("opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3")
    back, degree = read_ply(tmp_path / "p.ply")
    assert degree == 3
    for k in g:
        torch.testing.assert_close(back[k], g[k].float())


def test_training_images_are_capped_at_max_size():
    from pipeline.io.images import working_scale

    assert working_scale(4000, 3000, 1.0, 1600) == pytest.approx(0.4)
    assert working_scale(479, 359, 1.0, 1600) == 1.0
    assert working_scale(4000, 3000, 0.25, 1600) == 0.25
    assert working_scale(4000, 3000, 1.0, 0) == 1.0


def _cutouts(cams, s):
    """The true scene's views as cut-outs stored over white: (photos, masks)."""
    photos_, masks = [], []
    for c in cams:
        img, alpha, _ = rasterization(
            s["means"], s["quats"], s["scales"], s["opac"], s["rgb"], torch.tensor(c.world_to_camera, dtype=torch.float32),
            torch.tensor(c.K, dtype=torch.float32), W, H, background=torch.ones(3), backend="cpu",
        )
        photos_.append(img.numpy())
        masks.append(alpha.numpy().reshape(H, W))
    return photos_, masks


def test_masked_photos_are_trained_over_each_steps_background():
    s = true_scene()
    cams = cameras(2)
    imgs, masks = _cutouts(cams, s)
    g = init_from_points(s["means"].numpy(), np.full((80, 3), 128, np.uint8), 0)
    t = Trainer(TrainConfig(sh_degree=0), g, cams, imgs, 2.75, None, masks=masks, photo_background=np.ones(3))
    t.background = torch.tensor([0.1, 0.6, 0.3])
    target = t.target(0, 0).numpy()
    bg = np.array([0.1, 0.6, 0.3])
    clear = masks[0] < 1e-3
    assert clear.sum() > 100 and (masks[0] > 0.5).sum() > 100
    assert np.allclose(target[clear], bg, atol=1e-3)  # the step's background where nothing is
    # elsewhere the subject's colour over it: photo = C a + 1 (1 - a) -> C a + bg (1 - a)
    m = masks[0][..., None]
    assert np.allclose(target, imgs[0] - (1 - m) + bg * (1 - m), atol=1e-5)
    assert not np.allclose(target, imgs[0], atol=0.05)


def test_training_on_cutouts_learns_the_subjects_outline():
    """Trained on random backgrounds behind the cut-outs, the Gaussians' alpha follows the
    masks, and the scene renders right over a background it never saw: even its white
    parts, which a fit over the white the photos were stored on could leave transparent."""
    s = true_scene()
    s["rgb"][::2] = 1.0
    cams = cameras(8)
    imgs, masks = _cutouts(cams, s)
    rng = np.random.default_rng(0)
    pts = s["means"].numpy() + rng.normal(0, 0.05, s["means"].shape)
    cfg = TrainConfig(iterations=600, sh_degree=0, densify_from=50, densify_every=50, densify_until=450, opacity_reset_every=0, lr_sh0=1e-2)
    t = Trainer(cfg, init_from_points(pts, np.full((len(pts), 3), 128, np.uint8), 0), cams, imgs, 2.75, None, masks=masks, photo_background=np.ones(3))
    while t.step < cfg.iterations:
        t.train_step()
    black = torch.zeros(3)
    errs, alpha_err = [], []
    with torch.no_grad():
        for i, c in enumerate(cams):
            t.background = black
            img, alpha, _ = t.render(i)
            truth, _, _ = rasterization(
                s["means"], s["quats"], s["scales"], s["opac"], s["rgb"], torch.tensor(c.world_to_camera, dtype=torch.float32),
                torch.tensor(c.K, dtype=torch.float32), W, H, background=black, backend="cpu",
            )
            errs.append(float(((img - truth) ** 2).mean()))
            alpha_err.append(float((alpha.reshape(H, W) - torch.from_numpy(masks[i])).abs().mean()))
    # trained over white without the masks instead: 16.0 dB, alpha off by 0.079 on average
    assert -10 * math.log10(np.mean(errs)) > 22
    assert np.mean(alpha_err) < 0.05

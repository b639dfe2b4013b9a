import math

import numpy as np
import pytest
import torch

from tetrapipe.fitting.camera import (
    OBJECT_HALF_EXTENT,
    Camera,
    CameraConfig,
    fibonacci_sphere,
    fixed_cameras,
    look_at,
    rays,
    sample_cameras,
    view_radius,
)


def _frame_ok(cam: Camera):
    M = np.stack([cam.right, cam.up, cam.forward])
    np.testing.assert_allclose(M @ M.T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(np.cross(cam.forward, cam.up), cam.right, atol=1e-12)


def test_look_at_frame_and_direction():
    cam = look_at((1.0, 2.0, 3.0), target=(0.5, 0.0, -1.0))
    _frame_ok(cam)
    d = np.array([0.5, 0.0, -1.0]) - np.array([1.0, 2.0, 3.0])
    np.testing.assert_allclose(cam.forward, d / np.linalg.norm(d))
    # up hint respected: screen-up has a positive world-y component
    assert cam.up[1] > 0
    # looking straight down the up hint still gives a valid frame
    _frame_ok(look_at((0.0, 5.0, 0.0)))
    with pytest.raises(ValueError):
        look_at((0.0, 0.0, 0.0), (0.0, 0.0, 0.0))


def test_rays_order_unit_and_reprojection():
    cam = look_at((0.3, -0.4, 4.0), resolution=16)
    o, d = rays(cam)
    assert o.shape == d.shape == (256, 3) and o.dtype == torch.float32
    torch.testing.assert_close(d.norm(dim=1), torch.ones(256), atol=1e-6, rtol=0)
    pts = (o + 2.7 * d).double()
    pix, z = cam.project(pts)
    j, i = torch.meshgrid(torch.arange(16), torch.arange(16), indexing="ij")
    want = torch.stack([i.reshape(-1) + 0.5, j.reshape(-1) + 0.5], -1).double()
    torch.testing.assert_close(pix, want, atol=2e-4, rtol=0)
    assert bool((z > 0).all())


def test_screen_orientation_y_down_x_right():
    cam = look_at((0.0, 0.0, 5.0), resolution=32)
    pts = torch.tensor([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]], dtype=torch.float64)
    pix, z = cam.project(pts)
    assert pix[0, 1] < 16 and abs(pix[0, 0] - 16) < 1e-9      # world up -> top of image
    assert pix[1, 0] > 16 and abs(pix[1, 1] - 16) < 1e-9      # right -> right of image
    torch.testing.assert_close(pix[2], torch.tensor([16.0, 16.0], dtype=torch.float64))
    torch.testing.assert_close(z[2], torch.tensor(5.0, dtype=torch.float64))


def test_project_is_differentiable():
    cam = look_at((0.0, 0.0, 5.0), resolution=32)
    p = torch.tensor([[0.1, 0.2, 0.3]], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x: cam.project(x)[0], (p,))


def test_rays_supersampling_layouts():
    cam = look_at((0.0, 0.0, 4.0), resolution=8)
    o, d = rays(cam, spp=4)
    assert d.shape == (8 * 8 * 4, 3)
    pix, _ = cam.project((o + d).double())
    pix = pix.reshape(8, 8, 4, 2)
    j, i = torch.meshgrid(torch.arange(8.0), torch.arange(8.0), indexing="ij")
    off = pix - torch.stack([i, j], -1)[:, :, None].double()
    # regular 2 x 2 grid inside each pixel, row-major within the pixel
    want = torch.tensor([[0.25, 0.25], [0.75, 0.25], [0.25, 0.75], [0.75, 0.75]],
                        dtype=torch.float64)
    torch.testing.assert_close(off, want.expand_as(off), atol=1e-4, rtol=0)
    o, d = rays(cam, spp=3, jitter_rng=np.random.default_rng(0))
    pix, _ = cam.project((o + d).double())
    off = pix.reshape(8, 8, 3, 2) - torch.stack([i, j], -1)[:, :, None].double()
    assert bool((off > -1e-4).all() and (off < 1 + 1e-4).all())
    with pytest.raises(ValueError):
        rays(cam, spp=3)


def test_view_radius_and_default_keeps_cube_in_view():
    r = view_radius(45.0)
    assert r == pytest.approx(math.sqrt(3) * 0.95 / math.sin(math.radians(22.5)))
    cfg = CameraConfig()
    assert cfg.radius - cfg.radius_jitter >= r
    s = np.array([-1.0, 1.0]) * OBJECT_HALF_EXTENT
    corners = torch.tensor(np.stack(np.meshgrid(s, s, s, indexing="ij"), -1).reshape(-1, 3))
    for cam in sample_cameras(200, CameraConfig(radius=r, radius_jitter=0.0, resolution=64),
                              seed=3):
        pix, z = cam.project(corners)
        assert bool((z > 0).all())
        assert bool((pix >= 0).all() and (pix <= 64).all())
    # at exactly view_radius the bounding sphere touches the image border
    cam = look_at((0.0, 0.0, r), resolution=64)
    rb = math.sqrt(3) * OBJECT_HALF_EXTENT
    # tangent point of the sphere seen from the eye, in the x-z plane
    t = np.array([rb * math.cos(math.radians(22.5)), 0.0, rb * math.sin(math.radians(22.5))])
    pix, _ = cam.project(torch.tensor(t[None]))
    assert float(pix[0, 0]) == pytest.approx(64.0, abs=1e-6)


def test_sample_cameras_deterministic_and_on_shell():
    cfg = CameraConfig(radius=4.0, radius_jitter=0.5, resolution=32)
    a = sample_cameras(50, cfg, seed=7)
    b = sample_cameras(50, cfg, seed=7)
    c = sample_cameras(50, cfg, seed=8)
    assert all(np.array_equal(x.eye, y.eye) for x, y in zip(a, b))
    assert not np.allclose(a[0].eye, c[0].eye)
    r = np.array([np.linalg.norm(x.eye) for x in a])
    assert r.min() >= 3.5 - 1e-12 and r.max() <= 4.5 + 1e-12 and r.std() > 0.1
    for cam in a:
        _frame_ok(cam)
        np.testing.assert_allclose(cam.forward, -cam.eye / np.linalg.norm(cam.eye), atol=1e-12)
        assert cam.resolution == 32 and cam.fov_y == 45.0
    dirs = np.array([x.eye for x in sample_cameras(4000, cfg, seed=1)])
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    assert np.abs(dirs.mean(0)).max() < 0.05          # uniform on the sphere: no bias


def test_fixed_cameras_fibonacci():
    cfg = CameraConfig(radius=4.2, radius_jitter=0.3)
    a, b = fixed_cameras(24, cfg), fixed_cameras(24, cfg)
    assert all(np.array_equal(x.eye, y.eye) for x, y in zip(a, b))
    eyes = np.array([x.eye for x in a])
    np.testing.assert_allclose(np.linalg.norm(eyes, axis=1), 4.2)
    u = fibonacci_sphere(24)
    cos = u @ u.T - 2 * np.eye(24)
    # well spread: no two views closer than ~25 degrees
    assert np.degrees(np.arccos(cos.max())) > 25
    assert np.abs(u.mean(0)).max() < 0.05


def test_camera_config_validation():
    with pytest.raises(ValueError):
        CameraConfig(radius=1.0, radius_jitter=1.0)
    with pytest.raises(ValueError):
        CameraConfig(fov_y=180.0)
    with pytest.raises(ValueError):
        CameraConfig(resolution=0)


def test_camera_dict_round_trip_and_resolution_override():
    cam = sample_cameras(1, CameraConfig(resolution=32), seed=4, resolution=80)[0]
    assert cam.resolution == 80
    back = Camera.from_dict(cam.to_dict())
    assert back.key() == cam.key() and back.resolution == 80
    assert fixed_cameras(3, CameraConfig(), resolution=24)[0].resolution == 24
    import json
    json.dumps(cam.to_dict())

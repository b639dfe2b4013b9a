"""Test-time guidance (tetrapipe.diffusion.guidance, Diffusion.sample(guide=...), sample(guide=...),
`tetrapipe sample --guide`): term gradients against finite differences through marching
tets, weight 0 is the unguided sampler bit for bit, no-surface steps are skipped and counted,
the CLI's parsing and refusals, and a guided sample of a briefly trained toy TetUNet moves its
volume towards the target."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import trimesh
from PIL import Image
from test_train import cfg, write_dataset
from typer.testing import CliRunner

from tetrapipe.diffusion import guidance as gd
from tetrapipe.diffusion import sample as sm
from tetrapipe.diffusion import train as tr
from tetrapipe.diffusion.config import ModelConfig
from tetrapipe.diffusion.process import Diffusion, DiffusionConfig, logsnr_schedule
from tetrapipe.flows.cli import app
from tetrapipe.pipeline.grid import make_grid


# ---------------------------------------------------------------------------- measures
def test_surface_measures_of_a_box_with_coloured_faces():
    box = trimesh.creation.box(extents=(2.0, 1.0, 0.5))
    v = torch.tensor(box.vertices, dtype=torch.float64) + torch.tensor([0.3, -0.2, 0.1],
                                                                        dtype=torch.float64)
    f = torch.tensor(box.faces, dtype=torch.int64)
    col = torch.zeros(len(v), 3, dtype=torch.float64)
    col[:, 0] = 1.0                                   # red everywhere
    m = gd.surface_measures(v, f, col)
    assert float(m["volume"]) == pytest.approx(1.0, abs=1e-12)     # outward faces: +, offset-free
    np.testing.assert_allclose(m["extent"].numpy(), [2.0, 1.0, 0.5], atol=1e-12)
    assert float(m["area"]) == pytest.approx(2 * (2 * 1 + 2 * 0.5 + 1 * 0.5))
    np.testing.assert_allclose(m["color"].numpy(), [1, 0, 0], atol=1e-12)
    # inverted winding: negative volume
    assert float(gd.surface_measures(v, f.flip(1))["volume"]) == pytest.approx(-1.0)
    # colours area-weighted: the two 2 x 1 faces blue, the rest red
    top = np.abs(box.face_normals[:, 2]) > 0.5
    col2 = torch.zeros(len(f), 3, dtype=torch.float64)
    # per-vertex colours cannot separate faces sharing corners: use an unwelded box
    vv = v[f].reshape(-1, 3)
    ff = torch.arange(len(vv)).reshape(-1, 3)
    col2 = torch.where(torch.as_tensor(top)[:, None, None], torch.tensor([0.0, 0, 1], dtype=torch.float64),
                       torch.tensor([1.0, 0, 0], dtype=torch.float64)).expand(-1, 3, 3).reshape(-1, 3)
    c = gd.surface_measures(vv, ff, col2)["color"].numpy()
    np.testing.assert_allclose(c, [3 / 7, 0, 4 / 7], atol=1e-12)      # areas 4 blue, 3 red


# ---------------------------------------------------------------------------- gradients
R = 8


def _channels(seed=0, radius=0.55):
    """Normalised channels (N, 7) float64 of a deformed, coloured sphere on the R=8 grid,
    sdf values away from 0 (finite differences keep every sign)."""
    grid = make_grid(R)
    rng = np.random.default_rng(seed)
    v = grid.vertices.astype(np.float64)
    sdf = np.linalg.norm(v, axis=1) - radius
    sdf = np.where(np.abs(sdf) < 0.02, np.sign(sdf + 1e-9) * 0.02, sdf) * 2.0
    y = np.empty((len(v), 7))
    y[:, 0] = np.clip(sdf, -1, 1)
    y[:, 1:4] = rng.uniform(-0.3, 0.3, (len(v), 3))
    y[:, 4:7] = rng.uniform(-0.8, 0.8, (len(v), 3))
    return grid, torch.tensor(y, dtype=torch.float64)


@pytest.mark.parametrize("text", ["volume=0.9", "extent=1.2,0.8,1.0", "color=#3366cc"])
def test_term_gradient_matches_finite_differences_through_marching_tets(text):
    """surface_mode "sdf" (the fully differentiable marching): autograd against central
    differences on entries of every channel. "sign" (the written mesh, the default): exact
    against finite differences in deform and colour, and its straight-through sdf gradient
    is the "sdf" gradient at sdf = sign(sdf)."""
    grid, y = _channels()
    guidance = gd.Guidance.parse([text])
    rng = np.random.default_rng(1)
    eps = 1e-6

    def check(mode, y, channels):
        ctx = gd.GuideContext(Diffusion(), grid, deform_bound=2.0, surface_mode=mode)

        def loss(yy):
            ((_, value, _),) = gd.guidance_loss(guidance, ctx, yy)
            return value

        y = y.clone().requires_grad_(True)
        (g,) = torch.autograd.grad(loss(y), y)
        # the gradient reaches sdf, deform (positions) and, for colour, the colour channels
        touched = (g != 0).any(0)
        assert bool(touched[0]) and bool(touched[1:4].all())
        assert bool(touched[4:7].all()) == text.startswith("color")
        cols = torch.zeros(7, dtype=torch.bool)
        cols[list(channels)] = True
        active = torch.nonzero((g != 0) & cols)
        idle = torch.nonzero((g == 0) & cols)
        pick = torch.cat([active[rng.choice(len(active), min(40, len(active)), replace=False)],
                          idle[rng.choice(len(idle), 10, replace=False)]])
        E = torch.zeros((len(pick),) + y.shape, dtype=y.dtype)
        E[torch.arange(len(pick)), pick[:, 0], pick[:, 1]] = eps
        with torch.no_grad():
            fd = torch.stack([(loss(y + e) - loss(y - e)) / (2 * eps) for e in E])
        np.testing.assert_allclose(g[pick[:, 0], pick[:, 1]].numpy(), fd.numpy(),
                                   rtol=1e-5, atol=1e-9)
        return g

    check("sdf", y, range(7))
    g_sign = check("sign", y, range(1, 7))
    y_pm = y.clone()
    y_pm[:, 0] = torch.where(y[:, 0] < 0, -1.0, 1.0)
    g_at_pm = check("sdf", y_pm, range(1, 7))
    torch.testing.assert_close(g_sign, g_at_pm, rtol=1e-10, atol=1e-14)


def test_image_term_gradient_descends_through_the_renderer(tmp_path):
    """The image term through the project's renderer (float32, antialiased silhouettes): a
    small step against its gradient lowers the loss, and the gradient reaches the sdf."""
    from tetrapipe.flows.sample import guide_renderer

    grid, y_small = _channels(radius=0.45)
    _, y_big = _channels(radius=0.7)
    ctx = gd.GuideContext(Diffusion(), grid, deform_bound=2.0)
    render = guide_renderer(gd.parse_camera("front"), 48)
    with torch.no_grad():
        s = ctx.surface(ctx.raw_channels(y_big.float()))
        rgb, mask = render(s.verts, s.faces, s.feats)
    png = tmp_path / "target.png"
    rgba = np.concatenate([rgb.numpy(), mask.numpy()[..., None]], -1)
    Image.fromarray((rgba * 255).round().astype(np.uint8), "RGBA").save(png)
    guidance = gd.Guidance.parse([f"image={png},front"], renderer=guide_renderer, image_size=48)
    term = guidance.terms[0]
    assert term.camera.name == "front" and term.image.color is not None
    renders = {0: render}
    y = y_small.float().requires_grad_(True)
    ((_, loss, value),) = gd.guidance_loss(guidance, ctx, y, renders)
    (g,) = torch.autograd.grad(loss, y)
    assert float(g[:, 0].abs().sum()) > 0 and float(g[:, 4:7].abs().sum()) > 0
    step = 0.05 / float(g.abs().max())
    with torch.no_grad():
        ((_, after, _),) = gd.guidance_loss(guidance, ctx, y - step * g, renders)
    assert float(after) < float(loss.detach())
    assert 0.0 <= value["mask_iou"] < 1.0
    # a silhouette (grey) target has no colour part; the same target render gives ~0 loss
    Image.fromarray((mask.numpy() * 255).astype(np.uint8), "L").save(tmp_path / "sil.png")
    sil = gd.Guidance.parse([f"image={tmp_path / 'sil.png'},front"], renderer=guide_renderer,
                            image_size=48)
    assert sil.terms[0].image.color is None
    with torch.no_grad():
        ((_, same, v2),) = gd.guidance_loss(sil, ctx, y_big.float(), renders)
    assert float(same) < 1e-4 and v2["mask_iou"] > 0.99


# ---------------------------------------------------------------------------- the sampler hook
class _Const:
    """An x-predicting 'network': a fixed x_hat per step (the sphere channels below t_switch,
    all outside above it)."""

    def __init__(self, y, diffusion, logsnr_switch):
        self.y, self.dif, self.switch = y, diffusion, logsnr_switch

    def __call__(self, z, logsnr):
        out = self.y[None].to(z.dtype).expand_as(z).clone()
        if float(logsnr[0]) < self.switch:          # noisy steps: no surface at all
            out[..., 0] = 1.0
        return out


def test_a_step_without_surface_is_skipped_and_counted():
    grid, y = _channels()
    dif = Diffusion(DiffusionConfig(prediction="x"))
    steps = 6
    logsnr = logsnr_schedule(torch.linspace(1.0, 0.0, steps + 1, dtype=torch.float64),
                             dif.config).tolist()[:steps]
    switch = (logsnr[2] + logsnr[3]) / 2          # steps 0..2 have no surface, 3..5 do
    model = _Const(y.float(), dif, switch)
    ctx = gd.GuideContext(dif, grid, deform_bound=2.0)
    run = gd.GuideRun(gd.Guidance.parse(["volume=0.9"]), ctx)
    shape = (1, grid.num_vertices, 7)
    out = dif.sample(model, shape, steps, generator=torch.Generator().manual_seed(0), guide=run)
    assert torch.isfinite(out).all()
    assert run.skipped == 3 and run.applied == 3
    assert [r.get("skipped") for r in run.trace] == ["no surface"] * 3 + [None] * 3
    assert [r["step"] for r in run.trace] == list(range(6))
    np.testing.assert_allclose([r["t"] for r in run.trace], 1 - np.arange(6) / 6)
    for r in run.trace[3:]:
        assert r["weight"] == 1.0 and r["loss"] == pytest.approx(r["terms"]["volume"]["loss"])
    # a guide that only runs where there is no surface changes nothing
    run2 = gd.GuideRun(gd.Guidance.parse(["volume=0.9"], schedule=gd.Schedule(t_min=0.6)), ctx)
    out2 = dif.sample(model, shape, steps, generator=torch.Generator().manual_seed(0), guide=run2)
    ref = dif.sample(model, shape, steps, generator=torch.Generator().manual_seed(0))
    assert run2.skipped == 3 and run2.applied == 0 and torch.equal(out2, ref)
    # and the guided run's last x_hat was moved (the step did something)
    assert not torch.equal(out, ref)
    s = run.summary()
    # the 'network' ignores z: every guided step sees the same x_hat, hence the same loss
    assert s["applied"] == 3 and s["skipped"] == 3 and s["last_loss"] == s["first_loss"] > 0


def test_schedule_and_parse():
    sch = gd.Schedule(t_max=0.5, ramp="linear")
    assert sch(0.8) == 0.0 and sch(0.5) == 0.0 and sch(0.25) == pytest.approx(0.5) and sch(0.0) == 1.0
    assert gd.Schedule()(1.0) == 1.0 and gd.Schedule(t_max=0.3)(0.31) == 0.0
    for bad in (dict(t_max=1.5), dict(t_min=0.6, t_max=0.5), dict(ramp="cubic")):
        with pytest.raises(ValueError):
            gd.Schedule(**bad)
    t = gd.parse_term("volume=0.5@2")
    assert (t.kind, t.target, t.weight) == ("volume", (0.5,), 2.0)
    t = gd.parse_term(" extent = 1, 0.5 ,0.8 ")
    assert t.target == (1.0, 0.5, 0.8) and t.weight == 1.0
    t = gd.parse_term("color=#FF8000@0.25")
    assert t.target == pytest.approx((1.0, 128 / 255, 0.0)) and t.weight == 0.25
    cam = gd.parse_camera("90:0:2")
    np.testing.assert_allclose(cam.eye, [2, 0, 0], atol=1e-12)
    assert gd.parse_camera("").eye is None and gd.parse_camera("top").direction == (0, 1, 0)
    g = gd.Guidance.parse(["volume=1@0", "color=#ffffff@0"], weight=3)
    assert not g.active and gd.Guidance.parse(["volume=1"], weight=0).active is False
    assert gd.Guidance.parse(["volume=1@0", "color=#ffffff"]).active


# ---------------------------------------------------------------------------- on a trained model
@pytest.fixture(scope="module")
def toy_run(tmp_path_factory):
    """The toy TetUNet (toy model preset at R=16) trained a few steps on synthetic spheres."""
    root = tmp_path_factory.mktemp("guide")
    out = write_dataset(root / "out", shapes=2, resolution=16)
    tr.train(out, root / "run", cfg(steps=4, batch_size=2), ModelConfig.toy().at_resolution(16))
    return root / "run"


def _arrays(doc):
    out = []
    for e in doc["samples"]:
        with np.load(e["npz"]) as z:
            out.append({k: z[k].copy() for k in ("sdf", "deform", "color")})
    return out


def test_weight_zero_is_the_unguided_sampler_bit_for_bit(toy_run, tmp_path):
    kw = dict(count=2, steps=6, seed=3, preview=False)
    plain = sm.sample(toy_run, tmp_path / "plain", **kw)
    for k, g in enumerate([gd.Guidance.parse(["volume=0.8", "color=#ff0000"], weight=0.0),
                           gd.Guidance.parse(["volume=0.8@0"]),
                           # installed, but its schedule never reaches the sampler's times
                           gd.Guidance.parse(["volume=0.8"], schedule=gd.Schedule(t_max=0.1))]):
        doc = sm.sample(toy_run, tmp_path / f"g{k}", guide=g, eta=1.0, **kw)
        for a, b in zip(_arrays(plain), _arrays(doc)):
            for name in a:
                np.testing.assert_array_equal(a[name], b[name])
        assert doc["guide"]["weight"] == g.weight and doc["guide_skipped"] == 0
    assert "guidance" not in doc["samples"][0] or doc["samples"][0]["guidance"]["applied"] == 0
    # a real weight does change them
    doc = sm.sample(toy_run, tmp_path / "g", guide=gd.Guidance.parse(["volume=0.8"]), **kw)
    assert not np.array_equal(_arrays(plain)[0]["sdf"], _arrays(doc)[0]["sdf"])


def test_guided_sample_moves_the_volume_towards_the_target(toy_run, tmp_path):
    kw = dict(count=2, steps=8, seed=0, preview=False)
    plain = sm.sample(toy_run, tmp_path / "plain", **kw)
    ratios = []
    for factor in (0.5, 2.0):
        for e0 in plain["samples"]:
            target = max(abs(e0["measures"]["volume"]), 0.05) * factor
            doc = sm.sample(toy_run, tmp_path / f"g{factor}", count=1, steps=8, seed=e0["seed"],
                            preview=False, guide=gd.Guidance.parse([f"volume={target}"]))
            e = doc["samples"][0]
            before = abs(e0["measures"]["volume"] - target)
            after = abs(e["measures"]["volume"] - target)
            ratios.append(after / before)
            g = e["guidance"]
            assert g["applied"] + g["skipped"] == 8 and len(g["trace"]) == 8
            assert all(set(r) >= {"step", "t", "weight"} for r in g["trace"])
    # each guided sample is nearer its target than the unguided one of its seed
    assert max(ratios) < 1.0 and float(np.mean(ratios)) < 0.6, ratios


def test_guided_colour_moves_the_mean_colour(toy_run, tmp_path):
    plain = sm.sample(toy_run, tmp_path / "plain", count=1, steps=8, seed=5, preview=False)
    doc = sm.sample(toy_run, tmp_path / "g", count=1, steps=8, seed=5, preview=False,
                    guide=gd.Guidance.parse(["color=#e01010"]))
    tgt = np.array([0xe0, 0x10, 0x10]) / 255
    d0 = np.linalg.norm(np.array(plain["samples"][0]["measures"]["color"]) - tgt)
    d1 = np.linalg.norm(np.array(doc["samples"][0]["measures"]["color"]) - tgt)
    assert d1 < 0.5 * d0


# ---------------------------------------------------------------------------- CLI
@pytest.mark.parametrize("bad, why", [
    ("volum=1", "unknown term 'volum'"), ("volume", "TERM=VALUE"), ("volume=-1", "> 0"),
    ("volume=abc", "not a number"), ("volume=1@-2", "weight must be >= 0"),
    ("volume=1@x", "not a number"), ("extent=1,2", "X,Y,Z"), ("extent=1,0,1", "> 0"),
    ("color=red", "#rrggbb"), ("volume=nan", "not finite"), ("image=/nonexistent.png", "not found"),
    ("volume=", "no value"),
])
def test_cli_refuses_bad_guide_terms_with_exit_2(tmp_path, bad, why):
    res = CliRunner().invoke(app, ["sample", str(tmp_path / "run"), str(tmp_path / "out"),
                                   "--guide", "volume=0.5", "--guide", bad])
    assert res.exit_code == 2, res.output
    assert why in res.output and "--guide" in res.output
    assert not (tmp_path / "out").exists()


def test_cli_refuses_bad_cameras_weights_and_schedules(tmp_path):
    (tmp_path / "t.png").write_bytes(b"not a png")
    Image.new("RGB", (8, 8), (255, 0, 0)).save(tmp_path / "ok.png")
    for args, why in ((["--guide", f"image={tmp_path / 't.png'}"], "not a readable picture"),
                      (["--guide", f"image={tmp_path / 'ok.png'},sideways"], "bad camera"),
                      (["--guide", "volume=1", "--guide-weight", "-1"], "guide weight"),
                      (["--guide", "volume=1", "--guide-tmax", "2"], "t_max"),
                      (["--guide", "volume=1", "--guide-ramp", "cubic"], "cubic")):
        res = CliRunner().invoke(app, ["sample", str(tmp_path / "run"), str(tmp_path / "out"), *args])
        assert res.exit_code == 2 and why in res.output, (args, res.output)


def test_cli_guided_sample_json_trace(toy_run, tmp_path, prefect_harness):
    res = CliRunner().invoke(app, ["sample", str(toy_run), str(tmp_path / "s"), "--count", "1",
                                   "--steps", "4", "--guide", "volume=0.6@2", "--guide", "color=#2040ff",
                                   "--guide-weight", "0.5", "--guide-tmax", "0.8", "--json"])
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    assert doc["guide"]["weight"] == 0.5 and doc["guide"]["schedule"]["t_max"] == 0.8
    assert [(t["kind"], t["weight"]) for t in doc["guide"]["terms"]] == [("volume", 2.0), ("color", 1.0)]
    trace = doc["samples"][0]["guidance"]["trace"]
    # t = 1 is outside the schedule: steps 1..3 (t = 0.75, 0.5, 0.25) are guided
    assert [r["step"] for r in trace] == [1, 2, 3]
    for r in trace:
        if "skipped" not in r:
            assert r["weight"] == 0.5 and set(r["terms"]) == {"volume", "color"}
            assert r["loss"] == pytest.approx(2 * r["terms"]["volume"]["loss"] + r["terms"]["color"]["loss"])
    assert "guided" in res.output and "skipped" in res.output

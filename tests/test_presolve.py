"""The fast preset's geometric pre-solve and exact surface loss, against analytic references."""
import numpy as np
import pytest
import torch
import trimesh

from tetrapipe.fitting import presolve as ps
from tetrapipe.fitting.config import FitConfig
from tetrapipe.fitting.losses import surface_loss
from tetrapipe.fitting.oracle import oracle_mesh
from tetrapipe.pipeline.grid import make_grid
from tetrapipe.pipeline.marching import MarchingTets
from tetrapipe.pipeline.sdf import signed_distance
from tetrapipe.pipeline.surface_metrics import surface_metrics

R_SPHERE = 0.6


@pytest.fixture(scope="module")
def sphere():
    m = trimesh.creation.icosphere(subdivisions=5, radius=R_SPHERE)
    return np.asarray(m.vertices), np.asarray(m.faces)


@pytest.fixture(scope="module")
def grid():
    return make_grid(24)


def _radial_error(v):
    return np.abs(np.linalg.norm(v, axis=1) - R_SPHERE)


def test_projection_puts_the_sign_fixed_surface_on_a_sphere(sphere, grid):
    """Midpoints of crossing edges land on the sphere (analytic distance ||p| - r|), much closer
    than the oracle's linear interpolation, and the deformation respects its bound."""
    v, f = sphere
    h = grid.spacing
    sdf = signed_distance(v, f, grid.vertices).astype(np.float32)
    inside = sdf < 0
    zero = np.zeros((len(grid.vertices), 3))
    mt = MarchingTets.from_grid(grid)
    gv = torch.from_numpy(grid.vertices.astype(np.float32))
    mv0, mf0, _ = ps.marched_midpoints(mt, gv, torch.zeros(len(gv), 3), torch.from_numpy(inside))
    gt_pts = trimesh.sample.sample_surface(trimesh.Trimesh(v, f), 20_000, seed=0)[0]
    bound = 2 * h * 0.98
    D, res = ps.project_deformation(grid.vertices, grid.edges, inside, zero, v, f, bound=bound,
                                    trim=1.5 * h, gt_points=gt_pts, surface_faces=mf0)
    assert np.abs(D).max() <= bound + 1e-12
    assert res[-1] < 0.2 * res[0]                       # the ICP rounds converge
    mv, mf, _ = ps.marched_midpoints(mt, gv, torch.from_numpy(D.astype(np.float32)),
                                     torch.from_numpy(inside))
    np.testing.assert_array_equal(mf, mf0)              # same topology: only positions move
    assert _radial_error(mv).mean() < 0.1 * _radial_error(mv0).mean()   # 0.064x measured
    ov, of, _ = oracle_mesh(type("S", (), {"vertices": v, "faces": f,
                                           "color_at_points": lambda self, p: np.zeros((len(p), 3))})(),
                            grid, sdf)
    m_fit = surface_metrics(mv, mf, v, f, h, n_samples=30_000)
    m_orc = surface_metrics(ov, of, v, f, h, n_samples=30_000)
    assert m_fit["chamfer_l1"] < 0.5 * m_orc["chamfer_l1"]


def test_colour_least_squares_reproduces_a_linear_colour_field(sphere, grid):
    """GT colour c(x) = (x + 1) / 2 per axis: linear, so the marched surface can carry it
    exactly up to the facet error; the nearest-point prior at the grid vertices cannot (they
    sit off the surface)."""
    v, f = sphere
    sdf = signed_distance(v, f, grid.vertices).astype(np.float32)
    inside = sdf < 0
    mt = MarchingTets.from_grid(grid)
    gv = torch.from_numpy(grid.vertices.astype(np.float32))
    mv, mf, ve = ps.marched_midpoints(mt, gv, torch.zeros(len(gv), 3), torch.from_numpy(inside))
    pts = trimesh.sample.sample_surface(trimesh.Trimesh(v, f), 60_000, seed=1)[0]
    field = lambda p: np.clip((np.asarray(p) / R_SPHERE + 1) / 2, 0, 1)
    prior = np.full((len(gv), 3), 0.5, np.float32)   # a flat grey prior: the solve does all the work
    col = ps.solve_colors(mv, mf, ve, grid.edges, len(gv), pts, field(pts), prior)
    assert col.shape == (len(gv), 3) and col.dtype == np.float32
    ends = grid.edges[ve]
    surf = 0.5 * (col[ends[:, 0]] + col[ends[:, 1]])
    want = field(mv / np.linalg.norm(mv, axis=1, keepdims=True) * R_SPHERE)  # colour seen there
    err, grey = np.abs(surf - want).mean(), np.abs(0.5 - want).mean()
    assert err < 0.05 * grey
    off = np.setdiff1d(np.arange(len(gv)), ends.ravel())
    np.testing.assert_array_equal(col[off], prior[off])  # off the surface: the prior, untouched


def test_parity_sign_keeps_an_enclosed_part():
    """A sphere inside a sphere (both outward): |w| = 2 in the inner one. The threshold sign
    calls it inside the outer solid (its surface vanishes); the parity sign makes it a cavity,
    so the grid carries the inner surface too."""
    outer = trimesh.creation.icosphere(subdivisions=3, radius=0.8)
    inner = trimesh.creation.icosphere(subdivisions=3, radius=0.35)
    v = np.concatenate([outer.vertices, inner.vertices])
    f = np.concatenate([outer.faces, inner.faces + len(outer.vertices)])
    pts = np.array([[0.0, 0, 0], [0.55, 0, 0], [0.9, 0, 0], [0, 0.1, 0.1]])
    par = ps.parity_sdf(v, f, pts)
    thr = signed_distance(v, f, pts)
    assert list(par < 0) == [False, True, False, False]
    assert list(thr < 0) == [True, True, False, True]
    np.testing.assert_allclose(np.abs(par), np.abs(thr), rtol=1e-6)
    # a simple solid: the same sign as the threshold rule
    q = np.random.default_rng(0).uniform(-1, 1, (500, 3))
    assert ((ps.parity_sdf(outer.vertices, outer.faces, q) < 0)
            == (signed_distance(outer.vertices, outer.faces, q) < 0)).all()


def test_open_sheet_gets_an_inside_band_and_closed_shapes_none(grid):
    h = grid.spacing
    xy = np.array([[-0.5, -0.5, 0.013], [0.5, -0.5, 0.013], [0.5, 0.5, 0.013], [-0.5, 0.5, 0.013]])
    sheet_v, sheet_f = trimesh.remesh.subdivide_to_size(xy, np.array([[0, 1, 2], [0, 2, 3]]), 0.1)
    assert ps.open_faces(sheet_v, sheet_f, 0.25 * h).all()
    sdf = signed_distance(sheet_v, sheet_f, grid.vertices).astype(np.float32)
    band, frac = ps.open_band_sdf(sheet_v, sheet_f, grid.vertices, sdf, tau=h, eps=0.25 * h)
    assert frac == pytest.approx(1.0)
    d = np.abs(grid.vertices[:, 2] - 0.013)
    over = (np.abs(grid.vertices[:, :2]) < 0.45).all(1)
    assert (band[over & (d < 0.9 * h)] < 0).all() and (band[over & (d > 1.1 * h)] > 0).all()
    assert (sdf[over] >= 0).sum() > 0.9 * over.sum()     # the plain sign had (almost) nothing inside
    box = trimesh.creation.box(extents=(1, 1, 1))
    assert not ps.open_faces(box.vertices, box.faces, 0.25 * h).any()
    bsdf = signed_distance(box.vertices, box.faces, grid.vertices).astype(np.float32)
    b2, bfrac = ps.open_band_sdf(box.vertices, box.faces, grid.vertices, bsdf, tau=h, eps=0.25 * h)
    assert bfrac == 0.0 and np.array_equal(b2, bsdf)


def test_surface_loss_is_the_mean_distance_both_ways_and_pulls_towards_the_gt():
    plane_v = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], float)
    plane_f = np.array([[0, 1, 2], [0, 2, 3]])
    sv, sf = trimesh.remesh.subdivide_to_size(plane_v * 0.5, plane_f, 0.2)
    d = 0.01
    verts = torch.tensor(sv + [0, 0, d], dtype=torch.float64, requires_grad=True)
    gt_pts = np.random.default_rng(0).uniform(-0.4, 0.4, (500, 3)) * [1, 1, 0]
    loss = surface_loss(verts, torch.from_numpy(sf), plane_v, plane_f, gt_pts, trim=0.1)
    assert float(loss.detach()) == pytest.approx(2 * d, rel=1e-6)      # d from each side
    loss.backward()
    assert (verts.grad[:, 2] > 0).all() and torch.allclose(verts.grad[:, :2], torch.zeros(1, dtype=torch.float64), atol=1e-12)
    same = torch.tensor(sv, dtype=torch.float64, requires_grad=True)
    assert float(surface_loss(same, torch.from_numpy(sf), plane_v, plane_f, gt_pts, trim=0.1)) < 1e-5
    # a prebuilt GT index gives the very same loss (the fit builds it once)
    from tetrapipe.pipeline.surface_metrics import TriangleIndex
    again = surface_loss(verts.detach().requires_grad_(True), torch.from_numpy(sf), plane_v,
                         plane_f, gt_pts, trim=0.1, gt_index=TriangleIndex(plane_v, plane_f))
    assert float(again.detach()) == float(loss.detach())
    # pairs beyond `trim` are left out
    far = torch.tensor(sv + [0, 0, 0.5], dtype=torch.float64, requires_grad=True)
    assert float(surface_loss(far, torch.from_numpy(sf), plane_v, plane_f, gt_pts, trim=0.1)) == 0.0


def test_new_fields_leave_the_other_presets_hashes_as_they_were():
    """Records made before the fast preset existed keep their keys (no rebuild on upgrade):
    these are the hashes main computed for the three presets before the fields were added."""
    assert FitConfig.toy().hash() == "dc895426ca0059da"
    assert FitConfig.smoke().hash() == "57281e05de0e8194"
    assert FitConfig.paper().hash() == "75b8ef8a5c69dcc8"
    assert FitConfig.fast().hash() != FitConfig.fast(presolve=False).hash()
    assert FitConfig.fast().resolution == 128

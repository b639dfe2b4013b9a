import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from tetrapipe.fitting.losses import (
    chamfer_loss,
    sample_mesh_points,
    sdf_reg_loss,
    umbrella_laplacian,
    weighted_sum,
)


def test_sdf_reg_zero_without_sign_change_and_pushes_to_agreement():
    edges = torch.tensor([[0, 1], [1, 2]])
    sdf = torch.tensor([1.0, 2.0, 3.0], requires_grad=True)
    assert float(sdf_reg_loss(sdf, edges).detach()) == 0.0
    sdf = torch.tensor([0.5, -0.5, -1.0], requires_grad=True)
    loss = sdf_reg_loss(sdf, edges)
    assert float(loss.detach()) > 0
    loss.backward()
    # gradient descent moves vertex 0 towards vertex 1's (negative) sign and vice versa
    assert sdf.grad[0] > 0 and sdf.grad[1] < 0
    assert sdf.grad[2] == 0  # edge (1,2) has no sign change


def test_umbrella_laplacian_octahedron():
    v = torch.tensor([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]],
                     dtype=torch.float64)
    f = torch.tensor([[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4],
                      [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]])
    # each vertex's 4 neighbours average to the origin: |lap|^2 = |v|^2 = 1
    assert float(umbrella_laplacian(v, f)) == pytest.approx(1.0)
    assert float(umbrella_laplacian(2 * v + 5, f)) == pytest.approx(4.0)


def test_sample_mesh_points_on_surface_and_differentiable():
    v = torch.tensor([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], dtype=torch.float32,
                     requires_grad=True)
    f = torch.tensor([[0, 1, 2], [0, 2, 3]])
    p = sample_mesh_points(v, f, 5000, generator=torch.Generator().manual_seed(0))
    assert p.shape == (5000, 3)
    assert torch.all(p[:, 2] == 0) and p[:, :2].min() >= 0 and p[:, :2].max() <= 1
    # area-weighted on two equal triangles: the mean is the square's centre
    assert torch.allclose(p[:, :2].mean(0), torch.tensor([0.5, 0.5]), atol=0.02)
    p.sum().backward()
    assert v.grad.abs().sum() > 0


def test_chamfer_matches_brute_force():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(300, 3)).astype(np.float32)
    b = rng.normal(size=(200, 3)).astype(np.float32)
    d2 = ((a[:, None] - b[None]) ** 2).sum(-1)
    ref = d2.min(1).mean() + d2.min(0).mean()
    got = chamfer_loss(torch.from_numpy(a), b, cKDTree(b))
    assert float(got) == pytest.approx(ref, rel=1e-5)


def test_weighted_sum_ignores_unweighted_terms():
    t = {"a": torch.tensor(2.0), "b": torch.tensor(3.0)}
    assert float(weighted_sum(t, {"a": 0.5})) == pytest.approx(1.0)

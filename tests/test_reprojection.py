"""Part 3 of the method: M_sparse selection, N_s drawing, the reprojection loss of eq. 9."""
import numpy as np
import torch

from ctnerf_lite.ctnerf import (
    SceneBox,
    TriPlaneField,
    compose_update,
    draw_correspondences,
    epipolar_error,
    reproject,
    reprojection_error,
    reprojection_loss,
    select_sparse,
)
from data_tools.synth import true_matches


def test_reprojection_with_gt_depth_and_poses_is_near_zero(orbit_small):
    """GT correspondences (ray cast) vs reprojection through the *stored depth map* at pixel centres."""
    imgs, deps, K, c2w = orbit_small
    rng = np.random.default_rng(0)
    ij = np.stack([rng.integers(0, 120, 2000), rng.integers(0, 160, 2000)], 1)
    q = ij[:, ::-1] + 0.5  # pixel centres (u, v)
    p_true, _, vis = true_matches(q, K, c2w[4], c2w[5])
    z = deps[4][ij[:, 0], ij[:, 1]]  # the depth map as written to depth/*.npy
    t = lambda a: torch.tensor(a, dtype=torch.float64)  # noqa: E731
    p_hat = reproject(t(q[vis]), t(z[vis]), t(c2w[4]), t(c2w[5]), t(K))
    loss = reprojection_error(p_hat, t(p_true[vis]), torch.ones(int(vis.sum()), dtype=torch.float64))
    assert vis.sum() > 1000 and float(loss) <= 0.05


def _problem(seed=0):
    g = torch.Generator().manual_seed(seed)
    K = torch.tensor([[100.0, 0, 64], [0, 100.0, 48], [0, 0, 1]], dtype=torch.float64)
    c2w1 = torch.eye(4, dtype=torch.float64)
    c2w2 = compose_update(c2w1, torch.tensor([0.3, 0.0, 0.05, 0.0, -0.1, 0.02], dtype=torch.float64))
    q = torch.rand(30, 2, generator=g, dtype=torch.float64) * torch.tensor([128.0, 96.0])
    z = torch.rand(30, generator=g, dtype=torch.float64) * 3 + 2
    p = reproject(q, z, c2w1, c2w2, K) + torch.randn(30, 2, generator=g, dtype=torch.float64) * 2  # off by ~2 px
    conf = torch.rand(30, generator=g, dtype=torch.float64) * 0.8 + 0.2
    return K, c2w1, c2w2, q, z, p, conf


def test_reprojection_gradients_match_finite_differences():
    K, c2w1, c2w2, q, z, p, conf = _problem()

    def loss(xi1, xi2, zz):
        return reprojection_error(reproject(q, zz, compose_update(c2w1, xi1), compose_update(c2w2, xi2), K), p, conf)

    xi1 = torch.zeros(6, dtype=torch.float64, requires_grad=True)
    xi2 = torch.zeros(6, dtype=torch.float64, requires_grad=True)
    zz = z.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(loss, (xi1, xi2, zz), eps=1e-7, atol=1e-5)
    # capped variant too
    capped = lambda a, b, c: reprojection_error(  # noqa: E731
        reproject(q, c, compose_update(c2w1, a), compose_update(c2w2, b), K), p, conf, cap=3.0)
    assert torch.autograd.gradcheck(capped, (xi1, xi2, zz), eps=1e-7, atol=1e-5)


def test_gradients_reach_both_poses_and_the_field():
    torch.manual_seed(0)
    f = TriPlaneField((8, 16), 2, 16)
    box = SceneBox(torch.zeros(3), 6.0)
    K = torch.tensor([[40.0, 0, 32], [0, 40.0, 24], [0, 0, 1]])
    xi1 = torch.zeros(6, requires_grad=True)
    xi2 = torch.zeros(6, requires_grad=True)
    c2w2_0 = compose_update(torch.eye(4), torch.tensor([0.2, 0, 0, 0, -0.05, 0]))
    q = torch.rand(64, 2) * torch.tensor([64.0, 48.0])
    p = q + torch.tensor([-5.0, 0.5])
    loss, p_hat, z = reprojection_loss(f, q, p, torch.ones(64), compose_update(torch.eye(4), xi1),
                                       compose_update(c2w2_0, xi2), K, box, 0.5, 8.0, 16)
    loss.backward()
    assert xi1.grad.abs().sum() > 0 and xi2.grad.abs().sum() > 0
    assert sum(float(pl.grad.abs().sum()) for pl in f.planes) > 0
    assert p_hat.shape == (64, 2) and z.shape == (64,)


def test_select_sparse_and_draw():
    rng = np.random.default_rng(0)
    q, p = rng.random((500, 2)), rng.random((500, 2))
    conf = rng.random(500)
    q2, p2, c2 = select_sparse(q, p, conf, n_m=100, t_m=0.2)
    assert len(q2) == 100 and (c2 > 0.2).all()
    q3, _, c3 = select_sparse(q, p, conf, n_m=10000, t_m=0.2)
    assert len(q3) == int((conf > 0.2).sum())
    pairs = [tuple(torch.tensor(a) for a in (q2, p2, c2))] * 4
    drawn = draw_correspondences(pairs, 256, torch.Generator().manual_seed(0))
    assert [len(d[0]) for d in drawn] == [64] * 4  # N_s = 256 / len(E)


def test_epipolar_error_zero_on_truth_scale_free_and_gradients():
    """The Sampson term (beyond the paper): ~0 for exact matches, blind to the global scale, grows with a
    rotation error, and its gradients agree with finite differences."""
    K, c2w1, c2w2, q, z, _, conf = _problem()
    p = reproject(q, z, c2w1, c2w2, K)  # exact matches
    M = len(q)
    P1, P2 = c2w1.expand(M, 4, 4), c2w2.expand(M, 4, 4)
    assert float(epipolar_error(q, p, conf, P1, P2, K)) < 1e-3
    P1s, P2s = P1.clone(), P2.clone()
    P1s[:, :3, 3] *= 3.0
    P2s[:, :3, 3] *= 3.0
    assert float(epipolar_error(q, p, conf, P1s, P2s, K)) < 1e-3
    turned = compose_update(c2w2, torch.tensor([0, 0, 0, 0.01, 0, 0], dtype=torch.float64)).expand(M, 4, 4)
    assert float(epipolar_error(q, p, conf, P1, turned, K)) > 0.2  # 0.57 deg of pitch: ~1 px across the epipolar lines

    p_noisy = p + torch.randn(M, 2, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    loss = lambda a, b: epipolar_error(  # noqa: E731
        q, p_noisy, conf, compose_update(c2w1, a).expand(M, 4, 4), compose_update(c2w2, b).expand(M, 4, 4), K)
    xi1 = torch.zeros(6, dtype=torch.float64, requires_grad=True)
    xi2 = torch.zeros(6, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(loss, (xi1, xi2), eps=1e-7, atol=1e-5)


def test_epipolar_error_without_baseline_is_zero_and_finite():
    """A new pose started at P_{i-1} has no baseline: the term must be 0 with finite gradients, not NaN."""
    K, c2w1, _, q, z, p, conf = _problem()
    xi = torch.zeros(6, dtype=torch.float64, requires_grad=True)
    M = len(q)
    loss = epipolar_error(q, p, conf, c2w1.expand(M, 4, 4), compose_update(c2w1, xi).expand(M, 4, 4), K)
    loss.backward()
    assert float(loss) == 0.0 and torch.isfinite(xi.grad).all()

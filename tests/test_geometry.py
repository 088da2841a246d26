"""Part 1 of the method: se(3), projection, rays, Sim(3) alignment, pose errors."""
import numpy as np
import pytest
import torch
from kornia.geometry.liegroup import So3

from ctnerf_lite.ctnerf import (
    align_sim3,
    alignment_rotation_sd_deg,
    backproject,
    compose_update,
    pixel_grid,
    pixel_rays,
    pose_errors,
    project,
    relative_rotation_errors_deg,
    rotation_averaging,
    rotation_error_deg,
    se3_exp,
    skew,
    so3_exp,
    so3_log,
)


def _twist_matrix(xi):
    """The 4x4 Lie-algebra matrix of a twist (rho, omega): its matrix exponential *is* the SE(3) exp."""
    M = torch.zeros(*xi.shape[:-1], 4, 4, dtype=xi.dtype)
    M[..., :3, :3] = skew(xi[..., 3:])
    M[..., :3, 3] = xi[..., :3]
    return M


@pytest.mark.parametrize("batch", [1, 2, 7])
def test_so3_exp_matches_kornia(batch):
    w = torch.randn(batch, 3, dtype=torch.float64)
    assert torch.allclose(so3_exp(w), So3.exp(w).matrix(), atol=1e-10)


@pytest.mark.parametrize("scale", [1e-9, 1e-4, 0.3, 2.5])
def test_se3_exp_matches_matrix_exponential(scale):
    xi = torch.randn(5, 6, dtype=torch.float64) * scale
    assert torch.allclose(se3_exp(xi), torch.linalg.matrix_exp(_twist_matrix(xi)), atol=1e-10)


def test_exp_log_round_trip():
    w = torch.randn(20, 3, dtype=torch.float64)
    w = w / w.norm(dim=-1, keepdim=True) * torch.rand(20, 1, dtype=torch.float64) * 3.0  # angles < pi
    assert torch.allclose(so3_log(so3_exp(w)), w, atol=1e-7)
    R = so3_exp(w)
    assert torch.allclose(R @ R.transpose(-1, -2), torch.eye(3, dtype=torch.float64).expand(20, 3, 3), atol=1e-12)


def test_se3_exp_gradcheck_at_zero_and_away():
    for xi in (torch.zeros(2, 6, dtype=torch.float64), torch.randn(2, 6, dtype=torch.float64)):
        xi.requires_grad_(True)
        assert torch.autograd.gradcheck(se3_exp, (xi,))
    g = torch.zeros(1, 6, dtype=torch.float64, requires_grad=True)
    se3_exp(g).sum().backward()
    assert torch.isfinite(g.grad).all()


def test_compose_update_is_in_camera_frame():
    c2w0 = se3_exp(torch.randn(6, dtype=torch.float64))
    xi = torch.tensor([0.1, 0, 0, 0, 0, 0], dtype=torch.float64)  # move 0.1 along the camera's own x
    c2w = compose_update(c2w0, xi)
    assert torch.allclose(c2w[:3, 3] - c2w0[:3, 3], 0.1 * c2w0[:3, 0], atol=1e-12)


def _camera(seed=0):
    g = torch.Generator().manual_seed(seed)
    c2w = se3_exp(torch.randn(6, generator=g, dtype=torch.float64) * 0.5)
    K = torch.tensor([[100.0, 0, 64.0], [0, 110.0, 48.0], [0, 0, 1]], dtype=torch.float64)
    return c2w, K


def test_project_backproject_round_trip():
    c2w, K = _camera()
    uv = torch.rand(50, 2, dtype=torch.float64) * torch.tensor([128.0, 96.0])
    z = torch.rand(50, dtype=torch.float64) * 5 + 0.5
    X = backproject(uv, z, c2w, K)
    uv2, z2 = project(X, c2w, K)
    assert torch.allclose(uv2, uv, atol=1e-9) and torch.allclose(z2, z, atol=1e-12)


def test_project_matches_pinhole_formula():
    c2w, K = _camera(1)
    X = torch.randn(10, 3, dtype=torch.float64) + c2w[:3, 3] + 3 * c2w[:3, 2]
    xc = (torch.linalg.inv(c2w) @ torch.cat([X, torch.ones(10, 1, dtype=torch.float64)], 1).T).T[:, :3]
    ref = (xc @ K.T)[:, :2] / xc[:, 2:]
    uv, z = project(X, c2w, K)
    assert torch.allclose(uv, ref, atol=1e-10) and torch.allclose(z, xc[:, 2], atol=1e-12)


def test_rays_are_parametrised_by_z_depth():
    c2w, K = _camera(2)
    uv = pixel_grid(8, 6, torch.float64)
    assert torch.equal(uv[0], torch.tensor([0.5, 0.5], dtype=torch.float64))  # pixel centres at +0.5
    assert torch.equal(uv[-1], torch.tensor([7.5, 5.5], dtype=torch.float64))
    o, d = pixel_rays(uv, c2w, K)
    t = 2.7
    uv2, z = project(o + t * d, c2w, K)
    assert torch.allclose(z, torch.full_like(z, t), atol=1e-12) and torch.allclose(uv2, uv, atol=1e-9)
    # the principal point's ray is the optical axis (OpenCV z forward)
    o, d = pixel_rays(K[:2, 2][None], c2w, K)
    assert torch.allclose(d[0], c2w[:3, 2], atol=1e-12)


def _trajectory(n=20, seed=0):
    from data_tools.synth import trajectory

    return trajectory("free", n, seed)


def _random_sim3(seed=0):
    r = np.random.default_rng(seed)
    R = so3_exp(torch.tensor(r.normal(0, 1, 3))).numpy()
    return r.uniform(0.2, 5.0), R, r.normal(0, 3, 3)


def test_align_sim3_recovers_a_random_similarity():
    gt = _trajectory()
    s, R, t = _random_sim3()
    # est = inverse similarity applied to gt, so that aligning est to gt must find (s, R, t)
    est = gt.copy()
    est[:, :3, :3] = R.T @ gt[:, :3, :3]
    est[:, :3, 3] = (gt[:, :3, 3] - t) @ R / s
    sim = align_sim3(est, gt)
    assert abs(sim.s - s) < 1e-6 and np.abs(sim.R - R).max() < 1e-6 and np.abs(sim.t - t).max() < 1e-6
    err = pose_errors(est, gt)
    assert err["rot_mean"] < 1e-6 and err["trans_mean"] < 1e-6


def test_align_sim3_reports_added_noise():
    gt = _trajectory(200, seed=1)
    s, R, t = _random_sim3(1)
    sigma = 0.02
    est = gt.copy()
    noisy = gt[:, :3, 3] + np.random.default_rng(2).normal(0, sigma, (200, 3))
    est[:, :3, :3] = R.T @ gt[:, :3, :3]
    est[:, :3, 3] = (noisy - t) @ R / s
    err = pose_errors(est, gt)
    expected = sigma * np.sqrt(8 / np.pi)  # mean norm of a 3D Gaussian: ~1.596 sigma
    assert err["trans_mean"] == pytest.approx(expected, rel=0.05)  # measured 0.7 % off
    assert err["rot_mean"] < 0.25  # the alignment's rotation is fitted to noisy centres: measured 0.09 deg
    assert err["trans_rel"] == pytest.approx(err["trans_mean"] / err["extent"])


def test_pose_errors_rotation_in_degrees():
    gt = _trajectory(10)
    est = gt.copy()
    est[3, :3, :3] = est[3, :3, :3] @ so3_exp(torch.tensor([0.0, np.radians(2.0), 0.0])).numpy()
    err = pose_errors(est, gt)
    assert err["rot_deg"][3] == pytest.approx(2.0, abs=1e-6)
    assert np.delete(err["rot_deg"], 3).max() < 1e-6


def _cameras_at(C):
    """Cameras (identity orientation) at centres C [N,3]."""
    P = np.tile(np.eye(4), (len(C), 1, 1))
    P[:, :3, 3] = C
    return P


@pytest.mark.parametrize("shape", ["shallow arc", "ring"])
def test_alignment_rotation_sd_predicts_the_spread_of_fits(shape):
    """Monte Carlo reference: fit noisy copies of the same centres many times; the turn of the fitted rotation
    about its worst-constrained axis spreads as alignment_rotation_sd_deg says (within sampling error)."""
    u = np.linspace(-1, 1, 8)
    if shape == "shallow arc":  # nearly a line along x: the turn about x is loose
        C = np.stack([3 * u, 0.08 * (1 - u ** 2), 0.03 * u ** 3], 1)
    else:
        th = np.pi * (u + 1)
        C = np.stack([2 * np.cos(th), 2 * np.sin(th), 0.3 * np.sin(2 * th)], 1)
    gt = _cameras_at(C)
    Yc = C - C.mean(0)
    w_eig, V = np.linalg.eigh((Yc ** 2).sum() * np.eye(3) - Yc.T @ Yc)
    axis = V[:, 0]  # the worst-constrained axis
    rng, sigma = np.random.default_rng(0), 0.01
    turns, predicted = [], []
    for _ in range(1500):
        est = _cameras_at(C + rng.normal(0, sigma, C.shape))
        sim = align_sim3(est, gt)
        turns.append(np.degrees(so3_log(torch.tensor(sim.R)).numpy() @ axis))  # the fit's turn about that axis
        predicted.append(alignment_rotation_sd_deg(est, gt, sim))
    sd_exact = np.degrees(sigma / np.sqrt(w_eig[0]))  # the known noise, the known geometry
    assert np.std(turns) == pytest.approx(sd_exact, rel=0.06)  # 1500 samples: ~2 % sampling error
    assert np.mean(predicted) == pytest.approx(sd_exact, rel=0.06)  # estimated from the residuals alone
    if shape == "shallow arc":
        assert np.mean(predicted) > 1.0  # 1 cm of noise on a 6 m arc: ~7 deg about its chord
    else:
        assert np.mean(predicted) < 0.3


def test_alignment_rotation_sd_is_zero_on_exact_and_infinite_on_too_few_centres():
    gt = _trajectory(10)
    s, R, t = _random_sim3(3)
    est = gt.copy()
    est[:, :3, :3] = R.T @ gt[:, :3, :3]
    est[:, :3, 3] = (gt[:, :3, 3] - t) @ R / s
    assert alignment_rotation_sd_deg(est, gt, align_sim3(est, gt)) < 1e-6
    assert alignment_rotation_sd_deg(est[:2], gt[:2], align_sim3(est[:2], gt[:2])) == float("inf")


@pytest.mark.parametrize("n", [2, 5, 12])
def test_relative_rotation_errors_need_no_alignment(n):
    """Any Sim(3) of the estimate leaves every pair's relative rotation error at 0; one frame turned by a known
    angle gives exactly that angle on its n - 1 pairs and 0 on the rest."""
    gt = _trajectory(n, seed=4)
    s, R, t = _random_sim3(5)
    est = gt.copy()
    est[:, :3, :3] = R @ gt[:, :3, :3]
    est[:, :3, 3] = s * gt[:, :3, 3] @ R.T + t
    e = relative_rotation_errors_deg(est, gt)
    assert e.shape == (n * (n - 1) // 2,) and e.max() < 1e-6
    est[1, :3, :3] = est[1, :3, :3] @ so3_exp(torch.tensor([0.3, -0.2, 0.5])).numpy()
    angle = np.degrees(np.linalg.norm([0.3, -0.2, 0.5]))
    i, j = np.triu_indices(n, 1)
    e = relative_rotation_errors_deg(est, gt)
    on = (i == 1) | (j == 1)
    assert np.abs(e[on] - angle).max() < 1e-6 and (e[~on].max() < 1e-6 if (~on).any() else True)


def test_align_sim3_rejects_degenerate_input():
    gt = _trajectory(5)
    est = gt.copy()
    est[:, :3, 3] = 0
    with pytest.raises(ValueError, match="coincide"):
        align_sim3(est, gt)


def _rotations(n: int, seed: int):
    g = torch.Generator().manual_seed(seed)
    return [so3_exp(torch.randn(3, generator=g, dtype=torch.float64)) for _ in range(n)], g


@pytest.mark.parametrize("n", [3, 12])
def test_rotation_averaging_recovers_exact_rotations_from_a_start_far_off(n):
    """Exact relative rotations on a chain plus skip edges: from every frame turned ~10 deg, the averaged rotations
    are the true ones (frame 0 held) to numerical precision."""
    R, g = _rotations(n, n)
    rel = {(a, b): (R[a].T @ R[b], 1.0) for a in range(n) for b in (a + 1, a + 2) if b < n}
    start = {k: R[k] @ so3_exp(0.17 * torch.randn(3, generator=g, dtype=torch.float64)) if k else R[k]
             for k in range(n)}
    out = rotation_averaging(start, rel, fixed=0, scale_deg=2.0, iters=50)
    err = rotation_error_deg(torch.stack([out[k] for k in range(n)]).numpy(), torch.stack(R).numpy())
    assert err.max() < 1e-6, err


def test_rotation_averaging_outvotes_a_wrong_edge_a_chain_would_keep():
    """12 frames, consecutive and skip edges with 0.2 deg of noise, and one consecutive edge 15 deg wrong (a start
    an incremental chain once trusted: chaining the consecutive edges carries it to every later frame).  From that
    chain, the averaged rotations are those of the same edges without the wrong one to 0.25 deg (measured 0.15: at 15
    deg Cauchy's weight is 1/57, which still leans a little), and that edge is left 15 deg off."""
    n = 12
    R, g = _rotations(n, 7)
    noise = lambda deg: so3_exp(np.radians(deg) * torch.randn(3, generator=g, dtype=torch.float64))  # noqa: E731
    clean = {(a, b): (R[a].T @ R[b] @ noise(0.2), 1.0) for a in range(n) for b in (a + 1, a + 2) if b < n}
    rel = dict(clean)
    rel[(5, 6)] = (clean[(5, 6)][0] @ so3_exp(torch.tensor([0.0, np.radians(15), 0.0], dtype=torch.float64)), 1.0)
    del clean[(5, 6)]
    chain = [R[0]]
    for a in range(n - 1):
        chain.append(chain[-1] @ rel[(a, a + 1)][0])
    stack = lambda d: torch.stack([d[k] for k in range(n)]).numpy()  # noqa: E731
    err_chain = rotation_error_deg(torch.stack(chain).numpy(), torch.stack(R).numpy())
    out = rotation_averaging(dict(enumerate(chain)), rel, fixed=0, scale_deg=2.0)
    ref = rotation_averaging(dict(enumerate(R)), clean, fixed=0, scale_deg=2.0)
    assert err_chain[6:].min() > 14, err_chain
    assert rotation_error_deg(stack(out), stack(ref)).max() < 0.25, rotation_error_deg(stack(out), stack(ref))
    assert rotation_error_deg((out[5].T @ out[6]).numpy(), rel[(5, 6)][0].numpy()) > 14

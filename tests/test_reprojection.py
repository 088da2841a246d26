"""Part 3 of the method: M_sparse selection, N_s drawing, the reprojection loss of eq. 9."""
import numpy as np
import pytest
import torch

from ctnerf_lite.config import get_config
from ctnerf_lite.ctnerf import (
    SceneBox,
    TriPlaneField,
    compose_update,
    draw_correspondences,
    epipolar_error,
    reproject,
    reprojection_error,
    reprojection_loss,
    sampson_px,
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



@pytest.mark.parametrize("every_edge", [False, True])
@pytest.mark.parametrize("n_edges", [1, 3, 200])
def test_optimiser_draw_equals_draw_correspondences(n_edges, every_edge):
    """The optimiser's batched draw gives exactly what draw_correspondences gives from the same generator state,
    concatenated in edge order with the frames of each match (an edge without matches contributes nothing).
    200 edges are 400 directed ones, more than n_s_total = 256: one match from each of 256 of them, or from each
    of them (``draw_every_edge``)."""
    from ctnerf_lite.ctnerf import Optimiser

    rng = np.random.default_rng(1)
    N = n_edges + 2
    cfg = get_config("smoke").replace(draw_every_edge=every_edge)
    opt = Optimiser(np.zeros((N, 8, 8, 3), np.float32), np.eye(3), cfg, None)
    edges = [(k, k + 1 + k % 2) for k in range(n_edges)]
    for n, e in enumerate(edges):
        m = 0 if (n == 1 and n_edges > 1) else int(rng.integers(1, 40))  # edge 1 has no matches
        opt.pairs[e] = tuple(torch.as_tensor(rng.random(sh), dtype=torch.float32) for sh in ((m, 2), (m, 2), (m,)))
    both = edges + [(b, a) for a, b in edges]
    for _ in range(2):  # the second call uses the cached concatenation
        g = torch.Generator().manual_seed(int(rng.integers(1 << 30)))
        opt.gen.set_state(g.get_state())
        q, p, c, a, b = opt.draw(both)
        ref = draw_correspondences([opt.pair(i, j) for i, j in both], opt.cfg.n_s_total, g, every_edge)
        keep = [(e, r) for e, r in zip(both, ref) if len(r[0])]
        assert len(q) == (2 * (n_edges - 1) if (n_edges == 200 and every_edge) else 256 if n_edges == 200 else len(q))
        assert torch.equal(q, torch.cat([r[0] for _, r in keep])) and torch.equal(p, torch.cat([r[1] for _, r in keep]))
        assert torch.equal(c, torch.cat([r[2] for _, r in keep]))
        assert a.tolist() == [e[0] for e, r in keep for _ in range(len(r[0]))]
        assert b.tolist() == [e[1] for e, r in keep for _ in range(len(r[0]))]
        assert torch.equal(opt.gen.get_state(), g.get_state())  # the same random numbers were consumed


def test_draw_below_one_per_edge_picks_n_total_distinct_edges_uniformly():
    """N_s = n_total / len(E) below one: each draw takes one match from each of n_total distinct pairs (the
    paper's n_total correspondences an iteration), every pair with matches as likely as any other, and each
    drawn match is one of its pair's (uniform over them)."""
    rng = np.random.default_rng(2)
    E, n_total, rounds = 40, 10, 2000
    sizes = [0 if k % 7 == 3 else int(rng.integers(1, 6)) for k in range(E)]  # some pairs without matches
    pairs = [tuple(torch.arange(m * d, dtype=torch.float64).reshape(m, d) + 100 * k for d in (2, 2, 1))
             for k, m in enumerate(sizes)]
    pairs = [(q, p, c[:, 0]) for q, p, c in pairs]
    g = torch.Generator().manual_seed(0)
    picked = np.zeros(E)
    which = {k: np.zeros(m) for k, m in enumerate(sizes)}
    for _ in range(rounds):
        out = draw_correspondences(pairs, n_total, g)
        got = [k for k, o in enumerate(out) if len(o[0])]
        assert len(got) == n_total and all(len(out[k][0]) == 1 and sizes[k] > 0 for k in got)
        for k in got:
            picked[k] += 1
            r = int((out[k][2][0] - 100 * k).item())  # which of the pair's matches (conf = 100 k + index)
            assert torch.equal(out[k][0][0], pairs[k][0][r]) and torch.equal(out[k][1][0], pairs[k][1][r])
            which[k][r] += 1
    live = np.array(sizes) > 0
    expect = rounds * n_total / live.sum()  # ~588 picks per pair
    assert (picked[~live] == 0).all() and np.abs(picked[live] - expect).max() < 5 * np.sqrt(expect)
    for k in np.flatnonzero(live):
        e = picked[k] / sizes[k]
        assert np.abs(which[k] - e).max() < 5 * np.sqrt(e) + 1
    every = draw_correspondences(pairs, n_total, g, every_edge=True)  # one from each pair with matches
    assert [len(o[0]) for o in every] == [1 if m else 0 for m in sizes]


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


def test_sampson_px_of_one_camera_pair_equals_the_per_match_batch():
    """Poses and K given once ([4,4], [3,3]) take one F for all matches: the same distances and gradients as the
    same cameras repeated per match."""
    K, c2w1, c2w2, q, z, _, _ = _problem()
    p = reproject(q, z, c2w1, c2w2, K) + torch.randn(len(q), 2, generator=torch.Generator().manual_seed(2),
                                                      dtype=torch.float64)
    M = len(q)
    xi = [torch.zeros(6, dtype=torch.float64, requires_grad=True) for _ in range(2)]
    one = sampson_px(q, p, compose_update(c2w1, xi[0]), c2w2, K, K)
    one.sum().backward()
    g1 = xi[0].grad.clone()
    xi[0].grad = None
    batch = sampson_px(q, p, compose_update(c2w1, xi[0]).expand(M, 4, 4), c2w2.expand(M, 4, 4), K.expand(M, 3, 3))
    batch.sum().backward()
    assert torch.allclose(one, batch, rtol=1e-12, atol=1e-12) and torch.allclose(g1, xi[0].grad, rtol=1e-9)
    assert float(sampson_px(q, p, c2w1, c2w1, K).abs().max()) == 0.0  # no baseline: 0, as per match


def test_epipolar_error_without_baseline_is_zero_and_finite():
    """A new pose started at P_{i-1} has no baseline: the term must be 0 with finite gradients, not NaN."""
    K, c2w1, _, q, z, p, conf = _problem()
    xi = torch.zeros(6, dtype=torch.float64, requires_grad=True)
    M = len(q)
    loss = epipolar_error(q, p, conf, c2w1.expand(M, 4, 4), compose_update(c2w1, xi).expand(M, 4, 4), K)
    loss.backward()
    assert float(loss.detach()) == 0.0 and torch.isfinite(xi.grad).all()


@pytest.mark.parametrize("batch", [1, 4])
def test_relative_rotation_error_is_the_geodesic_angle_with_gradients(batch):
    """The relative-rotation term (beyond the paper): sqrt(2 x Huber) below the threshold is the geodesic angle
    of R_a^T R_b against the measured R_ab (compared with rotation_error_deg), linear above it, 0 at the truth
    with finite gradients, and its gradients agree with finite differences."""
    from ctnerf_lite.ctnerf import huber, relative_rotation_error, rotation_error_deg, so3_exp

    g = torch.Generator().manual_seed(batch)
    Ra = so3_exp(0.4 * torch.randn(batch, 3, generator=g, dtype=torch.float64))
    Rb = so3_exp(0.4 * torch.randn(batch, 3, generator=g, dtype=torch.float64))
    off = so3_exp(0.05 * torch.randn(batch, 3, generator=g, dtype=torch.float64))
    Rab = off @ Ra.transpose(-1, -2) @ Rb  # measured: the truth turned by a few degrees
    ang = rotation_error_deg((Ra.transpose(-1, -2) @ Rb).numpy(), Rab.numpy())
    assert ang.min() > 0.3
    e = relative_rotation_error(Ra, Rb, Rab, delta_deg=90.0)
    np.testing.assert_allclose(np.sqrt(2 * e.numpy()), ang, rtol=1e-6)
    np.testing.assert_allclose(relative_rotation_error(Ra, Rb, Rab, 0.1).numpy(),
                               huber(torch.as_tensor(ang), 0.1).numpy(), rtol=1e-6)  # the linear branch
    w = torch.zeros(batch, 3, dtype=torch.float64, requires_grad=True)
    exact = relative_rotation_error(Ra, Rb @ so3_exp(w), Ra.transpose(-1, -2) @ Rb, 1.0).sum()
    exact.backward()
    assert float(exact.detach()) < 1e-8 and torch.isfinite(w.grad).all()
    wa = torch.zeros(batch, 3, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x: relative_rotation_error(Ra @ so3_exp(x), Rb, Rab, 1.0), (wa,),
                                    eps=1e-7, atol=1e-5)


def test_rotation_term_pins_a_tracked_frame_to_its_measured_relative_rotation(orbit_small):
    """Optimiser.rotation_term on exact matches: the edge's essential-matrix rotation is the true relative
    rotation (to 0.1 deg), the term is ~0 at the truth, and minimising it alone turns a frame started 3 deg off
    back to within 0.1 deg of the truth."""
    from ctnerf_lite.ctnerf import Optimiser, compose_update, rotation_error_deg

    images, depths, K, c2w = orbit_small
    rng = np.random.default_rng(0)
    q = np.stack([rng.uniform(0, 160, 1500), rng.uniform(0, 120, 1500)], 1)
    p, _, vis = true_matches(q, K, c2w[0], c2w[1])
    q, p = q[vis].astype(np.float32), p[vis].astype(np.float32)
    conf = np.ones(len(q), np.float32)
    cfg = get_config("smoke", rot_weight=1.0)
    o = Optimiser(images[:2], K, cfg, matcher=lambda i, j: (q, p, conf))
    truth = np.asarray(c2w[:2], np.float32)
    R01 = o.relative_rotation(0, 1)
    assert R01 is not None
    assert rotation_error_deg(R01.double().numpy(), (truth[0, :3, :3].T @ truth[1, :3, :3])) < 0.1
    o.poses.set(0, torch.as_tensor(truth[0]))
    o.poses.set(1, compose_update(torch.as_tensor(truth[1]), torch.tensor([0, 0, 0, 0.03, -0.03, 0.02])))
    before = rotation_error_deg(o.poses(1).detach().numpy()[:3, :3], truth[1, :3, :3])
    opt = torch.optim.Adam([o.poses.xi], 3e-3)
    for _ in range(300):
        opt.zero_grad()
        loss = o.rotation_term([(0, 1)])
        loss.backward()
        o.poses.xi.grad[0] = 0
        opt.step()
    after = rotation_error_deg(o.poses(1).detach().numpy()[:3, :3], truth[1, :3, :3])
    assert before > 2.5 and after < 0.1


# ----------------------------------------------------------------------------- tracks and sparse BA


def _pair(q, p):
    return tuple(torch.tensor(np.asarray(a, np.float32)) for a in (q, p, np.ones(len(q))))


def test_build_tracks_merges_pairs_and_drops_conflicts():
    from ctnerf_lite.ctnerf import build_tracks

    a = [[10.5, 20.5], [11.5, 21.5], [12.5, 22.5]]  # one point seen in frames 0, 1, 2
    b = [[30.5, 40.5], [31.5, 41.5], [32.5, 42.5]]  # another, but (0, 2) matches it to a different pixel of 2
    c = [[50.5, 60.5], [51.5, 61.5]]  # seen in frames 0 and 1 only
    pairs = {(0, 1): _pair([a[0], b[0], c[0]], [a[1], b[1], c[1]]), (1, 2): _pair([a[1], b[1]], [a[2], b[2]]),
             (0, 2): _pair([a[0], b[0]], [a[2], [70.5, 80.5]])}
    T = build_tracks(pairs, [(0, 1), (1, 2), (0, 2)])
    assert T.n == 2  # a (length 3) and c (length 2); b is dropped: two pixels of frame 2 in one track
    tracks = {}
    for f, uv, t in zip(T.frame.tolist(), T.uv.tolist(), T.track.tolist()):
        tracks.setdefault(t, {})[f] = uv
    assert sorted(map(len, tracks.values())) == [2, 3]
    long = next(v for v in tracks.values() if len(v) == 3)
    assert [long[k] for k in (0, 1, 2)] == a
    assert build_tracks(pairs, [(0, 1)]).n == 3  # with one edge only, every match is its own track


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_same_track_pairs_equals_every_pair_of_each_track(seed):
    """Every pair of positions of one track, ordered by offset and then position, as a brute-force double loop
    lists them (tracks of length 1 to 60, as a slow walk's long ones)."""
    from ctnerf_lite.ctnerf import _same_track_pairs

    rng = np.random.default_rng(seed)
    ts = torch.as_tensor(np.repeat(np.arange(40), rng.integers(1, 61, 40)))
    ref = sorted(((b - a, a), (a, b)) for a in range(len(ts)) for b in range(a + 1, len(ts)) if ts[a] == ts[b])
    a, b = _same_track_pairs(ts)
    assert list(zip(a.tolist(), b.tolist())) == [pair for _, pair in ref]
    a, b = _same_track_pairs(torch.zeros(0, dtype=torch.long))
    assert len(a) == len(b) == 0


def test_edge_tracks_are_rebuilt_when_the_edges_or_their_matches_change():
    """The optimiser's cached tracks equal build_tracks of its edges after each kind of change."""
    from ctnerf_lite.ctnerf import Optimiser, build_tracks

    a = [[10.5, 20.5], [11.5, 21.5], [12.5, 22.5]]
    opt = Optimiser(np.zeros((3, 8, 8, 3), np.float32), np.eye(3), get_config("smoke"), None)
    opt.pairs = {(0, 1): _pair([a[0]], [a[1]]), (1, 2): _pair([a[1]], [a[2]])}

    def same(T, U):
        return T.n == U.n and all(torch.equal(x, y) for x, y in ((T.frame, U.frame), (T.uv, U.uv), (T.track, U.track)))

    for edges in ([(0, 1)], [(0, 1), (1, 2)], [(1, 2)]):  # an edge added, then one dropped
        opt.edges = list(edges)
        assert same(opt.edge_tracks(), build_tracks(opt.pairs, opt.edges))
    assert opt.edge_tracks() is opt.edge_tracks()  # nothing changed: the same tracks, not built again
    opt.pairs[(1, 2)] = _pair([a[1], [5.5, 5.5]], [a[2], [6.5, 6.5]])  # the edge's matches replaced (densify)
    assert opt.edge_tracks().n == 2 and same(opt.edge_tracks(), build_tracks(opt.pairs, opt.edges))


@pytest.mark.parametrize("lo, hi", [(-40, 16 * 64 * 400), (0, 1 << 22)])  # packed keys; too wide: numpy's rows
def test_unique_rows_equals_numpy_row_unique(lo, hi):
    from ctnerf_lite.ctnerf import _unique_rows

    rng = np.random.default_rng(3)
    a = np.stack([rng.integers(0, 300, 5000), rng.integers(lo, hi, 5000), rng.integers(lo, 64 * 300, 5000)], 1)
    a = np.concatenate([a, a[rng.integers(0, 5000, 2000)]]).astype(np.int64)  # repeated rows, as shared keypoints
    rows, inv = _unique_rows(a)
    ref_rows, ref_inv = np.unique(a, axis=0, return_inverse=True)
    np.testing.assert_array_equal(rows, ref_rows)
    np.testing.assert_array_equal(inv, ref_inv.ravel())
    np.testing.assert_array_equal(rows[inv], a)


def _scene(n_cams=4, n_pts=200, seed=0):
    from ctnerf_lite.ctnerf import project, se3_exp

    rng = np.random.default_rng(seed)
    K = torch.tensor([[120.0, 0, 80], [0, 120.0, 60], [0, 0, 1]], dtype=torch.float64)
    X = torch.tensor(np.concatenate([rng.uniform(-1, 1, (n_pts, 2)), rng.uniform(3, 5, (n_pts, 1))], 1))
    xi = torch.tensor(np.concatenate([rng.normal(0, 0.4, (n_cams, 3)), rng.normal(0, 0.05, (n_cams, 3))], 1))
    xi[0] = 0
    c2w = se3_exp(xi)
    f = torch.arange(n_cams).repeat_interleave(n_pts)
    t = torch.arange(n_pts).repeat(n_cams)
    uv, _ = project(X[t], c2w[f], K)
    return K, X, c2w, f, t, uv


def test_triangulation_recovers_points_and_rejects_outliers_and_narrow_rays():
    from ctnerf_lite.ctnerf import Tracks, triangulate_tracks

    K, X, c2w, f, t, uv = _scene()
    uv = uv.clone()
    uv[5] += 25.0  # one wrong observation of point 5 in frame 0
    T = Tracks(f, uv.float(), t, len(X))
    Ks = K.expand(4, 3, 3)
    Xh, valid = triangulate_tracks(T, c2w, Ks, [0, 1, 2, 3])
    assert valid.sum() >= 199 and valid[torch.arange(200) != 5].all()  # only the track with the outlier may go
    assert (Xh.double() - X).norm(dim=-1)[valid].max() < 1e-4  # and no point is corrupted by it
    same = c2w.clone()
    same[:, :3, 3] = 0  # cameras sharing one centre: no triangulation angle, no depth
    _, valid = triangulate_tracks(T, same, Ks, [0, 1, 2, 3])
    assert not valid.any()
    _, valid = triangulate_tracks(T, c2w, Ks, [2])  # a point seen in one posed frame is not triangulated
    assert not valid.any()



def test_triangulation_angle_and_depth_target_weights():
    """return_angle gives each track's ray spread (two views: exactly the angle between the rays); the depth
    targets' weights are min(1, angle / ds_angle_deg) / (1 + (residual / ba_huber_px)^2)."""
    from ctnerf_lite.ctnerf import Optimiser, Tracks, project, triangulate_tracks

    K, X, c2w, f, t, uv = _scene(n_cams=2)
    T = Tracks(f, uv.float(), t, len(X))
    _, valid, angle = triangulate_tracks(T, c2w, K.expand(2, 3, 3), [0, 1], return_angle=True)
    r0, r1 = X - c2w[0, :3, 3], X - c2w[1, :3, 3]
    true = torch.rad2deg(torch.acos((r0 * r1).sum(-1) / (r0.norm(dim=-1) * r1.norm(dim=-1))))
    assert valid.all() and torch.allclose(angle.double(), true, atol=1e-3)
    cfg = get_config("smoke", ds_angle_deg=5.0, ba_huber_px=1.0)
    opt = Optimiser(np.zeros((1, 8, 8, 3), np.float32), K.numpy(), cfg, None)
    Xs = torch.tensor([[0.0, 0.0, 4.0], [0.5, 0.2, 3.0], [-0.3, 0.1, 5.0]])
    P, Kf = torch.eye(4).expand(3, 4, 4), K.float().expand(3, 3, 3)
    uv3, _ = project(Xs, P, Kf)
    uv3[2, 0] += 1.0  # the third point reprojects 1 px off (= ba_huber_px)
    opt.tracks, opt.points = Tracks(torch.zeros(3, dtype=torch.long), uv3, torch.arange(3), 3), Xs
    opt.point_angle = torch.tensor([10.0, 1.0, 10.0])  # wide, narrow (1/5 of ds_angle_deg), wide
    w = opt.ds_weights(torch.arange(3), P, Kf)
    assert torch.allclose(w, torch.tensor([1.0, 0.2, 0.5]), atol=1e-5), w


def test_sparse_ba_recovers_known_poses_and_points_from_noisy_starts():
    from ctnerf_lite.ctnerf import Tracks, compose_update, rotation_error_deg, sparse_ba_loss

    K, X, c2w, f, t, uv = _scene(seed=1)
    rng = np.random.default_rng(2)
    T = Tracks(f, uv.float(), t, len(X))
    xi = torch.zeros(4, 6, dtype=torch.float64)
    start = compose_update(c2w, torch.tensor(rng.normal(0, 0.02, (4, 6))))  # ~1 deg, ~2 cm off
    start[0] = c2w[0]
    pts = (X + torch.tensor(rng.normal(0, 0.05, X.shape))).requires_grad_(True)
    xi.requires_grad_(True)
    mask = torch.ones(4, 6, dtype=torch.float64)
    mask[0] = 0  # gauge: frame 0 fixed
    Ks = K.expand(len(f), 3, 3)
    obs = torch.arange(len(f))
    opt = torch.optim.LBFGS([xi, pts], lr=1, max_iter=400, line_search_fn="strong_wolfe", tolerance_grad=1e-12,
                            tolerance_change=1e-15)

    def closure():
        opt.zero_grad()
        loss = sparse_ba_loss(pts, T, obs, compose_update(start, xi * mask)[f], Ks)
        loss.backward()
        return loss

    before = float(sparse_ba_loss(pts, T, obs, start[f], Ks).detach())
    for _ in range(3):
        opt.step(closure)
    loss = closure()
    P = compose_update(start, xi * mask).detach().numpy()
    gt = c2w.numpy()
    # frame 0 is fixed, so rotations have no gauge left; centres only a scale about frame 0's
    rot = rotation_error_deg(P[:, :3, :3], gt[:, :3, :3])
    s = (P[1:, :3, 3] * gt[1:, :3, 3]).sum() / (P[1:, :3, 3] ** 2).sum()
    assert rotation_error_deg(start.numpy()[:, :3, :3], gt[:, :3, :3]).max() > 0.5  # the start is off
    assert float(loss.detach()) < 1e-7 * before
    assert rot.max() < 1e-3  # measured 8e-5 deg
    assert np.abs(s * P[:, :3, 3] - gt[:, :3, 3]).max() < 2e-5  # measured 4e-6



@pytest.mark.parametrize("n", [1, 7])
def test_projection_jacobians_match_autograd(n):
    from ctnerf_lite.ctnerf import project, projection_jacobians, se3_exp

    rng = np.random.default_rng(n)
    K = torch.tensor([[150.0, 0, 70], [0, 140.0, 50], [0, 0, 1]], dtype=torch.float64).expand(n, 3, 3)
    c2w = se3_exp(torch.tensor(rng.normal(0, 0.3, (n, 6))))
    X = (c2w[:, :3, :3] @ torch.tensor(rng.uniform([-1, -1, 2], [1, 1, 4], (n, 3)))[..., None])[..., 0] \
        + c2w[:, :3, 3]  # in front of each camera
    uv, z, Jp, Jx = projection_jacobians(X, c2w, K)
    uv_ref, z_ref = project(X, c2w, K)
    assert torch.allclose(uv, uv_ref, atol=1e-10) and torch.allclose(z, z_ref, atol=1e-12)
    for o in range(n):
        jp = torch.autograd.functional.jacobian(
            lambda xi: project(X[o:o + 1], compose_update(c2w[o:o + 1], xi[None]), K[o:o + 1])[0][0],
            torch.zeros(6, dtype=torch.float64))
        jx = torch.autograd.functional.jacobian(lambda x: project(x[None], c2w[o:o + 1], K[o:o + 1])[0][0], X[o])
        assert torch.allclose(Jp[o], jp, atol=1e-9) and torch.allclose(Jx[o], jx, atol=1e-9)


@pytest.mark.parametrize("outliers", [False, True])
def test_bundle_adjust_converges_to_known_poses_and_points(outliers):
    from ctnerf_lite.ctnerf import Tracks, bundle_adjust, rotation_error_deg

    K, X, c2w, f, t, uv = _scene(n_cams=5, n_pts=300, seed=3)
    rng = np.random.default_rng(4)
    uv = uv.clone()
    bad = torch.arange(0, len(uv), 37)
    if outliers:
        uv[bad] += torch.tensor(rng.normal(0, 20, (len(bad), 2)))  # 2.7 % gross mismatches
    T = Tracks(f, uv.float(), t, len(X))
    start = compose_update(c2w, torch.tensor(rng.normal(0, 0.02, (5, 6))))  # ~1 deg, ~2 cm off
    start[0] = c2w[0]
    pts = X + torch.tensor(rng.normal(0, 0.05, X.shape))
    out, Xo, info = bundle_adjust(T, torch.ones(len(f), dtype=torch.bool), pts, start, K.expand(5, 3, 3), fixed=0)
    P, gt = out.numpy(), c2w.numpy()
    rot = rotation_error_deg(P[:, :3, :3], gt[:, :3, :3])
    s = (P[1:, :3, 3] * gt[1:, :3, 3]).sum() / (P[1:, :3, 3] ** 2).sum()  # the free scale, about frame 0
    assert torch.equal(out[0], start[0])  # the gauge frame never moves
    none, _, empty = bundle_adjust(T, torch.zeros(len(f), dtype=torch.bool), pts, start, K.expand(5, 3, 3), fixed=0)
    assert torch.equal(none, start) and empty["obs"] == 0 and empty["steps"] == 0  # no observations: no change
    assert rotation_error_deg(start.numpy()[:, :3, :3], gt[:, :3, :3]).max() > 0.5  # the start is off
    assert info["cost"][1] < info["cost"][0]
    if outliers:  # the minimum of the Huber cost, the one the true poses lead to, far from least squares'
        ref, _, _ = bundle_adjust(T, torch.ones(len(f), dtype=torch.bool), X, c2w, K.expand(5, 3, 3), fixed=0)
        l2, _, _ = bundle_adjust(T, torch.ones(len(f), dtype=torch.bool), pts, start, K.expand(5, 3, 3), fixed=0,
                                 delta=1e6)
        assert rotation_error_deg(P[:, :3, :3], ref.numpy()[:, :3, :3]).max() < 1e-3  # measured 8e-5 deg
        assert rot.max() < 0.5 < 5 < rotation_error_deg(l2.numpy()[:, :3, :3], gt[:, :3, :3]).max()  # 0.16, 7.2
    else:  # measured 1.4e-6 deg, centres 1e-7, points 1.5e-6 (the pixels are float32)
        assert info["median_px"][1] < 1e-4 and rot.max() < 1e-4
        assert np.abs(s * P[:, :3, 3] - gt[:, :3, 3]).max() < 1e-6 and (s * Xo - X).norm(dim=-1).max() < 1e-5



def test_track_noise_is_the_median_reprojection_error_and_scales_with_the_pixel_noise():
    from ctnerf_lite.ctnerf import Tracks, track_noise_px

    K, X, c2w, f, t, uv = _scene(n_cams=5, n_pts=400, seed=5)
    rng = np.random.default_rng(6)
    est = {}
    for sigma in (0.0, 0.2, 0.4):
        T = Tracks(f, (uv + torch.tensor(rng.normal(0, sigma, uv.shape))).float(), t, len(X))
        est[sigma] = track_noise_px(T, c2w, K.expand(5, 3, 3), range(5))
    assert est[0.0] < 1e-3  # exact tracks (float32 pixels): measured 2e-6
    # per-axis noise sigma: a residual norm's median is ~1.18 sigma, less what the triangulated point absorbs
    assert 0.5 * 0.2 < est[0.2] < 1.18 * 0.2 and abs(est[0.4] / est[0.2] - 2) < 0.25, est  # 0.196, 0.416


def _chain(scales, n_pts=600, seed=0, step=0.3, cut=None, noise=0.0):
    """8 cameras ``step`` (0.3) apart along x looking down +z at points 3-5 deep, each point seen by a run of 3-4
    consecutive frames (as tracks are), matches only between consecutive frames (exact projections, or with
    ``noise`` px of Gaussian noise per point and frame, the same in both of a frame's pairs).  Camera k's
    centre is rebuilt as C_{k-1} + scales[k-1] (C_k - C_{k-1}): each pair's relative pose keeps its direction,
    so the epipolar geometry of every match stays exact, but with scales != 1 the 3-view points no longer fit
    (the 'consistent but wrong' reconstruction).  With ``cut`` = j no point is seen both before and after frame j.
    -> (true c2w, estimated c2w, Ks, pairs)."""
    from ctnerf_lite.ctnerf import project, so3_exp

    n = len(scales) + 1
    rng = np.random.default_rng(seed)
    K = torch.tensor([[120.0, 0, 80], [0, 120.0, 60], [0, 0, 1]], dtype=torch.float64)
    X = torch.tensor(np.concatenate([rng.uniform(-1.5, 3.6, (n_pts, 1)), rng.uniform(-1.5, 1.5, (n_pts, 1)),
                                     rng.uniform(3, 5, (n_pts, 1))], 1))
    first = torch.as_tensor(rng.integers(0, n - 2, n_pts))  # the run of frames that sees each point
    last = torch.clamp(first + torch.as_tensor(rng.integers(2, 4, n_pts)), max=n - 1)
    if cut is not None:
        last = torch.where((first < cut) & (last > cut), torch.full_like(last, cut), last)
    c2w = torch.eye(4, dtype=torch.float64).repeat(n, 1, 1)
    c2w[:, :3, :3] = so3_exp(torch.tensor(rng.normal(0, 0.02, (n, 3))))
    c2w[:, 0, 3] = torch.arange(n, dtype=torch.float64) * step
    est = c2w.clone()
    for k in range(1, n):
        est[k, :3, 3] = est[k - 1, :3, 3] + scales[k - 1] * (c2w[k, :3, 3] - c2w[k - 1, :3, 3])
    pairs = {}
    err = torch.as_tensor(rng.normal(0, 1, (n, n_pts, 2))) * noise  # [n, P, 2] each frame's error of each point
    for k in range(n - 1):
        sel = (first <= k) & (last >= k + 1)
        m = int(sel.sum())
        q, _ = project(X[sel], c2w[k].expand(m, 4, 4), K.expand(m, 3, 3))
        p, _ = project(X[sel], c2w[k + 1].expand(m, 4, 4), K.expand(m, 3, 3))
        pairs[(k, k + 1)] = ((q + err[k][sel]).float(), (p + err[k + 1][sel]).float(), torch.ones(m))
    return c2w, est, K.expand(n, 3, 3).clone(), pairs


@pytest.mark.parametrize("case", ["exact", "one frame off", "all off"])
def test_multiview_check_catches_what_pairwise_epipolar_cannot(case):
    """Every pair's epipolar error is 0 in all three cases (the pairwise check passes every frame); the
    leave-one-out multi-view residual passes the exact chain, fails only the last frame when its baseline is
    doubled, and fails the whole reconstruction when every baseline has its own wrong length (every frame of
    it, even one too thinly tracked to be judged)."""
    from ctnerf_lite.ctnerf import frame_quality, multiview_check

    scales = {"exact": [1] * 7, "one frame off": [1] * 6 + [2.0], "all off": [1, 2.0, 0.5, 1.8, 1, 0.4, 2.2]}[case]
    _, est, Ks, pairs = _chain(scales)
    cfg = get_config("smoke")
    recs = frame_quality(est.float(), Ks.float(), pairs, list(pairs), list(range(8)), cfg.quality_max_sampson_px,
                         cfg.quality_min_matches)
    assert all(r["registered"] for r in recs) and max(r["sampson_px_median"] for r in recs) < 0.01
    recs = multiview_check(recs, est, Ks, pairs, cfg)
    reg = [r["frame"] for r in recs if r["registered"]]
    if case == "exact":
        assert reg == list(range(8)) and max(r["mv_median_px"] for r in recs) < 0.05  # pixels kept to 1/64 px
        assert min(r["mv_inlier_share"] for r in recs) == 1.0
    elif case == "one frame off":
        assert reg == list(range(7)), [(r["frame"], r.get("mv_median_px")) for r in recs]
        assert recs[7]["mv_median_px"] > 3 and recs[7]["reason"].startswith("multi-view inconsistent")
    else:
        assert reg == [] and all("reconstruction is multi-view inconsistent" in r["reason"] for r in recs), recs
    # frame 7 without its pair in the tracks: too few observations to be judged itself, it keeps its pairwise
    # verdict in a consistent reconstruction and shares the verdict of an inconsistent one
    part = {k: v for k, v in pairs.items() if k != (6, 7)}
    recs = multiview_check(frame_quality(est.float(), Ks.float(), pairs, list(pairs), list(range(8)), 0.5, 50),
                           est, Ks, part, cfg)
    assert recs[7]["mv_obs"] < 10 and recs[7]["registered"] == (case != "all off"), recs[7]
    off = get_config("smoke", mv_check=False)
    assert all(r["registered"] for r in multiview_check(
        frame_quality(est.float(), Ks.float(), pairs, list(pairs), list(range(8)), 0.5, 50), est, Ks, pairs, off))


@pytest.mark.parametrize("case", ["exact", "all off", "not joined"])
def test_multiview_check_of_a_thinly_tracked_reconstruction(case):
    """Four frames with few 3-view tracks: fewer than 3 frames have the 10 observations a verdict of their own
    needs, so all their observations are judged together: the exact chain passes, the one whose baselines have
    wrong lengths fails every frame (before, with fewer than 3 frames judged, nothing was checked and both
    passed).  Where no track joins three frames at all (each pair's keypoints its own, 0.01-0.02 px apart) the
    reconstruction cannot be verified, and no frame of it counts as registered."""
    from ctnerf_lite.ctnerf import MV_MIN_OBS, frame_quality, multiview_check

    _, est, Ks, pairs = _chain([1, 2.0, 0.5] if case == "all off" else [1, 1, 1], n_pts=12, seed=2)
    if case == "not joined":
        pairs = {k: (q + 0.01 * k[0], p, c) for k, (q, p, c) in pairs.items()}
    recs = frame_quality(est.float(), Ks.float(), pairs, list(pairs), list(range(4)), 0.5, 3)
    assert all(r["registered"] for r in recs) and max(r["sampson_px_median"] for r in recs) < 0.05
    recs = multiview_check(recs, est, Ks, pairs, get_config("smoke"))
    obs = [r.get("mv_obs", 0) for r in recs]
    reg = [r["frame"] for r in recs if r["registered"]]
    if case == "not joined":
        assert sum(obs) < MV_MIN_OBS and reg == [], recs
        assert all(r["reason"].startswith("the reconstruction cannot be verified") for r in recs), recs[0]["reason"]
        return
    assert sum(o >= MV_MIN_OBS for o in obs) < 3 and sum(obs) >= MV_MIN_OBS, obs  # the pooled verdict's case
    if case == "exact":
        assert reg == [0, 1, 2, 3], [(r["frame"], r["reason"]) for r in recs]
    else:
        assert reg == [] and all("reconstruction is multi-view inconsistent" in r["reason"] for r in recs), recs


@pytest.mark.parametrize("step, noise, verified", [(0.3, 0.0, True), (0.3, 1.0, False), (1.0, 0.3, True),
                                                   (0.1, 0.3, False), (0.05, 0.0, False), (0.0, 0.0, True)])
def test_parallax_check_fails_what_no_check_can_verify(step, noise, verified):
    """Exact chains whose matches carry ``noise`` px: with every step's direction of travel turned by 10 deg, the
    poses must fail the two-view check (a quarter of the edges > 3x and 0.1 px over their own two-view error),
    else a wrong translation would pass and the reconstruction cannot be verified.  Cameras 0.3 apart (tracks at
    ~9 deg) pass with exact matches and fail with 1 px of noise; 1.0 apart (~23 deg) pass through 0.3 px; 0.1
    apart (~3 deg) fail at 0.3 px; 0.05 apart fail even exact (the turn moves no match 0.1 px); identical centres
    (no parallax at all) are left to the no-parallax warning."""
    from ctnerf_lite.ctnerf import parallax_check

    _, est, Ks, pairs = _chain([1] * 7, n_pts=300, seed=4, step=step, noise=noise)
    recs = [{"frame": k, "registered": True, "reason": ""} for k in range(8)]
    out = parallax_check([dict(r) for r in recs], est, Ks, pairs, 10.0, 3.0, 0.1, 0.25)
    assert [r["registered"] for r in out] == [verified] * 8, out[0]["reason"]
    if not verified:
        assert out[0]["reason"].startswith("the reconstruction cannot be verified: with every step's direction of "
                                           "travel turned by 10 deg"), out[0]["reason"]
    if (step, noise) == (0.1, 0.3):  # the same matches see a turn of 45 deg
        assert all(r["registered"] for r in parallax_check([dict(r) for r in recs], est, Ks, pairs, 45.0, 3.0, 0.1))
    assert all(r["registered"] for r in parallax_check([dict(r) for r in recs], est, Ks, pairs, 0.0, 3.0, 0.1))


@pytest.mark.parametrize("scale, noise, kept", [(1.0, 0.3, 8), (0.95, 0.3, 8), (0.6, 0.0, 5), (0.6, 0.3, 5),
                                                 (1.5, 0.3, 5)])
def test_scale_check_splits_where_the_sides_of_a_frame_disagree_in_scale(scale, noise, kept):
    """Steps after frame 4 at ``scale`` times their length: every pair's epipolar geometry stays exact and 139
    tracks still span frame 4, so the check by spanning tracks passes it; triangulated from frames 0-4 and from
    4-7, those tracks put the far side at ``scale`` times the near one's scale (read back within 1 % through 0.3 px
    of noise), and beyond 1.1x either way the shorter side is split off.  A 5 % difference stays (a threshold, not
    a blind spot: side_scale reads it as 0.94-0.95)."""
    import math

    from ctnerf_lite.ctnerf import build_tracks, scale_check, side_scale

    _, est, Ks, pairs = _chain([1, 1, 1, 1, scale, scale, scale], n_pts=600, seed=3, noise=noise)
    recs = [{"frame": k, "registered": True, "reason": ""} for k in range(8)]
    med, se, n = side_scale(build_tracks(pairs, list(pairs)), est, Ks.double(), list(range(8)), 4)
    assert n > 100 and math.exp(med) == pytest.approx(scale, rel=0.01 + 0.01 * (noise > 0)), (med, se, n)
    out = scale_check([dict(r) for r in recs], est, Ks, pairs, list(pairs), 3, 3.0, 1.1)
    assert [r["frame"] for r in out if r["registered"]] == list(range(kept)), [r["reason"] for r in out]
    if kept < 8:
        why = out[7]["reason"]
        assert "seen both before and after frame 4 put the frames after it at" in why and "a broken scale" in why, why
    assert all(r["registered"] for r in scale_check([dict(r) for r in recs], est, Ks, pairs, list(pairs), 3, 3.0, 0))


@pytest.mark.parametrize("cut", [None, 4, 2])
def test_scale_check_splits_where_no_track_spans_a_frame(cut):
    """A chain whose points never span frame ``cut``, and whose steps after it are 0.37 of their length (as the
    held-out synth_light at seed 808 came out): every pair's epipolar geometry and each side's multi-view residuals
    are exact, so those checks pass it; the scale check keeps the longer side and lists the other frames with the
    frame that splits them.  Without a cut nothing changes; scale_min_tracks 0 turns it off."""
    from ctnerf_lite.ctnerf import frame_quality, multiview_check, scale_check

    scales = [1.0] * 7 if cut is None else [1.0] * cut + [0.37] * (7 - cut)
    truth, est, Ks, pairs = _chain(scales, n_pts=400, seed=5, cut=cut)
    recs = frame_quality(est.float(), Ks.float(), pairs, list(pairs), list(range(8)), 0.5, 50)
    recs = multiview_check(recs, est, Ks, pairs, get_config("smoke"))
    assert all(r["registered"] for r in recs), [(r["frame"], r["reason"]) for r in recs]  # nothing else sees it
    out = scale_check([dict(r) for r in recs], est, Ks, pairs, list(pairs), 3)
    reg = [r["frame"] for r in out if r["registered"]]
    if cut is None:
        assert reg == list(range(8))
    else:
        main = list(range(cut + 1)) if cut >= 4 else list(range(cut, 8))  # the longer side, frame cut in both
        assert reg == main, reg
        why = next(r["reason"] for r in out if not r["registered"])
        assert why.startswith("not tied in scale to the main reconstruction") and f"after frame {cut}," in why, why
    assert all(r["registered"] for r in scale_check([dict(r) for r in recs], est, Ks, pairs, list(pairs), 0))


def _walk(n=12, n_pts=500, seed=6, noise_px=0.05, reach=4):
    """n cameras walking 0.15 apart along +z (forward) through points 4-9 ahead, slightly turning; matches between
    frames up to ``reach`` apart (the points both see), exact projections plus ``noise_px`` Gaussian noise.
    -> (true c2w [n,4,4] float64, Ks [n,3,3], pairs {(i, j): (q, p, conf)})."""
    from ctnerf_lite.ctnerf import project, so3_exp

    rng = np.random.default_rng(seed)
    K = torch.tensor([[120.0, 0, 80], [0, 120.0, 60], [0, 0, 1]], dtype=torch.float64)
    X = torch.tensor(np.concatenate([rng.uniform(-3, 3, (n_pts, 1)), rng.uniform(-2, 2, (n_pts, 1)),
                                     rng.uniform(4, 9, (n_pts, 1))], 1))
    c2w = torch.eye(4, dtype=torch.float64).repeat(n, 1, 1)
    c2w[:, :3, :3] = so3_exp(torch.tensor([[0.0, 0.01 * k, 0.0] for k in range(n)], dtype=torch.float64))
    c2w[:, 2, 3] = torch.arange(n, dtype=torch.float64) * 0.15
    pairs = {}
    for i in range(n):
        for j in range(i + 1, min(n, i + reach + 1)):
            m = len(X)
            q, zq = project(X, c2w[i].expand(m, 4, 4), K.expand(m, 3, 3))
            p, zp = project(X, c2w[j].expand(m, 4, 4), K.expand(m, 3, 3))
            ok = (zq > 0) & (zp > 0) & (q.abs() < 200).all(1) & (p.abs() < 200).all(1)
            ok &= (q[:, 0] > 0) & (q[:, 0] < 160) & (q[:, 1] > 0) & (q[:, 1] < 120)
            ok &= (p[:, 0] > 0) & (p[:, 0] < 160) & (p[:, 1] > 0) & (p[:, 1] < 120)
            q = q[ok] + torch.as_tensor(rng.normal(0, noise_px, (int(ok.sum()), 2)))
            p = p[ok] + torch.as_tensor(rng.normal(0, noise_px, (int(ok.sum()), 2)))
            pairs[(i, j)] = (q.float(), p.float(), torch.ones(len(q)))
    return c2w, K.expand(n, 3, 3).clone(), pairs


@pytest.mark.parametrize("case", ["true", "drift", "one frame off"])
def test_twoview_check_fails_poses_that_fit_near_pairs_and_miss_far_ones(case):
    """A forward walk with 0.05 px match noise, each frame matched with the 6 on either side.  The true poses
    explain every pair as well as the pair's own essential matrix does (ratio near 1): all pass.  'drift': each
    camera turned 0.057 deg further than the one before, so a pair k frames apart is k x 0.057 deg off: every
    frame passes the pairwise check (median error within 0.5 px), yet the far pairs sit several times above their
    own two-view floor and the whole reconstruction fails.  'one frame off': frame 5 turned 0.5 deg; it fails
    alone, the rest pass.  Ratio 0: off."""
    from ctnerf_lite.ctnerf import frame_quality, so3_exp, twoview_check

    truth, Ks, pairs = _walk(reach=6)
    est = truth.clone()
    if case == "drift":
        for k in range(len(est)):
            est[k, :3, :3] = est[k, :3, :3] @ so3_exp(torch.tensor([0.001 * k, 0.0, 0.0], dtype=torch.float64))
    elif case == "one frame off":
        est[5, :3, :3] = est[5, :3, :3] @ so3_exp(torch.tensor([0.0, 0.0087, 0.0], dtype=torch.float64))
    frames = list(range(len(est)))

    def judge(ratio):
        recs = frame_quality(est.float(), Ks.float(), pairs, list(pairs), frames, 0.5, 50)
        assert all(r["registered"] for r in recs), [(r["frame"], r["reason"]) for r in recs]  # pairwise: all pass
        return twoview_check(recs, Ks.float(), pairs, ratio, 0.1, 0.25)

    recs = judge(3.0)
    reg = [r["frame"] for r in recs if r["registered"]]
    floor = [f for r in recs for f in r["edge_twoview_px"]]
    assert 0.02 < min(floor) and max(floor) < 0.1, floor  # each pair's own geometry: at its noise
    if case == "true":
        assert reg == frames
        worst = max(px / f for r in recs for px, f in zip(r["edge_sampson_px"], r["edge_twoview_px"]))
        assert worst < 1.5, worst
    elif case == "drift":
        assert reg == [] and all(r["reason"].startswith("the reconstruction is inconsistent") for r in recs), recs[0]
        near = [px for r in recs for e, px in zip(r["edges"], r["edge_sampson_px"]) if abs(e - r["frame"]) == 1]
        assert max(near) < 0.15, near  # the neighbours alone see nothing
    else:
        assert reg == [k for k in frames if k != 5], [(r["frame"], r["reason"]) for r in recs]
        assert recs[5]["reason"].startswith("pose inconsistent with 11 of its 11 match sets"), recs[5]["reason"]
    assert [r["frame"] for r in judge(0.0) if r["registered"]] == frames


def test_bundle_adjust_with_rotations_held_solves_the_centres_alone():
    """hold_rotations: the translation rows of the reduced system alone.  With the true rotations given and the
    centres and points off, it recovers the centres and points exactly (up to the free scale) and leaves every
    rotation bit for bit; with rotations turned, they still stay as given while the centres and points move."""
    from ctnerf_lite.ctnerf import Tracks, bundle_adjust, rotation_error_deg

    K, X, c2w, f, t, uv = _scene(n_cams=5, n_pts=300, seed=3)
    rng = np.random.default_rng(7)
    T, obs = Tracks(f, uv.float(), t, len(X)), torch.ones(len(f), dtype=torch.bool)
    start = c2w.clone()
    start[1:, :3, 3] += torch.tensor(rng.normal(0, 0.05, (4, 3)))  # centres ~5 cm off, rotations exact
    pts = X + torch.tensor(rng.normal(0, 0.05, X.shape))
    out, Xo, info = bundle_adjust(T, obs, pts, start, K.expand(5, 3, 3), fixed=0, hold_rotations=True)
    P, gt = out.numpy(), c2w.numpy()
    s = (P[1:, :3, 3] * gt[1:, :3, 3]).sum() / (P[1:, :3, 3] ** 2).sum()  # the free scale, about frame 0
    assert torch.equal(out[:, :3, :3], start[:, :3, :3].double())  # rotations exactly as given
    assert info["median_px"][0] > 1 and info["median_px"][1] < 1e-4, info  # measured 2.0 px -> 0.0 px
    assert np.abs(s * P[:, :3, 3] - gt[:, :3, 3]).max() < 1e-6 and (s * Xo - X).norm(dim=-1).max() < 1e-5
    turned = compose_update(c2w, torch.tensor(np.c_[np.zeros((5, 3)), rng.normal(0, 0.02, (5, 3))]))  # 0.8-2.7 deg
    turned[0] = c2w[0]
    out2, _, info2 = bundle_adjust(T, obs, pts, turned, K.expand(5, 3, 3), fixed=0, hold_rotations=True)
    assert torch.equal(out2[:, :3, :3], turned[:, :3, :3].double()) and info2["cost"][1] < info2["cost"][0]
    assert rotation_error_deg(out2.numpy()[:, :3, :3], gt[:, :3, :3]).max() > 0.5  # nothing turned them back


def test_bundle_adjust_stops_once_the_poses_stand_still_at_the_same_minimum():
    """With a Huber threshold far below the noise (an L1-like cost) the relative-gain rule lets the solve run on
    while the poses barely move; the still rule stops it earlier, as near the same minimum as its tolerance says."""
    from ctnerf_lite.ctnerf import Tracks, bundle_adjust, rotation_error_deg

    K, X, c2w, f, t, uv = _scene(n_cams=6, n_pts=300, seed=5)
    rng = np.random.default_rng(6)
    T = Tracks(f, (uv + torch.tensor(rng.normal(0, 0.3, uv.shape))).float(), t, len(X))
    start = compose_update(c2w, torch.tensor(rng.normal(0, 0.03, (6, 6))))  # ~4 deg off
    start[0] = c2w[0]
    pts, obs = X + torch.tensor(rng.normal(0, 0.05, X.shape)), torch.ones(len(f), dtype=torch.bool)
    full, _, a = bundle_adjust(T, obs, pts, start, K.expand(6, 3, 3), fixed=0, delta=0.02)
    early, _, b = bundle_adjust(T, obs, pts, start, K.expand(6, 3, 3), fixed=0, delta=0.02, still_deg=1e-4)
    assert a["stopped"] == "gain" and b["stopped"] == "still" and b["steps"] < a["steps"]  # measured 54, 45
    moved = rotation_error_deg(start.numpy()[:, :3, :3], full.numpy()[:, :3, :3]).max()
    left = rotation_error_deg(early.numpy()[:, :3, :3], full.numpy()[:, :3, :3]).max()
    assert moved > 1.0 and left < 2e-3  # measured 4.4 deg solved, 8e-4 deg short of the full solve



def test_pose_covariance_predicts_the_spread_of_bundle_adjustment():
    """The final BA's covariance against a Monte Carlo reference: the same scene's observations drawn again with
    noise of 0.5 px, solved each time (least squares), and the spread of the solved rotations measured, relative to
    the gauge frame and to the frame before; each predicted 1-sigma (loosest axis) within 25 % of the measured.
    Rescaling the world leaves the rotations' sd as they are (the pinned scale turns no camera); the gauge frame has
    none."""
    import cv2

    from ctnerf_lite.ctnerf import Tracks, bundle_adjust, pose_covariance, rotation_sd_deg

    K, X, c2w, f, t, uv = _scene(n_cams=5, n_pts=60, seed=3)
    Ks, obs, sigma, chain = K.expand(5, 3, 3), torch.ones(len(f), dtype=torch.bool), 0.5, [0, 1, 2, 3, 4]
    T = Tracks(f, uv.float(), t, len(X))
    pred = rotation_sd_deg(*pose_covariance(T, obs, X, c2w, Ks, 0, sigma), c2w, chain, 0)
    big = c2w.clone()
    big[:, :3, 3] *= 3.0
    scaled = rotation_sd_deg(*pose_covariance(T, obs, 3.0 * X, big, Ks, 0, sigma), big, chain, 0)
    assert pred[0] == {"rot_sd_deg": 0.0}
    unseen = rotation_sd_deg(*pose_covariance(T, f != 2, X, c2w, Ks, 0, sigma), c2w, chain, 0)  # frame 2: no obs.
    assert unseen[2] == {"rot_sd_deg": None, "rel_rot_sd_deg": None} and unseen[3]["rel_rot_sd_deg"] is None
    assert unseen[1] == pytest.approx(pred[1], rel=0.5) and unseen[4]["rel_rot_sd_deg"] > 0  # the others keep one
    for k in chain[1:]:
        for key in ("rot_sd_deg", "rel_rot_sd_deg"):
            assert scaled[k][key] == pytest.approx(pred[k][key], rel=1e-3)

    def log_rot(R):
        return cv2.Rodrigues(np.ascontiguousarray(R))[0].ravel()

    rng = np.random.default_rng(0)
    g = c2w.numpy()[:, :3, :3]
    err_abs, err_rel = [], []
    for _ in range(80):
        Tn = Tracks(f, (uv + torch.tensor(rng.normal(0, sigma, uv.shape))).float(), t, len(X))
        o = bundle_adjust(Tn, obs, X, c2w, Ks, fixed=0, delta=1e9)[0].numpy()[:, :3, :3]
        err_abs.append([log_rot(g[b].T @ o[b]) for b in chain])
        err_rel.append([log_rot((g[b - 1].T @ g[b]).T @ (o[b - 1].T @ o[b])) for b in chain[1:]])
    err_abs, err_rel = np.array(err_abs), np.array(err_rel)

    def measured(e):  # [draws, 3] -> the loosest axis' sd, degrees
        return float(np.degrees(np.sqrt(np.linalg.eigvalsh(np.cov(e.T)).max())))

    for k in chain[1:]:  # measured 0.87 / 0.91, 0.35 / 0.91, 0.43 / 0.43, 0.54 / 0.75 against 0.91 / 0.91, 0.33 /
        # 0.96, 0.43 / 0.39, 0.53 / 0.72 predicted
        assert measured(err_abs[:, k]) == pytest.approx(pred[k]["rot_sd_deg"], rel=0.25)
        assert measured(err_rel[:, k - 1]) == pytest.approx(pred[k]["rel_rot_sd_deg"], rel=0.25)



def test_centre_sd_predicts_the_spread_of_a_turn_in_place_and_quiets_its_warning():
    """A camera that only turned (frame 2 stands where frame 1 stood) has no parallax with the frame before, yet the
    points triangulated from the others fix its position: the final BA's covariance says how well
    (:func:`centre_sd`, the 1-sigma of each step's centre over the scene's depth), checked against a Monte Carlo
    reference (the observations drawn again with 0.5 px of noise, solved each time, the free scale fixed to the
    truth's): each within 25 %.  The no-parallax warning then names frame 2 only where nothing fixes it (frame 2
    observes nothing: no bound, None)."""
    from ctnerf_lite.ctnerf import Tracks, bundle_adjust, centre_sd, chain_warnings, pose_covariance, project, se3_exp

    rng = np.random.default_rng(4)
    K = torch.tensor([[120.0, 0, 80], [0, 120.0, 60], [0, 0, 1]], dtype=torch.float64)
    n_pts = 150
    X = torch.tensor(np.concatenate([rng.uniform(-1.5, 1.5, (n_pts, 2)), rng.uniform(3, 5, (n_pts, 1))], 1))
    xi = torch.zeros(5, 6, dtype=torch.float64)
    xi[:, 0] = torch.tensor([0.0, 0.3, 0.3, 0.6, 0.9])  # frame 2 stands where frame 1 stood ...
    xi[2, 4] = 0.06  # ... and only turns (3.4 deg about y)
    c2w = se3_exp(xi)
    f, t = torch.arange(5).repeat_interleave(n_pts), torch.arange(n_pts).repeat(5)
    uv, _ = project(X[t], c2w[f], K)
    Ks, obs, sigma, chain = K.expand(5, 3, 3), torch.ones(len(f), dtype=torch.bool), 0.5, [0, 1, 2, 3, 4]
    T = Tracks(f, uv.float(), t, len(X))
    depth = float((X[t] - c2w[f, :3, 3]).norm(dim=-1).median())
    pred = centre_sd(*pose_covariance(T, obs, X, c2w, Ks, 0, sigma), c2w, chain, 0, depth)
    unseen = centre_sd(*pose_covariance(T, f != 2, X, c2w, Ks, 0, sigma), c2w, chain, 0, depth)
    assert set(pred) == {1, 2, 3, 4} and unseen[2] is None and unseen[3] is None and unseen[4] > 0
    draws = []
    for _ in range(80):
        Tn = Tracks(f, (uv + torch.tensor(rng.normal(0, sigma, uv.shape))).float(), t, len(X))
        C = bundle_adjust(Tn, obs, X, c2w, Ks, fixed=0, delta=1e9)[0][:, :3, 3]
        s = float((C * c2w[:, :3, 3]).sum() / (C * C).sum())  # the free scale, fixed to the truth's
        draws.append((s * (C[1:] - C[:-1]) - (c2w[1:, :3, 3] - c2w[:-1, :3, 3])).numpy())
    draws = np.array(draws)  # [80, 4, 3]: each step's centre error
    for k in chain[1:]:  # measured 0.0030 / 0.0030 / 0.0031 / 0.0035 against 0.0030 / 0.0031 / 0.0032 / 0.0032
        measured = float(np.sqrt(np.linalg.eigvalsh(np.cov(draws[:, k - 1].T)).max())) / depth
        assert measured == pytest.approx(pred[k], rel=0.25)
    uvk = uv.view(5, n_pts, 2)
    pairs = {(a, a + 1): (uvk[a].float(), uvk[a + 1].float(), torch.ones(n_pts)) for a in range(4)}
    kinds = [(w["frame"], w["kind"]) for w in chain_warnings(c2w, Ks, pairs, chain)]
    assert kinds == [(2, "no-parallax")]  # the pair alone cannot tell
    assert chain_warnings(c2w, Ks, pairs, chain, centre_sd=pred, max_centre_sd=0.01) == []  # the points fix it
    assert chain_warnings(c2w, Ks, pairs, chain, centre_sd=pred, max_centre_sd=0.001)[0]["frame"] == 2
    assert [w["frame"] for w in chain_warnings(c2w, Ks, pairs, chain, centre_sd=unseen)] == [2]


def test_a_field_that_ends_far_worse_than_it_began_is_warned_of():
    """field_warning compares the last refit (else post) stage's photometric loss with the first global BA's; the
    log entries are written here by hand, NaN losses (deferred frames' lines) skipped."""
    from ctnerf_lite.ctnerf import field_warning

    log = [{"stage": "init", "photo": 0.001}, {"stage": "global", "photo": float("nan")},
           {"stage": "global", "photo": 0.01}, {"stage": "global", "photo": 0.5}, {"stage": "post", "photo": 0.03}]
    assert field_warning(log) is None  # 3x: within 4x
    w = field_warning(log + [{"stage": "refit", "photo": 0.05}])
    assert w["kind"] == "field-fit" and w["frame"] is None and "5.0x its 0.0100" in w["message"]
    assert field_warning(log + [{"stage": "refit", "photo": 0.05}], max_ratio=0) is None  # off
    assert field_warning(log + [{"stage": "refit", "photo": 0.05}], max_ratio=6.0) is None
    assert field_warning([{"stage": "post", "photo": 1.0}]) is None  # no global BA (BARF): nothing to compare

def _line_matcher(centres, n_pts=400, seed=0, fov_half=0.6, yaw_deg=0.0, f=120.0, spread=(2.0, 1.5)):
    """Exact matches between cameras at ``centres`` [N,3] looking down +z, camera k turned k * ``yaw_deg`` about y,
    at points 3-5 deep: each pair's matches are the points both see within ``fov_half`` (tan of the half field of
    view)."""
    from ctnerf_lite.ctnerf import project, so3_exp

    rng = np.random.default_rng(seed)
    K = torch.tensor([[f, 0, 80], [0, f, 60], [0, 0, 1]], dtype=torch.float64)
    sx, sy = spread
    X = torch.tensor(np.concatenate([rng.uniform(-sx, sx + centres[:, 0].max(), (n_pts, 1)),
                                     rng.uniform(-sy, sy, (n_pts, 1)), rng.uniform(3, 5, (n_pts, 1))], 1))
    if yaw_deg:  # points all around, at 3-5 from the centre
        a = rng.uniform(-np.pi, np.pi, n_pts)
        X[:, 0], X[:, 2] = X[:, 2] * np.sin(a), X[:, 2] * np.cos(a)
    c2w = torch.eye(4, dtype=torch.float64).repeat(len(centres), 1, 1)
    c2w[:, :3, 3] = torch.as_tensor(centres, dtype=torch.float64)
    yaw = torch.zeros(len(centres), 3, dtype=torch.float64)
    yaw[:, 1] = torch.arange(len(centres)) * np.radians(yaw_deg)
    c2w[:, :3, :3] = so3_exp(yaw)

    def seen(k):
        d = (X - c2w[k, :3, 3]) @ c2w[k, :3, :3]  # in camera k
        return (d[:, 2] > 0) & (d[:, 0].abs() < fov_half * d[:, 2]) & (d[:, 1].abs() < fov_half * d[:, 2])

    def matcher(i, j):
        s = seen(i) & seen(j)
        m = int(s.sum())
        q, _ = project(X[s], c2w[i].expand(m, 4, 4), K.expand(m, 3, 3))
        p, _ = project(X[s], c2w[j].expand(m, 4, 4), K.expand(m, 3, 3))
        return q.float().numpy(), p.float().numpy(), np.ones(m, np.float32)

    return K.float().numpy(), matcher


@pytest.mark.parametrize("case", ["video", "wide steps", "a slow stretch", "no parallax", "overlap runs out"])
def test_choose_keyframes_by_parallax(case):
    """Keyframes by parallax on exact matches: frames 0.02 apart at 3-5 deep (~0.3 deg a step) become keyframes
    every 4th or 5th, the first whose angle to the last keyframe reaches 1 deg; frames 0.3 apart are all keyframes
    (so the run is the chain as before), and so are wide steps with a slow stretch (3 of 10 pairs): only a sequence
    whose median step lacks parallax is taken as a video; identical frames end a gap only at keyframe_max_gap;
    through a long lens, where the overlap with the last keyframe falls below half before the parallax grows, the
    gap ends at the last frame that kept it."""
    from ctnerf_lite.ctnerf import Optimiser, two_view_parallax

    n = {"video": 21, "wide steps": 8, "a slow stretch": 11, "no parallax": 25, "overlap runs out": 12}[case]
    step = {"video": 0.02, "wide steps": 0.3, "a slow stretch": 0.3, "no parallax": 0.0, "overlap runs out": 0.01}[case]
    steps = np.full(n - 1, step)
    if case == "a slow stretch":
        steps[3:6] = 0.01
    centres = np.stack([np.r_[0, np.cumsum(steps)], np.zeros(n), np.zeros(n)], 1)
    if case == "overlap runs out":  # a long lens (1.1 deg wide): the view slides off before the parallax grows
        K, matcher = _line_matcher(centres, n_pts=3000, fov_half=0.01, f=12000.0, spread=(0.06, 0.05))
    else:
        K, matcher = _line_matcher(centres)
    cfg = get_config("smoke", keyframe_min_deg=30.0 if case == "overlap runs out" else 1.0, keyframe_max_gap=10,
                     defer_min_matches=5)  # (30 deg: only the overlap ends a gap there)
    opt = Optimiser(np.zeros((n, 8, 8, 3), np.float32), K, cfg, matcher)
    keys = opt.choose_keyframes()
    entry = opt.log[-1]
    assert entry["stage"] == "keyframes" and entry["keyframes"] == keys and not opt.pairs  # nothing kept
    if case == "video":
        assert keys[:3] == [0, 4, 8] and keys[-1] == 20 and opt.keyframes == keys, keys  # measured 0 4 8 13 17 20
        assert all(3 <= b - a <= 5 for a, b in zip(keys[:-2], keys[1:-1])), keys
        assert opt.is_between(5) and not opt.is_between(4)
        for a, b, v in entry["parallax_deg"][:-1]:  # each keyframe the first at >= 1 deg, the frames between below
            assert ((v or 0.0) >= 1.0) == (b in keys), (a, b, v)  # None: no two-view solution (measured: 1 step)
        q, p, _ = matcher(0, 4)
        assert abs(two_view_parallax(q, p, K)[0] - 1.15) < 0.1  # 0.08 apart at a median ~4 deep
    elif case in ("wide steps", "a slow stretch"):
        assert keys == list(range(n)) and opt.keyframes is None and not opt.is_between(3)
        low = [k for k, v in enumerate(entry["consecutive_parallax_deg"]) if (v or 0.0) < 1.0]
        assert low == ([3, 4, 5] if case == "a slow stretch" else []), entry["consecutive_parallax_deg"]
        assert entry["consecutive_parallax_deg_median"] > 3 and entry["parallax_deg"] == []
    elif case == "no parallax":
        assert keys == [0, 10, 20, 24], entry["parallax_deg"]
    else:  # 0.01 a step (0.14 deg of parallax) with a view 0.08 wide: the overlap with frame 0 falls off
        counts = [len(matcher(0, j)[0]) for j in range(1, 11)]
        assert all(a > b for a, b in zip(counts[:-1], counts[1:]))
        assert keys[1] == 1 + max(k for k in range(10) if counts[k] >= 0.5 * counts[0]) == 4, (counts, entry)
        assert keys == [0, 4, 8, 11], keys  # each gap ends as the last: the same geometry from each keyframe
    cfg0 = cfg.replace(keyframe_min_deg=0.0)
    opt0 = Optimiser(np.zeros((n, 8, 8, 3), np.float32), K, cfg0, matcher)
    assert opt0.choose_keyframes() == list(range(n)) and opt0.keyframes is None

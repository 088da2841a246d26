"""Part 2 of the method: encodings, fields, sampling, volume rendering."""
import math

import numpy as np
import pytest
import torch

from ctnerf_lite.config import get_config
from ctnerf_lite.ctnerf import (
    MLPField,
    SceneBox,
    TriPlaneField,
    c2f_weights,
    composite,
    distortion_loss,
    make_field,
    pixel_rays,
    positional_encoding,
    render_image,
    render_rays,
    sample_depths,
)


def test_c2f_weights():
    assert torch.equal(c2f_weights(0.0, 5), torch.zeros(5))
    assert torch.equal(c2f_weights(5.0, 5), torch.ones(5))
    w = c2f_weights(2.3, 5)
    assert torch.allclose(w, torch.tensor([1, 1, (1 - math.cos(math.pi * 0.3)) / 2, 0, 0]))
    assert (w[:-1] >= w[1:]).all()


def test_positional_encoding():
    x = torch.randn(4, 3)
    e = positional_encoding(x, 10)
    assert e.shape == (4, 63)
    assert torch.allclose(e[:, 3:6], torch.sin(math.pi * x))
    assert torch.allclose(positional_encoding(x, 10, alpha=10.0), e)
    e0 = positional_encoding(x, 10, alpha=0.0)
    assert torch.equal(e0[:, :3], x) and torch.equal(e0[:, 3:], torch.zeros(4, 60))


def _pe_reference(x: np.ndarray, L: int) -> np.ndarray:
    """NeRF's encoding written out: [x, sin(2^0 pi x), cos(2^0 pi x), ..., sin(2^(L-1) pi x), cos(...)]."""
    out = [x]
    for k in range(L):
        out += [np.sin(2.0 ** k * np.pi * x), np.cos(2.0 ** k * np.pi * x)]
    return np.concatenate(out, -1)


def test_mlp_field_is_the_papers():
    """The 8x128 MLP against a numpy forward written from the paper's figure (PE L=10 / L=4, ReLU, the encoded
    input concatenated again before the 5th layer, softplus density, a 128-feature layer, the view-direction
    branch 128+27 -> 64 -> 3 with a sigmoid), using the module's own weights."""
    f = MLPField().double()
    assert len(f.layers) == 8 and all(layer.out_features == 128 for layer in f.layers)
    assert f.layers[4].in_features == 128 + 63  # skip connection into the 5th layer
    x, d = torch.rand(2, 5, 3, dtype=torch.float64) * 2 - 1, torch.nn.functional.normalize(
        torch.randn(2, 5, 3, dtype=torch.float64), dim=-1)
    rgb, sigma = f(x, d, None)
    assert rgb.shape == (2, 5, 3) and sigma.shape == (2, 5)
    W = {k: v.detach().numpy() for k, v in f.state_dict().items()}
    lin = lambda h, name: h @ W[f"{name}.weight"].T + W[f"{name}.bias"]  # noqa: E731
    ex = _pe_reference(x.numpy(), 10)
    h = ex
    for i in range(8):
        if i == 4:
            h = np.concatenate([h, ex], -1)
        h = np.maximum(lin(h, f"layers.{i}"), 0)
    sig = np.log1p(np.exp(lin(h, "sigma")[..., 0]))
    g = np.concatenate([lin(h, "feat"), _pe_reference(d.numpy(), 4)], -1)
    col = 1 / (1 + np.exp(-lin(np.maximum(lin(g, "rgb.0"), 0), "rgb.2")))
    assert np.abs(sigma.detach().numpy() - sig).max() <= 1e-10 and np.abs(rgb.detach().numpy() - col).max() <= 1e-10


@pytest.mark.parametrize("kind", ["mlp", "triplane"])
def test_coarse_to_fine_blocks_fine_detail(kind):
    """At alpha = 0 the finest band / level has no effect on the output and gets no gradient."""
    f = make_field(get_config("smoke", field=kind))
    x = torch.rand(64, 3) * 2 - 1
    d = torch.nn.functional.normalize(torch.randn(64, 3), dim=-1)
    rgb, sigma = f(x, d, 0.0)
    (rgb.sum() + sigma.sum()).backward()
    if kind == "triplane":
        assert f.planes[-1].grad.abs().max() == 0 and f.planes[0].grad.abs().max() > 0
    else:  # the MLP itself: its output at alpha=0 is the output of the encoding with every band zeroed
        assert not torch.allclose(f(x, d, None)[0], rgb)  # alpha changes what the field computes
        f2 = make_field(get_config("smoke", field=kind))
        f2.load_state_dict(f.state_dict())
        bump = x + 1e-3 * torch.randn_like(x)  # a tiny move: bands would change the output, identity barely
        r0, s0 = f(x, d, 0.0)
        r1, s1 = f2(bump, d, 0.0)
        rf0, _ = f(x, d, None)
        rf1, _ = f2(bump, d, None)
        assert (r1 - r0).abs().max() < 0.3 * (rf1 - rf0).abs().max()


def _bilinear_by_hand(plane: np.ndarray, u: float, v: float) -> np.ndarray:
    """plane [C, r, r] sampled at normalised (u, v) in [-1, 1] (u along the last axis), pixel centres at
    (k + 0.5) / r * 2 - 1 (align_corners=False), clamped at the border -> [C]."""
    r = plane.shape[-1]
    x = min(max(((u + 1) * r - 1) / 2, 0.0), r - 1.0)
    y = min(max(((v + 1) * r - 1) / 2, 0.0), r - 1.0)
    x0, y0 = min(int(np.floor(x)), r - 2), min(int(np.floor(y)), r - 2)
    fx, fy = x - x0, y - y0
    return ((1 - fx) * (1 - fy) * plane[:, y0, x0] + fx * (1 - fy) * plane[:, y0, x0 + 1]
            + (1 - fx) * fy * plane[:, y0 + 1, x0] + fx * fy * plane[:, y0 + 1, x0 + 1])


@pytest.mark.parametrize("alpha", [None, 0.5])
def test_triplane_against_a_hand_written_forward(alpha):
    """Features = bilinear samples of the xy, xz and yz planes of every level (written out here, not
    grid_sample), levels >= 1 weighted by the coarse-to-fine window; sigma = softplus(decoder + bias) inside the
    box and exactly 0 outside.  Catches swapped plane axes, align_corners=True, a missing level weight and
    density leaking out of the box."""
    torch.manual_seed(0)
    f = TriPlaneField((4, 8), 3, 16, init_scale=1.0, density_bias=0.3).double()
    x = torch.tensor([[0.31, -0.62, 0.05], [-0.97, 0.88, -0.4], [1.0, -1.0, 0.2], [0.2, 0.1, 1.02]],
                     dtype=torch.float64)
    feats = f.features(x, alpha).detach().numpy()  # [4, 3 * 3 * 2]
    w = [1.0, 1.0] if alpha is None else [1.0] + c2f_weights(alpha, 1).tolist()
    for m, (a, b, c) in enumerate(x.tolist()):
        hand = np.concatenate([wk * _bilinear_by_hand(P[k].detach().numpy(), u, v)
                               for wk, P in zip(w, f.planes) for k, (u, v) in enumerate([(a, b), (a, c), (b, c)])])
        assert np.allclose(feats[m], hand, atol=1e-12), m
    rgb, sigma = f(x, torch.zeros_like(x), alpha)
    h = f.decoder(torch.as_tensor(feats))
    sig_hand = torch.nn.functional.softplus(h @ f.sigma.weight[0] + f.sigma.bias[0] + 0.3)
    assert torch.allclose(sigma[:3], sig_hand[:3], atol=1e-12) and (sigma[:3] > 0).all()
    assert sigma[3] == 0  # z = 1.02: outside the box, however dense the planes say it is
    assert torch.allclose(rgb, torch.sigmoid(f.rgb(h)), atol=1e-12)


@pytest.mark.parametrize("scale,shift", [((1.0, 1.0, 1.0), (0.0, 0.0, 0.0)), ((2.4, 2.4, 2.4), (0.2, -0.1, 0.5)),
                                         ((1.5, 2.0, 3.0), (0.0, 0.3, -0.6))])
def test_triplane_rebox_keeps_the_field_where_the_old_box_was(scale, shift):
    """rebox(scale, shift): the field at new coordinates y equals the old field at y * scale + shift.  Planes that
    are linear in their texel coordinates are reproduced exactly by bilinear resampling, so inside the old box
    (between its outermost texel centres) the densities and colours agree to rounding; texels beyond it are fresh
    initial features (|f| <= init_scale); scale 1, shift 0 is the identity."""
    torch.manual_seed(0)
    f = TriPlaneField((32, 64), 2, 16, init_scale=0.1).double()
    with torch.no_grad():
        for P in f.planes:
            r = P.shape[-1]
            t = (torch.arange(r, dtype=torch.float64) + 0.5) / r * 2 - 1
            vv, uu = torch.meshgrid(t, t, indexing="ij")
            coef = torch.randn(3, 2, 3, dtype=torch.float64)  # [plane, channel, (u, v, 1)]
            P.copy_(coef[..., 0, None, None] * uu + coef[..., 1, None, None] * vv + coef[..., 2, None, None])
    old = [P.detach().clone() for P in f.planes]
    # old coordinates whose neighbouring new texels (at most 2 * 3 / 32 apart in old units) all lie inside the old
    # texel centres (|u| <= 1 - 1 / 32): where the resampled planes are exact
    x_old = torch.rand(200, 3, dtype=torch.float64) * 1.4 - 0.7
    sc, sh = torch.tensor(scale, dtype=torch.float64), torch.tensor(shift, dtype=torch.float64)
    y = (x_old - sh) / sc  # the same points in the new coordinates
    d = torch.zeros_like(x_old)
    rgb0, sigma0 = f(x_old, d)
    f.rebox(sc, sh, torch.Generator().manual_seed(1))
    rgb1, sigma1 = f(y, d)
    assert torch.allclose(sigma1, sigma0, atol=1e-9) and torch.allclose(rgb1, rgb0, atol=1e-9)
    if scale == (1.0, 1.0, 1.0):
        assert all(torch.allclose(P, Q, atol=1e-12) for P, Q in zip(f.planes, old))
    else:
        P, r = f.planes[-1], f.planes[-1].shape[-1]
        t = (torch.arange(r, dtype=torch.float64) + 0.5) / r * 2 - 1
        far_u = (t * sc[0] + sh[0]).abs() > 1  # columns of the xy plane beyond the old box along x
        assert far_u.any() and (P[0][:, :, far_u].abs() <= 0.1).all()
        assert not torch.allclose(P[0][:, :, far_u], old[-1][0][:, :, far_u])


def test_sample_depths_inverse_depth_spacing():
    t = sample_depths(3, 16, 1.0, 10.0, stratified=False)
    disp = 1 / t
    assert (t[:, 1:] > t[:, :-1]).all() and (t > 1.0).all() and (t < 10.0).all()
    assert torch.allclose(disp[:, 1:] - disp[:, :-1], (disp[:, 1] - disp[:, 0])[:, None].expand(3, 15), atol=1e-6)
    ts = sample_depths(1000, 8, 1.0, 10.0, stratified=True, generator=torch.Generator().manual_seed(0))
    assert (ts >= 1.0).all() and (ts <= 10.0).all() and (ts[:, 1:] >= ts[:, :-1]).all()


def test_sample_depths_log_spacing():
    """Equal steps in log depth: consecutive ratios all (far / near)^(1/S), the first at near * ratio^(1/2)."""
    t = sample_depths(2, 16, 0.5, 8.0, stratified=False, spacing="log")
    ratio = 16.0 ** (1 / 16)
    assert torch.allclose(t[:, 1:] / t[:, :-1], torch.full((2, 15), ratio), atol=1e-5)
    assert torch.allclose(t[:, 0], torch.full((2,), 0.5 * ratio ** 0.5), atol=1e-6)
    ts = sample_depths(1000, 8, 0.5, 8.0, stratified=True, generator=torch.Generator().manual_seed(0), spacing="log")
    assert (ts >= 0.5).all() and (ts <= 8.0).all() and (ts[:, 1:] >= ts[:, :-1]).all()
    with pytest.raises(ValueError, match="spacing must be"):
        sample_depths(1, 4, 0.5, 8.0, spacing="auto")  # 'auto' is resolved by the run, never passed down


def test_volume_rendering_of_a_slab_is_analytic():
    """Constant density sigma between z0 and z1: opacity 1 - exp(-sigma L), depth E[z | hit]."""
    z0, z1, sig = 2.0, 3.0, 1.7
    n = 20000
    t = torch.linspace(0.5, 6.0, n, dtype=torch.float64)[None]
    mid = t  # sample k covers [t_k, t_{k+1})
    sigma = ((mid >= z0) & (mid < z1)).double() * sig
    rgb = torch.ones(1, n, 3, dtype=torch.float64) * torch.tensor([0.2, 0.5, 0.9], dtype=torch.float64)
    out = composite(sigma, rgb, t, torch.ones(1, dtype=torch.float64))
    L = z1 - z0
    op = 1 - math.exp(-sig * L)
    zexp = z0 + 1 / sig - L * math.exp(-sig * L) / op
    assert float(out["opacity"]) == pytest.approx(op, abs=2e-4)
    assert float(out["depth"]) == pytest.approx(zexp, abs=2e-3)
    assert torch.allclose(out["rgb"][0], torch.tensor([0.2, 0.5, 0.9], dtype=torch.float64) * op, atol=2e-4)
    # the metric length of a non-unit direction scales the optical thickness
    out2 = composite(sigma, rgb, t, torch.full((1,), 2.0, dtype=torch.float64))
    assert float(out2["opacity"]) == pytest.approx(1 - math.exp(-2 * sig * L), abs=2e-4)
    # on white the residual transmittance shows as white: rgb * op + (1 - op)
    out3 = composite(sigma, rgb, t, torch.ones(1, dtype=torch.float64), white_bg=True)
    assert torch.allclose(out3["rgb"][0], torch.tensor([0.2, 0.5, 0.9], dtype=torch.float64) * op + (1 - op),
                          atol=2e-4)


@pytest.mark.parametrize("scene, expected", [("object on white", "white"), ("object on black", "black"),
                                             ("room", "black"), ("white object on black", "black")])
def test_background_is_estimated_from_the_image_borders(scene, expected):
    """'auto' composites on white only where most border pixels are near white (an object on white); a dark
    background, a textured room, and a white object filling the middle of a black frame are 'black'.  An explicit
    choice is kept, and a decided config comes back unchanged (a resumed run decides the same)."""
    from ctnerf_lite.ctnerf import estimate_background, resolve_background
    from data_tools.synth import make_scene

    rng = np.random.default_rng(0)
    imgs = np.zeros((4, 48, 64, 3))
    if scene == "room":
        imgs = make_scene("orbit", 4, (64, 48), ss=1)[0]
    else:
        imgs[:] = 1.0 if scene == "object on white" else 0.0
        imgs[:, 8:40, 12:52] = 1.0 if scene == "white object on black" else rng.uniform(0, 0.8, (4, 32, 40, 3))
        imgs += rng.normal(0, 0.01, imgs.shape)  # sensor noise: near white, not exactly 1
        imgs = imgs.clip(0, 1)
    name, share = estimate_background(imgs)
    assert name == expected, (name, share)
    assert (share > 0.95) if expected == "white" else (share < 0.05)
    cfg = resolve_background(get_config("smoke"), imgs)
    assert (cfg.background, cfg.white_bg) == (expected, expected == "white")
    assert resolve_background(cfg, imgs) is cfg
    for chosen in ("white", "black"):
        c = resolve_background(get_config("smoke", background=chosen), imgs)
        assert (c.background, c.white_bg) == (chosen, chosen == "white")
    from ctnerf_lite.ctnerf import make_optimiser  # an optimiser made directly decides it the same way

    K = np.array([[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]])
    assert make_optimiser(imgs.astype(np.float32), K, get_config("smoke"), None).cfg.white_bg == (expected == "white")


def test_distortion_loss_matches_brute_force():
    g = torch.Generator().manual_seed(0)
    w = torch.rand(4, 12, generator=g)
    w = w / w.sum(-1, keepdim=True) * 0.9
    t = sample_depths(4, 12, 1.0, 8.0, stratified=True, generator=g)
    s = (1 / t - 1) / (1 / 8.0 - 1)
    ds = torch.cat([s[:, 1:] - s[:, :-1], 1 - s[:, -1:]], -1)
    brute = (w[:, :, None] * w[:, None, :] * (s[:, :, None] - s[:, None, :]).abs()).sum((1, 2))
    brute = (brute + (w**2 * ds).sum(-1) / 3).mean()
    assert torch.allclose(distortion_loss(w, t, 1.0, 8.0), brute, atol=1e-6)
    # concentrating the weights lowers it
    w_peak = torch.zeros(1, 12)
    w_peak[0, 5] = 0.9
    w_flat = torch.full((1, 12), 0.9 / 12)
    assert distortion_loss(w_peak, t[:1], 1.0, 8.0) < distortion_loss(w_flat, t[:1], 1.0, 8.0)


def test_render_rays_and_image_shapes_and_gradients():
    f = TriPlaneField((8, 16), 2, 16)
    box = SceneBox(torch.zeros(3), 4.0)
    K = torch.tensor([[20.0, 0, 8], [0, 20.0, 6], [0, 0, 1]])
    c2w = torch.eye(4)
    uv = torch.rand(10, 2) * torch.tensor([16.0, 12.0])
    o, d = pixel_rays(uv, c2w, K)
    out = render_rays(f, o, d, box, 0.5, 6.0, 16)
    assert out["rgb"].shape == (10, 3) and out["depth"].shape == (10,) and out["weights"].shape == (10, 16)
    out["rgb"].sum().backward()
    assert all(p.grad is not None for p in f.planes)
    img = render_image(f, c2w, K, 16, 12, box, 0.5, 6.0, 16)
    assert img["rgb"].shape == (12, 16, 3) and img["depth"].shape == (12, 16)
    assert np.isfinite(img["depth"].numpy()).all()


class _Wall(torch.nn.Module):
    """An opaque wall at world z = 3 (box centre 0, radius 4: normalised z = 0.75), red in front of nothing."""

    def forward(self, x, d, alpha=None):
        sigma = torch.where(x[..., 2] > 0.75, torch.full_like(x[..., 2], 1e4), torch.zeros_like(x[..., 2]))
        return torch.tensor([1.0, 0.0, 0.0]).expand(*x.shape[:-1], 3), sigma


def test_rendered_depth_is_z_of_the_first_surface():
    """A wall at z = 3 in front of a camera at the origin: every pixel renders it red and at z-depth 3 (within one
    sample spacing), the corners too — ray length there is 3 / cos(theta) = 3.35, so a depth measured along the
    ray fails; render_image agrees with render_rays at the pixel centres (+0.5)."""
    box = SceneBox(torch.zeros(3), 4.0)
    K = torch.tensor([[20.0, 0, 8], [0, 20.0, 6], [0, 0, 1]])
    img = render_image(_Wall(), torch.eye(4), K, 16, 12, box, 0.5, 6.0, 256)
    assert torch.allclose(img["rgb"], torch.tensor([1.0, 0.0, 0.0]).expand(12, 16, 3), atol=1e-4)
    spacing = 3.0 ** 2 * (1 / 0.5 - 1 / 6.0) / 255  # inverse-depth samples: their spacing at z = 3 (0.065)
    assert (img["depth"] - 3.0).abs().max() < spacing and img["depth"].std() < 1e-4, img["depth"]
    uv = torch.tensor([[0.5, 0.5], [15.5, 11.5], [7.5, 3.5]])
    o, d = pixel_rays(uv, torch.eye(4), K)
    r = render_rays(_Wall(), o, d, box, 0.5, 6.0, 256, stratified=False)
    assert torch.allclose(r["depth"], img["depth"][[0, 11, 3], [0, 15, 7]], atol=1e-5)


def test_scene_contraction_closed_form():
    """mip-NeRF 360's contraction (L-infinity form): inside the box y = inner * (x - c) / r; outside, a point at n
    box radii lands at inner + (1 - inner)(1 - 1/n) along its own direction — continuous at the box, monotone
    along a ray, and the whole space (to 1e9 radii) inside the cube; without contraction: (x - c) / r."""
    c = torch.tensor([0.0, 0.0, 1.0])
    box, plain = SceneBox(c, 2.0, contract=True, inner=0.75), SceneBox(c, 2.0)
    x = torch.tensor([[1.0, -0.5, 2.0], [0.0, 0.0, 7.0], [8.0, 2.0, 1.0]])  # inside, 3 radii ahead, 4 radii aside
    want = torch.tensor([[0.375, -0.1875, 0.375], [0.0, 0.0, 0.75 + 0.25 * (2 / 3)], [0.9375, 0.9375 / 4, 0.0]])
    assert torch.allclose(box.normalise(x), want, atol=1e-6)
    assert torch.allclose(plain.normalise(x), (x - c) / 2.0)
    t = torch.cat([torch.zeros(1), torch.logspace(-3, 9, 20001)]).double()[:, None]  # [T, 1]
    ray = c.double() + t * torch.tensor([0.6, -0.3, 0.74]).double()  # [T, 3]
    y = box.normalise(ray)
    n = y.abs().amax(-1)
    assert (n[1:] - n[:-1] >= -1e-7).all() and n.max() < 1.0
    edge = box.normalise(c + torch.tensor([[2.0 - 1e-4, 0, 0], [2.0 + 1e-4, 0, 0]]))
    assert (edge[1] - edge[0]).abs().max() < 1e-3  # continuous where the box ends


class _FarWall(torch.nn.Module):
    """Opaque where the contracted z passes that of world z = 10 (the box: centre 0, radius 4, inner 0.75)."""

    def forward(self, x, d, alpha=None):
        z_star = 0.75 + 0.25 * (1 - 4 / 10)
        sigma = torch.where(x[..., 2] > z_star, torch.full_like(x[..., 2], 1e4), torch.zeros_like(x[..., 2]))
        return torch.ones(*x.shape[:-1], 3), sigma


def test_contraction_renders_a_wall_beyond_the_box():
    """A wall at z = 10, beyond a box of radius 4: with contraction the field can hold it and the camera renders
    depth 10 (within one sample spacing); read without contraction the same coordinates put it at z = 0.9 * 4."""
    K = torch.tensor([[20.0, 0, 8], [0, 20.0, 6], [0, 0, 1]])
    uv = torch.tensor([[7.5, 5.5], [8.5, 6.5]])  # near the centre: the wall is the contracted-z face there
    o, d = pixel_rays(uv, torch.eye(4), K)
    z = render_rays(_FarWall(), o, d, SceneBox(torch.zeros(3), 4.0, contract=True), 0.5, 50.0, 512,
                    stratified=False)["depth"]
    spacing = 10.0 ** 2 * (1 / 0.5 - 1 / 50.0) / 511
    assert (z - 10.0).abs().max() < spacing, z
    none = render_rays(_FarWall(), o, d, SceneBox(torch.zeros(3), 4.0), 0.5, 50.0, 512, stratified=False)
    assert (none["depth"] - 3.6).abs().max() < 3.6 ** 2 * (1 / 0.5 - 1 / 50.0) / 511, none["depth"]


def test_bounds_from_depth_closed_form():
    """One camera at the origin looking down +z at a wall 2 units away, 40x30 pixels, f = 20: the surface points
    span x in +-(20 - 0.5) / 20 * 2 and y in +-(15 - 0.5) / 20 * 2 at z = 2 (pixel centres, step 1), with the
    camera centre the box spans z in [0, 2]; near = 0.9 * 2, far = 1.05 * 2."""
    from ctnerf_lite.ctnerf import bounds_from_depth

    K = np.array([[20.0, 0, 20], [0, 20.0, 15], [0, 0, 1]])
    box, near, far = bounds_from_depth(np.full((1, 30, 40), 2.0), np.eye(4)[None], K, step=1)
    hx, hy = (20 - 0.5) / 20 * 2, (15 - 0.5) / 20 * 2
    assert np.allclose(box.center.numpy(), [0, 0, 1.0], atol=1e-6)
    assert box.radius == pytest.approx(1.05 * max(hx, hy, 1.0), rel=1e-6)  # the widest side: x
    assert near == pytest.approx(1.8) and far == pytest.approx(2.1)
    with pytest.raises(ValueError, match="no finite positive depth"):
        bounds_from_depth(np.full((1, 4, 4), np.inf), np.eye(4)[None], K)

"""Procedural synthetic scenes with exact RGB and exact z-depth, for any pinhole camera.

The scene is a room (floor, walls, ceiling) with a few objects in the middle: spheres,
rotated boxes and a capped cylinder. Every surface carries a *solid* texture (a function of
the 3D surface point, so it is identical from every view) made of value noise at several
octaves, mapped through a contrast curve so that it has blobs and edges at many scales:
SIFT and optical flow find structure at 120x90 as well as at 480x360. Shading is Lambertian
under a fixed light, i.e. view independent, so photometric consistency holds exactly
(up to anti-aliasing and 8-bit quantisation).

Rendering is analytic ray casting in numpy (no GPU, no files). Colours are supersampled
``ss x ss`` inside each pixel; depth is the z-depth of the ray through the pixel centre
(pixel centres at +0.5, OpenCV camera axes, world z up).

Trajectories: ``orbit`` (full 360 deg, elevation varying), ``free`` (handheld-like: irregular
speed, roll, wandering look-at point), ``forward`` (LLFF-like, facing one side) and ``walk`` (a handheld walk
past the objects, looking ahead: forward motion, so the epipole lies inside the image).

Variants (``variant=``), each harder for a matcher or for the field than the default ``room``:

==============  ==========================================================================
``room``        the default: a room full of large objects, rich unique noise textures
``weak``        weak texture: mostly plain surfaces, a few low-contrast blobs, no speckle
``repetitive``  tiles, bricks and grids: periodic textures whose matches agree locally and are wrong
``distant``     the walls 12x farther away (little parallax, far depth), the same objects
``table``       small objects on a table in a plain room, cameras close around them
``dark``        one object-centric group on a black background (no room): masks, no background depth
``light``       the default room with the light turning and the exposure falling along the path
==============  ==========================================================================

Where a ray hits nothing (``dark``), the colour is the background and the depth is 0 (= no surface).
The seed also shifts the textures and the orbit's phase, so seeds give different sequences.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

# ----------------------------------------------------------------------------- the scene

ROOM_LO = np.array([-6.0, -6.0, 0.0])
ROOM_HI = np.array([6.0, 6.0, 5.0])
LIGHT = np.array([0.45, 0.3, 0.84]) / np.linalg.norm([0.45, 0.3, 0.84])
LOOK_AT = np.array([0.0, 0.0, 0.6])

# (kind, params, palette A, palette B, texture frequency per unit length)
OBJECTS = [
    ("sphere", dict(c=(0.0, 0.0, 0.8), r=0.8), (0.85, 0.35, 0.15), (0.15, 0.10, 0.45), 2.0),
    ("box", dict(c=(1.35, 0.65, 0.5), h=(0.45, 0.45, 0.5), yaw=30.0), (0.20, 0.60, 0.25), (0.95, 0.90, 0.55), 2.5),
    ("box", dict(c=(-1.15, 0.95, 0.35), h=(0.6, 0.3, 0.35), yaw=-20.0), (0.90, 0.85, 0.80), (0.45, 0.15, 0.20), 3.0),
    ("cylinder", dict(c=(0.45, -1.35), r=0.35, z0=0.0, z1=1.6), (0.15, 0.45, 0.80), (0.95, 0.95, 0.95), 3.0),
    ("sphere", dict(c=(-0.95, -1.0, 0.45), r=0.45), (0.95, 0.80, 0.10), (0.30, 0.05, 0.05), 3.5),
    ("box", dict(c=(-1.9, -0.1, 0.9), h=(0.2, 0.2, 0.9), yaw=10.0), (0.55, 0.20, 0.65), (0.90, 0.95, 0.85), 3.0),
]
ROOM_PALETTE = {  # surface id -> (A, B, freq)
    "floor": ((0.55, 0.45, 0.35), (0.20, 0.15, 0.12), 1.2),
    "wall": ((0.80, 0.82, 0.75), (0.25, 0.35, 0.45), 0.9),
    "ceiling": ((0.9, 0.9, 0.9), (0.6, 0.55, 0.5), 0.8),
}

_PERM = np.random.default_rng(12345).permutation(256).astype(np.int64)
_PERM = np.concatenate([_PERM, _PERM])
_LATTICE = np.random.default_rng(54321).random(256)


def value_noise(x: np.ndarray) -> np.ndarray:
    """Smooth 3D value noise in [0, 1].  x: [M, 3] -> [M]."""
    i = np.floor(x).astype(np.int64)
    f = x - i
    w = f * f * (3.0 - 2.0 * f)  # smoothstep weights  [M, 3]
    i &= 255
    out = np.zeros(len(x))
    for dx in (0, 1):
        wx = w[:, 0] if dx else 1.0 - w[:, 0]
        hx = _PERM[i[:, 0] + dx]
        for dy in (0, 1):
            wy = w[:, 1] if dy else 1.0 - w[:, 1]
            hy = _PERM[hx + ((i[:, 1] + dy) & 255)]
            for dz in (0, 1):
                wz = w[:, 2] if dz else 1.0 - w[:, 2]
                h = _PERM[hy + ((i[:, 2] + dz) & 255)]
                out += wx * wy * wz * _LATTICE[h]
    return out


def fbm(x: np.ndarray, octaves: int = 6, gain: float = 0.55) -> np.ndarray:
    """Fractal sum of value noise over ``octaves`` doublings of frequency, in ~[0, 1].  [M,3] -> [M]."""
    total, amp, norm = np.zeros(len(x)), 1.0, 0.0
    for o in range(octaves):
        total += amp * value_noise(x * (2.0**o) + 17.31 * o)
        norm += amp
        amp *= gain
    return total / norm


def _texture(points: np.ndarray, a, b, freq: float, salt: float, style: str = "noise") -> np.ndarray:
    """Solid texture.  [M,3] -> [M,3].

    'noise': two-colour blobs with edges at several scales, plus fine speckle (the default: rich, unique).
    'weak': mostly colour A, a few large blobs at 15 % contrast, no speckle (few, weak features).
    'tiles': a periodic grid of tiles / bricks with dark grout and only a faint noise (repetitive).
    """
    a, b = np.asarray(a), np.asarray(b)
    if style == "weak":
        n = fbm(points * freq * 0.5 + salt, octaves=2)
        m = np.clip((n - 0.6) * 3.0, 0.0, 1.0)
        return np.clip(a[None] * (1 - 0.15 * m[:, None]) + 0.15 * b[None] * m[:, None], 0.0, 1.0)
    if style == "tiles":
        g = points * freq * 1.5
        row = np.floor(g[:, 2])
        cell = np.floor(g + np.stack([0.5 * (row % 2), 0.5 * (row % 2), np.zeros_like(row)], 1))  # bricks
        frac = g - np.floor(g)
        grout = (np.minimum(frac, 1 - frac) < 0.06).sum(1) >= 2  # lines where two coordinates near a seam
        m = (cell.sum(1) % 2)[:, None]
        col = a[None] * (1 - m) + b[None] * m
        col = col * (0.93 + 0.14 * fbm(points * freq * 0.3 + salt, octaves=2))[:, None]
        return np.clip(np.where(grout[:, None], 0.25 * col, col), 0.0, 1.0)
    p = points * freq + salt
    n = fbm(p, octaves=6)
    m = np.clip((n - 0.5) * 4.0 + 0.5, 0.0, 1.0)  # contrast curve: blobs with crisp edges
    fine = fbm(p * 4.0 + 3.7, octaves=3)  # high-frequency detail (visible at high resolution)
    col = a[None] * (1 - m[:, None]) + b[None] * m[:, None]
    return np.clip(col * (0.7 + 0.6 * fine[:, None]), 0.0, 1.0)


def _rot_z(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _hit_sphere(o, d, c, r):
    oc = o - np.asarray(c)
    a = (d * d).sum(1)
    b = 2 * (oc * d).sum(1)
    cc = (oc * oc).sum(1) - r * r
    disc = b * b - 4 * a * cc
    ok = disc > 0
    sq = np.sqrt(np.where(ok, disc, 0.0))
    t = (-b - sq) / (2 * a)
    t = np.where(ok & (t > 1e-6), t, np.inf)
    n = o + t[:, None] * d - np.asarray(c)
    return t, n / r


def _hit_box(o, d, c, h, yaw):
    R = _rot_z(yaw)
    ol = (o - np.asarray(c)) @ R  # into the box frame (R^T x, row vectors)
    dl = d @ R
    dl = np.where(np.abs(dl) < 1e-12, 1e-12, dl)  # axis-parallel rays: no 0/0
    h = np.asarray(h)
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (-h - ol) / dl
        t2 = (h - ol) / dl
    tmin = np.minimum(t1, t2)
    tmax = np.maximum(t1, t2)
    tn = np.nanmax(tmin, axis=1)
    tf = np.nanmin(tmax, axis=1)
    ok = (tn <= tf) & (tn > 1e-6)
    t = np.where(ok, tn, np.inf)
    axis = np.nanargmax(tmin, axis=1)
    nl = np.zeros_like(ol)
    sign = -np.sign(dl[np.arange(len(d)), axis])
    nl[np.arange(len(d)), axis] = sign
    return t, nl @ R.T


def _hit_cylinder(o, d, c, r, z0, z1):
    cx, cy = c
    ox, oy = o[:, 0] - cx, o[:, 1] - cy
    a = d[:, 0] ** 2 + d[:, 1] ** 2
    b = 2 * (ox * d[:, 0] + oy * d[:, 1])
    cc = ox**2 + oy**2 - r * r
    disc = b * b - 4 * a * cc
    ok = (disc > 0) & (a > 1e-12)
    sq = np.sqrt(np.where(ok, disc, 0.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        ts = (-b - sq) / (2 * a)
    zs = o[:, 2] + ts * d[:, 2]
    side = ok & (ts > 1e-6) & (zs >= z0) & (zs <= z1)
    t_side = np.where(side, ts, np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        tc = (z1 - o[:, 2]) / d[:, 2]
    px, py = ox + tc * d[:, 0], oy + tc * d[:, 1]
    cap = (tc > 1e-6) & (px**2 + py**2 <= r * r) & np.isfinite(tc)
    t_cap = np.where(cap, tc, np.inf)
    t = np.minimum(t_side, t_cap)
    p = o + np.where(np.isfinite(t), t, 0.0)[:, None] * d
    n_side = np.stack([p[:, 0] - cx, p[:, 1] - cy, np.zeros(len(d))], 1) / r
    n_cap = np.tile([0.0, 0.0, 1.0], (len(d), 1))
    n = np.where((t_cap < t_side)[:, None], n_cap, n_side)
    return t, n


def _hit_room(o, d, lo=ROOM_LO, hi=ROOM_HI):
    with np.errstate(divide="ignore", invalid="ignore"):
        t_lo = (lo - o) / d
        t_hi = (hi - o) / d
    t_exit_axis = np.where(d > 0, t_hi, t_lo)
    t_exit_axis = np.where(np.abs(d) < 1e-12, np.inf, t_exit_axis)
    axis = np.argmin(t_exit_axis, axis=1)
    t = t_exit_axis[np.arange(len(d)), axis]
    n = np.zeros_like(d)
    n[np.arange(len(d)), axis] = -np.sign(d[np.arange(len(d)), axis])
    return t, n, axis


VARIANTS = ("room", "weak", "repetitive", "distant", "table", "dark", "light")


def _scaled_objects(scale: float, lift: float):
    out = []
    for kind, prm, a, b, freq in OBJECTS:
        q = dict(prm)
        if kind == "cylinder":
            q.update(c=tuple(scale * v for v in prm["c"]), r=scale * prm["r"], z0=lift + scale * prm["z0"],
                     z1=lift + scale * prm["z1"])
        else:
            c = np.asarray(prm["c"]) * scale
            q["c"] = (c[0], c[1], c[2] + lift)
            q.update({k: (scale * prm[k] if k == "r" else tuple(scale * v for v in prm[k])) for k in ("r", "h")
                      if k in prm})
        out.append((kind, q, a, b, freq / scale))
    return out


def scene_spec(variant: str = "room", seed: int = 0) -> dict:
    """The scene of a variant: room box (or None), objects, texture style, background, where cameras look.

    Keys: room_lo/room_hi [3] or None, objects (kind, params, colour A, colour B, frequency), style
    ('noise' | 'weak' | 'tiles'), background [3], look_at [3], orbit_radius, orbit_height (centre, swing),
    room_freq_scale, salt (texture offset from the seed), light (True: turning light / falling exposure).
    """
    if variant not in VARIANTS:
        raise ValueError(f"unknown variant '{variant}' (use {', '.join(VARIANTS)})")
    spec = dict(room_lo=ROOM_LO, room_hi=ROOM_HI, objects=OBJECTS, style="noise", background=np.zeros(3),
                look_at=LOOK_AT, orbit_radius=3.6, orbit_height=(1.7, 0.6), room_freq_scale=1.0,
                salt=23.0 * seed, light=False)
    if variant == "weak":
        spec["style"] = "weak"
    elif variant == "repetitive":
        spec["style"] = "tiles"
    elif variant == "distant":
        spec.update(room_lo=np.array([-45.0, -45.0, 0.0]), room_hi=np.array([45.0, 45.0, 40.0]),
                    room_freq_scale=1 / 8)
    elif variant == "table":
        table = ("box", dict(c=(0.0, 0.0, 0.35), h=(1.1, 1.1, 0.35), yaw=0.0), (0.45, 0.30, 0.20),
                 (0.30, 0.20, 0.12), 2.0)
        spec.update(objects=[table] + _scaled_objects(0.4, 0.7), look_at=np.array([0.0, 0.0, 0.9]),
                    orbit_radius=1.7, orbit_height=(1.55, 0.25))
    elif variant == "dark":
        spec.update(room_lo=None, room_hi=None, objects=OBJECTS[:3] + OBJECTS[4:5], orbit_radius=4.2,
                    orbit_height=(1.6, 0.5))
    elif variant == "light":
        spec["light"] = True
    return spec


def cast(o: np.ndarray, d: np.ndarray, spec: dict | None = None):
    """Cast rays against the scene (``spec`` from :func:`scene_spec`; default: the room).  o, d: [M, 3].

    Returns t [M] (ray parameter of the first hit, so the hit point is o + t d; inf where nothing is hit),
    normals [M, 3] and albedo [M, 3] (the background colour where nothing is hit).
    """
    spec = spec or scene_spec()
    if spec["room_lo"] is not None:
        t, n, axis = _hit_room(o, d, spec["room_lo"], spec["room_hi"])
        surf = np.where(axis == 2, np.where(d[:, 2] < 0, -1, -2), -3)  # -1 floor, -2 ceiling, -3 wall
    else:
        t, n, surf = np.full(len(o), np.inf), np.zeros_like(d), np.full(len(o), -9)
    objects = spec["objects"]
    for k, (kind, prm, *_rest) in enumerate(objects):
        if kind == "sphere":
            tk, nk = _hit_sphere(o, d, prm["c"], prm["r"])
        elif kind == "box":
            tk, nk = _hit_box(o, d, prm["c"], prm["h"], prm["yaw"])
        else:
            tk, nk = _hit_cylinder(o, d, prm["c"], prm["r"], prm["z0"], prm["z1"])
        closer = tk < t
        t = np.where(closer, tk, t)
        n = np.where(closer[:, None], nk, n)
        surf = np.where(closer, k, surf)
    x = o + np.where(np.isfinite(t), t, 0.0)[:, None] * d
    albedo = np.zeros_like(x)
    style, salt = spec["style"], spec["salt"]
    for k, (_kind, _prm, a, b, freq) in enumerate(objects):
        m = surf == k
        if m.any():
            albedo[m] = _texture(x[m], a, b, freq, 11.0 * k + salt, style)
    for sid, name in ((-1, "floor"), (-2, "ceiling"), (-3, "wall")):
        m = surf == sid
        if m.any():
            a, b, freq = ROOM_PALETTE[name]
            albedo[m] = _texture(x[m], a, b, freq * spec["room_freq_scale"], -7.0 * sid + salt, style)
    albedo[surf == -9] = spec["background"]
    return t, n, albedo


def render(K: np.ndarray, c2w: np.ndarray, width: int, height: int, ss: int = 3, spec: dict | None = None,
           light=LIGHT, gain: float = 1.0):
    """Render one view.  K [3,3], c2w [4,4] (OpenCV axes); ``spec`` the scene (default the room), ``light`` a
    unit direction and ``gain`` an exposure factor.

    Returns rgb float32 [H, W, 3] in [0, 1] (``ss`` x ``ss`` supersampled) and z-depth
    float32 [H, W] of the ray through each pixel centre (0 where the ray hits nothing).
    """
    R, c = c2w[:3, :3], c2w[:3, 3]
    Kinv = np.linalg.inv(K)
    js, is_ = np.meshgrid(np.arange(width), np.arange(height))

    def rays(du, dv):
        pix = np.stack([js.ravel() + du, is_.ravel() + dv, np.ones(js.size)], 1)  # [M, 3]
        d_cam = pix @ Kinv.T  # z component is 1: ray parameter == z-depth
        return np.broadcast_to(c, d_cam.shape).copy(), d_cam @ R.T

    o, d = rays(0.5, 0.5)
    depth, _, _ = cast(o, d, spec)
    depth = np.where(np.isfinite(depth), depth, 0.0)
    rgb = np.zeros((height * width, 3))
    offs = (np.arange(ss) + 0.5) / ss
    for du in offs:
        for dv in offs:
            o, d = rays(du, dv)
            t, n, albedo = cast(o, d, spec)
            shade = np.where(np.isfinite(t), 0.35 + 0.65 * np.clip(n @ light, 0.0, 1.0), 1.0)
            rgb += albedo * shade[:, None]
    rgb = np.clip(rgb * gain / (ss * ss), 0.0, 1.0)
    return rgb.reshape(height, width, 3).astype(np.float32), depth.reshape(height, width).astype(np.float32)


def true_matches(q: np.ndarray, K: np.ndarray, c2w1: np.ndarray, c2w2: np.ndarray, rel_tol: float = 0.01,
                 spec: dict | None = None):
    """Exact correspondences by ray casting: pixels q [M,2] of view 1 (+0.5 centres) -> p [M,2] in
    view 2, their z-depth z1 [M] in view 1, and visible [M] (in view 2's image and not occluded there).
    """
    R1, C1 = c2w1[:3, :3], c2w1[:3, 3]
    d = np.concatenate([q, np.ones((len(q), 1))], 1) @ np.linalg.inv(K).T @ R1.T
    z1, _, _ = cast(np.broadcast_to(C1, d.shape).copy(), d, spec)
    hit = np.isfinite(z1)  # rays that see no surface (dark background) have no match
    X = C1 + np.where(hit, z1, 1.0)[:, None] * d
    R2, C2 = c2w2[:3, :3], c2w2[:3, 3]
    xc = (X - C2) @ R2
    p = (xc @ K.T)[:, :2] / xc[:, 2:3]
    d2 = np.concatenate([p, np.ones((len(p), 1))], 1) @ np.linalg.inv(K).T @ R2.T
    z2, _, _ = cast(np.broadcast_to(C2, d2.shape).copy(), d2, spec)
    W, H = 2 * K[0, 2], 2 * K[1, 2]
    inside = (xc[:, 2] > 0) & (p[:, 0] >= 0) & (p[:, 0] <= W) & (p[:, 1] >= 0) & (p[:, 1] <= H)
    visible = inside & hit & (np.abs(z2 - xc[:, 2]) <= rel_tol * xc[:, 2])
    return p, z1, visible


# ----------------------------------------------------------------------------- cameras


def intrinsics(width: int, height: int, fov_x_deg: float = 60.0) -> np.ndarray:
    """Pinhole K [3,3] with the principal point at the image centre (pixel centres at +0.5)."""
    f = 0.5 * width / math.tan(math.radians(fov_x_deg) / 2)
    return np.array([[f, 0.0, width / 2], [0.0, f, height / 2], [0.0, 0.0, 1.0]])


def look_at(eye, target, roll_deg: float = 0.0, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """c2w [4,4] in OpenCV axes (x right, y down, z forward) looking from ``eye`` at ``target``."""
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    f = target - eye
    f /= np.linalg.norm(f)
    r = np.cross(f, up)
    r /= np.linalg.norm(r)
    dn = np.cross(f, r)
    ca, sa = math.cos(math.radians(roll_deg)), math.sin(math.radians(roll_deg))
    r, dn = ca * r + sa * dn, -sa * r + ca * dn
    c2w = np.eye(4)
    c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = r, dn, f, eye
    return c2w


def _smooth(rng, u: np.ndarray, amp: float, n_waves: int = 3) -> np.ndarray:
    """A smooth random function of u in [0,1] with amplitude ~amp."""
    out = np.zeros_like(u)
    for k in range(n_waves):
        freq = rng.uniform(0.5, 2.0) * (k + 1)
        out += np.sin(2 * math.pi * freq * u + rng.uniform(0, 2 * math.pi))
    return amp * out / n_waves


def trajectory(kind: str, n: int, seed: int = 0, spec: dict | None = None, arc_deg: float = 360.0) -> np.ndarray:
    """Camera path of ``n`` c2w [n,4,4] (OpenCV axes).  kind: orbit | free | forward | walk.

    ``spec`` (a variant's :func:`scene_spec`) sets where the cameras look and how far they stay; ``arc_deg``
    is the orbit's span (360: a full circle, n frames 360/n degrees apart).
    """
    from ctnerf_lite.ctnerf import rotation_error_deg  # the package's one rotation angle (atan2 form)

    if n < 2:
        raise ValueError(f"trajectory needs at least 2 frames, got {n}")
    spec = spec or scene_spec()
    rng = np.random.default_rng(seed)
    tgt0, rad0, (h0, h1) = spec["look_at"], spec["orbit_radius"], spec["orbit_height"]
    if kind == "orbit":
        th = math.radians(arc_deg) * np.arange(n) / n + 0.7 * seed
        z = h0 + h1 * np.sin(2 * th + 0.5)
        eyes = np.stack([rad0 * np.cos(th), rad0 * np.sin(th), z], 1)
        return np.stack([look_at(e, tgt0) for e in eyes])
    if kind == "free":
        for _attempt in range(200):
            mean_step = float(np.clip(250.0 / max(n - 1, 1), 7.0, 13.0))  # long paths wind around
            steps = rng.uniform(0.45, 1.55, n - 1) * mean_step  # irregular speed (deg of azimuth)
            az = np.radians(np.concatenate([[0.0], np.cumsum(steps)])) + rng.uniform(0, 2 * math.pi)
            u = np.linspace(0, 1, n)
            k = rad0 / 3.6  # the variant's scale
            rad = k * (3.4 + _smooth(rng, u, 0.6))
            z = tgt0[2] + k * (1.0 + _smooth(rng, u, 0.7))
            tgt = tgt0 + k * np.stack([_smooth(rng, u, 0.7), _smooth(rng, u, 0.7), _smooth(rng, u, 0.35)], 1)
            roll = _smooth(rng, u, 14.0)
            eyes = np.stack([rad * np.cos(az), rad * np.sin(az), z], 1)
            poses = np.stack([look_at(e, t, r) for e, t, r in zip(eyes, tgt, roll)])
            rel = rotation_error_deg(poses[:-1, :3, :3], poses[1:, :3, :3])  # [n-1] step angles
            if min(rel) >= 3.0 and max(rel) <= 20.0:
                return poses
        raise RuntimeError("could not draw a free trajectory within the 3-20 deg step limits")
    if kind == "forward":
        k = np.arange(n)
        ang = 2 * math.pi * k / max(n, 1) * 2.0  # two turns of a spiral
        rr = 0.15 + 0.35 * k / max(n - 1, 1)
        k = rad0 / 3.6
        eyes = np.stack([k * rr * np.cos(ang), np.full(n, -3.9 * k), tgt0[2] + k * (0.6 + 0.6 * rr * np.sin(ang))], 1)
        eyes += rng.normal(0, 0.02 * k, eyes.shape)
        return np.stack([look_at(e, tgt0 + k * np.array([0.0, 0.5, 0.0])) for e in eyes])
    if kind == "walk":  # a handheld walk past the objects, looking ahead: forward motion, the epipole in view
        k = rad0 / 3.6
        u = np.linspace(0, 1, n)
        speed = rng.uniform(0.6, 1.4, n - 1)  # irregular steps
        x = -5.0 * k + 7.5 * k * np.concatenate([[0.0], np.cumsum(speed) / speed.sum()])
        eyes = np.stack([x, k * (-2.6 + _smooth(rng, u, 0.3)),
                         tgt0[2] + k * (0.9 + _smooth(rng, u, 0.1)) + 0.03 * k * np.sin(9 * math.pi * u)], 1)
        yaw = np.radians(5.0 + 55.0 * u ** 2 + _smooth(rng, u, 10.0))  # ahead (+x), swaying, turning to the objects
        pitch = np.radians(-8.0 + _smooth(rng, u, 4.0))
        look = np.stack([np.cos(yaw) * np.cos(pitch), np.sin(yaw) * np.cos(pitch), np.sin(pitch)], 1)
        return np.stack([look_at(e, e + d, r) for e, d, r in zip(eyes, look, _smooth(rng, u, 4.0))])
    raise ValueError(f"unknown trajectory '{kind}' (use orbit, free, forward or walk)")


# ----------------------------------------------------------------------------- writing


def lighting(n: int, turning: bool):
    """Per-frame (light direction [3], exposure gain): fixed, or turning 90 deg and dimming to 65 %."""
    if not turning:
        return [(LIGHT, 1.0)] * n
    out = []
    for u in np.linspace(0, 1, n):
        c, s_ = math.cos(math.pi / 2 * u), math.sin(math.pi / 2 * u)
        L = np.array([c * LIGHT[0] - s_ * LIGHT[1], s_ * LIGHT[0] + c * LIGHT[1], LIGHT[2]])
        out.append((L / np.linalg.norm(L), 1.0 - 0.35 * u))
    return out


def make_scene(kind: str = "orbit", frames: int = 30, size=(160, 120), seed: int = 0, ss: int = 3,
               fov_x_deg: float = 60.0, variant: str = "room", arc_deg: float = 360.0):
    """Render a synthetic sequence in memory (``variant`` from :data:`VARIANTS`).

    Returns (images float32 [N,H,W,3], depth float32 [N,H,W], K [3,3], c2w float64 [N,4,4]).
    """
    w, h = size
    spec = scene_spec(variant, seed)
    K = intrinsics(w, h, fov_x_deg)
    c2w = trajectory(kind, frames, seed, spec, arc_deg)
    imgs, deps = zip(*(render(K, P, w, h, ss, spec, L, g) for P, (L, g) in zip(c2w, lighting(frames, spec["light"]))))
    return np.stack(imgs), np.stack(deps), K, c2w


def write_synthetic(out, kind: str = "orbit", frames: int = 30, size=(160, 120), seed: int = 0,
                    ss: int = 3, variant: str = "room", arc_deg: float = 360.0) -> Path:
    """Render a sequence and write it as a nerfstudio folder (transforms.json, images/, depth/).

    Deterministic: the same arguments give byte-identical files.
    """
    import cv2

    from .writers import save_transforms

    out = Path(out)
    (out / "images").mkdir(parents=True, exist_ok=True)
    (out / "depth").mkdir(parents=True, exist_ok=True)
    imgs, deps, K, c2w = make_scene(kind, frames, size, seed, ss, variant=variant, arc_deg=arc_deg)
    names = [f"frame_{i:05d}" for i in range(frames)]
    for name, img, dep in zip(names, imgs, deps):
        u8 = np.round(np.clip(img, 0, 1) * 255).astype(np.uint8)
        cv2.imwrite(str(out / "images" / f"{name}.png"), cv2.cvtColor(u8, cv2.COLOR_RGB2BGR))
        np.save(out / "depth" / f"{name}.npy", dep)
    save_transforms(out / "transforms.json", names, K, c2w, size,
                    file_paths=[f"images/{n}.png" for n in names],
                    depth_paths=[f"depth/{n}.npy" for n in names],
                    extra={"ctnerf_synth": {"trajectory": kind, "frames": frames, "seed": seed, "ss": ss,
                                            "variant": variant, "arc_deg": arc_deg}})
    return out


def smear_kernel(length: int, angle: float) -> np.ndarray:
    """Motion blur: a line kernel [L, L] (L odd) in direction ``angle`` (radians), summing to 1."""
    import cv2

    c = (length - 1) / 2
    k = np.zeros((length, length), np.float32)
    cv2.line(k, (round(c * (1 - np.cos(angle))), round(c * (1 - np.sin(angle)))),
             (round(c * (1 + np.cos(angle))), round(c * (1 + np.sin(angle)))), 1.0)
    return k / k.sum()


def write_synthetic_video(out, kind: str = "orbit", frames: int = 30, size=(160, 120), seed: int = 0,
                          ss: int = 3, variant: str = "room", arc_deg: float = 360.0, every: int = 3,
                          blur_share: float = 0.5, sharpest: bool = True) -> Path:
    """A hand-held-like video and the folder ``ctnerf-lite frames`` cuts from it, with the truth for the errors.

    Renders ``frames x every`` frames, smears ``blur_share`` of them in bursts (a Markov chain: a smeared frame is
    followed by a smeared one with probability 3/4, so bursts of 4 on average; a line kernel of random direction,
    3-6 % of the width long, as a quick turn smears), encodes ``out/source.mp4`` (mp4v, 30 fps), cuts it with
    :func:`data_tools.video.extract_frames` into ``out/images`` (the sharpest of every ``every``, or each window's
    first) and writes the true poses and depth of the frames kept into ``out/transforms.json`` (``run`` uses them
    for the errors only), with the source frames kept and which were smeared.  Deterministic.  ``out`` must be new
    or empty (nothing is overwritten).
    """
    import cv2

    from .scene import SceneError
    from .video import extract_frames
    from .writers import save_transforms

    out = Path(out)
    if out.exists() and any(out.iterdir()):
        raise SceneError(f"{out}: is not empty; a synthetic video is written into a new or empty folder")
    n = frames * every
    imgs, deps, K, c2w = make_scene(kind, n, size, seed, ss, variant=variant, arc_deg=arc_deg)
    rng = np.random.default_rng(seed)
    smeared = np.zeros(n, bool)  # in bursts, as quick turns come: a smeared frame is followed by another at 3/4
    p_start = 0.25 * blur_share / max(1 - blur_share, 1e-9)  # the chain's share of smeared frames: blur_share
    smeared[0] = rng.random() < blur_share
    for i in range(1, n):
        smeared[i] = rng.random() < (0.75 if smeared[i - 1] else p_start)
    out.mkdir(parents=True, exist_ok=True)
    w = cv2.VideoWriter(str(out / "source.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), 30, tuple(size))
    if not w.isOpened():
        raise SceneError(f"{out / 'source.mp4'}: OpenCV cannot encode mp4v video here")
    for img, blur in zip(imgs, smeared):
        bgr = cv2.cvtColor(np.round(np.clip(img, 0, 1) * 255).astype(np.uint8), cv2.COLOR_RGB2BGR)
        if blur:
            length = max(3, round(size[0] * rng.uniform(0.03, 0.06))) | 1  # odd: the kernel has a centre pixel
            bgr = cv2.filter2D(bgr, -1, smear_kernel(length, rng.uniform(0, np.pi)))
        w.write(bgr)
    w.release()
    rec = extract_frames(out / "source.mp4", out / "images", every=every, sharpest=sharpest)
    idx = [f["source_frame"] for f in rec["frames"]]
    names = [Path(f["file_path"]).stem for f in rec["frames"]]
    (out / "depth").mkdir(exist_ok=True)
    for name, i in zip(names, idx):
        np.save(out / "depth" / f"{name}.npy", deps[i])
    save_transforms(out / "transforms.json", names, K, c2w[idx], size, file_paths=[f"images/{m}.png" for m in names],
                    depth_paths=[f"depth/{m}.npy" for m in names],
                    extra={"ctnerf_synth_video": {"source_frames": idx, "smeared": np.flatnonzero(smeared).tolist(),
                                                  "kept_smeared": int(smeared[idx].sum())}})
    return out


__all__ = ["cast", "render", "true_matches", "intrinsics", "look_at", "trajectory", "make_scene", "write_synthetic",
           "value_noise", "fbm", "scene_spec", "VARIANTS", "lighting", "write_synthetic_video", "smear_kernel"]

"""Readers, writers, conventions and the synthetic generator."""
import filecmp
import json
import math
import re
import struct
import warnings

import cv2
import numpy as np
import pytest
import torch
from conftest import shared

from ctnerf_lite.ctnerf import rotation_error_deg
from data_tools import SceneError, load_scene, save_transforms
from data_tools.readers import read_colmap_cameras
from data_tools.scene import gl_to_cv, llff_to_cv, natural_key
from data_tools.synth import make_scene, trajectory, write_synthetic
from data_tools.writers import save_colmap_text, save_tum

# ----------------------------------------------------------------------------- shared sample data


def test_lego_orbit_cameras_look_at_origin():
    s = load_scene(shared("lego_orbit"))
    assert len(s) == 25 and s.size == (200, 200)
    assert s.images.min() >= 0 and s.images.max() <= 1
    assert s.images[0, 0, 0].min() > 0.99  # RGBA background composited on white
    C = s.c2w[:, :3, 3]
    to_origin = -C / np.linalg.norm(C, axis=1, keepdims=True)
    axis = s.c2w[:, :3, 2]  # OpenCV z = viewing direction
    ang = np.degrees(np.arccos(np.clip((axis * to_origin).sum(1), -1, 1)))
    assert ang.max() < 0.5
    assert np.allclose(np.linalg.norm(C, axis=1), 4.03, atol=0.01)
    assert s.names[:3] == ["r_0", "r_4", "r_8"]  # natural order
    assert s.file_paths[0] == "./images/r_0"  # as written in the input


def test_middlebury_temple_ring_rotations():
    s = load_scene(shared("middlebury_templeRing"))
    assert len(s) == 19 and s.size == (640, 480)
    rel = np.array([rotation_error_deg(s.c2w[i, :3, :3], s.c2w[i + 1, :3, :3]) for i in range(18)])
    assert (np.abs(rel[:17] - 7.66) <= 0.01).all(), rel
    assert abs(rel[17] - 5.00) <= 0.01


def test_llff_fern_intrinsics_match_colmap():
    root = shared("llff_fern")
    s = load_scene(root)
    assert len(s) == 20 and s.size == (504, 378)
    assert s.K[0, 2] == pytest.approx(252) and s.K[1, 2] == pytest.approx(189)
    # the COLMAP cameras.bin beside it states the same focal length at full resolution
    (model, w, h, prm), = read_colmap_cameras(root / "sparse" / "0").values()
    assert s.K[0, 0] == pytest.approx(prm[0] * 504 / w, rel=1e-3)
    assert s.bounds is not None and s.bounds[0] < s.bounds[1]
    # forward-facing: every camera looks roughly the same way
    z = s.c2w[:, :3, 2]
    assert (z @ z.mean(0) / np.linalg.norm(z.mean(0))).min() > 0.95


def test_downscale_adjusts_K_exactly():
    s = load_scene(shared("middlebury_templeRing"))
    d = load_scene(shared("middlebury_templeRing"), width=320)
    assert d.size == (320, 240)
    X = np.array([0.01, 0.02, 0.0, 1.0])  # a point near the temple, seen by frame 0
    def proj(K, P):
        xc = np.linalg.inv(P) @ X
        return (K @ xc[:3])[:2] / xc[2]
    assert np.allclose(proj(d.K, d.c2w[0]), proj(s.K, s.c2w[0]) * 0.5, atol=1e-9)


# ----------------------------------------------------------------------------- conventions and writers


def test_quaternions_against_hand_derived_values_and_scipy():
    """COLMAP / TUM quaternions (w, x, y, z): 90 deg about z is (cos 45, 0, 0, sin 45) — a conjugated or
    reordered quaternion fails here — and 200 random rotations agree with scipy both ways."""
    import cv2
    from scipy.spatial.transform import Rotation

    from data_tools.scene import qvec_to_rotmat, rotmat_to_qvec

    Rz = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])  # x -> y: +90 deg about z
    h = np.sqrt(0.5)
    assert np.allclose(rotmat_to_qvec(Rz), [h, 0, 0, h], atol=1e-12)
    assert np.allclose(qvec_to_rotmat([h, 0, 0, h]), Rz, atol=1e-12)
    assert np.allclose(rotmat_to_qvec(np.diag([1.0, -1, -1])), [0, 1, 0, 0], atol=1e-12)  # 180 about x
    rng = np.random.default_rng(0)
    for _ in range(200):
        R = cv2.Rodrigues(rng.normal(size=3) * 2)[0]
        x, y, z, w = Rotation.from_matrix(R).as_quat()
        ref = np.array([w, x, y, z]) * (1 if w >= 0 else -1)
        assert np.abs(rotmat_to_qvec(R) - ref).max() <= 1e-12
        assert np.abs(qvec_to_rotmat(ref * 3.0) - R).max() <= 1e-12  # not unit: normalised first


def test_opengl_camera_is_read_with_opencv_axes_by_projection():
    """A Blender / nerfstudio camera (OpenGL axes: x right, y up, looking down -z) at (0, 0, 5) with identity
    rotation: after gl_to_cv, the origin projects to the principal point, world +x to the right half and world +y
    (up) to the upper half of the image — an axis flipped in the conversion fails one of these."""
    from ctnerf_lite.ctnerf import project

    gl = np.eye(4)
    gl[2, 3] = 5.0
    cv = torch.as_tensor(gl_to_cv(gl), dtype=torch.float64)
    K = torch.tensor([[100.0, 0, 64], [0, 100.0, 48], [0, 0, 1]], dtype=torch.float64)
    uv, z = project(torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]], dtype=torch.float64), cv, K)
    assert torch.allclose(uv[0], torch.tensor([64.0, 48.0], dtype=torch.float64)) and (z > 0).all()
    assert uv[1, 0] > 64 and abs(uv[1, 1] - 48) < 1e-9  # +x: right
    assert uv[2, 1] < 48 and abs(uv[2, 0] - 64) < 1e-9  # +y (up): above the centre (v grows downwards)


def test_axis_conversions():
    gl = np.eye(4)
    gl[:3, 3] = [1, 2, 3]
    cv = gl_to_cv(gl)
    assert np.allclose(cv[:3, 1], [0, -1, 0]) and np.allclose(cv[:3, 2], [0, 0, -1])  # y down, z forward
    # LLFF columns are [down, right, back]
    llff = np.zeros((1, 3, 4))
    llff[0, :, 0] = [0, -1, 0]  # down
    llff[0, :, 1] = [1, 0, 0]  # right
    llff[0, :, 2] = [0, 0, 1]  # back
    assert np.allclose(llff_to_cv(llff)[0, :3, :3], np.diag([1, -1, -1]))


def test_natural_sort():
    assert sorted(["img10", "img2", "img1"], key=natural_key) == ["img1", "img2", "img10"]


def _write_images(folder, names, size=(40, 30)):
    folder.mkdir(parents=True, exist_ok=True)
    for i, n in enumerate(names):
        im = np.full((size[1], size[0], 3), 20 * i % 255, np.uint8)
        cv2.imwrite(str(folder / f"{n}.png"), im)


def _random_poses(n, seed=0):
    from ctnerf_lite.ctnerf import se3_exp

    xi = torch.tensor(np.random.default_rng(seed).normal(0, 1, (n, 6)))
    return se3_exp(xi).numpy()


def test_transforms_round_trip(tmp_path):
    names = [f"f{i}" for i in range(5)]
    _write_images(tmp_path / "images", names)
    K = np.array([[50.5, 0, 20.25], [0, 51.5, 15.125], [0, 0, 1]])
    c2w = _random_poses(5)
    save_transforms(tmp_path / "transforms.json", names, K, c2w, (40, 30))
    s = load_scene(tmp_path)
    assert np.abs(s.c2w - c2w).max() <= 1e-9
    assert np.array_equal(s.K, K)
    assert s.names == names


def test_colmap_text_round_trip(tmp_path):
    names = [f"f{i}" for i in range(4)]
    _write_images(tmp_path / "images", names)
    K = np.array([[50.0, 0, 20.0], [0, 50.0, 15.0], [0, 0, 1]])
    c2w = _random_poses(4, seed=1)
    save_colmap_text(tmp_path / "sparse" / "0", names, K, c2w, (40, 30))
    s = load_scene(tmp_path)
    assert s.format == "colmap"
    assert np.abs(s.c2w - c2w).max() <= 1e-9 and np.allclose(s.K, K)


def test_colmap_binary_reader(tmp_path):
    names = ["a", "b"]
    _write_images(tmp_path / "images", names)
    d = tmp_path / "sparse" / "0"
    d.mkdir(parents=True)
    with open(d / "cameras.bin", "wb") as f:
        f.write(struct.pack("<Q", 1) + struct.pack("<iiQQ", 1, 1, 40, 30) + struct.pack("<4d", 50, 51, 20, 15))
    c2w = _random_poses(2, seed=2)
    with open(d / "images.bin", "wb") as f:
        f.write(struct.pack("<Q", 2))
        from scipy.spatial.transform import Rotation  # the fixture's quaternions come from another library

        for i, (n, P) in enumerate(zip(names, c2w)):
            R = P[:3, :3].T
            t = -R @ P[:3, 3]
            x, y, z, w = Rotation.from_matrix(R).as_quat()  # scipy: scalar last
            f.write(struct.pack("<i7di", i + 1, w, x, y, z, *t, 1) + f"{n}.png".encode() + b"\x00")
            f.write(struct.pack("<Q", 1) + struct.pack("<ddq", 1.0, 2.0, -1))
    s = load_scene(tmp_path)
    assert np.abs(s.c2w - c2w).max() <= 1e-9 and s.K[1, 1] == 51


def test_tum_writer(tmp_path):
    c2w = _random_poses(3)
    rows = np.loadtxt(save_tum(tmp_path / "t.txt", c2w))
    assert rows.shape == (3, 8) and np.allclose(rows[:, 1:4], c2w[:, :3, 3], atol=1e-8)
    assert np.allclose(np.linalg.norm(rows[:, 4:], axis=1), 1)


def test_free_dataset_reader(tmp_path):
    names = [f"{i:03d}" for i in range(3)]
    _write_images(tmp_path / "images", names)
    c2w_cv = _random_poses(3, seed=3)
    gl = c2w_cv @ np.diag([1.0, -1, -1, 1])
    K = np.array([[40.0, 0, 20], [0, 40, 15], [0, 0, 1]])
    meta = np.concatenate([gl[:, :3, :4].reshape(3, 12), np.tile(K.reshape(1, 9), (3, 1)), np.zeros((3, 4)),
                           np.tile([[0.1, 10.0]], (3, 1))], 1)
    np.save(tmp_path / "cams_meta.npy", meta)
    s = load_scene(tmp_path)
    assert s.format == "free" and np.abs(s.c2w - c2w_cv).max() < 1e-12 and s.bounds == (0.1, 10.0)


# ----------------------------------------------------------------------------- bad input


def test_missing_folder():
    with pytest.raises(SceneError, match="no such file or folder"):
        load_scene("/definitely/not/here")


def test_unreadable_image(tmp_path):
    names = ["a", "b"]
    _write_images(tmp_path / "images", names)
    (tmp_path / "images" / "b.png").write_bytes(b"this is not a png")
    save_transforms(tmp_path / "transforms.json", names, np.eye(3) * 10 + np.diag([0, 0, -9]), _random_poses(2),
                    (40, 30))
    with pytest.raises(SceneError, match=r"b\.png: cannot be read as an image"):
        load_scene(tmp_path)


def test_mixed_sizes(tmp_path):
    _write_images(tmp_path / "images", ["a"], (40, 30))
    _write_images(tmp_path / "images", ["b"], (42, 30))
    save_transforms(tmp_path / "transforms.json", ["a", "b"], np.diag([10.0, 10.0, 1.0]), _random_poses(2), (40, 30))
    with pytest.raises(SceneError, match=r"b\.png: image size 42x30 differs"):
        load_scene(tmp_path)


def test_transforms_without_intrinsics(tmp_path):
    _write_images(tmp_path / "images", ["a"])
    (tmp_path / "transforms.json").write_text(json.dumps(
        {"frames": [{"file_path": "images/a.png", "transform_matrix": np.eye(4).tolist()}]}))
    with pytest.raises(SceneError, match=r"transforms\.json: no intrinsics"):
        load_scene(tmp_path)


def test_missing_frames_skipped_with_one_warning(tmp_path):
    _write_images(tmp_path / "images", ["a", "b"])
    save_transforms(tmp_path / "transforms.json", ["a", "b", "c", "d"], np.diag([10.0, 10.0, 1.0]),
                    _random_poses(4), (40, 30))
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        s = load_scene(tmp_path)
    assert len(s) == 2
    msgs = [str(x.message) for x in w if "skipped" in str(x.message)]
    assert len(msgs) == 1 and "2 of 4 frames skipped" in msgs[0]


def test_plain_folder_needs_fov(tmp_path):
    _write_images(tmp_path / "images", ["a", "b"])
    with pytest.raises(SceneError, match="--fov-deg"):
        load_scene(tmp_path)
    s = load_scene(tmp_path, fov_deg=60)
    assert s.c2w is None and s.K[0, 0] == pytest.approx(20 / math.tan(math.radians(30)))


def _write_jpegs(folder, focal_35mm, size=(48, 32)):
    """JPEGs with the EXIF FocalLengthIn35mmFilm tag (None: no EXIF), as a phone writes them."""
    from PIL import Image

    from data_tools.readers import EXIF_FOCAL_35MM, EXIF_IFD

    folder.mkdir(parents=True)
    rng = np.random.default_rng(0)
    for k, f35 in enumerate(focal_35mm):
        im = Image.fromarray(rng.integers(0, 255, (size[1], size[0], 3), dtype=np.uint8))
        exif = Image.Exif()
        if f35 is not None:
            exif.get_ifd(EXIF_IFD)[EXIF_FOCAL_35MM] = f35
        im.save(folder / f"img_{k}.jpg", exif=exif.tobytes())


@pytest.mark.parametrize("size", [(48, 32), (32, 48)])
def test_plain_folder_takes_k_from_exif_35mm_focal(tmp_path, size):
    _write_jpegs(tmp_path / "images", [26, 26, 26], size)
    s = load_scene(tmp_path)
    f = 26 / 36 * max(size)  # the 35 mm frame's 36 mm side is the image's long side
    assert s.K[0, 0] == pytest.approx(f) and s.K[1, 1] == pytest.approx(f)
    assert s.K[0, 2] == pytest.approx(size[0] / 2) and s.meta["intrinsics_from"] == "exif_focal_35mm"
    assert load_scene(tmp_path, fov_deg=60).K[0, 0] == pytest.approx(0.5 * size[0] / math.tan(math.radians(30)))


@pytest.mark.parametrize("focals,words", [([26, None, 26], "img_1.jpg has no EXIF"),
                                          ([26, 52, 26], "focal lengths differ (26, 52 mm")])
def test_plain_folder_exif_missing_or_mixed_is_named(tmp_path, focals, words):
    _write_jpegs(tmp_path / "images", focals)
    with pytest.raises(SceneError, match=re.escape(words)):
        load_scene(tmp_path)


# ----------------------------------------------------------------------------- synthetic generator


def _warp_median_diff(imgs, deps, K, c2w, i, j):
    """Warp frame i into frame j with j's GT depth; median colour difference on non-occluded pixels."""
    H, W = deps.shape[1:]
    v, u = np.mgrid[0:H, 0:W]
    uv = np.stack([u.ravel() + 0.5, v.ravel() + 0.5], 1)
    Xc = np.concatenate([uv, np.ones((len(uv), 1))], 1) @ np.linalg.inv(K).T * deps[j].reshape(-1, 1)
    X = Xc @ c2w[j][:3, :3].T + c2w[j][:3, 3]
    xi = (X - c2w[i][:3, 3]) @ c2w[i][:3, :3]
    pi = (xi @ K.T)[:, :2] / xi[:, 2:3]
    mapx, mapy = (pi[:, 0] - 0.5).astype(np.float32), (pi[:, 1] - 0.5).astype(np.float32)
    col = cv2.remap(imgs[i], mapx.reshape(H, W), mapy.reshape(H, W), cv2.INTER_LINEAR).reshape(-1, 3)
    zi = cv2.remap(deps[i], mapx.reshape(H, W), mapy.reshape(H, W), cv2.INTER_NEAREST).reshape(-1)
    ok = (xi[:, 2] > 0) & (pi[:, 0] > 1) & (pi[:, 0] < W - 1) & (pi[:, 1] > 1) & (pi[:, 1] < H - 1)
    ok &= np.abs(zi - xi[:, 2]) < 0.01 * xi[:, 2]  # not occluded in view i
    assert ok.mean() > 0.3
    return float(np.median(np.abs(col[ok] - imgs[j].reshape(-1, 3)[ok]).mean(1)))


def test_synthetic_warp_consistency_orbit(orbit_small):
    imgs, deps, K, c2w = orbit_small
    for i in (0, 10, 20):
        assert _warp_median_diff(imgs, deps, K, c2w, i, i + 1) <= 0.03


def test_synthetic_warp_consistency_free_large_rotation(free_small):
    imgs, deps, K, c2w = free_small
    rel = [rotation_error_deg(c2w[i, :3, :3], c2w[i + 1, :3, :3]) for i in range(len(c2w) - 1)]
    i = int(np.argmax(np.array(rel) >= 10))
    assert rel[i] >= 10
    assert _warp_median_diff(imgs, deps, K, c2w, i, i + 1) <= 0.03


def test_trajectories():
    orbit = trajectory("orbit", 30)
    yaw = np.degrees(np.arctan2(orbit[:, 1, 2] * 0 + orbit[:, :3, 2][:, 1], orbit[:, :3, 2][:, 0]))
    steps = np.diff(np.unwrap(np.radians(yaw)))
    assert np.degrees(np.abs(steps).sum()) > 340  # a full turn (30 x 12 deg, the last step closes it)
    free = trajectory("free", 30, seed=0)
    rel = [rotation_error_deg(free[i, :3, :3], free[i + 1, :3, :3]) for i in range(29)]
    assert 3 <= min(rel) and max(rel) <= 20
    fyaw = np.unwrap(np.arctan2(free[:, :3, 2][:, 1], free[:, :3, 2][:, 0]))
    assert np.degrees(fyaw.max() - fyaw.min()) >= 180
    rolls = [abs(np.degrees(np.arcsin(np.clip(P[2, 0], -1, 1)))) for P in free]  # x axis tilt = roll
    assert max(rolls) > 3
    fwd = trajectory("forward", 20)
    z = fwd[:, :3, 2]
    assert (z @ z.mean(0) / np.linalg.norm(z.mean(0))).min() > 0.97
    walk = trajectory("walk", 30, seed=15)
    step = np.diff(walk[:, :3, 3], axis=0)  # [29, 3]
    ahead = np.einsum("ij,ij->i", step / np.linalg.norm(step, axis=1, keepdims=True), walk[:-1, :3, 2])
    assert np.median(ahead) > 0.7  # it moves along its optical axis: the epipole lies inside the image
    rel = rotation_error_deg(walk[:-1, :3, :3], walk[1:, :3, :3])
    assert rel.max() < 10 and np.ptp(walk[:, 2, 3]) < 0.5  # turning a few degrees a step, at one height


def test_depth_is_exact_z(orbit_small):
    """The rendered depth is the z of the camera frame (not the ray length) at pixel centres +0.5, checked against
    a closed form independent of the ray caster: where a pixel sees the floor (world z = 0), z = -C_z / (R_z . r)
    * (r . e_z) for the ray r = K^-1 [u + 0.5, v + 0.5, 1] through the pixel centre.  Ray length instead of z
    fails by the cosine factor; a half-pixel shift fails on the grazing floor."""
    imgs, deps, K, c2w = orbit_small
    H, W = deps.shape[1:]
    v, u = np.mgrid[0:H, 0:W]
    r = np.stack([u + 0.5, v + 0.5, np.ones_like(u, float)], -1) @ np.linalg.inv(K).T  # [H,W,3], r_z = 1
    checked = 0
    for k in (0, 9, 21):
        R, C = c2w[k, :3, :3], c2w[k, :3, 3]
        dz = r @ R[2]  # world z-component of the ray direction r (camera frame), per pixel
        lam = np.where(dz < -1e-6, -C[2] / np.where(dz < -1e-6, dz, -1), np.inf)  # ray parameter to z = 0
        z_floor = lam  # r has unit camera z, so the parameter is the camera-frame depth
        seen = np.abs(deps[k] / z_floor - 1) < 0.05  # the floor is what this pixel sees (no object in front)
        assert seen.sum() > 300, seen.sum()
        rel = np.abs(deps[k][seen] / z_floor[seen] - 1)
        assert np.median(rel) < 1e-5, np.median(rel)  # measured 2e-8; a half-pixel shift 6e-3, ray length 3e-2
        checked += seen.sum()
    assert checked > 1500
def test_synthetic_is_deterministic(tmp_path):
    a = write_synthetic(tmp_path / "a", "free", 3, (40, 30), seed=5)
    b = write_synthetic(tmp_path / "b", "free", 3, (40, 30), seed=5)
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    assert len(files) == 7
    for f in files:
        assert filecmp.cmp(a / f, b / f, shallow=False), f
    s = load_scene(a)
    assert s.depth is not None and s.depth.shape == (3, 30, 40)
    c = write_synthetic(tmp_path / "c", "free", 3, (40, 30), seed=6)
    assert not filecmp.cmp(a / "transforms.json", c / "transforms.json", shallow=False)


def test_make_scene_matches_written(tmp_path):
    imgs, deps, K, c2w = make_scene("orbit", 2, (40, 30))
    s = load_scene(write_synthetic(tmp_path / "s", "orbit", 2, (40, 30)))
    assert np.abs(s.images - imgs).max() <= 0.5 / 255 + 1e-6
    assert np.array_equal(s.depth, deps) and np.abs(s.c2w - c2w).max() < 1e-12


def test_cli_synth_and_info(tmp_path, capsys):
    from ctnerf_lite.cli import main

    assert main(["synth", str(tmp_path / "s"), "--frames", "3", "--size", "40x30", "--trajectory", "forward"]) == 0
    assert main(["info", str(tmp_path / "s")]) == 0
    out = capsys.readouterr().out
    assert "frames   : 3" in out and "depth    : yes" in out
    assert main(["info", str(tmp_path / "nothing")]) == 2


# ----------------------------------------------------------------------------- IDR / NeuS and per-frame intrinsics


def _K(fx, fy, cx, cy, skew=0.0):
    return np.array([[fx, skew, cx], [0, fy, cy], [0, 0, 1.0]])


def _write_idr(root, names, Ks, c2w, scales, sphere=((0.1, -0.2, 3.0), 1.7)):
    """An IDR folder written by hand: world_mat_i = s_i * K_i [R_i | t_i] (4x4), scale_mat_i, image/."""
    _write_images(root / "image", names)
    arrs = {}
    for i, (K, P, s) in enumerate(zip(Ks, c2w, scales)):
        R, C = P[:3, :3].T, P[:3, 3]
        W = np.eye(4)
        W[:3, :4] = s * (K @ np.hstack([R, (-R @ C)[:, None]]))
        arrs[f"world_mat_{i}"] = W
        S = np.eye(4)
        S[:3, :3] *= sphere[1]
        S[:3, 3] = sphere[0]
        arrs[f"scale_mat_{i}"] = S
    np.savez(root / "cameras.npz", **arrs)


def test_idr_reader_round_trip(tmp_path):
    """Projection matrices with any scale (negative too) decompose into the written K and pose, per frame."""
    names = [f"{i:06d}" for i in range(4)]
    Ks = [_K(50, 52, 19.5, 14.5), _K(61, 60, 20.0, 15.0), _K(45, 45.5, 18.0, 16.0), _K(70, 71, 21.0, 13.0)]
    c2w = _random_poses(4, seed=3)
    _write_idr(tmp_path, names, Ks, c2w, scales=[1.0, -2.5, 0.01, 7.0])
    s = load_scene(tmp_path)
    assert s.format == "idr" and s.K is None  # frames differ: no shared K
    assert np.abs(s.c2w - c2w).max() <= 1e-9
    # IDR casts rays through integer pixel coordinates: the principal point moves by +0.5 here, nothing else
    shift = np.array([[0, 0, 0.5], [0, 0, 0.5], [0, 0, 0]])
    assert np.abs(s.Ks - (np.stack(Ks) + shift)).max() <= 1e-9
    assert s.meta["bounding_sphere"][1] == pytest.approx(1.7)
    half = load_scene(tmp_path, width=20)  # resizing scales each frame's K
    assert np.allclose(half.Ks[:, :2], s.Ks[:, :2] * 0.5)


def test_idr_reader_errors(tmp_path):
    _write_images(tmp_path / "image", ["000000", "000001"])
    np.savez(tmp_path / "cameras.npz", world_mat_0=np.eye(4))
    with pytest.raises(SceneError, match="2 images but cameras.npz has 1"):
        load_scene(tmp_path)
    np.savez(tmp_path / "cameras.npz", world_mat_0=np.zeros((4, 4)), world_mat_1=np.eye(4))
    with pytest.raises(SceneError, match="world_mat_0: degenerate"):
        load_scene(tmp_path)


def test_dtu_scan24_epipolar_geometry():
    """The sample's own cameras explain its images: SIFT matches of the first pair lie on the epipolar lines
    of the decoded poses and per-frame K (sub-pixel), and every camera looks at the object's sphere."""
    from ctnerf_lite.ctnerf import sampson_px
    from ctnerf_lite.matchers import match

    s = load_scene(shared("dtu_scan24"))
    assert len(s) == 49 and s.size == (384, 384) and s.Ks.shape == (49, 3, 3)
    assert s.Ks[:, 0, 0].min() > 900 and s.Ks[:, 0, 0].max() < 950
    q, p, _ = match(s.images[0], s.images[1], "sift")
    assert len(q) > 100
    d = sampson_px(*(torch.tensor(a) for a in (q, p, s.c2w[0], s.c2w[1], s.Ks[0], s.Ks[1])))
    assert float(d.median()) < 0.5, float(d.median())
    wrong = sampson_px(*(torch.tensor(a) for a in (q, p, s.c2w[0], s.c2w[2], s.Ks[0], s.Ks[2])))
    assert float(wrong.median()) > 5 * float(d.median())  # the check can fail: another frame's pose does not fit
    c = np.array(s.meta["bounding_sphere"][0])
    v = c - s.c2w[:, :3, 3]
    ang = np.degrees(np.arccos(np.einsum("ij,ij->i", v / np.linalg.norm(v, axis=1, keepdims=True), s.c2w[:, :3, 2])))
    assert ang.max() < 5


def test_transforms_per_frame_intrinsics_round_trip(tmp_path):
    """nerfstudio per-frame fl_x/fl_y/cx/cy: read per frame, written per frame, read back exactly."""
    names = [f"f{i}" for i in range(3)]
    _write_images(tmp_path / "images", names)
    c2w = _random_poses(3, seed=4)
    meta = {"w": 40, "h": 30, "frames": []}
    Ks = [_K(50, 51, 20, 15), _K(55, 56, 19, 16), _K(60, 61, 21, 14)]
    for n, K, P in zip(names, Ks, c2w):
        meta["frames"].append({"file_path": f"images/{n}.png", "fl_x": K[0, 0], "fl_y": K[1, 1], "cx": K[0, 2],
                               "cy": K[1, 2], "transform_matrix": (P @ np.diag([1, -1, -1, 1])).tolist()})
    (tmp_path / "transforms.json").write_text(json.dumps(meta))
    s = load_scene(tmp_path)
    assert np.abs(s.Ks - np.stack(Ks)).max() <= 1e-12 and np.abs(s.c2w - c2w).max() <= 1e-9
    save_transforms(tmp_path / "out" / "transforms.json", names, s.Ks, s.c2w, (40, 30),
                    file_paths=[f"../images/{n}.png" for n in names])
    back = load_scene(tmp_path / "out")
    assert np.abs(back.Ks - s.Ks).max() <= 1e-12 and np.abs(back.c2w - c2w).max() <= 1e-9


def test_colmap_several_cameras(tmp_path):
    """A COLMAP text model written by hand with two cameras (PINHOLE and SIMPLE_PINHOLE): each image gets its own."""
    _write_images(tmp_path / "images", ["a", "b"])
    d = tmp_path / "sparse" / "0"
    d.mkdir(parents=True)
    (d / "cameras.txt").write_text("# c\n1 PINHOLE 40 30 50 51 20 15\n2 SIMPLE_PINHOLE 40 30 44 19.5 14.5\n")
    # identity rotation, t = (0, 0, 1), and a 90 deg turn about z: qw = qz = sqrt(1/2)
    h = math.sqrt(0.5)
    (d / "images.txt").write_text(f"# i\n1 1 0 0 0 0 0 1 1 a.png\n\n2 {h} 0 0 {h} 1 0 0 2 b.png\n\n")
    s = load_scene(tmp_path)
    assert np.allclose(s.Ks[0], _K(50, 51, 20, 15)) and np.allclose(s.Ks[1], _K(44, 44, 19.5, 14.5))
    assert np.allclose(s.c2w[0][:3, 3], [0, 0, -1])
    assert np.allclose(s.c2w[1][:3, :3], [[0, 1, 0], [-1, 0, 0], [0, 0, 1]], atol=1e-12)  # R^T of the z-turn
    save_colmap_text(tmp_path / "w", s.names, s.Ks, s.c2w, (40, 30))
    assert len((tmp_path / "w" / "cameras.txt").read_text().splitlines()) == 3  # header + 2 cameras


def test_invalid_intrinsics_are_refused(tmp_path):
    _write_images(tmp_path / "images", ["a", "b"])
    meta = {"fl_x": 0, "fl_y": 50, "cx": 20, "cy": 15, "frames": [{"file_path": "images/a.png"},
                                                                   {"file_path": "images/b.png"}]}
    (tmp_path / "transforms.json").write_text(json.dumps(meta))
    with pytest.raises(SceneError, match="invalid intrinsics"):
        load_scene(tmp_path)
    meta["fl_x"] = "abc"
    (tmp_path / "transforms.json").write_text(json.dumps(meta))
    with pytest.raises(SceneError, match="not numbers"):
        load_scene(tmp_path)
    (tmp_path / "transforms.json").write_text("[]")
    with pytest.raises(SceneError, match="JSON object"):
        load_scene(tmp_path)


@pytest.mark.parametrize("variant", ["weak", "repetitive", "distant", "table", "dark", "light"])
def test_synthetic_variants_render_consistent_views(variant):
    """Every variant is a real multi-view scene: exact matches warp one view into the next (photo-consistency),
    and each differs from the default room."""
    from data_tools.synth import scene_spec, true_matches

    imgs, deps, K, c2w = make_scene("orbit", 30, (64, 48), seed=3, ss=1, variant=variant)
    base, _, _, _ = make_scene("orbit", 30, (64, 48), seed=3, ss=1)
    assert np.abs(imgs[[0, 1, -1]] - base[[0, 1, -1]]).mean() > 0.02
    u, v = np.meshgrid(np.arange(64) + 0.5, np.arange(48) + 0.5)
    q = np.stack([u.ravel(), v.ravel()], 1)
    p, z, vis = true_matches(q, K, c2w[0], c2w[1], spec=scene_spec(variant, 3))
    ij = np.floor(p[vis]).astype(int)
    ok = (ij[:, 0] < 64) & (ij[:, 1] < 48)
    a = imgs[0].reshape(-1, 3)[vis][ok]
    b = imgs[1][ij[ok, 1], ij[ok, 0]]
    assert vis.mean() > (0.15 if variant == "dark" else 0.5)
    assert np.median(np.abs(a - b)) < (0.06 if variant == "light" else 0.03)
    if variant == "dark":
        assert (deps == 0).mean() > 0.3 and np.abs(imgs[deps == 0]).max() == 0  # background: black, no depth

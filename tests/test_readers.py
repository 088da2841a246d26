"""Reader paths with their own fixtures: undistortion (k1 k2 p1 p2, COLMAP camera models), Blender splits, depth
PNGs with a unit scale, and the SceneError branches (each names the file and the problem).

The references are independent of the package: distortion by the Brown-Conrady formula written out here, COLMAP
text models written by hand in COLMAP's documented layout, K from the Blender field-of-view formula."""
import contextlib
import json
import math

import cv2
import numpy as np
import pytest

from data_tools import SceneError, load_scene
from data_tools.readers import read_colmap

W, H = 160, 120
K = np.array([[110.0, 0, 81.3], [0, 105.0, 58.7], [0, 0, 1]])
# ideal (pinhole) pixel positions of bright dots, +0.5 convention: corners (strong distortion) and the centre
DOTS = np.array([[20.3, 15.8], [140.6, 17.1], [25.2, 104.4], [137.9, 102.6], [80.0, 60.0], [50.5, 80.25]])


def brown_conrady(uv: np.ndarray, K: np.ndarray, k1=0.0, k2=0.0, p1=0.0, p2=0.0) -> np.ndarray:
    """Ideal pixels [M,2] -> distorted pixels [M,2] (OpenCV's / COLMAP's OPENCV model, written out)."""
    x, y = (uv[:, 0] - K[0, 2]) / K[0, 0], (uv[:, 1] - K[1, 2]) / K[1, 1]
    r2 = x * x + y * y
    rad = 1 + k1 * r2 + k2 * r2 * r2
    xd = x * rad + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * rad + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return np.stack([xd * K[0, 0] + K[0, 2], yd * K[1, 1] + K[1, 2]], 1)


def dot_image(centres: np.ndarray, sigma: float = 1.2) -> np.ndarray:
    """16-bit image [H,W,3] with a Gaussian dot at each centre (+0.5 pixel convention)."""
    uu, vv = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    img = sum(np.exp(-((uu - c[0]) ** 2 + (vv - c[1]) ** 2) / (2 * sigma ** 2)) for c in centres)
    return np.repeat(np.clip(img * 65535, 0, 65535).astype(np.uint16)[..., None], 3, 2)


def dot_centres(img: np.ndarray, near: np.ndarray) -> np.ndarray:
    """Intensity centroid of the dot around each expected position -> [M,2] (+0.5 convention)."""
    uu, vv = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    g = img[..., 0]
    out = []
    for c in near:
        w = g * ((np.abs(uu - c[0]) < 5) & (np.abs(vv - c[1]) < 5))
        out.append([(w * uu).sum() / w.sum(), (w * vv).sum() / w.sum()])
    return np.array(out)


def _colmap_model(root, cameras_txt: str, names, cam_ids):
    """A hand-written COLMAP text model (identity poses) in root/sparse/0 with images in root/images."""
    d = root / "sparse" / "0"
    d.mkdir(parents=True)
    (d / "cameras.txt").write_text("# Camera list with one line of data per camera:\n" + cameras_txt)
    lines = ["# IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME", "# POINTS2D[] as (X, Y, POINT3D_ID)"]
    for k, (n, c) in enumerate(zip(names, cam_ids)):
        lines += [f"{k + 1} 1 0 0 0 0 0 {k} {c} {n}", ""]
    (d / "images.txt").write_text("\n".join(lines) + "\n")
    return d


# ----------------------------------------------------------------------------- undistortion

DIST = {"OPENCV": dict(k1=-0.25, k2=0.08, p1=0.012, p2=-0.008), "RADIAL": dict(k1=-0.25, k2=0.08),
        "SIMPLE_RADIAL": dict(k1=-0.25)}


@pytest.mark.parametrize("source", ["nerfstudio", "OPENCV", "RADIAL", "SIMPLE_RADIAL"])
def test_undistortion_puts_dots_at_their_pinhole_positions(tmp_path, source):
    """Dots drawn at their *distorted* positions (up to 7 px from the pinhole ones in the corners) come back within
    0.1 px of the pinhole positions after reading.  Catches a swapped p1/p2, a dropped k2 and OpenCV's
    integer pixel centres used with our +0.5 K (that one was 0.21 px off in the corners)."""
    dist = DIST.get(source, DIST["OPENCV"])
    Kd = K.copy()
    if source in ("RADIAL", "SIMPLE_RADIAL"):  # one focal length in these models
        Kd[1, 1] = Kd[0, 0]
    distorted = brown_conrady(DOTS, Kd, **dist)
    assert np.abs(distorted - DOTS).max() > 5  # the distortion is strong enough to matter
    (tmp_path / "images").mkdir()
    cv2.imwrite(str(tmp_path / "images" / "a.png"), dot_image(distorted))
    if source == "nerfstudio":
        meta = {"fl_x": Kd[0, 0], "fl_y": Kd[1, 1], "cx": Kd[0, 2], "cy": Kd[1, 2], "w": W, "h": H, **dist,
                "frames": [{"file_path": "images/a.png", "transform_matrix": np.eye(4).tolist()}]}
        (tmp_path / "transforms.json").write_text(json.dumps(meta))
    else:
        f, cx, cy = Kd[0, 0], Kd[0, 2], Kd[1, 2]
        prm = ([f, Kd[1, 1], cx, cy] if source == "OPENCV" else [f, cx, cy]) + list(dist.values())
        _colmap_model(tmp_path, f"1 {source} {W} {H} " + " ".join(map(str, prm)) + "\n", ["a.png"], [1])
    scene = load_scene(tmp_path)
    assert np.allclose(scene.K, Kd)  # the pinhole K of the undistorted image
    err = dot_centres(scene.images[0], DOTS) - DOTS
    assert np.abs(err).max() < 0.1, err  # measured: 0.05-0.09 (the dots stretch where the distortion is strong)


def test_colmap_pinhole_models_and_unsupported_ones(tmp_path):
    """SIMPLE_PINHOLE (f cx cy) and PINHOLE (fx fy cx cy) give K as written and leave the image untouched;
    a fisheye model is refused, naming the model and the folder."""
    (tmp_path / "images").mkdir()
    img = dot_image(DOTS)
    for n in ("a.png", "b.png"):
        cv2.imwrite(str(tmp_path / "images" / n), img)
    _colmap_model(tmp_path, f"1 SIMPLE_PINHOLE {W} {H} 111 80.5 60.25\n2 PINHOLE {W} {H} 112 113 79.5 61\n",
                  ["a.png", "b.png"], [1, 2])
    s = load_scene(tmp_path)
    assert np.allclose(s.Ks[0], [[111, 0, 80.5], [0, 111, 60.25], [0, 0, 1]])
    assert np.allclose(s.Ks[1], [[112, 0, 79.5], [0, 113, 61], [0, 0, 1]])
    assert np.allclose(s.images[0], img / 65535.0, atol=1e-4)  # no distortion: not resampled
    bad = tmp_path / "fish"
    (bad / "images").mkdir(parents=True)
    cv2.imwrite(str(bad / "images" / "a.png"), img)
    d = _colmap_model(bad, f"1 OPENCV_FISHEYE {W} {H} 100 100 80 60 0.1 0 0 0\n", ["a.png"], [1])
    with pytest.raises(SceneError, match="OPENCV_FISHEYE is not supported") as e:
        read_colmap(d)
    assert str(d) in str(e.value)


# ----------------------------------------------------------------------------- Blender splits, depth PNGs


def _look_from_plus_x_gl(dist: float) -> np.ndarray:
    """OpenGL c2w (x right, y up, looking down -z) of a camera at (dist, 0, 0) looking at the origin, z up."""
    c2w = np.eye(4)
    c2w[:3, 0] = [0, 1, 0]   # right
    c2w[:3, 1] = [0, 0, 1]   # up
    c2w[:3, 2] = [1, 0, 0]   # back (the camera looks down -z, i.e. towards -x)
    c2w[:3, 3] = [dist, 0, 0]
    return c2w


def test_blender_splits(tmp_path):
    """transforms_{train,test}.json with extension-less file paths (as the NeRF-synthetic set writes them):
    split= picks the file, K = W / 2 / tan(angle / 2) with the centre at W/2, H/2, and the origin projects to the
    image centre through the OpenCV c2w read back; a missing split names its file."""
    angle = 0.6911112070083618  # lego's camera_angle_x
    for split, n in (("train", 3), ("test", 2)):
        (tmp_path / split).mkdir()
        frames = []
        for k in range(n):
            cv2.imwrite(str(tmp_path / split / f"r_{k}.png"), dot_image(DOTS[k:k + 1]))
            frames.append({"file_path": f"./{split}/r_{k}", "transform_matrix": _look_from_plus_x_gl(4.0 + k).tolist()})
        (tmp_path / f"transforms_{split}.json").write_text(json.dumps({"camera_angle_x": angle, "frames": frames}))
    train, test = load_scene(tmp_path), load_scene(tmp_path, split="test")
    assert (len(train.images), len(test.images)) == (3, 2) and train.format == "blender"
    assert test.names == ["r_0", "r_1"] and np.allclose(test.c2w[1, :3, 3], [5, 0, 0])
    f = 0.5 * W / math.tan(0.5 * angle)
    assert np.allclose(train.K, [[f, 0, W / 2], [0, f, H / 2], [0, 0, 1]])
    c2w = train.c2w[0]
    xc = c2w[:3, :3].T @ (np.zeros(3) - c2w[:3, 3])  # the origin in camera coordinates
    assert xc[2] > 0 and np.allclose((train.K @ xc)[:2] / xc[2], [W / 2, H / 2])  # in front, at the centre
    up = c2w[:3, :3].T @ (np.array([0, 0, 1.0]) - c2w[:3, 3])
    assert (train.K @ up)[1] / up[2] < H / 2  # world up is up in the image (v grows downwards)
    with pytest.raises(SceneError, match="split 'val' not found") as e:
        load_scene(tmp_path, split="val")
    assert "transforms_val.json" in str(e.value)


def test_depth_png_with_unit_scale_and_npy(tmp_path):
    """A 16-bit depth PNG in millimetres with depth_unit_scale_factor 0.001 reads as metres exactly; a .npy depth
    is taken as it is; a missing or unreadable depth file is named."""
    rng = np.random.default_rng(0)
    mm = rng.integers(500, 9000, (H, W)).astype(np.uint16)
    (tmp_path / "images").mkdir()
    (tmp_path / "depth").mkdir()
    cv2.imwrite(str(tmp_path / "images" / "a.png"), dot_image(DOTS))
    cv2.imwrite(str(tmp_path / "images" / "b.png"), dot_image(DOTS))
    cv2.imwrite(str(tmp_path / "depth" / "a.png"), mm)
    np.save(tmp_path / "depth" / "b.npy", mm.astype(np.float32) / 1000)
    frames = [{"file_path": f"images/{n}.png", "depth_file_path": f"depth/{d}", "transform_matrix": np.eye(4).tolist()}
              for n, d in (("a", "a.png"), ("b", "b.npy"))]
    meta = {"fl_x": 100.0, "fl_y": 100.0, "cx": 80.0, "cy": 60.0, "depth_unit_scale_factor": 0.001, "frames": frames}
    (tmp_path / "transforms.json").write_text(json.dumps(meta))
    s = load_scene(tmp_path)
    assert s.depth.shape == (2, H, W)
    assert np.allclose(s.depth[0], mm / 1000.0, rtol=1e-6) and np.allclose(s.depth[1], mm / 1000.0, rtol=1e-6)
    (tmp_path / "depth" / "a.png").write_bytes(b"not a png")
    with pytest.raises(SceneError, match="cannot be read as a depth image") as e:
        load_scene(tmp_path)
    assert "a.png" in str(e.value)
    (tmp_path / "depth" / "a.png").unlink()
    with pytest.raises(SceneError, match="depth file is missing"):
        load_scene(tmp_path)


# ----------------------------------------------------------------------------- SceneError branches


def _img(p):
    p.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(p), np.zeros((12, 16, 3), np.uint8))


def _tj(root, meta):
    root.mkdir(parents=True, exist_ok=True)
    (root / "transforms.json").write_text(meta if isinstance(meta, str) else json.dumps(meta))
    return root


FR = [{"file_path": "images/a.png"}]


def _case(name, root):  # builds the broken input -> (path to load, file the message must name)
    if name == "json syntax":
        return _tj(root, "{not json"), "transforms.json"
    if name == "json not an object":
        return _tj(root, "[1, 2]"), "transforms.json"
    if name == "no frames":
        return _tj(root, {"fl_x": 10, "frames": []}), "transforms.json"
    if name == "frames not objects":
        return _tj(root, {"fl_x": 10, "frames": ["a.png"]}), "transforms.json"
    if name == "frame without file_path":
        return _tj(root, {"fl_x": 10, "frames": [{"transform_matrix": []}]}), "transforms.json"
    if name == "no listed image exists":
        return _tj(root, {"fl_x": 10, "frames": FR}), "transforms.json"
    if name == "intrinsics not numbers":
        _img(root / "images" / "a.png")
        return _tj(root, {"fl_x": "ten", "frames": FR}), "transforms.json"
    if name == "colmap without cameras":
        (root / "sparse" / "0").mkdir(parents=True)
        (root / "sparse" / "0" / "images.txt").write_text("")
        return root, "sparse/0"
    if name == "colmap unknown camera id":
        _img(root / "images" / "a.png")
        _colmap_model(root, "1 PINHOLE 16 12 10 10 8 6\n", ["a.png"], [7])
        return root, "sparse/0"
    if name == "colmap no image exists":
        (root / "images").mkdir(parents=True)
        _colmap_model(root, "1 PINHOLE 16 12 10 10 8 6\n", ["a.png"], [1])
        return root, "images"
    if name == "llff shape":
        root.mkdir(parents=True)
        np.save(root / "poses_bounds.npy", np.zeros((3, 15)))
        return root, "poses_bounds.npy"
    if name == "llff no images":
        root.mkdir(parents=True)
        np.save(root / "poses_bounds.npy", np.zeros((3, 17)))
        return root, str(root.name)
    if name == "llff count":
        _img(root / "images" / "a.png")
        np.save(root / "poses_bounds.npy", np.zeros((3, 17)))
        return root, "images"
    if name == "free shape":
        root.mkdir(parents=True)
        np.save(root / "cams_meta.npy", np.zeros((2, 20)))
        return root, "cams_meta.npy"
    if name == "free count":
        _img(root / "images" / "a.png")
        np.save(root / "cams_meta.npy", np.zeros((2, 27)))
        return root, "images"
    if name == "no such path":
        return root / "nowhere", "nowhere"
    if name == "unknown file":
        root.mkdir(parents=True)
        (root / "notes.txt").write_text("x")
        return root / "notes.txt", "notes.txt"
    if name == "unknown layout":
        (root / "empty").mkdir(parents=True)
        return root / "empty", "empty"
    raise KeyError(name)


ERRORS = {  # case -> words the message must contain
    "json syntax": "not valid JSON", "json not an object": "expected a JSON object", "no frames": "no 'frames'",
    "frames not objects": "must be a list of objects", "frame without file_path": "no 'file_path'",
    "no listed image exists": "none of the 1 listed image files exists",
    "intrinsics not numbers": "intrinsics are not numbers", "colmap without cameras": "no cameras.bin or cameras.txt",
    "colmap unknown camera id": "camera id(s) [7]", "colmap no image exists": "none of the 1 images",
    "llff shape": "expected N x 17", "llff no images": "no images/ or images_N/", "llff count": "1 images but",
    "free shape": "expected N x 27", "free count": "1 images but cams_meta.npy has 2",
    "no such path": "no such file or folder", "unknown file": "not a scene folder or a known file",
    "unknown layout": "no known scene layout",
}
SKIP_WARNED = ("no listed image exists", "colmap no image exists")


@pytest.mark.parametrize("name", list(ERRORS))
def test_scene_errors_name_the_file_and_the_problem(tmp_path, name):
    path, names = _case(name, tmp_path / "s")
    # where frames are listed but their files are missing, each skip is warned about before the error
    skips = pytest.warns(UserWarning, match="skipped") if name in SKIP_WARNED else contextlib.nullcontext()
    with skips, pytest.raises(SceneError) as e:
        load_scene(path)
    msg = str(e.value)
    assert ERRORS[name] in msg and names in msg, msg

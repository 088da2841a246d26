"""Part 5: evaluation — alignment protocols, pose errors against independent references (a hand-written Horn /
Umeyama fit, evo), exports that read back, test-time pose optimisation, the eval / table / export commands."""
import json

import numpy as np
import pytest

from ctnerf_lite.ctnerf import Sim3, depth_error_up_to_scale, pose_errors
from ctnerf_lite.evaluation import pose_report, read_estimate
from data_tools.synth import trajectory


def _rot(axis, deg):
    import cv2

    a = np.asarray(axis, np.float64)
    return cv2.Rodrigues(a / np.linalg.norm(a) * np.radians(deg))[0]


def _random_sim3(rng) -> Sim3:
    import cv2

    R = cv2.Rodrigues(rng.normal(size=3))[0]
    return Sim3(float(rng.uniform(0.2, 5.0)), R, rng.normal(size=3) * 3)


@pytest.fixture(scope="module")
def gt():
    return trajectory("free", 24, seed=2)  # [24,4,4] OpenCV c2w


def test_known_sim3_is_recovered_exactly(gt):
    """GT moved by a random Sim(3) (the run's arbitrary gauge): both protocols undo it, errors <= 1e-6."""
    rng = np.random.default_rng(0)
    names = [f"f{k}" for k in range(len(gt))]
    for _ in range(3):
        sim = _random_sim3(rng)
        est = sim.apply_c2w(gt)
        for align in ("sim3", "sim3-rot"):
            r = pose_report(est, gt, names, align)
            assert r["rot_err_deg_mean"] <= 1e-6 and r["trans_err_mean"] <= 1e-6 * r["extent"], (align, r)
            assert r["trans_err_w2c_mean"] <= 1e-6 * r["extent"]
            assert abs(r["sim3"].s * sim.s - 1) <= 1e-9  # the fitted scale is the inverse of the one applied
            # exact centres fix the alignment's rotation exactly; sim3-rot fits orientations, no such figure
            assert (r["align_rot_sd_deg"] <= 1e-6) if align == "sim3" else r["align_rot_sd_deg"] is None
            assert r["rel_rot_err_deg_mean"] <= 1e-6  # relative rotations need no alignment at all


def test_added_rotation_noise_is_reported_per_frame(gt):
    """Centres exact, each rotation turned by a known angle: Sim(3) on centres is the identity, and each frame's
    rotation error is exactly that angle."""
    rng = np.random.default_rng(1)
    ang = rng.uniform(0.1, 5.0, len(gt))
    est = gt.copy()
    for k in range(len(gt)):
        est[k, :3, :3] = gt[k, :3, :3] @ _rot(rng.normal(size=3), ang[k])
    r = pose_report(est, gt, [f"f{k}" for k in range(len(gt))], "sim3")
    got = np.array([f["rot_err_deg"] for f in r["per_frame"]])
    assert np.abs(got - ang).max() <= 1e-6 and r["trans_err_mean"] <= 1e-9
    # BARF's translation error is on t = -R^T C: a turned camera with an exact centre has a non-zero one
    w2c = np.array([np.linalg.norm(est[k, :3, :3].T @ gt[k, :3, 3] - gt[k, :3, :3].T @ gt[k, :3, 3])
                    for k in range(len(gt))])
    assert np.abs(np.array([f["trans_err_w2c"] for f in r["per_frame"]]) - w2c).max() <= 1e-9 and w2c.min() > 0


def test_sim3_rot_differs_as_documented(gt):
    """With rotation noise only, 'sim3' leaves the centres exact and reports the noise; 'sim3-rot' lets the
    orientations pull: it turns the alignment to lower the mean rotation error and pays in centre error."""
    rng = np.random.default_rng(2)
    est = gt.copy()
    bias = _rot([0, 1, 0], 3.0)  # every camera turned the same way: a systematic orientation error
    for k in range(len(gt)):
        est[k, :3, :3] = bias @ gt[k, :3, :3] @ _rot(rng.normal(size=3), 0.5)
    names = [f"f{k}" for k in range(len(gt))]
    a, b = pose_report(est, gt, names, "sim3"), pose_report(est, gt, names, "sim3-rot")
    assert a["trans_err_mean"] <= 1e-9
    # measured 2.98 -> 2.68 deg
    assert b["rot_err_deg_mean"] < a["rot_err_deg_mean"] - 0.15, (a["rot_err_deg_mean"], b["rot_err_deg_mean"])
    assert b["trans_err_mean"] > 1e-4 * b["extent"]


def _horn_umeyama(X, Y):
    """An independent similarity fit (Horn's unit-quaternion rotation, Umeyama's scale): Y ~ s R X + t."""
    mx, my = X.mean(0), Y.mean(0)
    A, B = X - mx, Y - my
    S = A.T @ B  # [3,3] sum of a b^T
    (Sxx, Sxy, Sxz), (Syx, Syy, Syz), (Szx, Szy, Szz) = S
    N = np.array([[Sxx + Syy + Szz, Syz - Szy, Szx - Sxz, Sxy - Syx],
                  [Syz - Szy, Sxx - Syy - Szz, Sxy + Syx, Szx + Sxz],
                  [Szx - Sxz, Sxy + Syx, -Sxx + Syy - Szz, Syz + Szy],
                  [Sxy - Syx, Szx + Sxz, Syz + Szy, -Sxx - Syy + Szz]])
    w, V = np.linalg.eigh(N)
    q0, qx, qy, qz = V[:, -1]
    R = np.array([[1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - q0 * qz), 2 * (qx * qz + q0 * qy)],
                  [2 * (qx * qy + q0 * qz), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - q0 * qx)],
                  [2 * (qx * qz - q0 * qy), 2 * (qy * qz + q0 * qx), 1 - 2 * (qx * qx + qy * qy)]])
    s = np.trace(R @ S) / (A ** 2).sum()  # Umeyama's least-squares scale (trace(R^T ... ) form)
    return s, R, my - s * R @ mx


def test_pose_errors_equal_an_independent_umeyama(gt):
    """Noisy estimate in another gauge: our Sim(3) and errors equal a hand-written Horn/Umeyama fit's."""
    rng = np.random.default_rng(3)
    est = _random_sim3(rng).apply_c2w(gt)
    est[:, :3, 3] += rng.normal(scale=0.05, size=(len(gt), 3))
    for k in range(len(gt)):
        est[k, :3, :3] = est[k, :3, :3] @ _rot(rng.normal(size=3), 1.0)
    s, R, t = _horn_umeyama(est[:, :3, 3], gt[:, :3, 3])
    C = s * est[:, :3, 3] @ R.T + t
    ref_tr = np.linalg.norm(C - gt[:, :3, 3], axis=1)
    ref_rot = np.degrees(np.arccos(np.clip((np.einsum("nij,nij->n", R @ est[:, :3, :3], gt[:, :3, :3]) - 1) / 2,
                                           -1, 1)))
    r = pose_report(est, gt, [f"f{k}" for k in range(len(gt))], "sim3")
    assert abs(r["trans_err_mean"] / ref_tr.mean() - 1) <= 1e-6
    assert abs(r["rot_err_deg_mean"] / ref_rot.mean() - 1) <= 1e-6


def test_centre_rmse_equals_evo_ape_sim3(gt, tmp_path):
    """The Sim(3)-aligned camera-centre RMSE equals evo's APE with -as on the TUM exports of both trajectories."""
    evo = pytest.importorskip("evo", reason="evo (the dev extra) is not installed")  # noqa: F841
    from evo.core import metrics, sync  # noqa: F401
    from evo.main_ape import ape
    from evo.tools import file_interface

    from data_tools.writers import save_tum

    rng = np.random.default_rng(4)
    est = _random_sim3(rng).apply_c2w(gt)
    est[:, :3, 3] += rng.normal(scale=0.03, size=(len(gt), 3))
    ref = file_interface.read_tum_trajectory_file(str(save_tum(tmp_path / "gt.tum", gt)))
    es = file_interface.read_tum_trajectory_file(str(save_tum(tmp_path / "est.tum", est)))
    res = ape(ref, es, pose_relation=metrics.PoseRelation.translation_part, align=True, correct_scale=True)
    ours = pose_errors(est, gt)  # Sim(3) on centres
    rmse = float(np.sqrt((ours["trans"] ** 2).mean()))
    assert abs(rmse / res.stats["rmse"] - 1) <= 1e-6, (rmse, res.stats["rmse"])


# ----------------------------------------------------------------------------------------- a real run folder



@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """A finished run with held-out frames (every 4th) on a 10-frame synthetic orbit at 96x72."""
    from ctnerf_lite.cli import main
    from data_tools.synth import write_synthetic

    root = tmp_path_factory.mktemp("ev")
    data = write_synthetic(root / "data", "orbit", 10, (96, 72), ss=1, arc_deg=120.0)
    out = root / "run"
    assert main(["run", str(data), "--out", str(out), "--test-every", "4", "--preset", "smoke"]) == 0
    return data, out


@pytest.mark.parametrize("scale", [0.2, 1.0, 7.5])
def test_depth_error_up_to_scale_reads_a_two_group_view_exactly(scale):
    """A view with a near object and a far wall (depths in two groups, the median pixel between them) whose estimate
    is exact at a fifth of its pixels and off by a factor 1.03 either way at the others, in an unknown scale: the
    error reads 1 - 1/1.03 (2.9 %), at any scale, though the 20 pixels at the groups' edge, where the two medians
    sit, are 30 % off.  The ratio of the two medians (the usual median scaling) reads it as more than 20 % off,
    which is why the diagnostic does not use it."""
    rng = np.random.default_rng(0)
    gt = np.concatenate([rng.uniform(2.8, 4.5, 500), rng.uniform(9.0, 10.2, 499)])  # [999] near object, far wall
    off = np.array([1.0, 1.03, 1 / 1.03, 1.03, 1 / 1.03])[np.arange(gt.size) % 5]  # [999]
    off[np.argsort(gt)[490:510]] = 1.3
    est = gt * off / scale  # [999] in the run's units
    assert depth_error_up_to_scale(est, gt) == pytest.approx(1 - 1 / 1.03, abs=1e-9)
    ratio_of_medians = np.median(gt) / np.median(est)
    assert np.median(np.abs(est * ratio_of_medians - gt) / gt) > 0.2
    assert depth_error_up_to_scale(gt / scale, gt) == pytest.approx(0.0, abs=1e-12)


def test_eval_json_schema_and_independent_check(run_dir, capsys):
    """`eval --json` prints one object with the documented keys; its pose errors equal a hand-written
    Horn/Umeyama evaluation of the same transforms.json (to 1e-3 relative)."""
    from ctnerf_lite.cli import main
    from data_tools import load_scene

    data, out = run_dir
    assert main(["eval", str(out), str(data), "--json", "--iters", "30"]) == 0
    r = json.loads(capsys.readouterr().out)
    for k in ("n_frames", "registered", "rot_err_deg_mean", "rot_err_deg_median", "trans_err_mean",
              "trans_err_rel_mean", "trans_err_w2c_mean", "align", "per_frame", "test", "depth_rel_err_median"):
        assert k in r, k
    assert {"psnr", "ssim", "lpips", "init", "n"} <= set(r["test"]) and r["test"]["n"] == 2  # frames 3 and 7
    scene = load_scene(data)
    est, meta = read_estimate(out, scene.names)
    fit = [i for i in meta["train"]]
    s, R, t = _horn_umeyama(est[fit, :3, 3], scene.c2w[fit, :3, 3])
    C = s * est[:, :3, 3] @ R.T + t
    ref = np.linalg.norm(C - scene.c2w[:, :3, 3], axis=1).mean()
    assert abs(r["trans_err_mean"] / ref - 1) <= 1e-3, (r["trans_err_mean"], ref)
    assert r["depth_rel_err_median"] is not None and r["depth_rel_err_median"] < 0.15  # measured 0.046


def test_test_time_optimisation_improves_test_psnr(run_dir, capsys):
    """Test views started at the nearest training frame (the paper's protocol, 12 degrees away): test-time pose
    optimisation raises their PSNR and lowers their pose error; the GT start (BARF's) renders better still."""
    from ctnerf_lite.cli import main

    data, out = run_dir
    assert main(["eval", str(out), "--json", "--test-init", "neighbor", "--iters", "150"]) == 0  # DATA: checkpoint's
    t = json.loads(capsys.readouterr().out)["test"]
    assert t["psnr"] > t["psnr_before"] + 0.5, t
    assert main(["eval", str(out), "--json", "--test-init", "neighbor", "--iters", "0"]) == 0
    t0 = json.loads(capsys.readouterr().out)["test"]
    assert t0["psnr"] == t["psnr_before"] and t["rot_err_deg_mean"] < t0["rot_err_deg_mean"] - 2.0, (t, t0)
    assert main(["eval", str(out), "--json", "--test-init", "sim3", "--iters", "0"]) == 0
    g = json.loads(capsys.readouterr().out)["test"]
    assert g["init"] == "sim3" and g["psnr"] > t0["psnr"] and g["rot_err_deg_mean"] < 1e-3, g


def test_exports_read_back(run_dir, tmp_path):
    """COLMAP text through our reader and TUM through evo give back the poses of transforms.json (1e-9)."""
    from ctnerf_lite.cli import main
    from ctnerf_lite.evaluation import read_run_cameras
    from data_tools.readers import read_colmap

    data, out = run_dir
    names, Ks, c2w, size, _ = read_run_cameras(out)
    assert main(["export", str(out), "--format", "colmap", "--to", str(tmp_path / "colmap")]) == 0
    back = read_colmap(tmp_path / "colmap", data / "images")  # our COLMAP reader: w2c quaternions -> c2w
    assert back.names == names and back.size == size
    assert np.abs(back.c2w - c2w).max() <= 1e-9 and np.abs(back.Ks - Ks).max() <= 1e-9
    try:  # and COLMAP itself reads it (pycolmap, the bench extra)
        import pycolmap
    except ImportError:
        pycolmap = None
    if pycolmap is not None:
        rec = pycolmap.Reconstruction(str(tmp_path / "colmap"))
        assert rec.num_images() == len(names)
        for im in rec.images.values():
            k = names.index(im.name.rsplit(".", 1)[0])
            T = im.cam_from_world() if callable(im.cam_from_world) else im.cam_from_world
            R, t = T.rotation.matrix(), np.asarray(T.translation)
            assert np.abs(R.T - c2w[k, :3, :3]).max() <= 1e-9 and np.abs(-R.T @ t - c2w[k, :3, 3]).max() <= 1e-9
            assert np.abs(rec.cameras[im.camera_id].calibration_matrix() - Ks[k]).max() <= 1e-9
    assert main(["export", str(out), "--format", "tum", "--to", str(tmp_path / "tum")]) == 0
    file_interface = pytest.importorskip("evo.tools.file_interface", reason="evo (the dev extra) is not installed")
    traj = file_interface.read_tum_trajectory_file(str(tmp_path / "tum" / "trajectory.tum"))
    assert np.abs(traj.poses_se3 - c2w).max() <= 1e-8
    assert main(["export", str(out), "--format", "nerfstudio", "--to", str(tmp_path / "ns")]) == 0
    n2, K2, P2, s2, _ = read_run_cameras(tmp_path / "ns")
    assert n2 == names and np.abs(P2 - c2w).max() <= 1e-12 and s2 == size


def test_table_lists_runs_in_the_paper_layout(run_dir, capsys):
    from ctnerf_lite.cli import main

    data, out = run_dir
    assert main(["table", str(out), "--data", str(data)]) == 0
    md = capsys.readouterr().out.splitlines()
    assert md[0].startswith("| run | registered | ΔR (°) | ΔT (centre)") and md[2].startswith(f"| {out.name} |")
    r = json.loads((out / "eval.json").read_text())
    assert f"{r['rot_err_deg_mean']:.3f}" in md[2] and f"{r['test']['psnr']:.2f}" in md[2]


def test_interpolated_path_passes_through_the_poses_and_slerps(gt):
    """At integer t the path is the input poses; between two poses turned 20 degrees about one axis the middle
    view is turned 10; every rotation is orthonormal."""
    from ctnerf_lite.ctnerf import rotation_error_deg
    from ctnerf_lite.evaluation import interpolate_path

    path, t = interpolate_path(gt[:6], n_between=3)
    assert len(path) == 5 * 4 + 1 and np.allclose(t[::4], np.arange(6))
    assert np.abs(path[::4] - gt[:6]).max() <= 1e-9
    assert np.abs(np.einsum("nji,njk->nik", path[:, :3, :3], path[:, :3, :3]) - np.eye(3)).max() <= 1e-9
    two = np.repeat(np.eye(4)[None], 2, 0)
    two[1, :3, :3] = _rot([0, 1, 0], 20.0)
    two[1, :3, 3] = [1.0, 0, 0]
    p2, _ = interpolate_path(two, n_between=1)
    assert abs(rotation_error_deg(p2[1, :3, :3], np.eye(3)) - 10.0) <= 1e-9 and np.allclose(p2[1, :3, 3], [0.5, 0, 0])


def test_eval_plots_write_the_figures_headless(run_dir, capsys):
    from ctnerf_lite.cli import main

    data, out = run_dir
    assert main(["eval", str(out), str(data), "--plots", "--iters", "0"]) == 0
    err = capsys.readouterr().err
    for name in ("cameras.png", "errors.png", "renders.png", "path_strip.png", "path.gif"):
        f = out / "figures" / name
        assert f"figure: {f}" in err and f.stat().st_size > 1000
        assert f.read_bytes()[:4] in (b"\x89PNG", b"GIF8")

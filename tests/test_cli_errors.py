"""Every bad input gets one line ``ctnerf-lite: error: ...`` and the right exit code; nothing is left behind."""
import json

import numpy as np
import pytest

from ctnerf_lite.cli import main
from data_tools.synth import write_synthetic

FAST = ["--preset", "smoke", "--set=beta_init=20", "--set=beta_track=2", "--set=beta_window=2",
        "--set=beta_global=2", "--set=beta_post=5", "--set=batch_rays=64", "--set=n_samples=8"]


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return write_synthetic(tmp_path_factory.mktemp("d") / "scene", "orbit", 6, (48, 36), ss=1, arc_deg=72.0)


def _run(capsys, *args):
    code = main(["run", *map(str, args)])
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return code, err


CASES = [  # (name, extra arguments, exit code, words the one line must contain)
    ("too few frames", ["--max-frames", "3"], 2, ["--max-frames 3", "at least"]),
    ("max-frames 0", ["--max-frames", "0"], 2, ["--max-frames 0"]),
    ("stride 0", ["--stride", "0"], 2, ["--stride 0", "at least 1"]),
    ("stride leaves too few", ["--stride", "2"], 2, ["3 frames", "needs at least"]),
    ("unknown field", ["--set=nonexistent_field=1"], 2, ["unknown config field", "nonexistent_field"]),
    ("wrong type", ["--set=n_samples=abc"], 2, ["n_samples", "expected int"]),
    ("out of range", ["--set=lr_pose=1e6"], 2, ["lr_pose", "allowed range"]),
    ("near 0", ["--set=near=0"], 2, ["near"]),
    ("negative width", ["--width", "-5"], 2, ["width"]),
    ("zero downscale", ["--downscale", "0"], 2, ["downscale"]),
    ("zero width", ["--width", "0"], 2, ["width must be at least 8 pixels, got 0"]),
    ("missing weights", ["--matcher", "roma"], 2, ["--matcher roma", "romatch"]),
]


@pytest.mark.parametrize("name,extra,code,words", CASES, ids=[c[0] for c in CASES])
def test_bad_input_is_one_line(data, tmp_path, capsys, name, extra, code, words):
    out = tmp_path / "out"
    got, err = _run(capsys, data, "--out", out, *FAST, *extra)
    line = [x for x in err.splitlines() if x.startswith("ctnerf-lite: error:")]
    assert got == code and len(line) == 1, err
    assert all(w in line[0] for w in words), line[0]
    if code == 2:
        assert not out.exists()  # validation fails before any work: no empty OUT left


def test_out_is_a_file_and_unreadable_checkpoint(data, tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("x")
    code, err = _run(capsys, data, "--out", f, *FAST)
    assert code == 2 and "exists and is not a folder" in err
    out = tmp_path / "out"
    out.mkdir()
    for content in (b"", b"PK\x03\x04 truncated", np.random.default_rng(0).bytes(500)):
        (out / "checkpoint.pt").write_bytes(content)
        code, err = _run(capsys, data, "--out", out, *FAST, "--resume")
        assert code == 2 and "cannot be read as a ctnerf-lite checkpoint" in err


def test_resume_with_other_data_is_refused(data, tmp_path, capsys):
    out = tmp_path / "out"
    code, _ = _run(capsys, data, "--out", out, *FAST, "--set=quality_min_matches=0",
                   "--set=quality_max_sampson_px=1e9", "--set=mv_check=false")
    assert code == 0
    before = (out / "transforms.json").read_text()
    other = write_synthetic(tmp_path / "other", "free", 6, (48, 36), seed=3, ss=1)
    code, err = _run(capsys, other, "--out", out, *FAST, "--resume", "--set=quality_min_matches=0",
                     "--set=quality_max_sampson_px=1e9", "--set=mv_check=false")
    assert code == 2 and "made from other input" in err and "names" not in err.split("(")[0]
    assert "images_sha1" in err
    assert (out / "transforms.json").read_text() == before  # nothing overwritten
    code, err = _run(capsys, data, "--out", out, *FAST, "--resume", "--width", "32",
                     "--set=quality_min_matches=0", "--set=quality_max_sampson_px=1e9", "--set=mv_check=false")
    assert code == 2 and "width" in err
    meta = json.loads((out / "transforms.json").read_text())
    assert len(meta["frames"]) == 6


def test_identical_frames_warn_of_no_parallax(tmp_path, capsys):
    """Six copies of one image: the poses collapse onto one (that much is right), and the run says, naming the
    frames, that their positions are not constrained."""
    import cv2

    src = write_synthetic(tmp_path / "src", "orbit", 2, (64, 48), ss=1)
    data = tmp_path / "same"
    (data / "images").mkdir(parents=True)
    img = cv2.imread(str(next((src / "images").glob("*.png"))))
    for k in range(6):
        cv2.imwrite(str(data / "images" / f"copy_{k}.png"), img)
    code, err = _run(capsys, data, "--out", tmp_path / "out", "--fov-deg", "60", *FAST)
    warn = [x for x in err.splitlines() if "near-zero parallax" in x]
    assert warn and all(x.startswith("warning: copy_") for x in warn), err
    rep = json.loads((tmp_path / "out" / "report.json").read_text())
    assert {w["kind"] for w in rep["warnings"]} == {"no-parallax"}, rep["warnings"]


def test_full_disk_while_checkpointing_is_one_line_and_leaves_no_tmp(data, tmp_path, capsys, monkeypatch):
    """ENOSPC inside torch.save (as a full disk raises it): exit 1, 'no space left', no checkpoint.tmp left."""
    import errno

    import torch

    real = torch.save

    def full(obj, f, *a, **k):
        real(obj, f, *a, **k)  # a partial file is on disk, as when the device fills up mid-write
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(torch, "save", full)
    out = tmp_path / "out"
    code, err = _run(capsys, data, "--out", out, *FAST)
    line = [x for x in err.splitlines() if x.startswith("ctnerf-lite: error:")]
    assert code == 1 and len(line) == 1 and "no space left on the device" in line[0], err
    assert not list(out.glob("*.tmp"))


@pytest.mark.parametrize("share, every_frame", [(1e9, True), (1e-9, False)])
def test_checkpoint_writes_are_held_to_their_share_of_the_run(data, tmp_path, capsys, monkeypatch, share, every_frame):
    """A write that costs more than CHECKPOINT_MAX_SHARE of the time since the last one is skipped after a frame,
    never at the end: the finished checkpoint resumes as finished.  With a huge share every frame is written."""
    import torch

    import ctnerf_lite.cli as cli

    real, states = torch.save, []

    def save(obj, f, *a, **k):
        states.append((obj["done_frames"], obj["finished"]))
        real(obj, f, *a, **k)

    monkeypatch.setattr(torch, "save", save)
    monkeypatch.setattr(cli, "CHECKPOINT_MAX_SHARE", share)
    out = tmp_path / "out"
    code, err = _run(capsys, data, "--out", out, *FAST)
    assert code == 0, err
    assert states[-1][1] and not any(fin for _, fin in states[:-1])  # the finished state, written once, last
    if every_frame:
        assert len(states) >= 4 and len({d for d, _ in states}) >= 3, states
    else:  # only the first write (nothing to weigh it against yet) and the finished one
        assert len(states) == 2, states
    assert torch.load(out / "checkpoint.pt", weights_only=False)["finished"]
    assert main(["run", str(data), "--out", str(out), "--resume", *FAST]) == 0
    assert "finished" in capsys.readouterr().out


def test_alignment_warning_of_a_run_with_one_registered_frame_is_a_warning_not_a_crash():
    """A run that registers one frame (a stretch of smeared video frames did) has no pair of registered frames, so no
    relative rotation (None): the loose-alignment warning is written without it, instead of the format error that
    ended such a run with 'internal error' before its one-line failure could be said."""
    from ctnerf_lite.cli import alignment_warning

    one = {"align_rot_sd_deg": 206.42, "rot_mean_deg": 59.41, "rel_rot_mean_deg": None}
    w = alignment_warning(one)
    assert w.startswith("warning:") and "+- 206.42 deg" in w and "relative rotation" not in w
    two = dict(one, rel_rot_mean_deg=0.25)
    assert "relative rotation, which needs no alignment: 0.25 deg" in alignment_warning(two)
    assert alignment_warning(dict(one, align_rot_sd_deg=0.01)) is None  # firmly fixed: no warning
    assert alignment_warning(dict(one, align_rot_sd_deg=None)) is None  # too few centres to tell

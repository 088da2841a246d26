"""Frames from a video (``data_tools.video``, ``ctnerf-lite frames``): the sharpest frame of each window is the one
kept, the folder written reads back as a sequence, and every bad input names the file and the problem.

The videos are written here with OpenCV (mp4v, as the FFmpeg backend of opencv-python-headless encodes it); which
source frames are blurred is known, so the choice is checked exactly, not by eye."""
import json

import cv2
import numpy as np
import pytest

from ctnerf_lite.cli import main
from data_tools import SceneError, load_scene
from data_tools.synth import write_synthetic_video
from data_tools.video import extract_frames, sharpness

W, H = 96, 72


def _texture(seed: int) -> np.ndarray:
    """A sharp random-block texture [H, W, 3] uint8 (a different one per seed)."""
    rng = np.random.default_rng(seed)
    return cv2.resize(rng.integers(0, 256, (H // 4, W // 4, 3), dtype=np.uint8), (W, H),
                      interpolation=cv2.INTER_NEAREST)


def _video(path, n: int, sharp: set, fps: float = 30.0):
    """Write n frames; frame i is sharp where i is in ``sharp``, else box-blurred 9x9.  -> the frames written."""
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (W, H))
    assert w.isOpened(), "OpenCV cannot write mp4v here"
    frames = []
    for i in range(n):
        f = _texture(i)
        f = f if i in sharp else cv2.blur(f, (9, 9))
        w.write(f)
        frames.append(f)
    w.release()
    return frames


def test_sharpness_orders_a_frame_above_its_blurred_copies():
    f = _texture(0)
    s = [sharpness(f), sharpness(cv2.blur(f, (3, 3))), sharpness(cv2.blur(f, (9, 9)))]
    assert s[0] > s[1] > s[2] > 0


@pytest.mark.parametrize("every", [2, 3, 5])
def test_the_sharpest_frame_of_each_window_is_kept(tmp_path, every):
    n = 4 * every + 1  # four full windows and a last one of one frame
    rng = np.random.default_rng(every)
    sharp = {k * every + int(rng.integers(every)) for k in range(4)} | {n - 1}  # one sharp frame a window
    _video(tmp_path / "v.mp4", n, sharp)
    rec = extract_frames(tmp_path / "v.mp4", tmp_path / "f", every=every)
    assert [f["source_frame"] for f in rec["frames"]] == sorted(sharp)
    assert rec["decoded_frames"] == n and rec["every"] == every and rec["blurred"] == []
    assert json.loads((tmp_path / "f" / "frames.json").read_text())["frames"] == rec["frames"]
    uniform = extract_frames(tmp_path / "v.mp4", tmp_path / "u", every=every, sharpest=False)
    assert [f["source_frame"] for f in uniform["frames"]] == list(range(0, n, every))
    assert all(f["sharpness"] is None for f in uniform["frames"])


def test_the_folder_reads_back_in_order_resized_and_capped(tmp_path):
    frames = _video(tmp_path / "v.mp4", 12, set(range(12)))
    rec = extract_frames(tmp_path / "v.mp4", tmp_path / "f", every=1, width=48, max_frames=10)
    assert len(rec["frames"]) == 10 and rec["size"] == [48, 36]
    scene = load_scene(tmp_path / "f", fov_deg=60.0)
    assert scene.size == (48, 36) and scene.names == [f"frame_{i:05d}" for i in range(10)]
    assert scene.K[0, 0] == pytest.approx(24 / np.tan(np.radians(30)))
    # frame 7 read back is the 7th source frame (mp4v is lossy: compare against the other frames' distances)
    small = [cv2.resize(f, (48, 36), interpolation=cv2.INTER_AREA)[..., ::-1] / 255.0 for f in frames]
    d = [np.abs(scene.images[7] - s).mean() for s in small]
    assert int(np.argmin(d)) == 7


def test_fps_sets_the_window_from_the_video_rate(tmp_path):
    _video(tmp_path / "v.mp4", 30, set(range(30)), fps=30.0)
    rec = extract_frames(tmp_path / "v.mp4", tmp_path / "f", fps=5.0)
    assert rec["every"] == 6 and len(rec["frames"]) == 5
    assert rec["frames"][1]["time_s"] == pytest.approx(rec["frames"][1]["source_frame"] / 30.0)


def test_a_span_in_seconds_cuts_the_windows_from_its_start(tmp_path):
    _video(tmp_path / "v.mp4", 30, {12, 16, 21}, fps=10.0)
    rec = extract_frames(tmp_path / "v.mp4", tmp_path / "f", every=4, start_s=1.1, end_s=2.3)  # frames 11-22
    assert [f["source_frame"] for f in rec["frames"]] == [12, 16, 21]  # windows 11-14, 15-18, 19-22
    assert rec["span_frames"] == [11, 23] and rec["decoded_frames"] == 12
    with pytest.raises(SceneError, match="the span 2-1 s is empty"):
        extract_frames(tmp_path / "v.mp4", tmp_path / "g", start_s=2.0, end_s=1.0)
    with pytest.raises(SceneError, match="no frame could be decoded from 5 s on"):
        extract_frames(tmp_path / "v.mp4", tmp_path / "h", start_s=5.0)


def test_a_window_without_a_sharp_frame_is_reported_blurred(tmp_path):
    _video(tmp_path / "v.mp4", 12, set(range(12)) - {6, 7, 8})
    rec = extract_frames(tmp_path / "v.mp4", tmp_path / "f", every=3)
    assert rec["blurred"] == ["frame_00002.png"]


def test_bad_videos_name_the_file_and_the_problem(tmp_path):
    with pytest.raises(SceneError, match="nowhere.mp4: video file is missing"):
        extract_frames(tmp_path / "nowhere.mp4", tmp_path / "f")
    (tmp_path / "text.mp4").write_text("not a video")
    with pytest.raises(SceneError, match=r"text\.mp4: (cannot be read as a video|no frame could be decoded)"):
        extract_frames(tmp_path / "text.mp4", tmp_path / "g")
    _video(tmp_path / "v.mp4", 6, set(range(6)))
    with pytest.raises(SceneError, match="give 2 frames; a run needs at least 3"):
        extract_frames(tmp_path / "v.mp4", tmp_path / "h", every=3)
    assert not (tmp_path / "h").exists()  # nothing left behind
    extract_frames(tmp_path / "v.mp4", tmp_path / "k", every=1)
    with pytest.raises(SceneError, match="k: already holds images"):
        extract_frames(tmp_path / "v.mp4", tmp_path / "k", every=1)
    assert len(list((tmp_path / "k").glob("*.png"))) == 6  # nothing was overwritten
    with pytest.raises(SceneError, match="v.mp4: a video; cut it into frames first"):
        load_scene(tmp_path / "v.mp4")


def test_cli_frames_then_run_says_what_to_do(tmp_path, capsys):
    _video(tmp_path / "v.mp4", 9, {1, 3})
    assert main(["frames", str(tmp_path / "v.mp4"), str(tmp_path / "f"), "--every", "3"]) == 0
    out, err = capsys.readouterr()
    assert "wrote 3 frames (the sharpest of every 3 of 9" in out and "--fov-deg" in out
    assert "warning: blurred" in err and "frame_00002.png" in err  # the last window had no sharp one
    assert main(["run", str(tmp_path / "v.mp4"), "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "ctnerf-lite frames" in err and not (tmp_path / "r").exists()


def test_a_synthetic_video_comes_with_the_truth_of_the_frames_kept(tmp_path):
    kw = dict(frames=5, size=(48, 36), seed=3, ss=1, arc_deg=60.0, every=3, blur_share=0.5)
    out = write_synthetic_video(tmp_path / "a", **kw)
    frames = json.loads((out / "images" / "frames.json").read_text())
    truth = json.loads((out / "transforms.json").read_text())["ctnerf_synth_video"]
    kept = [f["source_frame"] for f in frames["frames"]]
    assert truth["source_frames"] == kept and [k // 3 for k in kept] == list(range(5))  # one from each window
    assert truth["kept_smeared"] == len(set(kept) & set(truth["smeared"]))
    scene = load_scene(out)
    assert len(scene) == 5 and scene.c2w is not None and scene.depth is not None
    write_synthetic_video(tmp_path / "b", **kw)  # deterministic
    with pytest.raises(SceneError, match="b: is not empty"):  # and never written over an existing folder
        write_synthetic_video(tmp_path / "b", **kw)
    assert (tmp_path / "b" / "source.mp4").is_file()
    assert (out / "source.mp4").read_bytes() == (tmp_path / "b" / "source.mp4").read_bytes()
    assert main(["synth", str(tmp_path / "c"), "--frames", "4", "--size", "48x36", "--ss", "1",
                 "--video-every", "2"]) == 0
    assert len(load_scene(tmp_path / "c")) == 4


def test_a_run_on_cut_frames_says_where_in_the_video_each_frame_is(tmp_path, capsys):
    out = write_synthetic_video(tmp_path / "v", frames=6, size=(48, 36), seed=1, ss=1, arc_deg=72.0, every=2)
    kept = {f["file_path"]: f for f in json.loads((out / "images" / "frames.json").read_text())["frames"]}
    assert main(["info", str(out)]) == 0
    assert f"video    : cut from {out / 'source.mp4'}, one frame of every 2 (frames.json)" in capsys.readouterr().out
    fast = ["--preset", "smoke", "--set=beta_init=20", "--set=beta_track=2", "--set=beta_window=2",
            "--set=beta_global=2", "--set=beta_post=5", "--set=batch_rays=64", "--set=n_samples=8",
            "--set=quality_min_matches=0"]
    main(["run", str(out), "--out", str(tmp_path / "r"), *fast])  # the verdict on so small a video is not the point
    rep = json.loads((tmp_path / "r" / "report.json").read_text())
    assert rep["video"] == str(out / "source.mp4") and len(rep["per_frame"]) == 6
    for r in rep["per_frame"]:
        k = kept[f"{r['name']}.png"]
        assert (r["video_source_frame"], r["video_time_s"]) == (k["source_frame"], k["time_s"])

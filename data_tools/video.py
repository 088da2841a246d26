"""Frames from a video, for ``run``: the sharpest frame of every ``every`` consecutive ones, as an image folder.

A handheld video's frames are not equally usable: a fast turn smears a few of them, and SIFT finds few matches in
a smeared frame.  Picking, in each window of ``every`` consecutive frames, the one whose Laplacian varies most
(the usual focus measure) keeps the rate the user asked for and drops the smeared frames where a sharp one is
near.  The frames are written as PNG (or JPEG) files named by their order, with ``frames.json`` beside them
recording which source frame each one is; a plain image folder needs a field of view (``--fov-deg``), since a
video carries no focal length.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from .scene import SceneError

VIDEO_EXTS = (".mp4", ".mov", ".m4v", ".avi", ".mkv", ".webm", ".mpg", ".mpeg", ".wmv")
SHARPNESS_WIDTH = 640  # the focus measure is computed at this width at most (it compares frames of one video)
BLUR_SHARE = 1 / 3  # a kept frame below this share of the kept frames' median sharpness is warned of


def is_video(path) -> bool:
    """Whether ``path`` names a video file (by its extension)."""
    return Path(path).suffix.lower() in VIDEO_EXTS


def sharpness(bgr: np.ndarray) -> float:
    """Focus measure of one frame [H, W, 3] uint8: the variance of its grey image's Laplacian, at most
    ``SHARPNESS_WIDTH`` px wide (higher is sharper; comparable between frames of one video, not across videos)."""
    import cv2

    g = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)
    if g.shape[1] > SHARPNESS_WIDTH:
        g = cv2.resize(g, (SHARPNESS_WIDTH, round(g.shape[0] * SHARPNESS_WIDTH / g.shape[1])),
                       interpolation=cv2.INTER_AREA)
    return float(cv2.Laplacian(g, cv2.CV_64F).var())


def video_info(path) -> dict:
    """Frame rate, frame count (as the container states it) and size of a video; SceneError if it cannot be
    opened."""
    import cv2

    path = Path(path)
    if not path.is_file():
        raise SceneError(f"{path}: video file is missing")
    cap = cv2.VideoCapture(str(path))
    try:
        if not cap.isOpened():
            raise SceneError(f"{path}: cannot be read as a video (OpenCV's FFmpeg backend could not open it)")
        return {"fps": float(cap.get(cv2.CAP_PROP_FPS) or 0.0), "frame_count": int(cap.get(cv2.CAP_PROP_FRAME_COUNT)),
                "size": (int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)))}
    finally:
        cap.release()


def extract_frames(video, out, *, every: int | None = None, fps: float | None = 2.0, sharpest: bool = True,
                   width: int | None = None, max_frames: int | None = None, ext: str = "png",
                   start_s: float = 0.0, end_s: float | None = None) -> dict:
    """Cut ``video`` into an image folder ``out`` that ``load_scene`` / ``run`` read as a sequence.

    One frame is kept from each window of ``every`` consecutive source frames (or of ``round(video fps / fps)``
    when ``every`` is None): the sharpest (``sharpest=True``) or the window's first.  ``width`` resizes (area
    interpolation; None keeps the video's size), ``max_frames`` stops after that many kept frames, ``start_s`` /
    ``end_s`` keep only that span of the video (seconds; the windows start at ``start_s``).  Frames are
    decoded one at a time (memory: one window's best frame).  Writes ``out/frame_00000.png`` … and
    ``out/frames.json`` (the source, the rule, and per kept frame its source index, time and sharpness); returns
    that record, with ``blurred``: the kept frames below ``BLUR_SHARE`` of the median sharpness (their window had
    no sharp frame).  SceneError names the file and the problem: missing or unreadable video, no frames decoded,
    fewer than 3 kept, or ``out`` already holding images (nothing is overwritten).
    """
    import cv2

    video, out = Path(video), Path(out)
    info = video_info(video)
    ext = ext.lower().lstrip(".")
    if ext not in ("png", "jpg"):
        raise SceneError(f"{out}: frames are written as png or jpg, not '{ext}'")
    if every is None:
        if not fps or fps <= 0:
            raise SceneError(f"{video}: give every >= 1 or fps > 0")
        every = max(1, round(info["fps"] / fps)) if info["fps"] > 0 else 1
    if every < 1:
        raise SceneError(f"{video}: every must be >= 1, got {every}")
    if start_s < 0 or (end_s is not None and end_s <= start_s):
        raise SceneError(f"{video}: the span {start_s:g}-{end_s:g} s is empty" if end_s is not None else
                         f"{video}: start must be >= 0 s, got {start_s:g}")
    if (start_s or end_s is not None) and info["fps"] <= 0:
        raise SceneError(f"{video}: the container states no frame rate, so a span in seconds cannot be cut")
    first = round(start_s * info["fps"]) if start_s else 0  # the span in source frames: [first, stop)
    stop = round(end_s * info["fps"]) if end_s is not None else None
    if out.exists() and any(p.suffix.lower() in (".png", ".jpg", ".jpeg") for p in out.iterdir()):
        raise SceneError(f"{out}: already holds images; give an empty or new folder (nothing is overwritten)")
    created = not out.exists()
    out.mkdir(parents=True, exist_ok=True)

    cap = cv2.VideoCapture(str(video))
    kept, best, decoded = [], None, 0  # best: (sharpness, source index, frame) of the current window

    def flush():
        s, i, frame = best
        if width is not None and frame.shape[1] != width:
            frame = cv2.resize(frame, (width, max(1, round(frame.shape[0] * width / frame.shape[1]))),
                               interpolation=cv2.INTER_AREA)
        name = f"frame_{len(kept):05d}.{ext}"
        params = [cv2.IMWRITE_JPEG_QUALITY, 95] if ext == "jpg" else []
        if not cv2.imwrite(str(out / name), frame, params):
            raise SceneError(f"{out / name}: could not be written")
        t = i / info["fps"] if info["fps"] > 0 else None
        kept.append({"file_path": name, "source_frame": i, "time_s": t, "sharpness": round(s, 3) if sharpest else None})

    try:
        while (max_frames is None or len(kept) < max_frames) and (stop is None or decoded < stop):
            i = decoded
            if i < first or (not sharpest and (i - first) % every):  # before the span, or not the window's first
                if not cap.grab():  # (the frame kept): skip it undecoded
                    break
            else:
                ok, frame = cap.read()
                if not ok:
                    break
                s = sharpness(frame) if sharpest else math.nan
                if best is None or s > best[0]:
                    best = (s, i, frame)
            decoded += 1
            if (i - first) % every == every - 1 and best is not None:  # the window is complete
                flush()
                best = None
        if best is not None:  # the last, shorter window
            flush()
    finally:
        cap.release()
    if len(kept) < 3:  # nothing usable: leave nothing behind (decoded counts the frames skipped before the span)
        for k in kept:
            (out / k["file_path"]).unlink()
        if created:
            out.rmdir()
        if decoded <= first:
            raise SceneError(f"{video}: no frame could be decoded" + (f" from {start_s:g} s on" if first else ""))
        raise SceneError(f"{video}: {decoded - first} frames at one in {every} give {len(kept)} frames; a run needs "
                         f"at least 3 (lower every / raise fps)")
    med = float(np.median([k["sharpness"] for k in kept])) if sharpest else None
    blurred = [k["file_path"] for k in kept if sharpest and k["sharpness"] < BLUR_SHARE * med]
    h, w = cv2.imread(str(out / kept[0]["file_path"])).shape[:2]
    rec = {"video": str(video.resolve()), "video_fps": info["fps"], "decoded_frames": decoded - first,
           "span_frames": [first, decoded], "every": every,
           "sharpest": sharpest, "size": [w, h], "median_sharpness": med, "blurred": blurred, "frames": kept}
    (out / "frames.json").write_text(json.dumps(rec, indent=2))
    return rec


def frames_record(scene) -> dict | None:
    """The ``frames.json`` that ``extract_frames`` wrote beside a scene's images, reduced to what a run reports:
    ``{"video", "every", "frames": {image file name: {"source_frame", "time_s"}}}``; None where there is none (or
    it does not parse, or lists none of the scene's images)."""
    folder = Path(scene.root) / Path(scene.file_paths[0]).parent
    f = folder / "frames.json"
    if not f.is_file():
        return None
    try:
        rec = json.loads(f.read_text())
        by_name = {Path(k["file_path"]).name: {"source_frame": int(k["source_frame"]), "time_s": k.get("time_s")}
                   for k in rec["frames"]}
    except (ValueError, KeyError, TypeError):
        return None
    if not any(Path(fp).name in by_name for fp in scene.file_paths):
        return None
    return {"video": rec.get("video"), "every": rec.get("every"), "frames": by_name}

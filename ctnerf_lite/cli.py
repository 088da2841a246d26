"""Command line: ``ctnerf-lite synth | info | demo | run | export``."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path


def _size(s: str):
    try:
        w, h = (int(v) for v in s.lower().split("x"))
        return w, h
    except ValueError:
        raise argparse.ArgumentTypeError(f"size must look like 160x120, got '{s}'") from None


def cmd_synth(a) -> int:
    import time

    from data_tools.synth import write_synthetic

    t0 = time.perf_counter()
    out = write_synthetic(a.out, a.trajectory, a.frames, a.size, a.seed, a.ss)
    print(f"wrote {a.frames} frames ({a.size[0]}x{a.size[1]}, {a.trajectory}) to {out} "
          f"in {time.perf_counter() - t0:.1f} s")
    return 0


def cmd_info(a) -> int:
    from data_tools import load_scene

    print(load_scene(a.path, downscale=a.downscale).describe())
    return 0


def cmd_demo(a) -> int:
    """The README's main job on the embedded default scene."""
    from ctnerf_lite.viz import contact_sheet
    from data_tools import load_scene
    from data_tools.synth import write_synthetic

    out = Path(a.out)
    data = out / "scene"
    if not (data / "transforms.json").is_file():
        write_synthetic(data, "orbit", 30, (160, 120), seed=0)
        print(f"generated the default scene (synthetic orbit, 30 frames, 160x120) in {data}")
    scene = load_scene(data)
    print(scene.describe())
    sheet = out / "contact_sheet.png"
    contact_sheet(scene.images, 6, scene.names, sheet)
    print(f"contact sheet: {sheet}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="ctnerf-lite", description="CT-NeRF: incremental NeRF and poses from RGB only")
    sub = ap.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("synth", help="render a synthetic sequence (nerfstudio folder with exact depth)")
    s.add_argument("out")
    s.add_argument("--trajectory", default="orbit", choices=["orbit", "free", "forward"])
    s.add_argument("--frames", type=int, default=30)
    s.add_argument("--size", type=_size, default=(160, 120), help="WxH, e.g. 160x120")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--ss", type=int, default=3, help="supersampling per axis (anti-aliasing)")
    s.set_defaults(fn=cmd_synth)
    i = sub.add_parser("info", help="describe a scene folder")
    i.add_argument("path")
    i.add_argument("--downscale", type=float, default=1)
    i.set_defaults(fn=cmd_info)
    d = sub.add_parser("demo", help="the main job on the embedded default scene")
    d.add_argument("--out", default="runs/demo")
    d.set_defaults(fn=cmd_demo)
    return ap


def main(argv=None) -> int:
    from data_tools import SceneError

    a = build_parser().parse_args(argv)
    try:
        return a.fn(a)
    except SceneError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())

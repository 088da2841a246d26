"""Bad inputs, as a new user would try them: each through the real command line (a subprocess), one row per case:
exit code, the first error or warning line, whether a traceback appeared, what was left in OUT.

    .venv/bin/python benchmarks/bad_inputs.py [--keep DIR]

Prints a markdown table; no assertions (tests/test_cli_errors.py holds the ones that must not regress).
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import stat
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
CLI = [sys.executable, "-m", "ctnerf_lite.cli"]
FAST = ["--preset", "smoke", "--set=beta_init=20", "--set=beta_track=2", "--set=beta_window=2",
        "--set=beta_global=2", "--set=beta_post=5", "--set=batch_rays=64", "--set=n_samples=8"]


def fixtures(tmp: Path) -> dict:
    """Every input the table needs, written once."""
    import cv2

    from data_tools.synth import write_synthetic

    f = {}
    f["good"] = write_synthetic(tmp / "good", "orbit", 6, (48, 36), ss=1, arc_deg=72.0)
    f["other"] = write_synthetic(tmp / "other", "orbit", 6, (48, 36), seed=3, ss=1, arc_deg=72.0)
    f["steps45"] = write_synthetic(tmp / "steps45", "orbit", 8, (96, 72), ss=1)  # 45 deg apart
    meta = json.loads((f["good"] / "transforms.json").read_text())

    def variant(name, edit=None, text=None):
        d = tmp / name
        shutil.copytree(f["good"], d)
        if text is not None:
            (d / "transforms.json").write_text(text)
        elif edit is not None:
            m = json.loads(json.dumps(meta))
            edit(m)
            (d / "transforms.json").write_text(json.dumps(m))
        return d

    for n in (1, 2, 3):
        f[f"{n} frames"] = variant(f"n{n}", lambda m, n=n: m.update(frames=m["frames"][:n]))
    f["json []"] = variant("list", text="[]")
    f["frames a dict"] = variant("fdict", lambda m: m.update(frames={"a": 1}))
    f["fl_x 'abc'"] = variant("flabc", lambda m: m.update(fl_x="abc"))
    f["fl_x 0"] = variant("fl0", lambda m: m.update(fl_x=0))
    f["invalid JSON"] = variant("badjson", text="{not json")
    f["no intrinsics"] = variant("noK", lambda m: [m.pop(k, None) for k in ("fl_x", "fl_y", "cx", "cy")])
    f["missing image"] = variant("missing")
    (f["missing image"] / "images" / "frame_00002.png").unlink()
    f["corrupt PNG"] = variant("corrupt")
    (f["corrupt PNG"] / "images" / "frame_00002.png").write_bytes(b"\x89PNG garbage")
    f["0-byte PNG"] = variant("zero")
    (f["0-byte PNG"] / "images" / "frame_00002.png").write_bytes(b"")
    f["mixed sizes"] = variant("mixed")
    cv2.imwrite(str(f["mixed sizes"] / "images" / "frame_00002.png"), np.zeros((40, 50, 3), np.uint8))
    (tmp / "empty").mkdir()
    f["empty folder"] = tmp / "empty"
    plain = tmp / "plain"
    shutil.copytree(f["good"] / "images", plain)
    f["plain folder"] = plain
    same = tmp / "same"
    (same).mkdir()
    img = cv2.imread(str(f["good"] / "images" / "frame_00000.png"))
    for k in range(6):
        cv2.imwrite(str(same / f"c{k}.png"), img)
    f["identical frames"] = same
    (tmp / "afile").write_text("x")
    f["afile"] = tmp / "afile"
    return f


def run(args, out: Path | None = None, timeout=600):
    t0 = time.perf_counter()
    p = subprocess.run(CLI + [str(a) for a in args], capture_output=True, text=True, timeout=timeout,
                       env=dict(os.environ, PYTHONPATH=str(ROOT)))
    err = p.stderr.splitlines()
    key = [x for x in err if x.startswith("ctnerf-lite: error:")] or [x for x in err if x.startswith("warning:")]
    left = sorted(x.name for x in out.iterdir()) if out is not None and out.is_dir() else []
    return {"exit": p.returncode, "line": (key[0] if key else (err[-1] if err else ""))[:150],
            "traceback": "Traceback" in p.stderr, "left": left, "s": round(time.perf_counter() - t0, 1)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--keep", default=None, help="work folder to keep (default: a temporary one)")
    a = ap.parse_args(argv)
    tmp = Path(a.keep or tempfile.mkdtemp(prefix="ctnerf_bad_"))
    tmp.mkdir(parents=True, exist_ok=True)
    f = fixtures(tmp)
    rows = []
    k = [0]

    def case(name, data, extra=(), out=None, prepare=None, cli=("run",)):
        k[0] += 1
        out = Path(out) if out is not None else tmp / f"out{k[0]}"
        if prepare:
            prepare(out)
        args = [*cli, data] + (["--out", out] if cli == ("run",) else []) + list(extra)
        r = run(args, out)
        rows.append((name, r))
        print(f"{name}: exit {r['exit']} {r['line']}", file=sys.stderr)
        return out

    good = f["good"]
    case("missing path", tmp / "nope", FAST)
    case("empty folder", f["empty folder"], FAST)
    for n in ("1 frames", "2 frames", "3 frames", "json []", "frames a dict", "fl_x 'abc'", "fl_x 0",
              "invalid JSON", "no intrinsics", "missing image", "corrupt PNG", "0-byte PNG", "mixed sizes"):
        case(n, f[n], FAST)
    case("plain folder, no --fov-deg", f["plain folder"], FAST)
    case("plain folder, --fov-deg 60", f["plain folder"], FAST + ["--fov-deg", "60"])
    case("--out is a file", good, FAST, out=f["afile"])
    ro = tmp / "readonly"
    ro.mkdir(exist_ok=True)
    os.chmod(ro, stat.S_IRUSR | stat.S_IXUSR)
    case("--out in a read-only folder", good, FAST, out=ro / "out")
    os.chmod(ro, stat.S_IRWXU)
    for flag in (["--width", "-5"], ["--width", "0"], ["--downscale", "-1"], ["--downscale", "0"],
                 ["--max-frames", "0"], ["--max-frames", "-1"], ["--set=nonexistent_field=1"],
                 ["--set=n_samples=abc"], ["--set=lr_pose=1e6"], ["--set=near=0"], ["--matcher", "lightglue"],
                 ["--matcher", "roma"]):
        case(" ".join(flag), good, FAST + flag)
    case("info --downscale 0", good, ["--downscale", "0"], cli=("info",))
    done = case("a good run (for the resume rows)", good, FAST)
    for name, extra in (("--resume with another DATA", ["--resume"]),):
        o = tmp / "resume_other"
        shutil.copytree(done, o)
        case(name, f["other"], FAST + extra, out=o)
    for name, extra in (("--resume with another --max-frames", ["--resume", "--max-frames", "5"]),
                        ("--resume with another --width", ["--resume", "--width", "40"]),
                        ("--resume with another preset", ["--resume", "--preset", "lite"])):
        o = tmp / f"resume{k[0]}"
        shutil.copytree(done, o)
        case(name, good, FAST + extra, out=o)
    for name, content in (("empty checkpoint.pt", b""), ("truncated checkpoint.pt", b"PK\x03\x04 trunc"),
                          ("random checkpoint.pt", np.random.default_rng(0).bytes(500))):
        o = tmp / f"ck{k[0]}"
        o.mkdir()
        (o / "checkpoint.pt").write_bytes(content)
        case(name + ", --resume", good, FAST + ["--resume"], out=o)
    o = tmp / "hostile"
    o.mkdir()
    import pickle

    class Boom:
        def __reduce__(self):
            return (os.system, (f"touch {tmp / 'PWNED'}",))

    import torch

    torch.save({"x": Boom()}, o / "checkpoint.pt", pickle_module=pickle)
    case("checkpoint.pt that runs code, --resume", good, FAST + ["--resume"], out=o)
    rows[-1][1]["line"] += f" [code ran: {(tmp / 'PWNED').exists()}]"
    case("identical frames", f["identical frames"], FAST + ["--fov-deg", "60"])
    case("45 deg steps", f["steps45"], ["--preset", "smoke"])
    print("| case | exit | traceback | the line (error, else first warning) | left in OUT |")
    print("|---|---|---|---|---|")
    for name, r in rows:
        left = ", ".join(r["left"]) if r["left"] else "—"
        print(f"| {name} | {r['exit']} | {'yes' if r['traceback'] else 'no'} | `{r['line']}` | {left[:60]} |")
    n_tb = sum(r["traceback"] for _, r in rows)
    print(f"\n{len(rows)} cases, {n_tb} with a traceback; work folder {tmp}")
    if not a.keep:
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

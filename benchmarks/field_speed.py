"""Field throughput: samples/s (forward + backward) at 1024 rays x 64 samples.  Prints a table.

    python benchmarks/field_speed.py [--threads 2] [--repeats 5]
"""
import argparse
import time

import torch

from ctnerf_lite.config import get_config
from ctnerf_lite.ctnerf import MLPField, TriPlaneField


def bench(field, n=1024 * 64, repeats=5):
    x = torch.rand(n, 3) * 2 - 1
    d = torch.nn.functional.normalize(torch.randn(n, 3), dim=-1)
    opt = torch.optim.Adam(field.parameters(), 1e-3)
    for i in range(repeats + 1):
        if i == 1:
            t0 = time.perf_counter()
        rgb, sigma = field(x, d, None)
        loss = rgb.square().mean() + sigma.mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    dt = (time.perf_counter() - t0) / repeats
    return dt, n / dt


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=5)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    lite, smoke = get_config("lite"), get_config("smoke")
    rows = [("MLP 8x128, PE 10/4 (paper)", MLPField()),
            (f"tri-plane lite {lite.plane_res}x{lite.plane_channels}, dec {lite.decoder_width}",
             TriPlaneField(lite.plane_res, lite.plane_channels, lite.decoder_width)),
            (f"tri-plane smoke {smoke.plane_res}x{smoke.plane_channels}, dec {smoke.decoder_width}",
             TriPlaneField(smoke.plane_res, smoke.plane_channels, smoke.decoder_width))]
    print(f"threads={a.threads}, 1024 rays x 64 samples, forward+backward+Adam step, fp32")
    print(f"{'field':50s} {'ms/step':>9s} {'Msamples/s':>11s} {'x MLP':>7s}")
    base = None
    for name, f in rows:
        dt, sps = bench(f, repeats=a.repeats)
        base = base or sps
        print(f"{name:50s} {dt * 1e3:9.1f} {sps / 1e6:11.2f} {sps / base:7.1f}")


if __name__ == "__main__":
    main()

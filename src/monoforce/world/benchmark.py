"""Per-component timing of the synthetic world: ``python -m monoforce.world.benchmark [--size HxW]``.

Prints wall and process CPU seconds of: world generation (512 x 512), one drive (15 s at dt 0.005),
one 4-camera frame, one lidar scan, and writing one frame. Numbers on a shared machine are noisy.
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time

import torch


def _timed(label, fn, repeat=1):
    fn()  # warm-up (caches: rays, render scene)
    w0, c0 = time.perf_counter(), time.process_time()
    for _ in range(repeat):
        out = fn()
    w, c = (time.perf_counter() - w0) / repeat, (time.process_time() - c0) / repeat
    print(f"{label:<34s} wall {w:7.3f} s   cpu {c:7.3f} s")
    return out


def main(argv=None):
    from . import DriveConfig, default_rig, drive, lidar_scan, make_world, render_cameras

    ap = argparse.ArgumentParser()
    ap.add_argument("--size", default="256x416")
    ap.add_argument("--scene", default="vegetation")
    args = ap.parse_args(argv)
    hw = tuple(int(v) for v in args.size.split("x"))
    print(f"torch {torch.__version__}, load average {os.getloadavg()}")
    world = _timed("make_world 512x512 (51.2 m)", lambda: make_world(args.scene, seed=0))
    d = _timed("drive 15 s, dt 0.005 (marv)", lambda: drive(world, "marv", seed=0, config=DriveConfig(duration=15.0)))
    rig = default_rig(hw)
    T = torch.as_tensor(d.T_world_base_true[30], dtype=torch.float32)
    imgs = _timed(f"render 4 cameras {hw[0]}x{hw[1]}", lambda: render_cameras(world, T, rig), repeat=3)
    cloud = _timed("lidar 32 x 1024", lambda: lidar_scan(world, T), repeat=3)
    from ..data.format import SequenceWriter

    with tempfile.TemporaryDirectory() as tmp:
        w = SequenceWriter(tmp + "/seq", robot="marv", cameras=rig.calibrations(), T_base_lidar=rig.T_base_lidar.numpy())
        k = [0]

        def write():
            k[0] += 1
            w.add_frame(float(k[0]), images=imgs, cloud=cloud)

        _timed("write one frame (4 PNG + npz)", write, repeat=3)
    print(f"load average {os.getloadavg()}")


if __name__ == "__main__":
    main()

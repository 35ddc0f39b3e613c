"""Terrain-encoder benchmark: fast (indexed) splat vs LSS cumsum splat, inference latency, training step.

Usage (what docs/encoder.md quotes)::

    .venv/bin/python benchmarks/encoder.py                 # 4 cameras, default EncoderConfig, 2 threads
    .venv/bin/python benchmarks/encoder.py --train         # + training forward+backward per sample
    .venv/bin/python benchmarks/encoder.py --json out.json

Camera rig: the MARV calibration of ../shared/data/rough-sample/marv (4 cameras, plumb_bob) when
present, else a synthetic 4-camera ring. Times are medians over ``--repeats`` runs after a warm-up;
on shared machines they drift by +-20 % or more, so compare rows of one run (ratios).
"""
from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import numpy as np
import torch

from monoforce.encoder import (
    EncoderConfig,
    augment_images,
    build_splat_index,
    splat,
    splat_cumsum,
    splat_geometry,
    splat_geometry_cumsum,
)
from monoforce.model import build_encoder  # fills in the physics' property ranges

MARV = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "rough-sample" / "marv"
CAMERAS = ("camera_front", "camera_left", "camera_rear", "camera_right")


def load_rig(n_cams: int):
    """intrinsics [1,N,3,3], distortion [1,N,5], cam_to_map [1,N,4,4], source size (H, W), images or None."""
    import yaml

    cal = MARV / "calibration"
    if cal.exists() and n_cams <= 4:
        tr = yaml.safe_load((cal / "transformations.yaml").read_text())
        Ks, ds, Ts, imgs = [], [], [], []
        for name in CAMERAS[:n_cams]:
            info = yaml.safe_load((cal / "cameras" / f"{name}.yaml").read_text())
            Ks.append(np.array(info["camera_matrix"]["data"], dtype=np.float64).reshape(3, 3))
            ds.append(np.array(info["distortion_coefficients"]["data"], dtype=np.float64))
            Ts.append(np.array([float(v) for v in tr[f"T_base_link__{name}"]["data"]]).reshape(4, 4))
            size = (int(info["image_height"]), int(info["image_width"]))
            files = sorted((MARV / "images").glob(f"*_{name}.png"))
            if files:
                from PIL import Image

                imgs.append(torch.from_numpy(np.asarray(Image.open(files[0]).convert("RGB")).copy()).permute(2, 0, 1))
        f = lambda a: torch.tensor(np.stack(a), dtype=torch.float32)[None]  # noqa: E731
        images = torch.stack(imgs)[None].float() / 255 if len(imgs) == n_cams else None
        return f(Ks), f(ds), f(Ts), size, images, "MARV calibration (rough-sample)"
    # synthetic ring: cameras 0.5 m up, pitched 15 deg down, 1920x1200
    from monoforce.geometry import yaw_matrix

    R_bo = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    c, s = np.cos(0.26), np.sin(0.26)
    Ry = torch.tensor([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]], dtype=torch.float32)
    T = torch.zeros(1, n_cams, 4, 4)
    for k in range(n_cams):
        T[0, k, :3, :3] = yaw_matrix(torch.tensor(2 * np.pi * k / n_cams)).float() @ Ry @ R_bo
        T[0, k, :3, 3] = torch.tensor([0.0, 0.0, 0.5])
        T[0, k, 3, 3] = 1
    K = torch.tensor([[1180.0, 0, 960], [0, 1180.0, 600], [0, 0, 1]]).expand(1, n_cams, 3, 3)
    d = torch.tensor([-0.23, 0.07, 0, 0, 0]).expand(1, n_cams, 5)
    return K, d, T, (1200, 1920), None, "synthetic 4-camera ring"


def timeit(fn, repeats: int, warmup: int = 1) -> float:
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts)


def timeit_pair(fa, fb, repeats: int, warmup: int = 1) -> tuple[float, float]:
    """Medians of ``fa`` and ``fb`` run alternately (a, b, a, b, ...) so that both see the same load."""
    for _ in range(warmup):
        fa()
        fb()
    ta, tb = [], []
    for _ in range(repeats):
        t = time.perf_counter()
        fa()
        ta.append(time.perf_counter() - t)
        t = time.perf_counter()
        fb()
        tb.append(time.perf_counter() - t)
    return statistics.median(ta), statistics.median(tb)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cams", type=int, default=4)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--train", action="store_true", help="also time a training forward+backward per sample")
    ap.add_argument("--random-init", action="store_true", help="random trunk instead of the ImageNet weights")
    ap.add_argument("--json", type=str, default=None, help="write the results here")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)

    cfg = EncoderConfig(pretrained=not args.random_init)
    model = build_encoder(cfg).eval()
    K, dist, T, src_size, src_images, rig_name = load_rig(args.cams)
    if src_images is None:
        src_images = torch.rand(1, args.cams, 3, *src_size)
    images, post_rot, post_tran = augment_images(src_images, cfg.image_size)
    N = args.cams
    D, C = cfg.num_depth_bins, cfg.feature_channels
    fh, fw = cfg.feature_size
    n_params = sum(p.numel() for p in model.parameters())
    res = {"device": "cpu", "threads": args.threads, "cams": N, "rig": rig_name, "image_size": list(cfg.image_size),
           "depth_bins": D, "feature_channels": C, "grid": [cfg.grid_size, cfg.grid_resolution],
           "params": n_params, "torch": torch.__version__}
    print(f"# encoder benchmark: {N} cameras ({rig_name}), image {cfg.image_size}, D={D}, C={C}, "
          f"grid {cfg.grid_size}x{cfg.grid_resolution} m, {args.threads} threads, torch {torch.__version__}")
    print(f"# parameters: {n_params / 1e6:.2f} M ({n_params * 4 / 2**20:.1f} MiB float32)")

    # ---- splat alone, realistic shapes
    with torch.no_grad():
        pts = model.frustum_points(K, dist, T, post_rot, post_tran)
    res["index_build_s"] = timeit(lambda: model.build_splat_index(K, dist, T, post_rot, post_tran), args.repeats)
    index = build_splat_index(pts, cfg.grid, cfg.z_min, cfg.z_max, cfg.z_bins)
    res["points_total"] = int(pts[..., 0].numel())
    res["points_kept"] = index.num_points
    g = torch.Generator().manual_seed(0)
    depth = torch.rand(1, N, D, fh, fw, generator=g).softmax(2)
    feats = torch.randn(1, N, C, fh, fw, generator=g)

    def fast():
        return splat(depth, feats, index), splat_geometry(depth, index)

    def ref():
        return (splat_cumsum(depth, feats, pts, cfg.grid, cfg.z_min, cfg.z_max, cfg.z_bins),
                splat_geometry_cumsum(depth, pts, cfg.grid, cfg.z_min, cfg.z_max, cfg.z_bins))

    with torch.no_grad():
        a, b = fast(), ref()
        res["splat_max_abs_diff"] = max(float((x - y).abs().max()) for x, y in zip(a, b))
        res["splat_fast_fwd_s"], res["splat_cumsum_fwd_s"] = timeit_pair(fast, ref, args.repeats * 4)
    dg, fg = depth.clone().requires_grad_(True), feats.clone().requires_grad_(True)

    def fast_bw():
        torch.autograd.grad(sum(x.sum() for x in (splat(dg, fg, index), splat_geometry(dg, index))), (dg, fg))

    def ref_bw():
        out = (splat_cumsum(dg, fg, pts, cfg.grid, cfg.z_min, cfg.z_max, cfg.z_bins),
               splat_geometry_cumsum(dg, pts, cfg.grid, cfg.z_min, cfg.z_max, cfg.z_bins))
        torch.autograd.grad(sum(x.sum() for x in out), (dg, fg))

    res["splat_fast_fwdbwd_s"], res["splat_cumsum_fwdbwd_s"] = timeit_pair(fast_bw, ref_bw, args.repeats * 4)
    print(f"splat: {index.num_points} of {res['points_total']} frustum points inside the grid; "
          f"index build {res['index_build_s'] * 1e3:.1f} ms (once per calibration+augmentation); "
          f"max |fast - cumsum| = {res['splat_max_abs_diff']:.2e}")
    print("| splat | forward ms | forward+backward ms |")
    print("|---|---|---|")
    print(f"| indexed (SplatIndex, index_add) | {res['splat_fast_fwd_s'] * 1e3:.1f} | {res['splat_fast_fwdbwd_s'] * 1e3:.1f} |")
    print(f"| LSS cumsum (rank, sort, cumsum per call) | {res['splat_cumsum_fwd_s'] * 1e3:.1f} | "
          f"{res['splat_cumsum_fwdbwd_s'] * 1e3:.1f} |")
    print(f"| speed-up | {res['splat_cumsum_fwd_s'] / res['splat_fast_fwd_s']:.1f}x | "
          f"{res['splat_cumsum_fwdbwd_s'] / res['splat_fast_fwdbwd_s']:.1f}x |")

    # ---- full inference latency (batch 1, N cameras)
    with torch.inference_mode():
        res["preprocess_s"] = timeit(lambda: augment_images(src_images, cfg.image_size), args.repeats)
        res["infer_index_s"], res["infer_cumsum_s"] = timeit_pair(
            lambda: model(images, K, dist, T, post_rot, post_tran),
            lambda: model(images, K, dist, T, post_rot, post_tran, splat_method="cumsum"), args.repeats)
        fused = model.fused_for_inference()
        res["infer_index_s2"], res["infer_fused_s"] = timeit_pair(
            lambda: model(images, K, dist, T, post_rot, post_tran),
            lambda: fused(images, K, dist, T, post_rot, post_tran), args.repeats)
        res["infer_cam_encoder_s"] = timeit(lambda: model.encode_images(images), args.repeats)
        bev_in = torch.randn(1, model.bev_in_channels, cfg.grid_size, cfg.grid_size)
        res["infer_bev_heads_s"] = timeit(lambda: model.heads(model.bev(bev_in)), args.repeats)
    print(f"inference, batch 1, {N} cameras {tuple(src_size)} -> {cfg.image_size}:")
    print("| stage | ms |")
    print("|---|---|")
    print(f"| resize/crop of the {N} source images (augment_images, eval) | {res['preprocess_s'] * 1e3:.0f} |")
    print(f"| camera encoder ({N} images) | {res['infer_cam_encoder_s'] * 1e3:.0f} |")
    print(f"| BEV net + heads | {res['infer_bev_heads_s'] * 1e3:.0f} |")
    print(f"| **encoder forward, indexed splat (cached index)** | **{res['infer_index_s'] * 1e3:.0f}** |")
    print(f"| encoder forward, cumsum splat | {res['infer_cumsum_s'] * 1e3:.0f} |")
    print(f"| encoder forward, indexed splat, second run (pair of the next row) | {res['infer_index_s2'] * 1e3:.0f} |")
    print(f"| encoder forward, indexed splat, BN folded (`fused_for_inference()`) | {res['infer_fused_s'] * 1e3:.0f} |")

    if args.train:
        model.train()
        opt = torch.optim.SGD(model.parameters(), lr=1e-6)

        def step():
            opt.zero_grad(set_to_none=True)
            out = model(images, K, dist, T, post_rot, post_tran)
            (out["height_terrain"].square().mean() + out["height_geom"].square().mean()).backward()
            opt.step()

        res["train_step_s"] = timeit(step, max(2, args.repeats // 2))
        print(f"training forward+backward+SGD step, batch 1 ({N} cameras): {res['train_step_s'] * 1e3:.0f} ms "
              f"= {1.0 / res['train_step_s']:.2f} samples/s")
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2))
    return res


if __name__ == "__main__":
    main()

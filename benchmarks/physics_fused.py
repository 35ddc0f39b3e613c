"""Fused rollout vs the eager engine vs the straightforward baseline, side by side in ONE process.

Setup as ``benchmarks/physics.py`` (the issue's): B = 64 worlds, marv (192 points), T = 500 steps of
0.01 s, 128 x 128 map with bumps and random friction, smooth random (v, ω) controls; loss = final xy +
mean z; gradients w.r.t. height, friction and controls. Rows:

  baseline   benchmarks/baseline_engine.py (one op at a time, grid_sample), forward + backward
  engine     monoforce.simulate(method="euler", backend="torch"): the torch engine, eager, fwd + bwd
  kernel     monoforce.simulate(method="euler"): the default, the C rollout kernel, fwd + bwd
  fused      monoforce.physics.fused.simulate_fused(compile=True), forward + backward
             (cold compile measured first on a 3-step rollout of the same batch: not in the row)
  fused_eager simulate_fused(compile=False) (only with --fused-eager; slow: functorch eager overhead)

Cases run one after another, ``--repeat`` times each, in the order baseline, engine, fused (then the
next repeat), so load drift on a shared machine hits all of them; the best of the repeats is printed.

    .venv/bin/python benchmarks/physics_fused.py --threads 1 --T 100
    OMP_NUM_THREADS=2 .venv/bin/python benchmarks/physics_fused.py --threads 2       # the issue's T = 500
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--B", type=int, default=64)
    ap.add_argument("--T", type=int, default=500)
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--cases", default="baseline,engine,fused,kernel")
    ap.add_argument("--fused-eager", action="store_true", help="also time simulate_fused(compile=False)")
    a = ap.parse_args()

    import torch

    torch.set_num_threads(a.threads)
    import monoforce as mf
    from monoforce.physics.fused import simulate_fused
    from baseline_engine import baseline_simulate
    from physics import loss_of, setup

    robot, height, friction, ctrl, state = setup(a.B, a.T)

    def run(case):
        h = height.clone().requires_grad_(True)
        fr = friction.clone().requires_grad_(True)
        c = ctrl.clone().requires_grad_(True)
        t0 = time.perf_counter()
        if case == "baseline":
            xc0 = state.x + (state.R @ robot.cog)
            xb, Rb = baseline_simulate(robot.points, robot.point_masses, robot.drive_matrix(), robot.mass, robot.cog,
                                       robot.inertia, h, torch.full_like(h, 3000.0), torch.full_like(h, 50.0), fr,
                                       0.1, c, xc0, state.R)
            x = xb - (Rb @ robot.cog)
        else:
            terr = mf.Terrain(h, friction=fr)
            if case in ("engine", "kernel"):
                x = mf.simulate(robot, terr, c, state=state, backend="torch" if case == "engine" else "kernel").x
            else:
                x = simulate_fused(robot, terr, c, state=state, compile=(case == "fused")).x
        t1 = time.perf_counter()
        loss_of(x).backward()
        t2 = time.perf_counter()
        return dict(fwd=t1 - t0, bwd=t2 - t1, x=x.detach(), gh=h.grad, gf=fr.grad, gc=c.grad)

    cases = a.cases.split(",") + (["fused_eager"] if a.fused_eager else [])
    print(f"B={a.B} T={a.T} threads={a.threads} torch {torch.__version__}", flush=True)
    if "fused" in cases:  # cold (or cache-warm) compile of both step graphs on a 3-step rollout
        h = height.clone().requires_grad_(True)
        t0 = time.perf_counter()
        tr = simulate_fused(robot, mf.Terrain(h, friction=friction), ctrl[:, :3].contiguous(), state=state,
                            compile=True)
        t1 = time.perf_counter()
        loss_of(tr.x).backward()
        print(f"fused compile (3-step warm-up): forward {t1 - t0:.1f} s, backward {time.perf_counter() - t1:.1f} s",
              flush=True)
    best = {}
    for _ in range(a.repeat):
        for case in cases:
            r = run(case)
            tot = r["fwd"] + r["bwd"]
            print(f"  {case:11s} fwd {r['fwd']:7.3f} s  bwd {r['bwd']:7.3f} s  total {tot:7.3f} s", flush=True)
            if case not in best or tot < best[case]["fwd"] + best[case]["bwd"]:
                best[case] = r
    print("best of repeats:")
    for case, r in best.items():
        tot = r["fwd"] + r["bwd"]
        print(f"{case:11s} fwd {r['fwd']:7.3f} s  bwd {r['bwd']:7.3f} s  total {tot:7.3f} s  "
              f"{a.B * a.T / tot:9.0f} rollout-steps/s")

    def tot(c):
        return best[c]["fwd"] + best[c]["bwd"]

    for ref in ("baseline", "engine"):
        for c in ("engine", "fused", "fused_eager", "kernel"):
            if ref in best and c in best and c != ref:
                print(f"speed-up {c} vs {ref}: fwd {best[ref]['fwd'] / best[c]['fwd']:.2f}x  "
                      f"bwd {best[ref]['bwd'] / best[c]['bwd']:.2f}x  total {tot(ref) / tot(c):.2f}x")

    def rel(a_, b_):
        return float((a_ - b_).abs().max() / b_.abs().max().clamp_min(1e-30))

    def cos(a_, b_):
        a_, b_ = a_.flatten().double(), b_.flatten().double()
        return float(a_ @ b_ / (a_.norm() * b_.norm() + 1e-30))

    for c in ("fused", "fused_eager", "kernel"):
        if c in best and "engine" in best:
            e, f = best["engine"], best[c]
            print(f"{c} vs engine: max |x| diff {float((f['x'] - e['x']).abs().max()):.3g} m; max rel. grad diff "
                  f"height {rel(f['gh'], e['gh']):.3g}, friction {rel(f['gf'], e['gf']):.3g}, "
                  f"controls {rel(f['gc'], e['gc']):.3g}")
    if "baseline" in best:
        for c in ("engine", "fused"):
            if c in best:
                f, b = best[c], best["baseline"]
                print(f"{c} vs baseline: max |x| diff {float((f['x'] - b['x']).abs().max()):.3g} m; "
                      f"height-gradient cosine {cos(f['gh'], b['gh']):.3f} (baseline slopes differ by design)")


if __name__ == "__main__":
    main()

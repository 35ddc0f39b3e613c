"""Physics engine benchmark (not a test).

Cases (each in its own subprocess, so peak RSS is per case):
  base_fb      straightforward eager engine (benchmarks/baseline_engine.py), forward + backward
  euler_fw     monoforce.simulate (default backend: the C rollout kernel), no grad
  euler_fb     monoforce.simulate (kernel), forward + backward
  plan_fw      1,024 rollouts x 3 s on one map, no grad (kernel)
  engine_fw    simulate(backend="torch"), the torch engine, no grad   (eager | --compile)
  engine_fb    simulate(backend="torch"), forward + backward          (eager | --compile)
  engine_plan  1,024 x 3 s with backend="torch"                       (eager | --compile)
  adjoint_fb   monoforce.simulate(method="adjoint"), forward + backward
  kernel_build first-use build of the kernel into an empty cache folder (C compile + load)
  accuracy     euler vs adjoint vs baseline: final-position and map-gradient agreement

Setup (the issue's): B = 64 worlds, marv (192 points), T = 500 steps of 0.01 s, 128 x 128 map at
0.1 m with bumps, smooth random (v, ω) controls; loss = final xy + mean z; gradient w.r.t. height,
friction and controls.

Run quietly (nothing else on the machine), 2 threads:
    OMP_NUM_THREADS=2 .venv/bin/python benchmarks/physics.py --threads 2
Add ``--compile`` for the torch.compile rows (cold compile time is reported separately; Inductor's
cache makes a second run warm). ``--quick`` shrinks T for a smoke run.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent


def setup(B, T, seed=0):
    import torch

    import monoforce as mf
    from monoforce.geometry import GridSpec
    from monoforce.physics import place_on_terrain

    g = torch.Generator().manual_seed(seed)
    robot = mf.Robot.preset("marv")
    X, Y = GridSpec(0.1, 128).meshgrid()
    phase = torch.rand(B, 1, 1, generator=g) * 6.28
    height = 0.06 * torch.sin(1.3 * X + phase) * torch.cos(1.1 * Y) + 0.03 * torch.sin(0.5 * X * Y)
    friction = 0.6 + 0.2 * torch.rand(B, 128, 128, generator=g)
    # smooth random controls: v in [0.3, 1.0] m/s, ω in [-0.5, 0.5] rad/s
    knots = torch.rand(B, 6, 2, generator=g)
    ctrl = torch.nn.functional.interpolate(knots.transpose(1, 2), size=T, mode="linear", align_corners=True).transpose(1, 2)
    ctrl = ctrl * torch.tensor([0.7, 1.0]) + torch.tensor([0.3, -0.5])
    state = place_on_terrain(robot, mf.Terrain(height))
    return robot, height, friction, ctrl.contiguous(), state


def loss_of(x):
    return x[:, -1, :2].sum() + x[..., 2].mean()


def run_case(case, B, T, compile_, threads):
    import torch

    torch.set_num_threads(threads)
    import monoforce as mf

    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    out = {"case": case, "B": B, "T": T, "compile": compile_, "threads": threads}
    backend = "torch" if case.startswith("engine_") else "auto"
    case = {"engine_fw": "euler_fw", "engine_fb": "euler_fb", "engine_plan": "plan_fw"}.get(case, case)
    out["backend"] = backend
    if case == "kernel_build":
        import tempfile

        with tempfile.TemporaryDirectory() as tmp:
            os.environ["MONOFORCE_CACHE"] = tmp
            from monoforce.physics import kernel

            t0 = time.perf_counter()
            ok = kernel.available()
            out.update(forward_s=time.perf_counter() - t0, available=ok, B=0, T=0)
    elif case == "plan_fw":
        robot, height, friction, ctrl, state = setup(1, T)
        K = 1024
        g = torch.Generator().manual_seed(1)
        c = (torch.rand(1, K, T, 2, generator=g) * torch.tensor([1.0, 1.0]) + torch.tensor([0.0, -0.5]))
        terr = mf.Terrain(height[:1], friction=friction[:1])
        with torch.no_grad():
            if compile_:
                t0 = time.perf_counter()
                mf.simulate(robot, terr, c[:, :, :2], state=state, compile=True, backend=backend)
                out["compile_s"] = time.perf_counter() - t0
            t0 = time.perf_counter()
            tr = mf.simulate(robot, terr, c, state=state, compile=compile_, backend=backend)
            out["forward_s"] = time.perf_counter() - t0
        out["rollouts"] = K
        out["finite"] = bool(torch.isfinite(tr.x).all())
    elif case == "base_fb":
        sys.path.insert(0, str(HERE))
        from baseline_engine import baseline_simulate

        robot, height, friction, ctrl, state = setup(B, T)
        h = height.clone().requires_grad_(True)
        fr = friction.clone().requires_grad_(True)
        c = ctrl.clone().requires_grad_(True)
        xc0 = state.x + (state.R @ robot.cog)
        t0 = time.perf_counter()
        xb, Rb = baseline_simulate(robot.points, robot.point_masses, robot.drive_matrix(), robot.mass, robot.cog,
                                   robot.inertia, h, torch.full_like(h, 3000.0), torch.full_like(h, 50.0), fr, 0.1, c,
                                   xc0, state.R)
        xb = xb - (Rb @ robot.cog)
        t1 = time.perf_counter()
        loss_of(xb).backward()
        t2 = time.perf_counter()
        out.update(forward_s=t1 - t0, backward_s=t2 - t1, final_x=xb[:, -1].detach().tolist(),
                   grad_h=h.grad.flatten()[::97].tolist())
    elif case in ("euler_fw", "euler_fb", "adjoint_fb"):
        robot, height, friction, ctrl, state = setup(B, T)
        method = "adjoint" if case == "adjoint_fb" else "euler"
        grad = case != "euler_fw"
        h = height.clone().requires_grad_(grad)
        fr = friction.clone().requires_grad_(grad)
        c = ctrl.clone().requires_grad_(grad)
        if compile_:
            t0 = time.perf_counter()
            with torch.set_grad_enabled(grad):
                tr = mf.simulate(robot, mf.Terrain(h, friction=fr), c[:, :3], state=state, compile=True,
                                 backend=backend)
                if grad:
                    loss_of(tr.x).backward()
            out["compile_s"] = time.perf_counter() - t0
            for t in (h, fr, c):
                t.grad = None
        with torch.set_grad_enabled(grad):
            t0 = time.perf_counter()
            tr = mf.simulate(robot, mf.Terrain(h, friction=fr), c, state=state, method=method, compile=compile_,
                             backend=backend if method == "euler" else "auto")
            t1 = time.perf_counter()
            if grad:
                loss_of(tr.x).backward()
            t2 = time.perf_counter()
        out.update(forward_s=t1 - t0, backward_s=(t2 - t1) if grad else 0.0, final_x=tr.x[:, -1].detach().tolist())
        if grad:
            out["grad_h"] = h.grad.flatten()[::97].tolist()
    out["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    out["rss_after_import_mb"] = rss0 / 1024
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--B", type=int, default=64)
    ap.add_argument("--T", type=int, default=500)
    ap.add_argument("--plan-T", type=int, default=300)
    ap.add_argument("--compile", action="store_true", help="also run the torch.compile variants")
    ap.add_argument("--quick", action="store_true", help="T = 50 smoke run")
    ap.add_argument("--cases", default="base_fb,euler_fw,euler_fb,plan_fw,engine_fb,engine_plan,adjoint_fb,kernel_build")
    ap.add_argument("--json", default=None, help="write all results to this file")
    ap.add_argument("--repeat", type=int, default=3, help="fresh-process runs per case; the best is reported")
    ap.add_argument("--case", default=None, help=argparse.SUPPRESS)  # internal: run one case in this process
    ap.add_argument("--case-compile", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.quick:
        a.T, a.plan_T = 50, 30
    if a.case:
        T = a.plan_T if a.case in ("plan_fw", "engine_plan") else a.T
        print(json.dumps(run_case(a.case, a.B, T, a.case_compile, a.threads)))
        return
    runs = []
    for case in a.cases.split(","):
        for comp in ([False, True] if (a.compile and case.startswith("engine_")) else [False]):
            cmd = [sys.executable, __file__, "--case", case, "--threads", str(a.threads), "--B", str(a.B),
                   "--T", str(a.T), "--plan-T", str(a.plan_T)] + (["--case-compile"] if comp else [])
            env = dict(os.environ, OMP_NUM_THREADS=str(a.threads))
            tries = []
            for _ in range(1 if case in ("adjoint_fb", "kernel_build") else a.repeat):
                t0 = time.perf_counter()
                p = subprocess.run(cmd, capture_output=True, text=True, env=env)
                if p.returncode != 0:
                    print(f"{case} compile={comp} FAILED:\n{p.stderr[-2000:]}", file=sys.stderr)
                    break
                r = json.loads(p.stdout.strip().splitlines()[-1])
                r["wall_s"] = time.perf_counter() - t0
                tries.append(r)
            if not tries:
                continue
            # the best of the fresh-process runs (a shared machine only ever adds time)
            r = min(tries, key=lambda x: x["forward_s"] + x.get("backward_s", 0.0))
            r["all_totals_s"] = [x["forward_s"] + x.get("backward_s", 0.0) for x in tries]
            r["case"] = case
            runs.append(r)
            tot = r["forward_s"] + r.get("backward_s", 0.0)
            if case == "kernel_build":
                print(f"kernel_build  {tot:.2f} s (compile + load into an empty cache; available={r['available']})")
                continue
            steps = r["rollouts"] * r["T"] if "rollouts" in r else r["B"] * r["T"]
            print(f"{case:11s} compile={str(comp):5s} fwd {r['forward_s']:7.3f} s  bwd {r.get('backward_s', 0):7.3f} s  "
                  f"total {tot:7.3f} s  {steps / tot:10.0f} rollout-steps/s  peak RSS {r['peak_rss_mb']:7.0f} MB"
                  f"  (best of {len(tries)})"
                  + (f"  (cold compile {r['compile_s']:.1f} s)" if "compile_s" in r else ""), flush=True)
    by = {(r["case"], r["compile"]): r for r in runs}
    import math

    def tot(r):
        return r["forward_s"] + r.get("backward_s", 0.0)

    base = by.get(("base_fb", False))
    for key in [("euler_fb", False), ("engine_fb", False), ("engine_fb", True), ("adjoint_fb", False)]:
        if base and key in by:
            print(f"speed-up fwd+bwd {key[0]} compile={key[1]} vs baseline: {tot(base) / tot(by[key]):.2f}x")
    for key in [("engine_plan", False), ("engine_plan", True)]:
        if ("plan_fw", False) in by and key in by:
            print(f"1,024 x {by[key]['T']} steps forward: kernel {tot(by[('plan_fw', False)]):.3f} s, "
                  f"torch engine compile={key[1]} {tot(by[key]):.3f} s")
    if ("euler_fb", False) in by and ("adjoint_fb", False) in by:
        e, ad = by[("euler_fb", False)], by[("adjoint_fb", False)]
        import numpy as np

        dx = np.abs(np.array(e["final_x"]) - np.array(ad["final_x"])).max()
        ge, ga = np.array(e["grad_h"]), np.array(ad["grad_h"])
        cos = float(ge @ ga / (np.linalg.norm(ge) * np.linalg.norm(ga) + 1e-30))
        print(f"euler vs adjoint: max final-position difference {dx:.4f} m, map-gradient cosine {cos:.4f}, "
              f"time ratio adjoint/euler {tot(ad) / tot(e):.2f}, peak RSS {e['peak_rss_mb']:.0f} vs {ad['peak_rss_mb']:.0f} MB")
    if base and ("euler_fb", False) in by:
        import numpy as np

        e = by[("euler_fb", False)]
        dx = np.abs(np.array(e["final_x"]) - np.array(base["final_x"])).max()
        ge, gb = np.array(e["grad_h"]), np.array(base["grad_h"])
        cos = float(ge @ gb / (np.linalg.norm(ge) * np.linalg.norm(gb) + 1e-30))
        print(f"monoforce vs baseline: max final-position difference {dx:.4f} m, map-gradient cosine {cos:.4f}")
    if a.json:
        Path(a.json).write_text(json.dumps(runs, indent=1))


if __name__ == "__main__":
    main()

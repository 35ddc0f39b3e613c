"""Planning/control benchmark: MPPI, gradient, MPPI+gradient and a straight-line baseline reaching goals.

Each episode: a scene (built-in obstacles/vegetation, or cut from ``monoforce.world.make_world``),
start and goal ~7 m apart. Controllers plan on a *planning model* (a 32-point TRADR on the support
terrain, or on the visible height for the "geometric" variant) and their first knots are executed
on the *true* simulation (the full 188-point TRADR on the support terrain with the vegetation
forces the planner does not model). Receding horizon: replan every ``--execute`` knots (0.25 s each).

Reported per controller and scene group: success rate (goal within 0.4 m before --max-time s,
without flipping), mean time to goal of the successes, median and p90 planning-cycle latency.

    .venv/bin/python benchmarks/plan.py --quick            # a few minutes on 2 shared cores
    .venv/bin/python benchmarks/plan.py --latency-only     # K = 1,024 x 3 s planning-cycle latency
"""
from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time

import torch


def build_controllers(model, field, args):
    from monoforce.plan import (GradientConfig, GradientController, MPPIConfig, MPPIController,
                                MPPIGradientController, StraightLineController)

    mcfg = lambda: MPPIConfig(num_samples=args.samples, horizon=args.horizon, seed=args.seed)  # noqa: E731
    return {
        "straight": StraightLineController(horizon=args.horizon),
        "mppi": MPPIController(model, mcfg(), cost_to_go=field),
        "gradient": GradientController(model, GradientConfig(iterations=args.grad_iters, lr=0.1), horizon=args.horizon,
                                       first_iterations=2 * args.grad_iters, cost_to_go=field),
        "mppi+grad": MPPIGradientController(model, mcfg(), GradientConfig(iterations=max(1, args.grad_iters // 2), lr=0.05),
                                            cost_to_go=field),
    }


def scenes(args):
    from monoforce.plan import make_scene, scene_from_world

    out = []
    for name in args.scenes:
        if name.startswith("world-"):
            kind = name.split("-", 1)[1]
            for s in range(args.trials):
                out.append((name, scene_from_world(kind, seed=args.seed + s, size=args.size, difficulty=0.6)))
        else:
            for s in range(args.trials):
                sc = make_scene(name, size=args.size, seed=args.seed + s)
                # vary the start laterally between trials
                y0 = (-0.6, 0.0, 0.6)[s % 3] if args.trials > 1 else 0.0
                sc.start = (sc.start[0], y0, sc.start[2])
                out.append((name, sc))
    return out


def run(args):
    from monoforce.physics import Robot
    from monoforce.plan import PhysicsModel, reduced_robot, run_closed_loop
    from monoforce.plan.field import distance_field, geometric_cell_cost

    full = Robot.preset("tradr")
    plan_robot = reduced_robot(full, args.points)
    rows = []
    for group, sc in scenes(args):
        variants = [("support", sc.terrain)]
        if bool(sc.vegetation.any()) and args.geometric:
            variants.append(("visible", sc.visible_terrain()))
        true_model = PhysicsModel(full, sc.terrain, external_force=sc.external_force(full))
        start = true_model.states_at(torch.tensor([sc.start[:2]]), torch.tensor([sc.start[2]]))
        for vname, pterrain in variants:
            model = PhysicsModel(plan_robot, pterrain, sim_dt=true_model.sim_dt)
            cost, bad = geometric_cell_cost(pterrain.height[0], pterrain.grid)
            field = distance_field(sc.goal, pterrain.grid, cost, bad)
            for cname, ctrl in build_controllers(model, field, args).items():
                if cname not in args.controllers or (vname == "visible" and cname != "mppi"):
                    continue
                t0 = time.perf_counter()
                res = run_closed_loop(ctrl, true_model, sc.goal, start, max_time=args.max_time,
                                      execute_knots=args.execute, goal_tolerance=0.4)
                row = {
                    "scene": group, "instance": sc.name, "map": vname, "controller": cname,
                    "success": bool(res.reached and not res.flipped), "time_to_goal": res.time_to_goal,
                    "flipped": res.flipped, "final_distance": res.final_distance,
                    "max_roll_deg": math.degrees(res.max_roll), "max_pitch_deg": math.degrees(res.max_pitch),
                    "latencies": res.latencies, "wall_s": time.perf_counter() - t0,
                }
                rows.append(row)
                print(f"{group:18s} {vname:8s} {cname:10s} success={row['success']!s:5s} "
                      f"t={res.time_to_goal:5.1f}s d={res.final_distance:4.2f}m flip={res.flipped!s:5s} "
                      f"roll/pitch={row['max_roll_deg']:4.1f}/{row['max_pitch_deg']:4.1f} "
                      f"lat={statistics.median(res.latencies) if res.latencies else 0:.3f}s wall={row['wall_s']:.0f}s",
                      flush=True)
    return rows


def summarize(rows):
    table = {}
    for r in rows:
        key = (r["scene"], r["map"], r["controller"])
        table.setdefault(key, []).append(r)
    lines = ["| scene | planning map | controller | success | time to goal [s] | max roll/pitch [deg] | cycle latency median / p90 [s] |",
             "|---|---|---|---|---|---|---|"]
    for (scene, m, c), rs in table.items():
        succ = [r for r in rs if r["success"]]
        ttg = statistics.mean(r["time_to_goal"] for r in succ) if succ else float("nan")
        lat = sorted(l for r in rs for l in r["latencies"])
        med = statistics.median(lat) if lat else float("nan")
        p90 = lat[min(len(lat) - 1, int(0.9 * len(lat)))] if lat else float("nan")
        rp = max(max(r["max_roll_deg"], r["max_pitch_deg"]) for r in rs)
        lines.append(f"| {scene} | {m} | {c} | {len(succ)}/{len(rs)} | {ttg:.1f} | {rp:.0f} | {med:.3f} / {p90:.3f} |")
    return "\n".join(lines)


def latency(args):
    """Planning-cycle latency of MPPI with K samples over a horizon (no closed loop)."""
    from monoforce.physics import Robot
    from monoforce.plan import MPPI, MPPIConfig, PhysicsModel, make_scene, reduced_robot

    sc = make_scene("rocks", size=args.size)
    out = []
    for pts, Ks in ((args.points, args.latency_samples), (0, args.latency_samples[:1])):
        rob = Robot.preset("tradr")
        rob = reduced_robot(rob, pts) if pts else rob
        model = PhysicsModel(rob, sc.terrain)
        st = model.states_at(torch.tensor([sc.start[:2]]), torch.tensor([sc.start[2]]))
        for K in Ks:
            mppi = MPPI(model, MPPIConfig(num_samples=K, horizon=3.0))
            t0 = time.perf_counter()
            mppi.plan(st, sc.goal)
            el = time.perf_counter() - t0
            steps = K * int(round(3.0 / model.sim_dt))
            out.append({"points": rob.num_points, "K": K, "horizon_s": 3.0, "sim_dt": model.sim_dt, "latency_s": el,
                        "rollout_steps_per_s": steps / el, "threads": torch.get_num_threads()})
            print(out[-1], flush=True)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", nargs="+", default=["rocks", "wall_gap", "vegetation", "world-rigid", "world-vegetation"])
    ap.add_argument("--controllers", nargs="+", default=["straight", "mppi", "gradient", "mppi+grad"])
    ap.add_argument("--trials", type=int, default=2)
    ap.add_argument("--samples", type=int, default=128)
    ap.add_argument("--horizon", type=float, default=2.5)
    ap.add_argument("--grad-iters", type=int, default=3)
    ap.add_argument("--points", type=int, default=32)
    ap.add_argument("--size", type=int, default=96)
    ap.add_argument("--execute", type=int, default=2)
    ap.add_argument("--max-time", type=float, default=20.0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--geometric", action="store_true", help="also run MPPI planning on the visible height in vegetation scenes")
    ap.add_argument("--quick", action="store_true", help="1 trial, fewer controllers on world scenes")
    ap.add_argument("--latency-only", action="store_true")
    ap.add_argument("--latency-samples", nargs="+", type=int, default=[128, 1024])
    ap.add_argument("--json", default=None, help="write raw results here")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    if args.quick:
        args.trials = 1
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}", flush=True)
    result = {}
    if args.latency_only:
        result["latency"] = latency(args)
    else:
        rows = run(args)
        result["rows"] = rows
        print(summarize(rows))
    if args.json:
        from monoforce.utils.io import atomic_write_text

        atomic_write_text(args.json, json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

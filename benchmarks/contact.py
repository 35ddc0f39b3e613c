"""Contact at obstacles: the wall/step grid of issue 11 and the per-robot climbing table (not a test).

Grid (648 cases): presets marv / tradr / husky x obstacles 0.3 / 0.5 / 1.0 m high, one, two or three
cells (0.1 m) thick or a full step x start speed 0.5 / 1 / 2 m/s x stiffness 1000 / 3000 / 5000 s^-2 x
damping 20 / 50 s^-1, friction 0.8, dt = 0.01 s, substeps="auto". Each robot starts at the commanded speed
on flat ground, its front 0.2 m before the obstacle's foot, and drives at that speed for 3 s.
Outcome per case (first that applies):

* thrown   non-finite, or the CoG rose above the obstacle top + 1 m, or faster than 2 x command + 1 m/s;
* through  ended beyond the obstacle (CoG past its far foot; a step: past its edge) without its CoG
           having risen by half the obstacle height while over it (it went through, not over);
* climbed  ended beyond the obstacle, having gone over it;
* stopped  did not get past it.

Energy: mechanical energy E = 1/2 M |v_c|^2 + 1/2 w^T R J R^T w + M g z_c. Driving, E may grow by the
tracks' work (climbing a step legitimately raises it by M g h); the largest (E_max - E_0) / K_0 (K_0 the
starting kinetic energy) is printed. The same cases coasting (zero controls, friction 0) measure the
contact alone: a passive contact gains nothing beyond the elastic energy stored at the start (U_s,
static sinkage) and the integrator's O(dt) share, so the largest (E_max - E_0 - U_s) / K_0 is printed.

Climbing table (``--climb``): full steps 0.05 ... 0.6 m every 0.05 m, 1 m/s from rest 1 m before the
step, 6 s; the highest step each configuration climbs (on top: base past the edge and raised by the step
height +- 0.1 m), next to the height expected from the robot's geometry.

    OMP_NUM_THREADS=2 .venv/bin/python benchmarks/contact.py              # grid + climbing table
    OMP_NUM_THREADS=2 .venv/bin/python benchmarks/contact.py --compare 29e3b0b   # also an older revision
    OMP_NUM_THREADS=2 .venv/bin/python benchmarks/contact.py --rev 9ba6622 --compare 29e3b0b  # two commits
    OMP_NUM_THREADS=2 .venv/bin/python benchmarks/contact.py --climb-res 0.1,0.025 \
        --sim interpolation=cliff --sim interpolation=cliff,friction_model=stick   # simulate options beside

``--compare REV`` checks REV out into a temporary ``git worktree``, runs this same script there (with
``PYTHONPATH=<worktree>/src``, so that revision's monoforce and kernel) and prints both side by side; the
worktree is removed afterwards. Only the public API is used, so any revision with ``substeps="auto"``
runs it.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve()
REPO = HERE.parent.parent

PRESETS = ("marv", "tradr", "husky")
HEIGHTS = (0.3, 0.5, 1.0)
SHAPES = (1, 2, 3, None)  # cells thick; None = a full step
SPEEDS = (0.5, 1.0, 2.0)
STIFFNESS = (1000.0, 3000.0, 5000.0)
DAMPING = (20.0, 50.0)  # s^-1: the low end of PROPERTY_RANGES["damping"] and the default
RES, SIZE = 0.1, 64
FRICTION = 0.8
GAP = 0.2  # m between the robot's front point and the obstacle's foot at the start
T_GRID = 300

CLIMB_HEIGHTS = tuple(round(0.05 * i, 2) for i in range(1, 13))
# name, preset, flippers (fl, fr, rl, rr rad; positive raises the tip), expected climb height m, why
CLIMB_CONFIGS = (
    ("husky", "husky", None, "~0.165", "wheel radius 0.165 m (ground clearance 0.155 m)"),
    ("tradr", "tradr", None, "0.12-0.24", "front arc: axle 0.12 m, arc top 0.24 m above ground"),
    ("marv flippers flat", "marv", (0.0, 0.0, 0.0, 0.0), "0.13-0.18", "flipper tip top 0.13 m, joint arc top 0.18 m"),
    ("marv flippers lowered -0.3", "marv", (-0.3, -0.3, -0.3, -0.3), "<= 0.18", "tips pressed down, front arc 0.18 m"),
    ("marv front raised +0.5", "marv", (0.5, 0.5, 0.0, 0.0), "~0.26", "flipper tip top 0.09 + 0.28 sin 0.5 + 0.04 m"),
    ("marv front raised +0.8", "marv", (0.8, 0.8, 0.0, 0.0), "~0.3", "flipper tip top 0.09 + 0.28 sin 0.8 + 0.04 = 0.33 m"),
)


# ----------------------------------------------------------------------------- physics helpers
def obstacle(torch, height, cells, size=SIZE, res=RES):
    from monoforce.geometry import GridSpec

    X, _ = GridSpec(res, size).meshgrid()
    inside = X > 0.0 if cells is None else (X > 0.0) & (X < cells * res)
    return torch.where(inside, height, 0.0)


def energy(torch, robot, x, R, v, w):
    from monoforce.physics import GRAVITY

    M = float(robot.mass)
    rc = (R @ robot.cog.to(x.dtype).unsqueeze(-1)).squeeze(-1)
    vc = v + torch.linalg.cross(w, rc, dim=-1)
    Jw = (R @ robot.inertia.to(x.dtype) @ R.transpose(-1, -2) @ w.unsqueeze(-1)).squeeze(-1)
    return 0.5 * M * (vc * vc).sum(-1) + 0.5 * (w * Jw).sum(-1) + M * GRAVITY * (x[..., 2] + rc[..., 2]), rc


def settle_options(sim):
    """The simulate options that initial_state takes too (the surface and the friction law)."""
    return {k: v for k, v in (sim or {}).items() if k in ("interpolation", "friction_model")}


def start_state(torch, robot, terrain, speed, gap, sim=None):
    from monoforce.physics import State, initial_state

    x0 = -0.5 * RES - gap - float(robot.points[:, 0].max())
    st = initial_state(robot, terrain, x=x0, **settle_options(sim))
    v = torch.zeros_like(st.x)
    v[:, 0] = speed
    return State(st.x, st.R, v, torch.zeros_like(st.x))


def run_grid(quick=False, sim=None):
    import torch

    import monoforce as mf

    torch.manual_seed(0)
    cases = []
    t0 = time.perf_counter()
    presets = PRESETS[:1] if quick else PRESETS
    for name in presets:
        robot = mf.Robot.preset(name)
        M = float(robot.mass)
        for k in STIFFNESS:
            for d in DAMPING:
                for H in HEIGHTS:
                    shapes = [(c, v) for c in SHAPES for v in SPEEDS]
                    h = torch.stack([obstacle(torch, H, c) for c, _ in shapes])
                    speed = torch.tensor([v for _, v in shapes])
                    terrain = mf.Terrain(h, stiffness=k, damping=d, friction=FRICTION)
                    st = start_state(torch, robot, terrain, speed, GAP, sim)
                    ctrl = torch.zeros(len(shapes), T_GRID, 2)
                    ctrl[..., 0] = speed[:, None]
                    tr = mf.simulate(robot, terrain, ctrl, state=st, substeps="auto", **(sim or {}))
                    E0, _ = energy(torch, robot, st.x, st.R, st.v, st.omega)
                    E, rc = energy(torch, robot, tr.x, tr.R, tr.v, tr.omega)
                    # coasting, friction 0: the contact alone
                    coast_terr = mf.Terrain(h, stiffness=k, damping=d, friction=0.0)
                    cst = start_state(torch, robot, coast_terr, speed, 0.01, sim)
                    ctr = mf.simulate(robot, coast_terr, torch.zeros_like(ctrl), state=cst, substeps="auto",
                                      **(sim or {}))
                    cE0, _ = energy(torch, robot, cst.x, cst.R, cst.v, cst.omega)
                    cE, _ = energy(torch, robot, ctr.x, ctr.R, ctr.v, ctr.omega)
                    q0 = cst.x.unsqueeze(-2) + robot.points @ cst.R.transpose(-1, -2)
                    Us = 0.5 * k * (robot.point_masses * (-q0[..., 2]).clamp_min(0) ** 2).sum(-1)
                    K0 = 0.5 * M * speed ** 2
                    xc, zc = tr.x[..., 0] + rc[..., 0], tr.x[..., 2] + rc[..., 2]
                    z_start = float(st.x[0, 2] + rc[0, 0, 2])
                    for i, (c, v) in enumerate(shapes):
                        far = (c + 0.5) * RES if c is not None else 0.5 * RES
                        finite = bool(torch.isfinite(tr.x[i]).all())
                        over = (xc[i] > -0.5 * RES) & (xc[i] < far)
                        if c is None:  # a step: on top at the end?
                            rise = float(zc[i, -1] - z_start) if finite else 0.0
                        else:  # a wall: did the CoG rise while over its footprint?
                            rise = float((zc[i][over].max() - z_start)) if finite and bool(over.any()) else 0.0
                        passed = finite and float(xc[i, -1]) > far
                        thrown = (not finite) or float(zc[i].max()) > H + 1.0 or float(tr.v[i].norm(dim=-1).max()) > 2 * v + 1
                        if thrown:
                            outcome = "thrown"
                        elif passed and rise < 0.5 * H:
                            outcome = "through"
                        elif passed:
                            outcome = "climbed"
                        else:
                            outcome = "stopped"
                        cases.append(dict(robot=name, k=k, d=d, height=H, cells=c, speed=v, outcome=outcome,
                                          gain=float((E[i].max() - E0[i]) / K0[i]) if finite else float("inf"),
                                          coast_gain=float((cE[i].max() - cE0[i] - Us[i]) / K0[i])
                                          if bool(torch.isfinite(cE[i]).all()) else float("inf"),
                                          z_max=float(zc[i].max()) if finite else float("inf"),
                                          x_end=float(xc[i, -1]) if finite else float("nan")))
    return dict(cases=cases, seconds=time.perf_counter() - t0)


def run_climb(res=RES, sim=None):
    """The climbing table on maps of ``res`` m cells (6.4 m square): a step is a ramp one cell wide."""
    import torch

    import monoforce as mf
    from monoforce.physics import initial_state

    rows = []
    t0 = time.perf_counter()
    size = int(round(SIZE * RES / res))
    for label, name, fl, expected, why in CLIMB_CONFIGS:
        robot = mf.Robot.preset(name)
        h = torch.stack([obstacle(torch, H, None, size=size, res=res) for H in CLIMB_HEIGHTS])
        terrain = mf.Terrain(h, resolution=res)
        pts = robot.points_at(None if fl is None else torch.tensor(fl))
        st = initial_state(robot, terrain, x=-1.0 - float(pts[:, 0].max()), flippers=fl, **settle_options(sim))
        ctrl = torch.zeros(len(CLIMB_HEIGHTS), 600, 2)
        ctrl[..., 0] = 1.0
        tr = mf.simulate(robot, terrain, ctrl, state=st, flippers=fl, substeps="auto", **(sim or {}))
        x_end, dz = tr.x[:, -1, 0], tr.x[:, -1, 2] - st.x[:, 2]
        climbed = [bool(torch.isfinite(tr.x[i]).all()) and float(x_end[i]) > 0.3 and abs(float(dz[i]) - H) < 0.1
                   for i, H in enumerate(CLIMB_HEIGHTS)]
        best = max([H for H, c in zip(CLIMB_HEIGHTS, climbed) if c], default=0.0)
        rows.append(dict(config=label, expected=expected, why=why, highest=best,
                         climbed=[H for H, c in zip(CLIMB_HEIGHTS, climbed) if c]))
    return dict(rows=rows, seconds=time.perf_counter() - t0, res=res)


# ----------------------------------------------------------------------------- reporting
OUTCOMES = ("stopped", "climbed", "through", "thrown")


def summarize(cases, key=None):
    groups = {}
    for c in cases:
        g = "all" if key is None else key(c)
        groups.setdefault(g, []).append(c)
    out = {}
    for g, cs in groups.items():
        counts = {o: sum(c["outcome"] == o for c in cs) for o in OUTCOMES}
        counts["n"] = len(cs)
        counts["gain"] = max(c["gain"] for c in cs)
        counts["coast_gain"] = max(c["coast_gain"] for c in cs)
        out[g] = counts
    return out


def _fmt(x):
    return "inf" if x == float("inf") else f"{x:.3g}"


def print_grid(results, labels):
    """``results``: list of grid results (one per revision), ``labels`` their names."""
    cols = " | ".join(f"{lab}: stopped / climbed / through / thrown | {lab}: max gain E/K0 driving, coasting"
                      for lab in labels)
    print("| group | " + cols + " |")
    print("|---|" + "---|---|" * len(labels))
    keys = [("all", None), ("robot", lambda c: c["robot"]), ("height m", lambda c: c["height"]),
            ("thickness", lambda c: "step" if c["cells"] is None else f"{c['cells']} cell"),
            ("speed m/s", lambda c: c["speed"]), ("stiffness", lambda c: c["k"]), ("damping", lambda c: c["d"])]
    for title, key in keys:
        sums = [summarize(r["cases"], key) for r in results]
        for g in sums[0]:
            cells = []
            for s in sums:
                row = s.get(g)
                if row is None:
                    cells.append("– | –")
                    continue
                cells.append(f"{row['stopped']} / {row['climbed']} / {row['through']} / {row['thrown']} (of {row['n']}) | "
                             f"{_fmt(row['gain'])}, {_fmt(row['coast_gain'])}")
            name = "all" if title == "all" else f"{title} = {g}"
            print(f"| {name} | " + " | ".join(cells) + " |")


def print_climb(results, labels):
    print("| configuration (1 m/s, full step) | expected from geometry | " +
          " | ".join(f"{lab}: highest climbed (climbed heights)" for lab in labels) + " |")
    print("|---|---|" + "---|" * len(labels))
    for i, row in enumerate(results[0]["rows"]):
        cells = []
        for r in results:
            rr = r["rows"][i]
            cells.append(f"{rr['highest']:.2f} m ({', '.join(f'{h:.2f}' for h in rr['climbed']) or 'none'})")
        print(f"| {row['config']} | {row['expected']} m ({row['why']}) | " + " | ".join(cells) + " |")


def run_here(args, sim=None):
    out = {}
    if not args.no_grid:
        out["grid"] = run_grid(quick=args.quick, sim=sim)
    if args.climb or not args.no_grid:
        out["climb"] = [run_climb(r, sim=sim) for r in args.climb_res]
    return out


def sim_options(text: str) -> dict:
    """``"interpolation=cliff,friction_model=stick"`` -> simulate keyword arguments."""
    try:
        return dict(kv.split("=", 1) for kv in text.split(",") if kv)
    except ValueError:
        raise SystemExit(f"--sim takes KEY=VALUE[,KEY=VALUE...] (simulate options), got {text!r}") from None


def run_revision(rev, args):
    """Run this script on ``rev`` in a temporary git worktree; returns its JSON results."""
    tmp = Path(tempfile.mkdtemp(prefix="monoforce_contact_"))
    wt = tmp / "tree"
    subprocess.run(["git", "-C", str(REPO), "worktree", "add", "--detach", str(wt), rev], check=True,
                   stdout=subprocess.DEVNULL)
    try:
        env = dict(os.environ, PYTHONPATH=str(wt / "src"), MONOFORCE_CACHE=str(tmp / "cache"))
        out_json = tmp / "result.json"
        cmd = [sys.executable, str(HERE), "--json", str(out_json), "--_child"]
        if args.threads:
            cmd += ["--threads", str(args.threads)]
        if args.quick:
            cmd.append("--quick")
        if args.no_grid:
            cmd.append("--no-grid")
        if args.climb:
            cmd.append("--climb")
        cmd += ["--climb-res", ",".join(str(r) for r in args.climb_res)]
        subprocess.run(cmd, check=True, env=env, cwd=str(tmp))
        return json.loads(out_json.read_text())
    finally:
        subprocess.run(["git", "-C", str(REPO), "worktree", "remove", "--force", str(wt)], check=False)
        shutil.rmtree(tmp, ignore_errors=True)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--compare", metavar="REV", action="append", default=[],
                   help="also run this git revision (repeatable) and print it beside the first column")
    p.add_argument("--rev", metavar="REV", help="first column from this git revision instead of the working tree")
    p.add_argument("--climb", action="store_true", help="the climbing table (default: with the grid)")
    p.add_argument("--no-grid", action="store_true", help="skip the 648-case grid")
    p.add_argument("--climb-res", type=lambda t: [float(v) for v in t.split(",")], default=[RES],
                   help="map resolutions m of the climbing table, comma-separated (default 0.1)")
    p.add_argument("--quick", action="store_true", help="one preset only (smoke run)")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    p.add_argument("--sim", action="append", default=[], metavar="KEY=VALUE[,...]",
                   help="also run the working tree with these simulate options (repeatable), e.g. "
                        "interpolation=cliff,friction_model=stick, beside the first column (start states "
                        "settle with its interpolation and friction_model)")
    p.add_argument("--json", help="write the results here")
    p.add_argument("--_child", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    import torch

    if args.threads:
        torch.set_num_threads(args.threads)
    import monoforce

    here = run_revision(args.rev, args) if args.rev and not args._child else run_here(args)
    if args.json:
        Path(args.json).write_text(json.dumps(here))
    if args._child:
        return
    results, labels = [here], [args.rev or "this tree"]
    for rev in args.compare:
        results.append(run_revision(rev, args))
        labels.append(rev)
    for text in args.sim:
        results.append(run_here(args, sim_options(text)))
        labels.append(text)
    where = "git revisions in temporary worktrees" if args.rev else f"{Path(monoforce.__file__).parent}"
    print(f"monoforce from {where}, torch {torch.__version__}, {torch.get_num_threads()} threads")
    if "grid" in here:
        print(f"\nWall/step grid ({len(here['grid']['cases'])} cases; "
              + ", ".join(f"{lab} {r['grid']['seconds']:.1f} s" for lab, r in zip(labels, results)) + ")\n")
        print_grid([r["grid"] for r in results], labels)
    for i, climb in enumerate(here.get("climb", [])):
        print(f"\nClimbing table at {climb['res']} m cells (a step is a {climb['res']} m wide ramp; "
              + ", ".join(f"{lab} {r['climb'][i]['seconds']:.1f} s" for lab, r in zip(labels, results)) + ")\n")
        print_climb([r["climb"][i] for r in results], labels)


if __name__ == "__main__":
    main()

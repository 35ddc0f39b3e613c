"""CPU time of the kernel's two headline cases (not a test), for comparing contact models across revisions.

Process CPU time on one thread is far less sensitive to other load than wall time, so two revisions can
be compared on a busy machine. Run it on each revision (e.g. a ``git worktree`` of the old one on
PYTHONPATH) and compare:

    MONOFORCE_CACHE=kernel_cache_old PYTHONPATH=<old worktree>/src .venv/bin/python benchmarks/contact_speed.py
    .venv/bin/python benchmarks/contact_speed.py

Cases: B = 64 marv rollouts x T = 500 steps forward + backward (physics.py's ``euler_fb`` setup), and
1,024 rollouts x 300 steps forward on one map (``plan_fw``); best of 4. ``--friction-model regularized`` (or
``stick``) times that friction law instead of simulate's default (on revisions that have the option).
"""
import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import monoforce as mf  # noqa: E402
from physics import loss_of, setup  # noqa: E402


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--friction-model", default=None, help="simulate's friction_model (default: its default)")
    args = p.parse_args()
    kw = {} if args.friction_model is None else {"friction_model": args.friction_model}
    torch.set_num_threads(1)
    B, T = 64, 500
    robot, height, friction, ctrl, state = setup(B, T)
    best_fb = best_plan = float("inf")
    g = torch.Generator().manual_seed(1)
    plan_ctrl = torch.rand(1, 1024, 300, 2, generator=g) - torch.tensor([0.0, 0.5])
    plan_map = mf.Terrain(height[:1])
    plan_state = mf.physics.place_on_terrain(robot, plan_map)
    for _ in range(4):
        h, fr, c = (t.clone().requires_grad_() for t in (height, friction, ctrl))
        t0 = time.process_time()
        tr = mf.simulate(robot, mf.Terrain(h, friction=fr), c, state=state, substeps=1, **kw)
        loss_of(tr.x).backward()
        best_fb = min(best_fb, time.process_time() - t0)
        with torch.no_grad():
            t0 = time.process_time()
            mf.simulate(robot, plan_map, plan_ctrl, state=plan_state, substeps=1, **kw)
            best_plan = min(best_plan, time.process_time() - t0)
    print(f"CPU s, 1 thread: fwd+bwd B=64 x T=500 {best_fb:.3f}   1,024 x 300 forward {best_plan:.3f}")


if __name__ == "__main__":
    main()

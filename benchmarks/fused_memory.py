"""Why ``method="fused"`` stays beside the kernel: memory of the torch-only paths (not a test).

One case per process (peak RSS is per process), B = 32 marv rollouts x T = 500 steps, forward + backward,
one thread:

    for k in kernel torch fused; do .venv/bin/python benchmarks/fused_memory.py $k; done
"""
import resource
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
torch.set_num_threads(1)
import monoforce as mf
from monoforce.physics.fused import simulate_fused
from physics import setup, loss_of
kind = sys.argv[1]; B, T = 32, 500
robot, height, friction, ctrl, state = setup(B, T)
h, fr, c = (t.clone().requires_grad_() for t in (height, friction, ctrl))
terr = mf.Terrain(h, friction=fr)
r0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
t0 = time.process_time()
tr = simulate_fused(robot, terr, c, state=state) if kind == "fused" else mf.simulate(robot, terr, c, state=state, backend=kind)
loss_of(tr.x).backward()
print(kind, f"CPU {time.process_time() - t0:.2f} s, peak RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB (before the rollout {r0 / 1024:.0f} MB)")

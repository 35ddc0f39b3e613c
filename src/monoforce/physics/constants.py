"""Constants of the physics model shared by the torch engine, the C rollout kernel and the planner.

The kernel receives them through its argument struct (``kernel.py`` fills ``mf_args`` from here), so each
has exactly one definition.
"""

GRAVITY = 9.81  # m/s^2
SLIP_EPS = 1e-6  # m/s, regularizes |s| at zero slip (keeps the friction direction differentiable)
DEFAULT_SAFETY = 0.6  # fraction of the explicit stability limit that dt may use

# interpolation="cliff" (docs/physics.md, "Cliffs"): a cell whose height changes by more than
# CLIFF_SLOPE_START x res between neighbouring nodes (56 deg over one cell) is an obstacle's face, not a slope;
# its ramp narrows from the whole cell (bilinear) to CLIFF_SLOPE_FULL / CLIFF_FACE_SLOPE of it at a jump of
# CLIFF_SLOPE_FULL x res, and beyond keeps the face at CLIFF_FACE_SLOPE (84 deg) until the bilinear ramp is
# that steep itself
CLIFF_SLOPE_START = 1.5
CLIFF_SLOPE_FULL = 2.5
CLIFF_FACE_SLOPE = 10.0
CLIFF_EDGE_ROUNDING = 0.01  # m: the half-width of the rounded shoulders at a face's foot and top edge
INTERPOLATION = "cliff"  # simulate's default surface: bilinear, with faces at jumps (docs/physics.md, "Cliffs")
FRICTION_MODEL = "stick"  # simulate's default friction law: static friction (docs/physics.md); "regularized" is the paper's

#: Order of the four corners of a cell (node offsets ``(di, dj)``) in every gathered corner table: the
#: bilinear weights ``(1-a)(1-b), a(1-b), (1-a)b, ab`` (``contact.interpolate``) follow it, and so do the
#: C kernel's ``v00, v10, v01, v11``.
CORNERS = ((0, 0), (1, 0), (0, 1), (1, 1))

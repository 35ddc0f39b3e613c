"""Constants of the physics model shared by the torch engine, the C rollout kernel and the planner.

The kernel receives them through its argument struct (``kernel.py`` fills ``mf_args`` from here), so each
has exactly one definition.
"""

GRAVITY = 9.81  # m/s^2
SLIP_EPS = 1e-6  # m/s, regularizes |s| at zero slip (keeps the friction direction differentiable)
DEFAULT_SAFETY = 0.6  # fraction of the explicit stability limit that dt may use

#: Order of the four corners of a cell (node offsets ``(di, dj)``) in every gathered corner table: the
#: bilinear weights ``(1-a)(1-b), a(1-b), (1-a)b, ab`` (``contact.interpolate``) follow it, and so do the
#: C kernel's ``v00, v10, v01, v11``.
CORNERS = ((0, 0), (1, 0), (0, 1), (1, 1))

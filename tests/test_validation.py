"""One validation layer at the public physics API (monoforce.physics.validate).

Each row of CASES is a call a user might make with a bad input, the monoforce error it must raise and a
fragment its message must contain (the argument's name, and what was expected or given). Ranges are
read from PROPERTY_RANGES, never copied, so the table follows any change of the ranges.
"""
import numpy as np
import pytest
import torch

import monoforce as mf
from monoforce.errors import ConfigError, MonoforceError, NonFiniteError, ShapeError
from monoforce.physics import PROPERTY_RANGES, State, max_stable_dt
from monoforce.physics.validate import ROTATION_TOL

ROBOT = mf.Robot.preset("husky")
S = 16
TERR = mf.Terrain.flat(size=S)
CTRL = torch.zeros(1, 5, 2)


def lo(name):
    return float(PROPERTY_RANGES[name][0])


def hi(name):
    return float(PROPERTY_RANGES[name][1])


def H(*shape, **kw):
    return torch.zeros(*(shape or (1, S, S)), **kw)


def sim(**kw):
    args = dict(robot=ROBOT, terrain=TERR, controls=CTRL)
    args.update(kw)
    return mf.simulate(args.pop("robot"), args.pop("terrain"), args.pop("controls"), **args)


def at_rest(R=None, x=((0.0, 0.0, 0.3),)):
    return State.at_rest(torch.tensor(x), R=R)


def meta_state():
    st = at_rest()
    return State(st.x.to("meta"), st.R, st.v, st.omega)


# (id, call, error class, message fragment)
CASES = [
    # --- Terrain: dtype, device, emptiness, types
    ("height float16", lambda: mf.Terrain(H(dtype=torch.float16)), ShapeError, "float16"),
    ("height bfloat16", lambda: mf.Terrain(H(dtype=torch.bfloat16)), ShapeError, "float32 and float64"),
    ("height int", lambda: mf.Terrain(H(dtype=torch.int64)), ShapeError, "floating-point"),
    ("height None", lambda: mf.Terrain(None), ConfigError, "Terrain height must be a tensor"),
    ("height string", lambda: mf.Terrain("flat"), ConfigError, "Terrain height"),
    ("height empty batch", lambda: mf.Terrain(H(0, S, S)), ShapeError, "empty batch"),
    ("height meta", lambda: mf.Terrain(H(device="meta")), ConfigError, "'meta' device"),
    ("stiffness meta", lambda: mf.Terrain(H(), stiffness=torch.full((1, S, S), 1000.0, device="meta")),
     ConfigError, "Terrain stiffness is a tensor on the 'meta' device"),
    ("stiffness string", lambda: mf.Terrain(H(), stiffness="soft"), ConfigError, "Terrain stiffness"),
    ("stiffness None", lambda: mf.Terrain(H(), stiffness=None), ConfigError, "Terrain stiffness"),
    ("friction complex", lambda: mf.Terrain(H(), friction=torch.zeros(1, S, S, dtype=torch.complex64)),
     ShapeError, "real numbers"),
    ("friction wrong shape", lambda: mf.Terrain(H(), friction=torch.zeros(1, 8, 8) + 0.5), ShapeError, "broadcast"),
    # --- Terrain: values
    ("height inf", lambda: mf.Terrain(H().index_put_((torch.tensor([0]),) * 3, torch.tensor(float("inf")))),
     NonFiniteError, "Terrain height"),
    ("damping nan", lambda: mf.Terrain(H(), damping=float("nan")), NonFiniteError, "Terrain damping"),
    ("friction negative", lambda: mf.Terrain(H(), friction=-0.1), ConfigError, "friction must be >= 0"),
    ("resolution inf", lambda: mf.Terrain(H(), resolution=float("inf")), ConfigError, "Terrain resolution"),
    ("resolution nan", lambda: mf.Terrain(H(), resolution=float("nan")), ConfigError, "Terrain resolution"),
    ("resolution 0", lambda: mf.Terrain(H(), resolution=0.0), ConfigError, "> 0"),
    ("resolution string", lambda: mf.Terrain(H(), resolution="0.1"), ConfigError, "Terrain resolution must be"),
    # --- simulate: terrain properties outside PROPERTY_RANGES (a Terrain may hold any map; physics may not)
    ("stiffness 0", lambda: sim(terrain=mf.Terrain(H(), stiffness=0.0)), ConfigError, "PROPERTY_RANGES['stiffness']"),
    ("stiffness below range", lambda: sim(terrain=mf.Terrain(H(), stiffness=0.5 * lo("stiffness"))), ConfigError,
     "terrain stiffness must lie in"),
    ("stiffness above range", lambda: sim(terrain=mf.Terrain(H(), stiffness=2 * hi("stiffness"))), ConfigError,
     f"got {2 * hi('stiffness'):g}"),
    ("damping above range", lambda: sim(terrain=mf.Terrain(H(), damping=hi("damping") + 10)), ConfigError,
     "PROPERTY_RANGES['damping']"),
    ("friction 100", lambda: sim(terrain=mf.Terrain(H(), friction=100.0)), ConfigError, "PROPERTY_RANGES['friction']"),
    ("friction 100 kernel", lambda: sim(terrain=mf.Terrain(H(), friction=100.0), backend="kernel"), ConfigError,
     "friction"),
    ("friction 100 fused", lambda: sim(terrain=mf.Terrain.flat(size=S, friction=100.0), method="fused"), ConfigError,
     "friction"),
    ("one bad cell", lambda: sim(terrain=mf.Terrain(H(), friction=torch.full((1, S, S), 0.5).index_put_(
        (torch.tensor([0]), torch.tensor([3]), torch.tensor([4])), torch.tensor(60.0)))), ConfigError,
     "first at index [0, 3, 4]"),
    # --- simulate: scalar options
    ("dt None", lambda: sim(dt=None), ConfigError, "dt must be a positive number"),
    ("dt string", lambda: sim(dt="0.01"), ConfigError, "dt must be"),
    ("dt 0", lambda: sim(dt=0.0), ConfigError, "dt must be a positive"),
    ("dt inf", lambda: sim(dt=float("inf")), ConfigError, "dt must be a positive"),
    ("substeps 1.5", lambda: sim(substeps=1.5), ConfigError, "substeps must be a positive int or 'auto', got 1.5"),
    ("substeps many", lambda: sim(substeps="many"), ConfigError, "got 'many'"),
    ("substeps 0", lambda: sim(substeps=0), ConfigError, "substeps"),
    ("substeps True", lambda: sim(substeps=True), ConfigError, "substeps"),
    ("safety 0", lambda: sim(safety=0), ConfigError, "safety must be in (0, 1]"),
    ("safety -1", lambda: sim(safety=-1), ConfigError, "got -1"),
    ("safety 100", lambda: sim(safety=100), ConfigError, "safety must be in (0, 1]"),
    ("safety None", lambda: sim(safety=None), ConfigError, "safety"),
    ("max_stable_dt safety 0", lambda: max_stable_dt(ROBOT, TERR, safety=0), ConfigError, "safety"),
    ("max_stable_dt safety -1", lambda: max_stable_dt(ROBOT, TERR, safety=-1.0), ConfigError, "safety"),
    ("fused safety 100", lambda: sim(method="fused", safety=100), ConfigError, "safety"),
    # --- simulate: arrays
    ("controls string", lambda: sim(controls="forward"), ConfigError, "controls must be a tensor"),
    ("controls None", lambda: sim(controls=None), ConfigError, "controls"),
    ("controls ragged list", lambda: sim(controls=[[[0.0, 0.0]], [[0.0]]]), ConfigError, "controls"),
    ("controls bool", lambda: sim(controls=torch.zeros(1, 5, 2, dtype=torch.bool)), ShapeError, "real numbers"),
    ("controls meta", lambda: sim(controls=CTRL.to("meta")), ConfigError, "controls is a tensor on the 'meta'"),
    ("controls nan", lambda: sim(controls=torch.full((1, 5, 2), float("nan"))), NonFiniteError, "controls"),
    ("flippers string", lambda: sim(robot=mf.Robot.preset("marv"), flippers="up"), ConfigError, "flippers"),
    # --- simulate: state
    ("state R = 2 I", lambda: sim(state=at_rest(R=2 * torch.eye(3)[None])), ShapeError, "state.R must be rotation"),
    ("state R = 0", lambda: sim(state=at_rest(R=torch.zeros(1, 3, 3))), ShapeError, "det R = 0"),
    ("state R reflection", lambda: sim(state=at_rest(R=torch.diag(torch.tensor([1.0, 1.0, -1.0]))[None])),
     ShapeError, "det R = -1"),
    ("state R shape", lambda: sim(state=at_rest(R=torch.eye(2)[None])), ShapeError, "state.R must have shape"),
    ("state x meta", lambda: sim(state=meta_state()), ConfigError, "state.x is a tensor on the 'meta'"),
    ("state x nan", lambda: sim(state=at_rest(x=((0.0, float("nan"), 0.3),))), NonFiniteError, "state.x"),
    ("state not a State", lambda: sim(state={"x": 0}), ConfigError, "state must be a monoforce.physics.State"),
    ("robot not a Robot", lambda: sim(robot="husky"), ConfigError, "robot must be a monoforce.Robot"),
    ("terrain not a Terrain", lambda: sim(terrain=H()), ConfigError, "terrain must be a monoforce.Terrain"),
]


@pytest.mark.parametrize("call, error, fragment", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_bad_input_raises_a_clear_monoforce_error(call, error, fragment):
    with pytest.raises(error) as info:
        call()
    assert isinstance(info.value, MonoforceError)
    assert fragment in str(info.value), str(info.value)


def test_kernel_backend_float16_is_a_clear_error_not_a_linalg_one():
    with pytest.raises(ShapeError, match="float16"):
        sim(terrain=mf.Terrain(H(dtype=torch.float16)), backend="kernel")


# --- what stays accepted
def test_properties_as_lists_arrays_and_numpy_scalars_are_converted():
    k = [[2000.0] * S] * S  # a nested list broadcasts like a tensor
    t = mf.Terrain(H(), stiffness=k, damping=np.float32(40.0), friction=np.full((S, S), 0.7))
    assert t.stiffness.shape == (1, S, S) and t.stiffness.dtype == torch.float32
    assert float(t.stiffness[0, 1, 2]) == 2000.0 and float(t.damping.max()) == 40.0
    assert torch.allclose(t.friction, torch.full((1, S, S), 0.7))
    assert mf.Terrain([[0.0] * S] * S).height.dtype == torch.float32


def test_range_edges_and_float_rounding_are_accepted():
    for name in ("stiffness", "damping", "friction"):
        a, b = PROPERTY_RANGES[name]
        sim(terrain=mf.Terrain(H(), **{name: float(a)}))
        sim(terrain=mf.Terrain(H(), **{name: float(b)}))
        # a sigmoid head mapping into the range in float32 may land one ulp outside it
        sim(terrain=mf.Terrain(H(), **{name: torch.tensor(float(b)).nextafter(torch.tensor(float("inf")))}))


def test_a_terrain_may_hold_any_finite_non_negative_maps():
    # a Terrain is also a lookup container (tests and tools store arbitrary channels); only simulate() needs
    # physical values
    t = mf.Terrain(H(), stiffness=80.0, friction=100.0)
    assert float(t.stiffness.max()) == 80.0 and float(t.friction.min()) == 100.0


def test_valid_calls_pass_unchanged():
    tr = sim(substeps=2, safety=1, dt=np.float64(0.01))
    assert torch.isfinite(tr.x).all() and tr.x.shape == (1, 5, 3)
    assert sim(substeps="auto").x.shape == (1, 5, 3)
    assert sim(controls=np.zeros((1, 5, 2))).x.shape == (1, 5, 3)  # arrays are fine
    assert sim(controls=torch.zeros(1, 5, 2, dtype=torch.int32)).x.shape == (1, 5, 3)


def test_empty_control_batch_returns_an_empty_trajectory():
    assert sim(controls=torch.zeros(0, 5, 2)).x.shape == (0, 5, 3)


def test_rotation_tolerance_suits_float32_rollouts():
    # a float32 rotation a little off orthonormal (as after a long float32 rollout) is accepted ...
    R = torch.linalg.matrix_exp(torch.tensor([[0.0, -0.3, 0.1], [0.3, 0.0, -0.2], [-0.1, 0.2, 0.0]]))
    sim(state=at_rest(R=(R * (1 + 0.2 * ROTATION_TOL))[None]))
    # ... and the final state of a rollout can start the next one
    tr = sim(controls=torch.tensor([[[0.5, 0.3]] * 50]))
    sim(state=tr.final)
    # ... but not a matrix clearly off
    with pytest.raises(ShapeError, match="rotation"):
        sim(state=at_rest(R=(R * (1 + 5 * ROTATION_TOL))[None]))


def test_gradients_still_flow_through_validated_terrain():
    h = torch.zeros(1, S, S, requires_grad=True)
    k = torch.full((1, S, S), 2500.0, requires_grad=True)
    tr = sim(terrain=mf.Terrain(h, stiffness=k), controls=torch.tensor([[[0.5, 0.0]] * 20]))
    tr.x[..., 2].sum().backward()
    assert h.grad is not None and float(h.grad.abs().sum()) > 0
    assert k.grad is not None

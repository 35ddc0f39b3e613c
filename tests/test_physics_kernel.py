"""The C rollout kernel (monoforce.physics.kernel) reproduces the torch engine: trajectories and every
gradient, in float64 to rounding, for batches, K sequences per map, shared maps, sub-steps, threads
and robots leaving the map; gradcheck through it; fallbacks and errors."""
import ctypes
import os
import subprocess
import sys

import pytest
import torch
from torch.autograd import gradcheck

import monoforce as mf
from monoforce.errors import ConfigError
from monoforce.geometry import rpy_to_matrix
from monoforce.physics import GRAVITY, PROPERTY_RANGES, State, kernel, place_on_terrain
from physics_cases import assert_gradients_close, bumpy as _bumpy

pytestmark = pytest.mark.skipif(not kernel.available(), reason=f"kernel unavailable: {kernel.unavailable_reason()}")


def bumpy(B, S, dtype, seed=0):
    return _bumpy(B, S, dtype, seed, amplitude=0.06)


def moving_state(robot, terrain, lead, dtype, dz=0.01):
    """Placed, dropped ``dz`` m, tilted and moving, so that contacts start and end during the rollout."""
    st = place_on_terrain(robot, terrain)
    dR = rpy_to_matrix(torch.tensor(0.03, dtype=dtype), torch.tensor(-0.04, dtype=dtype), torch.tensor(0.1, dtype=dtype))
    x = (st.x + torch.tensor([0.0, 0.0, dz], dtype=dtype)).reshape(-1, *([1] * (len(lead) - 1)), 3).expand(*lead, 3)
    R = (st.R @ dR).reshape(-1, *([1] * (len(lead) - 1)), 3, 3).expand(*lead, 3, 3)
    v = torch.tensor([0.4, 0.05, -0.1], dtype=dtype).expand(*lead, 3)
    w = torch.tensor([0.1, -0.2, 0.3], dtype=dtype).expand(*lead, 3)
    return State(x.clone(), R.clone(), v.clone(), w.clone())


def controls(lead, T, dtype, C=2, seed=1):
    g = torch.Generator().manual_seed(seed)
    c = torch.rand(*lead, T, C, generator=g, dtype=dtype)
    if C == 2:
        return c * torch.tensor([1.0, 1.0], dtype=dtype) + torch.tensor([0.2, -0.5], dtype=dtype)
    return c - 0.2


GRAD_NAMES = ["height", "stiffness", "damping", "friction", "controls", "x0", "R0", "v0", "omega0", "mass", "cog",
              "inertia", "points", "point_masses"]


def run(backend, robot, maps, ctrl, st, **kw):
    """One rollout on leaf copies of every input -> (trajectory, gradients in GRAD_NAMES order)."""
    leaves = [m.clone().requires_grad_(True) for m in maps]
    c = ctrl.clone().requires_grad_(True)
    sx, sR, sv, sw = (t.clone().requires_grad_(True) for t in (st.x, st.R, st.v, st.omega))
    par = {n: getattr(robot, n).clone().requires_grad_(True) for n in ("mass", "cog", "inertia", "points",
                                                                      "point_masses")}
    rb = robot.replace(**par)
    tr = mf.simulate(rb, mf.Terrain(*leaves), c, state=State(sx, sR, sv, sw), backend=backend, **kw)
    w = torch.linspace(0.5, 1.5, tr.x.shape[-2], dtype=tr.x.dtype)
    loss = ((tr.x * w[:, None]).sum() + (tr.R[..., 0, 2] * w).sum() + tr.v.square().sum()
            + (tr.omega * w[:, None]).sum() + tr.x[..., -1, :2].sum())
    loss.backward()
    grads = [t.grad for t in leaves] + [c.grad, sx.grad, sR.grad, sv.grad, sw.grad] + [par[n].grad for n in
                                                                                       ("mass", "cog", "inertia",
                                                                                        "points", "point_masses")]
    return tr, grads


def assert_same(ref, got, rtol):
    (tr_a, g_a), (tr_b, g_b) = ref, got
    for name in ("x", "R", "v", "omega"):
        torch.testing.assert_close(getattr(tr_b, name), getattr(tr_a, name), rtol=rtol, atol=rtol * 1e-2, msg=name)
    assert torch.equal(tr_a.left_map, tr_b.left_map)
    assert_gradients_close(GRAD_NAMES, g_a, g_b, rtol)


def test_marv_float64_every_gradient():
    """The 192-point preset on a bumpy map, contacts starting and ending: identical to rounding."""
    dtype = torch.float64
    robot = mf.Robot.preset("marv").to(dtype)
    maps = bumpy(2, 32, dtype)
    st = moving_state(robot, mf.Terrain(maps[0]), (2,), dtype)
    ctrl = controls((2,), 40, dtype)
    ref, got = run("torch", robot, maps, ctrl, st), run("kernel", robot, maps, ctrl, st)
    assert bool((got[0].x[..., 2] > -0.1).all())
    assert_same(ref, got, 1e-9)


def test_float32_matches_float64_like_the_torch_engine():
    """float32 rounding grows through stiff contact for both implementations alike: the kernel's float32
    trajectory is as close to the float64 one as the torch engine's."""
    robot = mf.Robot.preset("marv")
    maps = bumpy(2, 32, torch.float64, seed=3)
    st = place_on_terrain(robot.to(torch.float64), mf.Terrain(maps[0]))
    ctrl = controls((2,), 60, torch.float64)
    ref = mf.simulate(robot.to(torch.float64), mf.Terrain(*maps), ctrl, state=st, backend="torch").x
    err = {}
    for b in ("torch", "kernel"):
        x = mf.simulate(robot, mf.Terrain(*[m.float() for m in maps]), ctrl.float(), state=st.to(torch.float32),
                        backend=b).x
        assert x.dtype == torch.float32
        err[b] = float((x.double() - ref).abs().max())
    assert err["kernel"] < 1e-4 and err["kernel"] < 10 * err["torch"] + 1e-6, err


@pytest.mark.parametrize("shared_map", [False, True])
def test_K_sequences_per_world_and_shared_map(shared_map):
    dtype = torch.float64
    robot = mf.Robot.preset("tradr").to(dtype)
    B, K, T = 2, 3, 25
    maps = bumpy(1 if shared_map else B, 24, dtype, seed=2)
    st = moving_state(robot, mf.Terrain([m[:1] for m in maps][0]), (B, K), dtype)
    ctrl = controls((B, K), T, dtype, seed=4)
    ref, got = run("torch", robot, maps, ctrl, st), run("kernel", robot, maps, ctrl, st)
    assert got[0].x.shape == (B, K, T, 3)
    assert_same(ref, got, 1e-9)


def test_substeps_and_track_speed_controls():
    """Stiff ground needing sub-steps, husky driven by its four wheel speeds (control_mode='tracks')."""
    dtype = torch.float64
    robot = mf.Robot.preset("husky").to(dtype)
    maps = bumpy(2, 24, dtype, seed=5)
    maps[1] = maps[1] * (PROPERTY_RANGES["stiffness"][1] / 3000.0)  # up to the stiffest allowed
    st = moving_state(robot, mf.Terrain(maps[0]), (2,), dtype)
    ctrl = controls((2,), 15, dtype, C=robot.num_parts, seed=6)
    with pytest.raises(mf.errors.UnstableTimeStepError):  # dt = 0.03 s is unstable there: 'auto' sub-steps
        mf.simulate(robot, mf.Terrain(*maps), ctrl, state=st, backend="kernel", control_mode="tracks", dt=0.03,
                    substeps=1)
    kw = dict(control_mode="tracks", substeps="auto", dt=0.03)
    ref, got = run("torch", robot, maps, ctrl, st, **kw), run("kernel", robot, maps, ctrl, st, **kw)
    assert_same(ref, got, 1e-9)


def test_leaving_the_map_is_edge_replicated_like_the_torch_engine():
    dtype = torch.float64
    robot = mf.Robot.preset("marv").to(dtype)
    maps = bumpy(1, 16, dtype, seed=7)  # 1.6 m map: the robot drives off it
    st = place_on_terrain(robot, mf.Terrain(maps[0]))
    ctrl = torch.tensor([1.0, 0.2], dtype=dtype).expand(1, 150, 2).clone()
    ref, got = run("torch", robot, maps, ctrl, st), run("kernel", robot, maps, ctrl, st)
    assert bool(got[0].left_map[0, -1])
    assert_same(ref, got, 1e-9)


@pytest.mark.parametrize("shared_map", [False, True])
def test_threads_give_the_same_result(shared_map):
    """Rollouts split over threads (by world, or with private map-gradient buffers on a shared map)."""
    dtype = torch.float64
    robot = mf.Robot.preset("marv").to(dtype)
    B, K = (5, 1) if not shared_map else (1, 7)
    maps = bumpy(B, 24, dtype, seed=8)
    lead = (B,) if K == 1 else (B, K)
    st = moving_state(robot, mf.Terrain(maps[0][:1]), lead, dtype)
    ctrl = controls(lead, 20, dtype, seed=9)
    n = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = run("kernel", robot, maps, ctrl, st)
        torch.set_num_threads(3)
        three = run("kernel", robot, maps, ctrl, st)
    finally:
        torch.set_num_threads(n)
    assert_same(one, three, 1e-12)


def test_gradcheck_through_the_kernel():
    """Finite differences vs the hand-derived reverse pass: heights, friction, stiffness, controls, mass."""
    dtype = torch.float64
    pts = torch.tensor([[x, y, z] for x in (-0.3, 0.3) for y in (-0.2, 0.2) for z in (-0.1, 0.1)], dtype=dtype)
    part = [0 if p[1] > 0 and p[2] < 0 else (1 if p[2] < 0 else -1) for p in pts.tolist()]
    robot = mf.Robot.from_points(pts, torch.tensor(10.0, dtype=dtype), part=part,
                                 part_names=["left_track", "right_track"], part_side=[1.0, -1.0], track_width=0.4,
                                 dtype=dtype)
    h, k, d, mu = bumpy(1, 10, dtype, seed=10)
    st = moving_state(robot, mf.Terrain(h), (1,), dtype, dz=0.005)
    ctrl = controls((1,), 8, dtype, seed=11)

    def f(h_, mu_, k_, c_, m_):
        tr = mf.simulate(robot.replace(mass=m_), mf.Terrain(h_, k_, d, mu_), c_, state=st, backend="kernel")
        return tr.x[..., -1, :], tr.R[..., -1, :, 0], tr.v.sum(-2)

    ins = (h.clone().requires_grad_(), mu.clone().requires_grad_(), k.clone().requires_grad_(),
           ctrl.clone().requires_grad_(), robot.mass.clone().requires_grad_())
    assert gradcheck(f, ins, eps=1e-6, atol=1e-5, rtol=1e-4)


@pytest.mark.parametrize("per_step", [False, True])
def test_marv_flippers_constant_and_per_step(per_step):
    """Flipper angles move the points kinematically; the kernel takes per-rollout (or per-step) points
    and returns their gradient, so the flipper angles get theirs through torch."""
    dtype = torch.float64
    robot = mf.Robot.preset("marv").to(dtype)
    B, T = 2, 30
    maps = bumpy(B, 32, dtype, seed=14)
    st = moving_state(robot, mf.Terrain(maps[0]), (B,), dtype)
    ctrl = controls((B,), T, dtype, seed=15)
    g = torch.Generator().manual_seed(16)
    fl = 0.6 * torch.rand(B, T, 4, generator=g, dtype=dtype) - 0.5 if per_step else torch.tensor(
        [[-0.5, -0.5, 0.3, 0.3], [0.2, -0.1, 0.0, -0.4]], dtype=dtype)
    out = {}
    for b in ("torch", "kernel"):
        f = fl.clone().requires_grad_(True)
        h = maps[0].clone().requires_grad_(True)
        tr = mf.simulate(robot, mf.Terrain(h, *maps[1:]), ctrl, state=st, flippers=f, backend=b)
        (tr.x[..., 2].sum() + tr.R[..., 0, 2].sum() + tr.x[..., -1, :2].sum()).backward()
        out[b] = (tr.x.detach(), f.grad, h.grad)
    for a, b in zip(out["torch"], out["kernel"]):
        scale = float(a.abs().max())
        assert scale > 0
        assert float((a - b).abs().max()) <= 1e-9 * scale


def test_total_contact_force_and_its_gradient():
    """``return_contacts="total"``: the summed terrain force per step, equal to the torch engine's per-point
    forces summed, and differentiable (traversability costs use it)."""
    dtype = torch.float64
    robot = mf.Robot.preset("marv").to(dtype)
    maps = bumpy(2, 24, dtype, seed=12)
    st = moving_state(robot, mf.Terrain(maps[0]), (2,), dtype)
    ctrl = controls((2,), 30, dtype, seed=13)
    out = {}
    for b in ("torch", "kernel"):
        h = maps[0].clone().requires_grad_(True)
        c = ctrl.clone().requires_grad_(True)
        tr = mf.simulate(robot, mf.Terrain(h, *maps[1:]), c, state=st, return_contacts="total", backend=b)
        assert tr.contact_forces is None and tr.contact_force_total.shape == (2, 30, 3)
        tr.contact_force_total.norm(dim=-1).square().mean().backward()
        out[b] = (tr.contact_force_total.detach(), h.grad, c.grad)
    per_point = mf.simulate(robot, mf.Terrain(*maps), ctrl, state=st, return_contacts=True, backend="torch")
    torch.testing.assert_close(per_point.contact_forces.sum(-2), out["kernel"][0], rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(per_point.contact_force_total, out["kernel"][0], rtol=1e-9, atol=1e-9)
    mean_weight = float(out["kernel"][0][..., 2].mean()) / (float(robot.mass) * GRAVITY)
    assert 0.5 < mean_weight < 1.5  # it carries the robot
    for a, b in zip(out["torch"], out["kernel"]):
        assert float(a.abs().max()) > 0
        assert float((a - b).abs().max()) <= 1e-9 * float(a.abs().max())


def test_auto_uses_the_kernel_and_falls_back(monkeypatch):
    robot = mf.Robot.preset("marv")
    terr = mf.Terrain.flat(1, size=32)
    ctrl = torch.zeros(1, 5, 2)
    calls = []
    orig = kernel.rollout
    monkeypatch.setattr(kernel, "rollout", lambda *a, **k: calls.append(1) or orig(*a, **k))
    mf.simulate(robot, terr, ctrl)
    mf.simulate(robot, terr, ctrl, return_contacts="total")
    assert calls == [1, 1]
    mf.simulate(robot, terr, ctrl, return_contacts=True)  # unsupported: the torch engine, no error
    mf.simulate(robot, terr, ctrl, backend="torch")
    assert calls == [1, 1]
    with pytest.raises(ConfigError, match="per point"):
        mf.simulate(robot, terr, ctrl, backend="kernel", return_contacts=True)
    with pytest.raises(ConfigError, match="return_contacts"):
        mf.simulate(robot, terr, ctrl, return_contacts="all")
    with pytest.raises(ConfigError, match="backend"):
        mf.simulate(robot, terr, ctrl, backend="gpu")
    with pytest.raises(ConfigError, match="euler"):
        mf.simulate(robot, terr, ctrl, backend="kernel", method="adjoint")


def _python(code, env):
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=240,
                          env=dict(os.environ, **env))


def test_disabled_by_environment_and_built_in_a_fresh_cache(tmp_path):
    code = ("import torch, monoforce as mf; from monoforce.physics import kernel; "
            "tr = mf.simulate(mf.Robot.preset('husky'), mf.Terrain.flat(1, size=32), torch.ones(1, 20, 2) * "
            "torch.tensor([0.5, 0.0])); print(kernel.available(), kernel.unavailable_reason(), "
            "round(float(tr.x[0, -1, 0]), 3))")
    off = _python(code, {"MONOFORCE_KERNEL": "0", "MONOFORCE_CACHE": str(tmp_path / "a")})
    assert off.returncode == 0, off.stderr
    assert off.stdout.startswith("False disabled by MONOFORCE_KERNEL=0")
    on = _python(code, {"MONOFORCE_CACHE": str(tmp_path / "b")})
    assert on.returncode == 0, on.stderr
    assert on.stdout.startswith("True None")
    assert list((tmp_path / "b").rglob("librollout.so"))
    assert on.stdout.split()[-1] == off.stdout.split()[-1]  # same trajectory either way
    bad = _python(code, {"MONOFORCE_CACHE": str(tmp_path / "c"), "CC": "/nonexistent/cc"})
    assert bad.returncode == 0, bad.stderr  # no compiler: the torch engine, not a crash
    assert bad.stdout.startswith("False C compiler '/nonexistent/cc' not found")
    assert "RuntimeWarning" in bad.stderr and "torch engine" in bad.stderr  # said once, not silently slow
    assert "RuntimeWarning" not in off.stderr  # turned off on purpose: no warning
    assert bad.stdout.split()[-1] == off.stdout.split()[-1]
    failing = _python(code, {"MONOFORCE_CACHE": str(tmp_path / "d"), "CC": "false"})  # a compiler that fails
    assert failing.returncode == 0, failing.stderr
    assert failing.stdout.startswith("False compiling rollout.c with false failed")


def test_argument_struct_matches_the_c_definition():
    """kernel.py's ctypes mirror of ``mf_args`` has the C struct's fields, in order and with their C types,
    and the model's constants reach C only through it (no literal copies in rollout.c)."""
    import re
    from pathlib import Path

    from monoforce.physics import kernel

    src = (Path(kernel.__file__).parent / "csrc" / "rollout.c").read_text()
    body = re.search(r"typedef struct \{(.*?)\} mf_args;", src, re.S).group(1)
    body = re.sub(r"/\*.*?\*/", "", body, flags=re.S)
    fields = []
    for decl in body.split(";"):
        decl = decl.strip()
        if not decl:
            continue
        kind = "double" if decl.startswith("double") else ("int64" if decl.startswith("int64_t") else "pointer")
        names = re.sub(r"^(const\s+)?(void|double|int64_t)\s*", "", decl)
        fields += [(n.strip().lstrip("*").strip(), kind) for n in names.split(",")]
    ctypes_kind = {ctypes.c_double: "double", ctypes.c_int64: "int64", ctypes.c_void_p: "pointer"}
    mirror = [(n, ctypes_kind[t]) for n, t in kernel._Args._fields_]
    assert mirror == fields
    assert not re.search(r"#define\s+(GRAVITY|SLIP_EPS)|9\.81", src)


def test_corner_order_matches_the_c_definition():
    """One corner convention (``physics.constants.CORNERS``): the C kernel's corner rows ``v00, v10, v01,
    v11`` and their bilinear weights, the torch engine's ``corner_rows`` and ``interpolate`` follow it."""
    import re
    from pathlib import Path

    from monoforce.physics.constants import CORNERS
    from monoforce.physics.contact import corner_rows, interpolate

    src = (Path(kernel.__file__).parent / "csrc" / "rollout.c").read_text()
    S, a, b = 7, 0.3, 0.8
    offsets = {"00": 0}
    offsets.update({i + j: eval(e, {"S": S}) for i, j, e in re.findall(r"\*v(\d)(\d) = q->v\1\2 = v00 \+ ([^,;]+)", src)})
    assert [offsets[f"{di}{dj}"] for di, dj in CORNERS] == [4 * (di * S + dj) for di, dj in CORNERS]  # 4 channels a node
    weights = dict(re.findall(r"\bw(\d\d) = q->w\1 = ([^,;]+)", src))
    for di, dj in CORNERS:
        assert eval(weights[f"{di}{dj}"], {"a": a, "b": b}) == pytest.approx((a if di else 1 - a) * (b if dj else 1 - b))

    rows = corner_rows(torch.tensor([[2 * S + 3]]), torch.zeros(1, 1, dtype=torch.long), S)
    assert rows.tolist() == [[[(2 + di) * S + 3 + dj for di, dj in CORNERS]]]
    vals = torch.arange(16, dtype=torch.float64).reshape(1, 1, 4, 4)  # [R, N, 4 channels, 4 corners]
    inside = torch.ones(1, 1, dtype=torch.bool)
    for c, (di, dj) in enumerate(CORNERS):
        at = [torch.full((1, 1), float(v), dtype=torch.float64) for v in (di, dj)]
        h, k, d, mu = interpolate(vals, *at, inside, inside, 0.1, False, True)[:4]
        assert [float(t) for t in (h, k, d, mu)] == vals[0, 0, :, c].tolist()

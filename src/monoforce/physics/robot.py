"""Rigid robots made of mass points (static description, Brax-like).

A :class:`Robot` is immutable data: contact points in the base_link frame
(x forward, y left, z up), their masses, which driving part moves each point,
and the rigid-body parameters used by the dynamics (``mass``, ``cog``,
``inertia``). ``mass/cog/inertia`` are computed from the points when the robot
is built and may be replaced (``robot.replace(mass=...)``) for parameter
fitting; gradients flow to replaced tensors.

Robots are described in YAML (``Robot.from_yaml``; the presets live in
``monoforce/robots/*.yaml``) with parametric parts (a surface-sampled box for
the body, stadium-shaped track loops, wheels, flippers) or explicit points.
See ``docs/physics.md`` for the format.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path

import torch

from ..errors import ConfigError, DataFormatError, ShapeError
from ..utils.checks import check_finite

ROBOTS_DIR = Path(__file__).resolve().parent.parent / "robots"
PRESETS = ("marv", "tradr", "husky")


@dataclass(frozen=True, eq=False)
class Robot:
    """A rigid body of mass points.

    Attributes:
        name: robot name (``"marv"``...).
        points: ``[N, 3]`` m, contact points in base_link (flipper points at angle 0).
        point_masses: ``[N]`` kg. They set the contact scale: terrain stiffness and damping are per kg
            of point mass (``N_i = m_i (k δ - d v_n)``). They do not change when ``mass`` is replaced.
        part: ``[N]`` long, index into ``part_names`` of the driving part moving each point, -1 = body.
        part_names: names of the driving parts (``["left_track", "right_track", ...]``).
        part_side: ``[P]`` +1 left, -1 right (maps a twist command to part speeds).
        track_width: m, distance between the left and right drive centre lines.
        mass: scalar tensor kg (gravity and the translational dynamics).
        cog: ``[3]`` m, centre of gravity in base_link.
        inertia: ``[3, 3]`` kg m^2 about the CoG in body axes.
        slip_scale: v_s m/s of the regularized Coulomb friction (see docs/physics.md).
        flipper_joints: ``[F, 3]`` m joint positions in base_link (empty for robots without flippers).
        flipper_axis: ``[F, 3]`` unit joint axes; a positive angle rotates by the right-hand rule about
            it, chosen so that a positive angle raises the flipper tip.
        point_flipper: ``[N]`` long, flipper index of each point, -1 = not on a flipper.
        flipper_names: names of the flippers (order of the ``flippers`` input of simulate).
        drive_dir: ``[N, 3]`` unit vectors in base_link (flippers at angle 0): the direction in which each
            point's belt or rim pushes the robot when its part drives forward, i.e. minus the surface's
            velocity relative to the body per unit track speed (``+x`` on a track's bottom run, ``+z`` at
            the front of its front arc, ``-x`` on its top run); zero on body points.
    """

    name: str
    points: torch.Tensor
    point_masses: torch.Tensor
    part: torch.Tensor
    part_names: tuple
    part_side: torch.Tensor
    track_width: float
    mass: torch.Tensor
    cog: torch.Tensor
    inertia: torch.Tensor
    slip_scale: float = 0.05
    flipper_joints: torch.Tensor = None
    flipper_axis: torch.Tensor = None
    point_flipper: torch.Tensor = None
    flipper_names: tuple = ()
    drive_dir: torch.Tensor = None

    # ------------------------------------------------------------------ build
    @staticmethod
    def from_points(points, point_masses, part=None, part_names=(), part_side=None, track_width=0.5,
                    name="robot", slip_scale=0.05, flipper_joints=None, flipper_axis=None, point_flipper=None,
                    flipper_names=(), mass=None, drive_dir=None, dtype=torch.float32, device=None) -> "Robot":
        """Build a robot from explicit points; mass, CoG and inertia are computed from them.

        Args:
            points: ``[N, 3]`` m (base_link). point_masses: ``[N]`` kg or a scalar total mass (split evenly).
            part: ``[N]`` part index (-1 body); part_names / part_side ``[P]`` as in the class docs.
            mass: optional total kg; if given, ``point_masses`` are rescaled to sum to it.
            drive_dir: ``[N, 3]`` drive directions (see the class docs); default ``+x`` on every driven
                point (a flat bottom run) and zero on body points.
        """
        pts = torch.as_tensor(points, dtype=dtype, device=device)
        if pts.dim() != 2 or pts.shape[1] != 3 or pts.shape[0] < 1:
            raise ShapeError(f"points must have shape [N, 3] with N >= 1, got {list(pts.shape)}")
        check_finite("points", pts)
        n = pts.shape[0]
        pm = torch.as_tensor(point_masses, dtype=dtype, device=device)
        if pm.dim() == 0:
            pm = pm.expand(n) / n
        if pm.shape != (n,):
            raise ShapeError(f"point_masses must have shape [{n}] (or be a scalar), got {list(pm.shape)}")
        if bool((pm <= 0).any()):
            raise ConfigError("point_masses must all be > 0 kg")
        if mass is not None:
            pm = pm * (float(mass) / float(pm.sum()))
        pm = pm.contiguous()
        part_t = torch.full((n,), -1, dtype=torch.long, device=device) if part is None else torch.as_tensor(
            part, dtype=torch.long, device=device)
        if part_t.shape != (n,):
            raise ShapeError(f"part must have shape [{n}], got {list(part_t.shape)}")
        part_names = tuple(part_names)
        side = torch.as_tensor([] if part_side is None else part_side, dtype=dtype, device=device).reshape(-1)
        if side.numel() != len(part_names):
            raise ShapeError(f"part_side must have one entry per part ({len(part_names)}), got {side.numel()}")
        if part_t.numel() and (int(part_t.max()) >= len(part_names) or int(part_t.min()) < -1):
            raise ConfigError(f"part indices must be in [-1, {len(part_names) - 1}]")
        F = len(flipper_names)
        fj = torch.zeros(F, 3, dtype=dtype, device=device) if flipper_joints is None else torch.as_tensor(
            flipper_joints, dtype=dtype, device=device).reshape(F, 3)
        fa = torch.zeros(F, 3, dtype=dtype, device=device) if flipper_axis is None else torch.as_tensor(
            flipper_axis, dtype=dtype, device=device).reshape(F, 3)
        pf = torch.full((n,), -1, dtype=torch.long, device=device) if point_flipper is None else torch.as_tensor(
            point_flipper, dtype=torch.long, device=device)
        if drive_dir is None:
            dd = torch.zeros(n, 3, dtype=dtype, device=device)
            dd[:, 0] = (part_t >= 0).to(dtype)
        else:
            dd = torch.as_tensor(drive_dir, dtype=dtype, device=device)
            if dd.shape != (n, 3):
                raise ShapeError(f"drive_dir must have shape [{n}, 3], got {list(dd.shape)}")
            check_finite("drive_dir", dd)
        p64, m64 = pts.double(), pm.double()
        M64 = m64.sum()
        cog64 = (m64[:, None] * p64).sum(0) / M64
        M, cog, inertia = M64.to(dtype), cog64.to(dtype), point_inertia(p64, m64, cog64).to(dtype)
        return Robot(name=name, points=pts, point_masses=pm, part=part_t, part_names=part_names, part_side=side,
                     track_width=float(track_width), mass=M, cog=cog, inertia=inertia, slip_scale=float(slip_scale),
                     flipper_joints=fj, flipper_axis=fa, point_flipper=pf, flipper_names=tuple(flipper_names),
                     drive_dir=dd.contiguous())

    @staticmethod
    def preset(name: str, dtype=torch.float32, device=None) -> "Robot":
        """One of the shipped robots: ``"marv"``, ``"tradr"``, ``"husky"`` (files in ``monoforce/robots``)."""
        key = str(name).lower()
        if key not in PRESETS:
            raise ConfigError(f"unknown robot preset {name!r}; expected one of {list(PRESETS)}")
        return Robot.from_yaml(ROBOTS_DIR / f"{key}.yaml", dtype=dtype, device=device)

    @staticmethod
    def from_yaml(path, dtype=torch.float32, device=None) -> "Robot":
        """A robot from a YAML description (format in docs/physics.md)."""
        import yaml

        path = Path(path)
        if not path.is_file():
            raise ConfigError(f"robot YAML {str(path)!r} does not exist")
        try:
            with open(path) as f:
                desc = yaml.safe_load(f)
        except yaml.YAMLError as exc:
            raise ConfigError(f"robot YAML {str(path)!r} is not valid YAML: {exc}") from None
        except UnicodeDecodeError as exc:
            raise ConfigError(f"robot YAML {str(path)!r} is not UTF-8 text (byte {exc.start}): binary or corrupt") from None
        if not isinstance(desc, dict):
            raise ConfigError(f"robot YAML {str(path)!r} must contain a mapping, got {type(desc).__name__}")
        return Robot.from_dict(desc, dtype=dtype, device=device, source=str(path))

    @staticmethod
    def from_dict(desc: dict, dtype=torch.float32, device=None, source="<dict>") -> "Robot":
        """A robot from an already-parsed YAML description (see :meth:`from_yaml`)."""
        return _build_from_description(desc, dtype, device, source)

    @staticmethod
    def from_mesh(path, n_points: int = 190, mass: float = 40.0, track_width: float | None = None,
                  method: str = "surface", drive_height: float = 0.05, seed: int = 0, name: str | None = None,
                  slip_scale: float = 0.05, dtype=torch.float32, device=None) -> "Robot":
        """A robot from a triangle mesh (Wavefront .obj, base_link frame, metres).

        Args:
            n_points: number of mass points.
            method: ``"surface"`` (area-weighted sampling on the triangles, then farthest-point
                thinning for even coverage) or ``"voxel"`` (centres of surface-occupied voxels, voxel
                size chosen to give about ``n_points``).
            mass: total kg, split evenly over the points.
            drive_height: points lower than ``z_min + drive_height`` m become track points, left
                (y > 0) or right (y < 0); the rest is body.
            track_width: m; default = distance between the mean y of the left and right drive points.
            seed: sampling seed (same seed, same robot).
        """
        from ..geometry.mesh import read_obj

        try:
            verts, faces = read_obj(path)
        except DataFormatError as exc:
            raise ConfigError(str(exc)) from None
        g = torch.Generator().manual_seed(int(seed))
        v = torch.as_tensor(verts, dtype=torch.float64)
        fc = torch.as_tensor(faces, dtype=torch.long)
        a, b, c = v[fc[:, 0]], v[fc[:, 1]], v[fc[:, 2]]
        if method == "surface":
            area = 0.5 * torch.linalg.vector_norm(torch.linalg.cross(b - a, c - a, dim=-1), dim=-1)
            m_cand = max(20 * n_points, 2000)
            tri = torch.multinomial(area / area.sum(), m_cand, replacement=True, generator=g)
            r1 = torch.rand(m_cand, 1, generator=g, dtype=torch.float64).sqrt()
            r2 = torch.rand(m_cand, 1, generator=g, dtype=torch.float64)
            cand = (1 - r1) * a[tri] + r1 * (1 - r2) * b[tri] + r1 * r2 * c[tri]
            pts = cand[farthest_point_indices(cand, n_points)]
        elif method == "voxel":
            area = 0.5 * torch.linalg.vector_norm(torch.linalg.cross(b - a, c - a, dim=-1), dim=-1)
            tri = torch.multinomial(area / area.sum(), 60 * n_points, replacement=True, generator=g)
            r1 = torch.rand(tri.numel(), 1, generator=g, dtype=torch.float64).sqrt()
            r2 = torch.rand(tri.numel(), 1, generator=g, dtype=torch.float64)
            cand = (1 - r1) * a[tri] + r1 * (1 - r2) * b[tri] + r1 * r2 * c[tri]
            total_area = float(area.sum())
            size = math.sqrt(total_area / n_points)
            for _ in range(12):  # adjust the voxel size until the count is close to n_points
                keys = torch.unique(torch.floor(cand / size).long(), dim=0)
                if abs(keys.shape[0] - n_points) <= max(2, n_points // 50):
                    break
                size *= math.sqrt(keys.shape[0] / n_points)
            pts = (keys.double() + 0.5) * size
        else:
            raise ConfigError(f"from_mesh method must be 'surface' or 'voxel', got {method!r}")
        zmin = float(pts[:, 2].min())
        drive = pts[:, 2] < zmin + drive_height
        part = torch.full((pts.shape[0],), -1, dtype=torch.long)
        part[drive & (pts[:, 1] > 0)] = 0
        part[drive & (pts[:, 1] <= 0)] = 1
        if track_width is None:
            yl = pts[part == 0, 1]
            yr = pts[part == 1, 1]
            track_width = float(yl.mean() - yr.mean()) if yl.numel() and yr.numel() else 0.5
        return Robot.from_points(pts, torch.tensor(float(mass), dtype=torch.float64), part=part,
                                 part_names=("left_track", "right_track"), part_side=[1.0, -1.0],
                                 track_width=track_width, name=name or Path(path).stem, slip_scale=slip_scale,
                                 dtype=dtype, device=device)

    # ------------------------------------------------------------- utilities
    @property
    def num_points(self) -> int:
        return int(self.points.shape[0])

    @property
    def num_parts(self) -> int:
        return len(self.part_names)

    @property
    def num_flippers(self) -> int:
        return len(self.flipper_names)

    @property
    def dtype(self):
        return self.points.dtype

    @property
    def device(self):
        return self.points.device

    def to(self, *args, **kwargs) -> "Robot":
        """Move/cast like ``Tensor.to`` (``robot.to(torch.float64)``, ``robot.to("cuda")``); long tensors
        keep their dtype."""
        def conv(t):
            if t is None:
                return None
            if t.dtype == torch.long:
                dev = [a for a in args if not isinstance(a, torch.dtype)]
                return t.to(*dev, **{k: v for k, v in kwargs.items() if k != "dtype"}) if (dev or "device" in kwargs) else t
            return t.to(*args, **kwargs)

        changes = {f.name: conv(getattr(self, f.name)) for f in dataclasses.fields(self)
                   if isinstance(getattr(self, f.name), torch.Tensor)}
        return dataclasses.replace(self, **changes)

    def replace(self, **changes) -> "Robot":
        """A copy with some fields replaced, e.g. ``robot.replace(mass=m, cog=c, inertia=J)``.

        ``mass`` scalar kg, ``cog [3]`` m, ``inertia [3, 3]`` kg m^2 (about the CoG); tensors are kept
        as given (so gradients flow to them). The points, point masses and inertia are not recomputed.
        """
        for k in changes:
            if k not in {f.name for f in dataclasses.fields(self)}:
                raise ConfigError(f"Robot has no field {k!r}")
        if "mass" in changes:
            m = torch.as_tensor(changes["mass"], dtype=self.dtype, device=self.device)
            if m.numel() != 1:
                raise ShapeError(f"mass must be a scalar, got shape {list(m.shape)}")
            changes["mass"] = m.reshape(())
        if "cog" in changes:
            c = torch.as_tensor(changes["cog"], dtype=self.dtype, device=self.device)
            if c.shape != (3,):
                raise ShapeError(f"cog must have shape [3], got {list(c.shape)}")
            changes["cog"] = c
        if "inertia" in changes:
            J = torch.as_tensor(changes["inertia"], dtype=self.dtype, device=self.device)
            if J.shape != (3, 3):
                raise ShapeError(f"inertia must have shape [3, 3], got {list(J.shape)}")
            changes["inertia"] = J
        return dataclasses.replace(self, **changes)

    def points_at(self, flippers: torch.Tensor | None = None) -> torch.Tensor:
        """Body-frame points with flipper angles applied.

        Args:
            flippers: ``[..., F]`` rad (positive raises the tip) or None (all zero).
        Returns:
            ``[N, 3]`` m if ``flippers`` is None, else ``[..., N, 3]`` m.
        """
        if flippers is None or self.num_flippers == 0:
            return self.points
        return flipper_points(self, flippers)

    def drive_matrix(self, control_mode: str = "twist") -> torch.Tensor:
        """Matrix ``A [C, N]`` with per-point track speed ``u = controls @ A`` (m/s).

        ``twist``: C = 2, controls ``(v m/s, ω rad/s)``, ``u_i = v - side_i ω w / 2`` on drive points.
        ``tracks``: C = P, controls are part speeds m/s.
        """
        N = self.num_points
        on = self.part >= 0
        idx = self.part.clamp_min(0)
        if control_mode == "twist":
            side = torch.where(on, self.part_side[idx] if self.num_parts else torch.zeros(N, dtype=self.dtype,
                               device=self.device), torch.zeros((), dtype=self.dtype, device=self.device))
            drive = on.to(self.dtype)
            return torch.stack([drive, -side * drive * (0.5 * self.track_width)], 0)
        if control_mode == "tracks":
            A = torch.zeros(self.num_parts, N, dtype=self.dtype, device=self.device)
            cols = torch.nonzero(on).flatten()
            A[self.part[cols], cols] = 1.0
            return A
        raise ConfigError(f"control_mode must be 'twist' or 'tracks', got {control_mode!r}")

    def __repr__(self):
        return (f"Robot({self.name!r}, N={self.num_points}, mass={float(self.mass):.1f} kg, parts={list(self.part_names)}, "
                f"track_width={self.track_width:.3f} m, flippers={list(self.flipper_names)})")


def point_inertia(points: torch.Tensor, masses: torch.Tensor, cog: torch.Tensor) -> torch.Tensor:
    """Inertia ``[3, 3]`` kg m^2 of point masses about ``cog``: ``Σ m_i (|r_i|^2 I - r_i r_iᵀ)``."""
    r = points - cog
    rr = (masses[:, None, None] * r[:, :, None] * r[:, None, :]).sum(0)
    eye = torch.eye(3, dtype=points.dtype, device=points.device)
    J = torch.diagonal(rr).sum() * eye - rr
    return 0.5 * (J + J.T)


def flipper_points(robot: Robot, angles: torch.Tensor) -> torch.Tensor:
    """Rotate each flipper's points about its joint: ``angles [..., F]`` rad -> points ``[..., N, 3]``."""
    return flipper_pose(robot, angles)[0]


def flipper_pose(robot: Robot, angles: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Points ``[..., N, 3]`` m and drive directions ``[..., N, 3]`` with each flipper rotated about its
    joint by ``angles [..., F]`` rad (positive raises the tip)."""
    from ..geometry import exp_so3

    F = robot.num_flippers
    if angles.shape[-1] != F:
        raise ShapeError(f"flippers must have shape [..., {F}] for robot {robot.name}, got {list(angles.shape)}")
    Rf = exp_so3(angles[..., None] * robot.flipper_axis)  # [..., F, 3, 3]
    pf = robot.point_flipper
    on = pf >= 0
    idx = pf.clamp_min(0)
    joints = robot.flipper_joints[idx]  # [N, 3]
    Rp = Rf[..., idx, :, :]  # [..., N, 3, 3]
    rotated = (Rp @ (robot.points - joints)[..., None])[..., 0] + joints
    dirs = (Rp @ robot.drive_dir[..., None])[..., 0]
    return torch.where(on[:, None], rotated, robot.points), torch.where(on[:, None], dirs, robot.drive_dir)


# ------------------------------------------------------------------ YAML parts
def _box_surface(size, center, spacing):
    """Points on the surface of a box (all six faces), about ``spacing`` m apart."""
    L, W, H = size
    cx, cy, cz = center
    nx = max(2, int(round(L / spacing)) + 1)
    ny = max(2, int(round(W / spacing)) + 1)
    nz = max(2, int(round(H / spacing)) + 1)
    xs = torch.linspace(-L / 2, L / 2, nx, dtype=torch.float64)
    ys = torch.linspace(-W / 2, W / 2, ny, dtype=torch.float64)
    zs = torch.linspace(-H / 2, H / 2, nz, dtype=torch.float64)
    X, Y, Z = torch.meshgrid(xs, ys, zs, indexing="ij")
    pts = torch.stack([X, Y, Z], -1).reshape(-1, 3)
    eps = 1e-9
    on_surface = ((pts[:, 0].abs() > L / 2 - eps) | (pts[:, 1].abs() > W / 2 - eps) | (pts[:, 2].abs() > H / 2 - eps))
    pts = pts[on_surface] + torch.tensor([cx, cy, cz], dtype=torch.float64)
    return pts, torch.zeros_like(pts)  # body points do not drive


def _arc_push(rel_x, rel_z):
    """Drive direction of a point at ``(rel_x, rel_z)`` from the centre of a belt arc or rim that turns so
    that its bottom moves backwards (forward drive): minus the surface velocity, ``(-z, x) / r``."""
    r = math.hypot(rel_x, rel_z)
    return (-rel_z / r, rel_x / r)


def _rows(xz, dxz, width, n_across, offset):
    """Side-view points ``xz [n, 2]`` and their drive directions ``dxz [n, 2]`` repeated over ``n_across``
    rows across ``width`` -> points and directions ``[n n_across, 3]``."""
    ys = torch.linspace(-width / 2, width / 2, n_across, dtype=torch.float64) if n_across > 1 else torch.zeros(1, dtype=torch.float64)
    pts = torch.cat([torch.stack([xz[:, 0], torch.full_like(xz[:, 0], float(y)), xz[:, 1]], -1) for y in ys.tolist()])
    dirs = torch.stack([dxz[:, 0], torch.zeros_like(dxz[:, 0]), dxz[:, 1]], -1).repeat(len(ys), 1)
    return pts + torch.tensor(offset, dtype=torch.float64), dirs


def _stadium(center, length, radius, n, width=0.0, n_across=1, lower_only=False):
    """Points on a track loop (side view: two half circles of ``radius`` whose centres are ``length`` m
    apart, joined by straight runs), ``n`` points along the loop, ``n_across`` rows across ``width``."""
    cx, cy, cz = center
    straight = length
    per = 2 * straight + 2 * math.pi * radius
    s = (torch.arange(n, dtype=torch.float64) + 0.5) / n * per
    pts, dirs = [], []
    for si in s.tolist():
        if si < straight:  # bottom run, back to front
            x, z, d = -straight / 2 + si, -radius, (1.0, 0.0)
        elif si < straight + math.pi * radius:  # front arc, bottom to top
            a = (si - straight) / radius
            x, z = straight / 2 + radius * math.sin(a), -radius * math.cos(a)
            d = _arc_push(x - straight / 2, z)
        elif si < 2 * straight + math.pi * radius:  # top run, front to back
            x, z, d = straight / 2 - (si - straight - math.pi * radius), radius, (-1.0, 0.0)
        else:  # back arc, top to bottom
            a = (si - 2 * straight - math.pi * radius) / radius
            x, z = -straight / 2 - radius * math.sin(a), radius * math.cos(a)
            d = _arc_push(x + straight / 2, z)
        if lower_only and z > 0:
            continue
        pts.append((x, z))
        dirs.append(d)
    return _rows(torch.tensor(pts, dtype=torch.float64), torch.tensor(dirs, dtype=torch.float64), width, n_across,
                 [cx, cy, cz])


def _wheel(center, radius, width, n_around, n_across):
    """Points on a wheel's rim (circle in the x-z plane), ``n_around`` x ``n_across``."""
    a = (torch.arange(n_around, dtype=torch.float64) + 0.5) / n_around * 2 * math.pi
    xz = torch.stack([radius * torch.cos(a), radius * torch.sin(a)], -1)
    return _rows(xz, torch.stack([-torch.sin(a), torch.cos(a)], -1), width, n_across, list(center))


def _flipper(joint, direction, length, r_joint, r_tip, n, width, n_across):
    """Points on a flipper track (a tapered loop from the joint to the tip along ``direction`` = +1/-1 x)."""
    per_side = max(2, n // 2)
    t = torch.linspace(0.0, 1.0, per_side, dtype=torch.float64)
    x = direction * t * length
    r = r_joint + (r_tip - r_joint) * t
    xz = torch.cat([torch.stack([x, -r], -1), torch.stack([x, r], -1)[1:-1]])
    # the bottom run pushes forward along itself, the top run backward (tangents of the tapered loop)
    run = torch.tensor([length, direction * (r_joint - r_tip)], dtype=torch.float64)
    run = run / run.norm()
    top = torch.stack([-run[0], run[1]])
    dxz = torch.cat([run.expand(per_side, 2), top.expand(per_side - 2, 2)])
    # a few points around the tip so a wall in front of a raised flipper is felt
    k = max(0, n - xz.shape[0])
    if k:
        a = (torch.arange(k, dtype=torch.float64) + 1) / (k + 1) * math.pi
        tip = torch.stack([direction * (length + r_tip * torch.sin(a)), -r_tip * torch.cos(a)], -1)
        xz = torch.cat([xz, tip])
        dxz = torch.cat([dxz, torch.stack([torch.cos(a), direction * torch.sin(a)], -1)])
    return _rows(xz, dxz, width, n_across, list(joint))


ROBOT_KEYS = ("name", "mass", "body", "tracks", "wheels", "flippers", "points", "points_mass_fraction",
              "track_width", "slip_scale", "drive_directions")
#: ``drive_directions`` of a robot description: ``forward`` (default) drives every track/wheel point along
#: the body's +x axis (projected on the ground's tangent plane), ``belt`` along its belt or rim (tangent of
#: the loop: up at the front of a front arc, backwards on a top run). docs/physics.md compares them.
DRIVE_DIRECTIONS = ("forward", "belt")


def _build_from_description(desc, dtype, device, source):
    unknown = sorted(set(desc) - set(ROBOT_KEYS))
    if unknown:
        raise ConfigError(f"robot description {source}: unknown key(s) {unknown}; valid keys are {list(ROBOT_KEYS)}")
    if "mass" not in desc:
        raise ConfigError(f"robot description {source}: missing required key 'mass' (total kg)")
    try:
        name = str(desc.get("name", Path(source).stem))
        drive_directions = str(desc.get("drive_directions", "forward"))
        if drive_directions not in DRIVE_DIRECTIONS:
            raise ConfigError(f"robot description {source}: drive_directions must be one of {list(DRIVE_DIRECTIONS)}, "
                              f"got {drive_directions!r}")
        mass = float(desc["mass"])
        groups = []  # (points [n,3], part name or None, flipper name or None, mass_fraction)
        body = desc.get("body")
        if body is not None:
            pts = _box_surface(body["size"], body.get("center", [0, 0, 0]), float(body.get("spacing", 0.1)))
            groups.append((pts[0], None, None, body.get("mass_fraction"), None, None, pts[1]))
        for tr in desc.get("tracks", []) or []:
            pts = _stadium(tr["center"], float(tr["length"]), float(tr["radius"]), int(tr.get("n_along", 30)),
                           float(tr.get("width", 0.0)), int(tr.get("n_across", 1)))
            groups.append((pts[0], tr["name"], None, tr.get("mass_fraction"), float(tr["side"]), None, pts[1]))
        for wh in desc.get("wheels", []) or []:
            pts = _wheel(wh["center"], float(wh["radius"]), float(wh.get("width", 0.0)), int(wh.get("n_around", 16)),
                         int(wh.get("n_across", 1)))
            groups.append((pts[0], wh["name"], None, wh.get("mass_fraction"), float(wh["side"]), None, pts[1]))
        for fl in desc.get("flippers", []) or []:
            d = float(fl["direction"])
            pts = _flipper(fl["joint"], d, float(fl["length"]), float(fl.get("radius_joint", 0.08)),
                           float(fl.get("radius_tip", 0.04)), int(fl.get("n_along", 12)),
                           float(fl.get("width", 0.0)), int(fl.get("n_across", 1)))
            # positive angle raises the tip: a front flipper (+x) rotates about -y, a rear one about +y
            axis = [0.0, -d, 0.0]
            groups.append((pts[0], fl.get("track", fl["name"]), fl["name"], fl.get("mass_fraction"),
                           float(fl["side"]), (fl["joint"], axis), pts[1]))
        if "points" in desc:  # explicit points: [[x, y, z], ...] with optional point_parts
            pts = torch.tensor(desc["points"], dtype=torch.float64).reshape(-1, 3)
            groups.append((pts, None, None, desc.get("points_mass_fraction"), None, None, torch.zeros_like(pts)))
        if not groups:
            raise ConfigError(f"robot description {source} has no body, tracks, wheels, flippers or points")
        part_names, part_side, flipper_names, joints, axes = [], [], [], [], []
        all_pts, all_m, all_part, all_flip, all_dir = [], [], [], [], []
        # mass_fraction per part; when any part leaves it out, every point gets the same mass
        if any(g[3] is None for g in groups):
            groups = [(g[0], g[1], g[2], float(g[0].shape[0])) + g[4:] for g in groups]
        frac_total = sum(float(g[3]) for g in groups)
        for pts, part_name, flip_name, frac, side, joint, dirs in groups:
            n = pts.shape[0]
            all_pts.append(pts)
            all_dir.append(dirs)
            all_m.append(torch.full((n,), mass * float(frac) / frac_total / n, dtype=torch.float64))
            if part_name is None:
                all_part.append(torch.full((n,), -1, dtype=torch.long))
            else:
                if part_name not in part_names:
                    part_names.append(part_name)
                    part_side.append(side)
                all_part.append(torch.full((n,), part_names.index(part_name), dtype=torch.long))
            if flip_name is None:
                all_flip.append(torch.full((n,), -1, dtype=torch.long))
            else:
                flipper_names.append(flip_name)
                joints.append(joint[0])
                axes.append(joint[1])
                all_flip.append(torch.full((n,), len(flipper_names) - 1, dtype=torch.long))
        return Robot.from_points(torch.cat(all_pts), torch.cat(all_m), part=torch.cat(all_part),
                                 part_names=part_names, part_side=part_side,
                                 track_width=float(desc.get("track_width", 0.5)), name=name,
                                 slip_scale=float(desc.get("slip_scale", 0.05)),
                                 flipper_joints=joints or None, flipper_axis=axes or None,
                                 point_flipper=torch.cat(all_flip), flipper_names=flipper_names,
                                 drive_dir=torch.cat(all_dir) if drive_directions == "belt" else None,
                                 dtype=dtype, device=device)
    except (KeyError, TypeError, ValueError) as exc:
        if isinstance(exc, (ConfigError, ShapeError)):
            raise
        raise ConfigError(f"invalid robot description {source}: {exc!r}") from exc


def farthest_point_indices(pts: torch.Tensor, n: int) -> torch.Tensor:
    """Indices ``[min(n, M)]`` of farthest-point samples of ``pts [M, 3]`` (deterministic: starts at the first
    point)."""
    n = min(n, pts.shape[0])
    chosen = [0]
    d = torch.linalg.vector_norm(pts - pts[0], dim=-1)
    for _ in range(n - 1):
        i = int(torch.argmax(d))
        chosen.append(i)
        d = torch.minimum(d, torch.linalg.vector_norm(pts - pts[i], dim=-1))
    return torch.tensor(chosen, dtype=torch.long, device=pts.device)

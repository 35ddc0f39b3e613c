"""Sensors of the synthetic world: a calibrated camera rig and an Ouster-like lidar, both ray cast
on the world's **visible** surface (heightfield ray marching, vectorized torch, no grad).

Ray marching [choice]: the step grows with distance (``max(min_step, rel_step * t)``) and whole
1.6 m blocks are skipped when the ray stays above the block's (dilated) maximum height; the
crossing is refined by bisection. Thin features far away (a 0.4 m wall at 30 m with a 0.9 m
step) can be missed; near the robot nothing is.
"""
from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from ..errors import CalibrationError, ShapeError
from ..geometry import invert_transform, pixel_rays, project_points, scale_intrinsics, transform_points
from .materials import BUSH, GRASS, LOG, MATERIALS, MUD, ROCK, SOIL, WALL, material_table
from .terrain import World, bilinear

@contextlib.contextmanager
def intra_op_threads(n: int | None = 1):
    """Run torch with ``n`` intra-op threads inside the block (None: leave as is).

    [choice] The ray marcher runs hundreds of small element-wise ops per frame; on a shared 2-core
    machine OpenMP threads spin-waiting for each other made one frame 15x slower with 2 threads
    than with 1 (measured 35 s vs 2 s wall). Parallelise over sequences instead.
    """
    if n is None:
        yield
        return
    old = torch.get_num_threads()
    torch.set_num_threads(int(n))
    try:
        yield
    finally:
        torch.set_num_threads(old)


# --------------------------------------------------------------------------------------------
# calibration


@dataclass
class Camera:
    """A pinhole camera with plumb_bob distortion.

    Attributes:
        name: e.g. ``"camera_front"``.
        width, height: image size, px.
        K: ``[3, 3]`` intrinsics (px). dist: ``[5]`` (k1, k2, p1, p2, k3).
        T_base_camera: ``[4, 4]`` maps optical-frame points into base_link.
    """

    name: str
    width: int
    height: int
    K: torch.Tensor
    dist: torch.Tensor
    T_base_camera: torch.Tensor

    def scaled(self, height: int, width: int) -> "Camera":
        """The same camera at another resolution (pixel-centre convention: centre of pixel 0 is 0)."""
        K = scale_intrinsics(self.K, width / self.width, height / self.height)
        return Camera(self.name, int(width), int(height), K, self.dist.clone(), self.T_base_camera.clone())

    @classmethod
    def from_calibration(cls, cal) -> "Camera":
        """A :class:`monoforce.data.format.CameraCalibration` (numpy, float64) as a float32 torch camera."""
        return cls(cal.name, cal.width, cal.height, torch.tensor(cal.K, dtype=torch.float32),
                   torch.tensor(cal.dist, dtype=torch.float32), torch.tensor(cal.T_base_camera, dtype=torch.float32))

    def project(self, points_world: torch.Tensor, T_world_base: torch.Tensor):
        """World points ``[N, 3]`` m -> ``uv [N, 2]`` px, ``depth [N]`` m, ``valid [N]`` (in front and in image)."""
        T_cam_world = invert_transform(T_world_base.to(self.K) @ self.T_base_camera)
        pc = transform_points(T_cam_world, points_world.to(self.K))
        uv, z, ok = project_points(pc, self.K, self.dist)
        ok = ok & (uv[:, 0] > -0.5) & (uv[:, 0] < self.width - 0.5) & (uv[:, 1] > -0.5) & (uv[:, 1] < self.height - 0.5)
        return uv, z, ok

    def rays(self) -> torch.Tensor:
        """Unit ray directions ``[H*W, 3]`` in the optical frame, row-major over pixels (v, u)."""
        key = (self.width, self.height, tuple(self.K.flatten().tolist()), tuple(self.dist.tolist()))
        cached = _RAY_CACHE.get(key)
        if cached is None:
            v, u = torch.meshgrid(torch.arange(self.height, dtype=torch.float64),
                                  torch.arange(self.width, dtype=torch.float64), indexing="ij")
            uv = torch.stack([u.flatten(), v.flatten()], -1)
            d = pixel_rays(uv, self.K.double(), self.dist.double())
            cached = (d / d.norm(dim=-1, keepdim=True)).float()
            _RAY_CACHE[key] = cached
        return cached


_RAY_CACHE: dict = {}


@dataclass
class CameraRig:
    """Cameras plus the lidar mount. ``T_base_lidar [4, 4]`` maps lidar points into base_link."""

    cameras: list
    T_base_lidar: torch.Tensor

    @property
    def names(self) -> list:
        return [c.name for c in self.cameras]

    def calibrations(self):
        """``monoforce.data.format.CameraCalibration`` list for the SequenceWriter."""
        from ..data.format import CameraCalibration

        return [CameraCalibration(c.name, c.width, c.height, c.K.numpy().astype(np.float64),
                                  c.dist.numpy().astype(np.float64), c.T_base_camera.numpy().astype(np.float64))
                for c in self.cameras]


def load_rig(calibration_dir=None, image_size=(256, 416), cameras=None) -> CameraRig:
    """Read a ROUGH ``calibration/`` folder (``cameras/*.yaml`` + ``transformations.yaml``).

    The files are read by the dataset's readers (:func:`monoforce.data.format.read_camera_info`,
    :func:`~monoforce.data.format.read_transformations`: checked, rotations projected onto the nearest
    rotation).

    Args:
        calibration_dir: folder; default the MARV rig shipped in ``monoforce/assets/world``.
        image_size: ``(H, W)`` px to scale the intrinsics to, or None for the native size.
        cameras: names to keep (default all four of the MARV rig, order left, front, right, rear).
    """
    from ..data.format import read_camera_info, read_transformations

    if calibration_dir is None:
        calibration_dir = Path(str(resources.files("monoforce") / "assets" / "world" / "marv_calibration"))
    calibration_dir = Path(calibration_dir)
    tf_path = calibration_dir / "transformations.yaml"
    if not tf_path.is_file():
        raise CalibrationError(f"calibration_dir: missing {tf_path}")
    tfs = read_transformations(tf_path)
    names = cameras or [n for n in ("camera_left", "camera_front", "camera_right", "camera_rear")
                        if (calibration_dir / "cameras" / f"{n}.yaml").is_file()]
    cams = []
    for name in names:
        p = calibration_dir / "cameras" / f"{name}.yaml"
        if not p.is_file():
            raise CalibrationError(f"cameras: missing {p}")
        if name not in tfs:
            raise CalibrationError(f"{tf_path}: missing T_base_link__{name}")
        cal = read_camera_info(p, tfs[name], name)
        if image_size is not None:
            cal = cal.resized(int(image_size[1]), int(image_size[0]))
        cams.append(Camera.from_calibration(cal))
    if "os_sensor" not in tfs:
        raise CalibrationError(f"{tf_path}: missing T_base_link__os_sensor")
    return CameraRig(cams, torch.tensor(tfs["os_sensor"], dtype=torch.float32))


def default_rig(image_size=(256, 416)) -> CameraRig:
    """The real MARV sample's four-camera rig and lidar mount, intrinsics scaled to ``image_size (H, W)``."""
    return load_rig(None, image_size)


# --------------------------------------------------------------------------------------------
# ray marching


@dataclass
class _RenderScene:
    world: World
    surf: torch.Tensor         # [1, 2, S, S] visible, support height
    clear: torch.Tensor        # [1, 3, S, S] window max of the visible height, radius clear_radii
    clear_radii: tuple         # m, safe horizontal radius of each window (margin already removed)
    hmax: float
    shade: torch.Tensor        # [1, 5, S, S] normal xyz, detail (height minus local mean), support
    material: torch.Tensor     # [S*S] long
    textures: list = field(default_factory=list)  # noise tiles [1, 1, T, T]


def _scene(world: World) -> _RenderScene:
    cache = world.__dict__.get("_render_scene")
    if cache is not None:
        return cache
    S, res = world.size, world.resolution
    vis = world.visible_height.float().contiguous()
    sup = world.support_height.float().contiguous()
    clear, radii = [], []
    for cells in (4, 16, 64):  # square windows of half-size 0.4, 1.6, 6.4 m at 0.1 m
        k = 2 * cells + 1
        padded = F.pad(vis[None, None], (cells,) * 4, mode="replicate")
        win = F.max_pool2d(F.max_pool2d(padded, (k, 1), 1), (1, k), 1)[0, 0]  # separable square max
        clear.append(win)
        # nearest sampling: the point is within half a cell of the window centre, and bilinear
        # heights use the nodes within one cell of a point: 1.5 cells of margin
        radii.append((cells - 1.5) * res)
    gi = torch.zeros_like(vis)
    gj = torch.zeros_like(vis)
    gi[1:-1] = (vis[2:] - vis[:-2]) / (2 * res)
    gj[:, 1:-1] = (vis[:, 2:] - vis[:, :-2]) / (2 * res)
    n = torch.stack([-gi, -gj, torch.ones_like(vis)])
    n = n / n.norm(dim=0, keepdim=True)
    local = F.avg_pool2d(F.pad(vis[None, None], (2, 2, 2, 2), mode="replicate"), 5, 1)[0, 0]
    gen = torch.Generator().manual_seed(1234 + int(world.seed))
    textures = []
    for cells in (16, 64, 256):  # three noise tiles, wrapped, 512 texels each
        c = torch.randn(1, 1, cells, cells, generator=gen)
        c = F.pad(c, (2, 2, 2, 2), mode="circular")
        up = F.interpolate(c, scale_factor=512 // cells, mode="bicubic", align_corners=False)[0, 0]
        o = 2 * (512 // cells)
        t = up[o:o + 512, o:o + 512]
        textures.append(((t - t.mean()) / t.std()).contiguous())
    sc = _RenderScene(world, torch.stack([vis, sup])[None].contiguous(), torch.stack(clear)[None].contiguous(),
                      tuple(radii), float(vis.max()),
                      torch.cat([n, (vis - local)[None], sup[None]])[None].contiguous(),
                      world.material.flatten().contiguous(), textures)
    world.__dict__["_render_scene"] = sc
    return sc


def _sample(maps: torch.Tensor, L2: float, x: torch.Tensor, y: torch.Tensor, mode: str = "bilinear") -> torch.Tensor:
    """Sample ``maps [1, C, S, S]`` (grid convention, origin-centred, half-size ``L2`` m) at x, y ``[N]`` -> ``[C, N]``.

    Cell centres are the interpolation nodes (``align_corners=False``), edges clamped.
    grid_sample's last grid coordinate indexes rows (our i, along x), the first columns (j, along y).
    """
    g = torch.stack([y, x], -1).mul_(1.0 / L2)[None, None]
    return F.grid_sample(maps, g, mode=mode, padding_mode="border", align_corners=False)[0, :, 0]


def _height(sc: _RenderScene, x, y, frac=None):
    """Visible height (or ``sup + frac (vis - sup)`` when ``frac [N]`` is given) at x, y (bilinear, clamped)."""
    L2 = sc.world.grid.half_length
    if frac is None:
        return _sample(sc.surf[:, :1], L2, x, y)[0]
    vs = _sample(sc.surf, L2, x, y)
    return vs[1] + frac * (vs[0] - vs[1])


def raycast(world: World, origins: torch.Tensor, dirs: torch.Tensor, max_range: float = 60.0,
            min_range: float = 0.05, frac: torch.Tensor | None = None, rel_step: float = 0.03,
            min_step: float = 0.05) -> torch.Tensor:
    """Distance along each ray to the visible surface.

    Args:
        origins: ``[N, 3]`` m world. dirs: ``[N, 3]`` unit directions.
        max_range, min_range: m; rays start at ``min_range``.
        frac: optional ``[N]`` in [0, 1]: march against ``support + frac (visible − support)`` instead
            (0 = the support itself; used for lidar beams that pass into vegetation).
        rel_step, min_step: sampling step ``max(min_step, rel_step * t)`` m where no skip is safe.

    Returns:
        ``t [N]`` m, ``inf`` where nothing is hit within ``max_range`` (sky, or leaving the world).

    Empty-space skipping [choice]: ``clear`` maps hold the max visible height within 0.4, 1.6 and
    6.4 m (square windows) of each cell; while the ray is above such a max it may advance until it
    either leaves the window horizontally or descends to the max, whichever comes first.
    """
    sc = _scene(world)
    L2 = world.grid.half_length
    N = origins.shape[0]
    t_out = torch.full((N,), float("inf"))
    d = dirs.float()
    # packed state [11, N] (rows contiguous, one index_select per compaction):
    # o(3) d(3) t(1) 1/|d_xy|(1) 1/max(-dz,eps)(1) id(1) frac(1)
    if N >= 2**24:
        raise ShapeError(f"raycast: at most {2**24 - 1} rays per call, got {N}")
    st = torch.cat([origins.float().T, d.T, torch.full((1, N), float(min_range)),
                    1.0 / d[:, :2].norm(dim=-1)[None].clamp_min(1e-6),
                    1.0 / (-d[:, 2])[None].clamp_min(1e-6),
                    torch.arange(N, dtype=torch.float32)[None],  # exact below 2^24 rays
                    torch.zeros(1, N) if frac is None else frac.float()[None]], 0).contiguous()
    t_prev = st[6].clone()
    radii = torch.tensor(sc.clear_radii)[:, None]
    use_frac = frac is not None
    with torch.no_grad():
        for _ in range(4000):
            if st.shape[1] == 0:
                break
            o, dd, t = st[0:3], st[3:6], st[6]
            p = torch.addcmul(o, t[None], dd)
            pz = p[2]
            fr = st[10] if use_frac else None
            hit = pz <= _height(sc, p[0], p[1], fr)
            outside = (p[:2].abs().amax(0) > L2) | (t > max_range) | ((dd[2] >= 0) & (pz > sc.hmax))
            if bool(hit.any()):
                hidx = torch.nonzero(hit).squeeze(1)
                hi_, lo_ = t[hidx], t_prev[hidx]
                oh, dh = o[:, hidx], dd[:, hidx]
                fh = fr[hidx] if use_frac else None
                for _ in range(7):
                    mid = 0.5 * (lo_ + hi_)
                    q = torch.addcmul(oh, mid[None], dh)
                    below = q[2] <= _height(sc, q[0], q[1], fh)
                    hi_ = torch.where(below, mid, hi_)
                    lo_ = torch.where(below, lo_, mid)
                t_out[st[9, hidx].long()] = hi_
            done = hit | outside
            if bool(done.any()):
                keep = torch.nonzero(~done).squeeze(1)
                st, p = st.index_select(1, keep), p.index_select(1, keep)
                if st.shape[1] == 0:
                    break
                t, pz = st[6], p[2]
            # empty-space skip: above the window max, advance until leaving the window or reaching the max
            cl = _sample(sc.clear, L2, p[0], p[1], mode="nearest")  # [3, N]
            safe = torch.minimum(radii * st[7], (pz - cl) * st[8]).amax(0)  # < 0 where below every max
            fine = (rel_step * t).clamp_min(min_step)
            t_prev = t.clone()
            st[6] = t + torch.maximum(fine, safe)
    return t_out


# --------------------------------------------------------------------------------------------
# appearance


def _tex(tile: torch.Tensor, x, y, scale: float):
    """Wrapped nearest lookup of a noise tile at world x, y (m) with ``scale`` m per texel."""
    T = tile.shape[0]
    i = torch.remainder((x / scale).floor().long(), T)
    j = torch.remainder((y / scale).floor().long(), T)
    return tile.reshape(-1)[i * T + j]


def _tex_bilinear(tile: torch.Tensor, x, y, scale: float):
    T = tile.shape[0]
    fx, fy = x / scale, y / scale
    x0, y0 = fx.floor(), fy.floor()
    a, b = fx - x0, fy - y0
    i0 = torch.remainder(x0.long(), T)
    j0 = torch.remainder(y0.long(), T)
    i1 = torch.remainder(i0 + 1, T)
    j1 = torch.remainder(j0 + 1, T)
    f = tile.reshape(-1)
    return ((f[i0 * T + j0] * (1 - b) + f[i0 * T + j1] * b) * (1 - a) + (f[i1 * T + j0] * (1 - b) + f[i1 * T + j1] * b) * a)


@dataclass(frozen=True)
class RenderConfig:
    """Look of the rendered images.

    Attributes:
        sun_azimuth, sun_elevation: rad, direction towards the sun (world frame).
        ambient, diffuse: light terms (Lambertian).
        haze_distance: m, e-folding distance of the distance haze.
        max_range: m, rays beyond it show haze/sky.
        sensor_noise: std of per-pixel noise, 0..1 units.
    """

    sun_azimuth: float = 0.8
    sun_elevation: float = 0.75
    ambient: float = 0.38
    diffuse: float = 0.75
    haze_distance: float = 45.0
    max_range: float = 45.0
    sensor_noise: float = 0.012


def _sun(cfg: RenderConfig) -> torch.Tensor:
    ce = math.cos(cfg.sun_elevation)
    return torch.tensor([ce * math.cos(cfg.sun_azimuth), ce * math.sin(cfg.sun_azimuth), math.sin(cfg.sun_elevation)])


def _shade(world: World, p: torch.Tensor, d: torch.Tensor, t: torch.Tensor, cfg: RenderConfig,
           gen: torch.Generator) -> torch.Tensor:
    """Colour ``[N, 3]`` 0..1 of rays ``d [N, 3]`` hitting at ``p [N, 3]`` (``t`` inf = sky)."""
    sun = _sun(cfg)
    out = _sky(d, sun)
    hit = torch.isfinite(t)
    if bool(hit.any()):
        out[hit] = _surface_colour(world, p[hit], d[hit], t[hit], cfg, sun)
    if cfg.sensor_noise > 0:
        out = out + cfg.sensor_noise * torch.randn(d.shape[0], 3, generator=gen)
    return out.clamp(0, 1)


_SKY_HORIZON = (0.78, 0.83, 0.88)
_SKY_ZENITH = (0.33, 0.52, 0.82)


def _sky(d: torch.Tensor, sun: torch.Tensor) -> torch.Tensor:
    """Sky colour ``[N, 3]`` along ``d``: horizon to zenith gradient plus the sun's glow."""
    horizon, zenith = torch.tensor(_SKY_HORIZON), torch.tensor(_SKY_ZENITH)
    s = d[:, 2].clamp(-1, 1).clamp_min(0)[:, None] ** 0.6
    sky = horizon * (1 - s) + zenith * s
    return sky + 0.25 * torch.clamp((d @ sun - 0.97) / 0.03, 0, 1)[:, None] ** 2


def _surface_colour(world: World, ph: torch.Tensor, d: torch.Tensor, t: torch.Tensor, cfg: RenderConfig,
                    sun: torch.Tensor) -> torch.Tensor:
    """Colour ``[M, 3]`` of the surface hit at ``ph [M, 3]`` by rays ``d`` at distance ``t``: the material's
    pattern, Lambert light, a specular glint on mud, and haze towards the horizon colour."""
    sc = _scene(world)
    x, y, z = ph[:, 0], ph[:, 1], ph[:, 2]
    m = world.cell_value("material", x, y)
    sh = _sample(sc.shade, world.grid.half_length, x, y)  # [5, N]
    nrm = sh[:3].T
    nrm = nrm / nrm.norm(dim=-1, keepdim=True).clamp_min(1e-6)
    t0, t1, t2 = sc.textures
    tex = {"low": _tex_bilinear(t0, x, y, 0.12),      # ~1-2 m blotches
           "mid": _tex_bilinear(t1, x, y, 0.02),      # ~0.3 m
           "fine": _tex(t2, x, y, 0.01),              # ~1-3 cm grain (nearest: sharp)
           "fine2": _tex(t2, y * 1.7 + 3.1, x * 1.7, 0.006)}
    a, br = _material_pattern(m, x, y, z, nrm, sh[3], z - sh[4], tex)
    a = a.clamp(0, 1)[:, None]
    col = material_table("color")[m] * (1 - a) + material_table("color_alt")[m] * a
    col = col * br.clamp(0.3, 1.6)[:, None]
    lam = (nrm @ sun).clamp_min(0)
    light = cfg.ambient + cfg.diffuse * lam
    col = col * light[:, None]
    # wet mud: a little Blinn-Phong specular
    hvec = sun[None] - d
    hvec = hvec / hvec.norm(dim=-1, keepdim=True)
    spec = (nrm * hvec).sum(-1).clamp_min(0) ** 40 * (m == MUD).float() * (0.5 + 0.5 * tex["low"]).clamp(0, 1)
    col = col + 0.5 * spec[:, None]
    fog = torch.exp(-t / cfg.haze_distance)[:, None]
    return col * fog + torch.tensor(_SKY_HORIZON) * (1 - fog)


def _material_pattern(m, x, y, z, nrm, detail, depth, tex: dict):
    """Per-material pattern of the surface points: the blend factor ``a`` between the material's base and
    alternative colour, and the brightness ``br`` (``depth``: height above the support, vegetation)."""
    low, mid, fine, fine2 = tex["low"], tex["mid"], tex["fine"], tex["fine2"]
    a = torch.zeros_like(x)
    br = torch.ones_like(x)
    # soil: blotchy earth with light pebbles
    sel = m == SOIL
    a = torch.where(sel, 0.5 + 0.35 * low + 0.15 * mid, a)
    br = torch.where(sel, 1 + 0.10 * fine + 0.25 * (fine2 > 1.6).float(), br)
    # grass: strong blade grain, yellow tips, dark between blades
    sel = m == GRASS
    a = torch.where(sel, 0.45 + 0.25 * low + 0.35 * fine + 2.0 * detail, a)
    br = torch.where(sel, 0.8 + 0.25 * fine2.clamp(-2, 2) + 0.6 * depth.clamp(0, 0.6), br)
    # bush: dark leafy clumps with deep gaps
    sel = m == BUSH
    leaves = (mid + 0.6 * fine)
    a = torch.where(sel, 0.5 + 0.4 * leaves, a)
    br = torch.where(sel, 0.75 + 0.22 * leaves.clamp(-2, 2) + 0.2 * (depth / 1.2).clamp(0, 1), br)
    # mud: smooth, dark, wet patches (low texture contrast), specular glints below
    sel = m == MUD
    a = torch.where(sel, 0.5 + 0.45 * low, a)
    br = torch.where(sel, 0.95 + 0.04 * fine, br)
    # rock: grey with dark ridged cracks and speckle
    sel = m == ROCK
    cracks = (1 - 3 * mid.abs()).clamp(0, 1)
    a = torch.where(sel, 0.3 + 0.3 * low + 0.6 * cracks, a)
    br = torch.where(sel, 1.0 + 0.12 * fine - 0.35 * cracks, br)
    # log: bark with stripes along its axis (stripes follow the lateral slope direction)
    sel = m == LOG
    ang = torch.atan2(nrm[:, 1], nrm[:, 0])
    bark = torch.sin(60 * (x * torch.cos(ang) + y * torch.sin(ang)) + 3 * mid)
    a = torch.where(sel, 0.5 + 0.4 * bark, a)
    br = torch.where(sel, 0.9 + 0.15 * fine, br)
    # wall: concrete blocks with mortar lines (0.25 m courses, 0.5 m blocks)
    sel = m == WALL
    course = torch.remainder(z / 0.25, 1.0)
    along = torch.remainder((x + y) / 0.5 + 0.5 * torch.floor(z / 0.25), 1.0)
    mortar = ((course < 0.08) | (along < 0.05)).float()
    a = torch.where(sel, 0.3 + 0.2 * low + 0.6 * mortar, a)
    br = torch.where(sel, 1.0 + 0.06 * fine - 0.3 * mortar, br)
    return a, br


def render_cameras(world: World, T_world_base, rig: CameraRig | None = None, config: RenderConfig | None = None,
                   seed: int = 0, threads: int | None = 1) -> dict:
    """Render every camera of ``rig`` at the robot pose ``T_world_base [4, 4]``.

    ``threads``: torch intra-op threads while rendering (see :func:`intra_op_threads`).

    Returns:
        ``{camera name: uint8 [H, W, 3]}`` numpy images.
    """
    with intra_op_threads(threads):
        return _render_cameras(world, T_world_base, rig, config, seed)


def _render_cameras(world, T_world_base, rig, config, seed):
    rig = rig or default_rig()
    cfg = config or RenderConfig()
    T = torch.as_tensor(T_world_base, dtype=torch.float32)
    if T.shape != (4, 4):
        raise ShapeError(f"T_world_base must have shape [4, 4], got {list(T.shape)}")
    origins, dirs, sizes = [], [], []
    for cam in rig.cameras:
        Twc = T @ cam.T_base_camera
        r = cam.rays() @ Twc[:3, :3].T
        origins.append(Twc[:3, 3].expand_as(r))
        dirs.append(r)
        sizes.append(r.shape[0])
    o = torch.cat(origins)
    d = torch.cat(dirs)
    t = raycast(world, o, d, max_range=cfg.max_range, min_range=0.05)
    p = o + torch.where(torch.isfinite(t), t, torch.zeros_like(t))[:, None] * d
    gen = torch.Generator().manual_seed(int(seed))
    col = _shade(world, p, d, t, cfg, gen)
    out = {}
    for cam, chunk in zip(rig.cameras, torch.split(col, sizes)):
        out[cam.name] = (chunk.reshape(cam.height, cam.width, 3) * 255 + 0.5).to(torch.uint8).numpy()
    return out


# --------------------------------------------------------------------------------------------
# lidar


@dataclass(frozen=True)
class LidarConfig:
    """Ouster-like spinning lidar (defaults: an OS0-like 32 x 1024 scan, 90 deg vertical field of view).

    Attributes:
        beams: vertical channels. azimuths: columns per revolution.
        vfov: (min, max) elevation, deg. max_range / min_range: m.
        range_noise: std of Gaussian range noise, m. dropout: probability of a missing return.
    """

    beams: int = 32
    azimuths: int = 1024
    vfov: tuple = (-45.0, 45.0)
    max_range: float = 50.0
    min_range: float = 0.3
    range_noise: float = 0.02
    dropout: float = 0.01


def lidar_rays(config: LidarConfig) -> tuple:
    """Unit directions ``[beams*azimuths, 3]`` in the lidar frame and ring index ``[beams*azimuths]``."""
    el = torch.deg2rad(torch.linspace(config.vfov[0], config.vfov[1], config.beams))
    az = torch.arange(config.azimuths) * (2 * math.pi / config.azimuths)
    E, A = torch.meshgrid(el, az, indexing="ij")
    d = torch.stack([torch.cos(E) * torch.cos(A), torch.cos(E) * torch.sin(A), torch.sin(E)], -1).reshape(-1, 3)
    ring = torch.arange(config.beams)[:, None].expand(-1, config.azimuths).reshape(-1)
    return d, ring


def lidar_scan(world: World, T_world_base, T_base_lidar=None, config: LidarConfig | None = None,
               seed: int = 0, threads: int | None = 1) -> np.ndarray:
    """One lidar revolution at the robot pose ``T_world_base [4, 4]`` (no motion distortion).

    Beams hit the visible surface; a beam hitting vegetation passes into it with the material's
    ``lidar_pass`` probability and returns from a random depth in the layer or (half of those)
    from the support itself.

    Returns:
        structured numpy array with fields ``x, y, z, intensity`` (float32, lidar frame, m) and
        ``ring`` (uint16) of the returns (no-returns dropped).
    """
    with intra_op_threads(threads):
        return _lidar_scan(world, T_world_base, T_base_lidar, config, seed)


def _lidar_scan(world, T_world_base, T_base_lidar, config, seed):
    cfg = config or LidarConfig()
    gen = torch.Generator().manual_seed(int(seed))
    T = torch.as_tensor(T_world_base, dtype=torch.float32)
    if T.shape != (4, 4):
        raise ShapeError(f"T_world_base must have shape [4, 4], got {list(T.shape)}")
    Tbl = default_rig().T_base_lidar if T_base_lidar is None else torch.as_tensor(T_base_lidar, dtype=torch.float32)
    Twl = T @ Tbl
    dl, ring = lidar_rays(cfg)
    d = dl @ Twl[:3, :3].T
    o = Twl[:3, 3].expand_as(d)
    t = raycast(world, o, d, max_range=cfg.max_range, min_range=cfg.min_range)
    hit = torch.isfinite(t)
    p = o + torch.where(hit, t, torch.zeros_like(t))[:, None] * d
    m = world.cell_value("material", p[:, 0], p[:, 1])
    pass_p = material_table("lidar_pass")[m]
    passes = hit & (torch.rand(t.shape, generator=gen) < pass_p)
    if bool(passes.any()):
        idx = torch.nonzero(passes).squeeze(1)
        u = torch.rand(idx.shape, generator=gen)
        frac = torch.where(u < 0.5, torch.zeros_like(u), torch.rand(idx.shape, generator=gen) * 0.9)
        # continue from just before the visible hit, against the lowered surface
        t2 = raycast(world, p[idx] - 0.01 * d[idx], d[idx], max_range=cfg.max_range, min_range=0.0, frac=frac)
        ok = torch.isfinite(t2)
        t[idx[ok]] = t[idx[ok]] - 0.01 + t2[ok]
        p = o + torch.where(hit, t, torch.zeros_like(t))[:, None] * d
        m = world.cell_value("material", p[:, 0], p[:, 1])
    keep = hit & (torch.rand(t.shape, generator=gen) >= cfg.dropout)
    rng = t + cfg.range_noise * torch.randn(t.shape, generator=gen)
    pts = dl[keep] * rng[keep, None]
    nrm = _sample(_scene(world).shade[:, :3], world.grid.half_length, p[keep, 0], p[keep, 1]).T
    cos = (-(d[keep] * nrm).sum(-1)).clamp(0.05, 1)
    inten = 100.0 * material_table("reflectivity")[m[keep]] * cos / (1 + 0.02 * t[keep])
    out = np.zeros(int(keep.sum()), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4"),
                                            ("ring", "<u2")])
    out["x"], out["y"], out["z"] = (pts[:, k].numpy() for k in range(3))
    out["intensity"] = inten.numpy()
    out["ring"] = ring[keep].numpy().astype(np.uint16)
    return out

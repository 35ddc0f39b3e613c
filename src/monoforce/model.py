"""The grey-box MonoForce model: terrain encoder (black box) + robot + differentiable physics (white box).

::

    model = MonoForce.from_checkpoint("synthetic")        # the checkpoint shipped with the package
    maps = model.predict_terrain(batch)                   # dict of [B, H, W] maps, map frame
    out = model.predict(batch, controls)                  # maps + Trajectory + contact forces

``batch`` is a collated batch of :class:`monoforce.data.Sample` (a dict or an
object with attributes) or a single ``Sample`` (a batch dimension is added).
Fields used: ``images [B,C,3,h,w] 0..1``, ``intrinsics [B,C,3,3]``,
``distortion [B,C,5]``, ``cam_to_base [B,C,4,4]``, ``base_to_map [B,4,4]``,
optional ``post_rot [B,C,3,3]`` / ``post_tran [B,C,3]`` (image augmentation;
identity when absent) or an explicit ``cam_to_map [B,C,4,4]``.

Checkpoints (see docs/training.md) hold the encoder weights and config, the
robot name and the grid, so the model is rebuilt exactly as it was trained (a grid or robot
that silently differs between training and prediction gives plausible but wrong terrain).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import torch
from torch import nn

from .errors import ConfigError, DataFormatError, ShapeError
from .geometry import GridSpec
from .utils.batch import batch_field

CHECKPOINT_FORMAT = "monoforce-checkpoint"
CHECKPOINT_VERSION = 1
SHIPPED_CHECKPOINTS = {"synthetic": "assets/checkpoints/monoforce_synthetic.pt"}
MAP_NAMES = ("height_geom", "height_diff", "height_terrain", "stiffness", "damping", "friction")


def shipped_checkpoint_path(name: str = "synthetic") -> Path:
    """Path of a checkpoint shipped inside the package (``"synthetic"``)."""
    if name not in SHIPPED_CHECKPOINTS:
        raise ConfigError(f"checkpoint name must be one of {sorted(SHIPPED_CHECKPOINTS)} or a path, got {name!r}")
    return Path(__file__).resolve().parent / SHIPPED_CHECKPOINTS[name]


def _batched(x: torch.Tensor | None, dims: int):
    """Add the batch dimension to a single sample's tensor (``dims`` = dims of the batched tensor)."""
    if x is None or x.dim() == dims:
        return x
    if x.dim() == dims - 1:
        return x.unsqueeze(0)
    raise ShapeError(f"expected a tensor with {dims} (batched) or {dims - 1} dims, got shape {list(x.shape)}")


def encoder_inputs(batch, device=None, dtype=torch.float32) -> dict[str, torch.Tensor]:
    """The encoder's keyword arguments from a batch (or a single Sample).

    Returns ``images [B,C,3,h,w]``, ``intrinsics [B,C,3,3]``, ``distortion [B,C,5]``,
    ``cam_to_map [B,C,4,4]`` (= ``base_to_map @ cam_to_base``), ``post_rot [B,C,3,3]``,
    ``post_tran [B,C,3]``.
    """
    images = _batched(batch_field(batch, "images"), 5)
    if images is None:
        raise DataFormatError("batch has no 'images' field [B, C, 3, h, w]")
    B, C = images.shape[:2]
    intrinsics = _batched(batch_field(batch, "intrinsics"), 4)
    distortion = _batched(batch_field(batch, "distortion"), 3)
    cam_to_map = _batched(batch_field(batch, "cam_to_map"), 4)
    if cam_to_map is None:
        cam_to_base = _batched(batch_field(batch, "cam_to_base"), 4)
        base_to_map = _batched(batch_field(batch, "base_to_map"), 3)
        if cam_to_base is None:
            raise DataFormatError("batch needs 'cam_to_map' or 'cam_to_base' [B, C, 4, 4]")
        cam_to_map = cam_to_base if base_to_map is None else base_to_map[:, None] @ cam_to_base
    if distortion is None:
        distortion = torch.zeros(B, C, 5, dtype=intrinsics.dtype, device=intrinsics.device)
    post_rot = _batched(batch_field(batch, "post_rot"), 4)
    post_tran = _batched(batch_field(batch, "post_tran"), 3)
    if post_rot is None:
        post_rot = torch.eye(3, dtype=intrinsics.dtype, device=intrinsics.device).expand(B, C, 3, 3)
    if post_tran is None:
        post_tran = torch.zeros(B, C, 3, dtype=intrinsics.dtype, device=intrinsics.device)
    out = dict(images=images, intrinsics=intrinsics, distortion=distortion, cam_to_map=cam_to_map,
               post_rot=post_rot, post_tran=post_tran)
    return {k: v.to(device=device, dtype=dtype) for k, v in out.items()}


@dataclass
class Prediction:
    """Output of :meth:`MonoForce.predict`.

    Attributes:
        maps: ``{name: [B, H, W]}`` — ``height_geom`` m, ``height_diff`` m (>= 0),
            ``height_terrain`` m, ``stiffness`` s^-2, ``damping`` s^-1, ``friction`` (map frame).
        terrain: the ``monoforce.Terrain`` simulated on (H_t and the properties).
        trajectory: the simulated ``monoforce.physics.Trajectory`` (``t [T]``, ``x [B,T,3]``, ...).
        contact_forces: ``[B, T, N, 3]`` N per robot point (world/map frame), or None if the
            physics did not return them.
    """

    maps: dict[str, torch.Tensor]
    terrain: Any
    trajectory: Any
    contact_forces: torch.Tensor | None


def build_encoder(encoder_config: dict) -> nn.Module:
    """``monoforce.encoder.TerrainEncoder`` from an ``EncoderConfig`` dict (unknown keys -> ConfigError)."""
    from .encoder import EncoderConfig, TerrainEncoder

    cfg = EncoderConfig.from_dict(dict(encoder_config)) if isinstance(encoder_config, dict) else encoder_config
    return TerrainEncoder(with_physics_properties(cfg))


def with_physics_properties(cfg):
    """``cfg`` (an ``EncoderConfig``) with the physics' property ranges and firm-ground defaults filled in
    where it leaves them unset: the one table is ``monoforce.physics.PROPERTY_RANGES``, and the encoder,
    which knows no physics, receives it here."""
    import dataclasses

    from .encoder.config import PROPERTY_NAMES
    from .physics import terrain as pt

    changes = {}
    if cfg.property_ranges is None:
        changes["property_ranges"] = {k: tuple(float(v) for v in pt.PROPERTY_RANGES[k]) for k in PROPERTY_NAMES}
    if cfg.property_init is None:
        changes["property_init"] = {"stiffness": float(pt.DEFAULT_STIFFNESS), "damping": float(pt.DEFAULT_DAMPING),
                                    "friction": float(pt.DEFAULT_FRICTION)}
    return dataclasses.replace(cfg, **changes) if changes else cfg


class MonoForce(nn.Module):
    """Encoder + robot + physics.

    Args:
        encoder: module called as ``encoder(images, intrinsics, distortion, cam_to_map, post_rot,
            post_tran)`` returning a dict of the :data:`MAP_NAMES` maps ``[B, H, W]``.
        robot: ``monoforce.Robot`` or a preset name.
        grid: the map grid (must match the encoder's output size).
        dt: physics step, s.
        encoder_config: the dict the encoder was built from (stored in checkpoints).
        image_size: ``(h, w)`` px the encoder expects (stored in checkpoints).
        simulate_kwargs: extra keyword arguments for ``monoforce.simulate``.
    """

    def __init__(self, encoder: nn.Module, robot, grid: GridSpec, dt: float = 0.01,
                 encoder_config: dict | None = None, image_size=None, simulate_kwargs: dict | None = None):
        super().__init__()
        self.encoder = encoder
        # a preset name is resolved on first use, so terrain prediction does not need the physics
        self._robot = None if isinstance(robot, str) else robot
        self.robot_name = robot if isinstance(robot, str) else getattr(robot, "name", None)
        self.grid = grid
        self.dt = float(dt)
        self.encoder_config = dict(encoder_config or {})
        self.image_size = None if image_size is None else tuple(int(s) for s in image_size)
        self.simulate_kwargs = dict(simulate_kwargs or {})
        # {property: (lo, hi)} that terrain() clamps into: set by from_checkpoint for a checkpoint whose
        # heads predict outside the physics' PROPERTY_RANGES (None: nothing to clamp)
        self.clamp_properties = None

    @property
    def robot(self):
        """The ``monoforce.Robot`` (a preset is built on first access)."""
        if self._robot is None:
            from .physics import Robot

            self._robot = Robot.preset(self.robot_name)
        return self._robot

    # ------------------------------------------------------------------ terrain
    def predict_terrain(self, batch, encoder: Callable | None = None) -> dict[str, torch.Tensor]:
        """Terrain maps ``{name: [B, H, W]}`` (map frame) from the batch's images and calibration.

        ``encoder`` replaces ``self.encoder`` for the call (the trainer passes its DDP wrapper).
        """
        p = next(self.encoder.parameters(), None)
        device = p.device if p is not None else None
        dtype = p.dtype if p is not None and p.is_floating_point() else torch.float32
        maps = (encoder or self.encoder)(**encoder_inputs(batch, device=device, dtype=dtype))
        size = self.grid.size
        for name in MAP_NAMES:
            if name not in maps:
                raise ShapeError(f"encoder output lacks {name!r}; it returned {sorted(maps)}")
            if tuple(maps[name].shape[-2:]) != (size, size):
                raise ShapeError(f"encoder output {name} must be [B, {size}, {size}] (the model grid), "
                                 f"got {list(maps[name].shape)}")
        return maps

    def terrain(self, maps: dict[str, torch.Tensor]):
        """``monoforce.Terrain`` from predicted maps: support height H_t and the three properties."""
        from .physics import Terrain

        props = {k: maps[k] for k in ("stiffness", "damping", "friction")}
        for name, (lo, hi) in (self.clamp_properties or {}).items():
            props[name] = props[name].clamp(lo, hi)
        return Terrain(maps["height_terrain"], resolution=self.grid.resolution, **props)

    # ------------------------------------------------------------------ physics
    def simulate(self, terrain, controls: torch.Tensor, state=None, dt: float | None = None, **kwargs):
        """``monoforce.simulate`` with this model's robot, dt and simulate_kwargs."""
        from .physics import simulate

        opts = dict(self.simulate_kwargs)
        opts.update(kwargs)
        return simulate(self.robot_for(controls), terrain, controls, dt=self.dt if dt is None else dt,
                        state=state, **opts)

    def robot_for(self, like: torch.Tensor):
        """The robot on ``like``'s device and float dtype (cached; Robot is not an nn.Module)."""
        key = (like.device, like.dtype)
        if getattr(self, "_robot_key", None) != key:
            self._robot_cached = self.robot.to(device=like.device, dtype=like.dtype)
            self._robot_key = key
        return self._robot_cached

    def predict(self, batch, controls: torch.Tensor, state=None, dt: float | None = None,
                contact_forces: bool = True, **simulate_kwargs) -> Prediction:
        """Terrain maps, the trajectory driven by ``controls`` and the contact forces.

        Args:
            batch: collated batch or one Sample (images + calibration).
            controls: ``[B, T, 2]`` (v m/s, ω rad/s) per physics step (``[T, 2]`` is broadcast
                over the batch), or track speeds with ``control_mode="tracks"``.
            state: initial ``monoforce.physics.State``; None = at rest on the predicted terrain
                at the map origin heading +x (``monoforce.physics.initial_state``).
            dt: physics step, s (default: the model's).
            contact_forces: ask the physics for per-point contact forces.
        """
        maps = self.predict_terrain(batch)
        B = maps["height_terrain"].shape[0]
        dtype = maps["height_terrain"].dtype
        controls = torch.as_tensor(controls, dtype=dtype, device=maps["height_terrain"].device)
        if controls.dim() == 2:
            controls = controls.expand(B, *controls.shape)
        terrain = self.terrain(maps)
        if state is None:
            from .physics import initial_state

            state = initial_state(self.robot_for(controls), terrain)
        if contact_forces:
            simulate_kwargs.setdefault("return_contacts", True)
        traj = self.simulate(terrain, controls, state=state, dt=dt, **simulate_kwargs)
        return Prediction(maps=maps, terrain=terrain, trajectory=traj,
                          contact_forces=getattr(traj, "contact_forces", None))

    # ------------------------------------------------------------------ checkpoints
    def checkpoint_payload(self, weights_dtype: torch.dtype | None = None) -> dict:
        """What a checkpoint stores about the model (weights + everything needed to rebuild it)."""
        state = self.encoder.state_dict()
        if weights_dtype is not None:
            state = {k: (v.to(weights_dtype) if v.is_floating_point() else v) for k, v in state.items()}
        return {
            "format": CHECKPOINT_FORMAT,
            "version": CHECKPOINT_VERSION,
            "model": state,
            "weights_dtype": str(weights_dtype or "as-trained").replace("torch.", ""),
            "encoder_config": self.encoder_config,
            "robot": self.robot_name,
            "grid": {"resolution": self.grid.resolution, "size": self.grid.size},
            "dt": self.dt,
            "image_size": list(self.image_size) if self.image_size else None,
            "simulate_kwargs": self.simulate_kwargs,
        }

    @classmethod
    def from_checkpoint(cls, path="synthetic", device="cpu", dtype=torch.float32, encoder_factory=None) -> "MonoForce":
        """Rebuild a model from a checkpoint written by ``monoforce train`` (or a shipped name).

        Args:
            path: checkpoint file, or ``"synthetic"`` for the one shipped with the package.
            device: where to put the model. dtype: float dtype of the weights (fp16-stored
                checkpoints are cast up).
            encoder_factory: callable(encoder_config dict) -> nn.Module (default
                :func:`build_encoder`); for tests with stand-in encoders.
        """
        ckpt = load_checkpoint(path, map_location="cpu")
        factory = encoder_factory or build_encoder
        enc_cfg = dict(ckpt["encoder_config"])
        if "pretrained" in enc_cfg:
            enc_cfg["pretrained"] = False  # the weights come from the checkpoint, not ImageNet
        encoder = factory(enc_cfg)
        state = {k: (v.to(dtype) if v.is_floating_point() else v) for k, v in ckpt["model"].items()}
        encoder.load_state_dict(state)
        clamp = _ranges_outside_physics(encoder, path)
        grid = GridSpec(**ckpt["grid"])
        model = cls(encoder, ckpt["robot"], grid, dt=ckpt.get("dt", 0.01), encoder_config=ckpt["encoder_config"],
                    image_size=ckpt.get("image_size"), simulate_kwargs=ckpt.get("simulate_kwargs"))
        model.checkpoint_info = {k: ckpt.get(k) for k in ("epoch", "step", "best_val", "val_metrics", "trained_on")}
        model.clamp_properties = clamp
        return model.to(device=device, dtype=dtype).eval()


def _ranges_outside_physics(encoder, path) -> dict | None:
    """The physics' ranges of the properties a loaded encoder can predict outside them, else None.

    The heads' ranges travel in the checkpoint (buffers); a checkpoint trained before the physics'
    ``PROPERTY_RANGES`` were narrowed predicts values that ``simulate`` refuses. Those are clamped
    into the physics' ranges by :meth:`MonoForce.terrain`, with a warning here.
    """
    heads = getattr(encoder, "heads", None)
    if heads is None or not hasattr(heads, "range_lo"):
        return None
    import warnings

    from .physics import PROPERTY_RANGES

    out = {}
    for k, name in enumerate(heads.names):
        lo, hi = (float(v) for v in PROPERTY_RANGES[name])
        clo, chi = float(heads.range_lo[k]), float(heads.range_hi[k])
        if clo < lo * (1 - 1e-6) or chi > hi * (1 + 1e-6):
            out[name] = (lo, hi)
            warnings.warn(f"checkpoint {str(path)!r} predicts {name} in [{clo:g}, {chi:g}], wider than the "
                          f"physics' PROPERTY_RANGES [{lo:g}, {hi:g}]: its maps are clamped into the physics' "
                          "range (retrain or fine-tune for the current physics)", stacklevel=3)
    return out or None


def load_checkpoint(path, map_location="cpu") -> dict:
    """Load and check a monoforce checkpoint (a path, or a shipped name such as ``"synthetic"``)."""
    if isinstance(path, str) and path in SHIPPED_CHECKPOINTS:
        path = shipped_checkpoint_path(path)
    path = Path(path)
    if not path.is_file():
        hint = ""
        if path == shipped_checkpoint_path("synthetic"):
            hint = " (the shipped checkpoint is missing; produce it with `python benchmarks/train.py --produce-checkpoint`)"
        raise DataFormatError(f"checkpoint file {str(path)!r} does not exist{hint}")
    from .utils.torchfile import load_torch_file

    # weights_only: a checkpoint is plain data (tensors, numbers, strings, lists, dicts); one carrying
    # pickled objects is refused (it could run code), a damaged one is a DataFormatError naming it
    ckpt = load_torch_file(path, "checkpoint", map_location=map_location)
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise DataFormatError(f"{str(path)!r} is not a monoforce checkpoint (format {CHECKPOINT_FORMAT!r} expected)")
    for key in ("model", "encoder_config", "robot", "grid"):
        if key not in ckpt:
            raise DataFormatError(f"checkpoint {str(path)!r} lacks {key!r}")
    return ckpt

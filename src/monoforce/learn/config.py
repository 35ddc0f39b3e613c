"""Training configuration: dataclasses with working defaults, loaded from YAML.

A config file is a YAML mapping whose keys mirror :class:`TrainConfig`; every
key is optional (the defaults train a small model on the synthetic world).
Unknown keys, wrong types and bad values raise :class:`monoforce.errors.ConfigError`
naming the dotted key (``optim.lr``), the file, what was expected and what was
found, with a "did you mean" hint for misspelled keys.

Shipped configs live in ``monoforce/configs/*.yaml``; ``load_config("default")``
(a bare name) loads one of those, anything else is a path.

Every field is documented in ``docs/training.md``.
"""
from __future__ import annotations

import dataclasses
import difflib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

import yaml

from ..errors import ConfigError

CONFIG_DIR = Path(__file__).resolve().parent.parent / "configs"


@dataclass
class GridConfig:
    """Map grid of the model (``monoforce.geometry.GridSpec``)."""

    resolution: float = 0.1  # m per cell
    size: int = 128  # cells per side

    def spec(self):
        from ..geometry import GridSpec

        return GridSpec(resolution=float(self.resolution), size=int(self.size))


@dataclass
class DataConfig:
    """Where the training data is and how samples are made.

    ``train`` / ``val`` entries are sequence folders or folders that hold
    sequence folders (one level down); relative paths are resolved against the
    config file's folder first, then the current directory.
    """

    train: list[str] = field(default_factory=lambda: ["data/world-rigid"])
    val: list[str] = field(default_factory=list)
    val_fraction: float = 0.2  # of the train sequences, used when `val` is empty
    horizon: float = 2.0  # s of future trajectory per sample (chunked for L_tau)
    image_size: list[int] = field(default_factory=lambda: [128, 192])  # [h, w] px fed to the encoder
    cameras: Optional[list[str]] = None  # camera names to use; None = all of the sequence
    batch_size: int = 4
    num_workers: int = 0
    max_samples: Optional[int] = None  # cap per split (first N after a fixed-seed shuffle); None = all
    augment: bool = True  # image augmentation (resize/crop/rotate with post-transforms) in training
    # cache the frozen trunk's features per image and augmentation variant (needs model.encoder.freeze_backbone)
    feature_cache: bool = False
    augment_variants: int = 4  # fixed augmentations per image when feature_cache is on
    dataset_kwargs: dict = field(default_factory=dict)  # extra keyword arguments for MonoforceDataset


@dataclass
class ModelConfig:
    """The grey-box model: terrain encoder + robot + differentiable physics."""

    robot: str = "marv"  # Robot.preset name (must match the data's robot)
    encoder: dict = field(default_factory=dict)  # fields of monoforce.encoder.EncoderConfig
    dt: float = 0.01  # physics step, s
    # extra keyword arguments of monoforce.simulate; "auto" substeps keep stiff predictions stable
    simulate_kwargs: dict = field(default_factory=lambda: {"substeps": "auto"})


@dataclass
class LossConfig:
    """L = L_t + lambda_g L_g (+ traj_weight L_tau during training)."""

    lambda_g: float = 1.0  # weight of the geometric loss L_g
    lambda_d: float = 0.01  # weight of the height-decrease penalty ||H_d||^2 inside L_t
    terrain_weight: float = 1.0  # weight of L_t (0 trains from lidar + trajectories only)
    traj_weight: float = 0.0  # weight of L_tau; 0 switches the physics loss off
    traj_chunk: float = 1.0  # s, length of the chunks L_tau simulates (paper: 1 s)
    traj_max_chunks: int = 2  # chunks per sample per step (from the start of the horizon)
    traj_rot_weight: float = 1.0  # weight of the rotation term (rad^2) against translation (m^2)
    footprint_weight: float = 0.0  # weight of L_f: H_g and H_t at the robot's ground contacts (0 = off)
    depth_weight: float = 0.0  # weight of L_depth: lidar points supervise the depth distributions (0 = off)
    smooth_weight: float = 0.0  # weight of L_s: total variation of H_g and H_t (0 = off; losses.smoothness_loss)


@dataclass
class OptimConfig:
    name: str = "adamw"  # adamw | adam | sgd
    lr: float = 1e-3
    trunk_lr_scale: float = 1.0  # a trained (unfrozen) ImageNet trunk learns at lr x this (fine-tuning: ~0.1)
    weight_decay: float = 1e-4
    momentum: float = 0.9  # sgd only
    grad_clip: Optional[float] = 5.0  # max global grad norm; null = off
    epochs: int = 20
    max_steps: Optional[int] = None  # stop after this many optimizer steps (overrides epochs when reached)
    scheduler: str = "cosine"  # cosine | constant | step
    warmup_steps: int = 0
    step_every_epochs: int = 10  # `step` scheduler: multiply lr by step_gamma every N epochs
    step_gamma: float = 0.1


@dataclass
class LogConfig:
    every_steps: int = 10  # train.csv row every N steps
    checkpoint_every_steps: int = 0  # also write last.pt every N steps (0 = at epoch ends only)
    tensorboard: str = "auto"  # auto (if installed) | on | off
    progress: bool = True  # tqdm progress bar


@dataclass
class TrainConfig:
    """Everything ``monoforce train`` needs. See docs/training.md."""

    seed: int = 0
    device: str = "auto"  # auto | cpu | cuda | cuda:N
    deterministic: bool = True  # torch.use_deterministic_algorithms (warn_only) + no cudnn benchmark
    threads: Optional[int] = None  # torch.set_num_threads; None = torch's default
    out_dir: str = "runs/default"
    init_from: Optional[str] = None  # checkpoint whose model weights start training (fine-tuning)
    resume: bool = True  # continue from out_dir/last.pt when it exists
    grid: GridConfig = field(default_factory=GridConfig)
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    log: LogConfig = field(default_factory=LogConfig)
    # folder the config file was loaded from (relative data paths resolve against it); not a YAML key
    base_dir: Optional[str] = field(default=None, metadata={"internal": True})

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d.pop("base_dir", None)
        return d

    def validate(self) -> "TrainConfig":
        _check_values(self)
        return self


# --------------------------------------------------------------------------- loading


def _public_fields(cls):
    return [f for f in dataclasses.fields(cls) if not f.metadata.get("internal")]


def _type_name(tp) -> str:
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


def _coerce(value, tp, key: str, source: str):
    """Check/convert ``value`` against annotation ``tp``; raise ConfigError naming ``key``."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        return _coerce(value, inner[0], key, source)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(f"{source}: '{key}' must be a mapping of {_type_name(tp)} fields, got {value!r}")
        return _from_dict(tp, value, prefix=key + ".", source=source)
    if tp is Any:
        return value
    if origin is list or tp is list:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{source}: '{key}' must be a list, got {type(value).__name__} {value!r}")
        if args:
            return [_coerce(v, args[0], f"{key}[{i}]", source) for i, v in enumerate(value)]
        return list(value)
    if origin is dict or tp is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{source}: '{key}' must be a mapping, got {type(value).__name__} {value!r}")
        return dict(value)
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{source}: '{key}' must be true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{source}: '{key}' must be an integer, got {type(value).__name__} {value!r}")
        return value
    if tp is float:
        if isinstance(value, str):  # YAML 1.1 reads "1e-3" as a string
            try:
                return float(value)
            except ValueError:
                pass
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{source}: '{key}' must be a number, got {type(value).__name__} {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{source}: '{key}' must be a string, got {type(value).__name__} {value!r}")
        return value
    return value


def _from_dict(cls, data: dict, prefix: str = "", source: str = "config"):
    fields = {f.name: f for f in _public_fields(cls)}
    hints = typing.get_type_hints(cls)
    unknown = [k for k in data if k not in fields]
    if unknown:
        k = unknown[0]
        close = difflib.get_close_matches(str(k), list(fields), n=1)
        hint = f"; did you mean '{prefix}{close[0]}'?" if close else ""
        raise ConfigError(
            f"{source}: unknown key '{prefix}{k}'{hint} (valid keys under "
            f"'{prefix.rstrip('.') or '<top level>'}': {', '.join(fields)})"
        )
    kwargs = {name: _coerce(value, hints[name], prefix + name, source) for name, value in data.items()}
    return cls(**kwargs)


_CHOICES = {
    "device": None,  # checked separately (cuda:N allowed)
    "optim.name": ("adamw", "adam", "sgd"),
    "optim.scheduler": ("cosine", "constant", "step"),
    "log.tensorboard": ("auto", "on", "off"),
}


def _check_values(cfg: TrainConfig, source: str = "config") -> None:
    def bad(key, want, got):
        raise ConfigError(f"{source}: '{key}' must be {want}, got {got!r}")

    dev = cfg.device
    if not (dev in ("auto", "cpu", "cuda") or (dev.startswith("cuda:") and dev[5:].isdigit())):
        bad("device", "one of auto, cpu, cuda, cuda:N", dev)
    for key, choices in _CHOICES.items():
        if choices is None:
            continue
        section, name = key.split(".")
        value = getattr(getattr(cfg, section), name)
        if value not in choices:
            bad(key, "one of " + ", ".join(choices), value)
    if not (cfg.grid.resolution > 0):
        bad("grid.resolution", "> 0 m", cfg.grid.resolution)
    if cfg.grid.size < 2:
        bad("grid.size", "an integer >= 2", cfg.grid.size)
    if len(cfg.data.image_size) != 2 or min(cfg.data.image_size) < 8:
        bad("data.image_size", "[h, w] with h, w >= 8 px", cfg.data.image_size)
    if cfg.data.batch_size < 1:
        bad("data.batch_size", "an integer >= 1", cfg.data.batch_size)
    if cfg.data.num_workers < 0:
        bad("data.num_workers", "an integer >= 0", cfg.data.num_workers)
    if not (0.0 <= cfg.data.val_fraction < 1.0):
        bad("data.val_fraction", "in [0, 1)", cfg.data.val_fraction)
    if not (cfg.data.horizon > 0):
        bad("data.horizon", "> 0 s", cfg.data.horizon)
    if not cfg.data.train:
        bad("data.train", "a non-empty list of sequence folders", cfg.data.train)
    if not (cfg.model.dt > 0):
        bad("model.dt", "> 0 s", cfg.model.dt)
    for name in ("lambda_g", "lambda_d", "terrain_weight", "traj_weight", "traj_rot_weight", "footprint_weight",
                 "depth_weight"):
        if getattr(cfg.loss, name) < 0:
            bad(f"loss.{name}", ">= 0", getattr(cfg.loss, name))
    if not (cfg.loss.traj_chunk > 0):
        bad("loss.traj_chunk", "> 0 s", cfg.loss.traj_chunk)
    if cfg.loss.traj_max_chunks < 1:
        bad("loss.traj_max_chunks", "an integer >= 1", cfg.loss.traj_max_chunks)
    if not (cfg.optim.lr > 0):
        bad("optim.lr", "> 0", cfg.optim.lr)
    if not (cfg.optim.trunk_lr_scale > 0):
        bad("optim.trunk_lr_scale", "> 0", cfg.optim.trunk_lr_scale)
    if cfg.optim.epochs < 1:
        bad("optim.epochs", "an integer >= 1", cfg.optim.epochs)
    if cfg.optim.max_steps is not None and cfg.optim.max_steps < 1:
        bad("optim.max_steps", "null or an integer >= 1", cfg.optim.max_steps)
    if cfg.optim.grad_clip is not None and not (cfg.optim.grad_clip > 0):
        bad("optim.grad_clip", "null or > 0", cfg.optim.grad_clip)
    if cfg.log.every_steps < 1:
        bad("log.every_steps", "an integer >= 1", cfg.log.every_steps)
    if cfg.data.augment_variants < 1:
        bad("data.augment_variants", "an integer >= 1", cfg.data.augment_variants)
    if cfg.data.feature_cache and not cfg.model.encoder.get("freeze_backbone", False):
        raise ConfigError(f"{source}: 'data.feature_cache' needs a frozen trunk (model.encoder.freeze_backbone: "
                          f"true): a trained trunk's features change every step")


def resolve_config_path(name_or_path) -> Path:
    """A bare name (``default``, ``pretrain_rigid``) -> the shipped config; else a path."""
    p = Path(name_or_path)
    if p.exists():
        return p
    shipped = CONFIG_DIR / (p.name if p.suffix else p.name + ".yaml")
    if p.parent == Path(".") and shipped.exists():
        return shipped
    available = ", ".join(sorted(q.stem for q in CONFIG_DIR.glob("*.yaml")))
    raise ConfigError(f"config {str(name_or_path)!r} is neither a file nor a shipped config (shipped: {available})")


def config_from_dict(data: dict | None, source: str = "config", base_dir=None) -> TrainConfig:
    """Build and validate a :class:`TrainConfig` from a (possibly partial) nested dict."""
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: top level must be a mapping of config keys, got {type(data).__name__}")
    cfg = _from_dict(TrainConfig, data, source=source)
    cfg.base_dir = None if base_dir is None else str(base_dir)
    _check_values(cfg, source)
    return cfg


def parse_override(text: str) -> tuple[list[str], Any]:
    """``"optim.lr=1e-4"`` -> (["optim", "lr"], 1e-4); the value is parsed as YAML."""
    if "=" not in text:
        raise ConfigError(f"override {text!r} must look like key.sub=value (e.g. optim.lr=1e-4)")
    key, value = text.split("=", 1)
    return key.strip().split("."), yaml.safe_load(value)


def _check_override(keys: list[str], value, source: str) -> None:
    """Check one override's key path and value against the TrainConfig schema, naming the override
    (``source``, e.g. ``--set optim.epoch=2``) rather than the config file it is applied to."""
    cls, prefix = TrainConfig, ""
    for n, k in enumerate(keys):
        fields = {f.name: f for f in _public_fields(cls)}
        if k not in fields:
            close = difflib.get_close_matches(str(k), list(fields), n=1)
            hint = f"; did you mean '{prefix}{close[0]}'?" if close else ""
            raise ConfigError(f"{source}: unknown key '{prefix}{k}'{hint} (valid keys under "
                              f"'{prefix.rstrip('.') or '<top level>'}': {', '.join(fields)})")
        tp = typing.get_type_hints(cls)[k]
        inner = [a for a in typing.get_args(tp) if a is not type(None)]
        if typing.get_origin(tp) in (typing.Union, types.UnionType) and inner:
            tp = inner[0]
        if n == len(keys) - 1:
            _coerce(value, tp, prefix + k, source)
            return
        if not dataclasses.is_dataclass(tp):  # a free-form mapping (or not a section): checked when applied
            return
        cls, prefix = tp, prefix + k + "."


def _apply_overrides(data: dict, overrides) -> dict:
    for ov in overrides or ():
        keys, value = parse_override(ov) if isinstance(ov, str) else ov
        _check_override(keys, value, f"--set {ov}" if isinstance(ov, str) else f"override {'.'.join(keys)}")
        node = data
        for k in keys[:-1]:
            node = node.setdefault(k, {})
            if not isinstance(node, dict):
                raise ConfigError(f"override {'.'.join(keys)}: '{k}' is not a section")
        node[keys[-1]] = value
    return data


def load_config(name_or_path="default", overrides=None) -> TrainConfig:
    """Load a YAML config (path, or the name of a shipped one) and apply ``key.sub=value`` overrides."""
    path = resolve_config_path(name_or_path)
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML: {exc}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not UTF-8 text (byte {exc.start}): the config file is binary or corrupt") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: top level must be a mapping of config keys, got {type(data).__name__}")
    data = _apply_overrides(data, overrides)
    base = path.resolve().parent
    # shipped configs resolve data paths against the current directory, not the package
    if base == CONFIG_DIR:
        base = None
    return config_from_dict(data, source=str(path), base_dir=base)


def dump_config(cfg: TrainConfig) -> str:
    return yaml.safe_dump(cfg.to_dict(), sort_keys=False)

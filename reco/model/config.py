"""Small, typed configuration of the model, its data and its training, read from TOML files.

Bundled configs live in ``reco/configs/`` (``cpu-default``, ``tiny``, ``paper-r50``); a user passes a
name or a path. Every field has a default, so a config file only says what differs.
"""

from __future__ import annotations

import tomllib
from dataclasses import asdict, dataclass, field, fields, is_dataclass
from importlib import resources
from pathlib import Path
from typing import Any

__all__ = ["ModelConfig", "DataConfig", "PerturbConfig", "TrainConfig", "Config", "load_config", "config_from_dict",
           "bundled_configs", "override_config", "VARIANTS", "PRECISIONS"]

VARIANTS = ("none", "global", "hard", "soft")
PRECISIONS = ("auto", "fp32", "bf16")  # see reco.model.precision


@dataclass
class ModelConfig:
    backbone_depth: int = 18
    backbone_width: float = 0.5
    feature_channels: int = 64  # H_I, the aggregated image feature map (stride 8)
    bev_channels: int = 32
    image_size: tuple[int, int] = (480, 272)  # (width, height) the network sees
    bev_x_m: tuple[float, float] = (0.0, 102.4)
    bev_y_m: tuple[float, float] = (-51.2, 51.2)
    bev_cell_m: float = 0.8
    sample_heights_m: tuple[float, ...] = (0.3, 0.9, 1.6, 2.6)
    regions: int = 2  # k: k-1 boundaries
    boundary_priors_m: tuple[float, ...] = (20.0,)  # one per boundary (20, 40, ... in the paper)
    boundary_range_m: float = 10.0  # b = prior + range * tanh(U_b Z)
    tau_m: float = 0.5
    variant: str = "soft"  # none | global | hard | soft
    latent_dim: int = 256
    pose_grid: tuple[int, int] = (6, 10)  # (rows, cols) of the position-sensitive pooled map
    # Output scale of the pose head per axis (rad, rad, rad, m, m, m): the head predicts O(1) numbers.
    pose_scale: tuple[float, ...] = (0.035, 0.035, 0.05, 0.5, 0.5, 1.0)
    classes: tuple[str, ...] = ("Car", "Pedestrian", "Cyclist")
    bev_encoder_layers: int = 3
    max_detections: int = 100
    score_threshold: float = 0.1
    nms_iou: float = 0.1

    def __post_init__(self) -> None:
        if self.variant not in VARIANTS:
            raise ValueError(f"model.variant must be one of {VARIANTS}, got {self.variant!r}")
        if self.regions < 1:
            raise ValueError("model.regions must be at least 1")
        if self.variant == "global":
            self.regions = 1
        if len(self.boundary_priors_m) < self.regions - 1:
            step = 20.0
            self.boundary_priors_m = tuple(step * (i + 1) for i in range(self.regions - 1))
        self.boundary_priors_m = tuple(self.boundary_priors_m[: self.regions - 1])
        if len(self.pose_scale) != 6:
            raise ValueError("model.pose_scale needs 6 numbers (roll, pitch, yaw rad; tx, ty, tz m)")
        if self.tau_m <= 0:
            raise ValueError("model.tau_m must be positive")


@dataclass
class PerturbConfig:
    """Calibration-error distribution per axis: N(mean, sigma) mixed with U(-uniform, uniform).

    Degrees for roll/pitch/yaw, metres for tx/ty/tz. ``uniform_fraction`` of the draws are uniform.
    """

    mean: dict[str, float] = field(default_factory=dict)
    sigma: dict[str, float] = field(default_factory=dict)
    uniform: dict[str, float] = field(default_factory=dict)
    uniform_fraction: float = 0.5


@dataclass
class DataConfig:
    source: str = "synthetic"  # synthetic | dair:/path | rope3d:/path
    train_frames: int = 4000
    val_frames: int = 400
    # random | bundled | mixed | a comma-separated list of site names (<name>-sloped too), optionally + "+sloped"
    # (every site on sloped ground, a profile drawn per site) or "+sloped:SHARE" (see reco.data.training)
    sites: str = "random"
    pose_jitter_deg: float = 1.0  # true pose spread of the rendered images around the site (rotations)
    pose_jitter_m: float = 0.2
    # "jitter": true poses N(0, pose_jitter_*) around the site; "perturb": drawn from train.perturb (wide), so
    # that the image, not the handed calibration, tells the pose (see reco.data.training).
    pose_spread: str = "jitter"
    seed: int = 0
    # Split file of a data-set source (dair: a JSON {"train": [ids], "val": [ids]}; rope3d: one id per line);
    # empty: looked for in the data set's folder (see reco.data.loader.open_source).
    split_file: str = ""


@dataclass
class TrainConfig:
    steps: int = 20000
    batch_size: int = 8
    lr: float = 2e-3
    weight_decay: float = 1e-4
    warmup_steps: int = 200
    lambda_rep: float = 0.1
    lambda_offset: float = 1.0  # direct offset loss (0 = the paper's configuration)
    # Per-axis weights of the offset loss, [roll, pitch, yaw, tx, ty, tz]: a larger weight spends more of the
    # shared pose features on that axis (the per-axis optimum of a fixed representation does not move).
    offset_axis_weights: tuple[float, ...] = (1.0, 1.0, 1.0, 1.0, 1.0, 1.0)
    lambda_boundary: float = 0.0
    # "error": the calibration handed to the model is the true pose minus a sampled error (the paper);
    # "independent": drawn around the site's nominal independently of the image pose (see reco.data.training).
    given: str = "error"
    given_scale: float = 1.0  # spread of the independent calibration, relative to train.perturb
    init_from: str = ""  # start from this checkpoint's weights (fresh optimizer and schedule)
    checkpoint_every: int = 250
    log_every: int = 25
    threads: int = 2
    precision: str = "fp32"  # fp32 | bf16 | auto: convolutions in bfloat16 where native (reco.model.precision)
    cuda_precision: str = "auto"  # the same on a CUDA device: automatic mixed precision, bf16 where supported
    device: str = "auto"  # auto | cpu | cuda (reco.device); under torchrun each process takes cuda:LOCAL_RANK
    workers: int = 0  # DataLoader worker processes that read, decode and resize the frames (0: in the trainer)
    prefetch_batches: int = 2  # batches each worker prepares ahead (DataLoader prefetch_factor)
    compile: bool = False  # torch.compile the network's forward (off by default; first steps compile)
    seed: int = 0
    perturb: PerturbConfig = field(default_factory=PerturbConfig)

    def __post_init__(self):
        if self.workers < 0 or self.prefetch_batches < 1:
            raise ValueError("train.workers must be >= 0 and train.prefetch_batches >= 1")
        if self.batch_size < 1:
            raise ValueError("train.batch_size must be at least 1")
        if len(self.offset_axis_weights) != 6 or any(w < 0 for w in self.offset_axis_weights):
            raise ValueError("train.offset_axis_weights needs 6 non-negative numbers (roll, pitch, yaw, tx, ty, tz)")


@dataclass
class Config:
    name: str = "custom"
    model: ModelConfig = field(default_factory=ModelConfig)
    data: DataConfig = field(default_factory=DataConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _build(cls, values: dict[str, Any], where: str):
    known = {f.name: f for f in fields(cls)}
    unknown = set(values) - set(known)
    if unknown:
        raise ValueError(f"{where}: unknown key(s) {sorted(unknown)}; known: {sorted(known)}")
    kwargs = {}
    for name, value in values.items():
        default = getattr(cls(), name) if name in known else None
        if is_dataclass(default):
            kwargs[name] = _build(type(default), value, f"{where}.{name}")
        elif isinstance(default, tuple):
            kwargs[name] = tuple(value)
        else:
            kwargs[name] = value
    return cls(**kwargs)


def config_from_dict(values: dict[str, Any], where: str = "config") -> Config:
    """A :class:`Config` from nested plain values (a TOML document or a checkpoint's stored config)."""
    return _build(Config, values, where)


def bundled_configs() -> list[str]:
    return sorted(p.name[:-5] for p in resources.files("reco.configs").iterdir() if p.name.endswith(".toml"))


def load_config(name_or_path: str | Path) -> Config:
    """A bundled config by name (``cpu-default``, ``tiny``, ``paper-r50``) or a TOML file by path."""
    path = Path(name_or_path)
    if path.suffix == ".toml" or path.exists():
        if not path.is_file():
            raise ValueError(f"{path}: config file not found")
        text, where = path.read_text(), str(path)
    else:
        bundled = resources.files("reco.configs") / f"{name_or_path}.toml"
        if not bundled.is_file():
            raise ValueError(f"unknown config {name_or_path!r}; bundled: {', '.join(bundled_configs())}")
        text, where = bundled.read_text(), f"config {name_or_path}"
    try:
        values = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{where}: not valid TOML ({exc})") from None
    values.setdefault("name", path.stem if path.suffix == ".toml" else str(name_or_path))
    return config_from_dict(values, where)


def override_config(cfg: Config, assignments: list[str] | tuple[str, ...]) -> Config:
    """``cfg`` with ``KEY=VALUE`` assignments applied, e.g. ``train.lambda_offset=0`` or
    ``train.perturb.sigma={ yaw = 2.0 }``; VALUE is a TOML value (a bare word is taken as a string).

    Raises ValueError naming the assignment when it is malformed or names an unknown key.
    """
    values = cfg.to_dict()
    for assignment in assignments:
        key, sep, raw = assignment.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"override {assignment!r}: expected KEY=VALUE, e.g. train.steps=500")
        try:
            value = tomllib.loads(f"v = {raw.strip()}")["v"]
        except tomllib.TOMLDecodeError:
            value = raw.strip()
        parts = key.strip().split(".")
        node = values
        for part in parts[:-1]:
            if not isinstance(node.get(part), dict):
                raise ValueError(f"override {assignment!r}: {part!r} is not a config section")
            node = node[part]
        if parts[-1] not in node:
            raise ValueError(f"override {assignment!r}: unknown key {key.strip()!r}")
        node[parts[-1]] = value
    return config_from_dict(values, "config with overrides")

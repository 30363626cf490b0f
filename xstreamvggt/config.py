"""Typed model configuration: every dimension of StreamVGGT in one place.

`ModelConfig.preset("streamvggt-1b")` is the official model (1.26B parameters);
`ModelConfig.from_official_args(d)` reads the `model` section of
`shared/reference/tiny/config.json` (the official constructor arguments), so the
tiny reference model and any custom size can be built.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any


@dataclass(frozen=True)
class DinoConfig:
    """DINOv2 ViT patch embedding (with register tokens) that feeds the aggregator."""

    img_size: int = 518  # sets the positional table: (img_size / patch_size)^2 + 1 entries
    patch_size: int = 14
    in_chans: int = 3
    embed_dim: int = 1024
    depth: int = 24
    num_heads: int = 16
    mlp_ratio: float = 4.0
    num_register_tokens: int = 4
    qkv_bias: bool = True
    proj_bias: bool = True
    ffn_bias: bool = True
    init_values: float = 1.0
    interpolate_antialias: bool = True
    interpolate_offset: float = 0.0


@dataclass(frozen=True)
class AggregatorConfig:
    """Alternating frame/global attention transformer."""

    embed_dim: int = 1024
    depth: int = 24
    num_heads: int = 16
    mlp_ratio: float = 4.0
    num_register_tokens: int = 4
    qkv_bias: bool = True
    proj_bias: bool = True
    ffn_bias: bool = True
    qk_norm: bool = True
    rope_freq: float = 100.0
    init_values: float = 0.01
    aa_order: tuple[str, ...] = ("frame", "global")
    aa_block_size: int = 1

    @property
    def head_dim(self) -> int:
        return self.embed_dim // self.num_heads


@dataclass(frozen=True)
class CameraHeadConfig:
    """Camera head: a small transformer trunk with iterative pose refinement."""

    dim_in: int = 2048
    trunk_depth: int = 4
    num_heads: int = 16
    mlp_ratio: float = 4.0
    init_values: float = 0.01
    num_iterations: int = 4
    pose_encoding_type: str = "absT_quaR_FoV"
    trans_act: str = "linear"
    quat_act: str = "linear"
    fl_act: str = "relu"

    @property
    def head_dim(self) -> int:
        return self.dim_in // self.num_heads


@dataclass(frozen=True)
class DPTHeadConfig:
    """Dense prediction head (depth or point map)."""

    dim_in: int = 2048
    patch_size: int = 14
    features: int = 256
    out_channels: tuple[int, ...] = (256, 512, 1024, 1024)
    intermediate_layer_idx: tuple[int, ...] = (4, 11, 17, 23)
    pos_embed: bool = True
    down_ratio: int = 1
    output_dim: int = 4
    activation: str = "inv_log"
    conf_activation: str = "expp1"


@dataclass(frozen=True)
class TrackHeadConfig:
    """Track head of the official checkpoint (weights are loaded; see the model docs)."""

    dim_in: int = 2048
    patch_size: int = 14
    features: int = 128
    iters: int = 4
    predict_conf: bool = True
    stride: int = 2
    corr_levels: int = 7
    corr_radius: int = 4
    hidden_size: int = 384


@dataclass(frozen=True)
class ModelConfig:
    """The whole StreamVGGT model. `track_head=None` builds a model without it."""

    img_size: int = 518
    patch_size: int = 14
    dino: DinoConfig = field(default_factory=DinoConfig)
    aggregator: AggregatorConfig = field(default_factory=AggregatorConfig)
    camera_head: CameraHeadConfig | None = field(default_factory=CameraHeadConfig)
    depth_head: DPTHeadConfig | None = field(
        default_factory=lambda: DPTHeadConfig(output_dim=2, activation="exp", conf_activation="expp1")
    )
    point_head: DPTHeadConfig | None = field(
        default_factory=lambda: DPTHeadConfig(output_dim=4, activation="inv_log", conf_activation="expp1")
    )
    track_head: TrackHeadConfig | None = field(default_factory=TrackHeadConfig)

    # ---- derived sizes (one source of truth for everyone) ----
    @property
    def num_special_tokens(self) -> int:
        """Camera token + register tokens at the front of every frame."""
        return 1 + self.aggregator.num_register_tokens

    def patch_grid(self, height: int, width: int) -> tuple[int, int]:
        """(rows, cols) of patches for a model input of `height` x `width` pixels."""
        if height % self.patch_size or width % self.patch_size or height <= 0 or width <= 0:
            raise ValueError(
                f"input size {height}x{width} is not a positive multiple of the patch size {self.patch_size}"
            )
        return height // self.patch_size, width // self.patch_size

    def tokens_per_frame(self, height: int, width: int) -> int:
        """Aggregator tokens per frame: 1 camera + R register + patches."""
        rows, cols = self.patch_grid(height, width)
        return self.num_special_tokens + rows * cols

    # ---- constructors ----
    @classmethod
    def preset(cls, name: str) -> ModelConfig:
        """Named configurations. `streamvggt-1b` is the official model."""
        try:
            return PRESETS[name]()
        except KeyError:
            raise ValueError(f"unknown model preset {name!r}; known: {', '.join(sorted(PRESETS))}") from None

    @classmethod
    def from_official_args(cls, model_section: Mapping[str, Any]) -> ModelConfig:
        """Build from the official constructor arguments (`model` section of the reference config.json)."""
        agg = dict(model_section["aggregator"])
        dino = dict(model_section.get("aggregator_patch_embed_dino", {}))
        img_size = int(agg.get("img_size", dino.get("img_size", 518)) or 518)
        patch_size = int(agg.get("patch_size", dino.get("patch_size", 14)) or 14)
        dino_cfg = _pick(
            DinoConfig,
            {"embed_dim": agg["embed_dim"], "num_heads": agg["num_heads"], **dino,
             "img_size": img_size, "patch_size": patch_size},
        )
        agg_cfg = _pick(AggregatorConfig, agg)

        def head(key: str, kind: type, defaults: dict) -> Any:
            if key not in model_section or model_section[key] is None:
                return None
            return _pick(kind, {**defaults, **model_section[key]})

        return cls(
            img_size=img_size,
            patch_size=patch_size,
            dino=dino_cfg,
            aggregator=agg_cfg,
            camera_head=head("camera_head", CameraHeadConfig, {}),
            depth_head=head("depth_head", DPTHeadConfig, {"output_dim": 2, "activation": "exp"}),
            point_head=head("point_head", DPTHeadConfig, {}),
            track_head=head("track_head", TrackHeadConfig, {}),
        )

    @classmethod
    def from_json_file(cls, path: str | Path) -> ModelConfig:
        """Read a config file: either the reference format (with a `model` section of official
        constructor arguments) or this project's own `to_dict()` format."""
        try:
            text = Path(path).read_text()
        except FileNotFoundError:
            raise
        except OSError as e:  # a folder, no permission
            raise ValueError(f"cannot read model config {path}: {e.strerror or e}") from None
        data = json.loads(text)  # json.JSONDecodeError is a ValueError
        if not isinstance(data, Mapping):
            raise ValueError(f"model config {path} must be a JSON object, got {type(data).__name__}")
        if "model" in data and isinstance(data["model"], Mapping) and "aggregator" in data["model"]:
            return cls.from_official_args(data["model"])
        return cls.from_dict(data)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> ModelConfig:
        """Inverse of `to_dict`; absent sections take the defaults, unknown keys are refused (a
        misspelt key would otherwise silently build another model)."""
        _check_keys("model config", d, cls.__dataclass_fields__)

        def sub(key: str, kind: type) -> Any:
            v = d.get(key, "absent")
            if v == "absent":
                return getattr(cls(), key)
            if v is None:
                return None
            if not isinstance(v, Mapping):
                raise ValueError(f"model config section {key!r} must be an object, got {type(v).__name__}")
            _check_keys(f"model config section {key!r}", v, {f.name: f for f in fields(kind)})
            return _pick(kind, v)

        return cls(
            img_size=int(d.get("img_size", 518)),
            patch_size=int(d.get("patch_size", 14)),
            dino=sub("dino", DinoConfig),
            aggregator=sub("aggregator", AggregatorConfig),
            camera_head=sub("camera_head", CameraHeadConfig),
            depth_head=sub("depth_head", DPTHeadConfig),
            point_head=sub("point_head", DPTHeadConfig),
            track_head=sub("track_head", TrackHeadConfig),
        )

    def with_(self, **changes: Any) -> ModelConfig:
        return replace(self, **changes)


def _check_keys(what: str, values: Mapping[str, Any], known: Mapping[str, Any]) -> None:
    unknown = sorted(set(values) - set(known))
    if unknown:
        raise ValueError(f"unknown {what} key(s): {', '.join(unknown)} (known: {', '.join(known)})")


def _pick(kind: type, values: Mapping[str, Any]) -> Any:
    """Keep only the fields `kind` knows; lists become tuples (configs are frozen and hashable)."""
    names = {f.name for f in fields(kind)}
    kwargs = {k: (tuple(v) if isinstance(v, list) else v) for k, v in values.items() if k in names}
    return kind(**kwargs)


def _streamvggt_1b() -> ModelConfig:
    return ModelConfig()


def _small() -> ModelConfig:
    """A small random-weight model for demos, benchmarks and tests (a frame in tens of ms on a CPU)."""
    return ModelConfig(
        dino=DinoConfig(embed_dim=128, depth=2, num_heads=2),
        aggregator=AggregatorConfig(embed_dim=128, depth=4, num_heads=2),
        camera_head=CameraHeadConfig(dim_in=256, trunk_depth=2, num_heads=2),
        depth_head=DPTHeadConfig(dim_in=256, features=32, out_channels=(16, 32, 64, 64),
                                 intermediate_layer_idx=(0, 1, 2, 3), output_dim=2, activation="exp"),
        point_head=DPTHeadConfig(dim_in=256, features=32, out_channels=(16, 32, 64, 64),
                                 intermediate_layer_idx=(0, 1, 2, 3), output_dim=4, activation="inv_log"),
        track_head=None,
    )


PRESETS = {"streamvggt-1b": _streamvggt_1b, "tiny": _small}

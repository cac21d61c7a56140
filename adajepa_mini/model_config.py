"""The world model's hyper-parameters: :class:`ModelConfig` (JSON round-trip with ``to_dict`` /
``from_dict``, as checkpoints record it) and the named sizes :data:`MODEL_PRESETS` (``train --preset``).
Re-exported by :mod:`adajepa_mini.model`; imports nothing from the project, so the predictor
(:mod:`adajepa_mini.transformer`) and the data code can use it without importing the model.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, fields


@dataclass
class ModelConfig:
    """Hyper-parameters of the world model (JSON round-trip with to_dict/from_dict)."""

    image_size: int = 64  # input images are image_size x image_size RGB
    channels: tuple[int, ...] = (32, 48, 48, 48, 48)  # output channels of rb1..rb5 (rb1: 3 -> 32)
    strides: tuple[int, ...] = (4, 2, 1, 1, 1)  # rb1..rb5 strides (1/2/4); product 8 -> 8x8 map at 64 px
    pool: str = "none"  # head input: "none" flattens the final map, "avg" global-averages it
    norm: str = "batch"  # encoder norm: "batch" (BatchNorm2d) or "group" (GroupNorm, 8 groups)
    proj_hidden: int = 512  # hidden width of the head Linear -> GELU -> Linear -> LayerNorm
    visual_dim: int = 96  # D: size of the visual latent
    proprio_dim_in: int = 4  # raw proprio size (agent x, y, vx, vy)
    proprio_emb: int = 16  # proprio embedding size (part of the predicted observation)
    action_dim_in: int = 10  # raw action size per model step (5 env actions x 2, concatenated)
    action_emb: int = 16  # action embedding size (part of the token, never predicted)
    history: int = 3  # frames the predictor sees (its context length)
    depth: int = 2  # number of predictor transformer blocks
    heads: int = 4  # attention heads per block (token dim must be divisible by it)
    mlp_ratio: float = 2.0  # predictor MLP width = mlp_ratio x token dim (4.0 made CEM ~1.6x slower)
    dropout: float = 0.0  # dropout in the predictor (attention weights and residual branches)
    predict_delta: bool = False  # head predicts z[t+1] - z[t] (added to the input) instead of z[t+1]
    positions: str = "absolute"  # predictor positions: "absolute" or "rope" (see transformer.Predictor)

    @property
    def obs_dim(self) -> int:
        return self.visual_dim + self.proprio_emb

    @property
    def token_dim(self) -> int:
        return self.visual_dim + self.proprio_emb + self.action_emb

    def to_dict(self) -> dict:
        """JSON-friendly dict (tuples become lists)."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict) -> "ModelConfig":
        """Inverse of to_dict; missing keys take defaults, unknown keys raise."""
        unknown = set(d) - {f.name for f in fields(cls)}
        if unknown:
            raise ValueError(f"unknown ModelConfig keys: {sorted(unknown)}")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


MODEL_PRESETS: dict[str, ModelConfig] = {
    "default": ModelConfig(),
    "tiny": ModelConfig(channels=(8, 8, 16, 16, 16), proj_hidden=64, visual_dim=32, proprio_emb=8,
                        action_emb=8, depth=1, heads=2),
    "rope": ModelConfig(positions="rope"),
    "tiny_rope": ModelConfig(channels=(8, 8, 16, 16, 16), proj_hidden=64, visual_dim=32, proprio_emb=8,
                             action_emb=8, depth=1, heads=2, positions="rope"),
}
"""named model sizes (``train --preset``); ``tiny`` is for tests and quick mode; ``rope`` is ``default`` with
rotary positions and a sliding window (a rollout passes each new frame once: see :class:`.transformer.Predictor`)"""


def model_preset(name: str) -> ModelConfig:
    """A named model size; unknown names raise a ValueError listing the valid ones."""
    if name not in MODEL_PRESETS:
        raise ValueError(f"unknown model preset {name!r}; valid presets: {', '.join(MODEL_PRESETS)}")
    return MODEL_PRESETS[name]

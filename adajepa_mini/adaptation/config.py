"""What test-time adaptation does: its settings (:class:`AdaptConfig`), the named trainable sets
(presets) and the parameters they select, and the LoRA targets."""
from __future__ import annotations

import math
import re
from dataclasses import asdict, dataclass
from fnmatch import fnmatch

import torch.nn as nn

PRESETS = ("frozen", "predlast+enclast", "predfirst+enclast", "predfirstlast+enclast", "predlast+encfirst",
           "predlast+encfrozen", "lora", "custom")
BUFFERS = ("recent", "hard", "none")
OPTIMIZERS = ("adam", "sgd")
GATE_SIGNALS = ("buffer", "newest")


@dataclass
class AdaptConfig:
    """Test-time adaptation settings (validate() before running any episode)."""

    preset: str = "predlast+enclast"
    """trainable set: one of PRESETS (custom: the ``custom`` patterns)"""
    custom: tuple[str, ...] = ()
    """fnmatch patterns on named_parameters names, used when preset == "custom" (e.g. "predictor.head.*")"""
    steps: int = 1
    """U: gradient steps per adaptation (0: record losses only)"""
    pred_lr: float = 5e-4
    """lr of everything outside the image encoder (the paper's 5e-4; best of x1/x3/x10 of 5e-5 on the
    dark-shift tuning seed, results/ablation_T_dark_gd_seed100.md)"""
    enc_lr: float = 1e-4
    """lr of image-encoder parameters (10x the paper's 1e-5, chosen with pred_lr on the tuning seed)"""
    lr_scale: float = 1.0
    """multiplier on both learning rates (the paper's ablation grid)"""
    lr_decay: float = 1.0
    """an episode's n-th applied update uses lr x lr_decay^(n-1) (1 = constant, as in the paper): a fresh
    Adam moves every weight by about lr whatever the gradient, so later, smaller corrections overshoot"""
    optimizer: str = "adam"
    """adam (fresh state every MPC step, as in the official code) or sgd"""
    buffer: str = "recent"
    """recent, hard or none; "recent5" / "hard3" also set buffer_size"""
    buffer_size: int = 5
    """N: transitions kept by the recent and hard buffers"""
    every: int = 1
    """k: adapt after every k-th executed chunk (the buffer still receives every chunk)"""
    stop_grad: bool = True
    """detach the targets of the adaptation loss (False: the paper's ablation)"""
    gate: float = 0.05
    """surprise gate: update only when the loss named by ``gate_on`` before the update exceeds this
    (latent MSE; 0 = always, as in the paper). Shipped PushT model: validation loss 0.006, clean MPC
    transitions 0.005 median / 0.065 at the 99th percentile, dark 0.2, snp 0.3-0.6; 0.05 chosen on
    tuning seed 100 (results/tune_gate*_seed100.md)"""
    gate_on: str = "buffer"
    """what the gate looks at: "buffer" (the adaptation loss on the whole buffer: a lone contact spike
    on clean goals is averaged away, a shift is not) or "newest" (the newest transition only)"""
    lora_rank: int = 8
    """LoRA rank r"""
    lora_alpha: float = 16.0
    """LoRA alpha (delta = alpha / r * B A)"""
    batched: bool = True
    """vmap over episodes (False: loop over episodes; same results, for checks)"""
    chunk_rows: int = 1024
    """rollout rows per vmapped call (episodes are chunked to about this many sample rows)"""

    def __post_init__(self) -> None:
        m = re.fullmatch(r"(recent|hard)(\d+)", str(self.buffer))
        if m:
            self.buffer, self.buffer_size = m.group(1), int(m.group(2))
        self.custom = tuple(self.custom)

    def validate(self) -> "AdaptConfig":
        """Raise ValueError for any invalid knob (naming the valid choices); returns self."""
        if self.preset not in PRESETS:
            raise ValueError(f"unknown adaptation preset {self.preset!r}; valid presets: {', '.join(PRESETS)}")
        if self.preset == "custom" and not self.custom:
            raise ValueError("preset 'custom' needs parameter-name patterns in `custom`")
        if self.buffer not in BUFFERS:
            raise ValueError(f"unknown buffer {self.buffer!r}; valid buffers: recentN, hardN, none")
        if self.gate_on not in GATE_SIGNALS:
            raise ValueError(f"unknown gate_on {self.gate_on!r}; valid choices: {', '.join(GATE_SIGNALS)}")
        if self.optimizer not in OPTIMIZERS:
            raise ValueError(f"unknown optimizer {self.optimizer!r}; valid optimizers: {', '.join(OPTIMIZERS)}")
        if not isinstance(self.gate, (int, float)) or isinstance(self.gate, bool) or not math.isfinite(self.gate) \
                or self.gate < 0:
            raise ValueError(f"gate must be a finite number >= 0, got {self.gate!r}")
        if not isinstance(self.lr_decay, (int, float)) or isinstance(self.lr_decay, bool) \
                or not (0 < self.lr_decay <= 1):
            raise ValueError(f"lr_decay must be a number in (0, 1], got {self.lr_decay!r}")
        for name in ("pred_lr", "enc_lr", "lr_scale", "lora_alpha"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise ValueError(f"{name} must be a finite number > 0, got {v!r}")
        for name, lo in (("buffer_size", 1), ("steps", 0), ("every", 1), ("lora_rank", 1), ("chunk_rows", 1)):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < lo:
                raise ValueError(f"{name} must be an integer >= {lo}, got {v!r}")
        return self

    def to_dict(self) -> dict:
        """JSON-friendly dict (the buffer written as e.g. "recent5")."""
        d = asdict(self)
        d["custom"] = list(self.custom)
        d["buffer"] = self.buffer if self.buffer == "none" else f"{self.buffer}{self.buffer_size}"
        return d


def preset_patterns(preset: str, depth: int) -> list[str]:
    """Parameter-name patterns of a named preset (predictor with ``depth`` blocks); [] for frozen/lora."""
    if preset in ("frozen", "lora", "custom"):
        return []
    last, first, norm = f"predictor.blocks.{depth - 1}.*", "predictor.blocks.0.*", "predictor.norm.*"
    pred, enc = preset.split("+")
    return ({"predlast": [last, norm], "predfirst": [first], "predfirstlast": [first, last, norm]}[pred]
            + {"enclast": ["encoder.proj.*"], "encfirst": ["encoder.rb1.*"], "encfrozen": []}[enc])


def select_parameters(model: nn.Module, cfg: AdaptConfig) -> list[str]:
    """Names of the base parameters a (non-LoRA) preset adapts; a pattern matching nothing raises."""
    cfg.validate()
    pats = list(cfg.custom) if cfg.preset == "custom" else preset_patterns(cfg.preset, len(model.predictor.blocks))
    names = [n for n, _ in model.named_parameters()]
    for p in pats:
        if not any(fnmatch(n, p) for n in names):
            raise ValueError(f"parameter pattern {p!r} matches no parameter of the model")
    return [n for n in names if any(fnmatch(n, p) for p in pats)]


def lora_targets(model: nn.Module) -> list[str]:
    """Module names of every nn.Linear in the image encoder and the predictor (LoRA targets)."""
    return [n for n, m in model.named_modules() if isinstance(m, nn.Linear) and n.startswith(("encoder.", "predictor."))]

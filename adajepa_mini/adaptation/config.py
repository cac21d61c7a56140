"""What test-time adaptation does: its settings (:class:`AdaptConfig`), the named trainable sets
(presets) and the parameters they select, and the LoRA targets."""
from __future__ import annotations

import math
import numbers
import re
from dataclasses import MISSING, asdict, dataclass, fields
from fnmatch import fnmatch

import torch.nn as nn

PRESETS = ("frozen", "predlast+enclast", "predfirst+enclast", "predfirstlast+enclast", "predlast+encfirst",
           "predlast+encfrozen", "predhead+encfrozen", "predhead+enclast", "lora", "norm-only", "custom")
"""named trainable sets. ``predhead`` (the predictor's output Linear only, not in the paper) is the set the
adaptation diagnostic found to lower the next-chunk error in distribution and under the dark shift with SGD
(docs/adaptation-diagnostic.md); the paper's sets adapt the last block + final norm (``predlast``).
``norm-only`` adapts no weight: only the encoder's BatchNorm statistics follow the stream (needs norm_mode train)."""
NORM_MODES = ("auto", "eval", "train")
"""eval: BatchNorm keeps the source running statistics during planning and adaptation; train: as the
reference, batch statistics inside the adaptation loss and per-episode running statistics that follow them;
auto (the default): train unless the preset adapts no weight and no statistic (frozen) or may adapt the trunk
(predlast+encfirst, custom), whose statistics stay the source's (eval). ``validate`` resolves it."""
EVAL_NORM_PRESETS = ("frozen", "predlast+encfirst", "custom")
"""presets that ``norm_mode`` auto runs in eval mode (train mode needs a frozen trunk, rb1..rb5)"""
WEIGHT_KNOBS = ("steps", "pred_lr", "enc_lr", "lr_scale", "lr_decay", "optimizer", "stop_grad", "gate", "gate_on")
"""knobs of the weight update (no effect with preset norm-only)"""
BUFFERS = ("recent", "hard", "none")
OPTIMIZERS = ("adam", "sgd")
GATE_SIGNALS = ("buffer", "newest")
ADAPT_RANGES: dict[str, tuple[float, float, bool]] = {
    "steps": (0, 100, False), "pred_lr": (0.0, 1.0, True), "enc_lr": (0.0, 1.0, True), "lr_scale": (0.0, 100.0, True),
    "lr_decay": (0.0, 1.0, True), "buffer_size": (1, 1000, False), "every": (1, 1000, False),
    "gate": (0.0, 1000.0, False), "lora_rank": (1, 256, False), "lora_alpha": (0.0, 10_000.0, True),
    "chunk_rows": (1, 1_000_000, False), "norm_momentum": (0.0, 1.0, True), "norm_prior": (0.0, 1e6, False),
    "norm_blocks": (1, 5, False),
    "norm_gate": (0.0, 100.0, False)}
"""(low, high, low end excluded) of each numeric knob: bounded work per MPC step (``steps`` gradient steps,
``buffer_size`` transitions, ``lora_rank``)"""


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
    dark-shift tuning seed, results/v1/ablation_T_dark_gd_seed100.md)"""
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
    gate: float = 0.0
    """surprise gate: update only when the loss named by ``gate_on`` before the update exceeds this
    (latent MSE; 0 = always, the paper's loop and the default). An option, shown as its own row: on the
    shipped PushT model (validation loss 0.006; clean MPC transitions 0.005 median / 0.065 at the 99th
    percentile, dark 0.2, snp 0.3-0.6) 0.05, chosen on tuning seed 100 (results/v1/tune_gate*_seed100.md),
    leaves clean episodes frozen"""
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
    norm_mode: str = "auto"
    """eval (the encoder's BatchNorm keeps the source statistics), train (the reference: each adaptation
    normalises the buffer's frames with their batch statistics, and each episode's running statistics
    move toward them; planning uses the episode's moved statistics) or auto (train, except eval for
    EVAL_NORM_PRESETS; chosen on tuning seeds, docs/normalisation.md)"""
    norm_momentum: float = 1.0
    """train norm: running = (1 - m) running + m batch after each adaptation step (0.1: PyTorch's and the
    reference's, too slow for a 20-step episode; 1, the default: the buffer's own statistics; tuning seeds
    100-101, results/norm/README.md)"""
    norm_prior: float = 0.0
    """train norm: > 0 replaces the momentum rule by Schneider et al.'s prior, source and buffer statistics
    mixed with weight N / (N + n) for a buffer of n frames (N = this value)"""
    norm_blocks: int = 5
    """train norm: the BatchNorm layers of encoder stages rb1..rbK follow the stream; deeper ones keep the
    source statistics (5: all, as the reference; not in the paper)"""
    norm_gate: float = 0.0
    """train norm: the statistics follow only a batch whose first BatchNorm layer's statistics are at least
    this far from the source's (mean over channels of |d mean| / std + |log var ratio| / 2; 6-frame PushT
    buffers: clean 0.05-0.10, blur 0.1-0.15, red_agent 0.14-0.18, snp1 0.45, red_block 0.6, snp5 1.3, dark
    4.8: benchmarks/norm_divergence.py); 0: always, as the reference (not in the paper or its code)"""
    norm_init: bool = True
    """train norm: also move the statistics toward those of the first observation and the goal frame
    before the first plan (not in the reference, which plans its first step on the source statistics;
    on by default: tuning seed 100, dark 18 -> 22 of 50)"""
    train_dropout: bool = True
    """train norm: the predictor is in train mode during the step too (its dropout active, as the
    reference; the shipped models are trained with dropout 0, so for them it changes nothing)"""

    def __post_init__(self) -> None:
        m = re.fullmatch(r"(recent|hard)(\d+)", str(self.buffer))
        if m:
            self.buffer, self.buffer_size = m.group(1), int(m.group(2))
        self.custom = tuple(self.custom)

    def validate(self, prefix: str = "") -> "AdaptConfig":
        """Raise ValueError for any invalid knob, naming ``prefix`` + the field and the valid choices or range,
        and for a knob the preset or another knob makes ineffective (e.g. ``steps`` with preset frozen);
        returns self."""
        choices = (("preset", PRESETS, "adaptation preset", "presets"), ("optimizer", OPTIMIZERS, "optimizer", "optimizers"),
                   ("gate_on", GATE_SIGNALS, "gate signal", "choices"), ("norm_mode", NORM_MODES, "norm mode", "norm modes"))
        for name, valid, kind, kinds in choices:
            if getattr(self, name) not in valid:
                raise ValueError(f"{prefix}{name}: unknown {kind} {getattr(self, name)!r}; valid {kinds}: "
                                 f"{', '.join(valid)}")
        if self.buffer not in BUFFERS:
            raise ValueError(f"{prefix}buffer: unknown buffer {self.buffer!r}; valid buffers: recentN, hardN, none "
                             f"(N in [1, {ADAPT_RANGES['buffer_size'][1]}])")
        for name, (lo, hi, lo_open) in ADAPT_RANGES.items():
            v, integer = getattr(self, name), isinstance(lo, int)
            ok = (not isinstance(v, bool) and isinstance(v, numbers.Integral if integer else numbers.Real)
                  and math.isfinite(v) and (lo < v if lo_open else lo <= v) and v <= hi)
            if not ok:
                raise ValueError(f"{prefix}{name} must be {'an integer' if integer else 'a finite number'} in "
                                 f"{'(' if lo_open else '['}{lo:g}, {hi:g}], got {v!r}")
        if self.preset == "custom" and not self.custom:
            raise ValueError(f"{prefix}preset 'custom' needs parameter-name patterns in `custom`")
        mode = self.resolved_norm_mode()
        if self.preset == "frozen":
            if mode != "eval":
                raise ValueError(f"{prefix}norm_mode={self.norm_mode!r} has no effect with preset 'frozen' "
                                 "(it adapts nothing); leave it at its default ('auto')")
            self._refuse_changed([f.name for f in fields(self) if f.name not in ("preset", "norm_mode")], prefix,
                                 "with preset 'frozen' (it adapts nothing)")
        if self.preset != "custom":
            self._refuse_changed(["custom"], prefix, f"with preset {self.preset!r} (patterns are for preset custom)")
        if self.preset != "lora":
            self._refuse_changed(["lora_rank", "lora_alpha"], prefix, f"with preset {self.preset!r} (LoRA only)")
        if self.buffer == "none":
            self._refuse_changed(["buffer_size"], prefix, "with buffer 'none'")
        if self.gate == 0:
            self._refuse_changed(["gate_on"], prefix, "with gate 0 (no gate)")
        if mode == "eval":
            if self.preset == "norm-only":
                raise ValueError(f"{prefix}preset 'norm-only' adapts only the normalisation statistics: it needs "
                                 f"norm_mode 'train' (--norm-mode train)")
            self._refuse_changed(["norm_momentum", "norm_prior", "norm_blocks", "norm_gate", "norm_init", "train_dropout"],
                                 prefix,
                                 "with norm_mode 'eval' (the statistics stay the source's)")
        if self.norm_prior > 0:
            self._refuse_changed(["norm_momentum"], prefix, "with norm_prior > 0 (the prior replaces the momentum)")
        if self.preset == "norm-only":
            self._refuse_changed(list(WEIGHT_KNOBS) + ["train_dropout"], prefix,
                                 "with preset 'norm-only' (no weight is adapted)")
        return self

    def resolved_norm_mode(self, has_batchnorm: bool = True) -> str:
        """``norm_mode`` with auto resolved: train, except eval for EVAL_NORM_PRESETS or an encoder without
        BatchNorm (``has_batchnorm`` False)."""
        if self.norm_mode != "auto":
            return self.norm_mode
        return "eval" if self.preset in EVAL_NORM_PRESETS or not has_batchnorm else "train"

    def _refuse_changed(self, names: list[str], prefix: str, why: str) -> None:
        """A ValueError for the first of ``names`` whose value differs from its default (it would be ignored)."""
        for f in fields(self):
            default = f.default if f.default is not MISSING else f.default_factory()  # type: ignore[misc]
            if f.name in names and getattr(self, f.name) != default:
                raise ValueError(f"{prefix}{f.name}={getattr(self, f.name)!r} has no effect {why}; leave it at its "
                                 f"default ({default!r}) or change what it depends on")

    def to_dict(self) -> dict:
        """JSON-friendly dict (the buffer written as e.g. "recent5")."""
        d = asdict(self)
        d["custom"] = list(self.custom)
        d["buffer"] = self.buffer if self.buffer == "none" else f"{self.buffer}{self.buffer_size}"
        return d


def preset_patterns(preset: str, depth: int) -> list[str]:
    """Parameter-name patterns of a named preset (predictor with ``depth`` blocks); [] for frozen/lora."""
    if preset in ("frozen", "lora", "custom", "norm-only"):
        return []
    last, first, norm = f"predictor.blocks.{depth - 1}.*", "predictor.blocks.0.*", "predictor.norm.*"
    pred, enc = preset.split("+")
    return ({"predlast": [last, norm], "predfirst": [first], "predfirstlast": [first, last, norm],
             "predhead": ["predictor.head.*"]}[pred]
            + {"enclast": ["encoder.proj.*"], "encfirst": ["encoder.rb1.*"], "encfrozen": []}[enc])


def select_parameters(model: nn.Module, cfg: AdaptConfig) -> list[str]:
    """Names of the base parameters a (non-LoRA) preset adapts ([] for norm-only); a pattern matching nothing
    raises."""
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

"""Test-time adaptation (AdaJEPA, Algorithm 1) of the world model inside the MPC loop.

After each executed chunk the transition joins a buffer and each episode's own copy of the selected
weights takes U steps on the training prediction loss (``WorldModel.sequence_loss``, stop-gradient
targets). :class:`Adapter` provides the ``model_for`` / ``observe`` hooks of ``mpc.run_episodes``
(``mpc.AdapterHook``); :func:`make_adapter_factory` plugs it into ``evaluation.iterate_evaluation``.
This package imports nothing from the rest of the project. Its rooms:

- ``config``: :class:`AdaptConfig`, the presets (trainable sets) and the parameters they select, LoRA targets.
- ``buffer``: an episode's buffer of executed transitions (recent, hard or none).
- ``store``: per-episode weights stacked ``(E, *shape)``; the base model runs through
  ``torch.func.functional_call`` and is never written (LoRA = functional delta ``W + alpha/r B A``).
  Batched: encode, rollout and the gradient step are ``torch.func.vmap`` over episodes (rollouts in
  chunks of ~``chunk_rows`` rows, faster on CPU; math SDPA kernel, which has a vmap rule); a single
  episode is called directly. A loop over episodes (``batched=False``, same results) is the fallback
  if vmap fails and the path when a trunk stage adapts (``Encoder.trunk`` needs channels_last).
- ``update``: a fresh Adam every MPC step (as official: the first step moves each weight by ~lr) or SGD;
  with ``lr_decay`` < 1 an episode's later updates shrink geometrically (not in the paper).
- ``loss``: the adaptation loss on a buffer (from frames or cached trunk features).
- ``norm``: per-episode BatchNorm statistics and the context that makes the shared trunk use them.
- ``adapter``: :class:`Adapter` and :class:`AdaptedModel`, the planner's view of the adapted weights.
  Norm layers (``norm_mode``): ``eval`` keeps every BatchNorm on the source running statistics during
  planning and adaptation, dropout off; ``train`` is the reference's: inside the adaptation loss each
  episode's buffer frames are normalised with their own batch statistics, and each episode's running
  statistics (:mod:`.norm`, stacked (E, C) like the weights, source values at its start) move toward them;
  planning then runs in eval mode on the episode's moved statistics. One 64 px frame gives 4,096 samples
  per channel at rb1, so a 6-frame buffer's statistics are not noise: under a dark shift they recover most
  of what it costs. Preset ``norm-only`` adapts no weight, only the statistics (no backward). Caching: unless rb1..rb5 adapt, ``encoder.trunk`` features
  are cached per frame (content hash) when a frame first arrives, so planning and adaptation only run
  ``encoder.proj``. A non-finite loss or gradient skips that episode's update (counted); its weights are
  not written. Surprise gate (``gate``, not in the paper; 0 turns it off): an episode's update is
  applied only when its buffer loss exceeds the gate, so an accurate model is left alone. The gate is
  read from a forward pass, so held-back episodes cost no backward; episodes whose weights never moved
  plan through the base model directly (the frozen path's speed).
"""
from .adapter import AdaptedModel, Adapter, make_adapter_factory
from .buffer import TransitionBuffer
from .config import (ADAPT_RANGES, BUFFERS, GATE_SIGNALS, NORM_MODES, OPTIMIZERS, PRESETS, AdaptConfig,
                     lora_targets, preset_patterns, select_parameters)
from .norm import EpisodeStatistics, batchnorm_layers, stream_statistics
from .store import EpisodeWeights, eval_mode
from .update import ADAM_BETAS, ADAM_EPS, optimizer_step

__all__ = ["ADAM_BETAS", "ADAM_EPS", "ADAPT_RANGES", "BUFFERS", "GATE_SIGNALS", "NORM_MODES", "OPTIMIZERS", "PRESETS",
           "AdaptConfig", "AdaptedModel", "Adapter", "EpisodeStatistics", "EpisodeWeights", "TransitionBuffer",
           "batchnorm_layers", "eval_mode", "lora_targets", "make_adapter_factory", "optimizer_step", "preset_patterns",
           "select_parameters", "stream_statistics"]

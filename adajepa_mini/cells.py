"""Cell functions for :mod:`adajepa_mini.sweep`: each takes a JSON spec (config dicts), builds the configs
and runs one library entry point, returning its JSON result.

A spec is what ``dataclasses.asdict`` gives for the configs (or any subset of their fields: the rest keep
their defaults), so ``{"eval": asdict(EvalConfig(...)), "adapt": asdict(AdaptConfig(...))}`` is a cell.
"""
from __future__ import annotations

import dataclasses
import types
import typing
from typing import Any

from pathlib import Path

from .adaptation import AdaptConfig, make_adapter_factory
from .evaluation import DEFAULT_ADAPT, EvalConfig, evaluate


def _mentions_tuple(hint: Any) -> bool:
    if typing.get_origin(hint) is tuple or hint is tuple:
        return True
    return typing.get_origin(hint) in (typing.Union, types.UnionType) and any(map(_mentions_tuple, typing.get_args(hint)))


def config_from_dict(cls: type, values: dict, prefix: str = "") -> Any:
    """``cls(**values)`` for a config dataclass from a JSON dict: nested dataclass fields from nested dicts,
    tuple fields from lists. Refuses a non-dict and unknown fields (naming the valid ones); the values
    themselves are checked by the config's ``validate``. ``prefix`` goes before field names in errors."""
    if not isinstance(values, dict):
        raise ValueError(f"{prefix.rstrip('.') or cls.__name__} must be a dict of {cls.__name__} fields, "
                         f"got {values!r}")
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    for k in values:
        if k not in names:
            raise ValueError(f"{prefix}{k}: unknown {cls.__name__} field; valid fields: {', '.join(names)}")
    kw = {}
    for k, v in values.items():
        if dataclasses.is_dataclass(hints[k]):
            v = config_from_dict(hints[k], v, f"{prefix}{k}.")
        elif _mentions_tuple(hints[k]) and isinstance(v, list):
            v = tuple(v)
        kw[k] = v
    return cls(**kw)


def evaluate_cell(spec: dict) -> dict[str, Any]:
    """``evaluate`` as a cell: ``spec["eval"]`` (EvalConfig fields, ``mpc`` nested) and optionally
    ``spec["adapt"]`` (AdaptConfig fields; default preset frozen). No progress bar; returns the result dict
    (summary and episode records), also written to ``eval.out`` if the spec names one."""
    for k in spec:
        if k not in ("eval", "adapt"):
            raise ValueError(f"evaluate cell: unknown spec key {k!r}; valid keys: eval, adapt")
    cfg = config_from_dict(EvalConfig, spec.get("eval", {}), "eval.")
    adapt = config_from_dict(AdaptConfig, {"preset": DEFAULT_ADAPT, **spec.get("adapt", {})}, "adapt.")
    adapt.validate("adapt.")
    label = None if adapt.preset == "frozen" or cfg.mpc.planner == "oracle" else adapt.preset
    return evaluate(cfg, adapter_factory=make_adapter_factory(adapt), label=label, progress=False,
                    extra_config={"adapt": adapt.to_dict()})


TRAIN_KEYS = ("root", "collect", "train")


def collect_and_train_cell(spec: dict) -> dict[str, Any]:
    """Collect a dataset and train a model on it (one model of the data-scale study).

    ``spec``: ``root`` (where the dataset and run go: ``root/data``, ``root/run``), ``collect`` (CollectConfig
    fields: shapes, trajectories, seed) and ``train`` (TrainConfig fields: steps, preset, batch_size, ...).
    Returns the checkpoint's path and its validation record (the best epoch's, whose weights it holds). An
    existing run is replaced.
    """
    from .data import CollectConfig, collect
    from .train import TrainConfig, best_record, train

    for k in spec:
        if k not in TRAIN_KEYS:
            raise ValueError(f"collect-and-train cell: unknown spec key {k!r}; valid keys: {', '.join(TRAIN_KEYS)}")
    root = Path(spec["root"])
    data, run = root / "data", root / "run"
    collect(config_from_dict(CollectConfig, {**spec["collect"], "out": str(data), "overwrite": True}, "collect."),
            progress=False)
    metrics = train(config_from_dict(TrainConfig, {**spec["train"], "data": str(data), "out": str(run),
                                                   "overwrite": True}, "train."), progress=False)
    return {"checkpoint": str(run / "model.pt"), "validation": best_record(metrics)}

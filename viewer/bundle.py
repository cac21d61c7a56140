"""What the viewer shows episodes of: per environment family a world model, its goals and (optionally) a
decoder.

The shipped bundles and the files beside a checkpoint are found by :mod:`adajepa_mini.shipped`: PushObj
plays the shipped ``pusht`` model unless told otherwise, PointMaze the shipped ``pointmaze`` model (no
decoder ships for it; its goals come from the maze's goal generators, not from a split).
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from adajepa_mini.checkpoint import load_checkpoint, trained_env
from adajepa_mini.settings import resolve_device
from adajepa_mini.data import load_goal_split
from adajepa_mini.decoder import load_decoder
from adajepa_mini.envs.layouts import EVAL_MAZES
from adajepa_mini.shipped import DEFAULT_NAME, ShippedBundle, decoder_beside, default_goal_source, episode_physics
from adajepa_mini.validation import check_choice

from .spec import PLAYABLE_MAZES

log = logging.getLogger("viewer")

DEFAULT_CHECKPOINTS = {"pushobj": ShippedBundle(DEFAULT_NAME).checkpoint,
                       "pointmaze": ShippedBundle("pointmaze").checkpoint}
"""the model each environment family plays unless ``--checkpoint`` names one of its own"""
DEFAULT_CHECKPOINT = DEFAULT_CHECKPOINTS["pushobj"]
DEFAULT_ENV = "pointmaze"
"""the environment the viewer starts on unless ``--env`` or ``--checkpoint`` says otherwise: PointMaze, whose
start (``spec.MAZE_SHOWCASE``, damping 50) is a setting where adaptation changes the outcome on average
(+20 points with GD on seeds 0-2); on PushT / PushObj the paper's loop costs a few points in distribution and
gains nothing measurable under the visual shifts (results/README.md)"""


@dataclass
class Bundle:
    """One environment family's world model, where its goals come from and its decoder (or None)."""

    env: str
    """``pushobj`` or ``pointmaze`` (what the checkpoint was trained on)"""
    model: Any
    checkpoint: Path
    decoder: Any = None
    goal_source: str | None = None
    """PushObj: the dataset or states split goals are drawn from (None for PointMaze)"""
    goal_split: Any = None
    physics: dict = field(default_factory=dict)
    """PushObj: the physics options its episodes run under (``shipped.episode_physics``: those of the
    checkpoint's training data)"""
    mazes: tuple[str, ...] = ()
    """PointMaze: the evaluation mazes this model plays (:data:`viewer.spec.PLAYABLE_MAZES`)"""


def load_bundle(checkpoint: str | Path, data: str | None = None, decoder: str | Path | None = None,
                device: str = "cpu") -> Bundle:
    """A checkpoint of either family with its goals and decoder, loaded (and so checked) here.

    ``data``: where PushObj goals come from (default: the checkpoint's dataset or the split shipped beside
    it; refused for PointMaze, whose goals come from the maze's goal generators); ``decoder``: for the
    imagination panel (default: one found beside the checkpoint, if any; a broken default is skipped);
    ``device``: where the world model plans (the decoder and the simulators stay on the CPU).
    """
    model, payload = load_checkpoint(checkpoint, device=resolve_device(device))
    env = trained_env(payload)
    if env == "pointmaze":
        if data:
            raise ValueError(f"data: {checkpoint} is a PointMaze model, whose goals come from the maze's goal "
                             "generators; --data is for PushT / PushObj checkpoints")
        mazes = PLAYABLE_MAZES.get(payload.get("dataset", {}).get("maze"), EVAL_MAZES)
        bundle = Bundle(env, model, Path(checkpoint), mazes=mazes)
    else:
        goal_source = data or default_goal_source(str(checkpoint), payload)
        bundle = Bundle(env, model, Path(checkpoint), goal_source=str(goal_source),
                        goal_split=load_goal_split(goal_source), physics=episode_physics(checkpoint, payload))
    path = Path(decoder) if decoder else decoder_beside(checkpoint)
    if path is not None:
        try:
            bundle.decoder = load_decoder(path, model)
        except Exception as e:  # noqa: BLE001 - the viewer works without imagination frames
            if decoder:
                raise
            log.warning("ignoring decoder %s: %s", path, e)
    return bundle


def load_bundles(checkpoint: str | Path | None = None, data: str | None = None,
                 decoder: str | Path | None = None, env: str | None = None,
                 device: str = "cpu") -> tuple[dict[str, Bundle], str]:
    """({env family: bundle}, the family to start on) for the viewer.

    ``checkpoint`` (with ``data`` and ``decoder``) is the model of the family it was trained on; without
    one they go with the shipped model of ``env`` (default :data:`DEFAULT_ENV`; ``pushobj``: the shipped
    ``pusht``). Every other family plays its shipped model if it ships (one that fails to load is skipped with
    a warning). The viewer starts on ``env``, else the checkpoint's family, else :data:`DEFAULT_ENV`. Every model goes to ``device``.
    """
    resolve_device(device)
    if env is not None:
        check_choice("env", env, tuple(DEFAULT_CHECKPOINTS), kind="env")
    bundles: dict[str, Bundle] = {}
    if checkpoint is None:
        first = env or DEFAULT_ENV
        default = DEFAULT_CHECKPOINTS[first]
        if not default.is_file():
            raise FileNotFoundError(f"no checkpoint given and the default {default} does not exist; "
                                    "pass --checkpoint PATH (e.g. runs/quick/model.pt)")
        bundles[first] = load_bundle(default, data, decoder, device)
    else:
        given = load_bundle(checkpoint, data, decoder, device)
        bundles[given.env] = given
    for key, path in DEFAULT_CHECKPOINTS.items():
        if key in bundles or not path.is_file():
            continue
        try:
            bundles[key] = load_bundle(path, device=device)
        except Exception as e:  # noqa: BLE001 - the viewer still plays the other family
            log.warning("ignoring the shipped %s model %s: %s", key, path, e)
    start = env or next(iter(bundles))
    if start not in bundles:
        raise FileNotFoundError(f"env: no {start} model to play: {checkpoint} is a {next(iter(bundles))} model and "
                                f"the shipped {DEFAULT_CHECKPOINTS[start]} does not exist; pass --checkpoint with a "
                                f"{start} checkpoint")
    return bundles, start

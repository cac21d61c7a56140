"""The shipped checkpoints: per name a world model, its decoder and its goal set, found through the package.

``adajepa_mini/checkpoints/`` holds, per shipped name (``pusht``, ``pushobj``, ...), the bundle that
``python -m adajepa_mini recipe NAME --ship`` writes: ``NAME.pt`` (the world model, no optimizer state),
``NAME_decoder.pt`` (its visualisation decoder), ``NAME_test.npz`` (the states-only held-out split the
evaluation goals are drawn from; for PushObj it also holds goals of the unseen shapes) and ``NAME.json``
(the recipe summary). PointMaze (``pointmaze``) ships only the model and its summary: its goals come from
the maze's goal generators and its 1-minute decoder draws the maze but not the ball. The folder is located
with ``importlib.resources``, so an installed (non-editable) package finds it too. The same file names beside any other checkpoint are found by the same rules
(:func:`decoder_beside`, :func:`goal_set_beside`), as is a training run's ``decoder.pt``.
"""
from __future__ import annotations

from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any, NamedTuple

from .checkpoint import load_checkpoint, read_checkpoint, trained_env, trained_physics
from .dataset_files import recorded_env_settings
from .decoder import DECODER_FILE, load_decoder
from .envs.pushobj import PHYSICS_DEFAULTS, recorded_physics

DEFAULT_NAME = "pusht"
"""the bundle the viewer and the notebooks use unless told otherwise"""
DECODER_SUFFIX, GOALS_SUFFIX, SUMMARY_SUFFIX = "_decoder.pt", "_test.npz", ".json"


def shipped_dir() -> Path:
    """The package's ``checkpoints`` folder (where ``recipe --ship`` writes)."""
    return Path(str(resources.files("adajepa_mini") / "checkpoints"))


def shipped_path(filename: str) -> Path:
    """A file of the shipped checkpoints folder, e.g. ``shipped_path("pusht.pt")`` (it need not exist)."""
    return shipped_dir() / filename


def shipped_names() -> list[str]:
    """Names of the shipped world models (sorted; [] when none ships)."""
    folder = shipped_dir()
    if not folder.is_dir():
        return []
    return sorted(p.stem for p in folder.glob("*.pt") if not p.name.endswith(DECODER_SUFFIX))


def decoder_beside(checkpoint: str | Path) -> Path | None:
    """The decoder of a checkpoint, if one lies beside it: ``<stem>_decoder.pt`` or a run's ``decoder.pt``."""
    ck = Path(checkpoint)
    for p in (ck.with_name(ck.stem + DECODER_SUFFIX), ck.with_name(DECODER_FILE)):
        if p.is_file():
            return p
    return None


def goal_set_beside(checkpoint: str | Path) -> Path | None:
    """The states-only goal split shipped beside a checkpoint (``<stem>_test.npz``), if there is one."""
    ck = Path(checkpoint)
    p = ck.with_name(ck.stem + GOALS_SUFFIX)
    return p if p.exists() else None


def default_goal_source(checkpoint: str | None, payload: dict | None) -> str | None:
    """Where a checkpoint's evaluation goals come from: the goal set shipped beside it if there is one,
    else the checkpoint's training dataset (None without a checkpoint payload, and for a PointMaze
    checkpoint: its goals come from the maze's goal generators)."""
    if payload is None or trained_env(payload) == "pointmaze":
        return None
    path = Path(payload.get("dataset", {}).get("path", ""))
    shipped = goal_set_beside(checkpoint)
    if shipped is not None:
        return str(shipped)
    if path.is_dir():
        return str(path)
    raise ValueError(f"the checkpoint's dataset {path} is not here and no {Path(checkpoint).stem + GOALS_SUFFIX} "
                     "ships beside it; pass --data")


def episode_physics(checkpoint: str | Path | None = None, payload: dict | None = None,
                    data: str | Path | None = None) -> dict[str, Any]:
    """The PushObj physics options (``contact_friction``, ``inertia``) that episodes for a checkpoint run under:
    those of its training data (:func:`~adajepa_mini.checkpoint.trained_physics` of ``payload``, read from
    ``checkpoint`` when not given), so a model is always evaluated in the physics it learned. Without a
    checkpoint (the oracle): the physics the goal source ``data`` was collected with; with neither, the
    defaults. A record that names no physics means friction 1 and the true inertia (the data before them)."""
    if payload is None and checkpoint is not None:
        payload = read_checkpoint(checkpoint)
    if payload is not None:
        return trained_physics(payload)
    if data is not None:
        return recorded_physics(recorded_env_settings(data), f"goal data {data}")
    return dict(PHYSICS_DEFAULTS)


class LoadedBundle(NamedTuple):
    """A world model ready to plan with, what its checkpoint holds, its decoder (None if none) and goals
    (None for PointMaze: they come from the goal generators)."""

    model: Any
    payload: dict
    decoder: Any
    goals: str | None


@dataclass(frozen=True)
class ShippedBundle:
    """The files of one shipped name (they need not exist yet: ``recipe NAME --ship`` writes them)."""

    name: str

    @property
    def checkpoint(self) -> Path:
        return shipped_path(self.name + ".pt")

    @property
    def decoder(self) -> Path:
        return shipped_path(self.name + DECODER_SUFFIX)

    @property
    def goals(self) -> Path:
        return shipped_path(self.name + GOALS_SUFFIX)

    @property
    def summary(self) -> Path:
        return shipped_path(self.name + SUMMARY_SUFFIX)

    def exists(self) -> bool:
        """Whether the world model of this name ships."""
        return self.checkpoint.is_file()

    def load(self) -> LoadedBundle:
        """The world model (eval mode), its checkpoint payload, its decoder (if shipped) and the goal set."""
        if not self.exists():
            raise FileNotFoundError(f"no shipped checkpoint {self.name!r} ({self.checkpoint}); shipped: "
                                    f"{', '.join(shipped_names()) or 'none'}; make it with "
                                    f"`python -m adajepa_mini recipe {self.name} --ship`")
        model, payload = load_checkpoint(self.checkpoint)
        decoder = load_decoder(self.decoder, model) if self.decoder.is_file() else None
        return LoadedBundle(model, payload, decoder, default_goal_source(str(self.checkpoint), payload))


def load_shipped(name: str = DEFAULT_NAME) -> LoadedBundle:
    """Load a shipped bundle by name, e.g. ``model, payload, decoder, goals = load_shipped("pusht")``."""
    return ShippedBundle(name).load()

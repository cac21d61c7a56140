"""What the viewer shows episodes of: the world model, its goal split and (optionally) a decoder."""
from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import adajepa_mini
from adajepa_mini.checkpoint import load_checkpoint
from adajepa_mini.data import load_goal_split
from adajepa_mini.evaluation import default_goal_source
from adajepa_mini.train import load_decoder

log = logging.getLogger("viewer")

DEFAULT_CHECKPOINT = Path(adajepa_mini.__file__).resolve().parent / "checkpoints" / "pusht.pt"


def find_decoder(checkpoint: str | Path) -> Path | None:
    """A decoder shipped beside a checkpoint: ``decoder.pt`` or ``<stem>_decoder.pt``."""
    ck = Path(checkpoint)
    for p in (ck.with_name(f"{ck.stem}_decoder.pt"), ck.with_name("decoder.pt")):
        if p.is_file():
            return p
    return None


def load_bundle(checkpoint: str | Path | None = None, data: str | None = None,
                decoder: str | Path | None = None) -> tuple[Any, str, Any, Any, Path]:
    """(model, goal source, its goal split, decoder or None, checkpoint path) for the viewer.

    ``checkpoint``: default the shipped ``adajepa_mini/checkpoints/pusht.pt``; ``data``: where goals come
    from (default: the checkpoint's dataset or the split shipped beside it); ``decoder``: for the
    imagination panel (default: one found beside the checkpoint, if any; a broken default is skipped).
    Everything is loaded (and so checked) here, before a server starts.
    """
    if checkpoint is None:
        if not DEFAULT_CHECKPOINT.is_file():
            raise FileNotFoundError(f"no checkpoint given and the default {DEFAULT_CHECKPOINT} does not exist; "
                                    "pass --checkpoint PATH (e.g. runs/quick/model.pt)")
        checkpoint = DEFAULT_CHECKPOINT
    model, payload = load_checkpoint(checkpoint)
    goal_source = data or default_goal_source(str(checkpoint), payload)
    split = load_goal_split(goal_source)
    dec = None
    path = Path(decoder) if decoder else find_decoder(checkpoint)
    if path is not None:
        try:
            dec = load_decoder(path, model)
        except Exception as e:  # noqa: BLE001 - the viewer works without imagination frames
            if decoder:
                raise
            log.warning("ignoring decoder %s: %s", path, e)
    return model, str(goal_source), split, dec, Path(checkpoint)

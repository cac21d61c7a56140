"""What the viewer shows episodes of: the world model, its goal split and (optionally) a decoder.

The shipped bundle and the files beside a checkpoint are found by :mod:`adajepa_mini.shipped`."""
from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

from adajepa_mini.checkpoint import load_checkpoint, trained_env
from adajepa_mini.data import load_goal_split
from adajepa_mini.decoder import load_decoder
from adajepa_mini.shipped import DEFAULT_NAME, ShippedBundle, decoder_beside, default_goal_source

log = logging.getLogger("viewer")

DEFAULT_CHECKPOINT = ShippedBundle(DEFAULT_NAME).checkpoint


def load_bundle(checkpoint: str | Path | None = None, data: str | None = None,
                decoder: str | Path | None = None) -> tuple[Any, str, Any, Any, Path]:
    """(model, goal source, its goal split, decoder or None, checkpoint path) for the viewer.

    ``checkpoint``: default the shipped ``pusht`` model; ``data``: where goals come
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
    if trained_env(payload) != "pushobj":
        raise ValueError(f"checkpoint: {checkpoint} was trained on {trained_env(payload)} data; the viewer plays "
                         "PushT / PushObj checkpoints only")
    goal_source = data or default_goal_source(str(checkpoint), payload)
    split = load_goal_split(goal_source)
    dec = None
    path = Path(decoder) if decoder else decoder_beside(checkpoint)
    if path is not None:
        try:
            dec = load_decoder(path, model)
        except Exception as e:  # noqa: BLE001 - the viewer works without imagination frames
            if decoder:
                raise
            log.warning("ignoring decoder %s: %s", path, e)
    return model, str(goal_source), split, dec, Path(checkpoint)

"""Export a finished viewer episode: an animated GIF (observation + decoded imagination) and the JSON."""
from __future__ import annotations

import io
import os
import time
from pathlib import Path

import numpy as np
from PIL import Image

from adajepa_mini.storage import atomic_write_bytes, atomic_write_json

from .stream import COLOURS, EpisodeStream, tile, upscale


def check_export_dir(export_dir: str | Path) -> Path:
    """The export folder, if it is one or can be made here (ValueError otherwise: checked at launch,
    not when Export is pressed after an episode)."""
    if not isinstance(export_dir, (str, Path)) or not str(export_dir).strip():
        raise ValueError(f"export dir must be a folder path, got {export_dir!r:.60}")
    path = Path(export_dir).expanduser()
    if path.exists() and not path.is_dir():
        raise ValueError(f"export dir {path} exists and is not a folder")
    parent = next(p for p in (path, *path.parents) if p.exists())
    if not parent.is_dir() or not os.access(parent, os.W_OK | os.X_OK):
        raise ValueError(f"export dir {path} cannot be created: {parent} is not a writable folder")
    return path


def gif_frames(stream: EpisodeStream, scale: int = 2) -> list[Image.Image]:
    """One frame per MPC step: a row per agent (colour bar on top) of the observation then the
    decoded imagined frames now..+H (observation only without a decoder)."""
    frames = []
    for k in range(1, stream.n_steps + 1):
        rows = []
        for a in stream.agents:
            t = stream.tracks[a]
            if not t.steps:
                continue
            s = t.steps[min(k, len(t.steps)) - 1]
            row = [s.observation] + (list(s.imagined_frames) if s.imagined_frames is not None else [])
            bar = np.broadcast_to(np.array(COLOURS[a], np.uint8), (4, row[0].shape[1], 3))
            rows.append(tile([np.concatenate([bar, im], 0) for im in row], axis=1, gap=4))
        frames.append(Image.fromarray(upscale(tile(rows, axis=0, gap=4), scale)))
    return frames


def export_episode(stream: EpisodeStream, export_dir: str | Path, extra: dict | None = None) -> Path:
    """Write ``episode.gif`` and ``episode.json`` into a new, named folder under ``export_dir``."""
    if not stream.finished or stream.n_steps == 0:
        raise ValueError("no finished episode to export: run one first")
    cfg = stream.config
    what = cfg.get("maze") if cfg.get("env") == "PointMaze" else cfg.get("shape", "episode")
    name = (f"{time.strftime('%Y%m%d-%H%M%S')}_{what}_"
            f"{str(cfg.get('mode', '')).replace(' ', '-')}_s{cfg.get('seed')}_i{cfg.get('index')}")
    out = Path(export_dir) / name
    frames = gif_frames(stream)
    buf = io.BytesIO()
    frames[0].save(buf, format="GIF", save_all=True, append_images=frames[1:], duration=300, loop=0)
    atomic_write_bytes(out / "episode.gif", buf.getvalue())
    atomic_write_json(out / "episode.json", {**stream.to_json(), **(extra or {})})
    return out

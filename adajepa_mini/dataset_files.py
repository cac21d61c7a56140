"""Dataset files on disk: the directory format, its verified loading, and states-only goal splits.

A dataset directory holds, per split (``train``, ``test``), NumPy arrays
``{split}_states.npy`` (N, T+1, 7) float64, ``{split}_actions.npy`` (N, T, 2) float32,
``{split}_frames.npy`` (N, T+1, H, W, 3) uint8 (clean renders) and ``{split}_contacts.npy`` (N, T)
uint8 (physics substeps with pusher-block contact per env step). A PointMaze dataset has 4-D states
(x, y, vx, vy; contacts count substeps with the ball on a wall), no shape names, and per split
``{split}_layout_index.npy`` (N,) int64: each trajectory's index into ``meta["env_config"]["layouts"]``.
Then ``meta.json`` (written last, by
:func:`adajepa_mini.data.collect`): a missing or partial one means "not a dataset". Loading verifies
every file against ``meta.json`` (header, size, CRC-32; datasets written before the checksums still
load, checked by header and size) and refuses NaN / inf and arrays that do not fit together.
"""
from __future__ import annotations

import io
import json
import math
import os
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .envs import SHAPES
from .storage import atomic_write_bytes

FORMAT = "adajepa_mini.dataset"
VERSION = 1
SPLITS = ("train", "test")
ARRAYS = ("states", "actions", "frames", "contacts")
STATE_DIMS = {"pushobj": 7, "pointmaze": 4}
"""state size per env family"""


class DatasetError(ValueError):
    """A dataset directory that is missing, incomplete, corrupt or from another format."""


def is_dataset_dir(path: str | Path) -> bool:
    """Whether ``path`` is a directory that collect wrote (its ``meta.json`` names this dataset format)."""
    try:
        meta = json.loads((Path(path) / "meta.json").read_text())
    except (OSError, ValueError):
        return False
    return isinstance(meta, dict) and meta.get("format") == FORMAT


def array_crc32(arr: np.ndarray) -> int:
    """CRC-32 of an array's bytes in C order (about 1.3 GB/s: 2 s for the largest recipe's frames)."""
    return zlib.crc32(np.ascontiguousarray(arr).reshape(-1).view(np.uint8))


# ----------------------------------------------------------------------------------- loading
@dataclass
class Split:
    """One split of a dataset (arrays indexed by trajectory; ``frames`` is None for a states-only split)."""

    states: np.ndarray
    actions: np.ndarray
    frames: np.ndarray | None
    contacts: np.ndarray
    shapes: list[str]
    """block shape per trajectory (PushObj; empty for PointMaze)"""
    layout_index: np.ndarray | None = None
    """PointMaze: index of each trajectory's layout in the dataset's ``env_config["layouts"]``"""

    def __len__(self) -> int:
        return len(self.states)


@dataclass
class OfflineDataset:
    """A loaded dataset: its metadata and splits."""

    path: Path
    meta: dict
    splits: dict[str, Split]

    @property
    def stats(self) -> dict[str, list[float]]:
        return self.meta["stats"]

    @property
    def image_size(self) -> int:
        return int(self.meta["env_config"]["image_size"])

    def __getitem__(self, split: str) -> Split:
        if split not in self.splits:
            raise KeyError(f"unknown split {split!r}; valid: {', '.join(self.splits)}")
        return self.splits[split]


def load_dataset(path: str | Path, mmap: bool = False) -> OfflineDataset:
    """Load a dataset directory, verified; raises :class:`DatasetError` naming the file at fault.

    Refused: a missing directory or ``meta.json`` (an interrupted collection never writes it), a corrupt
    or foreign ``meta.json``, a missing, truncated or unreadable array, one whose shape, dtype or CRC-32
    differs from ``meta.json`` (datasets from before the checksums are checked without it), non-finite
    states or actions, and per-split shape lists or statistics that do not fit the arrays. With ``mmap``
    the frames are mapped, not read, so their checksum is skipped (their size is still checked).
    """
    path = Path(path)
    meta_path = path / "meta.json"
    if not path.is_dir():
        raise DatasetError(f"{path} is not a directory; create a dataset with `python -m adajepa_mini collect`")
    if not meta_path.exists():
        raise DatasetError(f"{path} has no meta.json: not a complete adajepa-mini dataset "
                           "(an interrupted collection never writes it)")
    try:
        meta = json.loads(meta_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DatasetError(f"{meta_path} is corrupt: {e}") from e
    if not isinstance(meta, dict) or meta.get("format") != FORMAT or meta.get("version") != VERSION:
        found = (meta.get("format"), meta.get("version")) if isinstance(meta, dict) else (None, None)
        raise DatasetError(f"{path} is not a {FORMAT} v{VERSION} dataset (found {found[0]!r} v{found[1]!r})")
    try:
        files, split_meta, stats = meta["files"], meta["splits"], meta["stats"]
        n_layouts = len(meta["env_config"]["layouts"]) if meta.get("env") == "pointmaze" else None
        splits = {split: _load_split(path, split, files, split_meta[split], mmap, n_layouts) for split in SPLITS}
    except (KeyError, TypeError) as e:
        raise DatasetError(f"{meta_path} is corrupt: it lacks or mangles the entry {e}") from e
    _check_stats(meta_path, stats)
    return OfflineDataset(path=path, meta=meta, splits=splits)


def _load_split(path: Path, split: str, files: dict, split_meta: dict, mmap: bool,
                n_layouts: int | None = None) -> Split:
    arrays = {}
    for name in ARRAYS + (("layout_index",) if n_layouts is not None else ()):
        fname = f"{split}_{name}.npy"
        _check_npy_header(path / fname, files.get(fname))
        try:
            arr = np.load(path / fname, mmap_mode="r" if mmap else None, allow_pickle=False)
        except (OSError, ValueError, EOFError) as e:
            raise DatasetError(f"{path / fname} is missing or corrupt: {e}") from e
        expect = files[fname]
        if "crc32" in expect and not (mmap and name == "frames") and array_crc32(arr) != expect["crc32"]:
            raise DatasetError(f"{path / fname} is corrupt: its CRC-32 differs from the one meta.json recorded "
                               "when it was written; re-collect the dataset")
        if arr.dtype.kind == "f" and not np.isfinite(arr).all():
            traj = int(np.argwhere(~np.isfinite(arr))[0, 0])
            raise DatasetError(f"{path / fname} holds NaN or inf (first in trajectory {traj}); re-collect the dataset")
        arrays[name] = arr
    _check_split(path, split, arrays, list(split_meta["shapes"]), n_layouts)
    return Split(**arrays, shapes=list(split_meta["shapes"]))


def _check_npy_header(f: Path, expect: dict | None) -> None:
    """Refuse an .npy file whose header is unreadable, disagrees with meta.json's shape and dtype, or whose size
    is not header + data (truncated or extended), before any array memory is allocated."""
    try:
        with open(f, "rb") as fh:
            version = np.lib.format.read_magic(fh)
            read = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
            shape, _, dtype = read(fh)
            offset, size = fh.tell(), os.fstat(fh.fileno()).st_size
    except Exception as e:  # a damaged header raises OSError, ValueError, SyntaxError, tokenize.TokenError...
        raise DatasetError(f"{f} is missing or corrupt: {type(e).__name__}: {e}") from e
    if expect is None or list(shape) != expect.get("shape") or str(dtype) != expect.get("dtype"):
        raise DatasetError(f"{f} has shape {shape} {dtype}, meta.json says {expect}")
    want = offset + math.prod(shape) * dtype.itemsize
    if size != want:
        raise DatasetError(f"{f} is corrupt: {size} bytes where its header needs {want} "
                           f"({'truncated' if size < want else 'extra bytes'})")


def _check_split(source: Path, split: str, arrays: dict[str, np.ndarray], shapes: list,
                 n_layouts: int | None = None) -> None:
    """Refuse arrays of one split whose trajectory counts, lengths or shape names do not fit together
    (``n_layouts``: a PointMaze split, 4-D states, its ``layout_index`` in [0, n_layouts))."""
    s, a, c = arrays["states"].shape, arrays["actions"].shape, arrays["contacts"].shape
    f = arrays["frames"].shape if arrays.get("frames") is not None else None
    maze = n_layouts is not None
    dim = STATE_DIMS["pointmaze" if maze else "pushobj"]
    ok = (len(s) == 3 and s[2] == dim and a == (s[0], s[1] - 1, 2) and c == (s[0], s[1] - 1)
          and (f is None or f[:2] == s[:2]) and len(shapes) == (0 if maze else s[0]))
    if not ok:
        raise DatasetError(f"{source} ({split} split) does not fit together: states {s} ({dim}-D expected), "
                           f"actions {a}, contacts {c}" + (f", frames {f}" if f else "") + f", {len(shapes)} shape names")
    if maze:
        li = arrays["layout_index"]
        if li.shape != (s[0],) or li.dtype.kind not in "iu" or (len(li) and not 0 <= li.min() <= li.max() < n_layouts):
            raise DatasetError(f"{source} ({split} split): layout_index {li.shape} {li.dtype} must be (N,) integers "
                               f"in [0, {n_layouts}) for the dataset's {n_layouts} layouts")
        return
    unknown = sorted({str(x) for x in shapes} - set(SHAPES))
    if unknown:
        raise DatasetError(f"{source} ({split} split) names unknown shapes {unknown}; valid shapes: {', '.join(SHAPES)}")


def _check_stats(meta_path: Path, stats: dict) -> None:
    """Refuse normalisation statistics that are missing, of mismatched length, non-finite or with std <= 0."""
    try:
        for kind in ("proprio", "action"):
            mean, std = np.asarray(stats[f"{kind}_mean"], float), np.asarray(stats[f"{kind}_std"], float)
            if mean.ndim != 1 or mean.shape != std.shape or not (np.isfinite(mean).all() and np.isfinite(std).all()
                                                                  and (std > 0).all()):
                raise DatasetError(f"{meta_path} has bad {kind} statistics (mean {mean.tolist()}, std {std.tolist()})")
    except (KeyError, TypeError, ValueError) as e:
        if isinstance(e, DatasetError):
            raise
        raise DatasetError(f"{meta_path} is corrupt: its normalisation statistics are missing or malformed ({e})") from e


def save_states_split(split: Split, path: str | Path, meta: dict | None = None) -> None:
    """Save a split without its frames (states, actions, contacts, shapes) as a small ``.npz``, atomically.

    Frames are clean renders of the states, so goals can be drawn from this file alone (the shipped
    checkpoints carry their test split this way).
    """
    buf = io.BytesIO()
    np.savez_compressed(buf, states=split.states, actions=split.actions, contacts=split.contacts,
                        shapes=np.array(split.shapes), meta=np.array(json.dumps(meta or {})))
    atomic_write_bytes(path, buf.getvalue())


def concat_splits(splits: list[Split]) -> Split:
    """One states-only split holding the trajectories of several (equal-length) splits, in order."""
    if len({sp.states.shape[1:] for sp in splits}) != 1:
        raise ValueError("splits to concatenate must have trajectories of equal length")
    return Split(states=np.concatenate([np.asarray(sp.states) for sp in splits]),
                 actions=np.concatenate([np.asarray(sp.actions) for sp in splits]), frames=None,
                 contacts=np.concatenate([np.asarray(sp.contacts) for sp in splits]),
                 shapes=[s for sp in splits for s in sp.shapes])


def recorded_env_settings(source: str | Path) -> dict:
    """The env settings a goal source records: a dataset directory's ``env_config``, or the collect config a
    states-only ``.npz`` carries ({} when it carries none). Read for the physics a dataset was collected with
    (:func:`adajepa_mini.envs.pushobj.recorded_physics`)."""
    source = Path(source)
    try:
        if source.suffix == ".npz":
            with np.load(source, allow_pickle=False) as z:
                meta = json.loads(str(z["meta"])) if "meta" in z.files else {}
        else:
            meta = json.loads((source / "meta.json").read_text()).get("env_config", {})
    except (OSError, ValueError, KeyError, EOFError, AttributeError, zipfile.BadZipFile, zlib.error) as e:
        raise DatasetError(f"{source} is missing or corrupt: its recorded env settings are unreadable ({e})") from e
    if not isinstance(meta, dict):
        raise DatasetError(f"{source} is corrupt: its recorded env settings are not a mapping ({meta!r})")
    return meta


def load_goal_split(source: str | Path, split: str = "test") -> Split:
    """The split to draw goals from: a dataset directory, or a states-only ``.npz`` from save_states_split."""
    source = Path(source)
    if source.suffix == ".npz":
        try:
            with np.load(source, allow_pickle=False) as z:  # members are zip entries: reading checks their CRC-32
                arrays = {k: z[k] for k in ("states", "actions", "contacts")}
                shapes = [str(s) for s in z["shapes"]]
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, zlib.error) as e:
            raise DatasetError(f"{source} is missing, corrupt or not a states split: {e}") from e
        for name in ("states", "actions"):
            if not np.issubdtype(arrays[name].dtype, np.floating) or not np.isfinite(arrays[name]).all():
                raise DatasetError(f"{source}: {name} must be finite floating-point numbers")
        _check_split(source, "states-only", arrays, shapes)
        return Split(**arrays, frames=None, shapes=shapes)
    return load_dataset(source, mmap=True)[split]

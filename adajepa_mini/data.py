"""Offline data: reward-free exploration trajectories, their storage, training windows and goals.

A dataset directory holds, per split (``train``, ``test``), NumPy arrays
``{split}_states.npy`` (N, T+1, 7) float64, ``{split}_actions.npy`` (N, T, 2) float32,
``{split}_frames.npy`` (N, T+1, H, W, 3) uint8 (clean renders) and ``{split}_contacts.npy`` (N, T)
uint8 (physics substeps with pusher-block contact per env step), plus ``meta.json`` (env config,
per-trajectory shapes, policy, normalisation statistics from the training split, summary, and per file
its shape, dtype and the CRC-32 of its array bytes). The directory is written atomically: a missing or
partial ``meta.json`` means "not a dataset"; ``meta.json`` also marks the directory as ours, so
``overwrite`` replaces a dataset and nothing else. Loading verifies every file against ``meta.json``
(datasets written before the checksums still load, checked by shape and dtype) and refuses NaN / inf.
"""
from __future__ import annotations

import json
import math
import os
import time
import zipfile
import zlib
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from .envs import IMAGE_SIZE_RANGE, SHAPES, PushObjEnv, wrap_angle
from .storage import atomic_directory, atomic_write_json, check_writable_output
from .validation import check_names, check_number

FORMAT = "adajepa_mini.dataset"
VERSION = 1
ENVS = ("pushobj",)
SPLITS = ("train", "test")
ARRAYS = ("states", "actions", "frames", "contacts")
FRAMESKIP = 5
HISTORY = 3


COLLECT_RANGES = {"trajectories": (1, 100_000), "steps": (HISTORY * FRAMESKIP, 10_000),
                  "seed": (0, 2**63 - 1), "image_size": IMAGE_SIZE_RANGE}
"""closed ranges of the integer collect options (``test_fraction`` is in [0, 1) and leaves a training
trajectory; the frames must also fit in :data:`MAX_FRAME_BYTES`)"""
MAX_FRAME_BYTES = 8 * 2**30
"""largest trajectories x (steps + 1) x image_size^2 x 3 bytes of frames a collection may hold (collect keeps
them in memory, about twice over while writing; the largest recipe needs 2.5 GB)"""
POLICY_RANGES = {"push_prob": (0.0, 1.0), "push_speed": (0.0, 1.0), "wander_std": (0.0, 1.0),
                 "noise": (0.0, 1.0), "segment": (1, 10_000)}
"""closed ranges of the exploration policy's knobs (``push_speed``, ``segment``: both ends of a (lo, hi) pair)"""


class DatasetError(ValueError):
    """A dataset directory that is missing, incomplete, corrupt or from another format."""


def is_dataset_dir(path: str | Path) -> bool:
    """Whether ``path`` is a directory that collect wrote (its ``meta.json`` names this dataset format)."""
    try:
        meta = json.loads((Path(path) / "meta.json").read_text())
    except (OSError, ValueError):
        return False
    return isinstance(meta, dict) and meta.get("format") == FORMAT


# ------------------------------------------------------------------------------- exploration
@dataclass
class PolicyConfig:
    """Contact-biased random exploration (actions are relative: 1.0 = 100 px target offset)."""

    push_prob: float = 0.7
    """probability that a new segment heads for (and through) a random point on the block"""
    push_speed: tuple[float, float] = (0.08, 0.25)
    """range of the action norm while pushing (0.2 is about 20 px per step, the reference's scale)"""
    wander_std: float = 0.2
    """stationary std of the smooth random walk used when not pushing"""
    noise: float = 0.05
    """std of the Gaussian noise added to push actions"""
    segment: tuple[int, int] = (5, 20)
    """range of segment lengths in env steps (a new mode is drawn after each)"""

    def validate(self) -> None:
        """Check every knob against :data:`POLICY_RANGES` (one ValueError naming it)."""
        for name in ("push_prob", "wander_std", "noise"):
            check_number(f"policy.{name}", getattr(self, name), *POLICY_RANGES[name])
        for name in ("push_speed", "segment"):
            pair = getattr(self, name)
            if isinstance(pair, (str, bytes)) or not hasattr(pair, "__len__") or len(pair) != 2:
                raise ValueError(f"policy.{name} must be a (low, high) pair, got {pair!r}")
            lo, hi = (check_number(f"policy.{name}", v, *POLICY_RANGES[name], integer=name == "segment")
                      for v in pair)
            if lo > hi:
                raise ValueError(f"policy.{name} must be a (low, high) pair with low <= high, got {tuple(pair)!r}")


class ExplorationPolicy:
    """Alternates smooth random walks with pushes toward a random point on the block."""

    def __init__(self, cfg: PolicyConfig, env: PushObjEnv, rng: np.random.Generator):
        self.cfg, self.env, self.rng = cfg, env, rng
        self.left, self.mode, self.prev = 0, "wander", np.zeros(2)
        self.speed, self.point = 0.0, np.zeros(2)

    def _new_segment(self) -> None:
        c, rng = self.cfg, self.rng
        self.left = int(rng.integers(c.segment[0], c.segment[1] + 1))
        self.mode = "push" if rng.random() < c.push_prob else "wander"
        self.speed = float(rng.uniform(*c.push_speed))
        x0, y0, x1, y1 = self.env.shape.boxes[rng.integers(len(self.env.shape.boxes))]
        self.point = np.array([rng.uniform(x0, x1), rng.uniform(y0, y1)])

    def __call__(self, state: np.ndarray) -> np.ndarray:
        if self.left <= 0:
            self._new_segment()
        self.left -= 1
        c, rng = self.cfg, self.rng
        if self.mode == "push":
            ca, sa = math.cos(state[4]), math.sin(state[4])
            px, py = self.point
            target = state[2:4] + np.array([ca * px - sa * py, sa * px + ca * py])
            d = target - state[:2]
            a = d / (np.linalg.norm(d) + 1e-8) * self.speed + rng.normal(0, c.noise, 2)
        else:
            rho = 0.8
            a = rho * self.prev + rng.normal(0, c.wander_std * math.sqrt(1 - rho * rho), 2)
        self.prev = np.clip(a, -1.0, 1.0)
        return self.prev.astype(np.float32)


# -------------------------------------------------------------------------------- collection
@dataclass
class CollectConfig:
    """Arguments of ``python -m adajepa_mini collect``."""

    out: str
    """output dataset directory (written atomically)"""
    env: str = "pushobj"
    """environment family"""
    shapes: tuple[str, ...] = ("T",)
    """block shapes, used round-robin over trajectories"""
    trajectories: int = 200
    """number of trajectories before the train/test split"""
    steps: int = 100
    """env steps per trajectory"""
    seed: int = 0
    """master seed (trajectory i uses the seed sequence [seed, i])"""
    image_size: int = 64
    """rendered frame size in pixels"""
    test_fraction: float = 0.1
    """fraction of trajectories held out for testing (kept only if they touch the block)"""
    overwrite: bool = False
    """replace an existing dataset directory (only once the new one is complete)"""
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    """exploration policy"""

    def validate(self) -> None:
        """Check every option before any work: one ValueError naming the option, the value and the range."""
        if not isinstance(self.out, (str, Path)) or not str(self.out).strip():
            raise ValueError(f"out must be a directory path, got {self.out!r}")
        if self.env not in ENVS:
            raise ValueError(f"unknown env {self.env!r}; valid envs: {', '.join(ENVS)}")
        check_names("shapes", self.shapes, SHAPES, kind="shape")
        for name, (lo, hi) in COLLECT_RANGES.items():
            check_number(name, getattr(self, name), lo, hi, integer=True)
        check_number("test_fraction", self.test_fraction, 0.0, 1.0, hi_open=True)
        if int(round(self.test_fraction * self.trajectories)) >= self.trajectories:
            raise ValueError(f"test_fraction {self.test_fraction} holds out all {self.trajectories} trajectories; "
                             "lower it or collect more (at least one must remain for training)")
        frame_bytes = self.trajectories * (self.steps + 1) * self.image_size ** 2 * 3
        if frame_bytes > MAX_FRAME_BYTES:
            raise ValueError(f"trajectories x (steps + 1) x image_size^2 x 3 = {frame_bytes / 2**30:.1f} GiB of "
                             f"frames exceeds the {MAX_FRAME_BYTES / 2**30:g} GiB limit; collect fewer or smaller")
        if not isinstance(self.policy, PolicyConfig):
            raise ValueError(f"policy must be a PolicyConfig, got {self.policy!r}")
        self.policy.validate()


def _rollout(env: PushObjEnv, policy: ExplorationPolicy, steps: int, seed: int):
    obs, info = env.reset(seed=seed)
    states = [info["state"]]
    frames = [obs["pixels"]]
    actions, contacts = [], []
    for _ in range(steps):
        a = policy(states[-1])
        obs, _, _, _, info = env.step(a)
        states.append(info["state"])
        frames.append(obs["pixels"])
        actions.append(a)
        contacts.append(info["contacts"])
    return (np.stack(states), np.stack(actions).astype(np.float32), np.stack(frames),
            np.array(contacts, dtype=np.uint8))


def _trajectory_seed(seed: int, i: int) -> int:
    return int(np.random.SeedSequence([seed, i]).generate_state(1)[0])


def collect(cfg: CollectConfig, progress: bool = True) -> Path:
    """Collect a dataset with the exploration policy and write it atomically; returns its path.

    The config and the output are checked first: an existing ``out`` is replaced only with ``overwrite``
    and only if it is a dataset (:func:`is_dataset_dir`), refused before any trajectory is collected.
    """
    cfg.validate()
    check_writable_output(cfg.out, "directory", cfg.overwrite, is_ours=is_dataset_dir, what="dataset")
    t0 = time.perf_counter()
    envs = {s: PushObjEnv(shape=s, image_size=cfg.image_size) for s in cfg.shapes}
    runs, shapes = [], []
    for i in tqdm(range(cfg.trajectories), desc="collect", unit="traj", disable=not progress):
        shape = cfg.shapes[i % len(cfg.shapes)]
        seed = _trajectory_seed(cfg.seed, i)
        policy = ExplorationPolicy(cfg.policy, envs[shape], np.random.default_rng(seed))
        runs.append(_rollout(envs[shape], policy, cfg.steps, seed))
        shapes.append(shape)
    n_test = int(round(cfg.test_fraction * cfg.trajectories))
    is_test = np.zeros(cfg.trajectories, bool)
    if n_test:
        is_test[np.random.default_rng(cfg.seed).choice(cfg.trajectories, n_test, replace=False)] = True
    touched = np.array([r[3].sum() > 0 for r in runs])
    split_idx = {"train": np.flatnonzero(~is_test), "test": np.flatnonzero(is_test & touched)}
    meta = {"format": FORMAT, "version": VERSION, "env": cfg.env,
            "env_config": {"image_size": cfg.image_size, "shapes": list(cfg.shapes)},
            "config": asdict(cfg), "splits": {}, "files": {}}
    with atomic_directory(cfg.out, overwrite=cfg.overwrite, is_ours=is_dataset_dir, what="dataset") as tmp:
        for split, idx in split_idx.items():
            arrays = {name: np.stack([runs[i][k] for i in idx]) if len(idx) else
                      np.zeros((0,) + runs[0][k].shape, runs[0][k].dtype)
                      for k, name in enumerate(ARRAYS)}
            for name, arr in arrays.items():
                np.save(tmp / f"{split}_{name}.npy", arr)
                meta["files"][f"{split}_{name}.npy"] = {"shape": list(arr.shape), "dtype": str(arr.dtype),
                                                        "crc32": array_crc32(arr)}
            meta["splits"][split] = {"trajectories": len(idx), "shapes": [shapes[i] for i in idx],
                                     "source_index": idx.tolist()}
        train = [runs[i] for i in split_idx["train"]]
        meta["stats"] = normalisation_stats(np.stack([r[0] for r in train]), np.stack([r[1] for r in train]))
        meta["summary"] = summarise(runs, touched, split_idx, time.perf_counter() - t0)
        atomic_write_json(tmp / "meta.json", meta)  # written last: its presence marks completeness
    return Path(cfg.out)


def array_crc32(arr: np.ndarray) -> int:
    """CRC-32 of an array's bytes in C order (about 1.3 GB/s: 2 s for the largest recipe's frames)."""
    return zlib.crc32(np.ascontiguousarray(arr).reshape(-1).view(np.uint8))


def proprio_from_states(states: np.ndarray) -> np.ndarray:
    """Agent x, y, vx, vy (float32) from 7-D states."""
    return states[..., [0, 1, 5, 6]].astype(np.float32)


def normalisation_stats(states: np.ndarray, actions: np.ndarray) -> dict[str, list[float]]:
    """Mean/std of proprio (4-D) and of the 10-D frameskip action (the 2-D stats tiled 5 times)."""
    prop = proprio_from_states(states).reshape(-1, 4).astype(np.float64)
    act = actions.reshape(-1, 2).astype(np.float64)
    floor = 1e-6
    return {"proprio_mean": prop.mean(0).tolist(), "proprio_std": np.maximum(prop.std(0), floor).tolist(),
            "action_mean": np.tile(act.mean(0), FRAMESKIP).tolist(),
            "action_std": np.tile(np.maximum(act.std(0), floor), FRAMESKIP).tolist()}


def block_motion(states: np.ndarray, offset: int) -> tuple[np.ndarray, np.ndarray]:
    """Block displacement (px) and |angle change| (rad) between t and t + offset, for every t."""
    d = np.linalg.norm(states[..., offset:, 2:4] - states[..., :-offset, 2:4], axis=-1)
    a = np.abs(wrap_angle(states[..., offset:, 4] - states[..., :-offset, 4]))
    return d, a


def summarise(runs, touched, split_idx, seconds: float) -> dict:
    """Headline statistics of a collection: contact fraction, motion scale, action spread."""
    states = np.stack([r[0] for r in runs])
    actions = np.stack([r[1] for r in runs])
    contacts = np.stack([r[3] for r in runs])
    d, a = block_motion(states, 25) if states.shape[1] > 25 else (np.zeros(1), np.zeros(1))
    agent_step = np.linalg.norm(np.diff(states[..., :2], axis=1), axis=-1)
    return {"trajectories": len(runs), "train": int(len(split_idx["train"])),
            "test": int(len(split_idx["test"])),
            "contact_fraction": float(touched.mean()),
            "contact_step_fraction": float((contacts > 0).mean()),
            "action_std": actions.reshape(-1, 2).std(0).tolist(),
            "agent_px_per_step_median": float(np.median(agent_step)),
            "block_move_25_median_px": float(np.median(d)),
            "block_move_25_p90_px": float(np.percentile(d, 90)),
            "block_turn_25_median_rad": float(np.median(a)),
            "seconds": round(seconds, 2)}


# ----------------------------------------------------------------------------------- loading
@dataclass
class Split:
    """One split of a dataset (arrays indexed by trajectory; ``frames`` is None for a states-only split)."""

    states: np.ndarray
    actions: np.ndarray
    frames: np.ndarray | None
    contacts: np.ndarray
    shapes: list[str]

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
        splits = {split: _load_split(path, split, files, split_meta[split], mmap) for split in SPLITS}
    except (KeyError, TypeError) as e:
        raise DatasetError(f"{meta_path} is corrupt: it lacks or mangles the entry {e}") from e
    _check_stats(meta_path, stats)
    return OfflineDataset(path=path, meta=meta, splits=splits)


def _load_split(path: Path, split: str, files: dict, split_meta: dict, mmap: bool) -> Split:
    arrays = {}
    for name in ARRAYS:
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
    _check_split(path, split, arrays, list(split_meta["shapes"]))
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


def _check_split(source: Path, split: str, arrays: dict[str, np.ndarray], shapes: list) -> None:
    """Refuse arrays of one split whose trajectory counts, lengths or shape names do not fit together."""
    s, a, c = arrays["states"].shape, arrays["actions"].shape, arrays["contacts"].shape
    f = arrays["frames"].shape if arrays.get("frames") is not None else None
    ok = (len(s) == 3 and s[2] == 7 and a == (s[0], s[1] - 1, 2) and c == (s[0], s[1] - 1)
          and (f is None or f[:2] == s[:2]) and len(shapes) == s[0])
    if not ok:
        raise DatasetError(f"{source} ({split} split) does not fit together: states {s}, actions {a}, contacts {c}"
                           + (f", frames {f}" if f else "") + f", {len(shapes)} shape names")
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


# ----------------------------------------------------------------------------------- windows
class WindowDataset(torch.utils.data.Dataset):
    """Training windows: ``history`` frames + 1 target frame at stride ``frameskip``.

    Each item has ``pixels`` (history+1, H, W, 3) uint8, ``proprio`` (history+1, 4), ``state``
    (history+1, 7) and ``actions`` (history, 2 * frameskip): the frameskip env actions that follow
    each history frame, concatenated. Proprio and actions are raw env units unless ``normalize``
    (then standardised with the training-split ``stats`` stored in the dataset; the world model
    normally applies those statistics itself, so training uses raw values).
    """

    def __init__(self, split: Split, stats: dict | None = None, history: int = HISTORY,
                 frameskip: int = FRAMESKIP, normalize: bool = False):
        self.split, self.history, self.frameskip = split, history, frameskip
        n, t1 = split.states.shape[:2]
        span = history * frameskip
        starts = np.arange(0, t1 - span)  # frames start .. start + span must exist (t1 = T + 1)
        self.index = np.stack(np.meshgrid(np.arange(n), starts, indexing="ij"), -1).reshape(-1, 2)
        self.offsets = np.arange(history + 1) * frameskip
        self.normalize = normalize
        if normalize:
            if stats is None:
                raise ValueError("normalize=True needs the dataset's stats")
            self.stats = {k: np.asarray(v, np.float32) for k, v in stats.items()}

    def __len__(self) -> int:
        return len(self.index)

    def batch(self, idx: np.ndarray) -> dict[str, torch.Tensor]:
        """Vectorised gather of the windows ``idx`` (much faster than a DataLoader on 2 cores)."""
        traj, start = self.index[idx, 0], self.index[idx, 1]
        t = start[:, None] + self.offsets[None]                          # (B, history+1)
        s = self.split
        states = s.states[traj[:, None], t]
        a_t = start[:, None] + np.arange(self.history * self.frameskip)[None]
        actions = s.actions[traj[:, None], a_t].reshape(len(idx), self.history, 2 * self.frameskip)
        proprio = proprio_from_states(states)
        if self.normalize:
            proprio = (proprio - self.stats["proprio_mean"]) / self.stats["proprio_std"]
            actions = (actions - self.stats["action_mean"]) / self.stats["action_std"]
        return {"pixels": torch.from_numpy(np.ascontiguousarray(s.frames[traj[:, None], t])),
                "proprio": torch.from_numpy(proprio.astype(np.float32)),
                "actions": torch.from_numpy(actions.astype(np.float32)),
                "state": torch.from_numpy(states)}

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        return {k: v[0] for k, v in self.batch(np.array([i])).items()}

    def batches(self, batch_size: int, rng: np.random.Generator, shuffle: bool = True):
        """Iterate over the windows in batches (one epoch), shuffled with ``rng``."""
        order = rng.permutation(len(self)) if shuffle else np.arange(len(self))
        for i in range(0, len(order), batch_size):
            yield self.batch(order[i:i + batch_size])


def save_states_split(split: Split, path: str | Path, meta: dict | None = None) -> None:
    """Save a split without its frames (states, actions, contacts, shapes) as a small ``.npz``, atomically.

    Frames are clean renders of the states, so goals can be drawn from this file alone (the shipped
    checkpoints carry their test split this way).
    """
    import io

    from .storage import atomic_write_bytes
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


# ------------------------------------------------------------------------------------- goals
@dataclass
class Goal:
    """One evaluation problem: start at ``start_state``, reach ``goal_state`` (recorded, not replayed)."""

    traj: int
    t: int
    shape: str
    start_state: np.ndarray
    goal_state: np.ndarray
    goal_pixels: np.ndarray
    """the recorded clean goal frame (an evaluation env re-renders it with its own shift)"""


def _frame(split: Split, i: int, t: int) -> np.ndarray:
    if split.frames is not None:
        return np.array(split.frames[i, t])
    return PushObjEnv(shape=split.shapes[i]).render_state(split.states[i, t], clean=True)


def sample_goals(split: Split, n: int, seed: int, offset: int = 25, shape: str | None = None,
                 min_block_move: float = 0.0, min_block_turn: float = 0.0) -> list[Goal]:
    """Draw ``n`` start/goal pairs (goal = the state ``offset`` env steps later) reproducibly.

    Candidates are held-out (t, t + offset) segments of trajectories with the given shape whose block
    moves at least ``min_block_move`` px or turns at least ``min_block_turn`` rad; drawn without
    replacement while possible.
    """
    if shape is not None and shape not in SHAPES:
        raise ValueError(f"unknown shape {shape!r}; valid shapes: {', '.join(SHAPES)}")
    trajs = np.array([i for i, s in enumerate(split.shapes) if shape is None or s == shape], int)
    if len(trajs) == 0:
        raise ValueError(f"no trajectories with shape {shape!r} in this split "
                         f"(it has {sorted(set(split.shapes))}); collect some with --shapes {shape}")
    states = np.asarray(split.states[trajs])
    d, a = block_motion(states, offset)
    ok = np.ones_like(d, bool)
    if min_block_move > 0 or min_block_turn > 0:
        ok = ((d >= min_block_move) if min_block_move > 0 else False) | \
             ((a >= min_block_turn) if min_block_turn > 0 else False)
    cand = np.argwhere(ok)
    if len(cand) == 0:
        raise ValueError("no segment satisfies the goal filters; lower min_block_move/min_block_turn")
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(cand), n, replace=n > len(cand))
    goals = []
    for j, t in cand[pick]:
        i = int(trajs[j])
        goals.append(Goal(traj=i, t=int(t), shape=split.shapes[i],
                          start_state=np.array(split.states[i, t]),
                          goal_state=np.array(split.states[i, t + offset]),
                          goal_pixels=_frame(split, i, t + offset)))
    return goals

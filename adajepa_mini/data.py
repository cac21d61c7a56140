"""Offline data: reward-free exploration trajectories and their collection.

``collect`` writes a dataset directory (format and verified loading: :mod:`adajepa_mini.dataset_files`,
whose names are re-exported here): per split, states, actions, clean frames and contacts, plus
``meta.json`` (env config, per-trajectory shapes, policy, normalisation statistics from the training
split, summary, and per file its shape, dtype and CRC-32). The directory is written atomically and
``meta.json`` marks it as a dataset, so ``overwrite`` replaces a dataset and nothing else. Every
option is checked before any work (see ``docs/validation.md``). PointMaze datasets (``env="pointmaze"``)
share the layout with 4-D states; their exploration policy is :mod:`adajepa_mini.maze_exploration`.
Goals (start/goal pairs from a held-out split and their filters) live in :mod:`adajepa_mini.goals`, and
the training windows (with ``FRAMESKIP``, ``HISTORY`` and proprio) in :mod:`adajepa_mini.windows`; both
are re-exported here.
"""
from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
from tqdm.auto import tqdm

from .dataset_files import (ARRAYS, FORMAT, SPLITS, VERSION, DatasetError, OfflineDataset, Split,  # noqa: F401
                            array_crc32, concat_splits, is_dataset_dir, load_dataset, load_goal_split,
                            save_states_split)
from .goals import (GOAL_FILTER_RANGES, Goal, TooFewGoals, block_motion, goal_candidates,  # noqa: F401
                    goal_pool_stats, sample_goals)
from .envs import IMAGE_SIZE_RANGE, MEDIUM_MAZE, PHYSICS_DEFAULTS, SHAPES, PushObjEnv, check_physics, diverse_layouts
from .memory import check_memory
from .model import MODEL_PRESETS
from .storage import atomic_directory, atomic_write_json, check_writable_output
from .validation import check_choice, check_names, check_number, check_unused
from .windows import (FRAMESKIP, HISTORY, WindowDataset, check_dataset_fits, proprio_from_states,  # noqa: F401
                      split_windows)

ENVS = ("pushobj", "pointmaze")
MAZE_DATASETS = ("medium", "diverse")
"""``collect --env pointmaze --maze``: the medium maze, or the 25 training 8x8 layouts round-robin"""

COLLECT_RANGES = {"trajectories": (1, 100_000), "steps": (HISTORY * FRAMESKIP, 10_000),
                  "seed": (0, 2**63 - 1), "image_size": IMAGE_SIZE_RANGE}
"""closed ranges of the integer collect options (``test_fraction`` is in [0, 1) and leaves a training
trajectory; the frames must also fit in :data:`MAX_FRAME_BYTES`)"""
MAX_FRAME_BYTES = 8 * 2**30
"""largest trajectories x (steps + 1) x image_size^2 x 3 bytes of frames a collection may hold (collect keeps
them in memory, about twice over while writing; the largest recipe needs 2.5 GB)"""
IMAGE_STRIDE = math.lcm(*(math.prod(c.strides) for c in MODEL_PRESETS.values()))
"""collected frame sizes must be multiples of this: the total stride of every model preset's encoder"""


def held_out_count(test_fraction: float, trajectories: int) -> int:
    """How many of ``trajectories`` a collection holds out for its test split."""
    return int(round(test_fraction * trajectories))


def collect_peak_bytes(trajectories: int, steps: int, image_size: int) -> int:
    """Peak memory of a collection: its frames twice (the per-trajectory frames and the stacked array, then the
    stacked array and the split being written) plus states, actions and contacts."""
    per_traj = (steps + 1) * image_size ** 2 * 3 + (steps + 1) * 7 * 8 + steps * (2 * 4 + 1)
    return 2 * trajectories * per_traj


POLICY_RANGES = {"push_prob": (0.0, 1.0), "push_speed": (0.0, 1.0), "wander_std": (0.0, 1.0),
                 "noise": (0.0, 1.0), "segment": (1, 10_000)}
"""closed ranges of the exploration policy's knobs (``push_speed``, ``segment``: both ends of a (lo, hi) pair)"""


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
    """environment family: pushobj or pointmaze"""
    shapes: tuple[str, ...] = ("T",)
    """block shapes, used round-robin over trajectories (pushobj only)"""
    maze: str = "medium"
    """pointmaze only: medium (the medium maze) or diverse (the 25 training 8x8 layouts, round-robin, so
    balanced); smooth random-force exploration (``maze_exploration``). CPU-sized: 1,000 trajectories x 100
    steps (recipe pointmaze) collect in about 20 s on one core (1.2 GB of 64 px frames)"""
    trajectories: int = 200
    """number of trajectories before the train/test split"""
    steps: int = 100
    """env steps per trajectory"""
    seed: int = 0
    """master seed (trajectory i uses the seed sequence [seed, i])"""
    image_size: int = 64
    """rendered frame size in pixels"""
    test_fraction: float = 0.1
    """fraction of trajectories held out for testing (pushobj: kept only if they touch the block; pointmaze:
    all kept)"""
    overwrite: bool = False
    """replace an existing dataset directory (only once the new one is complete)"""
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    """exploration policy (pushobj only; pointmaze uses maze_exploration.MazePolicyConfig)"""
    contact_friction: float = PHYSICS_DEFAULTS["contact_friction"]
    """pushobj only: pusher-block friction coefficient in [0, 2] (0: frictionless, like the PushT lineage;
    data that records none was collected with 1)"""
    inertia: str = PHYSICS_DEFAULTS["inertia"]
    """pushobj only: the block's mass distribution, true (its true centre of gravity and moment) or lineage
    (the PushT lineage's: 3000 for T instead of 1932)"""

    def validate(self) -> None:
        """Check every option before any work: one ValueError naming the option, the value and the range."""
        if not isinstance(self.out, (str, Path)) or not str(self.out).strip():
            raise ValueError(f"out must be a directory path, got {self.out!r}")
        if self.env not in ENVS:
            raise ValueError(f"unknown env {self.env!r}; valid envs: {', '.join(ENVS)}")
        if self.env == "pointmaze":
            check_choice("maze", self.maze, MAZE_DATASETS, kind="maze")
            check_unused(self, ["shapes", "policy", "contact_friction", "inertia"],
                         "with env 'pointmaze' (a ball in a maze: no block, no pushes)")
        else:
            check_unused(self, ["maze"], f"with env {self.env!r} (mazes are for pointmaze)")
            self.physics()
        check_names("shapes", self.shapes, SHAPES, kind="shape")
        for name, (lo, hi) in COLLECT_RANGES.items():
            check_number(name, getattr(self, name), lo, hi, integer=True)
        if self.image_size % IMAGE_STRIDE:
            lo = self.image_size // IMAGE_STRIDE * IMAGE_STRIDE
            near = " or ".join(str(v) for v in (lo, lo + IMAGE_STRIDE) if IMAGE_SIZE_RANGE[0] <= v <= IMAGE_SIZE_RANGE[1])
            raise ValueError(f"image_size {self.image_size} cannot be trained on: the world model's encoder needs a "
                             f"multiple of its total stride {IMAGE_STRIDE} ({IMAGE_STRIDE}, {2 * IMAGE_STRIDE}, ..., "
                             f"{IMAGE_SIZE_RANGE[1]}); e.g. {near}")
        check_number("test_fraction", self.test_fraction, 0.0, 1.0, hi_open=True)
        n_test = held_out_count(self.test_fraction, self.trajectories)
        if n_test >= self.trajectories:
            raise ValueError(f"test_fraction {self.test_fraction} holds out all {self.trajectories} trajectories; "
                             "lower it or collect more (at least one must remain for training)")
        if self.test_fraction > 0 and n_test == 0:
            raise ValueError(f"test_fraction {self.test_fraction} of {self.trajectories} trajectories holds out none, "
                             "so the test split (validation and evaluation goals) would be empty; collect at least "
                             f"{math.ceil(0.5 / self.test_fraction)} trajectories or raise test_fraction "
                             "(0 asks for no test split)")
        frame_bytes = self.trajectories * (self.steps + 1) * self.image_size ** 2 * 3
        if frame_bytes > MAX_FRAME_BYTES:
            raise ValueError(f"trajectories x (steps + 1) x image_size^2 x 3 = {frame_bytes / 2**30:.1f} GiB of "
                             f"frames exceeds the {MAX_FRAME_BYTES / 2**30:g} GiB limit; collect fewer or smaller")
        check_memory("trajectories", self.trajectories, lambda n: collect_peak_bytes(n, self.steps, self.image_size),
                     1, f"{self.steps + 1} frames of {self.image_size} px per trajectory, held twice while stacking "
                        "and writing")
        if not isinstance(self.policy, PolicyConfig):
            raise ValueError(f"policy must be a PolicyConfig, got {self.policy!r}")
        self.policy.validate()

    def physics(self) -> dict[str, Any]:
        """The PushObj physics options, checked (``PushObjEnv(**physics)``; recorded in ``env_config``)."""
        return check_physics(self.contact_friction, self.inertia)


def rollout(env: Any, policy: Callable[[np.ndarray], np.ndarray], steps: int, seed: int):
    """One trajectory from ``env.reset(seed=seed)`` (PushObj or PointMaze), acting with ``policy(state)``:
    (states, actions, frames, contacts) arrays."""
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


def trajectory_seed(seed: int, i: int) -> int:
    """The seed of trajectory ``i`` of a collection with master seed ``seed``."""
    return int(np.random.SeedSequence([seed, i]).generate_state(1)[0])


def maze_layouts(maze: str) -> tuple:
    """The layouts a ``--maze`` dataset explores: (MEDIUM_MAZE,) or the 25 training layouts."""
    check_choice("maze", maze, MAZE_DATASETS, kind="maze")
    return (MEDIUM_MAZE,) if maze == "medium" else diverse_layouts()[0]


def _collect_pushobj(cfg: CollectConfig, progress: bool) -> tuple[dict[str, np.ndarray], list[str]]:
    envs = {s: PushObjEnv(shape=s, image_size=cfg.image_size, **cfg.physics()) for s in cfg.shapes}
    runs, shapes = [], []
    for i in tqdm(range(cfg.trajectories), desc="collect", unit="traj", disable=not progress):
        shape = cfg.shapes[i % len(cfg.shapes)]
        seed = trajectory_seed(cfg.seed, i)
        policy = ExplorationPolicy(cfg.policy, envs[shape], np.random.default_rng(seed))
        runs.append(rollout(envs[shape], policy, cfg.steps, seed))
        shapes.append(shape)
    return {name: np.stack([r[k] for r in runs]) for k, name in enumerate(ARRAYS)}, shapes


def record_exploration(shape: str, n: int, steps: int, seed: int, policy: PolicyConfig | None = None,
                       max_tries: int = 10, physics: dict[str, Any] | None = None) -> Split:
    """``n`` fresh exploration trajectories of ``shape`` (states only) that touch the block, as collect
    records them (trajectory i seeded by [seed, i]; untouched ones are skipped, at most ``max_tries`` x n tried),
    under ``physics`` (PushObjEnv's physics options, e.g. a checkpoint's ``trained_physics``; None: the defaults)."""
    check_names("shape", (shape,), SHAPES, kind="shape")
    n = check_number("trajectories", n, 1, COLLECT_RANGES["trajectories"][1], integer=True)
    steps = check_number("steps", steps, *COLLECT_RANGES["steps"], integer=True)
    physics = check_physics(**(physics or {}))
    policy = policy or PolicyConfig()
    policy.validate()
    env, runs = PushObjEnv(shape=shape, image_size=8, **physics), []  # states only: the frames are not kept
    for i in range(max_tries * n):
        if len(runs) == n:
            break
        s = trajectory_seed(seed, i)
        run = rollout(env, ExplorationPolicy(policy, env, np.random.default_rng(s)), steps, s)
        if run[3].sum() > 0:
            runs.append(run)
    if len(runs) < n:
        raise ValueError(f"only {len(runs)} of {max_tries * n} exploration trajectories of shape {shape!r} "
                         f"touched the block; ask for fewer than {n} or longer ones than {steps} steps")
    return Split(states=np.stack([r[0] for r in runs]), actions=np.stack([r[1] for r in runs]), frames=None,
                 contacts=np.stack([r[3] for r in runs]), shapes=[shape] * n)


def collect(cfg: CollectConfig, progress: bool = True) -> Path:
    """Collect a dataset with the exploration policy and write it atomically; returns its path.

    The config and the output are checked first: an existing ``out`` is replaced only with ``overwrite``
    and only if it is a dataset (:func:`is_dataset_dir`), refused before any trajectory is collected.
    PointMaze datasets hold 4-D states (x, y, vx, vy), no shape names and a ``layout_index`` array per
    split (the index into ``meta["env_config"]["layouts"]``); their held-out split keeps every drawn
    trajectory (there is no block to touch).
    """
    cfg.validate()
    check_writable_output(cfg.out, "directory", cfg.overwrite, is_ours=is_dataset_dir, what="dataset")
    t0 = time.perf_counter()
    env_config: dict[str, Any] = {"image_size": cfg.image_size}
    if cfg.env == "pointmaze":
        from .maze_exploration import collect_maze_rollouts
        layouts = maze_layouts(cfg.maze)
        arrays = collect_maze_rollouts(layouts, cfg.trajectories, cfg.steps, cfg.seed, cfg.image_size,
                                       progress=progress)
        labels: list[str] | None = None
        touched = np.ones(cfg.trajectories, bool)
        env_config.update(maze=cfg.maze, layouts=[layout_rows(x) for x in layouts])
    else:
        arrays, labels = _collect_pushobj(cfg, progress)
        touched = arrays["contacts"].sum(1) > 0
        env_config.update(shapes=list(cfg.shapes), **cfg.physics())
    n_test = held_out_count(cfg.test_fraction, cfg.trajectories)
    is_test = np.zeros(cfg.trajectories, bool)
    if n_test:
        is_test[np.random.default_rng(cfg.seed).choice(cfg.trajectories, n_test, replace=False)] = True
    split_idx = {"train": np.flatnonzero(~is_test), "test": np.flatnonzero(is_test & touched)}
    meta = {"format": FORMAT, "version": VERSION, "env": cfg.env, "env_config": env_config,
            "config": asdict(cfg), "splits": {}, "files": {}}
    with atomic_directory(cfg.out, overwrite=cfg.overwrite, is_ours=is_dataset_dir, what="dataset") as tmp:
        for split, idx in split_idx.items():
            for name, arr in arrays.items():
                part = arr[idx]
                np.save(tmp / f"{split}_{name}.npy", part)
                meta["files"][f"{split}_{name}.npy"] = {"shape": list(part.shape), "dtype": str(part.dtype),
                                                        "crc32": array_crc32(part)}
            meta["splits"][split] = {"trajectories": len(idx), "shapes": [labels[i] for i in idx] if labels else [],
                                     "source_index": idx.tolist()}
        train = split_idx["train"]
        meta["stats"] = normalisation_stats(arrays["states"][train], arrays["actions"][train])
        meta["summary"] = summarise(arrays, touched, split_idx, time.perf_counter() - t0)
        atomic_write_json(tmp / "meta.json", meta)  # written last: its presence marks completeness
    return Path(cfg.out)


def layout_rows(layout: tuple) -> str:
    """A layout as a string of rows of 0/1 joined by '/' (how a dataset's meta.json records it)."""
    return "/".join("".join(map(str, row)) for row in layout)


def normalisation_stats(states: np.ndarray, actions: np.ndarray) -> dict[str, list[float]]:
    """Mean/std of proprio (4-D) and of the 10-D frameskip action (the 2-D stats tiled 5 times)."""
    prop = proprio_from_states(states).reshape(-1, 4).astype(np.float64)
    act = actions.reshape(-1, 2).astype(np.float64)
    floor = 1e-6
    return {"proprio_mean": prop.mean(0).tolist(), "proprio_std": np.maximum(prop.std(0), floor).tolist(),
            "action_mean": np.tile(act.mean(0), FRAMESKIP).tolist(),
            "action_std": np.tile(np.maximum(act.std(0), floor), FRAMESKIP).tolist()}


def summarise(arrays: dict[str, np.ndarray], touched: np.ndarray, split_idx: dict, seconds: float) -> dict:
    """Headline statistics of a collection: contact fraction, motion scale, action spread (block motion for
    PushObj; ball motion and the layout balance for PointMaze)."""
    states, actions, contacts = arrays["states"], arrays["actions"], arrays["contacts"]
    agent_step = np.linalg.norm(np.diff(states[..., :2], axis=1), axis=-1)
    out = {"trajectories": len(states), "train": int(len(split_idx["train"])),
           "test": int(len(split_idx["test"])),
           "contact_fraction": float((contacts.sum(1) > 0).mean()),
           "contact_step_fraction": float((contacts > 0).mean()),
           "action_std": actions.reshape(-1, 2).std(0).tolist(),
           "agent_px_per_step_median": float(np.median(agent_step))}
    if states.shape[-1] == 4:
        d = np.linalg.norm(states[:, 25:, :2] - states[:, :-25, :2], axis=-1) if states.shape[1] > 25 else np.zeros(1)
        out.update(ball_move_25_median=float(np.median(d)), ball_move_25_p90=float(np.percentile(d, 90)),
                   per_layout=np.bincount(arrays["layout_index"]).tolist())
    else:
        d, a = block_motion(states, 25) if states.shape[1] > 25 else (np.zeros(1), np.zeros(1))
        out.update(block_move_25_median_px=float(np.median(d)), block_move_25_p90_px=float(np.percentile(d, 90)),
                   block_turn_25_median_rad=float(np.median(a)))
    return {**out, "seconds": round(seconds, 2)}

"""Evaluation harness: fixed start/goal pairs per seed, batched MPC episodes, their statistics; JSON + plot.

``python -m adajepa_mini evaluate --checkpoint CKPT --shape T --planner cem --episodes 50 --seeds 0,1,2``.
Goals come from :func:`adajepa_mini.data.sample_goals` on the held-out split, fixed by the seed, so
frozen and adaptive runs (and the simulator oracle) face identical problems.
"""
from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np
from tqdm.auto import tqdm

from .checkpoint import load_checkpoint, trained_env
from .data import ENVS, GOAL_FILTER_RANGES, Goal, TooFewGoals, load_goal_split, sample_goals
from .envs import PLANNING_OBJECTIVES, SHAPES, SHIFTS, PushObjEnv
from .envs.layouts import EVAL_MAZES, evaluation_tasks
from .envs.shifts import check_shift
from .episode_summary import cumulative_success, goal_statistics, summarise, wilson_interval  # noqa: F401
from .mpc import EpisodeRecord, MPCConfig, Problem, ShiftSwitch, StepEvent, run_episodes
from .oracle import MAZE_COSTS, OracleConfig, run_oracle
from .reports import save_cumulative_plot
from .result_files import check_result_output, write_result
from .shipped import default_goal_source, episode_physics
from .settings import resolve_device
from .validation import SEED_RANGE, check_choice, check_number, check_unused

PLANNERS = ("cem", "gd", "oracle")
DEFAULT_ADAPT = "frozen"
"""the adaptation preset ``evaluate`` runs unless told otherwise (``compare`` runs frozen and the listed presets)"""
EVAL_RANGES = {"episodes": (1, 1000), "batch": (1, 1000), "goal_offset": (1, 1000)}
"""closed ranges of the evaluation sizes (each seed is in ``validation.SEED_RANGE``)"""
GOAL_FILTERS = {"goal_min_block_move": "min_block_move", "goal_min_block_turn": "min_block_turn"}
"""the evaluation's goal filters and the :func:`adajepa_mini.data.sample_goals` argument each one sets (their
ranges: ``data.GOAL_FILTER_RANGES``)"""
MAX_SEEDS = 100
"""most evaluation seeds in one run"""
DEFAULT_IMAGE_SIZE = 64
"""the frame size of episode envs without a world model (the oracle's)"""
MAX_PLAN_ROWS = 100_000
"""largest batch x CEM samples, the rollouts of one CEM iteration: the default 50 x 200 = 10,000 rows take about
0.25 GB at peak on the default model (measured), so planning stays within a few GB"""


def maze_setting(cfg: dict[str, Any]) -> str:
    """``PointMaze medium / damping 50`` from a PointMaze evaluation config (or its result ``config``)."""
    shifts = [f"{k} {cfg.get(key, 1.0):g}" for k, key in (("mass", "mass_scale"), ("damping", "damping_scale"))
              if cfg.get(key, 1.0) != 1]
    return " / ".join([f"PointMaze {cfg.get('maze')}"] + shifts)


def check_env_options(cfg: Any, pushobj_options: Sequence[str], why: str) -> None:
    """The env family of a config with fields ``env``, ``maze``, ``mass_scale`` and ``damping_scale``
    (:class:`EvalConfig`, the adaptation diagnostic's): pointmaze's maze in :data:`EVAL_MAZES` and its dynamics
    shifts in the env's ranges, with ``pushobj_options`` left at their defaults (``why``: where pointmaze's
    episodes come from instead); with pushobj, pointmaze's options at theirs."""
    check_choice("env", cfg.env, ENVS, kind="env")
    if cfg.env == "pointmaze":
        from .envs.pointmaze import DAMPING_SCALE_RANGE, MASS_SCALE_RANGE
        check_unused(cfg, pushobj_options, f"with env 'pointmaze' ({why})")
        check_choice("maze", cfg.maze, EVAL_MAZES, kind="maze")
        check_number("mass_scale", cfg.mass_scale, *MASS_SCALE_RANGE)
        check_number("damping_scale", cfg.damping_scale, *DAMPING_SCALE_RANGE)
    else:
        check_unused(cfg, ["maze", "mass_scale", "damping_scale"], f"with env {cfg.env!r} (they are pointmaze's)")


@dataclass
class EvalConfig:
    """Arguments of ``python -m adajepa_mini evaluate``."""

    checkpoint: str | None = None
    """world-model checkpoint (not needed for the oracle)"""
    data: str | None = None
    """dataset whose test split provides the goals (default: the checkpoint's training data)"""
    env: str = "pushobj"
    """environment family: pushobj (goals from a dataset's held-out split) or pointmaze (goals from the
    maze's goal generator)"""
    shape: str = "T"
    """block shape of the evaluation episodes (pushobj)"""
    shift: str | None = None
    """visual shift of the evaluation env (pushobj)"""
    shift_level: float | None = None
    """shift strength (None: the paper's level; pushobj)"""
    shift_at: int = 0
    """MPC step at which the shift switches on, in [0, max_steps - 1] (0: from the start; needs a shift;
    pushobj): step K is the first to plan on a shifted observation and a shifted goal frame (the goal is
    re-rendered under the shift then; see ``mpc.ShiftSwitch``)"""
    maze: str = "medium"
    """pointmaze goals: medium (medium maze: two open cells more than 3 apart) or heldout (the 5 held-out 8x8
    layouts, goal 3-5 cells away by BFS, balanced over them)"""
    mass_scale: float = 1.0
    """pointmaze dynamics shift: ball mass scale (0.2 = the paper's low mass)"""
    damping_scale: float = 1.0
    """pointmaze dynamics shift: joint damping scale (20 = the paper's high damping)"""
    oracle_maze_cost: str = "geodesic"
    """pointmaze oracle's distance to the goal: geodesic (the shortest path around the walls) or straight
    (walls ignored, as before 2026-12: 79.3% on the medium maze)"""
    mpc: MPCConfig = field(default_factory=MPCConfig)
    """receding-horizon control: planner, MPC iterations, latent cost and the planners' sizes"""
    episodes: int = 50
    """episodes per seed"""
    seeds: tuple[int, ...] = (0, 1, 2)
    """evaluation seeds (each fixes its own start/goal pairs); tune on seeds >= 100"""
    batch: int = 50
    """episodes planned together in one batch"""
    goal_offset: int = 25
    """env steps between start and goal along the held-out trajectory"""
    goal_min_block_move: float = 0.0
    """goal filter: only start/goal pairs whose block moves at least this many px (0: no filter; pushobj)"""
    goal_min_block_turn: float = 0.0
    """goal filter: only start/goal pairs whose block turns at least this many rad (0: no filter; pushobj;
    success allows 0.35 rad of angle error)"""
    out: str | None = None
    """output JSON path (a summary; the episode records and a PNG of cumulative success go beside it)"""
    device: str = "cpu"
    """torch device of the world model and the planning (cpu, cuda or cuda:N); the simulators stay on the CPU"""
    overwrite: bool = False
    """replace a result at out that the other command made (a compare result for evaluate); a result of the
    same command is replaced without it, anything else never"""

    def validate(self) -> "EvalConfig":
        """Check every option before any work (one ValueError naming the option, the value and what is
        allowed), including options the planner ignores; returns self."""
        if self.env == "pointmaze":
            check_unused(self, ["shift_at"], "with env 'pointmaze' (it has no visual shift; its shifts are "
                         "mass_scale and damping_scale)")
        check_env_options(self, ["shape", "shift", "shift_level", "data", "goal_offset", *GOAL_FILTERS],
                          "its goals come from the maze's goal generator")
        check_choice("shape", self.shape, SHAPES, kind="shape")
        check_shift(self.shift, self.shift_level)
        if self.shift is None:
            check_unused(self, ["shift_at"], f"without a shift (it is the step the shift switches on at; pass "
                         f"shift, one of {', '.join(SHIFTS)})")
        planner = check_choice("mpc.planner", self.mpc.planner, PLANNERS, kind="planner")
        if planner == "oracle":  # knobs the planner ignores first: their own checks would mislead
            check_unused(self, ["batch"], "with planner 'oracle' (it plans one episode at a time)")
            if self.env != "pointmaze":
                check_unused(self, ["oracle_maze_cost"], f"with env {self.env!r} (it is pointmaze's)")
            check_choice("oracle_maze_cost", self.oracle_maze_cost, MAZE_COSTS, kind="maze cost")
            check_unused(self.mpc, ["cost_mode", "alpha", "cem", "gd"],
                         "with planner 'oracle' (it plans with the simulator, not the latent cost)", "mpc.")
            check_unused(self, ["shift_at"], "with planner 'oracle' (it plans with the simulator and never "
                         "sees a frame)")
        else:
            check_unused(self, ["oracle_maze_cost"], f"with planner {planner!r} (it is the oracle's)")
            check_unused(self.mpc, ["gd" if planner == "cem" else "cem"], f"with planner {planner!r}", "mpc.")
        self.mpc.validate("mpc.", planners=PLANNERS)
        if self.shift is not None:
            self.shift_at = ShiftSwitch(self.shift_at, self.shift, self.shift_level).check(self.mpc.max_steps).at
        if planner == "oracle":
            check_unused(self, ["device"], "with planner 'oracle' (it plans with the simulator, on the CPU)")
        resolve_device(self.device)
        if planner != "oracle" and not self.checkpoint:
            raise ValueError(f"checkpoint: a world-model checkpoint is needed for the {planner} planner (only "
                             "the oracle plans without one)")
        for name, (lo, hi) in EVAL_RANGES.items():
            check_number(name, getattr(self, name), lo, hi, integer=True)
        for name, data_name in GOAL_FILTERS.items():
            setattr(self, name, check_number(name, getattr(self, name), *GOAL_FILTER_RANGES[data_name]))
        if isinstance(self.seeds, (str, bytes)) or not isinstance(self.seeds, Sequence) \
                or not 1 <= len(self.seeds) <= MAX_SEEDS:
            raise ValueError(f"seeds must be a list of 1 to {MAX_SEEDS} seeds, got {self.seeds!r}")
        self.seeds = tuple(check_number("seeds", s, *SEED_RANGE, integer=True) for s in self.seeds)
        if len(set(self.seeds)) != len(self.seeds):
            raise ValueError(f"seeds lists {sorted({s for s in self.seeds if self.seeds.count(s) > 1})} more than "
                             f"once (the same episodes would count twice): {list(self.seeds)}")
        if planner == "cem" and self.batch * self.mpc.cem.samples > MAX_PLAN_ROWS:
            raise ValueError(f"batch x mpc.cem.samples = {self.batch} x {self.mpc.cem.samples} rollouts per CEM "
                             f"iteration exceeds {MAX_PLAN_ROWS:,}; lower batch or mpc.cem.samples")
        if self.out is not None and (not isinstance(self.out, (str, Path)) or Path(self.out).suffix != ".json"):
            raise ValueError(f"out must be a .json path (the episode records and the PNG go beside it), "
                             f"got {self.out!r}")
        return self

    def switch(self) -> ShiftSwitch | None:
        """The episodes' :class:`~adajepa_mini.mpc.ShiftSwitch` (None: no shift, or the shift from the start,
        built into the env as always)."""
        if self.shift is None or self.shift_at == 0:
            return None
        return ShiftSwitch(at=self.shift_at, shift=self.shift, level=self.shift_level).check(self.mpc.max_steps)

    def title(self) -> str:
        """What the episodes face, for plot titles: shape / shift, or maze / dynamics shift, and the planner."""
        if self.env == "pointmaze":
            what = maze_setting(asdict(self))
        else:
            what = f"{self.shape}{' / ' + self.shift if self.shift else ''}"
            what += f" from step {self.shift_at}" if self.shift and self.shift_at else ""
        return f"{what}, {self.mpc.planner.upper()}"

    def to_dict(self) -> dict[str, Any]:
        """The ``config`` of a result file: the fields, with the MPC settings flattened into it (``planner``,
        ``max_steps``, ``cost_mode``, ``alpha``, ``cem``, ``gd``) where the table readers look for them."""
        out: dict[str, Any] = {}
        key = "pushobj" if self.env == "pushobj" else ("medium" if self.maze == "medium" else "diverse")
        for k, v in asdict(replace(self, mpc=self.mpc.with_objective(PLANNING_OBJECTIVES[key]))).items():
            if k != "overwrite":  # how the file was written, not what the episodes were
                out.update(v if k == "mpc" else {k: v})
        return out


def check_checkpoint_env(cfg: EvalConfig, payload: dict | None) -> None:
    """Refuse a checkpoint trained on the other env family (its ``dataset`` record names PointMaze layouts
    or not): its encoder has never seen these frames."""
    trained = trained_env(payload or {})
    if payload is not None and trained != cfg.env:
        raise ValueError(f"checkpoint: {cfg.checkpoint} was trained on {trained} data, not {cfg.env}; pass --env "
                         f"{trained} or a {cfg.env} checkpoint")


def model_image_size(model: Any) -> int:
    """The frame size a world model encodes (``model.cfg.image_size``); the envs' default without a model (the
    oracle plans with the simulator). Episode envs render at this size, so any trained size plans."""
    return int(model.cfg.image_size) if model is not None else DEFAULT_IMAGE_SIZE


def make_problems(cfg: EvalConfig, data: str | None, physics: dict[str, Any] | None = None,
                  image_size: int = DEFAULT_IMAGE_SIZE) -> list[Problem]:
    """The evaluation episodes for every seed (start/goal pairs fixed by the seed). PointMaze goals come
    from :func:`adajepa_mini.envs.layouts.evaluation_tasks` (``data`` is not used). PushObj envs get
    ``physics`` (default: :func:`~adajepa_mini.shipped.episode_physics` of ``cfg.checkpoint``, so the physics
    of the checkpoint's training data; without a checkpoint, that of ``data``). Every env renders
    ``image_size`` px frames: the world model's (:func:`model_image_size`)."""
    if cfg.env == "pointmaze":
        return maze_problems(cfg, image_size=image_size)
    test = load_goal_split(data)
    physics = episode_physics(cfg.checkpoint, data=data) if physics is None else physics
    filters = {arg: getattr(cfg, name) for name, arg in GOAL_FILTERS.items()}
    problems = []
    for seed in cfg.seeds:
        try:
            goals = sample_goals(test, cfg.episodes, seed=seed, offset=cfg.goal_offset, shape=cfg.shape, **filters)
        except TooFewGoals as e:
            if not any(filters.values()):
                raise
            option = next(name for name, arg in GOAL_FILTERS.items() if filters[arg])
            raise TooFewGoals(f"{option}: {e} (goals from {data})") from e
        switch = cfg.switch()  # a shift from step K > 0: the env starts clean and switches then
        for i, g in enumerate(goals):
            env = PushObjEnv(shape=g.shape, shift=None if switch else cfg.shift,
                             shift_level=None if switch else cfg.shift_level, image_size=image_size, **physics)
            problems.append(Problem(seed=seed, index=i, goal=g, env=env, switch=switch and replace(switch)))
    return problems


def maze_problems(cfg: EvalConfig, indices: Sequence[int] | None = None,
                  image_size: int = DEFAULT_IMAGE_SIZE) -> list[Problem]:
    """PointMaze episodes: per seed, ``cfg.episodes`` tasks of ``cfg.maze``, each in its own env under the
    config's mass and damping scales, rendering ``image_size`` px frames (the goal frame is rendered from the
    goal state). ``indices``: only these episodes of each seed (the tasks are still drawn for all
    ``cfg.episodes``, so an index names the same episode; the viewer builds one env instead of a seed's 50)."""
    from .envs.pointmaze import PointMazeEnv

    keep = None if indices is None else {check_number("indices", i, 0, cfg.episodes - 1, integer=True)
                                         for i in indices}
    problems = []
    for seed in cfg.seeds:
        for i, (label, task) in enumerate(evaluation_tasks(cfg.maze, cfg.episodes, seed)):
            if keep is not None and i not in keep:
                continue
            env = PointMazeEnv(maze=task.layout, mass_scale=cfg.mass_scale, damping_scale=cfg.damping_scale,
                               image_size=image_size)
            goal = Goal(traj=-1, t=-1, shape=label, start_state=task.start_state, goal_state=task.goal_state,
                        goal_pixels=env.render_state(task.goal_state))
            problems.append(Problem(seed=seed, index=i, goal=goal, env=env))
    return problems


def iterate_evaluation(model: Any, problems: list[Problem], mpc: MPCConfig, batch: int,
                       adapter_factory: Any = None) -> Iterator[StepEvent]:
    """Yield every MPC step of every batch of episodes (the viewer and notebooks stream from this)."""
    for i in range(0, len(problems), batch):
        chunk = problems[i:i + batch]
        adapter = adapter_factory(model, len(chunk)) if adapter_factory else None
        yield from run_episodes(model, chunk, mpc, adapter)


def goal_source(cfg: EvalConfig, payload: dict | None) -> str | None:
    """The dataset whose held-out split gives the goals (None for PointMaze: its goals are generated), after
    checking the checkpoint was trained on ``cfg.env``."""
    if payload is not None:
        check_checkpoint_env(cfg, payload)
    if cfg.env == "pointmaze":
        return None
    data = cfg.data or default_goal_source(cfg.checkpoint, payload)
    if data is None:
        raise ValueError("--data is needed to draw goals (no checkpoint to take it from)")
    return data


def evaluate(cfg: EvalConfig, model: Any = None, adapter_factory: Any = None, label: str | None = None,
             progress: bool = True, extra_config: dict | None = None, command: str = "") -> dict[str, Any]:
    """Run the evaluation; returns the result dict (also written to ``cfg.out``: summary + episode records,
    with a PNG beside it). ``command``: the command line that made it, recorded so ``tables command`` can
    print it. Options and the output are checked before any episode runs."""
    cfg.validate()
    planner = cfg.mpc.planner
    if planner == "oracle" and adapter_factory is not None:
        raise ValueError("adapt.preset: test-time adaptation needs a world-model planner (cem or gd); the oracle "
                         "plans with the simulator")
    if cfg.out:
        check_result_output(cfg.out, companions=(".png",), kind="evaluate", overwrite=cfg.overwrite)
    label = label or ("oracle" if planner == "oracle" else "frozen")
    t0 = time.perf_counter()
    payload = None
    if planner != "oracle" and model is None:
        model, payload = load_checkpoint(cfg.checkpoint, device=cfg.device)
    data = goal_source(cfg, payload)
    physics = episode_physics(cfg.checkpoint, payload, data) if cfg.env == "pushobj" else None
    problems = make_problems(cfg, data, physics, image_size=model_image_size(model))
    bar = tqdm(total=len(problems), desc=f"evaluate {label}", unit="ep", disable=not progress)
    if planner == "oracle":
        records = []
        for p in problems:
            records += run_oracle([p], OracleConfig(max_steps=cfg.mpc.max_steps, maze_cost=cfg.oracle_maze_cost))
            bar.update(1)
            bar.set_postfix(success=f"{np.mean([r.success for r in records]):.2f}")
    else:
        done: dict[tuple[int, int], EpisodeRecord] = {}
        for ev in iterate_evaluation(model, problems, cfg.mpc, cfg.batch, adapter_factory):
            for r in ev.episodes:
                if (r.success or r.mpc_steps >= cfg.mpc.max_steps) and (r.seed, r.index) not in done:
                    done[(r.seed, r.index)] = r
                    bar.update(1)
            bar.set_postfix(step=ev.step, success=f"{np.mean([r.success for r in done.values()] or [0]):.2f}")
        records = [done[(p.seed, p.index)] for p in problems]
    bar.close()
    noop = float(np.mean([bool(p.env.success(p.goal.start_state, p.goal.goal_state)) for p in problems]))
    result = {"label": label, **summarise(records, cfg.seeds), "noop_success_rate": noop,
              "goal_stats": goal_statistics(problems),
              "wall_s": round(time.perf_counter() - t0, 1),
              "cumulative_success": cumulative_success(records, cfg.mpc.max_steps).tolist(),
              "config": {**cfg.to_dict(), **({"physics": physics} if physics else {}), **(extra_config or {})},
              **({"command": command} if command else {}),
              "episodes": [r.to_dict() for r in records]}
    if cfg.out:
        out = Path(cfg.out)
        write_result(out, result)
        save_cumulative_plot({label: np.array(result["cumulative_success"])}, out.with_suffix(".png"), cfg.title())
    return result

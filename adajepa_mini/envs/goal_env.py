"""What PushObj and PointMaze share: gymnasium reset with optional start and goal states, step, success.

A subclass provides ``check_state(state, option)`` (a checked float64 copy or a ValueError),
``set_state``, ``get_state``, ``reset_randomly()`` (a random start drawn from ``self.np_random``),
``simulate(action) -> contacts``, ``render_state(state, clean=True)``, ``observe(state) -> obs`` and
``success(state, goal)``.
"""
from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from ..validation import check_reset_options

RESET_OPTIONS = ("state", "goal_state")
PLANNING_OBJECTIVES: dict[str, tuple[str, float]] = {"pushobj": ("staged", 1.0), "medium": ("all", 0.0),
                                                     "diverse": ("all", 1.0)}
"""the paper's latent goal cost per task, (cost mode, proprio weight alpha), from the official configs:
PushT / PushObj ``staged`` with alpha 1; the medium maze ``all`` with alpha 0 (image latents only); the
diverse mazes ``all`` with alpha 1. ``MPCConfig`` uses it where ``cost_mode`` / ``alpha`` are left None."""


class GoalEnv(gym.Env):
    """Reset to a random or given state with an optional goal; ``terminated`` (reward 1) on success."""

    goal_state: np.ndarray | None = None
    objective_key: str = "pushobj"
    """which of PLANNING_OBJECTIVES this env's tasks plan with"""

    def planning_objective(self) -> tuple[str, float]:
        """The paper's (cost mode, alpha) for this env's tasks (see PLANNING_OBJECTIVES)."""
        return PLANNING_OBJECTIVES[self.objective_key]

    def render(self) -> np.ndarray | None:
        if self.render_mode == "rgb_array":
            return self.render_state(self.get_state(), clean=True)
        return None

    def _info(self, state: np.ndarray, contacts: int) -> dict[str, Any]:
        info: dict[str, Any] = {"state": state, "contacts": contacts}
        if self.goal_state is not None:
            info["is_success"] = bool(self.success(state, self.goal_state))
        return info

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Reset to a random state, or to ``options["state"]``; ``options["goal_state"]`` sets a goal.

        Both states are checked (``check_state``) before anything changes; other option keys are refused.
        """
        options = check_reset_options(options, RESET_OPTIONS)
        start, goal = options.get("state"), options.get("goal_state")
        start = None if start is None else self.check_state(start, "reset option 'state'")
        goal = None if goal is None else self.check_state(goal, "reset option 'goal_state'")
        super().reset(seed=seed)
        if start is None:
            self.reset_randomly()
        else:
            self.set_state(start)
        self.goal_state = goal
        state = self.get_state()
        return self.observe(state), self._info(state, 0)

    def step(self, action):
        contacts = self.simulate(action)
        state = self.get_state()
        info = self._info(state, contacts)
        terminated = bool(info.get("is_success", False))
        return self.observe(state), float(terminated), terminated, False, info

"""Linear probes: how much of the true state a latent carries (ridge regression, R^2 on held-out frames)."""
from __future__ import annotations

import numpy as np
import torch

from .data import Split, proprio_from_states
from .envs.shapes import get_shape
from .model import WorldModel

PROBE_TARGETS = ("block_x", "block_y", "block_cos", "block_sin", "agent_x", "agent_y")
MAZE_PROBE_TARGETS = ("ball_x", "ball_y")
"""the probe targets of 4-D PointMaze states"""


def probe_names(states: np.ndarray) -> tuple[str, ...]:
    """The names of :func:`probe_targets` for these states (PushObj or PointMaze)."""
    return MAZE_PROBE_TARGETS if states.shape[-1] == 4 else PROBE_TARGETS


def probe_targets(states: np.ndarray) -> np.ndarray:
    """(N, 7) states -> (N, 6): block x, y, cos and sin of the block angle, agent x, y; (N, 4) PointMaze
    states -> (N, 2): ball x, y."""
    if states.shape[-1] == 4:
        return np.array(states[:, :2], np.float64)
    return np.stack([states[:, 2], states[:, 3], np.cos(states[:, 4]), np.sin(states[:, 4]),
                     states[:, 0], states[:, 1]], axis=1)


def ridge_r2(x_train: np.ndarray, y_train: np.ndarray, x_test: np.ndarray, y_test: np.ndarray,
             lam: float = 1e-2) -> np.ndarray:
    """Fit ridge regression on standardised features; return R^2 per target on the test set."""
    mu, sd = x_train.mean(0), x_train.std(0) + 1e-6
    a, b = (x_train - mu) / sd, (x_test - mu) / sd
    a = np.concatenate([a, np.ones((len(a), 1))], 1)
    b = np.concatenate([b, np.ones((len(b), 1))], 1)
    reg = lam * len(a) * np.eye(a.shape[1])
    reg[-1, -1] = 0.0
    w = np.linalg.solve(a.T @ a + reg, a.T @ y_train)
    resid = ((b @ w - y_test) ** 2).sum(0)
    total = ((y_test - y_test.mean(0)) ** 2).sum(0) + 1e-12
    return 1.0 - resid / total


def mlp_r2(x_train: np.ndarray, y_train: np.ndarray, x_test: np.ndarray, y_test: np.ndarray,
           hidden: int = 256, steps: int = 1500, seed: int = 0) -> np.ndarray:
    """R^2 per target of a small MLP probe (one hidden layer, Adam, full batch): is the information there
    at all, even where a linear read-out misses it?"""
    g = torch.Generator().manual_seed(seed)
    mu, sd = x_train.mean(0), x_train.std(0) + 1e-6
    ym, ys = y_train.mean(0), y_train.std(0) + 1e-6
    xa, xb = (torch.tensor((x - mu) / sd, dtype=torch.float32) for x in (x_train, x_test))
    ya = torch.tensor((y_train - ym) / ys, dtype=torch.float32)
    w1 = (torch.randn(xa.shape[1], hidden, generator=g) / xa.shape[1] ** 0.5).requires_grad_()
    b1 = torch.zeros(hidden, requires_grad=True)
    w2 = (torch.randn(hidden, ya.shape[1], generator=g) / hidden ** 0.5).requires_grad_()
    b2 = torch.zeros(ya.shape[1], requires_grad=True)
    opt = torch.optim.Adam([w1, b1, w2, b2], lr=3e-3, weight_decay=1e-4)
    f = lambda x: torch.nn.functional.gelu(x @ w1 + b1) @ w2 + b2  # noqa: E731
    for _ in range(steps):
        opt.zero_grad()
        loss = ((f(xa) - ya) ** 2).mean()
        loss.backward()
        opt.step()
    with torch.no_grad():
        pred = f(xb).numpy() * ys + ym
    resid = ((pred - y_test) ** 2).sum(0)
    return 1.0 - resid / (((y_test - y_test.mean(0)) ** 2).sum(0) + 1e-12)


@torch.no_grad()
def encode_frames(model: WorldModel, split: Split, n: int, rng: np.random.Generator, batch: int = 256,
                  trajectories: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Encode ``n`` random frames of a split (of the given ``trajectories`` only, if any); returns
    (latents (n, obs_dim), states (n, 7))."""
    traj = rng.integers(0, len(split), n) if trajectories is None else rng.choice(trajectories, n)
    t = rng.integers(0, split.states.shape[1], n)
    states = np.asarray(split.states[traj, t])
    prop = torch.from_numpy(proprio_from_states(states))
    zs = []
    for i in range(0, n, batch):
        pix = torch.from_numpy(np.ascontiguousarray(split.frames[traj[i:i + batch], t[i:i + batch]]))
        zs.append(model.encode(pix, prop[i:i + batch]).cpu())
    return torch.cat(zs).numpy().astype(np.float64), states


def linear_probe(model: WorldModel, train: Split, test: Split, n_train: int = 4000, n_test: int = 1000,
                 seed: int = 0, mlp: bool = False) -> dict[str, dict[str, float]]:
    """R^2 of ridge probes from the full latent (``z``) and from its visual part (``visual``);
    with ``mlp``, also an MLP probe from the visual part (``visual_mlp``)."""
    was_training = model.training
    model.eval()
    rng = np.random.default_rng(seed)
    ztr, str_ = encode_frames(model, train, n_train, rng)
    zte, ste = encode_frames(model, test, n_test, rng)
    model.train(was_training)
    ytr, yte = probe_targets(str_), probe_targets(ste)
    names = probe_names(ste)
    out = {}
    for part, sl in (("z", slice(None)), ("visual", slice(0, model.visual_dim))):
        r2 = ridge_r2(ztr[:, sl], ytr, zte[:, sl], yte)
        out[part] = {k: round(float(v), 4) for k, v in zip(names, r2)}
    if mlp:
        v = slice(0, model.visual_dim)
        r2 = mlp_r2(ztr[:, v], ytr, zte[:, v], yte, seed=seed)
        out["visual_mlp"] = {k: round(float(x), 4) for k, x in zip(names, r2)}
    return out


SHAPE_PROBE_TARGETS = ("block_x", "block_y", "block_cos_k", "block_sin_k")


def pose_targets(states: np.ndarray, symmetry: int = 1) -> np.ndarray:
    """(N, 7) states -> (N, 4): block x, y, cos and sin of ``symmetry`` x block angle (a pose that looks the
    same gives the same target)."""
    k = symmetry * states[:, 4]
    return np.stack([states[:, 2], states[:, 3], np.cos(k), np.sin(k)], axis=1)


def shape_probe(model: WorldModel, train: Split, test: Split, n_train: int = 2000, n_test: int = 500,
                seed: int = 0) -> dict[str, dict[str, float]]:
    """Per block shape, R^2 of a ridge probe from the visual latent to block x, y and cos / sin of
    k x angle, with k the shape's rotational symmetry (the angle of a Z is defined modulo pi, of a + modulo
    pi / 2), fit on that shape's training frames. The pose probe of a multi-shape model."""
    was_training = model.training
    model.eval()
    rng, out = np.random.default_rng(seed), {}
    v = slice(0, model.visual_dim)
    for name in dict.fromkeys(test.shapes):
        k = get_shape(name).symmetry
        pools = [np.flatnonzero(np.asarray(split.shapes) == name) for split in (train, test)]
        if len(pools[0]) == 0:
            continue
        (ztr, s_tr), (zte, s_te) = (encode_frames(model, split, n, rng, trajectories=pool)
                                    for split, n, pool in zip((train, test), (n_train, n_test), pools))
        r2 = ridge_r2(ztr[:, v], pose_targets(s_tr, k), zte[:, v], pose_targets(s_te, k))
        out[name] = {"symmetry": k, **{t: round(float(x), 4) for t, x in zip(SHAPE_PROBE_TARGETS, r2)}}
    model.train(was_training)
    return out

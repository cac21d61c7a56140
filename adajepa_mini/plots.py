"""Figures and small helpers for the teaching notebooks (``notebooks/``).

Every ``plot_*`` / ``*_gallery`` function returns a matplotlib Figure with a title, axis labels (with
units) and a legend where there is more than one series. Frozen runs are always ``FROZEN_COLOUR``
(tab:blue) and adapted runs ``ADAPTED_COLOUR`` (tab:red), as in the evaluation plots and the viewer.

Besides figures this module holds the few helpers the notebooks share: :func:`notebook_model`
(the checkpoint a notebook should use: shipped, recipe-trained or a tiny quick-mode model, cached),
:func:`trace_episode` (run MPC episodes and keep every planning call's cost history) and
:func:`summary_rows` / :func:`markdown_table` (results as a markdown table).
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import matplotlib.pyplot as plt
import numpy as np
import torch

from .envs import SHAPES, SHIFTS, PushObjEnv, success, wrap_angle
from .evaluation import ADAPTED_COLOUR, FROZEN_COLOUR, ORACLE_COLOUR, cumulative_success

WORLD_PX = 512
GALLERY_STATE = np.array([150.0, 380.0, 256.0, 256.0, 0.5, 0.0, 0.0])


def method_colour(name: str) -> str:
    """tab:blue for frozen, tab:gray for the oracle, tab:red for anything adapted."""
    n = name.lower()
    return FROZEN_COLOUR if "frozen" in n else ORACLE_COLOUR if "oracle" in n else ADAPTED_COLOUR


# ------------------------------------------------------------------------------ notebook setup
def notebook_root() -> Path:
    """Where notebooks write data and runs: ``$ADAJEPA_NB_ROOT`` or ``<repo>/runs/notebooks``."""
    env = os.environ.get("ADAJEPA_NB_ROOT")
    root = Path(env) if env else Path(__file__).resolve().parents[1] / "runs" / "notebooks"
    root.mkdir(parents=True, exist_ok=True)
    return root


@dataclass
class NotebookModel:
    """A world model for a notebook: checkpoint, decoder and the goal source (data dir or test npz)."""

    checkpoint: str
    decoder: str
    data: str
    source: str
    """how it was obtained: shipped, recipe quick (trained or reused), or quick-mode tiny"""


def result_tables(pattern: str) -> list[Path]:
    """Markdown tables under the repository's ``results/`` matching ``pattern`` (sorted; [] if none)."""
    return sorted((Path(__file__).resolve().parents[1] / "results").glob(pattern))


def notebook_cem(quick: bool):
    """The notebooks' CEM settings: the official 200 / 30 / 10, or a tiny 16 / 4 / 2 in quick mode."""
    from .planning import CEMConfig
    return CEMConfig(samples=16, topk=4, iterations=2) if quick else CEMConfig()


def notebook_problems(nm: "NotebookModel", episodes: int, seed: int = 0, **eval_kw: Any) -> list:
    """The start/goal problems a notebook runs (drawn from the notebook model's goal data)."""
    from .evaluation import EvalConfig, make_problems
    return make_problems(EvalConfig(checkpoint=nm.checkpoint, data=nm.data, episodes=episodes, seeds=(seed,),
                                    **eval_kw), nm.data)


def notebook_model(quick: bool, name: str = "pusht", progress: bool = True) -> NotebookModel:
    """The model a notebook uses (reused when already there).

    quick: a tiny model (preset "tiny", 24 trajectories, 1 epoch) under the notebook root.
    full: the shipped ``adajepa_mini/checkpoints/<name>.pt`` if it exists, else the quick recipe
    (``python -m adajepa_mini recipe quick``, <= 10 min) under the notebook root.
    """
    from .data import CollectConfig, collect
    from .recipes import SHIPPED, run_recipe
    from .train import TrainConfig, train, train_decoder

    root = notebook_root()
    if quick:
        data, run = root / "data" / "nb-quick", root / "runs" / "nb-quick"
        if not (run / "decoder.pt").exists():
            collect(CollectConfig(out=str(data), shapes=("T",), trajectories=24, test_fraction=0.2, seed=0,
                                  overwrite=True), progress=progress)
            train(TrainConfig(data=str(data), out=str(run), epochs=1, preset="tiny", val_windows=128,
                              probe=False), progress=progress)
            train_decoder(str(run / "model.pt"), data=str(data), epochs=1, progress=progress)
        return NotebookModel(str(run / "model.pt"), str(run / "decoder.pt"), str(data), "quick-mode tiny model")
    shipped = SHIPPED / f"{name}.pt"
    if shipped.exists():
        return NotebookModel(str(shipped), str(SHIPPED / f"{name}_decoder.pt"), str(SHIPPED / f"{name}_test.npz"),
                             f"shipped checkpoint {shipped.name}")
    run = root / "runs" / "quick"
    if not (run / "decoder.pt").exists():
        run_recipe("quick", root=str(root), progress=progress)
        return NotebookModel(str(run / "model.pt"), str(run / "decoder.pt"), str(root / "data" / "quick"),
                             "recipe quick (trained now)")
    return NotebookModel(str(run / "model.pt"), str(run / "decoder.pt"), str(root / "data" / "quick"),
                         "recipe quick (reused)")


# ---------------------------------------------------------------------------------- environments
def _hide(ax) -> None:
    ax.set_xticks([])
    ax.set_yticks([])


def shape_gallery(shapes: Sequence[str] = tuple(SHAPES), state: np.ndarray = GALLERY_STATE,
                  image_size: int = 128) -> plt.Figure:
    """Every block shape rendered at the same state (train shapes vs unseen shapes in the titles)."""
    from .envs import TRAIN_SHAPES
    fig, axes = plt.subplots(1, len(shapes), figsize=(2.0 * len(shapes), 2.4))
    for ax, s in zip(np.atleast_1d(axes), shapes):
        env = PushObjEnv(shape=s, image_size=image_size)
        ax.imshow(env.render_state(state, clean=True))
        ax.set_title(f"{s}\n({'train' if s in TRAIN_SHAPES else 'unseen'})", fontsize=9)
        _hide(ax)
    fig.suptitle("PushObj block shapes (same state; blue disc = pusher, green = goal anchor)")
    fig.tight_layout()
    return fig


def shift_gallery(shape: str = "T", shifts: Sequence[str | None] = (None, *SHIFTS), seed: int = 0,
                  image_size: int = 64) -> plt.Figure:
    """One observation per visual shift at its default (paper) level, as the model would see it (64 px)."""
    fig, axes = plt.subplots(1, len(shifts), figsize=(1.9 * len(shifts), 2.3))
    for ax, sh in zip(np.atleast_1d(axes), shifts):
        env = PushObjEnv(shape=shape, shift=sh, image_size=image_size)
        obs, _ = env.reset(seed=seed, options={"state": GALLERY_STATE})
        ax.imshow(obs["pixels"])
        ax.set_title(sh or "clean", fontsize=9)
        _hide(ax)
    fig.suptitle(f"Test-time visual shifts on {shape} ({image_size} px observations)")
    fig.tight_layout()
    return fig


def observation(shape: str, shift: str | None, seed: int = 0) -> np.ndarray:
    """The first 64 px observation of an env with this shape and shift (for the gallery widget)."""
    obs, _ = PushObjEnv(shape=shape, shift=shift).reset(seed=seed, options={"state": GALLERY_STATE})
    return obs["pixels"]


def push_demo(shape: str = "T", action: Sequence[float] = (0.15, 0.0), steps: int = 40, seed: int = 0) -> dict:
    """Push the block with a constant action from a fixed start; returns states, contacts, frames."""
    env = PushObjEnv(shape=shape)
    start = np.array([120.0, 300.0, 256.0, 256.0, 0.0, 0.0, 0.0])
    obs, info = env.reset(seed=seed, options={"state": start})
    states, contacts, frames = [info["state"]], [], [obs["pixels"]]
    for _ in range(steps):
        obs, _, _, _, info = env.step(np.asarray(action, np.float32))
        states.append(info["state"])
        contacts.append(info["contacts"])
        frames.append(obs["pixels"])
    return {"states": np.array(states), "contacts": np.array(contacts), "frames": np.array(frames),
            "action": list(action), "shape": shape}


def plot_push_demo(demo: dict) -> plt.Figure:
    """Frames, agent/block paths and per-step contact counts of :func:`push_demo`."""
    st, c, fr = demo["states"], demo["contacts"], demo["frames"]
    fig, ax = plt.subplots(1, 4, figsize=(14, 3.4), gridspec_kw={"width_ratios": [1, 1, 1.3, 1.3]})
    ax[0].imshow(fr[0]); ax[0].set_title("step 0"); _hide(ax[0])
    ax[1].imshow(fr[-1]); ax[1].set_title(f"step {len(fr) - 1}"); _hide(ax[1])
    ax[2].plot(st[:, 0], st[:, 1], ".-", color="royalblue", label="agent")
    ax[2].plot(st[:, 2], st[:, 3], ".-", color="dimgray", label="block reference point")
    ax[2].set(xlim=(0, WORLD_PX), ylim=(WORLD_PX, 0), xlabel="x (world px)", ylabel="y (world px)",
              title=f"Paths, constant action {tuple(demo['action'])}", aspect="equal")
    ax[2].legend(fontsize=8)
    ax[3].bar(np.arange(1, len(c) + 1), c, color="tab:green", label="contact substeps")
    a3 = ax[3].twinx()
    a3.plot(np.arange(len(st)), np.degrees(st[:, 4]), color="tab:purple", label="block angle")
    a3.set_ylabel("block angle (deg)")
    ax[3].set(xlabel="env step (0.1 s)", ylabel="substeps in contact (of 10)", title="Contact and rotation")
    h1, l1 = ax[3].get_legend_handles_labels()
    h2, l2 = a3.get_legend_handles_labels()
    ax[3].legend(h1 + h2, l1 + l2, fontsize=8, loc="upper left")
    fig.tight_layout()
    return fig


def success_examples(goal: np.ndarray = GALLERY_STATE, shape: str = "T") -> list[dict]:
    """States perturbed from a goal (position / angle) with the success verdict of each."""
    cases = [("goal itself", 0, 0, 0), ("block 10 px off", 0, 10, 0), ("block 25 px off", 0, 25, 0),
             ("turned 15 deg", 0, 0, 15), ("turned 25 deg", 0, 0, 25), ("agent 30 px off", 30, 0, 0)]
    out = []
    for name, da, db, dth in cases:
        s = goal.copy()
        s[0] += da
        s[2] += db
        s[4] += math.radians(dth)
        pos = float(np.linalg.norm(s[:4] - goal[:4]))
        out.append({"case": name, "state": s, "pos_err_px": round(pos, 1),
                    "angle_err_deg": round(math.degrees(abs(float(wrap_angle(s[4] - goal[4])))), 1),
                    "success": bool(success(s, goal))})
    return out


def plot_success_examples(cases: list[dict], goal: np.ndarray = GALLERY_STATE, shape: str = "T") -> plt.Figure:
    env = PushObjEnv(shape=shape, image_size=128)
    fig, axes = plt.subplots(1, len(cases), figsize=(2.2 * len(cases), 2.8))
    for ax, c in zip(axes, cases):
        env.goal_state = goal
        ax.imshow(env.render_state(c["state"]))
        ax.set_title(f"{c['case']}\n{c['pos_err_px']} px, {c['angle_err_deg']} deg\n"
                     f"{'SUCCESS' if c['success'] else 'not yet'}", fontsize=8,
                     color="tab:green" if c["success"] else "black")
        _hide(ax)
    fig.suptitle("Success: agent+block position error < 20 px and angle error < 20 deg (pi/9)")
    fig.tight_layout()
    return fig


# ------------------------------------------------------------------------------------------ data
def plot_dataset_stats(ds: Any, offset: int = 25) -> plt.Figure:
    """Contact fraction per trajectory, block displacement and rotation over ``offset`` steps, actions."""
    from .data import block_motion
    tr = ds["train"]
    contacts = np.asarray(tr.contacts)
    d, a = block_motion(np.asarray(tr.states), offset)
    fig, ax = plt.subplots(1, 4, figsize=(15, 3.3))
    ax[0].hist(100 * (contacts > 0).mean(1), bins=20, color="tab:green")
    ax[0].set(xlabel="steps with pusher-block contact (%)", ylabel="trajectories", title="Contact per trajectory")
    ax[1].hist(d.ravel(), bins=40, color="dimgray")
    ax[1].set(xlabel=f"block displacement over {offset} steps (px)", ylabel="segments", title="Block motion")
    ax[2].hist(np.degrees(a.ravel()), bins=40, color="tab:purple")
    ax[2].set(xlabel=f"block rotation over {offset} steps (deg)", ylabel="segments", title="Block rotation")
    acts = np.asarray(tr.actions).reshape(-1, 2)
    ax[3].hist2d(acts[:, 0], acts[:, 1], bins=40, range=[[-0.5, 0.5], [-0.5, 0.5]], cmap="Greys")
    ax[3].set(xlabel="action x (x100 px target offset)", ylabel="action y", title="Actions (density)",
              aspect="equal")
    fig.suptitle(f"Offline data: {len(tr)} training trajectories of {tr.actions.shape[1]} steps")
    fig.tight_layout()
    return fig


def plot_trajectory(split: Any, i: int = 0, every: int = 10) -> plt.Figure:
    """Every ``every``-th frame of trajectory i with its contact count."""
    t = np.arange(0, split.states.shape[1], every)
    fig, axes = plt.subplots(1, len(t), figsize=(1.5 * len(t), 2.0))
    for ax, k in zip(axes, t):
        ax.imshow(split.frames[i, k])
        c = int(split.contacts[i, k - 1]) if k > 0 else 0
        ax.set_title(f"t={k}\ncontact {c}/10", fontsize=8)
        _hide(ax)
    fig.suptitle(f"Trajectory {i} ({split.shapes[i]}): one frame every {every} env steps ({every / 10:.1f} s)")
    fig.tight_layout()
    return fig


def plot_window(windows: Any, i: int = 0) -> plt.Figure:
    """One training window: history frames + target at the frameskip stride, with the action chunks."""
    w = windows[i]
    h, fs = windows.history, windows.frameskip
    fig, axes = plt.subplots(2, h + 1, figsize=(2.3 * (h + 1), 4.6), gridspec_kw={"height_ratios": [1.2, 1]})
    for k in range(h + 1):
        axes[0, k].imshow(w["pixels"][k].numpy())
        axes[0, k].set_title(("history" if k < h else "TARGET") + f" frame {k}\nenv step +{k * fs}", fontsize=9)
        _hide(axes[0, k])
        ax = axes[1, k]
        if k < h:
            a = w["actions"][k].numpy().reshape(fs, 2)
            path = np.vstack([[0, 0], np.cumsum(a, 0)])
            ax.plot(path[:, 0], path[:, 1], "o-", color="tab:orange", label=f"{fs} env actions")
            ax.set(xlim=(-0.8, 0.8), ylim=(0.8, -0.8), aspect="equal", xlabel="cum. action x", ylabel="cum. action y",
                   title=f"action chunk {k} (10-D)", )
            ax.legend(fontsize=7)
        else:
            ax.axis("off")
            ax.text(0.05, 0.5, "predicted from\nframes 0..2 and\naction chunks 0..2", fontsize=9)
    fig.suptitle(f"One window: {h} history frames + 1 target, frameskip {fs} (model step = {fs} env steps = 0.5 s)")
    fig.tight_layout()
    return fig


def plot_goals(goals: list, n: int = 4) -> plt.Figure:
    """Start and goal frames of the first n evaluation problems."""
    n = min(n, len(goals))
    fig, axes = plt.subplots(2, n, figsize=(2.2 * n, 4.6), squeeze=False)
    for k, g in enumerate(goals[:n]):
        env = PushObjEnv(shape=g.shape)
        axes[0, k].imshow(env.render_state(g.start_state, clean=True))
        axes[0, k].set_title(f"start (traj {g.traj}, t={g.t})", fontsize=8)
        axes[1, k].imshow(g.goal_pixels)
        axes[1, k].set_title("goal (25 env steps later)", fontsize=8)
        _hide(axes[0, k])
        _hide(axes[1, k])
    fig.suptitle("Evaluation problems: start state and recorded goal image")
    fig.tight_layout()
    return fig


# -------------------------------------------------------------------------------------- training
def plot_training(metrics: dict) -> plt.Figure:
    """Training losses per log interval and validation losses per epoch (log scale)."""
    fig, ax = plt.subplots(1, 2, figsize=(11, 3.6))
    tr = metrics["train_log"]
    for key, label in (("loss", "total"), ("pred", "prediction MSE"), ("curvature", "curvature"), ("variance", "variance hinge")):
        if tr and key in tr[0]:
            ax[0].plot([r["step"] for r in tr], [r[key] for r in tr], label=label)
    ax[0].set(title="Training loss", xlabel="optimiser step (batch of 64 windows)", ylabel="loss", yscale="log")
    ax[0].legend(fontsize=8)
    ep = metrics["epochs"]
    for key, label in (("val_pred", "teacher-forced"), ("val_copy_last", "copy-last baseline"),
                       ("val_rollout5", "5-step open loop"), ("val_rollout5_copy", "5-step copy baseline")):
        ax[1].plot([r["step"] for r in ep], [r[key] for r in ep], marker="o", label=label)
    ax[1].set(title="Validation on held-out trajectories", xlabel="optimiser step", ylabel="latent MSE", yscale="log")
    ax[1].legend(fontsize=8)
    fig.tight_layout()
    return fig


@torch.no_grad()
def plot_latent_spread(model: Any, split: Any, n: int = 512, seed: int = 0) -> plt.Figure:
    """Per-dimension std of the latents of held-out frames (collapse = all near 0) and a 2-D PCA."""
    from .probe import encode_frames
    z, states = encode_frames(model.eval(), split, n, np.random.default_rng(seed))
    zv = z[:, :model.visual_dim]
    std = zv.std(0)
    fig, ax = plt.subplots(1, 2, figsize=(11, 3.6))
    ax[0].bar(np.arange(len(std)), np.sort(std)[::-1], color="tab:green")
    ax[0].axhline(1.0, color="k", ls="--", lw=1, label="variance-hinge target (std 1)")
    ax[0].set(title=f"Latent spread: std per visual dim ({n} held-out frames)", xlabel="dimension (sorted)",
              ylabel="std")
    ax[0].legend(fontsize=8)
    zc = zv - zv.mean(0)
    _, _, vt = np.linalg.svd(zc, full_matrices=False)
    p = zc @ vt[:2].T
    sc = ax[1].scatter(p[:, 0], p[:, 1], c=states[:, 2], cmap="viridis", s=8)
    fig.colorbar(sc, ax=ax[1], label="block x (world px)")
    ax[1].set(title="Visual latents, first 2 principal components", xlabel="PC 1", ylabel="PC 2")
    fig.tight_layout()
    return fig


@torch.no_grad()
def open_loop_rollout(model: Any, decoder: Any, split: Any, traj: int = 0, start: int = 0, steps: int = 5,
                      frameskip: int = 5) -> dict:
    """Encode 1 real frame, imagine ``steps`` model steps with the recorded actions, decode both."""
    from .data import proprio_from_states
    model.eval()
    t = start + frameskip * np.arange(steps + 1)
    if t[-1] >= split.states.shape[1]:
        raise ValueError(f"trajectory has {split.states.shape[1]} frames; need start + {frameskip * steps} < that")
    pix = torch.from_numpy(np.ascontiguousarray(split.frames[traj, t]))
    prop = torch.from_numpy(proprio_from_states(np.asarray(split.states[traj, t])))
    z_real = model.encode(pix, prop)
    acts = np.asarray(split.actions[traj, start:start + frameskip * steps]).reshape(steps, 2 * frameskip)
    a = model.normalize_actions(torch.from_numpy(acts.astype(np.float32)))[None]
    z_pred = model.rollout(z_real[None, :1], None, a)[0]
    from .model import to_uint8_image
    dec = lambda z: to_uint8_image(decoder(z[:, :model.visual_dim])).numpy()  # noqa: E731
    err = ((z_pred - z_real) ** 2).mean(-1).numpy()
    return {"real": pix.numpy(), "decoded_real": dec(z_real), "decoded_imagined": dec(z_pred), "latent_mse": err,
            "env_steps": (t - start).tolist()}


def plot_rollout(r: dict) -> plt.Figure:
    rows = (("real frame", r["real"]), ("decoder(encoded real)", r["decoded_real"]),
            ("decoder(imagined)", r["decoded_imagined"]))
    n = len(r["real"])
    fig, axes = plt.subplots(3, n, figsize=(1.8 * n, 5.8))
    for i, (name, imgs) in enumerate(rows):
        for k in range(n):
            axes[i, k].imshow(imgs[k])
            _hide(axes[i, k])
            if k == 0:
                axes[i, k].set_ylabel(name, fontsize=8)
            if i == 0:
                axes[i, k].set_title(f"+{r['env_steps'][k]} env steps", fontsize=8)
            if i == 2:
                axes[i, k].set_xlabel(f"latent MSE {r['latent_mse'][k]:.3f}", fontsize=7)
    fig.suptitle("Open-loop imagination from one real frame with the recorded actions")
    fig.tight_layout()
    return fig


# -------------------------------------------------------------------------------------- planning
@torch.no_grad()
def start_goal_costs(model: Any, goal: Any, mode: str = "last", alpha: float = 1.0) -> dict[str, float]:
    """Latent cost of the start observation and of the goal observation itself against the goal latent."""
    from .data import proprio_from_states
    from .planning import LatentCost
    env = PushObjEnv(shape=goal.shape)
    enc = lambda s: model.encode(torch.from_numpy(np.array(env.render_state(s)))[None],  # noqa: E731
                                 torch.from_numpy(proprio_from_states(s))[None])
    z_start, z_goal = enc(goal.start_state), enc(goal.goal_state)
    cost = LatentCost(model.visual_dim, mode=mode, alpha=alpha)
    return {"start vs goal": float(cost(z_start[:, None], z_goal)), "goal vs goal": float(cost(z_goal[:, None], z_goal))}


def trace_episode(model: Any, problems: list, mpc: Any, adapter: Any = None) -> dict:
    """Run MPC on ``problems`` and keep, per MPC step, the planner's cost history (PlanResult.history).

    Returns ``{"records": [EpisodeRecord], "history": {episode index: [tensor per step]},
    "imagined": {episode index: [(H+1, D) latents per step]}}``.
    """
    from .mpc import run_episodes
    hist: dict[int, list[np.ndarray]] = {}
    imag: dict[int, list[np.ndarray]] = {}
    records = {}
    for ev in run_episodes(model, problems, mpc, adapter):
        for k, r in enumerate(ev.episodes):
            records[(r.seed, r.index)] = r
            hist.setdefault(r.index, []).append(ev.plan.history[k].detach().cpu().numpy())
            imag.setdefault(r.index, []).append(ev.imagined[k].detach().cpu().numpy())
    return {"records": [records[(p.seed, p.index)] for p in problems], "history": hist, "imagined": imag}


def plot_cost_curves(traces: dict[str, dict], episode: int = 0) -> plt.Figure:
    """Planner cost per iteration for each MPC step of one episode, one panel per planner."""
    fig, axes = plt.subplots(1, len(traces), figsize=(5.5 * len(traces), 3.6), squeeze=False)
    for ax, (name, tr) in zip(axes[0], traces.items()):
        hs = tr["history"][episode]
        cmap = plt.get_cmap("viridis", max(len(hs), 2))
        for t, h in enumerate(hs):
            ax.plot(np.arange(1, len(h) + 1), h, color=cmap(t), label=f"MPC step {t}")
        unit = "CEM iteration" if "cem" in name.lower() else "gradient step"
        ax.set(title=f"{name}: cost during each planning call", xlabel=unit, ylabel="latent goal cost", yscale="log")
        ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


def plot_paths(records: dict[str, Any]) -> plt.Figure:
    """Executed agent and block paths of one episode per method, with start and goal."""
    fig, ax = plt.subplots(figsize=(5, 5))
    palette = iter(["tab:blue", "tab:orange", "tab:red", "tab:purple"])
    first = next(iter(records.values()))
    g, s = np.array(first.goal_state), np.array(first.start_state)
    for name, r in records.items():
        c = next(palette)
        st = np.vstack([s, [x.state for x in r.steps]])
        ax.plot(st[:, 2], st[:, 3], "o-", color=c, label=f"{name} block ({'success' if r.success else 'fail'})")
        ax.plot(st[:, 0], st[:, 1], ".--", color=c, alpha=0.6, label=f"{name} agent")
    ax.plot(*s[2:4], "ks", ms=9, label="block start")
    ax.plot(*g[2:4], "g*", ms=15, label="block goal")
    ax.plot(*g[0:2], "gP", ms=10, label="agent goal")
    ax.set(xlim=(0, WORLD_PX), ylim=(WORLD_PX, 0), aspect="equal", xlabel="x (world px)", ylabel="y (world px)",
           title="Executed paths (one point per MPC step)")
    ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    return fig


def plot_cumulative(records: dict[str, list], max_steps: int, title: str = "Cumulative success") -> plt.Figure:
    """Cumulative success (%) vs MPC step for each method (frozen blue, adapted red)."""
    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    others = iter(["tab:red", "tab:orange", "tab:purple", "tab:brown", "tab:pink", "tab:olive", "tab:cyan"])
    for name, recs in records.items():
        c = method_colour(name) if len(records) <= 3 or "frozen" in name else next(others)
        ax.plot(np.arange(1, max_steps + 1), 100 * cumulative_success(recs, max_steps), marker=".", color=c,
                label=f"{name} ({len(recs)} episodes)")
    ax.set(xlabel="MPC step (5 env steps each)", ylabel="cumulative success (%)", title=title, ylim=(-3, 103))
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


# ------------------------------------------------------------------------------------ adaptation
def adapt_rows(record: Any) -> list[dict]:
    """One row per MPC step of an adapted episode: prediction error, loss before/after, weight change."""
    rows = []
    for s in record.steps:
        a = s.adapt or {}
        rows.append({"MPC step": s.step, "pred error (before update)": round(s.pred_error, 5),
                     "buffer": a.get("buffer"), "loss before": round(a.get("loss_before", float("nan")), 5),
                     "loss after": round(a.get("loss_after", float("nan")), 5),
                     "param change (L2 from start)": round(a.get("param_change", 0.0), 6),
                     "updated": a.get("updated"), "success": s.success})
    return rows


def plot_adapt_steps(record: Any) -> plt.Figure:
    """Adaptation loss before and after each update, and how far the adapted weights have moved."""
    st = [s for s in record.steps if s.adapt]
    t = [s.step for s in st]
    fig, ax = plt.subplots(1, 2, figsize=(11, 3.6))
    ax[0].plot(t, [s.adapt["loss_before"] for s in st], "o-", color=FROZEN_COLOUR, label="before the update")
    ax[0].plot(t, [s.adapt["loss_after"] for s in st], "o-", color=ADAPTED_COLOUR, label="after the update")
    ax[0].set(title="Prediction loss on the buffer", xlabel="MPC step", ylabel="latent MSE (stop-grad targets)")
    ax[0].legend(fontsize=8)
    ax[1].plot(t, [s.adapt["param_change"] for s in st], "o-", color=ADAPTED_COLOUR, label="adapted weights")
    ax[1].set(title="Distance of adapted weights from the frozen ones", xlabel="MPC step", ylabel="L2 norm")
    ax[1].legend(fontsize=8)
    for a in ax:
        a.grid(alpha=0.3)
    fig.tight_layout()
    return fig


def weight_changes(adapter: Any, episode: int = 0) -> dict[str, dict[str, float]]:
    """Per adapted tensor: L2 change from the frozen value and that change relative to the tensor's norm."""
    out = {}
    cur = adapter._episode(episode)
    for k, v0 in adapter.init.items():
        d = float(torch.linalg.vector_norm(cur[k] - v0))
        out[k] = {"change": d, "relative": d / max(float(torch.linalg.vector_norm(v0)), 1e-12)}
    return out


def plot_weight_changes(changes: dict[str, dict[str, float]], title: str = "Which weights moved") -> plt.Figure:
    names = list(changes)
    fig, ax = plt.subplots(figsize=(8, 0.28 * len(names) + 1.4))
    ax.barh(names, [changes[n]["change"] for n in names], color=ADAPTED_COLOUR, label="L2 change")
    ax.set(xlabel="L2 norm of (adapted - frozen)", title=title)
    ax.invert_yaxis()
    ax.tick_params(axis="y", labelsize=7)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


# --------------------------------------------------------------------------------------- tables
def summary_rows(results: dict[str, list], max_steps: int) -> list[dict]:
    """Success, median final position error and mean planning/adaptation time per method."""
    rows = []
    for name, recs in results.items():
        dist = [r.distances()["final_pos_err"] for r in recs]
        steps = [s for r in recs for s in r.steps]
        adapt = [s.adapt["adapt_ms"] for s in steps if s.adapt]
        rows.append({"method": name, "episodes": len(recs),
                     "success %": round(100 * float(np.mean([r.success for r in recs])), 1),
                     "median final pos err (px)": round(float(np.median(dist)), 1),
                     "mean MPC steps": round(float(np.mean([r.mpc_steps for r in recs])), 2),
                     "plan ms/step": round(float(np.mean([s.plan_ms for s in steps])), 1),
                     "adapt ms/step": round(float(np.mean(adapt)), 1) if adapt else 0.0})
    return rows


def markdown_table(rows: list[dict]) -> str:
    """A list of dicts with the same keys as a markdown table."""
    if not rows:
        return "(no rows)"
    keys = list(rows[0])
    lines = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    lines += ["| " + " | ".join(str(r.get(k, "")) for k in keys) + " |" for r in rows]
    return "\n".join(lines)


def plot_ablation(summaries: dict[str, dict], baseline: str = "frozen") -> plt.Figure:
    """Success per ablation setting (bars) with the frozen baseline as a blue line."""
    names = [k for k in summaries if k != baseline]
    fig, ax = plt.subplots(figsize=(max(5, 1.3 * len(names) + 2), 3.8))
    ax.bar(names, [summaries[n]["success %"] for n in names], color=ADAPTED_COLOUR, label="adapted")
    if baseline in summaries:
        ax.axhline(summaries[baseline]["success %"], color=FROZEN_COLOUR, lw=2, label="frozen")
    ax.set(ylabel="success (%)", title="Ablation: success per adaptation setting", ylim=(0, 100))
    ax.tick_params(axis="x", labelrotation=30, labelsize=7)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig

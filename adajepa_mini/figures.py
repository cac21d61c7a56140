"""Figures of the teaching notebooks (``notebooks/``), in the order the notebooks show them.

Every function returns a matplotlib Figure with a title, axis labels (with units) and a legend where
there is more than one series. Frozen runs are always ``FROZEN_COLOUR`` (tab:blue) and adapted runs
``ADAPTED_COLOUR`` (tab:red), as in the evaluation plots (:mod:`adajepa_mini.reports`) and the viewer.
The numbers they draw come from the library or from :mod:`adajepa_mini.inspection`: one small function per
notebook figure, in the notebooks' order; PointMaze's figures are :mod:`adajepa_mini.maze_figures`,
re-exported here.
"""
from __future__ import annotations

from typing import Any, Sequence

import matplotlib.pyplot as plt
import numpy as np
import torch

from .envs import SHAPES, SHIFTS, PushObjEnv
from .envs.pushobj import WORLD
from .evaluation import cumulative_success
from .inspection import GALLERY_STATE
from .maze_figures import (plot_maze_episode_panels, plot_maze_layouts, plot_maze_paths,  # noqa: F401
                           plot_maze_shift_demo)
from .reports import ADAPTED_COLOUR, FROZEN_COLOUR, method_colour


def _hide(ax) -> None:
    ax.set_xticks([])
    ax.set_yticks([])


# ---------------------------------------------------------------------------------- environments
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


def plot_push_demo(demo: dict) -> plt.Figure:
    """Frames, agent/block paths and per-step contact counts of :func:`push_demo`."""
    st, c, fr = demo["states"], demo["contacts"], demo["frames"]
    fig, ax = plt.subplots(1, 4, figsize=(14, 3.4), gridspec_kw={"width_ratios": [1, 1, 1.3, 1.3]})
    ax[0].imshow(fr[0]); ax[0].set_title("step 0"); _hide(ax[0])
    ax[1].imshow(fr[-1]); ax[1].set_title(f"step {len(fr) - 1}"); _hide(ax[1])
    ax[2].plot(st[:, 0], st[:, 1], ".-", color="royalblue", label="agent")
    ax[2].plot(st[:, 2], st[:, 3], ".-", color="dimgray", label="block reference point")
    ax[2].set(xlim=(0, WORLD), ylim=(WORLD, 0), xlabel="x (world px)", ylabel="y (world px)",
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
    ax.set(xlim=(0, WORLD), ylim=(WORLD, 0), aspect="equal", xlabel="x (world px)", ylabel="y (world px)",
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

"""The live viewer: a viser server, its GUI, and ONE background worker thread that runs episodes.

GUI callbacks (viser runs them in a thread pool) only validate the controls and hand a
:class:`RunSpec` to the worker; a Run while an episode runs is refused with a notice. The worker runs
``mpc.run_episodes`` (side by side: a frozen and an adaptive generator on the same start/goal,
stepped alternately), feeds each StepEvent to :class:`viewer.stream.EpisodeStream` and draws the
result (scene, images, plots, status) for every connected tab. Stop / Pause act between MPC steps.
"""
from __future__ import annotations

import logging
import queue
import threading
import traceback
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
import viser

from adajepa_mini.adaptation import Adapter, AdaptConfig
from adajepa_mini.checkpoint import load_checkpoint
from adajepa_mini.data import load_goal_split, sample_goals
from adajepa_mini.decoder import load_decoder
from adajepa_mini.envs import SHIFTS, PushObjEnv, get_shape
from adajepa_mini.envs.pushobj import ANCHOR_POSE
from adajepa_mini.model import to_uint8_image
from adajepa_mini.mpc import Problem, run_episodes
from adajepa_mini.shipped import DEFAULT_NAME, ShippedBundle, decoder_beside, default_goal_source

from .export import export_episode
from .scene import AgentDrawing, Board
from .spec import (ENVIRONMENTS, EVAL_EPISODES, FAST_CEM, FAST_GD, GOAL_OFFSET, MODES, VIEWER_PRESETS, BusyError,
                   RunSpec, parse_integer, parse_level)
from .stream import ADAPTIVE, COLOURS, FROZEN, HEX, EpisodeStream, tile, upscale

log = logging.getLogger("viewer")

DEFAULT_CHECKPOINT = ShippedBundle(DEFAULT_NAME).checkpoint
DEFAULT_EXPORT_DIR = "runs/viewer_exports"
IMAGE_SCALE = 3
"""observation and goal panels are upscaled (nearest) this many times"""


def _placeholder(text_colour: int = 200, size: int = 64) -> np.ndarray:
    return np.full((size, size, 3), text_colour, np.uint8)


class ViewerApp:
    """A running viewer. ``server`` is the viser server; ``stop()`` ends the worker and the server."""

    def __init__(self, model: Any, goal_source: str, decoder: Any = None, host: str = "127.0.0.1",
                 port: int = 8080, export_dir: str | Path = DEFAULT_EXPORT_DIR, checkpoint: str | None = None,
                 verbose: bool = True):
        self.model, self.goal_source, self.decoder = model, goal_source, decoder
        self.checkpoint, self.export_dir = checkpoint, Path(export_dir)
        self.streaming = True
        """draw every step (False: the worker only records; used by the overhead benchmark)"""
        self.stream: EpisodeStream | None = None
        self.last_error: str | None = None
        self.last_notice: str | None = None
        self.last_export: Path | None = None
        self._split = None
        self._lock = threading.Lock()
        self._running = False
        self._idle = threading.Event()
        self._idle.set()
        self._stop = threading.Event()
        self._resume = threading.Event()
        self._resume.set()
        self._closing = threading.Event()
        self._reset_pending = False
        self._jobs: queue.Queue[RunSpec] = queue.Queue()
        self.drawings: dict[str, AgentDrawing] = {}
        self.server = viser.ViserServer(host=host, port=port, label="adajepa-mini viewer", verbose=verbose)
        self._build_gui()
        self._worker = threading.Thread(target=self._work, name="viewer-worker", daemon=True)
        self._worker.start()

    # ================================================================== public API
    @property
    def url(self) -> str:
        host = self.server.get_host()
        return f"http://{'127.0.0.1' if host in ('0.0.0.0', '') else host}:{self.server.get_port()}"

    @property
    def running(self) -> bool:
        with self._lock:
            return self._running

    @property
    def paused(self) -> bool:
        return not self._resume.is_set()

    def request_run(self, spec: RunSpec) -> None:
        """Queue a run for the worker; raises BusyError if one is already running (never two at once)."""
        spec.validate()
        with self._lock:
            if self._running:
                raise BusyError("an episode is already running: press Stop first (or wait for it to finish)")
            self._running = True
            self._idle.clear()
            self._stop.clear()
            self._resume.set()
        self._jobs.put(spec)

    def run_blocking(self, spec: RunSpec, timeout: float | None = None) -> EpisodeStream:
        """Run one episode through the worker and wait for it (benchmarks, notebooks)."""
        self.request_run(spec)
        if not self._idle.wait(timeout):
            raise TimeoutError("the episode did not finish in time")
        if self.last_error:
            raise RuntimeError(self.last_error)
        assert self.stream is not None
        return self.stream

    def stop_episode(self) -> None:
        """End the running episode after the current MPC step."""
        self._stop.set()
        self._resume.set()

    def pause(self, paused: bool = True) -> None:
        """Hold (or release) the worker between MPC steps."""
        (self._resume.clear if paused else self._resume.set)()
        self.pause_button.label = "Resume" if paused else "Pause"
        now = self.stream.status() if self.stream is not None else ""
        self._set_status(f"{now} · paused" if paused else now)

    def wait_idle(self, timeout: float | None = None) -> bool:
        return self._idle.wait(timeout)

    def stop(self) -> None:
        """Stop the episode, the worker thread and the server."""
        self._closing.set()
        self.stop_episode()
        self._worker.join(timeout=10)
        self.server.stop()

    # ================================================================== GUI
    def _build_gui(self) -> None:
        s, gui = self.server, self.server.gui
        gui.configure_theme(control_width="large", show_logo=False)
        s.scene.set_up_direction("+z")
        s.initial_camera.position = (2.56, -2.4, 6.2)
        s.initial_camera.look_at = (2.56, 2.3, 0.0)
        self._set_lighting(False)
        self.board = Board(s.scene)
        self.board.set_anchor(get_shape("T").boxes, ANCHOR_POSE)
        with gui.add_folder("Episode"):
            self.env_in = gui.add_dropdown("environment", tuple(ENVIRONMENTS), initial_value="PushObj")
            self.shape_in = gui.add_dropdown("shape", ENVIRONMENTS["PushObj"].variants, initial_value="T")
            self.shift_in = gui.add_dropdown("visual shift", ("none", *SHIFTS), initial_value="none")
            self.level_in = gui.add_text("shift level", "", hint="empty: the paper's level for the shift")
            self.seed_in = gui.add_number("episode seed", 0, min=0, step=1)
            self.index_in = gui.add_number("episode index", 0, min=0, step=1)
            self.steps_in = gui.add_number("max MPC steps", 20, min=1, max=500, step=1)
        with gui.add_folder("Planner and adaptation"):
            self.planner_in = gui.add_dropdown("planner", ("cem", "gd"), initial_value="cem")
            self.fast_in = gui.add_checkbox("fast planning", False,
                                            hint=f"CEM {FAST_CEM.samples} samples x {FAST_CEM.iterations} "
                                                 f"iterations, GD {FAST_GD.steps} steps (default: standard sizes)")
            self.mode_in = gui.add_dropdown("mode", tuple(MODES), initial_value="side by side")
            self.preset_in = gui.add_dropdown("adaptation preset", VIEWER_PRESETS, initial_value="predlast+enclast")
            self.lr_in = gui.add_slider("lr scale (log10)", -2.0, 1.0, 0.1, 0.0,
                                        marks=((-2, "0.01x"), (-1, "0.1x"), (0, "1x"), (1, "10x")))
            self.grad_in = gui.add_number("gradient steps", 1, min=0, max=100, step=1)
            self.buffer_in = gui.add_text("buffer", "recent5", hint="recentN, hardN or none")
            self.gate_in = gui.add_number("surprise gate", AdaptConfig.gate, min=0.0, max=1.0, step=0.01,
                                          hint="update only when the buffer's prediction loss exceeds this "
                                               "(0: every step, as in the paper)")
        self.run_button = gui.add_button("Run", color="green", icon=viser.Icon.PLAYER_PLAY)
        self.pause_button = gui.add_button("Pause", icon=viser.Icon.PLAYER_PAUSE)
        self.stop_button = gui.add_button("Stop", color="red", icon=viser.Icon.PLAYER_STOP)
        self.reset_button = gui.add_button("Reset", icon=viser.Icon.REFRESH)
        self.status_md = gui.add_markdown("**status:** ready")
        with gui.add_folder("Images"):
            self.obs_img = gui.add_image(_placeholder(), label="observation (as the model sees it)")
            self.goal_img = gui.add_image(_placeholder(), label="goal")
            note = "" if self.decoder is not None else " (no decoder found)"
            self.imag_img = gui.add_image(_placeholder(), label=f"decoded imagination, now..+H{note}")
        self.err_plot = self.succ_plot = None
        self.plots_folder = gui.add_folder("Plots")
        with gui.add_folder("Replay, export, display"):
            self.replay_in = gui.add_slider("replay step", 0, 1, 1, 0, disabled=True)
            self.export_button = gui.add_button("Export GIF + JSON", disabled=True, icon=viser.Icon.DOWNLOAD)
            self.export_md = gui.add_markdown(f"exports go to `{self.export_dir}`")
            self.light_in = gui.add_checkbox("nicer 3D lighting", False,
                                             hint="environment map and shadows: costs CPU in a browser without a GPU")
            self.live3d_in = gui.add_checkbox("live 3D scene", True,
                                              hint="off: the 3D scene is drawn when the episode ends (a browser "
                                                   "without a GPU re-renders it on every step, on the same CPU)")
        self._make_plots((FROZEN, ADAPTIVE))
        self.env_in.on_update(self._guard(self._on_env))
        self.light_in.on_update(self._guard(lambda ev: self._set_lighting(bool(self.light_in.value))))
        self.run_button.on_click(self._guard(self._on_run))
        self.pause_button.on_click(self._guard(lambda ev: self.pause(not self.paused) if self.running else None))
        self.stop_button.on_click(self._guard(lambda ev: self.stop_episode()))
        self.reset_button.on_click(self._guard(lambda ev: self._on_reset()))
        self.replay_in.on_update(self._guard(lambda ev: self._replay(int(self.replay_in.value))))
        self.export_button.on_click(self._guard(self._on_export))

    def _set_lighting(self, nice: bool) -> None:
        """Software WebGL (no GPU) spends most of its time on the environment map and shadows: off by default."""
        self.server.scene.configure_environment_map("warehouse" if nice else None)
        self.server.scene.configure_default_lights(True, cast_shadow=nice)

    def _make_plots(self, agents: tuple[str, ...]) -> None:
        for h in (self.err_plot, self.succ_plot):
            if h is not None:
                h.remove()
        empty = tuple(np.zeros(0) for _ in range(len(agents) + 1))
        series = ({"label": "MPC step"},
                  *({"label": a, "stroke": HEX[a], "width": 2, "points": {"show": True, "size": 5}} for a in agents))
        with self.plots_folder:
            self.err_plot = self.server.gui.add_uplot(
                empty, series, title="latent prediction error (executed chunk)", scales={"x": {"time": False}},
                aspect=1.6, order=1.0)
            self.succ_plot = self.server.gui.add_uplot(
                empty, series, title="cumulative success", aspect=2.2, order=2.0,
                scales={"x": {"time": False}, "y": {"range": (0.0, 1.05)}})

    def _guard(self, fn: Callable[[Any], Any]) -> Callable[[Any], None]:
        """Callbacks never raise into viser: errors become a notice for the tab that caused them."""
        def wrapped(event: Any) -> None:
            try:
                fn(event)
            except Exception as e:  # noqa: BLE001 - shown to the user instead
                log.debug("callback failed", exc_info=True)
                self._notify(type(e).__name__ if not isinstance(e, (ValueError, BusyError)) else "Refused", str(e),
                             client=getattr(event, "client", None), colour="red")
        return wrapped

    def _notify(self, title: str, body: str, client: Any = None, colour: str = "blue") -> None:
        self.last_notice = f"{title}: {body}"
        targets = [client] if client is not None else list(self.server.get_clients().values())
        for c in targets:
            try:
                c.add_notification(title, body, auto_close_seconds=6.0, color=colour)
            except Exception:  # noqa: BLE001 - a tab that just closed
                pass

    def spec_from_controls(self) -> RunSpec:
        """Read and validate the controls (ValueError naming the bad control)."""
        shift = None if self.shift_in.value == "none" else self.shift_in.value
        adapt = AdaptConfig(preset=self.preset_in.value, steps=parse_integer(self.grad_in.value, "gradient steps"),
                            lr_scale=float(10 ** float(self.lr_in.value)), buffer=str(self.buffer_in.value).strip(),
                            gate=float(self.gate_in.value))
        return RunSpec(env=self.env_in.value, shape=self.shape_in.value, shift=shift,
                       shift_level=parse_level(self.level_in.value), planner=self.planner_in.value,
                       fast=bool(self.fast_in.value), mode=self.mode_in.value, adapt=adapt,
                       seed=parse_integer(self.seed_in.value, "episode seed"),
                       index=parse_integer(self.index_in.value, "episode index"),
                       max_steps=parse_integer(self.steps_in.value, "max MPC steps")).validate()

    def _on_env(self, event: Any) -> None:
        choice = ENVIRONMENTS[self.env_in.value]
        self.shape_in.options = choice.variants
        self.shift_in.options = ("none", *choice.shifts)

    def _on_run(self, event: Any) -> None:
        if self.running:
            raise BusyError("an episode is already running: press Stop first (or wait for it to finish)")
        self.request_run(self.spec_from_controls())
        self._set_status("starting ...")

    def _on_reset(self) -> None:
        if self.running:
            self._reset_pending = True
            self.stop_episode()
        else:
            self._clear()

    def _on_export(self, event: Any) -> None:
        path = self.export()
        self.export_md.content = f"exported to `{path}`"
        self._notify("Exported", str(path), client=getattr(event, "client", None), colour="green")

    def _set_status(self, text: str) -> None:
        self.status_md.content = f"**status:** {text}"

    # ================================================================== worker
    def _work(self) -> None:
        while not self._closing.is_set():
            try:
                spec = self._jobs.get(timeout=0.2)
            except queue.Empty:
                continue
            try:
                self.last_error = None
                self._run(spec)
            except Exception as e:  # noqa: BLE001 - reported in the page, the worker lives on
                self.last_error = f"{type(e).__name__}: {e}"
                log.error("episode failed:\n%s", traceback.format_exc())
                self._set_status(f"error: {self.last_error}")
                self._notify("Episode failed", self.last_error, colour="red")
            finally:
                with self._lock:
                    self._running = False
                self.pause_button.label = "Pause"
                if self._reset_pending:
                    self._reset_pending = False
                    self._clear()
                self._idle.set()

    def goal_split(self):
        if self._split is None:
            self._split = load_goal_split(self.goal_source)
        return self._split

    def problem(self, spec: RunSpec) -> Problem:
        """The evaluation harness's episode (seed, index) for the spec's shape (a fresh env each call)."""
        goal = sample_goals(self.goal_split(), max(EVAL_EPISODES, spec.index + 1), seed=spec.seed,
                            offset=GOAL_OFFSET, shape=spec.shape)[spec.index]
        env = PushObjEnv(shape=goal.shape, shift=spec.shift, shift_level=spec.shift_level)
        return Problem(seed=spec.seed, index=spec.index, goal=goal, env=env)

    def _decode(self, z: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            x = self.decoder(torch.from_numpy(np.ascontiguousarray(z[..., :self.model.visual_dim])).float())
        return to_uint8_image(x).numpy()

    def _run(self, spec: RunSpec) -> None:
        problems = {a: self.problem(spec) for a in spec.agents}
        adapters: dict[str, Adapter | None] = {a: (Adapter(self.model, 1, spec.adapt) if a == ADAPTIVE else None)
                                               for a in spec.agents}
        stream = EpisodeStream(list(spec.agents), spec.max_steps, model=self.model,
                               decode=self._decode if self.decoder is not None else None,
                               config={**spec.to_dict(), "checkpoint": self.checkpoint})
        for a, p in problems.items():
            stream.begin(a, p.goal.start_state, p.goal.goal_state)
        self.stream = stream
        self._prepare(spec, problems)
        mpc = spec.mpc()
        gens = {a: run_episodes(self.model, [problems[a]], mpc, adapters[a], stop=self._stop) for a in spec.agents}
        active = list(spec.agents)
        try:
            while active and not self._stop.is_set():
                for a in list(active):
                    while not self._resume.wait(0.1) and not self._stop.is_set():
                        pass
                    if self._stop.is_set():
                        break
                    event = next(gens[a], None)
                    if event is None:
                        active.remove(a)
                        continue
                    stream.ingest(a, event)
                    if stream.done(a):
                        active.remove(a)
                    if self.streaming:
                        self._draw(stream)
        finally:
            for g in gens.values():
                g.close()
        stream.stopped = self._stop.is_set() and any(not stream.done(a) for a in spec.agents)
        stream.finished = True
        self._draw(stream)
        self.replay_in.max = max(1, stream.n_steps)
        self.replay_in.value = stream.n_steps
        self.replay_in.disabled = self.export_button.disabled = False

    # ================================================================== drawing
    def _prepare(self, spec: RunSpec, problems: dict[str, Problem]) -> None:
        """New run: agents' drawings, goal, empty plots, start images."""
        boxes = get_shape(spec.shape).boxes
        self.replay_in.disabled = self.export_button.disabled = True
        with self.server.atomic():
            for d in self.drawings.values():
                d.remove()
            self.drawings = {a: AgentDrawing(self.server.scene, a, COLOURS[a], boxes) for a in spec.agents}
            p = next(iter(problems.values()))
            self.board.set_goal(boxes, p.goal.goal_state)
            for a, d in self.drawings.items():
                d.set_state(p.goal.start_state)
                d.set_paths(None, None, None)
            self._make_plots(spec.agents)
            env = PushObjEnv(shape=spec.shape, shift=spec.shift, shift_level=spec.shift_level)
            self.goal_img.image = upscale(env.render_state(p.goal.goal_state), IMAGE_SCALE)
            start = upscale(env.render_state(p.goal.start_state), IMAGE_SCALE)
            self.obs_img.image = tile([start] * len(spec.agents))
            self.imag_img.image = _placeholder()
            who = " | ".join(spec.agents)
            self.obs_img.label = f"observation: {who} (as the model sees it)"
            self.imag_img.label = (f"decoded imagination, now..+{spec.mpc().horizon}: {who}" if self.decoder is not None
                                   else "decoded imagination (no decoder found)")
            self._set_status(f"running {spec.mode}, {spec.planner}{' (fast)' if spec.fast else ''}, "
                             f"{spec.shape}{' / ' + spec.shift if spec.shift else ''}, seed {spec.seed} "
                             f"episode {spec.index}")

    def _draw(self, stream: EpisodeStream, k: int | None = None) -> None:
        """Scene, images, plots and status as of step k (None: the latest)."""
        scene = k is not None or stream.finished or bool(self.live3d_in.value)
        with self.server.atomic():
            for a, d in self.drawings.items():
                t = stream.tracks.get(a)
                if t is None or not scene:
                    continue
                n = len(t.steps) if k is None else min(k, len(t.steps))
                d.set_state(t.states(n)[-1])
                d.set_paths(t.agent_xy(n), t.block_xy(n), t.steps[n - 1].planned_xy if n else None)
            imgs = stream.frames(k, scale=IMAGE_SCALE)
            if imgs["observation"] is not None:
                self.obs_img.image = imgs["observation"]
            if imgs["imagination"] is not None:
                self.imag_img.image = imgs["imagination"]
            self.err_plot.data = stream.error_series(k)
            self.succ_plot.data = stream.success_series(k)
            self._set_status(stream.status(k))

    def _replay(self, k: int) -> None:
        if self.running or self.stream is None or not self.stream.finished:
            return
        self._draw(self.stream, k)

    def _clear(self) -> None:
        with self.server.atomic():
            for d in self.drawings.values():
                d.remove()
            self.drawings = {}
            self.board.clear_goal()
            self._make_plots((FROZEN, ADAPTIVE))
            for h in (self.obs_img, self.goal_img, self.imag_img):
                h.image = _placeholder()
            self.replay_in.disabled = self.export_button.disabled = True
            self.stream = None
            self._set_status("ready")

    # ================================================================== export
    def export(self) -> Path:
        """Write the finished episode as a GIF (observation + decoded imagination per agent) and JSON."""
        if self.stream is None or not self.stream.finished or self.running:
            raise ValueError("no finished episode to export: run one first")
        self.last_export = export_episode(self.stream, self.export_dir)
        return self.last_export


def launch(checkpoint: str | Path | None = None, port: int = 8080, host: str = "127.0.0.1",
           data: str | None = None, decoder: str | Path | None = None,
           export_dir: str | Path = DEFAULT_EXPORT_DIR, verbose: bool = True) -> ViewerApp:
    """Start the viewer (returns at once; the server and worker run in background threads).

    ``checkpoint``: the world model (default: the shipped ``adajepa_mini/checkpoints/pusht.pt``);
    ``data``: where goals come from (default: the checkpoint's dataset or the split shipped beside it);
    ``decoder``: for the imagination panel (default: one found beside the checkpoint, if any).
    """
    if checkpoint is None:
        if not DEFAULT_CHECKPOINT.is_file():
            raise FileNotFoundError(f"no checkpoint given and the default {DEFAULT_CHECKPOINT} does not exist; "
                                    "pass --checkpoint PATH (e.g. runs/quick/model.pt)")
        checkpoint = DEFAULT_CHECKPOINT
    model, payload = load_checkpoint(checkpoint)
    goal_source = data or default_goal_source(str(checkpoint), payload)
    dec = None
    path = Path(decoder) if decoder else decoder_beside(checkpoint)
    if path is not None:
        try:
            dec = load_decoder(path, model)
        except Exception as e:  # noqa: BLE001 - the viewer works without imagination frames
            if decoder:
                raise
            log.warning("ignoring decoder %s: %s", path, e)
    return ViewerApp(model, goal_source, decoder=dec, host=host, port=port, export_dir=export_dir,
                     checkpoint=str(checkpoint), verbose=verbose)

"""The live viewer: a viser server, its controls and display, and ONE background worker that runs episodes.

GUI callbacks (viser runs them in a thread pool) only read and validate the controls and hand a
:class:`RunSpec` to the worker; a Run while an episode runs is refused with a notice. The viewer holds one
world model per environment family (:func:`viewer.bundle.load_bundles`); choosing an environment (or a
maze) while no episode runs clears the last episode and shows that board. The worker runs
``mpc.run_episodes`` (side by side: a frozen and an adaptive generator on the same start/goal,
stepped alternately), feeds each StepEvent to :class:`viewer.stream.EpisodeStream` and has
:class:`viewer.display.Display` draw it for every connected tab. Stop / Pause act between MPC steps,
and every control's range bounds one MPC step's work, so Stop always acts within seconds.
"""
from __future__ import annotations

import logging
import queue
import threading
import traceback
from pathlib import Path
from typing import Any, Callable

import viser

from adajepa_mini.envs.layouts import MAZES
from adajepa_mini.mpc import Problem

from .address import DEFAULT_HOST, DEFAULT_PORT, bindable_port, url_of
from .bundle import DEFAULT_CHECKPOINT, DEFAULT_ENV, Bundle, load_bundles
from .controls import RunControls, ViewControls
from .display import Display
from .episode import EpisodeRunner
from .export import check_export_dir, export_episode
from .spec import ENV_LABELS, ENVIRONMENTS, BusyError, RunSpec, check_choice, check_level, shown
from .stream import EpisodeStream

__all__ = ["DEFAULT_CHECKPOINT", "DEFAULT_EXPORT_DIR", "BusyError", "RunSpec", "ViewerApp", "launch"]

log = logging.getLogger("viewer")

DEFAULT_EXPORT_DIR = "runs/viewer_exports"
BUSY = "an episode is already running: press Stop first (or wait for it to finish)"


class ViewerApp:
    """A running viewer. ``server`` is the viser server; ``stop()`` ends the worker and the server.

    ``bundles``: the world model (and goals, decoder) of each environment family offered; ``env``: the
    family selected first.
    """

    def __init__(self, bundles: dict[str, Bundle], env: str = DEFAULT_ENV, host: str = DEFAULT_HOST,
                 port: int = DEFAULT_PORT, export_dir: str | Path = DEFAULT_EXPORT_DIR, verbose: bool = True):
        port = bindable_port(host, port)
        self.runner = EpisodeRunner(bundles)
        self.bundles, self.export_dir = self.runner.bundles, check_export_dir(export_dir)
        self.streaming = True
        """draw every step (False: the worker only records; used by the overhead benchmark)"""
        self.stream: EpisodeStream | None = None
        self._spec: RunSpec | None = None
        """the spec of the running (or last) episode"""
        self.last_error: str | None = None
        self.last_notice: str | None = None
        self.last_export: Path | None = None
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
        self.server = viser.ViserServer(host=host, port=port, label="adajepa-mini viewer", verbose=verbose)
        self.server.gui.configure_theme(control_width="large", show_logo=False)
        self.controls = RunControls(self.server.gui, {ENV_LABELS[k]: b.mazes for k, b in self.bundles.items()},
                                    ENV_LABELS[env])
        self.display = Display(self.server)
        self.view = ViewControls(self.server.gui, self.export_dir)
        self._show_chosen_env()
        self._connect()
        self._worker = threading.Thread(target=self._work, name="viewer-worker", daemon=True)
        self._worker.start()

    # ================================================================== public API
    @property
    def url(self) -> str:
        return url_of(self.server.get_host(), self.server.get_port())

    @property
    def running(self) -> bool:
        with self._lock:
            return self._running

    @property
    def paused(self) -> bool:
        return not self._resume.is_set()

    @property
    def drawings(self) -> dict:
        """The agents' 3D drawings of the current run (see :class:`viewer.scene.AgentDrawing`)."""
        return self.display.drawings

    def spec_from_controls(self) -> RunSpec:
        """Read and validate the controls (ValueError naming the control, the value and the range)."""
        return self.controls.read()

    def request_run(self, spec: RunSpec) -> None:
        """Queue a run for the worker; raises BusyError if one is already running (never two at once)."""
        if not isinstance(spec, RunSpec):
            raise ValueError(f"a run needs a RunSpec, got {shown(spec)}")
        spec.validate()
        self.runner.bundle(spec)  # a model of its family here, and one that plays its maze
        with self._lock:
            if self._running:
                raise BusyError(BUSY)
            self._running = True
            self._spec = spec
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
        self.controls.pause_button.label = "Resume" if paused else "Pause"
        now = self.stream.status() if self.stream is not None else ""
        self.display.set_status(f"{now} · paused" if paused else now)

    def shift_now(self, shift: str | None, level: float | None = None) -> None:
        """Switch the running PushObj episode's camera to ``shift`` (None: clean) at its next MPC step, goal
        frame included, for every agent at once (see :meth:`viewer.episode.EpisodeRunner.shift_now`).
        ValueError without a running episode, on PointMaze (no visual shift) or for a bad shift or level."""
        spec = self._spec
        if not self.running or spec is None:
            raise ValueError("Shift now acts on a running episode: press Run first")
        if spec.env_key == "pointmaze":
            raise ValueError("Shift now: PointMaze has no visual shift (its shifts are the mass and damping scales)")
        if shift is not None:
            check_choice("visual shift", shift, ENVIRONMENTS[spec.env].shifts)
        self.runner.shift_now(shift, check_level(shift, level))
        self.display.set_status(f"{self.stream.status() if self.stream else ''} · shift {shift or 'none'} "
                                "from the next MPC step")

    def wait_idle(self, timeout: float | None = None) -> bool:
        return self._idle.wait(timeout)

    def stop(self) -> None:
        """Stop the episode, the worker thread and the server."""
        self._closing.set()
        self.stop_episode()
        self._worker.join(timeout=10)
        self.server.stop()

    def export(self) -> Path:
        """Write the finished episode as a GIF (observation + decoded imagination per agent) and JSON."""
        if self.stream is None or not self.stream.finished or self.running:
            raise ValueError("no finished episode to export: run one first")
        self.last_export = export_episode(self.stream, self.export_dir)
        return self.last_export

    def problem(self, spec: RunSpec) -> Problem:
        """The evaluation harness's episode (seed, index) for the spec (see :class:`EpisodeRunner`)."""
        return self.runner.problem(spec)

    def bundle(self, spec: RunSpec) -> Bundle:
        """The world model, goals and decoder that play ``spec`` (ValueError if none here does)."""
        return self.runner.bundle(spec)

    # ================================================================== callbacks
    def _connect(self) -> None:
        c, v = self.controls, self.view
        c.env_in.on_update(self._guard(lambda ev: (c.env_changed(), self._show_chosen_env())))
        c.maze_in.on_update(self._guard(lambda ev: (c.maze_changed(), self._show_chosen_env())))
        c.run_button.on_click(self._guard(self._on_run))
        c.pause_button.on_click(self._guard(lambda ev: self.pause(not self.paused) if self.running else None))
        c.stop_button.on_click(self._guard(lambda ev: self.stop_episode()))
        c.reset_button.on_click(self._guard(lambda ev: self._on_reset()))
        c.shift_now_button.on_click(self._guard(lambda ev: self.shift_now(*c.read_shift())))
        v.light_in.on_update(self._guard(lambda ev: self.display.set_lighting(bool(v.light_in.value))))
        v.replay_in.on_update(self._guard(lambda ev: self._replay()))
        v.export_button.on_click(self._guard(self._on_export))

    def _guard(self, fn: Callable[[Any], Any]) -> Callable[[Any], None]:
        """Callbacks never raise into viser: errors become a notice (and the status line) for the tab."""
        def wrapped(event: Any) -> None:
            try:
                fn(event)
            except Exception as e:  # noqa: BLE001 - shown to the user instead
                log.debug("callback failed", exc_info=True)
                refused = isinstance(e, (ValueError, BusyError))
                self._notify("Refused" if refused else type(e).__name__, str(e),
                             client=getattr(event, "client", None), colour="red")
                if refused and not self.running:
                    self.display.set_status(f"refused: {e}")
        return wrapped

    def _notify(self, title: str, body: str, client: Any = None, colour: str = "blue") -> None:
        self.last_notice = f"{title}: {body}"
        targets = [client] if client is not None else list(self.server.get_clients().values())
        for c in targets:
            try:
                c.add_notification(title, body, auto_close_seconds=8.0, color=colour)
            except Exception:  # noqa: BLE001 - a tab that just closed
                pass

    def _on_run(self, event: Any) -> None:
        if self.running:
            raise BusyError(BUSY)
        self.request_run(self.spec_from_controls())
        self.display.set_status("starting ...")

    def _on_reset(self) -> None:
        if self.running:
            self._reset_pending = True
            self.stop_episode()
        else:
            self._clear()

    def _on_export(self, event: Any) -> None:
        path = self.export()
        self.view.export_md.content = f"exported to `{path}`"
        self._notify("Exported", str(path), client=getattr(event, "client", None), colour="green")

    def _replay(self) -> None:
        if self.running or self.stream is None or not self.stream.finished:
            return
        self._draw(self.stream, self.view.replay_step(self.stream.n_steps))

    def _clear(self) -> None:
        self.display.clear()
        self.view.enable_replay(None)
        self.stream = None

    def _show_chosen_env(self) -> None:
        """The chosen environment's board (PointMaze: the chosen maze's walls, if it is one layout; the
        held-out layouts are drawn per episode), unless an episode is running (the scene is its)."""
        if self.running:
            return
        self._clear()
        key = self.controls.env_key
        self.display.show_env(key, MAZES.get(self.controls.maze_in.value) if key == "pointmaze" else None)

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
                self.display.set_status(f"error: {self.last_error}")
                self._notify("Episode failed", self.last_error, colour="red")
            finally:
                with self._lock:
                    self._running = False
                self.controls.pause_button.label = "Pause"
                if self._reset_pending:
                    self._reset_pending = False
                    self._clear()
                self._idle.set()

    def _run(self, spec: RunSpec) -> None:
        def begin(stream: EpisodeStream, problem: Problem) -> None:
            self.stream = stream
            self.view.enable_replay(None)
            self.display.prepare(spec, problem, has_decoder=stream.decode is not None)

        def step(stream: EpisodeStream) -> None:
            if self.streaming:
                self._draw(stream)

        stream = self.runner.run(spec, self._stop, self._resume, on_begin=begin, on_step=step)
        self._draw(stream)
        self.view.enable_replay(stream.n_steps)

    def _draw(self, stream: EpisodeStream, k: int | None = None) -> None:
        """Draw the stream as of step k (None: the latest; the 3D scene only if live or finished)."""
        self.display.draw(stream, k, scene=k is not None or stream.finished or bool(self.view.live3d_in.value))


def launch(checkpoint: str | Path | None = None, port: int = DEFAULT_PORT, host: str = DEFAULT_HOST,
           data: str | None = None, decoder: str | Path | None = None,
           export_dir: str | Path = DEFAULT_EXPORT_DIR, verbose: bool = True, env: str | None = None,
           device: str = "cpu") -> ViewerApp:
    """Start the viewer (returns at once; the server and worker run in background threads).

    Arguments are checked before anything loads (ValueError / FileNotFoundError naming the bad one):
    ``host`` must resolve to an address of this machine (default 127.0.0.1: this machine only);
    ``port`` 0..65535 (a busy one moves to the next free port); ``env`` (``pushobj`` or ``pointmaze``) the
    environment selected first; ``device`` where the world models plan (cpu, cuda or cuda:N); see
    :func:`viewer.bundle.load_bundles` for the rest.
    """
    port = bindable_port(host, port)
    check_export_dir(export_dir)
    if not isinstance(verbose, bool):
        raise ValueError(f"verbose must be True or False, got {shown(verbose)}")
    bundles, start = load_bundles(checkpoint, data, decoder, env, device)
    return ViewerApp(bundles, start, host=host, port=port, export_dir=export_dir, verbose=verbose)

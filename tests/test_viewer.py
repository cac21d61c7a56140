"""Live viewer: the streaming adapter (no browser), the app's worker/controls, hostile control values and
arguments, and a real-browser check of what the page draws.

The browser test drives Debian's chromium through Playwright (``/usr/bin/chromium``; `.ci/run`
installs it; never ``playwright install``) and is skipped when that binary is missing. One file (over
400 lines) so that every test shares one checkpoint and one running viewer (module-scoped fixtures):
the ~100 parametrised hostile-input cases then cost milliseconds each.
"""
import json
import math
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from adajepa_mini.adaptation import AdaptConfig, Adapter
from adajepa_mini.checkpoint import save_checkpoint
from adajepa_mini.data import sample_goals
from adajepa_mini.decoder import save_decoder
from adajepa_mini.envs import MEDIUM_MAZE, PLANNING_OBJECTIVES, SHAPES, PointMazeEnv, PushObjEnv, diverse_layouts
from adajepa_mini.envs.pointmaze import WALL_COLOUR, WALL_HEIGHT
from adajepa_mini.envs.shifts import PIXEL_SHIFTS
from adajepa_mini.model import Decoder
from adajepa_mini.evaluation import EvalConfig, maze_problems
from adajepa_mini.mpc import EpisodeRecord, MPCConfig, Problem, StepEvent, StepRecord, run_episodes
from adajepa_mini.oracle import simulator
from adajepa_mini.planning import CEMConfig, GDConfig, PlanResult
from viewer.maze_scene import maze_to_scene, wall_boxes
from viewer.plots import PlotPanel
from viewer.scene import BOARD_SIDE, SCALE, block_parts, polyline_segments, to_scene, yaw_wxyz
from viewer.spec import LIMITS, MAZE_NUMBERS, SHIFT_LEVELS, RunSpec, shown
from viewer.stream import ADAPTIVE, FROZEN, HEX, EpisodeStream, planned_agent_path

SMALL_CEM = CEMConfig(samples=16, topk=4, iterations=2)
SMALL = MPCConfig(planner="cem", max_steps=3, cem=SMALL_CEM, gd=GDConfig(steps=3))
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
                 "--disable-sync", "--no-first-run"]


@pytest.fixture(scope="module")
def setup(tmp_path_factory, tiny_world):
    """A tiny untrained model with data statistics, saved as a checkpoint with a decoder beside it."""
    root = tmp_path_factory.mktemp("viewer")
    ds, model = tiny_world(root)
    ckpt = root / "tiny.pt"
    save_checkpoint(ckpt, model, dataset={"path": str(root / "data")})
    dec = Decoder(model.cfg)
    save_decoder(root / "decoder.pt", dec, model, {})
    return root, ds, model, ckpt, dec


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(cond, timeout: float, what: str, poll: float = 0.05):
    t0 = time.perf_counter()
    while not cond():
        if time.perf_counter() - t0 > timeout:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(poll)
    return time.perf_counter() - t0


# ------------------------------------------------------------------------------ geometry
@pytest.mark.parametrize("start", [[100.0, 120.0, 300.0, 300.0, 0.3, 5.0, -3.0],   # free, moving
                                   [280.0, 300.0, 300.0, 300.0, 0.0, 0.0, 0.0],    # pushing the block
                                   [25.0, 490.0, 300.0, 300.0, 1.0, -40.0, 60.0]])  # at the walls
def test_planned_path_is_the_envs_own_pusher_path(start):
    """The drawn planned path is the env's simulation of the actions (the same float operations on the
    same state, so the same positions exactly), including contact with the block and the walls."""
    env = PushObjEnv("T")
    env.reset(options={"state": np.array(start)})
    actions = np.clip(np.random.default_rng(0).normal(0, 0.8, (10, 2)), -1.5, 1.5)  # some beyond [-1, 1]
    path = [env.get_state()[:2]]
    for a in actions:
        env.step(a)
        path.append(env.get_state()[:2])
    assert np.array_equal(planned_agent_path(PushObjEnv("T"), np.array(start), actions), np.array(path))


@pytest.mark.parametrize("shape", ["T", "L", "+"])
def test_block_boxes_match_the_rendered_polygons(shape):
    pose = np.array([200.0, 310.0, 0.7])
    env = PushObjEnv(shape, image_size=512)  # image px == world px (up to the half-pixel shift)
    polys = np.array(env._polygons_px(*pose)).reshape(-1, 4, 2) + 0.5
    w, _, _, z = yaw_wxyz(pose[2])
    phi = 2 * math.atan2(z, w)
    rot = np.array([[math.cos(phi), -math.sin(phi)], [math.sin(phi), math.cos(phi)]])
    for (centre, dims), corners in zip(block_parts(SHAPES[shape].boxes, pose), polys):
        half = dims[:2] / 2
        local = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * half
        drawn = centre[:2] + local @ rot.T
        want = to_scene(corners)[:, :2]
        assert sorted(map(tuple, np.round(drawn, 6))) == sorted(map(tuple, np.round(want, 6)))
    assert np.allclose(to_scene(np.array([0.0, 512.0]))[:2], [0, 0]) and SCALE == 100


# ------------------------------------------------------------------------------ stream adapter
def _run_side_by_side(setup, max_steps=3):
    _, ds, model, _, dec = setup
    goal = sample_goals(ds["test"], 1, seed=0)[0]
    cfg = MPCConfig(planner="cem", max_steps=max_steps, cem=SMALL_CEM)
    from adajepa_mini.model import to_uint8_image

    def decode(z):
        with torch.no_grad():
            return to_uint8_image(dec(torch.from_numpy(z[..., :model.visual_dim]))).numpy()

    stream = EpisodeStream([FROZEN, ADAPTIVE], max_steps, model=model, decode=decode, path_env=PushObjEnv(goal.shape))
    gens = {FROZEN: run_episodes(model, [Problem(0, 0, goal, PushObjEnv(goal.shape))], cfg),
            ADAPTIVE: run_episodes(model, [Problem(0, 0, goal, PushObjEnv(goal.shape))], cfg,
                                   Adapter(model, 1, AdaptConfig()))}
    for a in gens:
        stream.begin(a, goal.start_state, goal.goal_state)
    events = {FROZEN: [], ADAPTIVE: []}
    for _ in range(max_steps):
        for a, g in gens.items():
            ev = next(g, None)
            if ev is not None:
                stream.ingest(a, ev)
                events[a].append(ev)
    return stream, events, goal


def test_stream_turns_events_into_trajectories_series_and_status(setup):
    stream, events, goal = _run_side_by_side(setup)
    n = stream.n_steps
    assert n == len(events[FROZEN]) >= 1
    for a in (FROZEN, ADAPTIVE):
        t = stream.tracks[a]
        recs = events[a][-1].episodes[0].steps
        assert t.agent_xy().shape == (len(recs) + 1, 2) and np.allclose(t.agent_xy()[0], goal.start_state[:2])
        assert np.allclose(t.block_xy()[1:], [r.state[2:4] for r in recs])
        # the planned pusher path starts where the step started and its first chunk is the executed path:
        # the env stepping the chunk's raw actions visits the same positions (exactly: same simulation)
        for k, s in enumerate(t.steps):
            assert np.array_equal(s.planned_xy[0], t.states()[k][:2])
            assert np.array_equal(s.planned_xy[5], s.state[:2])
            env = PushObjEnv(goal.shape)
            env.reset(options={"state": t.states()[k]})
            with torch.no_grad():
                raw = setup[2].denormalize_actions(events[a][k].plan.actions[0, :1]).reshape(5, 2).clamp(-1, 1)
            visited = [env.step(act)[4]["state"][:2] for act in raw.numpy()]
            assert np.array_equal(s.planned_xy[1:6], np.array(visited))
            assert s.imagined.shape == (SMALL.horizon + 1, setup[2].obs_dim)
            assert s.imagined_frames.shape == (SMALL.horizon + 1, 64, 64, 3) and s.imagined_frames.dtype == np.uint8
        assert t.agent_xy(upto=1).shape == (2, 2)
    x, y_frozen, y_adapt = stream.error_series()
    assert np.array_equal(x, np.arange(1, n + 1))
    assert np.allclose(y_frozen, [r.pred_error for r in events[FROZEN][-1].episodes[0].steps])
    assert np.allclose(y_adapt, [r.pred_error for r in events[ADAPTIVE][-1].episodes[0].steps])
    assert all(len(arr) == 1 for arr in stream.error_series(upto=1))
    status = stream.status()
    assert f"MPC step {n}/3" in status and "frozen: plan" in status and "adapt" in status.split("adaptive:")[1]
    imgs = stream.frames(scale=2)
    assert imgs["observation"].shape == (128, 2 * 128 + 2, 3)
    assert imgs["imagination"].shape == (2 * 64 + 2, 6 * 64 + 5 * 2, 3)
    out = json.loads(json.dumps(stream.to_json()))
    assert out["agents"][ADAPTIVE]["steps"][0]["adapt"]["adapt_ms"] >= 0
    assert len(out["agents"][FROZEN]["steps"]) == n


def _fake_event(step: int, success: bool, err: float, start=(100.0, 100.0)) -> StepEvent:
    state = [start[0] + 10 * (step + 1), start[1], 300.0, 300.0, 0.0, 0.0, 0.0]
    rec = EpisodeRecord(seed=0, index=0, shape="T", start_state=[*start, 300.0, 300.0, 0.0, 0.0, 0.0],
                        goal_state=[0.0] * 7, success=success, mpc_steps=step + 1)
    rec.steps = [StepRecord(step=i, plan_ms=1.0, pred_error=err, plan_cost=0.0, success=success and i == step,
                            state=state) for i in range(step + 1)]
    plan = PlanResult(actions=torch.zeros(1, 5, 10), cost=torch.zeros(1), history=torch.zeros(1, 1))
    return StepEvent(step=step, episodes=[rec], plan=plan, imagined=torch.zeros(1, 6, 4),
                     observations=[{"pixels": np.zeros((64, 64, 3), np.uint8)}],
                     goal_pixels=[np.full((64, 64, 3), 255, np.uint8)])


def test_cumulative_success_and_padding_when_one_agent_finishes_early():
    stream = EpisodeStream([FROZEN, ADAPTIVE], max_steps=4)
    for t in range(4):
        stream.ingest(FROZEN, _fake_event(t, False, 0.5))
    for t in range(2):  # the adaptive agent succeeds after 2 MPC steps and stops
        stream.ingest(ADAPTIVE, _fake_event(t, t == 1, 0.1))
    assert stream.tracks[ADAPTIVE].solved_at == 2 and stream.tracks[FROZEN].solved_at is None
    assert stream.done(ADAPTIVE) and stream.done(FROZEN)
    x, cf, ca = stream.success_series()
    assert list(x) == [1, 2, 3, 4] and list(cf) == [0, 0, 0, 0] and list(ca) == [0, 1, 1, 1]
    _, ef, ea = stream.error_series()
    assert list(ef) == [0.5] * 4 and list(ea[:2]) == [0.1, 0.1] and np.isnan(ea[2:]).all()
    assert "solved at step 2" in stream.status() and "solved" not in stream.status(upto=1)
    assert list(stream.success_series(upto=2)[2]) == [0, 1]
    with pytest.raises(ValueError, match="unknown agent"):
        stream.ingest("oracle", _fake_event(0, False, 0.0))
    stream.finished = True
    assert json.loads(json.dumps(stream.to_json()))["agents"][FROZEN]["steps"][1]["pred_error"] == 0.5


# ------------------------------------------------------------------------------ plots (no browser)
def test_plot_panel_never_sends_an_empty_series():
    """viser 1.1.1 poisons a uPlot's x scale for good if it is ever given empty data (see viewer/plots.py)."""
    import viser

    server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    try:
        panel = PlotPanel(server.gui, server.gui.add_folder("Plots"))
        panel.reset((FROZEN, ADAPTIVE))
        for h in (panel.error, panel.success):
            assert len(h.data) == 3 and list(h.data[0]) == [1.0] and np.isnan(h.data[1:]).all()
        empty = (np.zeros(0),) * 3
        panel.show(empty, empty)  # e.g. the replay slider at step 0
        assert len(panel.error.data[0]) == 1 and np.isnan(panel.error.data[1]).all()
        x = np.arange(1.0, 4.0)
        panel.show((x, x / 10, x / 5), (x, x * 0, x >= 2))
        assert np.array_equal(panel.error.data[2], x / 5) and np.array_equal(panel.success.data[2], [0.0, 1.0, 1.0])
    finally:
        server.stop()


# ------------------------------------------------------------------------------ the app (no browser)
@pytest.fixture(scope="module")
def app(setup):
    """The viewer on a port that is already taken: it moves to the next free one, as viser does."""
    import viewer

    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        a = viewer.launch(checkpoint=setup[3], port=port, export_dir=setup[0] / "exports", verbose=False)
    assert a.server.get_port() != port and a.url.startswith("http://127.0.0.1:")
    yield a
    a.stop()


def test_app_runs_stops_refuses_and_exports(app):
    from viewer.app import BusyError

    assert app.server.get_host() == "127.0.0.1" and app.bundles["pushobj"].decoder is not None
    spec = RunSpec(mode="side by side", max_steps=2, cem=SMALL_CEM)
    stream = app.run_blocking(spec, timeout=60)
    assert stream.finished and not stream.stopped and stream.n_steps >= 1 and not app.running
    err = app.display.plots.error.data
    assert len(err) == 3 and np.array_equal(err[0], np.arange(1, stream.n_steps + 1))
    for a in (FROZEN, ADAPTIVE):  # the drawn planned path is the stream's (the env's) planned path
        drawn = app.drawings[a].lines["planned_path"].points
        assert np.allclose(drawn, polyline_segments(to_scene(stream.tracks[a].steps[-1].planned_xy, 0.05)))
    out = app.export()
    assert (out / "episode.gif").stat().st_size > 0
    assert json.loads((out / "episode.json").read_text())["config"]["mode"] == "side by side"
    # a long run at the largest allowed adaptation work: a second Run is refused; Pause holds it between
    # MPC steps; Stop ends it within one MPC step
    app.request_run(RunSpec(mode="adaptive", max_steps=LIMITS["max MPC steps"].hi, cem=SMALL_CEM,
                            adapt=AdaptConfig(steps=LIMITS["gradient steps"].hi, gate=0.0)))
    with pytest.raises(BusyError):
        app.request_run(RunSpec(mode="frozen", max_steps=2, cem=SMALL_CEM))
    wait_for(lambda: app.stream is not None and app.stream.n_steps >= 2, 30, "two MPC steps")
    app.pause(True)
    time.sleep(0.5)
    n = app.stream.n_steps
    time.sleep(0.5)
    assert app.stream.n_steps == n and app.running and app.controls.pause_button.label == "Resume"
    app.pause(False)
    wait_for(lambda: app.stream.n_steps > n, 30, "a step after Resume")
    t0 = time.perf_counter()
    app.stop_episode()
    assert app.wait_idle(10) and app.stream.stopped and app.stream.n_steps < 500 and app.last_error is None
    assert time.perf_counter() - t0 < 10
    # a failing episode (no L-shaped trajectories in this dataset) is reported, and the worker lives on
    with pytest.raises(RuntimeError, match="no trajectories with shape 'L'"):
        app.run_blocking(RunSpec(shape="L", max_steps=2, cem=SMALL_CEM), timeout=30)
    assert "no trajectories" in app.last_notice and not app.running
    assert app.run_blocking(RunSpec(mode="frozen", max_steps=1, cem=SMALL_CEM), timeout=30).n_steps == 1
    app.view.replay_in.value = 0  # the replay slider at 0 still draws (placeholder plot data)
    assert len(app.display.plots.error.data[0]) == 1


def test_controls_start_at_the_library_defaults(app):
    from adajepa_mini.mpc import MPCConfig as M

    c, spec = app.controls, app.spec_from_controls()
    default = AdaptConfig()
    start = RunSpec.default(spec.env)  # the library's defaults, and each env's showcase episode
    assert spec.max_steps == M().max_steps and (spec.planner, spec.seed, spec.index, spec.shift) == (
        start.planner, start.seed, start.index, start.shift)
    if spec.env == "PushObj":  # the dark-shift episode where only the adapted agent reaches the goal
        assert (spec.shift, spec.planner, spec.seed) == ("dark", "gd", 100)
    assert (spec.adapt.steps, spec.adapt.gate, spec.adapt.lr_scale, spec.adapt.preset, spec.adapt.buffer,
            spec.adapt.buffer_size) == (default.steps, default.gate, default.lr_scale, default.preset,
                                        default.buffer, default.buffer_size)
    for label, h in c.numbers.items():  # each widget is bounded by the range the server checks
        assert (h.min, h.max) == (LIMITS[label].lo, LIMITS[label].hi), label
    assert set(SHIFT_LEVELS) == set(PIXEL_SHIFTS)


def _press(button) -> None:
    """What clicking a viser button does: its wired callbacks (the app guards each one)."""
    for cb in button._impl.update_cb:
        cb(None)


def test_shift_now_switches_the_running_episodes_camera_and_goal_at_the_next_step(app, controls, monkeypatch):
    """Shift now with "dark" selected, pressed while paused mid-episode: both agents' envs switch at the same
    step K (the frame of step K - 1's chunk is the first dark one, the goal frame follows); before it every
    frame is the clean camera's. Refused without a running episode and on PointMaze (its button hidden)."""
    assert controls.shift_now_button.visible
    controls.shift_in.value = "dark"
    _press(controls.shift_now_button)
    assert "press Run first" in app.last_notice and not app.running
    spec = RunSpec(mode="side by side", max_steps=5, cem=SMALL_CEM)
    last = app.stream
    app.request_run(spec)
    wait_for(lambda: app.stream is not last and app.stream.n_steps >= 1, 30, "a first MPC step")
    app.pause(True)
    controls.level_in.value = "0.3"
    _press(controls.shift_now_button)
    app.pause(False)
    stream = app.wait_idle(60) and app.stream
    assert stream and stream.finished and app.last_error is None
    assert len(stream.shift_switches) == 1
    k = stream.shift_switches[0]["at"]
    assert stream.shift_switches[0]["shift_level"] == 0.3 and 2 <= k <= spec.max_steps, stream.shift_switches
    goal = app.runner.problems[FROZEN].goal
    camera, dark = PushObjEnv(goal.shape), PushObjEnv(goal.shape, shift="dark", shift_level=0.3)
    for a in (FROZEN, ADAPTIVE):
        assert app.runner.problems[a].env.shift == "dark" and app.runner.problems[a].switch.at == k  # flipped
        for i, s in enumerate(stream.tracks[a].steps):  # step i returned the frame of time i + 1
            on = i + 1 >= k
            assert np.array_equal(s.observation, (dark if on else camera).render_state(s.state)), (a, i, k)
            assert np.array_equal(s.goal_pixels, (dark if on else camera).render_state(goal.goal_state)), (a, i)
    assert f"shift dark from MPC step {k}" in stream.status() and stream.to_json()["shift_switches"][0]["at"] == k
    assert np.array_equal(stream.frames()["goal"], dark.render_state(goal.goal_state))
    # PointMaze: the button is hidden and a press is refused (a running PointMaze episode, faked)
    controls.env_in.value = "PointMaze"
    controls.env_changed()
    assert not controls.shift_now_button.visible
    monkeypatch.setattr(type(app), "running", property(lambda self: True))
    monkeypatch.setattr(app, "_spec", RunSpec.default("PointMaze"))
    with pytest.raises(ValueError, match="PointMaze has no visual shift"):
        app.shift_now("dark")
    monkeypatch.undo()
    controls.env_in.value = "PushObj"
    controls.env_changed()


# ------------------------------------------------------------------------------ hostile control values
def _number_cases():
    for label, r in LIMITS.items():
        if label == "buffer size":  # part of the buffer text control
            continue
        values = [math.nan, math.inf, -math.inf, r.lo - 1, r.hi + 1, 1e12, -1e12] + ([r.lo + 0.5] if r.integer else [])
        for v in values:
            yield pytest.param(label, v, id=f"{label}={v:g}")


TEXT_CASES = [("shift level", "blur", v) for v in ("1e9", "nan", "inf", "-1", "strong", "x" * 100_000, "16.5")] + \
             [("shift level", "dark", "1.5"), ("shift level", "snp5", "0.6"), ("shift level", "none", "2"),
              ("shift level", "red_block", "0.3")] + \
             [("buffer", None, v) for v in ("lifo3", "recent0", "hard101", "recent-1", "", "recent5; rm", "y" * 100_000,
                                            "recent" + "9" * 30)]
DROPDOWN_CASES = [("environment", "PointMazeLarge"), ("shape", "Q"), ("visual shift", "fog"), ("planner", "mppi"),
                  ("mode", "both"), ("adaptation preset", "frozen"), ("adaptation preset", "custom")]


@pytest.fixture
def controls(app):
    """The app's controls, restored afterwards (the environment first: it resets the others' options)."""
    app.wait_idle(30)
    c = app.controls
    handles = [c.env_in, c.shape_in, c.shift_in, c.level_in, c.planner_in, c.fast_in, c.mode_in, c.preset_in,
               c.buffer_in, *c.numbers.values()]
    saved = [(h, h.value) for h in handles]
    yield c
    for h, v in saved:
        h.value = v
    assert app.spec_from_controls()


def _click_run(app) -> str:
    """What pressing Run does; returns the notice. The click must be refused before any work starts."""
    app._guard(app._on_run)(None)
    assert not app.running, "a bad control value started an episode"
    assert "refused" in app.display.status_md.content
    return app.last_notice


@pytest.mark.parametrize("label,value", list(_number_cases()))
def test_bad_number_is_refused_naming_control_value_and_range(app, controls, label, value):
    if label in MAZE_NUMBERS:
        controls.env_in.value = "PointMaze"  # (their controls show and count only there)
    controls.numbers[label].value = value
    notice = _click_run(app)
    assert notice.startswith("Refused") and label in notice and shown(value) in notice
    assert str(LIMITS[label]) in notice


@pytest.mark.parametrize("label,shift,text", TEXT_CASES, ids=[f"{c[0]}/{c[1]}={c[2][:12]}" for c in TEXT_CASES])
def test_bad_text_is_refused_naming_control_value_and_range(app, controls, label, shift, text):
    if shift is not None:
        controls.shift_in.value = shift
    (controls.level_in if label == "shift level" else controls.buffer_in).value = text
    notice = _click_run(app)
    assert label in notice and shown(text) in notice and len(notice) < 400  # a huge value is cut short
    if label == "shift level" and shift in SHIFT_LEVELS:
        assert str(SHIFT_LEVELS[shift]) in notice and "paper's level" in notice
    if label == "buffer":
        assert str(LIMITS["buffer size"]) in notice


@pytest.mark.parametrize("label,value", DROPDOWN_CASES)
def test_a_dropdown_value_outside_its_options_is_refused(app, controls, label, value):
    h = next(h for h in (controls.env_in, controls.shape_in, controls.shift_in, controls.planner_in,
                         controls.mode_in, controls.preset_in) if h.label == label)
    h.value = value  # what a hostile tab can send: viser does not check it against the options
    notice = _click_run(app)
    assert label in notice and repr(value) in notice and all(o in notice for o in h.options)


@pytest.mark.parametrize("label,value", [("max MPC steps", 1), ("max MPC steps", 500), ("episode index", 999),
                                         ("surprise gate", 0.0), ("lr scale (log10)", -2.0), ("gradient steps", 0)])
def test_range_edges_are_accepted(app, controls, label, value):
    controls.numbers[label].value = value
    assert app.spec_from_controls()


@pytest.mark.parametrize("field,value", [("max_steps", 10**6), ("max_steps", 2.0), ("seed", -1), ("index", 10**7),
                                         ("shift_level", 1e9), ("shift_level", math.nan), ("shape", "Q"),
                                         ("fast", "yes"), ("cem", CEMConfig(samples=10**8)), ("gd", GDConfig(steps=10**7)),
                                         ("adapt", AdaptConfig(steps=10**6)), ("adapt", AdaptConfig(lr_scale=1e6)),
                                         ("adapt", AdaptConfig(buffer="recent1000000"))])
def test_a_bad_run_spec_is_refused_before_any_work(app, field, value):
    spec = RunSpec(shift="blur" if field == "shift_level" else None, **{field: value})
    with pytest.raises(ValueError, match=r"must be|one of"):
        app.request_run(spec)
    assert not app.running


# ------------------------------------------------------------------------------ launch and the command line
@pytest.mark.parametrize("kwargs,match", [
    ({"port": -1}, "port must be"), ({"port": 70000}, "port must be"), ({"port": "abc"}, "port must be"),
    ({"port": 80.5}, "port must be"), ({"port": None}, "port must be"), ({"port": True}, "port must be"),
    ({"host": ""}, "host must be"), ({"host": None}, "host must be"), ({"host": "no such host"}, "host must be"),
    ({"host": "nonexistent.invalid"}, "does not resolve"), ({"host": "192.0.2.1"}, "cannot listen"),
    ({"verbose": "yes"}, "verbose must be")])
def test_launch_refuses_bad_arguments_before_loading(setup, kwargs, match):
    import viewer

    t0 = time.perf_counter()
    with pytest.raises(ValueError, match=match):
        viewer.launch(checkpoint=setup[3], export_dir=setup[0] / "exports",
                      **{"port": free_port(), "verbose": False, **kwargs})
    assert time.perf_counter() - t0 < 10


def test_launch_refuses_bad_paths(setup, tmp_path):
    import viewer

    (tmp_path / "file").write_text("notes")
    for kwargs, match in (({"export_dir": tmp_path / "file"}, "not a folder"), ({"export_dir": 3}, "folder path"),
                          ({"export_dir": tmp_path / "file" / "sub"}, "cannot be created"),
                          ({"checkpoint": tmp_path / "missing.pt"}, "does not exist"),
                          ({"checkpoint": tmp_path / "file"}, "corrupt or not"),
                          ({"data": str(tmp_path / "nothing")}, "nothing")):
        args = {"checkpoint": setup[3], "export_dir": tmp_path / "exports", **kwargs}
        with pytest.raises((ValueError, FileNotFoundError), match=match):
            viewer.launch(port=free_port(), verbose=False, **args)
    assert (tmp_path / "file").read_text() == "notes"


@pytest.mark.parametrize("argv,words", [(["--port", "-1"], "port must be"), (["--port", "70000"], "port must be"),
                                        (["--port", "abc"], "port must be"),
                                        (["--host", "nonexistent.invalid"], "does not resolve"),
                                        (["--host", "192.0.2.1"], "cannot listen"),
                                        (["--env", "maze"], "invalid choice: 'maze' (choose from 'pushobj', "
                                                            "'pointmaze')")])
def test_cli_bad_port_or_host_is_one_clear_error(setup, capsys, argv, words):
    from viewer.__main__ import main

    try:
        rc = main(["--checkpoint", str(setup[3]), *argv])
    except SystemExit as e:  # argparse's own refusal
        rc = e.code
    err = capsys.readouterr().err
    assert rc == 2 and words in err and "Traceback" not in err and err.count("error:") == 1


def test_cli_exits_at_once_on_a_bad_port():
    """End to end: ``python -m viewer --port 70000`` prints one error line and exits 2 (viser alone hangs)."""
    root = str(Path(__file__).resolve().parents[1])
    res = subprocess.run([sys.executable, "-m", "viewer", "--port", "70000"], capture_output=True, text=True,
                         timeout=120, cwd=root, env={**os.environ, "PYTHONPATH": root})
    assert res.returncode == 2 and "port must be a whole number in [0, 65535]" in res.stderr
    assert "Traceback" not in res.stderr


def test_default_checkpoint_missing_is_a_clear_error(monkeypatch, tmp_path):
    import viewer
    import viewer.bundle

    monkeypatch.setitem(viewer.bundle.DEFAULT_CHECKPOINTS, viewer.bundle.DEFAULT_ENV, tmp_path / "missing.pt")
    with pytest.raises(FileNotFoundError, match="--checkpoint"):
        viewer.launch(port=free_port())


# ------------------------------------------------------------------------------ PointMaze
def test_maze_walls_in_the_scene_are_where_the_observation_draws_them():
    """Seen from above, the 3D maze is the observation image: one box per wall cell, each centred on a wall
    pixel of the env's own drawing, and a maze point lands where the env draws it."""
    for layout in (MEDIUM_MAZE, diverse_layouts()[1][0]):
        env = PointMazeEnv(maze=layout, image_size=64)  # 8 x 8 cells: 8 px per cell
        boxes = wall_boxes(layout)
        assert len(boxes) == sum(map(sum, layout))
        for _, centre, dims in boxes:
            u, v = centre[0] / BOARD_SIDE * 64, (1 - centre[1] / BOARD_SIDE) * 64
            assert tuple(env.background[int(v), int(u)]) == WALL_COLOUR
            assert np.allclose(dims, np.array([1, 1, WALL_HEIGHT]) * BOARD_SIDE / 8)
        xy = np.array([[-2.3, 1.7], [0.6, -3.1]])
        on_image = [env.to_pixels(*q) for q in xy]
        drawn = maze_to_scene(layout, xy)
        assert np.allclose(np.stack([drawn[:, 0] / BOARD_SIDE * 64, (1 - drawn[:, 1] / BOARD_SIDE) * 64], 1), on_image)


def test_planned_ball_path_is_the_maze_envs_own_path():
    """The planned ball path is the episode's physics (its layout and shift: ``oracle.simulator``) driving the
    actions: the same positions as stepping the episode's env (walls included), not the unshifted ball's."""
    p = maze_problems(EvalConfig(checkpoint="m.pt", env="pointmaze", mass_scale=0.2, episodes=3, seeds=(100,)),
                      indices=[1])[0]
    p.env.reset(options={"state": p.goal.start_state})
    actions = np.clip(np.random.default_rng(0).normal(0, 0.8, (40, 2)), -1.5, 1.5)
    path = np.array([p.env.get_state()[:2]] + [p.env.step(a)[4]["state"][:2] for a in actions])
    assert sum(p.env.simulate(a) for a in actions) > 0  # the ball does run into walls on such a path
    assert np.array_equal(planned_agent_path(simulator(p), p.goal.start_state, actions), path)
    unshifted = planned_agent_path(PointMazeEnv(maze=p.env.layout), p.goal.start_state, actions)
    assert np.abs(unshifted - path).max() > 0.1


def test_app_plays_pointmaze_through_the_harness(app):
    """Choosing PointMaze shows its controls at the showcase setting (medium maze, damping 50, GD, tuning
    seed 100, episode 14: evaluate's episode), draws the maze, and runs the shipped model's episode through
    the harness: ball paths with a planned path that starts where the step started, no imagination panel
    (no decoder ships for it), an export."""
    app.wait_idle(30)
    c, d = app.controls, app.display
    try:
        c.env_in.value = "PointMaze"
        assert [h.visible for h in (c.maze_in, c.mass_in, c.damping_in, c.shape_in, c.shift_in, c.level_in)] == \
            [True] * 3 + [False] * 3
        assert c.maze_in.options == ("medium",)  # what the shipped medium-maze model plays
        spec = app.spec_from_controls()
        assert (spec.maze, spec.mass_scale, spec.damping_scale, spec.planner, spec.seed, spec.index) == \
            ("medium", EvalConfig().mass_scale, 50.0, "gd", 100, 14)
        assert d.maze.visible and not d.board.visible and d.maze.n_walls == sum(map(sum, MEDIUM_MAZE))
        ref = maze_problems(EvalConfig(checkpoint="m.pt", env="pointmaze", damping_scale=50.0, seeds=(100,)))[14]
        got = app.problem(spec)
        assert np.array_equal(got.goal.start_state, ref.goal.start_state)
        assert np.array_equal(got.goal.goal_state, ref.goal.goal_state) and got.env.damping_scale == 50.0
        spec.fast, spec.max_steps = True, 2
        stream = app.run_blocking(spec, timeout=120)
        assert stream.n_steps == 2 and not d.imag_img.visible and len(d.maze.markers) == 2
        for a in (FROZEN, ADAPTIVE):
            t = stream.tracks[a]
            assert t.states().shape == (3, 4) and app.drawings[a].n_points("agent_path") == 3
            for k, step in enumerate(t.steps):
                assert np.array_equal(step.planned_xy[0], t.states()[k][:2])
                # its first chunk is the executed one (MuJoCo's contact solver warm-starts from the last step:
                # equal up to its tolerance, far below a pixel)
                assert np.allclose(step.planned_xy[5], step.state[:2], atol=1e-6)
            drawn = app.drawings[a].lines["planned_path"].points
            assert np.allclose(drawn, polyline_segments(maze_to_scene(MEDIUM_MAZE, t.steps[-1].planned_xy, 0.06)))
        out = json.loads((app.export() / "episode.json").read_text())
        assert out["config"]["damping_scale"] == 50.0 and len(out["agents"][FROZEN]["steps"][0]["state"]) == 4
        mpc = out["config"]["mpc"]  # the medium maze's planning objective, which the loop planned with
        assert (mpc["cost_mode"], mpc["alpha"]) == PLANNING_OBJECTIVES["medium"]
        refusals = [(dict(env="PointMaze", maze="heldout"), "maze (what pointmaze.pt plays) must be one of medium"),
                    (dict(env="PointMaze", shape="L"), "shape='L' has no effect with environment PointMaze"),
                    (dict(env="PointMaze", damping_scale=101), "damping scale (damping_scale) must be a number in "
                                                               "[0, 100]"),
                    (dict(env="PointMaze", mass_scale="heavy"), "mass scale (mass_scale) must be a number in "
                                                                "[0.1, 10]"),
                    (dict(mass_scale=0.2), "mass_scale=0.2 has no effect with environment PushObj")]
        for fields_, words in refusals:
            with pytest.raises(ValueError) as e:
                app.request_run(RunSpec(**fields_))
            assert words in str(e.value) and not app.running
    finally:
        c.env_in.value = "PushObj"
    start = RunSpec.default("PushObj")  # PushObj's start again (its showcase episode)
    assert (c.planner_in.value, c.seed_in.value, c.shift_in.value) == (start.planner, start.seed, start.shift)
    assert d.board.visible and not d.maze.visible and app.stream is None


def test_a_diverse_layouts_checkpoint_starts_on_pointmaze_and_plays_the_heldout_layouts(tmp_path, tiny_world):
    import viewer

    ds, model = tiny_world(tmp_path, trajectories=10, steps=20, env="pointmaze", maze="diverse")
    ckpt = tmp_path / "diverse.pt"
    save_checkpoint(ckpt, model, dataset={"path": str(tmp_path / "data"), **ds.meta["env_config"]})
    with pytest.raises(ValueError, match="--data is for PushT / PushObj"):
        viewer.launch(checkpoint=ckpt, data=str(tmp_path / "data"), port=free_port(), verbose=False)
    app = viewer.launch(checkpoint=ckpt, port=free_port(), export_dir=tmp_path / "exports", verbose=False)
    try:
        c = app.controls
        assert c.env_in.value == "PointMaze" and c.env_in.options == ("PointMaze", "PushObj")
        assert c.maze_in.options == ("heldout",)
        spec = app.spec_from_controls()  # no showcase for the held-out layouts: the library's defaults
        assert (spec.maze, spec.damping_scale, spec.planner, spec.seed) == ("heldout", 1.0, RunSpec().planner, 0)
        spec.index, spec.max_steps, spec.cem = 3, 1, SMALL_CEM
        stream = app.run_blocking(spec, timeout=60)
        layout = diverse_layouts()[1][3]  # episode 3 of a seed is on held-out layout 3 (balanced in turn)
        assert stream.n_steps == 1 and app.display.maze.layout == layout
        assert app.display.maze.n_walls == sum(map(sum, layout))
        with pytest.raises(ValueError, match=r"maze \(what diverse.pt plays\) must be one of heldout"):
            app.request_run(RunSpec(env="PointMaze"))
    finally:
        app.stop()


# ------------------------------------------------------------------------------ real browser
PLOT_TITLES = ("latent prediction error", "cumulative success")
DRAWN_JS = """(hexes) => {
  // per uPlot chart (by title): pixels of its canvas within a small colour distance of a series stroke
  // (the legend is HTML outside the canvas, so its markers do not count), the drawn x range and points
  const cols = hexes.map(h => [1, 3, 5].map(i => parseInt(h.slice(i, i + 2), 16)));
  const out = {};
  for (const {chart} of Object.values(window.__viserTestpoints?.uplots || {})) {
    const cv = chart.root.querySelector("canvas"), title = chart.root.querySelector(".u-title");
    if (!cv || !cv.width || !cv.height || !title) continue;  // a chart still being laid out
    const d = cv.getContext("2d").getImageData(0, 0, cv.width, cv.height).data;
    let n = 0;
    for (let i = 0; i < d.length; i += 4)
      if (d[i + 3] > 200 && cols.some(c => Math.abs(d[i] - c[0]) + Math.abs(d[i + 1] - c[1]) + Math.abs(d[i + 2] - c[2]) < 60)) n++;
    out[title.textContent] = {pixels: n, points: chart.data[0].length, xmax: chart.scales.x.max};
  }
  return out;
}"""


def drawn_plots(page) -> dict:
    """{plot title prefix: {pixels, points, xmax}} as the page draws it."""
    got = page.evaluate(DRAWN_JS, list(HEX.values()))
    return {t: next(v for k, v in got.items() if k.startswith(t)) for t in PLOT_TITLES if any(k.startswith(t) for k in got)}


def wait_drawn(page, n: int, timeout: float = 30, min_pixels: int = 100) -> dict:
    """Wait until both plots in the page hold ``n`` MPC steps and have drawn more than ``min_pixels``
    series pixels (uPlot redraws on the next animation frame, later than the data arrives on a busy
    machine); returns what they draw."""
    box: dict = {}

    def ready():
        box.update(drawn_plots(page))
        return len(box) == 2 and all(v["points"] >= n and v["pixels"] > min_pixels for v in box.values())
    wait_for(ready, timeout, f"both plots in the page to hold {n} MPC steps and draw them", poll=0.1)
    return box


@pytest.mark.skipif(not os.path.exists(CHROMIUM), reason=f"{CHROMIUM} is missing (apt-get install -y chromium)")
def test_browser_run_plot_stop_and_two_tabs(app, tmp_path):
    from PIL import Image
    from playwright.sync_api import sync_playwright

    def distance(i: int) -> float:
        g = app.problem(RunSpec(index=i)).goal
        return float(np.linalg.norm((g.goal_state - g.start_state)[:4]))

    app.wait_idle(10)
    hard = max(range(20), key=distance)  # a far goal: not solved by chance within a few steps
    c = app.controls
    c.fast_in.value, c.steps_in.value, c.mode_in.value, c.index_in.value = True, 500, "side by side", hard
    c.seed_in.value, c.planner_in.value = float(RunSpec().seed), RunSpec().planner  # the episode measured above
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            page = browser.new_page(viewport={"width": 1200, "height": 800})
            page.goto(app.url)
            page.get_by_text("max MPC steps").first.wait_for(timeout=30_000)  # the GUI came over the websocket
            for label in ("adaptation preset", "lr scale (log10)", "gradient steps", "buffer", "episode seed"):
                assert page.get_by_text(label, exact=True).count() >= 1, label
            wait_for(lambda: len(app.server.get_clients()) == 1, 10, "one client")
            # a bad value typed in the page is refused in the page, naming the control and its range
            c.shift_in.value = "blur"
            level = page.locator(".mantine-Flex-root", has=page.get_by_text("shift level", exact=True)).locator("input")
            level.fill("1e9")
            level.press("Enter")
            wait_for(lambda: c.level_in.value == "1e9", 10, "the typed level to reach the server")
            page.get_by_role("button", name="Run").click()
            page.get_by_text(f"shift level for blur must be {SHIFT_LEVELS['blur']}").first.wait_for(timeout=10_000)
            assert not app.running
            c.shift_in.value = "none"  # (clears the level)
            previous = app.stream
            page.get_by_role("button", name="Run").click()
            wait_for(lambda: app.stream is not previous and min(len(t.steps) for t in app.stream.tracks.values()) >= 2,
                     60, "two MPC steps of both agents after the click")
            # the plots DRAW their series while the episode runs, and grow with it
            first = wait_drawn(page, 2)
            for title, v in first.items():
                assert v["pixels"] > 100, f"{title}: no series drawn ({v})"
            for a in (FROZEN, ADAPTIVE):
                assert len(app.stream.tracks[a].agent_xy()) >= 3 and app.drawings[a].n_points("agent_path") >= 3
            page.get_by_role("button", name="Run").click()  # refused while running
            page.get_by_text("already running").first.wait_for(timeout=10_000)
            # a second tab connects mid-episode, draws the plots so far, then closes: the episode goes on
            page2 = browser.new_page(viewport={"width": 800, "height": 600})
            page2.goto(app.url)
            page2.get_by_text("max MPC steps").first.wait_for(timeout=30_000)
            wait_for(lambda: len(app.server.get_clients()) == 2, 10, "two clients")
            assert all(v["pixels"] > 100 for v in wait_drawn(page2, 2).values())
            n = app.stream.n_steps
            page2.close()
            wait_for(lambda: app.stream.n_steps > n + 1, 30, "more steps after the tab closed")
            assert app.running and app.last_error is None
            later = wait_drawn(page, first[PLOT_TITLES[0]]["points"] + 2)
            for title, v in later.items():
                assert v["pixels"] > 100 and v["xmax"] > first[title]["xmax"], (title, first[title], v)
            shot = tmp_path / "viewer.png"
            page.screenshot(path=str(shot))
            pixels = np.asarray(Image.open(shot).convert("L"), dtype=np.float64)
            assert pixels.std() > 10, "the screenshot looks blank"
            page.get_by_role("button", name="Stop").click()
            wait_for(lambda: not app.running, 10, "the episode to stop")
            assert app.stream.stopped and app.stream.n_steps < 500
            page.get_by_text("stopped").first.wait_for(timeout=10_000)
            final = wait_drawn(page, app.stream.n_steps)
            assert all(v["pixels"] > 100 and v["xmax"] == app.stream.n_steps for v in final.values()), final
        finally:
            browser.close()


SCENE_JS = """() => {
  // the page's scene tree: wall boxes of the maze it shows, whether maze and board are visible, the paths
  const s = window.__viserSceneTree?.getState() || {}, vis = k => !!(s[k] && s[k].effectiveVisibility);
  const walls = Object.keys(s).filter(k => k.startsWith("/maze/walls/") && vis(k)).length;
  return {walls, board: vis("/board/floor"), paths: Object.keys(s).filter(k => k.startsWith("/agents/") && vis(k))};
}"""


@pytest.mark.skipif(not os.path.exists(CHROMIUM), reason=f"{CHROMIUM} is missing (apt-get install -y chromium)")
def test_browser_pointmaze_shows_walls_ball_paths_and_plots(app):
    """PointMaze in the page: its controls instead of PushObj's, the medium maze's walls in the page's scene
    (the PushObj board hidden), and a side-by-side episode of the shipped model whose ball paths and both
    plots draw."""
    from playwright.sync_api import sync_playwright

    app.wait_idle(30)
    c = app.controls
    c.env_in.value = "PointMaze"  # what choosing it in the dropdown does (the same callback)
    c.fast_in.value, c.steps_in.value, c.mode_in.value = True, 3, "side by side"
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
            try:
                page = browser.new_page(viewport={"width": 1200, "height": 800})
                page.goto(app.url)
                page.get_by_text("max MPC steps").first.wait_for(timeout=30_000)
                for label in ("maze", "mass scale", "damping scale"):
                    assert page.get_by_text(label, exact=True).count() >= 1, label
                assert page.get_by_text("shape", exact=True).count() == 0  # hidden controls are not drawn
                box: dict = {}
                wait_for(lambda: box.update(page.evaluate(SCENE_JS)) or box["walls"] == sum(map(sum, MEDIUM_MAZE)),
                         30, "the medium maze's walls in the page's scene")
                assert not box["board"], "the PushObj board shows under the maze"
                previous = app.stream
                page.get_by_role("button", name="Run").click()
                def two_steps() -> bool:
                    return app.stream is not previous and min(len(t.steps) for t in app.stream.tracks.values()) >= 2
                wait_for(two_steps, 60, "two MPC steps of both balls after the click")
                assert all(v["pixels"] > 100 for v in wait_drawn(page, 2).values())
                wanted = {f"/agents/{a}/{part}" for a in (FROZEN, ADAPTIVE)
                          for part in ("ball", "agent_path", "planned_path")}
                wait_for(lambda: wanted <= set(page.evaluate(SCENE_JS)["paths"]), 30, "both balls and their paths")
                assert app.wait_idle(60) and app.last_error is None and app.stream.n_steps == 3
                final = wait_drawn(page, 3)
                assert all(v["pixels"] > 100 and v["xmax"] == 3 for v in final.values()), final
            finally:
                browser.close()
    finally:
        c.env_in.value = "PushObj"

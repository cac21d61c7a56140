"""Live viewer: the streaming adapter (no browser), the app's worker/controls, and a real-browser check.

The browser test drives Debian's chromium through Playwright (``/usr/bin/chromium``; `.ci/run`
installs it; never ``playwright install``) and is skipped when that binary is missing.
"""
import json
import math
import os
import socket
import time

import numpy as np
import pytest
import torch

from adajepa_mini.adaptation import AdaptConfig, Adapter
from adajepa_mini.checkpoint import save_checkpoint
from adajepa_mini.data import sample_goals
from adajepa_mini.decoder import save_decoder
from adajepa_mini.envs import SHAPES, PushObjEnv
from adajepa_mini.model import Decoder
from adajepa_mini.mpc import EpisodeRecord, MPCConfig, Problem, StepEvent, StepRecord, run_episodes
from adajepa_mini.planning import CEMConfig, GDConfig, PlanResult
from viewer.scene import SCALE, block_parts, to_scene, yaw_wxyz
from viewer.stream import ADAPTIVE, FROZEN, EpisodeStream, planned_agent_path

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
def test_planned_agent_path_replays_the_env_pusher():
    env = PushObjEnv("T")
    env.reset(seed=0, options={"state": np.array([100.0, 120.0, 300.0, 300.0, 0.3, 5.0, -3.0])})
    start = env.get_state()
    actions = np.random.default_rng(0).uniform(-1, 1, (10, 2))
    path = [start[:2]]
    for a in actions:
        env.step(a)
        path.append(env.get_state()[:2])
    assert np.allclose(planned_agent_path(start, actions), np.array(path), atol=1e-6)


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

    stream = EpisodeStream([FROZEN, ADAPTIVE], max_steps, model=model, decode=decode)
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
        # the planned pusher path starts where the step started and passes through the executed position
        for k, s in enumerate(t.steps):
            assert np.allclose(s.planned_xy[0], t.states()[k][:2])
            assert np.allclose(s.planned_xy[5], s.state[:2], atol=1e-6)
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


# ------------------------------------------------------------------------------ the app (no browser)
@pytest.fixture(scope="module")
def app(setup):
    import viewer

    _, _, _, ckpt, _ = setup
    a = viewer.launch(checkpoint=ckpt, port=free_port(), export_dir=setup[0] / "exports", verbose=False)
    yield a
    a.stop()


def test_app_runs_stops_refuses_and_exports(app):
    from viewer.app import BusyError, RunSpec

    assert app.server.get_host() == "127.0.0.1" and app.decoder is not None
    spec = RunSpec(mode="side by side", max_steps=2, cem=SMALL_CEM)
    stream = app.run_blocking(spec, timeout=60)
    assert stream.finished and not stream.stopped and stream.n_steps >= 1 and not app.running
    assert len(app.err_plot.data[0]) == stream.n_steps and len(app.err_plot.data) == 3
    out = app.export()
    assert (out / "episode.gif").stat().st_size > 0
    assert json.loads((out / "episode.json").read_text())["config"]["mode"] == "side by side"
    # a long run: a second Run is refused; Stop ends it within one MPC step
    app.request_run(RunSpec(mode="adaptive", max_steps=500, cem=SMALL_CEM))
    with pytest.raises(BusyError):
        app.request_run(RunSpec(mode="frozen", max_steps=2, cem=SMALL_CEM))
    wait_for(lambda: app.stream is not None and app.stream.n_steps >= 2, 30, "two MPC steps")
    app.pause(True)  # Pause holds the worker between MPC steps, Resume lets it go on
    time.sleep(0.5)
    n = app.stream.n_steps
    time.sleep(0.5)
    assert app.stream.n_steps == n and app.running and app.pause_button.label == "Resume"
    app.pause(False)
    wait_for(lambda: app.stream.n_steps > n, 30, "a step after Resume")
    app.stop_episode()
    assert app.wait_idle(5) and app.stream.stopped and app.stream.n_steps < 500 and app.last_error is None
    # a failing episode (no L-shaped trajectories in this dataset) is reported, and the worker lives on
    with pytest.raises(RuntimeError, match="no trajectories with shape 'L'"):
        app.run_blocking(RunSpec(shape="L", max_steps=2, cem=SMALL_CEM), timeout=30)
    assert "no trajectories" in app.last_notice and not app.running
    assert app.run_blocking(RunSpec(mode="frozen", max_steps=1, cem=SMALL_CEM), timeout=30).n_steps == 1


def test_bad_control_values_are_refused_with_a_notice(app):
    app.level_in.value = "strong"
    with pytest.raises(ValueError, match="shift level"):
        app.spec_from_controls()
    app.level_in.value = ""
    app.buffer_in.value = "lifo3"
    app._guard(app._on_run)(None)  # what a click does: a notice, no exception, no episode
    assert "Refused" in app.last_notice and "buffer" in app.last_notice and not app.running
    app.buffer_in.value = "recent5"
    app.index_in.value = -3
    with pytest.raises(ValueError, match="index"):
        app.spec_from_controls()
    app.index_in.value = 0
    app.steps_in.value = 0
    with pytest.raises(ValueError, match="max_steps"):
        app.spec_from_controls()
    app.steps_in.value = 20
    assert app.spec_from_controls().max_steps == 20
    app.gate_in.value = 0.2
    assert app.spec_from_controls().adapt.gate == 0.2
    app.gate_in.value = -1.0
    with pytest.raises(ValueError, match="gate must be"):
        app.spec_from_controls()
    app.gate_in.value = 0.05


def test_default_checkpoint_missing_is_a_clear_error(monkeypatch, tmp_path):
    import viewer.app as va

    monkeypatch.setattr(va, "DEFAULT_CHECKPOINT", tmp_path / "missing.pt")
    with pytest.raises(FileNotFoundError, match="--checkpoint"):
        va.launch()


# ------------------------------------------------------------------------------ real browser
@pytest.mark.skipif(not os.path.exists(CHROMIUM), reason=f"{CHROMIUM} is missing (apt-get install -y chromium)")
def test_browser_run_plot_stop_and_two_tabs(app, tmp_path):
    from PIL import Image
    from playwright.sync_api import sync_playwright

    from viewer.app import RunSpec

    def distance(i: int) -> float:
        g = app.problem(RunSpec(index=i)).goal
        return float(np.linalg.norm((g.goal_state - g.start_state)[:4]))

    app.wait_idle(10)
    hard = max(range(20), key=distance)  # a far goal: not solved by chance within a few steps
    app.fast_in.value, app.steps_in.value, app.mode_in.value, app.index_in.value = True, 500, "side by side", hard
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            page = browser.new_page(viewport={"width": 1200, "height": 800})
            page.goto(app.url)
            page.get_by_text("max MPC steps").first.wait_for(timeout=30_000)  # the GUI came over the websocket
            for label in ("adaptation preset", "lr scale (log10)", "gradient steps", "buffer", "episode seed"):
                assert page.get_by_text(label, exact=True).count() >= 1, label
            wait_for(lambda: len(app.server.get_clients()) == 1, 10, "one client")
            previous = app.stream
            page.get_by_role("button", name="Run").click()
            wait_for(lambda: app.stream is not previous and min(len(t.steps) for t in app.stream.tracks.values()) >= 2,
                     60, "two MPC steps of both agents after the click")
            time.sleep(0.2)  # the worker draws right after recording a step
            assert app.running and len(app.err_plot.data[0]) >= 2 and len(app.err_plot.data) == 3
            for a in (FROZEN, ADAPTIVE):
                assert len(app.stream.tracks[a].agent_xy()) >= 3 and app.drawings[a].n_points("agent_path") >= 3
            page.get_by_role("button", name="Run").click()  # refused while running
            page.get_by_text("already running").first.wait_for(timeout=10_000)
            # a second tab connects mid-episode, then closes: the episode goes on
            page2 = browser.new_page(viewport={"width": 800, "height": 600})
            page2.goto(app.url)
            page2.get_by_text("max MPC steps").first.wait_for(timeout=30_000)
            wait_for(lambda: len(app.server.get_clients()) == 2, 10, "two clients")
            n = app.stream.n_steps
            page2.close()
            wait_for(lambda: app.stream.n_steps > n, 30, "a step after the tab closed")
            assert app.running and app.last_error is None
            time.sleep(0.5)
            shot = tmp_path / "viewer.png"
            page.screenshot(path=str(shot))
            pixels = np.asarray(Image.open(shot).convert("L"), dtype=np.float64)
            assert pixels.std() > 10, "the screenshot looks blank"
            page.get_by_role("button", name="Stop").click()
            wait_for(lambda: not app.running, 10, "the episode to stop")
            assert app.stream.stopped and app.stream.n_steps < 500
            page.get_by_text("stopped").first.wait_for(timeout=10_000)
        finally:
            browser.close()

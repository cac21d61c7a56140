"""Streaming overhead of the live viewer: one episode's wall time with and without drawing / a browser.

Usage: python benchmarks/viewer_overhead.py [--checkpoint CKPT] [--steps 10] [--repeats 3] [--mode frozen]
       [--fast] [--no-browser]
Conditions (same checkpoint, episode and planner): ``harness`` drains ``mpc.run_episodes`` with no
viewer; ``viewer_no_draw`` runs the episode through the viewer's worker but skips every scene/plot
update; ``viewer_no_client`` draws every step with no tab open; ``viewer_one_client`` draws with one
headless chromium tab connected (Debian's /usr/bin/chromium via Playwright; software WebGL competes
for the same CPU cores); ``viewer_one_client_scene_at_end`` is the same with "live 3D scene" off
(images, plots and status stream, the 3D scene is drawn at the end). Also reports the median time
of one per-step draw call on the server.
"""
from __future__ import annotations

import argparse
import os
import socket
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from adajepa_mini.mpc import run_episodes  # noqa: E402
from adajepa_mini.settings import set_threads  # noqa: E402
from common import median_time, report  # noqa: E402
from viewer.app import DEFAULT_CHECKPOINT, RunSpec, launch  # noqa: E402

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
                 "--disable-sync", "--no-first-run"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def main() -> None:
    set_threads()  # $ADAJEPA_THREADS or 1, as the CLI sets it
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", default=str(DEFAULT_CHECKPOINT))
    p.add_argument("--steps", type=int, default=10, help="MPC steps per episode (a far goal, rarely solved early)")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--mode", default="frozen", choices=("frozen", "adaptive", "side by side"))
    p.add_argument("--fast", action="store_true", help="fast planning (CEM 64 x 5) instead of the standard sizes")
    p.add_argument("--index", type=int, default=0, help="episode index (seed 0)")
    p.add_argument("--no-browser", action="store_true")
    args = p.parse_args()

    app = launch(checkpoint=args.checkpoint, port=free_port(), verbose=False)
    spec = RunSpec(mode=args.mode, max_steps=args.steps, fast=args.fast, index=args.index)
    draw_s: list[float] = []  # seconds of each per-step draw call of the current run
    draw = app._draw

    def timed_draw(*a, **kw):
        t = time.perf_counter()
        draw(*a, **kw)
        draw_s.append(time.perf_counter() - t)

    app._draw = timed_draw

    def harness() -> None:
        prob = app.problem(spec)
        for _ in run_episodes(app.bundle(spec).model, [prob], spec.mpc()):
            pass

    def viewer_run(streaming: bool, live3d: bool = True):
        def run() -> None:
            app.streaming, app.view.live3d_in.value = streaming, live3d
            app.run_blocking(spec, timeout=600)
        return run

    res: dict = {"checkpoint": args.checkpoint, "spec": spec.to_dict(), "decoder": app.bundle(spec).decoder is not None,
                 "repeats": args.repeats, "cpu_count": os.cpu_count(), "load_avg_1min_start": os.getloadavg()[0]}
    conditions = {"harness": harness, "viewer_no_draw": viewer_run(False), "viewer_no_client": viewer_run(True)}
    pw = browser = page = None
    if not args.no_browser and os.path.exists(CHROMIUM):
        from playwright.sync_api import sync_playwright

        pw = sync_playwright().start()
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        page = browser.new_page(viewport={"width": 1280, "height": 800})
        conditions["viewer_one_client"] = viewer_run(True)
        conditions["viewer_one_client_scene_at_end"] = viewer_run(True, live3d=False)
    samples: dict[str, list[float]] = {k: [] for k in conditions}
    draws: dict[str, list[float]] = {k: [] for k in conditions}
    harness()  # warm-up
    # rounds interleave the conditions, so that load drift on a shared machine hits them alike
    for _ in range(args.repeats):
        for name, fn in conditions.items():
            if page is not None:  # the tab is connected only for its own condition (about:blank otherwise)
                client = name.startswith("viewer_one_client")
                page.goto(app.url if client else "about:blank")
                if client:
                    page.get_by_text("max MPC steps").first.wait_for(timeout=60_000)
                    time.sleep(1.0)
            draw_s.clear()
            samples[name].append(median_time(fn, repeats=1, warmup=0))
            if name != "viewer_no_draw":  # (it draws once, at the end)
                draws[name] += draw_s
    if browser is not None:
        browser.close()
        pw.stop()
    app.stop()
    res["load_avg_1min_end"] = os.getloadavg()[0]
    res["mpc_steps"] = app.stream.n_steps if app.stream else None
    res["episode_s_median"] = {k: round(statistics.median(v), 3) for k, v in samples.items()}
    res["episode_s_all"] = {k: [round(x, 3) for x in v] for k, v in samples.items()}
    res["draw_ms_median"] = {k: round(1000 * statistics.median(v), 2) for k, v in draws.items() if v}
    base = statistics.median(samples["harness"])
    res["overhead_pct_vs_harness"] = {k: round(100 * (statistics.median(v) / base - 1), 1)
                                      for k, v in samples.items() if k != "harness"}
    steps = res["mpc_steps"] or args.steps
    res["draw_pct_of_step"] = {k: round(100 * v / (1000 * base / steps), 2) for k, v in res["draw_ms_median"].items()}
    report("viewer_overhead", res)


if __name__ == "__main__":
    main()

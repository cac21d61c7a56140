"""``python -m viewer [--env pushobj|pointmaze] [--checkpoint CKPT] [--port 8080] [--host 127.0.0.1] [--data DIR]
[--export-dir DIR]``.

Every argument is checked before the server starts: a bad one prints one ``error:`` line and exits 2.
"""
from __future__ import annotations

import argparse
import sys
import threading

from adajepa_mini.settings import set_threads

from .address import DEFAULT_HOST, DEFAULT_PORT, check_port
from .app import DEFAULT_EXPORT_DIR, launch
from .bundle import DEFAULT_CHECKPOINTS, DEFAULT_ENV


def _port(text: str) -> int:
    try:
        return check_port(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m viewer", description="Live browser viewer for adajepa-mini episodes.")
    ap.add_argument("--env", choices=tuple(DEFAULT_CHECKPOINTS), default=None,
                    help=f"the environment selected first (default: the checkpoint's, else {DEFAULT_ENV}); the "
                         "other one stays in the page's environment choice")
    ap.add_argument("--checkpoint", default=None,
                    help="world-model checkpoint of either environment (default: the shipped "
                         + ", ".join(f"{p.name} for {k}" for k, p in DEFAULT_CHECKPOINTS.items()) + ")")
    ap.add_argument("--port", type=_port, default=DEFAULT_PORT,
                    help="port 0..65535 (a busy one moves to the next free port; 0: any free port)")
    ap.add_argument("--host", default=DEFAULT_HOST,
                    help="address to bind (0.0.0.0 exposes the viewer to the network)")
    ap.add_argument("--data", default=None, help="dataset or states split to draw PushObj goals from "
                                                 "(default: the checkpoint's dataset or the split shipped beside it)")
    ap.add_argument("--decoder", default=None, help="decoder for the imagination panel (default: one beside the checkpoint)")
    ap.add_argument("--export-dir", default=DEFAULT_EXPORT_DIR, help="where Export writes GIF + JSON")
    ap.add_argument("--device", default="cpu", help="torch device the world models plan on: cpu, cuda or cuda:N")
    args = ap.parse_args(argv)
    set_threads()  # $ADAJEPA_THREADS or 1, as the CLI
    try:
        app = launch(checkpoint=args.checkpoint, port=args.port, host=args.host, data=args.data,
                     decoder=args.decoder, export_dir=args.export_dir, verbose=False, env=args.env,
                     device=args.device)
    except (OSError, ValueError) as e:  # every check raises one of these, naming the bad argument
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"viewer running at {app.url} (Ctrl-C to stop)", flush=True)
    try:
        threading.Event().wait()
    except KeyboardInterrupt:
        pass
    finally:
        app.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())

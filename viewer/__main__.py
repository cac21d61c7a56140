"""``python -m viewer [--checkpoint CKPT] [--port 8080] [--host 127.0.0.1] [--data DIR] [--export-dir DIR]``."""
from __future__ import annotations

import argparse
import sys
import threading

from adajepa_mini.settings import set_threads

from .app import DEFAULT_CHECKPOINT, DEFAULT_EXPORT_DIR, launch


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m viewer", description="Live browser viewer for adajepa-mini episodes.")
    ap.add_argument("--checkpoint", default=None,
                    help=f"world-model checkpoint (default: {DEFAULT_CHECKPOINT}, if it exists)")
    ap.add_argument("--port", type=int, default=8080, help="port (a busy one moves to the next free port)")
    ap.add_argument("--host", default="127.0.0.1", help="address to bind (0.0.0.0 exposes the viewer to the network)")
    ap.add_argument("--data", default=None, help="dataset or states split to draw goals from "
                                                 "(default: the checkpoint's dataset or the split shipped beside it)")
    ap.add_argument("--decoder", default=None, help="decoder for the imagination panel (default: one beside the checkpoint)")
    ap.add_argument("--export-dir", default=DEFAULT_EXPORT_DIR, help="where Export writes GIF + JSON")
    args = ap.parse_args(argv)
    set_threads()  # $ADAJEPA_THREADS or 1, as the CLI
    try:
        app = launch(checkpoint=args.checkpoint, port=args.port, host=args.host, data=args.data,
                     decoder=args.decoder, export_dir=args.export_dir, verbose=False)
    except (FileNotFoundError, ValueError) as e:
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

"""The manifest of the shipped checkpoints: ``adajepa_mini/checkpoints/MANIFEST.json``.

Only the bundles that the README, the notebooks and the viewer load ship in git and in the wheel; each file
is listed with its sha256, its size, the recipe command that reproduces it and who loads it. The other
recipe outputs the results were made with (``on_demand``) are not committed: ``recipe NAME --ship`` writes
them where the shipped ones lie, and their entry keeps the sha256 of the file the committed results used.

``python -m adajepa_mini.manifest`` rewrites the manifest from the files present (after a ``recipe --ship``).
"""
from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path
from typing import Any

from .shipped import shipped_dir

MANIFEST = "MANIFEST.json"
SHIPPED = {"pusht": "the viewer (default PushObj / PushT bundle), notebooks 04, 05, 06, 08, 09",
           "pushobj": "notebook 06 (shapes), the experiments' PushObj settings",
           "pointmaze": "the viewer (--env pointmaze, the README's main job), notebook 07",
           "pointmaze_diverse": "notebook 07 (unseen layouts)"}
"""shipped name -> who loads it"""
ON_DEMAND = {"pointmaze_rope": ("b3794fcedc4d19fb4035bbe3ee6b2b7b28fd27d9e5a2a16b01ced90170afb81c", 8349207,
                                "results/pointmaze_rope/, results/cem_quality_speed/")}
"""recipe name -> (sha256 and bytes of the model the committed results used, which results)"""


def sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def build_manifest(folder: str | Path | None = None) -> dict[str, Any]:
    """The manifest of the checkpoint folder (default: the package's)."""
    folder = Path(folder) if folder is not None else shipped_dir()
    files = []
    for name, loaded_by in SHIPPED.items():
        for p in sorted(folder.glob(f"{name}[._]*")):
            if p.stem == name or p.name.startswith((f"{name}_decoder.", f"{name}_test.")):
                files.append({"file": p.name, "sha256": sha256(p), "bytes": p.stat().st_size,
                              "recipe": f"python -m adajepa_mini recipe {name} --ship", "loaded_by": loaded_by})
    on_demand = [{"file": f"{name}.pt", "sha256": digest, "bytes": size, "record": f"{name}.json",
                  "recipe": f"python -m adajepa_mini recipe {name} --ship", "used_by": used}
                 for name, (digest, size, used) in ON_DEMAND.items()]
    return {"about": "shipped checkpoints (in git and the wheel) and the ones made on demand by their recipe",
            "shipped": files, "on_demand": on_demand}


def main(argv: list[str] | None = None) -> int:
    out = shipped_dir() / MANIFEST
    out.write_text(json.dumps(build_manifest(), indent=1) + "\n")
    print(f"wrote {out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""A sweep directory's records on disk: what marks a directory as a sweep's, a finished cell's record
(``cells/<id>.json``, or ``archive/<id>.json.gz`` loose or packed in ``archive.json.xz``), the slim archive
copy (:func:`slim_result`), and the finished cells of other sweep directories that a grid may reuse.
Used by :mod:`adajepa_mini.sweep` (which re-exports the public names); imports no project module above
:mod:`adajepa_mini.packs` and :mod:`adajepa_mini.storage`.
"""
from __future__ import annotations

import gzip
import json
from pathlib import Path
from typing import Any

from .packs import packed_record, packed_records
from .storage import atomic_write_bytes, check_writable_output, round_floats

SUMMARY_FORMAT = "adajepa_mini.sweep"
ARCHIVE_DIGITS, ARCHIVE_DROP = 4, ("state",)
"""an archived result: floats to 4 significant digits, without the per-step simulator states (bulky traces)"""


def is_sweep_dir(path: Path) -> bool:
    """Empty, or a sweep's: it has ``cells/``, or the ``summary.json`` a sweep writes (a fresh checkout of a
    committed results folder, whose cells are not committed)."""
    if not any(path.iterdir()) or (path / "cells").is_dir():
        return True
    try:
        return json.loads((path / "summary.json").read_text()).get("format") == SUMMARY_FORMAT
    except (OSError, ValueError, AttributeError):
        return False


def read_record(path: Path) -> dict | None:
    """A cell file's record (``cells/<id>.json`` or ``archive/<id>.json.gz``), or None when it cannot be read
    (then the cell runs again). An archive record that is not loose is read from ``archive.json.xz``
    (:mod:`adajepa_mini.packs`)."""
    if path.suffix == ".gz" and not path.exists():
        record = packed_record(path)
        return record if isinstance(record, dict) and "result" in record else None
    try:
        data = path.read_bytes()
        record = json.loads(gzip.decompress(data) if path.suffix == ".gz" else data)
    except (OSError, ValueError, EOFError):
        return None
    return record if isinstance(record, dict) and "result" in record else None


def slim_result(result: Any) -> Any:
    """What the archive keeps of a result: every float to ``ARCHIVE_DIGITS`` significant digits, every dict
    key in ``ARCHIVE_DROP`` (per-step simulator states) left out; success flags, counts and step numbers exact."""
    if isinstance(result, dict):
        return {k: slim_result(v) for k, v in result.items() if k not in ARCHIVE_DROP}
    if isinstance(result, list):
        return [slim_result(v) for v in result]
    return round_floats(result, ARCHIVE_DIGITS)


def write_archive(path: Path, record: dict) -> None:  # sorted keys, mtime 0: the same record, the same bytes
    data = json.dumps({**record, "result": slim_result(record["result"]), "archived": True}, sort_keys=True)
    atomic_write_bytes(path, gzip.compress(data.encode(), mtime=0))


def reusable_records(dirs: list[str | Path]) -> dict[str, tuple[Path, dict]]:
    """fn and spec (canonical JSON) -> (file, record) of every finished cell in the sweep directories ``dirs``
    (``cells/`` first, then ``archive/``; the first one found wins); a directory that does not exist is a
    ValueError, one without either gives none."""
    found: dict[str, tuple[Path, dict]] = {}
    for d in check_reuse(dirs):
        for path in [*sorted((Path(d) / "cells").glob("*.json")), *sorted((Path(d) / "archive").glob("*.json.gz"))]:
            record = None if path.name.endswith(".error.json") else read_record(path)
            if record is not None and isinstance(record.get("fn"), str):
                found.setdefault(json.dumps([record["fn"], record.get("spec")], sort_keys=True), (path, record))
        for cid, record in sorted(packed_records(d).items()):  # then the archive pack, after the loose files
            if isinstance(record, dict) and "result" in record and isinstance(record.get("fn"), str):
                found.setdefault(json.dumps([record["fn"], record.get("spec")], sort_keys=True),
                                 (Path(d) / "archive" / f"{cid}.json.gz", record))
    return found


def check_reuse(dirs: list[str | Path] | None) -> list[Path]:
    """The ``reuse`` sweep directories as Paths; a ValueError for one that is not a directory (checked before
    anything is written, so a refused run leaves nothing behind)."""
    for d in dirs or []:
        if not Path(d).is_dir():
            raise ValueError(f"reuse: {str(d)!r} is not a directory (give sweep directories such as results/NAME)")
    return [Path(d) for d in dirs or []]


def open_sweep_dir(out_dir: str | Path) -> Path:
    """``out_dir`` with its ``cells/`` created, after refusing a path that is neither empty nor a sweep's."""
    out = check_writable_output(out_dir, "directory", overwrite=True, is_ours=is_sweep_dir, what="sweep directory",
                                option="out_dir")
    (out / "cells").mkdir(parents=True, exist_ok=True)
    return out

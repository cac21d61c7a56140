"""Packs: one xz-compressed JSON file per results folder in place of hundreds of small gzip files.

Two kinds, each read where its loose files would be (a loose file, when there is one, wins):

- ``NAME/episodes.json.xz`` (:data:`EPISODES_PACK`): ``{sidecar file name: {method label: [episode record,
  ...]}}``, the ``*.episodes.json.gz`` sidecars of the result summaries in ``NAME/``
  (:func:`adajepa_mini.result_files.read_episodes` falls back to it);
- ``NAME/archive.json.xz`` (:data:`ARCHIVE_PACK`): ``{cell id: record}``, a sweep's ``archive/<id>.json.gz``
  records (:mod:`adajepa_mini.sweep` restores and reuses cells from it as from ``archive/``). A packed record
  keeps its id, fn, spec, wall time and result, but of each episode's per-MPC-step trace only what an
  experiment's summary, table and figures read (:data:`LEAN_STEP`: planning and adaptation ms); rerun a
  cell (drop it from the pack) for its whole trace.

Pack a folder with ``python -m adajepa_mini.packs episodes|archive DIR ...``: the loose files are merged
into the folder's pack (a loose file replaces the packed entry of its name) and then removed. The bytes
depend only on the records (sorted keys, xz preset 9 extreme), so repacking the same records changes
nothing.
"""
from __future__ import annotations

import argparse
import functools
import gzip
import json
import lzma
from pathlib import Path
from typing import Any

from .storage import atomic_write_bytes

EPISODES_PACK = "episodes.json.xz"
ARCHIVE_PACK = "archive.json.xz"
EPISODES_SUFFIX, ARCHIVE_SUFFIX = ".episodes.json.gz", ".json.gz"
LEAN_STEP, LEAN_ADAPT = ("plan_ms",), ("adapt_ms",)
"""what a packed cell record keeps of each MPC step (and of its ``adapt`` record): what
:func:`adajepa_mini.experiments.latency` reads; success, MPC steps and every per-episode field stay whole"""


@functools.lru_cache(maxsize=8)
def _load_cached(path: str, mtime_ns: int, size: int) -> dict:
    return json.loads(lzma.decompress(Path(path).read_bytes()))


def read_pack(path: str | Path) -> dict[str, Any]:
    """The entries of the pack at ``path`` ({} when there is none or it cannot be read); cached while the
    file is unchanged."""
    path = Path(path)
    try:
        st = path.stat()
        pack = _load_cached(str(path.resolve()), st.st_mtime_ns, st.st_size)
    except (OSError, ValueError, EOFError, lzma.LZMAError):
        return {}
    return pack if isinstance(pack, dict) else {}


def write_pack(path: str | Path, entries: dict[str, Any]) -> int:
    """Write ``entries`` as the pack at ``path`` (atomically, the same entries giving the same bytes); its size."""
    data = json.dumps(entries, sort_keys=True, separators=(",", ":")).encode()
    packed = lzma.compress(data, preset=9 | lzma.PRESET_EXTREME)
    atomic_write_bytes(path, packed)
    return len(packed)


def packed_episodes(sidecar: str | Path) -> dict[str, list] | None:
    """The episode records of the (missing) sidecar ``NAME/X.episodes.json.gz`` from ``NAME/episodes.json.xz``,
    or None when the pack does not hold them."""
    sidecar = Path(sidecar)
    found = read_pack(sidecar.with_name(EPISODES_PACK)).get(sidecar.name)
    return found if isinstance(found, dict) else None


def packed_record(archive_file: str | Path) -> dict | None:
    """The record of the (missing) ``DIR/archive/<id>.json.gz`` from ``DIR/archive.json.xz``, or None."""
    archive_file = Path(archive_file)
    if archive_file.parent.name != "archive" or not archive_file.name.endswith(ARCHIVE_SUFFIX):
        return None
    found = packed_records(archive_file.parent.parent).get(archive_file.name[:-len(ARCHIVE_SUFFIX)])
    return found if isinstance(found, dict) else None


def packed_records(sweep_dir: str | Path) -> dict[str, dict]:
    """{cell id: record} of the archive pack of the sweep directory ``sweep_dir`` ({} without one)."""
    return read_pack(Path(sweep_dir) / ARCHIVE_PACK)


def is_archived(archive_file: str | Path) -> bool:
    """Whether ``DIR/archive/<id>.json.gz`` exists, loose or in ``DIR/archive.json.xz``."""
    return Path(archive_file).exists() or packed_record(archive_file) is not None


def lean_result(result: Any) -> Any:
    """A cell result with each episode's ``steps`` cut to :data:`LEAN_STEP` (and ``adapt`` to :data:`LEAN_ADAPT`)."""
    if not isinstance(result, dict) or not isinstance(result.get("episodes"), list):
        return result

    def step(s: dict) -> dict:
        out = {k: s[k] for k in LEAN_STEP if k in s}
        if isinstance(s.get("adapt"), dict):
            out["adapt"] = {k: s["adapt"][k] for k in LEAN_ADAPT if k in s["adapt"]}
        return out
    episodes = [{**e, "steps": [step(s) for s in e["steps"]]} if isinstance(e, dict) and "steps" in e else e
                for e in result["episodes"]]
    return {**result, "episodes": episodes}


def _gz_json(path: Path) -> Any:
    return json.loads(gzip.decompress(path.read_bytes()))


def pack_episodes(folder: str | Path, remove: bool = True) -> tuple[int, int]:
    """Merge the ``*.episodes.json.gz`` sidecars of ``folder`` into its episodes pack (then remove them
    unless not ``remove``); returns (sidecars in the pack, pack bytes)."""
    folder = Path(folder)
    loose = sorted(folder.glob("*" + EPISODES_SUFFIX))
    entries = {**read_pack(folder / EPISODES_PACK), **{p.name: _gz_json(p) for p in loose}}
    size = write_pack(folder / EPISODES_PACK, entries)
    for p in loose if remove else ():
        p.unlink()
    return len(entries), size


def pack_archive(folder: str | Path, remove: bool = True) -> tuple[int, int]:
    """Merge the ``archive/<id>.json.gz`` records of the sweep directory ``folder`` into its archive pack,
    each cut by :func:`lean_result` (then remove them and the empty ``archive/`` unless not ``remove``);
    returns (records in the pack, pack bytes)."""
    folder = Path(folder)
    loose = sorted((folder / "archive").glob("*" + ARCHIVE_SUFFIX))
    entries = dict(packed_records(folder))
    for p in loose:
        record = _gz_json(p)
        entries[p.name[:-len(ARCHIVE_SUFFIX)]] = {**record, "result": lean_result(record.get("result"))}
    size = write_pack(folder / ARCHIVE_PACK, entries)
    if remove:
        for p in loose:
            p.unlink()
        if (folder / "archive").is_dir() and not any((folder / "archive").iterdir()):
            (folder / "archive").rmdir()
    return len(entries), size


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m adajepa_mini.packs", description=__doc__.split("\n\n")[0])
    p.add_argument("what", choices=("episodes", "archive"), help="the episode sidecars of result folders, or "
                   "the archive/ of sweep directories")
    p.add_argument("folders", nargs="+", help="results folders, e.g. results/pointmaze or results/data-scale")
    p.add_argument("--keep", action="store_true", help="keep the loose files after packing")
    args = p.parse_args(argv)
    for folder in args.folders:
        n, size = (pack_episodes if args.what == "episodes" else pack_archive)(folder, remove=not args.keep)
        name = EPISODES_PACK if args.what == "episodes" else ARCHIVE_PACK
        print(f"{Path(folder) / name}: {n} entries, {size / 1e6:.2f} MB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

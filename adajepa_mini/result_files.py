"""Result files on disk: a small summary JSON plus a gzip sidecar of per-episode records.

An ``evaluate`` or ``compare`` result is a summary (rates, intervals, paired counts, curves, config,
command) and per-episode records. Committed results keep them apart:

- ``NAME.json``: the summary: every key of the result except the per-episode lists, plus
  ``"episodes_file": "NAME.episodes.json.gz"``;
- ``NAME.episodes.json.gz``: ``{method label: [episode record, ...]}`` (gzip level 9, no timestamp, so
  the same records give the same bytes); each record keeps seed, index, shape, start and goal state,
  success, MPC steps, the distances and the ``path`` of true states after each MPC step, without the rest
  of the per-MPC-step trace (``steps``: plans, latent errors, adaptation losses).

Per-step traces are not kept: rerun the result's command (:func:`rerun_command`) to get them; episodes
are deterministic, so the records and summary come back the same (timings aside). A file in the older
single-JSON layout (everything in one file) reads the same way, and :func:`slim` turns it into the
summary + sidecar layout.
"""
from __future__ import annotations

import gzip
import json
from pathlib import Path
from typing import Any

from .packs import packed_episodes
from .storage import (OutputExistsError, atomic_write_bytes, atomic_write_json, check_writable_output, is_project_png,
                      round_floats)

RESULT_FORMAT = "adajepa_mini.result"
"""the ``format`` field of every result summary (how a result is recognised as ours)"""
EPISODES_SUFFIX = ".episodes.json.gz"
DIGITS = 6
"""significant digits of the floats in result files"""


def episodes_path(path: str | Path) -> Path:
    """The sidecar of per-episode records beside the summary ``path`` (``NAME.episodes.json.gz``)."""
    path = Path(path)
    return path.with_name(path.stem + EPISODES_SUFFIX)


def is_compare(result: dict) -> bool:
    """A ``compare`` result (frozen and adapted methods) rather than one ``evaluate`` run."""
    return "methods" in result


def episode_record(episode: dict) -> dict:
    """One episode's record without its per-MPC-step trace, but with its ``path``: the true state after
    each executed MPC step (what the trajectory figures draw; a record that has it already keeps it)."""
    record = {k: v for k, v in episode.items() if k != "steps"}
    if "steps" in episode:
        record["path"] = [step["state"] for step in episode["steps"]]
    return record


def split_result(result: dict) -> tuple[dict, dict[str, list] | None]:
    """(summary, {method label: episode records} or None when the result holds no episodes)."""
    if is_compare(result):
        summary = {k: v for k, v in result.items() if k != "results"}
        runs = result.get("results")
        episodes = {name: r["episodes"] for name, r in runs.items()} if runs else None
    else:
        summary = {k: v for k, v in result.items() if k != "episodes"}
        episodes = {result["label"]: result["episodes"]} if isinstance(result.get("episodes"), list) else None
    if episodes is not None:
        episodes = {name: [episode_record(e) for e in eps] for name, eps in episodes.items()}
    return summary, episodes


class ResultFileError(ValueError):
    """A file given as a result that is missing, unreadable or not an ``evaluate`` / ``compare`` result."""


def result_kind(whole: Any) -> str | None:
    """``"compare"`` or ``"evaluate"``: the command that made this parsed result summary; None for anything
    else. A summary carries ``format`` :data:`RESULT_FORMAT`; one written before the field (no ``format``) is
    recognised by what both commands always wrote: a ``config`` with the planner and the seeds, and the
    ``methods`` of a compare or the ``label`` and ``success_rate`` of an evaluation."""
    if not isinstance(whole, dict) or whole.get("format", RESULT_FORMAT) != RESULT_FORMAT:
        return None
    config = whole.get("config")
    if not isinstance(config, dict) or not {"planner", "seeds"} <= set(config):
        return None
    if isinstance(whole.get("methods"), dict):
        return "compare"
    if isinstance(whole.get("label"), str) and "success_rate" in whole:
        return "evaluate"
    return None


def load_summary(path: str | Path) -> dict:
    """The parsed result at ``path`` (summary, or old single-file layout); a :class:`ResultFileError` naming the
    file when it is missing, not UTF-8 JSON, or not a result of ``evaluate`` / ``compare``."""
    path = Path(path)
    if not path.is_file():
        raise ResultFileError(f"result {path} " + ("is a directory" if path.is_dir() else "does not exist")
                              + "; give the .json summary that evaluate or compare wrote")
    try:
        whole = json.loads(path.read_bytes().decode("utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as e:
        raise ResultFileError(f"result {path} is not a JSON text file ({type(e).__name__}: {e}); give the .json "
                              "summary that evaluate or compare wrote") from e
    if result_kind(whole) is None:
        raise ResultFileError(f"result {path} is not an evaluate or compare result (no format {RESULT_FORMAT!r}, and "
                              "not a 'config' with 'planner' and 'seeds' plus 'methods', or 'label' and "
                              "'success_rate'); give the .json summary that evaluate or compare wrote")
    return whole


def is_result_file(path: str | Path) -> bool:
    """A result summary (or old single-file result) that ``evaluate`` or ``compare`` wrote."""
    try:
        load_summary(path)
    except ResultFileError:
        return False
    return True


def is_episodes_file(path: str | Path) -> bool:
    """An episode-record sidecar (gzip JSON object) that ``write_result`` wrote."""
    try:
        return isinstance(json.loads(gzip.decompress(Path(path).read_bytes())), dict)
    except (OSError, EOFError, UnicodeDecodeError, ValueError):
        return False


def is_result_png(path: str | Path) -> bool:
    """A result's plot: a PNG adajepa-mini wrote (:func:`~adajepa_mini.storage.is_project_png`), or one from
    before that mark (made by matplotlib) beside a result summary of ours."""
    path = Path(path)
    return is_project_png(path) or (is_project_png(path, legacy=True) and is_result_file(path.with_suffix(".json")))


COMPANIONS = {".png": is_result_png,
              ".md": lambda p: Path(p).read_text(errors="replace").startswith("| method |")}
"""files written beside a result (its plot; a compare's table) and how each is recognised as ours"""


def check_result_output(path: str | Path, companions: tuple[str, ...] = (), option: str = "out",
                        kind: str | None = None, overwrite: bool = False) -> Path:
    """Refuse, before any episode runs, a result ``path`` that cannot be written or that would replace
    something adajepa-mini did not write there, or a result another command made; returns it as a Path.

    Results are regenerated often (every committed result records the command that remakes it), so an
    existing result summary of the same command (``kind``: ``"evaluate"`` or ``"compare"``; default: compare
    when ``companions`` holds its ``.md`` table), its episode sidecar and its ``companions`` (suffixes of
    :data:`COMPANIONS`) are replaced, atomically, without asking; a result of the other command only with
    ``overwrite``; any other file at those paths, a directory, a path under a plain file or in a read-only
    place is refused (:func:`~adajepa_mini.storage.check_writable_output`).
    """
    kind = kind or ("compare" if ".md" in companions else "evaluate")
    path = check_writable_output(path, "file", True, is_ours=is_result_file, what="result summary", option=option)
    if path.exists() and not overwrite:
        made_by = result_kind(load_summary(path))
        if made_by != kind:
            raise OutputExistsError(f"{option} {path} is a result of {made_by}, not {kind}; {kind} replaces only its "
                                    "own results: pass overwrite=True (CLI: --overwrite) to replace it, or choose "
                                    "another path")
    check_writable_output(episodes_path(path), "file", True, is_ours=is_episodes_file, what="episode-record file",
                          option=option)
    for suffix in companions:
        check_writable_output(path.with_suffix(suffix), "file", True, is_ours=COMPANIONS[suffix],
                              what=f"result {suffix} file", option=option)
    return path


def write_result(path: str | Path, result: dict) -> None:
    """Write ``result`` as summary ``path`` + episode sidecar beside it (each atomically; sidecar first)."""
    path = Path(path)
    summary, episodes = split_result(result)
    summary = {"format": RESULT_FORMAT, **summary}
    if episodes is not None:
        data = json.dumps(round_floats(episodes, DIGITS), separators=(",", ":")).encode()
        atomic_write_bytes(episodes_path(path), gzip.compress(data, compresslevel=9, mtime=0))
        summary["episodes_file"] = episodes_path(path).name
    atomic_write_json(path, summary, digits=DIGITS, indent=1)


def read_episodes(path: str | Path) -> dict[str, list]:
    """{method label: episode records} of the result ``path`` (from its sidecar, or from an old-layout file)."""
    path = Path(path)
    whole = load_summary(path)
    _, episodes = split_result(whole)
    if episodes is not None:
        return episodes
    side = path.with_name(whole["episodes_file"]) if "episodes_file" in whole else episodes_path(path)
    if not side.is_file():
        packed = packed_episodes(side)  # the folder's episodes.json.xz, when the sidecar is packed there
        if packed is not None:
            return packed
        raise FileNotFoundError(f"{path} has no episode records ({side.name} is missing); regenerate them with "
                                f"`{rerun_command(whole, path)}`")
    return json.loads(gzip.decompress(side.read_bytes()))


def read_result(path: str | Path, episodes: bool = False, kind: str | None = None) -> dict[str, Any]:
    """The result at ``path``: its summary, or with ``episodes`` the layout ``evaluate`` / ``compare``
    return (``results[method]["episodes"]`` for a compare, ``episodes`` for one run), per-step traces aside.
    ``kind`` (``"compare"``, ``"evaluate"``): refuse a result of the other command (:class:`ResultFileError`)."""
    path = Path(path)
    whole = load_summary(path)
    if kind is not None and result_kind(whole) != kind:
        raise ResultFileError(f"result {path} is a result of {result_kind(whole)}; this needs a {kind} result")
    summary, _ = split_result(whole)
    if not episodes:
        return summary
    eps = read_episodes(path)
    if is_compare(summary):
        return {**summary, "results": {name: {**m, "episodes": eps[name]} for name, m in summary["methods"].items()}}
    return {**summary, "episodes": eps[summary["label"]]}


def command_of(config: dict) -> str:
    """The ``evaluate`` command that makes a result of this config (its ``--out`` aside)."""
    parts = ["python -m adajepa_mini evaluate"]
    for key in ("checkpoint", "data", "env", "shape", "shift", "shift_level", "shift_at", "planner", "episodes",
                "max_steps"):
        if config.get(key) is not None and (key != "shift_at" or config[key]):  # shift_at 0: the default
            parts.append(f"--{key.replace('_', '-')} {config[key]}")
    parts.append("--seeds " + ",".join(str(s) for s in config["seeds"]))
    adapt = config.get("adapt") or {}
    if adapt.get("preset", "frozen") != "frozen":
        parts.append(f"--adapt {adapt['preset']}")
    return " ".join(parts)


def rerun_command(summary: dict, path: str | Path) -> str:
    """The command that made the result at ``path``: a compare records its own, an evaluate run's is
    rebuilt from its config. Rerunning it writes the full result, per-step traces included."""
    return summary.get("command") or f"{command_of(summary['config'])} --out {path}"


def slim(path: str | Path) -> tuple[int, int]:
    """Rewrite an old single-file result as summary + episode sidecar; returns (bytes before, after).
    A file already in the summary layout is left as it is."""
    path = Path(path)
    result = load_summary(path)
    before = path.stat().st_size
    if split_result(result)[1] is not None:
        write_result(path, result)
    after = path.stat().st_size + (episodes_path(path).stat().st_size if episodes_path(path).exists() else 0)
    return before, after

"""Safe outputs: atomic file and directory writes, so an interrupted run never leaves a half-written file
that later loads as valid and nothing already on disk is lost before its replacement is complete; a
check that refuses an unusable or foreign output path before any work; and clean-up of the partial
outputs of killed runs.

Partial outputs are hidden siblings named ``.{name}.adajepa_mini-partial.{host}.{pid}.{random}`` (and
``.{name}.adajepa_mini-old.{host}.{pid}.{random}`` for the old copy during a directory swap), so they
are recognisably ours and tell whether their writer is still alive. Stale ones (this host, dead PID) in
the output's directory are removed on the next write or check there; a stale old copy whose target is
missing (a swap killed between its two renames) is put back instead.
"""
from __future__ import annotations

import contextlib
import json
import math
import os
import re
import shutil
import socket
import tempfile
from pathlib import Path
from typing import Any, Callable, Iterator

PARTIAL_TAG = "adajepa_mini-partial"
OLD_TAG = "adajepa_mini-old"
OUTPUT_KINDS = ("file", "directory")


class OutputPathError(ValueError):
    """An output path that cannot or must not be written (raised before any work)."""


class OutputExistsError(OutputPathError, FileExistsError):
    """An output that exists while overwriting was not asked for."""


def _umask() -> int:
    """The process umask (read by setting and restoring it)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _host() -> str:
    return re.sub(r"[^A-Za-z0-9-]", "_", socket.gethostname()) or "host"


def _partial_prefix(path: Path, tag: str = PARTIAL_TAG) -> str:
    return f".{path.name}.{tag}.{_host()}.{os.getpid()}."


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError):  # alive under another user / not a PID we can judge
        return True
    return True


def stale_partials(directory: str | Path) -> list[tuple[Path, str, str]]:
    """``(entry, target name, tag)`` for each partial output in ``directory`` whose writer (on this host) is dead."""
    directory, host, out = Path(directory), _host(), []
    try:
        entries = list(os.scandir(directory))
    except OSError:
        return out
    for e in entries:
        for tag in (PARTIAL_TAG, OLD_TAG):
            i = e.name.rfind(f".{tag}.")
            if not e.name.startswith(".") or i < 1:
                continue
            parts = e.name[i + len(tag) + 2:].split(".")
            if len(parts) == 3 and parts[0] == host and parts[1].isdigit() and not _pid_alive(int(parts[1])):
                out.append((Path(e.path), e.name[1:i], tag))
    return out


def clean_stale_partials(directory: str | Path) -> list[Path]:
    """Remove the stale partial outputs in ``directory`` (see the module docstring); returns what was removed
    or restored. Errors are ignored: clean-up never stops a run."""
    done = []
    for entry, target, tag in stale_partials(directory):
        with contextlib.suppress(OSError):
            if tag == OLD_TAG and not os.path.lexists(entry.parent / target):
                os.replace(entry, entry.parent / target)   # the swap died midway: the old copy goes back
            elif entry.is_dir() and not entry.is_symlink():
                shutil.rmtree(entry)
            else:
                entry.unlink()
            done.append(entry)
    return done


def check_writable_output(path: str | Path, kind: str, overwrite: bool = False, *,
                          is_ours: Callable[[Path], bool] | None = None, what: str | None = None,
                          option: str = "out") -> Path:
    """Refuse, before any work, an output ``path`` that cannot or must not be written; returns it as a Path.

    Args:
        path: the output to be written.
        kind: ``"file"`` or ``"directory"``: what will be written there.
        overwrite: whether an existing output may be replaced (the caller's ``--overwrite``).
        is_ours: recognises an output this project wrote (e.g. :func:`adajepa_mini.data.is_dataset_dir`,
            or ``lambda p: torch_file_format(p) == "adajepa_mini.decoder"``); without it nothing existing
            is ever replaced.
        what: the noun for messages (``"dataset"``, ``"checkpoint"``); default ``kind``.
        option: the option that named the path, for messages (``"out"``, ``"--out"``).

    Raises :class:`OutputPathError` (a ValueError; the CLI prints it and exits 2) when the path is empty,
    lies under a plain file, its nearest existing parent directory cannot be written (tested by creating
    and removing a probe file, so it holds for root and read-only mounts too), it exists as the wrong
    kind or as a symbolic link, or it exists with ``overwrite`` but is not recognised by ``is_ours``;
    :class:`OutputExistsError` (also a FileExistsError) when it exists without ``overwrite``.
    Also removes the stale partial outputs of killed runs beside it (:func:`clean_stale_partials`).
    """
    if kind not in OUTPUT_KINDS:
        raise ValueError(f"kind must be one of {', '.join(OUTPUT_KINDS)}, got {kind!r}")
    what = what or kind
    if not str(path).strip():
        raise OutputPathError(f"{option} must be a path to a {what}, got {str(path)!r}")
    p = Path(path)
    parent = p.absolute().parent
    while not os.path.lexists(parent):
        parent = parent.parent
    if not parent.is_dir():
        raise OutputPathError(f"{option} {p}: {parent} is a file, not a directory, so nothing can be written under it")
    try:
        fd, probe = tempfile.mkstemp(dir=parent, prefix=f".adajepa_mini-probe.{os.getpid()}.")
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise OutputPathError(f"{option} {p}: cannot write in {parent} ({e.strerror or e}); "
                              "choose a writable location") from e
    if os.path.lexists(p):
        if p.is_symlink():
            raise OutputPathError(f"{option} {p} is a symbolic link; give the real path of the {what}")
        if kind == "file" and p.is_dir():
            raise OutputPathError(f"{option} {p} is a directory; give the path of a {what} file")
        if kind == "directory" and not p.is_dir():
            raise OutputPathError(f"{option} {p} is a file, not a {what} directory")
        if not overwrite:
            raise OutputExistsError(f"{option} {p} already exists; pass overwrite=True (CLI: --overwrite) "
                                    "to replace it")
        if is_ours is None or not is_ours(p):
            raise OutputPathError(f"{option} {p} exists but was not written by adajepa-mini (not recognised as "
                                  f"a {what}); refusing to replace it even with overwrite: move it away or "
                                  "choose another path")
    if p.absolute().parent.is_dir():
        clean_stale_partials(p.absolute().parent)
    return p


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` via a partial file in the same directory and ``os.replace``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    clean_stale_partials(path.parent)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=_partial_prefix(path))
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600 files; give the usual permissions
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def round_floats(obj: Any, digits: int = 6) -> Any:
    """A copy of a JSON-like object with every float rounded to ``digits`` significant digits."""
    if isinstance(obj, float):
        return float(f"{obj:.{digits}g}") if math.isfinite(obj) else obj
    if isinstance(obj, dict):
        return {k: round_floats(v, digits) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [round_floats(v, digits) for v in obj]
    return obj


def atomic_write_json(path: str | Path, obj: Any, digits: int | None = None, indent: int = 2) -> None:
    """Write ``obj`` as JSON, atomically (``digits``: round floats to that many significant digits)."""
    obj = round_floats(obj, digits) if digits else obj
    atomic_write_bytes(path, (json.dumps(obj, indent=indent, sort_keys=False) + "\n").encode())


@contextlib.contextmanager
def atomic_directory(out: str | Path, overwrite: bool = False, *, is_ours: Callable[[Path], bool] | None = None,
                     what: str = "directory", option: str = "out") -> Iterator[Path]:
    """Yield a partial directory that replaces ``out`` only if the block finishes without error.

    ``out`` is checked first (:func:`check_writable_output`: an existing one needs ``overwrite`` and
    ``is_ours``) and again before the swap; the old directory is removed only after the new one is in
    place, and is put back if the swap fails (or, if the process is killed between the two renames, by
    the next run's clean-up).
    """
    out = check_writable_output(out, "directory", overwrite, is_ours=is_ours, what=what, option=option)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=out.parent, prefix=_partial_prefix(out)))
    old = None
    try:
        yield tmp
        if os.path.lexists(out):  # it may have appeared while we worked
            check_writable_output(out, "directory", overwrite, is_ours=is_ours, what=what, option=option)
            old = Path(tempfile.mkdtemp(dir=out.parent, prefix=_partial_prefix(out, OLD_TAG)))
            os.rmdir(old)
            os.replace(out, old)
        os.chmod(tmp, 0o777 & ~_umask())  # mkdtemp makes 0700 directories
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        if old is not None and not os.path.lexists(out):
            os.replace(old, out)
        raise
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def atomic_write_figure(fig: Any, path: str | Path, dpi: int = 110) -> None:
    """Save a matplotlib figure as PNG, atomically (tight layout)."""
    import io

    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, metadata={"Software": PNG_SOFTWARE})
    atomic_write_bytes(path, buf.getvalue())


PNG_SOFTWARE = "adajepa-mini (matplotlib)"
"""the ``Software`` text of every PNG this project writes (:func:`atomic_write_figure`): how a figure is
recognised as ours before it is replaced"""


def is_project_png(path: str | Path, legacy: bool = False) -> bool:
    """A PNG whose ``Software`` text is :data:`PNG_SOFTWARE`; with ``legacy``, also one that matplotlib wrote
    (the project's figures before the mark, and any other matplotlib figure: callers add context)."""
    path = Path(path)
    try:
        with path.open("rb") as f:
            if f.read(8) != b"\x89PNG\r\n\x1a\n":
                return False
        from PIL import Image

        with Image.open(path) as im:
            software = str(im.info.get("Software", ""))
    except (OSError, ValueError, SyntaxError):
        return False
    return software == PNG_SOFTWARE or (legacy and software.startswith("Matplotlib"))

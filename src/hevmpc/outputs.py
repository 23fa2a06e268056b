"""Result folders that appear complete or not at all (SPEC: exit codes and errors).

Work is written into a hidden temporary folder beside ``--out`` and renamed into place only when
it succeeded. An existing ``--out`` is refused unless ``force`` is given, in which case it is
replaced whole, never mixed with new files. Missing parents of ``--out`` are created (and
removed again when the work fails).

Temporary folders get the mode of any new folder (0777 less the umask; ``tempfile.mkdtemp``'s
0700 would become the result's). Their names hold the host and process id, so that one left by a
process that was killed outright (``kill -9``) is recognised and removed by the next run.
"""

from __future__ import annotations

import os
import secrets
import shutil
import socket
from collections.abc import Iterator
from contextlib import contextmanager, suppress
from pathlib import Path

from hevmpc.errors import InputError
from hevmpc.interrupts import signals_deferred

TMP_INFIX = ".tmp-"
OLD_INFIX = ".old-"


def check_output_dir(out: str | Path, *, force: bool) -> Path:
    """Refuse an existing output folder, or one that cannot be made, before any work starts
    (an existing folder is accepted with ``force``)."""
    out = Path(out)
    if out.exists() and not force:
        raise InputError(f"{out}: output folder exists (use --force to replace it)")
    if out.exists() and not out.is_dir():
        raise InputError(f"{out}: exists and is not a folder")
    missing_parents(out)
    return out


def check_output_file(out: str | Path, *, force: bool) -> Path:
    """``check_output_dir`` for a single file."""
    out = Path(out)
    if out.is_dir():
        raise InputError(f"{out}: is a folder (give the file to write)")
    if out.exists() and not force:
        raise InputError(f"{out}: exists (use --force to replace it)")
    missing_parents(out)
    return out


def missing_parents(path: str | Path) -> list[Path]:
    """The folders above ``path`` that do not exist yet, outermost first; an ``InputError`` if
    one of them is a file."""
    path = Path(path)
    missing = []
    for parent in Path(os.path.abspath(path)).parents:
        if parent.is_dir():
            break
        if parent.exists():
            raise InputError(f"{path}: {parent} exists and is not a folder")
        missing.append(parent)
    return missing[::-1]


def make_parents(path: str | Path) -> list[Path]:
    """Create the missing folders above ``path``; the ones created, outermost first."""
    missing = missing_parents(path)
    for folder in missing:
        try:
            folder.mkdir(exist_ok=True)
        except OSError as exc:
            raise InputError(f"{path}: cannot create {folder} ({exc.strerror})") from None
    return missing


def remove_empty(folders: list[Path]) -> None:
    """Remove the folders that ``make_parents`` created, innermost first, if still empty."""
    for folder in reversed(folders):
        with suppress(OSError):
            folder.rmdir()


def temporary_dir(parent: Path, prefix: str) -> Path:
    """A new, empty folder ``parent/prefix<host>-<pid>-<random>`` with the umask's mode."""
    tag = f"{socket.gethostname()}-{os.getpid()}"
    while True:
        folder = parent / f"{prefix}{tag}-{secrets.token_hex(4)}"
        try:
            folder.mkdir()
        except FileExistsError:
            continue
        return folder


def remove_stale(parent: Path, prefix: str) -> None:
    """Remove the folders of ``temporary_dir(parent, prefix)`` whose process has ended on this
    host: what a killed run left behind. Folders of running processes are left alone."""
    host = socket.gethostname()
    if not parent.is_dir():
        return
    for folder in [f for f in parent.iterdir() if f.name.startswith(prefix)]:
        owner, _, pid = folder.name[len(prefix) :].rpartition("-")[0].rpartition("-")
        if owner == host and pid.isdigit() and not _alive(int(pid)):
            shutil.rmtree(folder, ignore_errors=True)


def _alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


@contextmanager
def atomic_output_dir(out: str | Path, *, force: bool = False) -> Iterator[Path]:
    """Yield a temporary folder; on success it becomes ``out``, on any error (an interrupt
    included) it is removed, with the parents this created."""
    out = check_output_dir(out, force=force)
    created = make_parents(out)
    parent = out.resolve().parent
    remove_stale(parent, f".{out.name}{TMP_INFIX}")
    tmp = temporary_dir(parent, f".{out.name}{TMP_INFIX}")
    try:
        yield tmp
        replace_dir(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        remove_empty(created)
        raise


def replace_dir(new: Path, target: Path) -> None:
    """Move the folder ``new`` to ``target``, replacing what is there whole; an interrupt never
    leaves the old one moved away and the new one not yet in place."""
    parent = target.parent
    prefix = f".{target.name}{OLD_INFIX}"
    remove_stale(parent, prefix)
    trash = None
    with signals_deferred():
        if target.exists():
            trash = temporary_dir(parent, prefix)
            target.rename(trash / target.name)
        new.rename(target)
    if trash is not None:
        shutil.rmtree(trash, ignore_errors=True)


def write_text_atomic(path: str | Path, text: str) -> Path:
    """Write a file whole or not at all: into a temporary file beside it, then renamed; missing
    parents are created (and removed again on failure)."""
    path = Path(path)
    if path.is_dir():
        raise InputError(f"{path}: is a folder (give the file to write)")
    created = make_parents(path)
    tmp = path.with_name(f".{path.name}{TMP_INFIX}{socket.gethostname()}-{os.getpid()}")
    try:
        tmp.write_text(text)
        tmp.replace(path)
    except BaseException as exc:
        tmp.unlink(missing_ok=True)
        remove_empty(created)
        if isinstance(exc, OSError):
            raise InputError(f"{path}: cannot write ({exc.strerror})") from None
        raise
    return path

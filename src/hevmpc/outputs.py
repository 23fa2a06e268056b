"""Result folders that appear complete or not at all (SPEC: exit codes and errors).

Work is written into a hidden temporary folder beside ``--out`` and renamed into place only when
it succeeded. An existing ``--out`` is refused unless ``force`` is given, in which case it is
replaced whole, never mixed with new files.
"""

from __future__ import annotations

import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from hevmpc.errors import InputError


def check_output_dir(out: str | Path, *, force: bool) -> Path:
    """Refuse an existing output folder before any work starts (unless ``force``)."""
    out = Path(out)
    if out.exists() and not force:
        raise InputError(f"{out}: output folder exists (use --force to replace it)")
    if out.exists() and not out.is_dir():
        raise InputError(f"{out}: exists and is not a folder")
    return out


@contextmanager
def atomic_output_dir(out: str | Path, *, force: bool = False) -> Iterator[Path]:
    """Yield a temporary folder; on success it becomes ``out``, on any error it is removed."""
    out = check_output_dir(out, force=force)
    parent = out.resolve().parent
    if not parent.exists():
        raise InputError(f"{out}: parent folder {parent} does not exist")
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=parent))
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if out.exists():
        trash = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=parent))
        out.rename(trash / out.name)
        tmp.rename(out)
        shutil.rmtree(trash, ignore_errors=True)
    else:
        tmp.rename(out)

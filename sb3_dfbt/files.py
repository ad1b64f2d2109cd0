"""Atomic file writes and the clean-up of what killed writers leave behind.

Every temporary name carries the writing process's id (``.<name>.<pid>.<random>``), so a
later writer can tell the leftovers of a dead process (removed) from the files another
live process is still writing (left alone).
"""

from __future__ import annotations

import hashlib
import os
import re
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

_KIND = re.compile(r"\.(tmp|running)(\.[^.]+)?$")


def pid_alive(pid: int) -> bool:
    """Whether process ``pid`` exists on this machine (signal 0 probes without signalling)."""
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # it exists, under another user
        return True
    return True


def temp_path(path: Path, kind: str = "tmp") -> Path:
    """A fresh hidden sibling of ``path`` for this process (``kind`` is ``tmp`` or ``running``)."""
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.{os.getpid()}.", suffix=f".{kind}{path.suffix}", dir=path.parent)
    os.close(fd)
    return Path(tmp)


def remove_stale_temporaries(path: Path) -> list[Path]:
    """Delete the temporary siblings of ``path`` left by processes that no longer run; returns them."""
    removed: list[Path] = []
    if not path.parent.is_dir():
        return removed
    # ".<name>.<pid>.<random>.tmp[.sfx]", and the temporaries of those (".<that>.<pid>.<random>.tmp[.sfx]")
    owner = re.compile(rf"^\.+{re.escape(path.name)}\.(?P<pid>\d+)\.")
    for other in path.parent.glob(f".*{path.name}.*"):
        match = owner.match(other.name)
        if match and _KIND.search(other.name) and not pid_alive(int(match["pid"])):
            if other.is_dir():
                shutil.rmtree(other, ignore_errors=True)
            else:
                other.unlink(missing_ok=True)
            removed.append(other)
    return removed


def replace_atomic(tmp: Path, path: Path) -> Path:
    """Flush ``tmp`` to disk and rename it over ``path`` (one step: readers see old or new, never half)."""
    with open(tmp, "rb+") as f:
        os.fsync(f.fileno())
    os.replace(tmp, path)
    return path


@contextmanager
def atomic_write(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary sibling of ``path`` to write; it replaces ``path`` in one rename when the block ends.

    If the block raises, the temporary file is removed and ``path`` is left as it was; the
    leftovers of a killed writer are removed by the next one (``remove_stale_temporaries``).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(path)
    tmp = temp_path(path)
    try:
        yield tmp
        replace_atomic(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> Path:
    with atomic_write(path) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def write_text_atomic(path: str | os.PathLike, text: str) -> Path:
    return write_bytes_atomic(path, text.encode())


def save_figure_atomic(fig: Any, path: str | os.PathLike, dpi: int = 120) -> Path:
    """Save a matplotlib figure; the temporary name keeps the suffix so the format is right."""
    with atomic_write(path) as tmp:
        fig.savefig(tmp, dpi=dpi)
    return Path(path)


def file_sha256(path: str | os.PathLike) -> str:
    """The hex SHA-256 of a file's bytes: which checkpoint a record or a run was made with, by content.

    >>> import tempfile
    >>> with tempfile.TemporaryDirectory() as d:
    ...     p = write_text_atomic(Path(d) / "a.txt", "abc")
    ...     file_sha256(p)[:16]
    'ba7816bf8f01cfea'
    """
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()

"""Atomic file writes: a save goes to a temporary file beside the target and is renamed over it,
so a process killed during a save leaves the previous good file in place."""

from __future__ import annotations

import contextlib
import os
import pathlib
from collections.abc import Iterator


@contextlib.contextmanager
def atomic_path(path: str | pathlib.Path) -> Iterator[pathlib.Path]:
    """Yield a temporary path beside ``path``; on success rename it onto ``path``, on failure remove it.

    Disk-full and permission errors are raised as :class:`OSError` naming ``path``.
    """
    final = pathlib.Path(path)
    temporary = final.with_name(f".{final.name}.{os.getpid()}.tmp")
    try:
        final.parent.mkdir(parents=True, exist_ok=True)
        yield temporary
        os.replace(temporary, final)
    except OSError as error:
        raise OSError(error.errno, f"Could not write {final}: {error.strerror or error}") from error
    finally:
        with contextlib.suppress(FileNotFoundError):
            temporary.unlink()

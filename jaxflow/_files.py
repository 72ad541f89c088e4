"""Output files that appear whole or not at all."""

from __future__ import annotations

import os
import tempfile


def staged(path, write):
    """Call write(tmp) on a temporary file next to ``path`` and return tmp (rename it to commit).

    Nothing is left behind if ``write`` fails. The file gets the permissions a plain ``open``
    would give (mkstemp makes it private).
    """
    path = os.fspath(path)
    if os.path.isdir(path):
        raise ValueError(f"output path {path!r} is a folder")
    directory = os.path.dirname(os.path.abspath(path))
    try:
        os.makedirs(directory, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=directory, prefix=".jaxflow-", suffix=".tmp")
    except OSError as err:
        raise ValueError(f"cannot write {path!r}: {err.strerror}") from None
    os.close(fd)
    try:
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        write(tmp)
        return tmp
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write(path, write):
    """Write ``path`` through write(tmp) and a rename: readers never see a partial file."""
    os.replace(staged(path, write), path)

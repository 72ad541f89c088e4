"""Output files that appear whole or not at all, and only where they may go.

:func:`check_outputs` vets every output path before any work starts: no empty path, no folder, no
device node, FIFO or socket, no two outputs on one file, no output on an input. A symlink is
written through: the file replaced is its target, and the temporary file is made next to it.
Temporary files are named ``.jaxflow-<pid>-*.tmp``; one left by a process that no longer runs
(killed while writing) is removed the next time jaxflow writes into that folder.
"""

from __future__ import annotations

import errno
import os
import re
import stat
import tempfile
import time

_STAGING = re.compile(r"^\.jaxflow-(?:figures-)?(\d+)-")  # .jaxflow-<pid>-....tmp, figures dirs
_LEGACY = re.compile(r"^\.jaxflow-[^-]+\.tmp$")  # before the pid was in the name
LEGACY_AGE = 24 * 3600.0  # s: an unnamed temporary file this old is nobody's


def _shown(path):
    text = repr(os.fspath(path))
    return text if len(text) <= 80 else text[:77] + "..."


def target(path):
    """The file that writing ``path`` replaces: the final target of a symlink, else ``path``."""
    return os.path.realpath(os.fspath(path))


def _identity(path):
    """What makes two paths one file: (device, inode) when it exists, else its resolved path."""
    try:
        st = os.stat(path)
        return ("inode", st.st_dev, st.st_ino)
    except OSError:
        return ("path", target(path))


def check_output(path, option="output path"):
    """Refuse an output path that cannot be written as a regular file; returns its target.

    Checked: empty; a folder or a name ending in a separator; a symlink loop; an existing
    non-regular file (a device such as /dev/null, a FIFO, a socket), which renaming a finished
    file over would destroy; a parent that is a file or a read-only file system.
    """
    path = os.fspath(path)
    if path == "":
        raise ValueError(f"{option} is empty; give a file name")
    if "\0" in path:
        raise ValueError(f"{option} = {_shown(path)} holds a NUL character")
    if os.path.isdir(path) or path.endswith(("/", os.sep)):
        raise ValueError(f"{option} = {_shown(path)} is a folder; give a file name")
    final = target(path)
    try:
        st = os.lstat(final)
    except FileNotFoundError:
        st = None
    except OSError as err:
        raise ValueError(f"{option} = {_shown(path)}: {err.strerror}") from None
    if st is not None and stat.S_ISLNK(st.st_mode):
        raise ValueError(f"{option} = {_shown(path)} is a symlink that does not resolve (a loop)")
    if st is not None and stat.S_ISDIR(st.st_mode):
        raise ValueError(f"{option} = {_shown(path)} leads to the folder {_shown(final)}; give a "
                         "file name")
    if st is not None and not stat.S_ISREG(st.st_mode):
        kind = ("a device" if stat.S_ISCHR(st.st_mode) or stat.S_ISBLK(st.st_mode)
                else "a FIFO" if stat.S_ISFIFO(st.st_mode) else "a socket"
                if stat.S_ISSOCK(st.st_mode) else "not a regular file")
        raise ValueError(f"{option} = {_shown(path)} is {kind}, not a regular file: jaxflow "
                         "replaces its outputs and will not replace it")
    parent = os.path.dirname(final)
    while not os.path.exists(parent):
        parent = os.path.dirname(parent)
    if not os.path.isdir(parent):
        raise ValueError(f"{option} = {_shown(path)}: {_shown(parent)} is a file, not a folder")
    try:
        read_only = bool(os.statvfs(parent).f_flag & os.ST_RDONLY)
    except OSError:
        read_only = False
    if read_only or not os.access(parent, os.W_OK | os.X_OK):
        raise ValueError(f"{option} = {_shown(path)}: cannot write in {_shown(parent)} "
                         f"({'read-only file system' if read_only else 'permission denied'})")
    return final


def check_outputs(outputs, inputs=()):
    """Check each (option, path) of ``outputs`` (:func:`check_output`) and refuse two outputs
    on one file, or an output on one of the ``inputs`` (option, path) (symlinks and hard links
    followed). Returns the targets, in order."""
    targets, seen = [], {}
    for option, path in inputs:
        seen.setdefault(_identity(path), (option, path))
    for option, path in outputs:
        final = check_output(path, option)
        key = _identity(path)
        if key in seen:
            other, other_path = seen[key]
            named = other if other.startswith("-") else f"the {other}"
            raise ValueError(f"{option} = {_shown(path)} is the same file as {named} "
                             f"{_shown(other_path)}; give {option.split(' (')[0]} another name")
        seen[key] = (option, path)
        targets.append(final)
    return targets


def clean_stale(directory):
    """Remove jaxflow's temporary files (and figure staging folders) in ``directory`` left by a
    process that no longer runs; others' files are never touched."""
    try:
        names = os.listdir(directory)
    except OSError:
        return
    for name in names:
        found = _STAGING.match(name)
        path = os.path.join(directory, name)
        try:
            if found:
                if _running(int(found.group(1))):
                    continue
            elif not (_LEGACY.match(name) and time.time() - os.lstat(path).st_mtime > LEGACY_AGE):
                continue
            if os.path.isdir(path) and not os.path.islink(path):
                for inner in os.listdir(path):
                    os.unlink(os.path.join(path, inner))
                os.rmdir(path)
            else:
                os.unlink(path)
        except OSError:
            pass  # another process got there first, or it is not ours to remove


def _running(pid):
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # EPERM: it runs, as another user
        return True
    return True


def staging_prefix(kind=""):
    return f".jaxflow-{kind}{os.getpid()}-"


def staged(path, write):
    """Call write(tmp) on a temporary file next to the target of ``path`` and return tmp (commit
    it with :func:`commit`).

    Nothing is left behind if ``write`` fails, and a failure to write (disk full, permission) is
    a one-line ValueError naming the file. The file gets the permissions of the file it replaces,
    else those a plain ``open`` would give (mkstemp makes it private).
    """
    final = check_output(path)
    directory = os.path.dirname(final)
    try:
        os.makedirs(directory, exist_ok=True)
        clean_stale(directory)
        fd, tmp = tempfile.mkstemp(dir=directory, prefix=staging_prefix(), suffix=".tmp")
    except OSError as err:
        raise ValueError(f"cannot write {_shown(path)}: {err.strerror}") from None
    os.close(fd)
    try:
        if os.path.exists(final):
            mode = stat.S_IMODE(os.stat(final).st_mode)
        else:
            umask = os.umask(0)
            os.umask(umask)
            mode = 0o666 & ~umask
        os.chmod(tmp, mode)
        write(tmp)
        return tmp
    except OSError as err:
        _remove(tmp)
        reason = err.strerror or os.strerror(err.errno or errno.EIO)
        raise ValueError(f"cannot write {_shown(path)}: {reason}") from None
    except BaseException:
        _remove(tmp)
        raise


def commit(tmp, path):
    """Rename the staged ``tmp`` over the target of ``path`` (a symlink stays a symlink)."""
    try:
        os.replace(tmp, target(path))
    except OSError as err:
        _remove(tmp)
        raise ValueError(f"cannot write {_shown(path)}: {err.strerror}") from None


def commit_all(writes):
    """Write every (path, write) of ``writes`` together: all are staged first, then committed, so
    that a failure in any leaves none of them half-written (the staged ones are removed).
    Returns the paths."""
    pending = []
    try:
        for path, write in writes:
            pending.append((staged(path, write), path))
        for tmp, path in pending:
            commit(tmp, path)
    except BaseException:
        for tmp, _ in pending:
            if os.path.exists(tmp):
                os.unlink(tmp)
        raise
    return [path for _, path in pending]


def _remove(tmp):
    try:
        os.unlink(tmp)
    except OSError:
        pass


def atomic_write(path, write):
    """Write ``path`` through write(tmp) and a rename: readers never see a partial file."""
    commit(staged(path, write), path)

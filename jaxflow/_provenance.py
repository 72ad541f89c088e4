"""What every JSON record says about how it was made: the package and JAX versions, the devices,
the command, the sha256 of every file read, and the time."""

from __future__ import annotations

import datetime
import hashlib
import pathlib
import sys


def sha256(path):
    """Hex digest of a file's bytes, or None when it cannot be read."""
    try:
        return hashlib.sha256(pathlib.Path(path).read_bytes()).hexdigest()
    except OSError:
        return None


def shown(path):
    """A path as a record shows it: relative to the working folder when inside it (a record
    committed with a repository then reads the same on every clone), else absolute."""
    path = pathlib.Path(path)
    try:
        return str(path.resolve().relative_to(pathlib.Path.cwd().resolve()))
    except ValueError:
        return str(path)


def provenance(inputs=()):
    """{version, command, jax_version, devices, inputs: {path: sha256}, timestamp (UTC, ISO)};
    the paths of the inputs and of the program are shown by :func:`shown`."""
    import jax

    from jaxflow._version import __version__

    command = list(sys.argv)
    if command and pathlib.Path(command[0]).is_file():
        command[0] = shown(command[0])
    return {"version": __version__, "command": command, "jax_version": jax.__version__,
            "devices": [str(d) for d in jax.devices()],
            "inputs": {shown(p): sha256(p) for p in inputs if p},
            "timestamp": datetime.datetime.now(datetime.UTC).isoformat()}

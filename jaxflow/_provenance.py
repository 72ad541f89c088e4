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


def provenance(inputs=()):
    """{version, command, jax_version, devices, inputs: {path: sha256}, timestamp (UTC, ISO)}."""
    import jax

    from jaxflow import __version__

    return {"version": __version__, "command": list(sys.argv), "jax_version": jax.__version__,
            "devices": [str(d) for d in jax.devices()],
            "inputs": {str(p): sha256(p) for p in inputs if p},
            "timestamp": datetime.datetime.now(datetime.UTC).isoformat()}

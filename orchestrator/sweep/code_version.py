"""Which code computes a run: the package version and a digest of the model and FMU sources
(``fmus/`` and ``orchestrator/``), with the host. A run's fingerprint holds the digest, so a
result of other code is computed again; a worker of a cluster that runs other code is refused."""

from __future__ import annotations

import functools
import hashlib
import socket
from pathlib import Path
from typing import Any

PROJECT_ROOT = Path(__file__).resolve().parents[2]
SOURCE_FOLDERS = ("fmus", "orchestrator")  # what computes a run: the models, their FMUs and the engines
SOURCE_SUFFIXES = (".py", ".c", ".h", ".csv")  # the code, and the data built into the FMUs (profiles)


def package_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("maglev-cosim")
    except PackageNotFoundError:
        return "unknown"


@functools.cache
def code_digest() -> str:
    """SHA-256 (hex, 16 digits) of the names and bytes of every source file under
    :data:`SOURCE_FOLDERS`, computed once per process (the code this process runs)."""
    digest = hashlib.sha256()
    for folder in SOURCE_FOLDERS:
        for path in sorted((PROJECT_ROOT / folder).rglob("*")):
            if path.suffix in SOURCE_SUFFIXES and path.is_file() and "__pycache__" not in path.parts:
                digest.update(path.relative_to(PROJECT_ROOT).as_posix().encode() + b"\0")
                digest.update(path.read_bytes() + b"\0")
    return digest.hexdigest()[:16]


def code_identity() -> dict[str, Any]:
    """``{"version", "code_digest", "host"}`` of this process (what a run's summary records)."""
    return {"version": package_version(), "code_digest": code_digest(), "host": socket.gethostname()}


def describe(identity: dict[str, Any]) -> str:
    return f"maglev-cosim {identity.get('version')}, code digest {identity.get('code_digest')}"

"""Which code computes a run: the package version and a digest of the model and FMU sources
(``fmus/`` and ``orchestrator/``), with the host. A run's fingerprint holds the digest, so a
result of other code is computed again; a worker of a cluster that runs other code is refused."""

from __future__ import annotations

import functools
import hashlib
import socket
from pathlib import Path
from typing import Any

PROJECT_ROOT = Path(__file__).resolve().parents[1]
SOURCE_FOLDERS = ("fmus", "orchestrator")  # what computes a run: the models, their FMUs and the engines
SOURCE_SUFFIXES = (".py", ".c", ".h", ".csv")  # the code, and the data built into the FMUs (profiles)


def package_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("maglev-cosim")
    except PackageNotFoundError:
        return "unknown"


def source_digest(root: Path) -> str:
    """SHA-256 (hex, 16 digits) of the names and bytes of every source file under
    :data:`SOURCE_FOLDERS` of ``root`` (a checkout, or the installed package's folder)."""
    digest = hashlib.sha256()
    files = 0
    for folder in SOURCE_FOLDERS:
        for path in sorted((root / folder).rglob("*")):
            if path.suffix in SOURCE_SUFFIXES and path.is_file() and "__pycache__" not in path.parts:
                digest.update(path.relative_to(root).as_posix().encode() + b"\0")
                digest.update(path.read_bytes() + b"\0")
                files += 1
    if not files:
        raise RuntimeError(f"no source files under {root}/{{{','.join(SOURCE_FOLDERS)}}}: cannot tell which code runs")
    return digest.hexdigest()[:16]


@functools.cache
def code_digest() -> str:
    """:func:`source_digest` of the code this process runs, computed once per process."""
    return source_digest(PROJECT_ROOT)


def code_identity() -> dict[str, Any]:
    """``{"version", "code_digest", "host"}`` of this process (what a run's summary records)."""
    return {"version": package_version(), "code_digest": code_digest(), "host": socket.gethostname()}


def describe(identity: dict[str, Any]) -> str:
    return f"maglev-cosim {identity.get('version')}, code digest {identity.get('code_digest')}"

"""The files a scenario names (a profile CSV, a user's controller FMU) travel with its runs to
workers that cannot see the client's paths (a Dask cluster): sent by content, written once per
worker into a cache folder under their sha256 and checked against it there."""

from __future__ import annotations

import dataclasses
import hashlib
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from orchestrator.files import file_sha256
from orchestrator.scenario import ScenarioError
from orchestrator.sweep.executors import item_label

# (section, key) of the scenario values that name a file, relative to the scenario's base_dir
FILE_KEYS = (("irregularity", "file"), ("cosim", "controller_fmu"))
BUILTIN_CONTROLLER_NAMES = ("pid",)  # [cosim] controller_fmu values that name one of our FMUs, not a file
CACHE_ENV = "MAGLEV_SENT_FILES"  # a worker's cache folder for the files sent to it (default: ~/.cache/maglev-cosim/sent)


@dataclass(frozen=True)
class SentFile:
    """A file's bytes, with the name and sha256 (hex) they had on the client."""

    name: str
    sha256: str
    data: bytes


def named_files(values: dict[str, Any], base_dir: Path) -> dict[tuple[str, str], Path]:
    """The files the scenario ``values`` name, by (section, key), as paths on this machine."""
    found = {}
    for section, key in FILE_KEYS:
        given = values.get(section, {}).get(key)
        if not isinstance(given, str) or given in BUILTIN_CONTROLLER_NAMES:
            continue
        path = Path(given)
        found[(section, key)] = path if path.is_absolute() else Path(base_dir) / path
    return found


def pack(
    values: dict[str, Any], base_dir: Path, read: dict[Path, SentFile] | None = None
) -> dict[tuple[str, str], SentFile]:
    """The files ``values`` name, read whole (in the client, before the runs are sent);
    ``read``: the files read before (path -> file), each read once for all the runs."""
    read = {} if read is None else read
    packed = {}
    for (section, key), path in named_files(values, base_dir).items():
        if path not in read:
            try:
                data = path.read_bytes()
            except OSError as exc:
                raise ScenarioError(f"[{section}] {key} = {values[section][key]!r}: cannot read {path}: {exc}") from None
            read[path] = SentFile(path.name, hashlib.sha256(data).hexdigest(), data)
        packed[(section, key)] = read[path]
    return packed


def cache_dir() -> Path:
    """``$MAGLEV_SENT_FILES``, else ``$XDG_CACHE_HOME/maglev-cosim/sent`` (default ``~/.cache/...``)."""
    if os.environ.get(CACHE_ENV):
        return Path(os.environ[CACHE_ENV])
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "maglev-cosim" / "sent"


def unpacked_path(sent: SentFile) -> Path:
    """``sent`` as a file of this machine's cache, ``<cache>/<sha256>/<name>``: written once
    (atomically, so threads and processes of a worker never see half a file), its content
    checked against the hash every time (a cached file changed since is written again)."""
    if hashlib.sha256(sent.data).hexdigest() != sent.sha256:
        raise ScenarioError(f"{sent.name}: the bytes received do not have the sha256 sent ({sent.sha256}); not run")
    path = cache_dir() / sent.sha256 / sent.name
    if path.is_file() and file_sha256(path) == sent.sha256:
        return path
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, temp = tempfile.mkstemp(dir=path.parent, prefix=f".{sent.name}.", suffix=".tmp")
    with os.fdopen(fd, "wb") as out:
        out.write(sent.data)
    os.replace(temp, path)
    return path


def unpacked_values(values: dict[str, Any], sent: dict[tuple[str, str], SentFile]) -> dict[str, Any]:
    """``values`` with each sent file's key pointing at its copy in this machine's cache."""
    out = {s: dict(t) if isinstance(t, dict) else t for s, t in values.items()}
    for (section, key), file in sent.items():
        out.setdefault(section, {})[key] = str(unpacked_path(file))
    return out


@dataclass(frozen=True)
class WithSentFiles:
    """A task (``task(item)``) whose item's scenario files are sent along (picklable): in the
    worker, the item's paths are replaced by the unpacked copies before ``task`` runs. The
    item is a :class:`~orchestrator.sweep.definition.RunSpec` (``scenario_values``) or a
    stability case (``base_values``). The task goes with every item, so each distinct file is
    in it once (``contents``), and the items name theirs by sha256 (``files``)."""

    task: Any
    files: dict[str, dict[tuple[str, str], str]]  # item label -> (section, key) -> sha256 of the file it names
    contents: dict[str, SentFile]  # sha256 -> the file

    def __call__(self, item: Any) -> Any:
        named = self.files.get(item_label(item), {})
        if named:
            field = "scenario_values" if hasattr(item, "scenario_values") else "base_values"
            sent = {where: self.contents[sha256] for where, sha256 in named.items()}
            item = dataclasses.replace(item, **{field: unpacked_values(getattr(item, field), sent)})
        return self.task(item)


def with_sent_files(task: Any, items: list[Any]) -> WithSentFiles:
    """``task`` wrapped so that every item's files go with it (read here, once per file)."""
    read: dict[Path, SentFile] = {}
    files = {}
    for item in items:
        values = getattr(item, "scenario_values", None) or getattr(item, "base_values", {})
        packed = pack(values, Path(item.base_dir), read)
        if packed:
            files[item_label(item)] = {where: file.sha256 for where, file in packed.items()}
    return WithSentFiles(task, files, {file.sha256: file for file in read.values()})

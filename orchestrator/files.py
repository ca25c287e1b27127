"""Output files: checked before any work, written whole or not at all.

Every file a command writes goes through :func:`write_atomic`: the bytes go to a temporary
file in the target folder, which is then renamed over the target, so an interruption (Ctrl-C,
a full disk, a crash) leaves either the old file or the new one, never a truncated one. The
temporary file is created with the mode ``0666 & ~umask`` that ``open()`` would give (not
the 0600 of :func:`tempfile.mkstemp`), so results are readable as the user expects.

The files of one run go in together (:func:`replace_files`): all of them are written to
temporary names first, then, with Ctrl-C and SIGTERM held back, the old set's marker file
(``summary.json``) and its files the new set does not have are removed and the new files
renamed into place, the marker last. A folder thus holds one run, never the files of two.

A file that cannot be written (a full disk, a folder made read-only) is a :class:`WriteError`
that names the file and the folder and says what the folder still holds.

:func:`prepare_output_dir` and :func:`prepare_output_file` are called before a run starts:
a path that cannot be written is a :class:`~orchestrator.scenario.ScenarioError` naming the
option and the path, not a lost run.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import uuid
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from orchestrator.scenario import ScenarioError


class WriteError(OSError):
    """A file that could not be written: the message names it, its folder and what the
    folder still holds (``errno`` and ``filename`` as the OSError that caused it)."""

    def __init__(self, message: str, cause: OSError, path: Path) -> None:
        super().__init__(cause.errno, cause.strerror or str(cause), str(path))
        self.message = message

    def __str__(self) -> str:
        return self.message

    def with_note(self, note: str) -> WriteError:
        """The same error, its message followed by ``note`` (what a caller knows was kept)."""
        return WriteError(f"{self.message}; {note}", OSError(self.errno, self.strerror), Path(self.filename))


_FILE_HASHES: dict[tuple, str] = {}  # the stat of a file -> the SHA-256 of its bytes


def file_sha256(path: Path) -> str:
    """The SHA-256 (hex) of a file's bytes, hashed once per version of the file: the cache key
    holds the change time, which any write or rename of the file moves, even a copy that keeps
    the modification time."""
    path = Path(path)
    stat = path.stat()
    key = (str(path.resolve()), stat.st_size, stat.st_mtime_ns, stat.st_ctime_ns, stat.st_ino)
    if key not in _FILE_HASHES:
        _FILE_HASHES[key] = hashlib.sha256(path.read_bytes()).hexdigest()
    return _FILE_HASHES[key]


def _temporary_name(path: Path) -> Path:
    return path.with_name(f".{path.name}.{os.getpid()}-{uuid.uuid4().hex[:8]}.tmp")


def _write_new_file(path: Path, data: bytes) -> None:
    """Create ``path`` (it must not exist) with ``data``; the umask applies, as for open()."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    with os.fdopen(fd, "wb") as f:
        f.write(data)


def _write_error(exc: OSError, path: Path, kept: str) -> WriteError:
    reason = _os_reason(exc)
    return WriteError(f"cannot write {path.name} in {path.parent}/ ({reason}); {kept}", exc, path)


def write_atomic(path: Path | str, data: bytes) -> None:
    """Write ``data`` to ``path`` via a temporary file in the same folder and a rename; a
    :class:`WriteError` (naming the file, the folder, and that the old file is unchanged)
    if it cannot be written."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _temporary_name(path)
    try:
        _write_new_file(tmp, data)
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        kept = f"{path.name} is as it was before" if path.exists() else f"there is no {path.name}"
        raise _write_error(exc, path, kept) from None
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def replace_files(folder: Path | str, files: dict[str, bytes], remove: Iterable[str] = ()) -> None:
    """Put ``files`` (name -> bytes) into ``folder`` as one set, the last one (the marker that
    says the set is complete, e.g. ``summary.json``) last; the names of ``remove`` (files an
    older set may hold that this one has not) are deleted.

    Every file is first written to a temporary name: an error or an interruption there
    leaves the folder as it was (a :class:`WriteError` says so). Then, with SIGINT and
    SIGTERM held back (:func:`orchestrator.interrupt.signals_deferred`), the old marker goes,
    then the files of ``remove``, then the new files are renamed into place, the marker last.
    Only a kill -9 or a power cut within those few renames can leave a folder without its
    marker: files with no summary, never an old summary beside new data.
    """
    from orchestrator.interrupt import signals_deferred

    if not files:
        raise ValueError("replace_files: no files to put in")
    folder = Path(folder)
    staged: dict[Path, Path] = {}  # target -> temporary file
    target = folder / next(iter(files))
    try:
        folder.mkdir(parents=True, exist_ok=True)
        for name, data in files.items():
            target = folder / name
            staged[target] = _temporary_name(target)
            _write_new_file(staged[target], data)
    except OSError as exc:
        _remove_all(staged.values())
        raise _write_error(exc, target, f"nothing of the new files was put in: {folder}/ holds what it held before") from None
    except BaseException:
        _remove_all(staged.values())
        raise
    marker = folder / list(files)[-1]
    try:
        with signals_deferred():
            marker.unlink(missing_ok=True)
            for name in remove:
                if name not in files:
                    (folder / name).unlink(missing_ok=True)
            for target, tmp in staged.items():
                os.replace(tmp, target)
    except OSError as exc:
        _remove_all(staged.values())
        raise _write_error(exc, marker, f"{folder}/ holds no {marker.name}: its files are incomplete") from None


def _remove_all(paths: Iterable[Path]) -> None:
    for path in paths:
        path.unlink(missing_ok=True)


def write_text_atomic(path: Path | str, text: str) -> None:
    write_atomic(path, text.encode())


def _os_reason(exc: OSError) -> str:
    return exc.strerror or type(exc).__name__


def prepare_output_dir(path: Path | str, option: str = "--out") -> Path:
    """Create the output folder ``path`` (and its parents) and check that a file can be
    written in it; a ScenarioError naming ``option`` and the path if not."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise ScenarioError(f"{option} {str(path)!r}: is a file, not a folder; allowed: a folder to write the results into")
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / f".maglev-write-test-{os.getpid()}-{uuid.uuid4().hex[:8]}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        reason = _os_reason(exc)
        raise ScenarioError(f"{option} {str(path)!r}: cannot write there ({reason}); allowed: a folder you may write") from None
    return path


def prepare_output_file(path: Path | str, option: str = "--out") -> Path:
    """Check that the file ``path`` can be written (its folder is created); not a folder."""
    path = Path(path)
    if path.is_dir():
        raise ScenarioError(f"{option} {str(path)!r}: is a folder; allowed: a file name, e.g. {str(path / 'maglev.ssp')!r}")
    prepare_output_dir(path.parent if str(path.parent) else Path("."), option=f"{option} {str(path)!r}: its folder")
    return path


def parquet_bytes(frame: Any, metadata: dict[str, Any] | None = None) -> bytes:
    """A pandas DataFrame as Parquet (pyarrow), with ``metadata`` as JSON under the file's
    key ``maglev``; a ScenarioError saying how to install pyarrow when it is missing."""
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        raise ScenarioError("Parquet output needs pyarrow: pip install 'maglev-cosim[parquet]'") from None
    table = pa.Table.from_pandas(frame, preserve_index=False)
    if metadata is not None:
        table = table.replace_schema_metadata({**(table.schema.metadata or {}), b"maglev": json.dumps(metadata).encode()})
    buffer = io.BytesIO()
    pq.write_table(table, buffer)
    return buffer.getvalue()

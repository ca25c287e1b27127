"""Output files: checked before any work, written whole or not at all.

Every file a command writes goes through :func:`write_atomic`: the bytes go to a temporary
file in the target folder, which is then renamed over the target, so an interruption (Ctrl-C,
a full disk, a crash) leaves either the old file or the new one, never a truncated one. The
temporary file is created with the mode ``0666 & ~umask`` that ``open()`` would give (not
the 0600 of :func:`tempfile.mkstemp`), so results are readable as the user expects.

:func:`prepare_output_dir` and :func:`prepare_output_file` are called before a run starts:
a path that cannot be written is a :class:`~orchestrator.scenario.ScenarioError` naming the
option and the path, not a lost run.
"""

from __future__ import annotations

import io
import json
import os
import uuid
from pathlib import Path
from typing import Any

from orchestrator.scenario import ScenarioError


def write_atomic(path: Path | str, data: bytes) -> None:
    """Write ``data`` to ``path`` via a temporary file in the same folder and a rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}-{uuid.uuid4().hex[:8]}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)  # the umask applies, as for open()
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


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

"""Small file helpers shared by every writer: atomic writes, the JSON writer, content hashes.

Every output is written to a temporary file beside its destination and renamed into place only
when complete, so a run that fails half way never leaves a file that looks finished.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

__all__ = ["atomic_write", "json_safe", "sha256_file", "write_json"]


@contextlib.contextmanager
def atomic_write(path: str | Path, mode: str = "w", **kwargs: Any) -> Iterator[IO[Any]]:
    """Open a temporary file next to ``path``; on success rename it to ``path``, else delete it.

    Example:
        >>> import tempfile, pathlib
        >>> d = pathlib.Path(tempfile.mkdtemp())
        >>> with atomic_write(d / "x.txt") as f:
        ...     _ = f.write("done")
        >>> (d / "x.txt").read_text()
        'done'
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if "b" not in mode:
        kwargs.setdefault("encoding", "utf-8")
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".part", dir=path.parent)
    try:
        with os.fdopen(fd, mode, **kwargs) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def sha256_file(path: str | Path, chunk: int = 1 << 20) -> str:
    """Hex SHA-256 of a file's bytes (for provenance records)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def json_safe(o: Any) -> Any:
    """``o`` as plain JSON values: non-finite floats → ``None``, numpy/torch values and arrays →
    numbers and lists, paths → strings, mapping keys → strings; anything else → ``str(o)``."""
    if o is None or isinstance(o, bool | int | str):
        return o
    if isinstance(o, float):
        return o if math.isfinite(o) else None
    if isinstance(o, dict):
        return {str(k): json_safe(v) for k, v in o.items()}
    if isinstance(o, list | tuple):
        return [json_safe(v) for v in o]
    if isinstance(o, Path):
        return str(o)
    if hasattr(o, "tolist"):  # numpy scalars and arrays, torch tensors
        return json_safe(o.tolist())
    return str(o)


def write_json(path: str | Path, data: Any) -> None:
    """Write ``data`` as strict JSON (no NaN: ``null``; see :func:`json_safe`), atomically."""
    with atomic_write(path) as f:
        json.dump(json_safe(data), f, indent=1, allow_nan=False)
        f.write("\n")

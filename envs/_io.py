"""File output shared by every layer: the project's one atomic write."""

from __future__ import annotations

import os
import secrets
from collections.abc import Callable
from pathlib import Path

__all__ = ["atomic_write"]


def atomic_write(
    path: str | os.PathLike[str],
    data: bytes | str | Callable[[Path], object],
) -> Path:
    """Write ``path`` all at once: to a temporary sibling, then ``os.replace``.

    The project's one atomic-write helper (datasets, caches, models, results);
    readers see the old file or the new one, never a partial one, and a failed
    write (disk full, interrupt) leaves no temporary file behind.

    Parameters
    ----------
    path : path-like
        Destination; its parent directory must exist.
    data : bytes, str or callable
        The content, or ``writer(tmp_path)`` that writes the file itself (e.g.
        ``lambda p: df.to_parquet(p)``).

    Returns
    -------
    Path
        ``path``.

    Notes
    -----
    The file is created with mode ``0o666`` less the umask, as ``open`` would
    (``tempfile.mkstemp`` would make results private, 0600).
    """
    out = Path(path)
    tmp = out.with_name(f".{out.name}.{secrets.token_hex(4)}.tmp")
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
        if callable(data):
            os.close(fd)
            data(tmp)
            with open(tmp, "rb+") as fh:
                os.fsync(fh.fileno())
        else:
            blob = data.encode("utf-8") if isinstance(data, str) else bytes(data)
            with os.fdopen(fd, "wb") as fh:
                fh.write(blob)
                fh.flush()
                os.fsync(fh.fileno())
        os.replace(tmp, out)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        if exc.filename is None and exc.errno is not None:
            # os.write / fsync errors (disk full) carry no path: name the file
            raise type(exc)(exc.errno, exc.strerror, str(out)) from exc
        raise
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return out

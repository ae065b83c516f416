"""Atomic file writes: a reader sees the old file or the new one, whole, never a part.

A write goes to a temporary file beside the target (`.<name>.<pid>.tmp`), is flushed and
fsynced, renamed onto the target with `os.replace`, and the directory is fsynced. A writer
killed at any point leaves at most a stray temporary file, which the checkpoint manager and the
sweep sweep away by that name pattern.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO


def temp_path(path: Path) -> Path:
  """The temporary file that `atomic_write` writes before it renames it onto `path`."""
  return path.with_name(f".{path.name}.{os.getpid()}.tmp")


def fsync_dir(directory: Path) -> None:
  """fsyncs a directory, so a rename in it survives a crash (a no-op where directories can't be opened)."""
  try:
    fd = os.open(directory, os.O_RDONLY)
  except OSError:
    return
  try:
    os.fsync(fd)
  except OSError:
    pass
  finally:
    os.close(fd)


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike) -> Iterator[BinaryIO]:
  """A binary file to write that appears under `path` only when the block ends without an error.

  On an exception (a KeyboardInterrupt included) the temporary file is removed, the exception
  propagates and whatever was at `path` stays as it was.

  Example:
    >>> with atomic_write("out/result.json") as f:
    ...   f.write(b"{}")
  """
  path = Path(path)
  tmp = temp_path(path)
  try:
    with open(tmp, "wb") as f:
      yield f
      f.flush()
      os.fsync(f.fileno())
    os.replace(tmp, path)
  except BaseException:
    tmp.unlink(missing_ok=True)
    raise
  fsync_dir(path.parent)


def write_atomic(path: str | os.PathLike, data: bytes) -> None:
  """Writes `data` to `path` atomically (`atomic_write`)."""
  with atomic_write(path) as f:
    f.write(data)

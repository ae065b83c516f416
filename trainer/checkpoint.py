"""Atomic, checksummed checkpoints of nested state (tensors, NumPy arrays, Python scalars).

File format: a 48-byte header, then the `torch.save` payload.
  - bytes 0-7: magic `BWCKPT01`;
  - bytes 8-15: payload length, little-endian uint64;
  - bytes 16-47: SHA-256 of the payload.
A file whose size, magic or digest does not match raises `CorruptCheckpointError` and is never
unpickled.

Writes are atomic (`trainer.files.atomic_write`): the payload streams (hashed on the way) into a
temporary file in the target's directory; the header is written last, then flush, fsync,
`os.replace` onto the final name, and an fsync of the directory. A writer killed at any point
leaves at most a stray temporary file (`.<name>.<pid>.tmp`, swept by `CheckpointManager`), never a
partial file under a final name.

Loading uses `torch.load(weights_only=True)`: NumPy arrays and scalars are stored as tagged
tensors and restored bit-exactly, and `save_checkpoint` rejects any other object type up front,
so what saves also loads. One writer per directory is assumed.
"""

from __future__ import annotations

import hashlib
import io
import logging
import os
import re
import struct
from pathlib import Path
from typing import Any

import numpy as np
import torch

from bitterwarp.trainer import files

log = logging.getLogger(__name__)

MAGIC = b"BWCKPT01"
_HEADER = struct.Struct("<8sQ32s")
_CHUNK = 16 << 20
_NDARRAY = "__bitterwarp_ndarray__"
_NPSCALAR = "__bitterwarp_npscalar__"
_LEAVES = (
  torch.Tensor,
  bool,
  int,
  float,
  complex,
  str,
  bytes,
  type(None),
  torch.dtype,
  torch.device,
  torch.Size,
)


class CheckpointError(RuntimeError):
  """A checkpoint could not be written or read."""


class CorruptCheckpointError(CheckpointError):
  """The file is truncated, altered or not a checkpoint: it was not loaded."""


# ---------------------------------------------------------------------------------------------
# Encoding of NumPy values (weights_only loading accepts tensors and plain containers only)
# ---------------------------------------------------------------------------------------------


def _encode(obj: Any, where: str) -> Any:
  if isinstance(obj, dict):
    return {k: _encode(v, f"{where}[{k!r}]") for k, v in obj.items()}
  if isinstance(obj, (list, tuple)) and not isinstance(obj, torch.Size):
    items = [_encode(v, f"{where}[{i}]") for i, v in enumerate(obj)]
    return items if isinstance(obj, list) else tuple(items)
  if isinstance(obj, (np.ndarray, np.generic)):
    arr = np.asarray(obj)
    if not arr.dtype.isnative:
      raise TypeError(f"{where}: NumPy arrays of non-native byte order are not supported ({arr.dtype})")
    try:
      # (np.ascontiguousarray would turn a 0-d array into a 1-d one)
      t = torch.from_numpy(arr if arr.flags.c_contiguous else arr.copy(order="C"))
    except TypeError as exc:
      raise TypeError(f"{where}: NumPy dtype {arr.dtype} has no torch equivalent") from exc
    return {_NPSCALAR if isinstance(obj, np.generic) else _NDARRAY: t}
  if isinstance(obj, _LEAVES):
    return obj
  raise TypeError(
    f"{where}: cannot checkpoint {type(obj).__name__}; use tensors, NumPy arrays, Python scalars, "
    f"strings and dicts/lists/tuples of them"
  )


def _decode(obj: Any) -> Any:
  if isinstance(obj, dict):
    if len(obj) == 1 and _NDARRAY in obj:
      return obj[_NDARRAY].numpy()
    if len(obj) == 1 and _NPSCALAR in obj:
      return obj[_NPSCALAR].numpy()[()]
    return {k: _decode(v) for k, v in obj.items()}
  if isinstance(obj, list):
    return [_decode(v) for v in obj]
  if isinstance(obj, tuple) and not isinstance(obj, torch.Size):
    return tuple(_decode(v) for v in obj)
  return obj


# ---------------------------------------------------------------------------------------------
# Files
# ---------------------------------------------------------------------------------------------


class _HashingWriter(io.RawIOBase):
  """Forwards writes to a file and hashes them."""

  def __init__(self, f):
    self.f, self.sha, self.n = f, hashlib.sha256(), 0

  def writable(self) -> bool:
    return True

  def write(self, b) -> int:
    self.sha.update(b)
    self.n += len(b)
    return self.f.write(b)


class _OffsetReader(io.RawIOBase):
  """A read-only view of a file from byte `offset` on, so torch.load sees only the payload."""

  def __init__(self, f, offset: int, length: int):
    self.f, self.offset, self.length = f, offset, length
    self.f.seek(offset)

  def readable(self) -> bool:
    return True

  def seekable(self) -> bool:
    return True

  def tell(self) -> int:
    return self.f.tell() - self.offset

  def seek(self, pos: int, whence: int = io.SEEK_SET) -> int:
    if whence == io.SEEK_SET:
      target = pos
    elif whence == io.SEEK_CUR:
      target = self.tell() + pos
    else:
      target = self.length + pos
    self.f.seek(self.offset + max(target, 0))
    return self.tell()

  def readinto(self, b) -> int:
    left = self.length - self.tell()
    if left <= 0:
      return 0
    view = memoryview(b)[:left]
    return self.f.readinto(view)


def save_checkpoint(path: str | os.PathLike, state: dict) -> Path:
  """Writes `state` to `path` atomically, with a SHA-256 of the payload in the header.

  Args:
    path: the final file name; its directory must exist.
    state: nested dicts/lists/tuples of tensors, NumPy arrays and scalars, Python scalars, strings.

  Returns:
    The path written.

  Raises:
    TypeError: `state` holds an object that `load_checkpoint` could not restore (nothing written).
  """
  path = Path(path)
  payload = _encode(state, "state")
  with files.atomic_write(path) as f:
    f.write(b"\0" * _HEADER.size)  # the header goes last: a partial file never carries it
    writer = _HashingWriter(f)
    torch.save(payload, writer)
    f.seek(0)
    f.write(_HEADER.pack(MAGIC, writer.n, writer.sha.digest()))
  return path


def _read_header(f, path: Path) -> int:
  size = os.fstat(f.fileno()).st_size
  raw = f.read(_HEADER.size)
  if len(raw) < _HEADER.size:
    raise CorruptCheckpointError(f"{path}: truncated ({size} bytes, shorter than the header)")
  magic, length, digest = _HEADER.unpack(raw)
  if magic != MAGIC:
    raise CorruptCheckpointError(f"{path}: not a bitterwarp checkpoint (magic {magic!r})")
  if size != _HEADER.size + length:
    raise CorruptCheckpointError(
      f"{path}: truncated or padded ({size} bytes, the header says {_HEADER.size + length})"
    )
  sha = hashlib.sha256()
  while chunk := f.read(_CHUNK):
    sha.update(chunk)
  if sha.digest() != digest:
    raise CorruptCheckpointError(f"{path}: SHA-256 mismatch, the file was altered")
  return length


def verify_checkpoint(path: str | os.PathLike) -> None:
  """Raises `CorruptCheckpointError` unless the file is a complete, unaltered checkpoint."""
  path = Path(path)
  with open(path, "rb") as f:
    _read_header(f, path)


def load_checkpoint(path: str | os.PathLike, map_location: Any = None) -> dict:
  """Reads a checkpoint written by `save_checkpoint`, after checking its size and SHA-256.

  Args:
    path: the file.
    map_location: as for `torch.load` (e.g. "cpu").

  Raises:
    CorruptCheckpointError: truncated, altered or foreign file (nothing is unpickled).
  """
  path = Path(path)
  with open(path, "rb") as f:  # one handle for checking and loading: the same bytes
    length = _read_header(f, path)
    try:
      reader = _OffsetReader(f, _HEADER.size, length)
      payload = torch.load(reader, map_location=map_location, weights_only=True)
    except Exception as exc:  # the digest matched, so this is a format problem, not corruption
      raise CheckpointError(f"{path}: verified but could not be loaded: {exc}") from exc
  return _decode(payload)


# ---------------------------------------------------------------------------------------------
# A directory of numbered checkpoints
# ---------------------------------------------------------------------------------------------


class CheckpointManager:
  """Numbered checkpoints `<prefix>-<step>.ckpt` in one directory, keeping the newest `keep`."""

  def __init__(self, directory: str | os.PathLike, keep: int = 3, prefix: str = "ckpt", sweep: bool = True):
    """Opens (and creates) the directory.

    Args:
      directory: where the checkpoints live.
      keep: how many of the newest checkpoints `save` keeps.
      prefix: file-name prefix.
      sweep: remove temporary files of interrupted writes now (only the directory's writer may).
    """
    if keep < 1:
      raise ValueError(f"keep must be >= 1, got {keep}")
    if not re.fullmatch(r"[A-Za-z0-9_.]+", prefix):
      raise ValueError(f"prefix must be letters, digits, '_' or '.', got {prefix!r}")
    self.directory = Path(directory)
    self.directory.mkdir(parents=True, exist_ok=True)
    self.keep, self.prefix = int(keep), prefix
    self._pattern = re.compile(rf"{re.escape(prefix)}-(\d+)\.ckpt")
    if sweep:
      self.sweep_temporaries()

  def path(self, step: int) -> Path:
    return self.directory / f"{self.prefix}-{int(step):012d}.ckpt"

  def checkpoints(self) -> list[tuple[int, Path]]:
    """(step, path) of every checkpoint file, oldest first (not verified)."""
    found = []
    for p in self.directory.iterdir():
      m = self._pattern.fullmatch(p.name)
      if m:
        found.append((int(m.group(1)), p))
    return sorted(found)

  def sweep_temporaries(self) -> list[Path]:
    """Removes temporary files that interrupted writes of this prefix left behind."""
    stale = list(self.directory.glob(f".{self.prefix}-*.ckpt.*.tmp"))
    for p in stale:
      p.unlink(missing_ok=True)
    return stale

  def save(self, state: dict, step: int) -> Path:
    """Writes checkpoint `step` atomically, then deletes all but the newest `keep`."""
    path = save_checkpoint(self.path(step), state)
    for _, old in self.checkpoints()[: -self.keep]:
      old.unlink(missing_ok=True)
    return path

  def load_latest(self, map_location: Any = None) -> tuple[int, dict] | None:
    """The newest checkpoint that verifies, as (step, state); None if there is none.

    Corrupt files are skipped with a warning (and left in place for inspection).
    """
    for step, path in reversed(self.checkpoints()):
      try:
        return step, load_checkpoint(path, map_location)
      except CorruptCheckpointError as exc:
        log.warning("skipping corrupt checkpoint: %s", exc)
    return None


def load_latest(
  directory: str | os.PathLike, prefix: str = "ckpt", map_location: Any = None
) -> tuple[int, dict] | None:
  """The newest valid checkpoint in `directory` (see `CheckpointManager.load_latest`)."""
  directory = Path(directory)
  if not directory.is_dir():
    return None
  return CheckpointManager(directory, prefix=prefix, sweep=False).load_latest(map_location)

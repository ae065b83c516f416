"""Atomic checksummed checkpoints: bit-exact round trip, corruption detection, fallback, kills."""

import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest
import torch

from bitterwarp.trainer import checkpoint as ck
from bitterwarp.trainer import files


def _state(seed=0):
  gen = torch.Generator().manual_seed(seed)
  rng = np.random.default_rng(seed)
  return {
    "nets": {
      "actor": {"w": torch.randn(3, 5, 7, generator=gen), "b": torch.randn(3, 7, generator=gen).double()},
      "critic": [torch.randn(4, generator=gen).to(torch.bfloat16), torch.arange(6, dtype=torch.int64)],
    },
    "replay": {
      "flags": torch.randint(0, 4, (2, 9), dtype=torch.uint8, generator=gen),
      "counter": torch.tensor(17),
    },
    "rng": {"torch": torch.get_rng_state(), "numpy": np.random.default_rng(seed).bit_generator.state},
    "world": {"qpos": rng.standard_normal((4, 3)).astype(np.float32), "steps": np.arange(4, dtype=np.int32)},
    "strided": rng.standard_normal((6, 4))[::2, ::-1],
    "scalars": (np.float32(1.5), np.int64(-3), 2**70, 0.1, True, None, "cdq+ln+res", complex(1, 2)),
    "nan": torch.tensor([float("nan"), -0.0, float("inf")]),
    "step": 12345,
  }


def _assert_identical(a, b):
  assert type(a) is type(b), (type(a), type(b))
  if isinstance(a, dict):
    assert list(a) == list(b)
    for k in a:
      _assert_identical(a[k], b[k])
  elif isinstance(a, (list, tuple)):
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
      _assert_identical(x, y)
  elif isinstance(a, torch.Tensor):
    assert a.dtype == b.dtype and a.shape == b.shape
    raw = lambda t: t.contiguous().reshape(-1).view(torch.uint8)  # compares bits: NaN, -0.0
    assert torch.equal(raw(a), raw(b))
  elif isinstance(a, np.ndarray):
    assert a.dtype == b.dtype and a.shape == b.shape
    assert np.ascontiguousarray(a).tobytes() == np.ascontiguousarray(b).tobytes()
  elif isinstance(a, np.generic):
    assert a.dtype == b.dtype and a.tobytes() == b.tobytes()
  else:
    assert a == b


def test_round_trip_bit_exact(tmp_path):
  state = _state()
  path = ck.save_checkpoint(tmp_path / "a.ckpt", state)
  loaded = ck.load_checkpoint(path)
  _assert_identical(state, loaded)
  assert not list(tmp_path.glob(".*.tmp"))


def test_atomic_write_replaces_whole_or_not_at_all(tmp_path):
  # The one atomic write of checkpoints and sweep files: an error inside the block keeps the old
  # file and leaves no temporary file; a clean block replaces it.
  path = tmp_path / "r.json"
  files.write_atomic(path, b"old")
  with pytest.raises(RuntimeError, match="mid-write"):
    with files.atomic_write(path) as f:
      f.write(b"new, partial")
      raise RuntimeError("mid-write")
  assert path.read_bytes() == b"old" and not list(tmp_path.glob(".*.tmp"))
  files.write_atomic(path, b"new")
  assert path.read_bytes() == b"new" and not list(tmp_path.glob(".*.tmp"))


def test_unsupported_objects_rejected_before_writing(tmp_path):
  with pytest.raises(TypeError, match=r"state\['bad'\]"):
    ck.save_checkpoint(tmp_path / "a.ckpt", {"bad": object()})
  assert not any(tmp_path.iterdir())


def test_truncated_file_detected(tmp_path):
  path = ck.save_checkpoint(tmp_path / "a.ckpt", _state())
  data = path.read_bytes()
  for n in (0, 10, 47, 48, len(data) // 2, len(data) - 1):
    path.write_bytes(data[:n])
    with pytest.raises(ck.CorruptCheckpointError, match="truncated"):
      ck.load_checkpoint(path)
  path.write_bytes(data + b"\0")
  with pytest.raises(ck.CorruptCheckpointError):
    ck.load_checkpoint(path)


def test_flipped_byte_detected(tmp_path):
  path = ck.save_checkpoint(tmp_path / "a.ckpt", _state())
  data = bytearray(path.read_bytes())
  rng = np.random.default_rng(0)
  for pos in [0, 9, 20, 48, *rng.integers(49, len(data), size=5).tolist(), len(data) - 1]:
    bad = bytearray(data)
    bad[pos] ^= 0x10
    path.write_bytes(bytes(bad))
    with pytest.raises(ck.CorruptCheckpointError):
      ck.verify_checkpoint(path)
    with pytest.raises(ck.CorruptCheckpointError):
      ck.load_checkpoint(path)


def test_manager_keeps_last_k_and_load_latest_falls_back(tmp_path):
  mgr = ck.CheckpointManager(tmp_path, keep=3)
  for step in (10, 20, 30, 40, 50):
    mgr.save(_state(step), step)
  assert [s for s, _ in mgr.checkpoints()] == [30, 40, 50]
  step, state = ck.load_latest(tmp_path)
  assert step == 50
  _assert_identical(state, _state(50))
  # Corrupt the newest (flipped byte) and truncate the next: the oldest valid one is loaded.
  p50, p40 = mgr.path(50), mgr.path(40)
  data = bytearray(p50.read_bytes())
  data[len(data) // 2] ^= 1
  p50.write_bytes(bytes(data))
  p40.write_bytes(p40.read_bytes()[:100])
  step, state = ck.load_latest(tmp_path)
  assert step == 30
  _assert_identical(state, _state(30))
  p30 = mgr.path(30)
  p30.write_bytes(b"")
  assert ck.load_latest(tmp_path) is None
  assert ck.load_latest(tmp_path / "missing") is None


def test_partial_temp_file_is_ignored_and_swept(tmp_path):
  mgr = ck.CheckpointManager(tmp_path, keep=2)
  mgr.save(_state(1), 1)
  # What a writer killed mid-write leaves: a partial temporary file, never a final name.
  good = ck.save_checkpoint(tmp_path / "x", _state(2)).read_bytes()
  (tmp_path / "x").unlink()
  tmp = tmp_path / f".{mgr.path(2).name}.99999.tmp"
  tmp.write_bytes(good[: len(good) // 3])
  step, _ = ck.load_latest(tmp_path)
  assert step == 1 and tmp.exists()  # readers do not sweep
  ck.CheckpointManager(tmp_path)  # the writer does
  assert not tmp.exists()


_WRITER = textwrap.dedent(
  """
  import os, sys, time
  import torch
  from bitterwarp.trainer import checkpoint as ck

  directory, mode = sys.argv[1], sys.argv[2]
  mgr = ck.CheckpointManager(directory, keep=2)
  state = lambda step: {"w": torch.full((1 << 20,), float(step)), "step": step}
  mgr.save(state(1), 1)
  if mode == "hang_before_rename":
    real = os.fsync
    def hang(fd):
      print("ready", flush=True)
      time.sleep(600)
    os.fsync = hang
    mgr.save(state(2), 2)
  else:
    print("ready", flush=True)
    step = 2
    while True:
      mgr.save(state(step), step)
      step += 1
  """
)


def _run_writer(directory, mode):
  proc = subprocess.Popen(
    [sys.executable, "-c", _WRITER, str(directory), mode],
    stdout=subprocess.PIPE,
    stderr=subprocess.PIPE,
    text=True,
  )
  line = proc.stdout.readline()
  if line.strip() != "ready":
    _kill(proc)
    raise AssertionError(f"writer did not start: {line!r}")
  return proc


def _kill(proc):
  proc.send_signal(signal.SIGKILL)
  proc.communicate()  # reaps it and closes its pipes


def test_writer_killed_before_rename_leaves_no_corrupt_checkpoint(tmp_path):
  proc = _run_writer(tmp_path, "hang_before_rename")
  try:
    temps = list(tmp_path.glob(".ckpt-*.tmp"))
    assert len(temps) == 1 and temps[0].stat().st_size > 4 << 20  # fully written, not yet renamed
  finally:
    _kill(proc)
  mgr = ck.CheckpointManager(tmp_path, keep=2)
  assert [s for s, _ in mgr.checkpoints()] == [1]
  step, state = mgr.load_latest()
  assert step == 1 and torch.equal(state["w"], torch.full((1 << 20,), 1.0))
  assert not list(tmp_path.glob(".*.tmp"))


def test_writer_killed_at_random_times_never_leaves_corrupt_checkpoints(tmp_path):
  rng = np.random.default_rng(0)
  for trial in range(3):
    d = tmp_path / str(trial)
    proc = _run_writer(d, "loop")
    time.sleep(float(rng.uniform(0.05, 0.5)))
    _kill(proc)
    names = sorted(p.name for p in d.iterdir())
    finals = [p for p in d.iterdir() if not p.name.startswith(".")]
    assert finals, names
    for p in finals:
      ck.verify_checkpoint(p)  # every file under a final name is complete
    step, state = ck.load_latest(d)
    assert state["step"] == step and float(state["w"][-1]) == step

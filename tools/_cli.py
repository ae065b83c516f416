"""What the command-line tools share: a quiet start, the device line, flag aliases, one-line errors.

Not an entry point. `bitterwarp-train` and `bitterwarp-sweep` call `quiet_start()` before they
build anything, so that a CPU machine prints none of Warp's "CUDA driver not found", absl's
renderer lines or GLFW's "DISPLAY missing", and then one line of their own naming the device.
"""

from __future__ import annotations

import contextlib
import ctypes
import logging
import os
import sys
from collections.abc import Sequence
from pathlib import Path


class CliError(ValueError):
  """Bad input to a tool; printed as one line (`prog: error: ...`), exit code 2."""


def _cuda_driver_present() -> bool:
  for name in ("libcuda.so.1", "libcuda.so"):
    with contextlib.suppress(OSError):
      ctypes.CDLL(name)
      return True
  return False


@contextlib.contextmanager
def _stderr_to_devnull():
  """Silences file descriptor 2 (native code's fprintf too) within the block."""
  sys.stderr.flush()
  saved = os.dup(2)
  try:
    with open(os.devnull, "wb") as null:
      os.dup2(null.fileno(), 2)
    yield
  finally:
    os.dup2(saved, 2)
    os.close(saved)


def quiet_start() -> None:
  """Initializes Warp and sets up the libraries' logging without their start-up noise.

  Training renders nothing: MuJoCo's OpenGL backend is left off (`MUJOCO_GL=disable`, unless the
  environment sets one), so dm_control neither probes GLFW nor logs its choice; absl logs warnings
  only; Warp's banner is off, and on a machine without a CUDA driver its native warning about it
  is dropped (the device line says where the run goes instead).
  """
  os.environ.setdefault("MUJOCO_GL", "disable")
  logging.getLogger("absl").setLevel(logging.WARNING)
  import warp as wp

  wp.config.quiet = True
  if _cuda_driver_present():
    wp.init()
  else:
    with _stderr_to_devnull():
      wp.init()


def check_device(device: str, flag: str = "--device") -> None:
  """Raises `CliError` for a CUDA device that torch or Warp cannot see here."""
  if not device.startswith("cuda"):
    return
  import torch
  import warp as wp

  if not (torch.cuda.is_available() and wp.is_cuda_available()):
    raise CliError(f"{flag} {device}: no CUDA GPU is visible here (torch and Warp see none); use cpu or auto")
  if ":" in device:
    k = int(device.split(":", 1)[1])
    if k >= torch.cuda.device_count():
      raise CliError(f"{flag} {device}: only {torch.cuda.device_count()} CUDA device(s) here")


def device_line(device: str) -> str:
  """One line naming the device that runs (with the GPU's name)."""
  if device.startswith("cuda"):
    import torch

    return f"device: {device} ({torch.cuda.get_device_name(torch.device(device))})"
  return "device: cpu (no CUDA GPU in use)"


def check_out_dir(path: str | os.PathLike, flag: str) -> None:
  """Raises `CliError` when an output folder names a file (or lies under one)."""
  p = Path(path)
  for q in (p, *p.parents):
    if q.exists():
      if not q.is_dir():
        raise CliError(f"{flag} {p}: {q} is a file, not a folder; give a folder")
      return


def check_eval_points(total_steps: int, eval_interval: int, flags: str, allowed: bool) -> None:
  """Raises `CliError` when a run gives fewer evaluation points than the report scores."""
  from bitterwarp.trainer.config import SCORE_POINTS

  points = -(-total_steps // eval_interval)  # every interval, and the last step
  if points < SCORE_POINTS and not allowed:
    raise CliError(
      f"{flags} give {points} evaluation point(s) per agent; the report scores the mean of the last "
      f"{SCORE_POINTS}: lower the evaluation interval to at most {max(total_steps // SCORE_POINTS, 1)}, "
      f"or pass --allow-few-evals"
    )


def rename_deprecated(argv: Sequence[str], renames: dict[str, str], prog: str) -> list[str]:
  """argv with deprecated flags replaced by their new names, one warning line (stderr) for each."""
  out = []
  for a in argv:
    flag, eq, value = a.partition("=")
    if flag in renames:
      print(f"{prog}: warning: {flag} is deprecated, use {renames[flag]}", file=sys.stderr)
      a = renames[flag] + eq + value
    out.append(a)
  return out

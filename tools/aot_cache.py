"""Compiles a training run's CUDA kernels ahead of time, on a machine without a GPU.

    python -m tools.aot_cache --tasks mw-reach hopper-hop --arch 90 --out DIR

Warp compiles a kernel module the first time it is launched. On a fresh GPU machine MetaWorld's
modules took 100-220 s per task (2026-12-13, H100), and a GPU node may have no network to fetch
a cache from. Warp's NVRTC compiler needs no driver, and a module's hash depends on its code and
options (block size included), not on the device it was built on: a module compiled here for
`sm_<arch>` lands in the kernel cache under the name that a GPU's first launch looks for
(checked: mujoco_warp's `smooth` module compiled here is byte-identical to the one an H100
compiled).

So, per task, a short CPU training run creates every module and `wp.static` specialization that
the GPU run launches, while a wrapper around `wp.launch` / `wp.launch_tiled` records the block
sizes the launches ask for (Warp runs every CPU launch with block size 1). Then every module is
compiled for `sm_<arch>` at its default block size and at each recorded one. Kernels that only a
GPU path creates (a few of mujoco_warp's launch-shape branches) still compile on the GPU.

The new cache entries are packed as `warpcache-new.tar.xz.NN` pieces of 15 MB in `--out`; on the
GPU node, `cat DIR/warpcache-new.tar.xz.* | xz -d | tar -C ~/.cache -xf -` restores them.
"""

from __future__ import annotations

import collections
import concurrent.futures
import dataclasses
import io
import os
import subprocess
import tarfile
import tempfile
import time

import tyro


@dataclasses.dataclass(frozen=True)
class Args:
  tasks: tuple[str, ...] = ("hopper-hop",)
  """Tasks whose training kernels to compile."""
  arch: int = 90
  """CUDA architecture (90: H100 and H200)."""
  out: str = ""
  """Folder for the packed pieces of the new cache entries ('': compile only)."""
  threads: int = 2
  """Parallel compiles (NVRTC runs outside Warp's codegen lock)."""
  steps: int = 400
  """Env steps of each task's CPU run (one evaluation at the end, so every kernel runs)."""
  since: float = 0.0
  """Pack the entries compiled after this Unix time (0: this run's start), e.g. to join runs."""
  train: bool = True
  """Run each task's short training run (the kernels of `bitterwarp-train`)."""
  bench: bool = False
  """Also run `tools.bench`'s paths on each task (raw `mjw.step`, both noslip passes), so that a
  benchmark on the GPU compiles nothing either."""


class LaunchRecorder:
  """Wraps `wp.launch` and `wp.launch_tiled`; keeps each module's requested block sizes."""

  def __init__(self, wp):
    self.block_dims: dict[int, set] = collections.defaultdict(set)
    self._wp = wp
    self._launch, self._tiled = wp.launch, wp.launch_tiled

  def _record(self, kernel, block_dim):
    module = getattr(kernel, "module", None)
    if module is not None and block_dim is not None and block_dim > 0:
      self.block_dims[id(module)].add(int(block_dim))

  def __enter__(self):
    def launch(kernel, *args, **kwargs):
      self._record(kernel, kwargs.get("block_dim"))
      return self._launch(kernel, *args, **kwargs)

    def launch_tiled(kernel, *args, **kwargs):
      self._record(kernel, kwargs.get("block_dim"))
      return self._tiled(kernel, *args, **kwargs)

    self._wp.launch, self._wp.launch_tiled = launch, launch_tiled
    return self

  def __exit__(self, *exc):
    self._wp.launch, self._wp.launch_tiled = self._launch, self._tiled


def exercise(task: str, steps: int) -> None:
  """A short CPU run of the study's loop on `task`: world, resets, replay, update, metrics."""
  from bitterwarp.trainer.loop import TrainConfig, Trainer

  with tempfile.TemporaryDirectory(prefix="aot-") as out_dir:
    cfg = TrainConfig(
      task=task, configs=("none+none+none",), seeds=(0,), total_steps=steps, eval_interval=steps,
      eval_episodes=1, random_steps=steps // 2, device="cpu", name=f"aot-{task}", out_dir=out_dir,
      checkpoint_interval=10**9, log_interval=10**9, overest_states=1, overest_rollouts=2,
      hidden=(32, 32), batch_size=32, progress=False, tensorboard=False, val_every=4,
    )
    Trainer(cfg, resume=False).run()


def exercise_bench(task: str) -> None:
  """One tiny CPU run of `tools.bench` on `task`: the env step, raw `mjw.step` and the same-path
  physics, with mujoco_warp's noslip pass and the tiled one (where it applies)."""
  from bitterwarp.tools import bench

  bench.main(["--device", "cpu", "--tasks", task, "--nworlds", "2", "--steps", "1", "--repeats", "1",
              "--warmup", "1", "--skip-dm-control", "--no-uncaptured", "--noslip", "mujoco_warp", "tiled"])


def variants(wp, recorder: LaunchRecorder):
  """(module, block_dim) pairs to compile: every compilable module at its default block size
  and at each size its launches asked for."""
  from warp._src import context

  out = []
  for module in list(context.user_modules.values()):
    if not any(not k.is_generic or k.overloads for k in module.kernels.values()):
      continue  # nothing compilable (helpers, or generic kernels never instantiated)
    for bd in {None} | recorder.block_dims.get(id(module), set()):
      out.append((module, bd))
  return out


def compile_variant(wp, module, block_dim, arch: int) -> bool:
  """Compiles one variant into the kernel cache; False if it was there already."""
  module.get_module_hash(block_dim)  # resolves wp.static and caches this variant's options
  options = module.resolved_options[block_dim if block_dim is not None else module.options["block_dim"]]
  return module._compile(None, output_arch=arch, options=options)


def pack(cache_dir: str, since: float, arch: int, out: str) -> list[str]:
  """tar.xz of the module folders that gained a `sm_<arch>` binary after `since`, in 15 MB pieces."""
  names = []
  for entry in sorted(os.scandir(cache_dir), key=lambda e: e.name):
    if entry.is_dir():
      files = [f for f in os.scandir(entry.path) if f.is_file()]
      if any(f".sm{arch}." in f.name and f.stat().st_mtime >= since for f in files):
        names.append(entry.name)
  buf = io.BytesIO()
  version = os.path.basename(cache_dir)
  with tarfile.open(fileobj=buf, mode="w") as tar:
    for name in names:
      tar.add(os.path.join(cache_dir, name), arcname=f"warp/{version}/{name}")
  os.makedirs(out, exist_ok=True)
  for old in os.listdir(out):
    if old.startswith("warpcache-new.tar.xz."):
      os.remove(os.path.join(out, old))
  xz = subprocess.run(["xz", "-T0", "-6", "-c"], input=buf.getvalue(), capture_output=True, check=True).stdout
  pieces = []
  for i in range(0, len(xz), 15 * 2**20):
    path = os.path.join(out, f"warpcache-new.tar.xz.{i // (15 * 2**20):02d}")
    with open(path, "wb") as f:
      f.write(xz[i : i + 15 * 2**20])
    pieces.append(path)
  print(f"packed {len(names)} module folders: {len(xz) / 2**20:.1f} MB in {len(pieces)} piece(s) in {out}")
  return pieces


def main(argv: list[str] | None = None) -> None:
  args = tyro.cli(Args, args=argv)
  import warp as wp

  wp.init()
  t0 = time.time()
  with LaunchRecorder(wp) as recorder:
    for task in args.tasks:
      t = time.perf_counter()
      if args.train:
        exercise(task, args.steps)
      if args.bench:
        exercise_bench(task)
      print(f"{task}: CPU run done in {time.perf_counter() - t:.0f} s", flush=True)
  todo = variants(wp, recorder)
  print(f"compiling {len(todo)} module variants for sm_{args.arch} ({args.threads} at a time)", flush=True)
  t, built, failed = time.perf_counter(), 0, []
  with concurrent.futures.ThreadPoolExecutor(args.threads) as pool:
    futures = {pool.submit(compile_variant, wp, m, bd, args.arch): (m.name, bd) for m, bd in todo}
    for fut in concurrent.futures.as_completed(futures):
      try:
        built += bool(fut.result())
      except Exception as exc:  # a module this path cannot build: the GPU compiles it on first use
        failed.append(f"{futures[fut]}: {type(exc).__name__}: {str(exc)[:200]}")
  print(f"compiled {built} new, {len(todo) - built - len(failed)} cached, {len(failed)} failed, "
        f"in {time.perf_counter() - t:.0f} s", flush=True)
  for line in failed:
    print("  failed:", line)
  if args.out:
    pack(wp.config.kernel_cache_dir, args.since or t0, args.arch, args.out)


if __name__ == "__main__":
  main()

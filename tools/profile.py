"""Where one env step's time goes: a per-kernel table for one task at one world count.

Warp's activity timer records a captured graph as a single entry, so the table comes from
uncaptured steps (`World(..., capture=False)`), which launch the same kernels one by one:
- on CUDA, from Warp's activity timing (`wp.timing_begin(cuda_filter=wp.TIMING_ALL)`): GPU time
  of every kernel, memcpy and memset; the captured graph's time per step is shown beside it;
- on the CPU, where that timer records nothing, from host timing of every `wp.launch`,
  `wp.launch_tiled`, `wp.copy`, `array.zero_` and `array.fill_` (CPU launches run to completion
  before returning, so this is each kernel's real cost, including Warp's launch overhead).

Rows are aggregated by kernel name, per control step; "host / other" is the rest of the
measured step (Python, condition read-backs of `capture_while` / `capture_if`, ...).
As in tools/bench.py, one env step includes `world.random_actions()`.

    python -m tools.profile --task hopper-hop --nworld 16
    python -m tools.profile --task hopper-hop --nworld 4096 --trace trace.json   # CUDA
"""

from __future__ import annotations

import collections
import dataclasses
import faulthandler
import gc
import json
import pathlib
import re
import signal
import statistics
import sys
import time
from collections.abc import Sequence
from typing import Annotated

import tyro
import warp as wp

from bitterwarp import tasks as task_registry
from bitterwarp.kernels import noslip as noslip_lib
from bitterwarp.kernels import world as world_lib
from bitterwarp.tools import bench

CPU_NWORLD = 16
CUDA_NWORLD = 4096


@dataclasses.dataclass(frozen=True)
class Config:
  task: str = "hopper-hop"
  """task name (see `bitterwarp.tasks.names()`)"""
  nworld: Annotated[int, bench._hint("16 on the CPU, 4096 on CUDA")] = 0
  """number of worlds"""
  steps: int = 5
  """profiled control steps; the table is per step"""
  repeats: int = 5
  """rounds of `steps` steps, timed and profiled; medians over rounds are reported"""
  warmup: int = 3
  """untimed control steps before profiling (kernels compile on first use)"""
  device: Annotated[str | None, bench._hint("Warp's preferred device")] = None
  """Warp device, e.g. "cpu" or "cuda:0"."""
  seed: int = 0
  """seed of the worlds"""
  top: int = 0
  """show only the `top` most expensive rows (0: all)"""
  trace: pathlib.Path | None = None
  """write a Chrome trace (chrome://tracing, Perfetto) of the profiled steps: on CUDA from
  torch.profiler (CUPTI sees Warp's launches), on the CPU from the host launch timings"""
  out: pathlib.Path | None = None
  """write the results as JSON to this path"""
  noslip: str = "tiled"
  """noslip pass: "tiled" (`bitterwarp.kernels.noslip`, the World's default) or "mujoco_warp"
  (its own)"""


# ---------------------------------------------------------------------------------------------
# Recorders
# ---------------------------------------------------------------------------------------------

_HASH = re.compile(r"_[0-9a-f]{8}$")


def kernel_label(name: str) -> str:
  """A readable kernel name: `_f__locals__kernel_1a2b3c4d` -> `_f.kernel` (hash dropped)."""
  return _HASH.sub("", name).replace("__locals__", ".")


class HostLaunchTimer:
  """Times every Warp launch, copy and memset on the host (meaningful on the CPU device).

  Patches `wp.launch`, `wp.launch_tiled`, `wp.copy`, `wp.array.zero_` and `wp.array.fill_` while
  active; calls nested inside a timed one (Warp's own helpers) are not counted twice.

  Durations are this thread's CPU time (`time.thread_time`): Warp runs CPU kernels on the
  calling thread, and CPU time leaves out the preemptions of a shared machine, which wall time
  would scatter over random kernels.

  Attributes:
    records: (name, kind, wall start s, wall duration s, CPU duration s), in launch order.
  """

  def __init__(self):
    self.records: list[tuple[str, str, float, float, float]] = []
    self._depth = 0
    self._saved: list[tuple[object, str, object]] = []

  def _wrap(self, fn, kind: str, name_of):
    def timed(*args, **kwargs):
      if self._depth:
        return fn(*args, **kwargs)
      self._depth += 1
      t0, c0 = time.perf_counter(), time.thread_time()
      try:
        return fn(*args, **kwargs)
      finally:
        c1, t1 = time.thread_time(), time.perf_counter()
        self.records.append((name_of(args, kwargs), kind, t0, t1 - t0, c1 - c0))
        self._depth -= 1

    return timed

  def __enter__(self) -> HostLaunchTimer:
    def kernel_name(args, kwargs):
      return kernel_label((args[0] if args else kwargs["kernel"]).key)

    patches = [
      (wp, "launch", "kernel", kernel_name),
      (wp, "launch_tiled", "kernel", kernel_name),
      (wp, "copy", "memcpy", lambda a, k: "wp.copy"),
      (wp.array, "zero_", "memset", lambda a, k: "array.zero_"),
      (wp.array, "fill_", "memset", lambda a, k: "array.fill_"),
    ]
    for owner, attr, kind, name_of in patches:
      fn = getattr(owner, attr)
      self._saved.append((owner, attr, fn))
      setattr(owner, attr, self._wrap(fn, kind, name_of))
    return self

  def __exit__(self, *exc) -> None:
    for owner, attr, fn in reversed(self._saved):
      setattr(owner, attr, fn)
    self._saved.clear()


def _cuda_records(results: list) -> list[tuple[str, str, float]]:
  """(name, kind, ms) from `wp.timing_end()` results."""
  kinds = {
    wp.TIMING_KERNEL: "kernel",
    wp.TIMING_KERNEL_BUILTIN: "builtin",
    wp.TIMING_MEMCPY: "memcpy",
    wp.TIMING_MEMSET: "memset",
    wp.TIMING_GRAPH: "graph",
  }
  out = []
  for r in results:
    name = r.name
    for prefix in ("forward kernel ", "builtin kernel "):
      name = name.removeprefix(prefix)
    out.append((kernel_label(name), kinds.get(r.filter, "other"), r.elapsed))
  return out


def aggregate(rounds: Sequence[Sequence[tuple[str, str, float]]], steps: int, step_ms: float) -> list[dict]:
  """Rows {name, kind, count, total_ms, mean_us, pct} per control step, most expensive first.

  Args:
    rounds: per profiled round of `steps` steps, its (name, kind, ms) records. Each row's time is
      the median over rounds, so a preempted launch (shared CPU) does not dominate the table.
    steps: control steps per round.
    step_ms: the measured step time that `pct` refers to.
  """
  per_round: dict[tuple[str, str], list[list[float]]] = collections.defaultdict(lambda: [[] for _ in rounds])
  for i, records in enumerate(rounds):
    for name, kind, ms in records:
      per_round[(name, kind)][i].append(ms)
  rows = []
  for (name, kind), lists in per_round.items():
    total = statistics.median(sum(v) for v in lists) / steps
    count = statistics.median(len(v) for v in lists) / steps
    rows.append(
      {
        "name": name,
        "kind": kind,
        "count": count,
        "total_ms": total,
        "mean_us": 1e3 * total / count if count else 0.0,
        "pct": 100.0 * total / step_ms,
      }
    )
  return sorted(rows, key=lambda r: -r["total_ms"])


# ---------------------------------------------------------------------------------------------
# The profile
# ---------------------------------------------------------------------------------------------


def _progress(t0: float, what: str) -> None:
  """A line on stderr per phase, so a run cut short by a time limit still says where it was."""
  print(f"[profile {time.perf_counter() - t0:7.1f} s] {what}", file=sys.stderr, flush=True)


def profile_step(cfg: Config, argv: Sequence[str] | None = None) -> dict:
  """Profiles `cfg.steps` uncaptured env steps; returns the per-kernel table and step times."""
  start = time.perf_counter()
  device = bench.resolve_device(cfg.device)
  nworld = cfg.nworld or (CUDA_NWORLD if device.is_cuda else CPU_NWORLD)
  steps = max(cfg.steps, 1)
  task = task_registry.make(cfg.task)
  _progress(start, f"building an uncaptured world of {nworld}")
  world = world_lib.World(task, nworld, device=device.alias, seed=cfg.seed, capture=False)
  world.sync_every = 1 << 62  # the periodic host sync is not part of the kernel table
  _progress(start, f"uncaptured world of {nworld} built")
  bench.step_env(world, cfg.warmup)
  _progress(start, f"{cfg.warmup} warm-up steps")
  step_ms = 1e3 * bench.median_seconds(lambda: bench.step_env(world, steps), cfg.repeats, device) / steps
  _progress(start, f"uncaptured step {step_ms:.1f} ms")

  # rounds: per round, (name, kind, ms) records; clocks: per round, the step time in the
  # table's clock (CPU: thread CPU time; CUDA: wall); walls: per round, wall time.
  rounds, clocks, walls, trace_events = [], [], [], None
  for _ in range(max(cfg.repeats, 1)):
    if device.is_cuda:
      clock = "GPU time (wall for steps)"
      method = "wp.timing_begin(cuda_filter=wp.TIMING_ALL): GPU time per activity"
      wp.timing_begin(cuda_filter=wp.TIMING_ALL)
      t0 = time.perf_counter()
      bench.step_env(world, steps)
      results = wp.timing_end()
      walls.append(time.perf_counter() - t0)
      clocks.append(walls[-1])
      rounds.append(_cuda_records(results))
    else:
      clock = "thread CPU time"
      method = "host CPU time of each wp.launch / copy / memset (CPU launches are synchronous)"
      with HostLaunchTimer() as timer:
        wp.synchronize_device(device)
        t0, c0 = time.perf_counter(), time.thread_time()
        bench.step_env(world, steps)
        wp.synchronize_device(device)
        clocks.append(time.thread_time() - c0)
        walls.append(time.perf_counter() - t0)
      rounds.append([(name, kind, 1e3 * cpu) for name, kind, _, _, cpu in timer.records])
      trace_events = [
        {"name": n, "cat": k, "ph": "X", "ts": 1e6 * (t - t0), "dur": 1e6 * dt, "pid": 0, "tid": 0}
        for n, k, t, dt, _ in timer.records
      ]
    _progress(start, f"profiled round {len(rounds)}")

  if cfg.trace is not None:
    cfg.trace.parent.mkdir(parents=True, exist_ok=True)
    if device.is_cuda:
      _torch_trace(world, steps, cfg.trace)
    else:
      cfg.trace.write_text(json.dumps({"traceEvents": trace_events, "displayTimeUnit": "ms"}))
  del world
  gc.collect()  # a World holds reference cycles; free its device memory before the next one

  graph_step_ms = None
  if device.is_cuda:
    world = world_lib.World(task, nworld, device=device.alias, seed=cfg.seed)
    world.sync_every = 1 << 62
    bench.step_env(world, cfg.warmup)
    t = bench.median_seconds(lambda: bench.step_env(world, steps), cfg.repeats, device)
    graph_step_ms = 1e3 * t / steps
    _progress(start, f"captured step {graph_step_ms:.2f} ms")
    del world

  profiled_step_ms = 1e3 * statistics.median(clocks) / steps
  rows = aggregate(rounds, steps, profiled_step_ms)
  return {
    "env": bench.environment(device, argv, prog="bitterwarp-profile"),
    "config": {k: (str(v) if isinstance(v, pathlib.Path) else v) for k, v in dataclasses.asdict(cfg).items()},
    "task": cfg.task,
    "nworld": nworld,
    "n_substeps": int(task.spec.n_substeps),
    "steps": steps,
    "method": method,
    "clock": clock,
    "step_ms": step_ms,
    "graph_step_ms": graph_step_ms,
    "profiled_step_ms": profiled_step_ms,
    "profiled_wall_ms": 1e3 * statistics.median(walls) / steps,
    "profiled_ms": statistics.median(sum(ms for _, _, ms in records) for records in rounds) / steps,
    "launches_per_step": sum(r["count"] for r in rows),
    "rows": rows,
  }


def _torch_trace(world: world_lib.World, steps: int, path: pathlib.Path) -> None:
  """A Chrome trace of `steps` uncaptured env steps from torch.profiler (CPU + CUDA activity)."""
  from torch.profiler import ProfilerActivity, profile

  with profile(activities=[ProfilerActivity.CPU, ProfilerActivity.CUDA]) as prof:
    bench.step_env(world, steps)
    wp.synchronize_device(world.device)
  prof.export_chrome_trace(str(path))


def markdown(result: dict, top: int = 0) -> str:
  """The per-kernel table, then the step totals."""
  env = result["env"]
  step_ms = result["step_ms"]
  lines = [
    f"{result['task']}, {result['nworld']} worlds, {result['n_substeps']} substeps; "
    f"{env['device_name']} ({env['device']}); warp {env['warp']}, mujoco_warp {env['mujoco_warp']}",
    f"Per control step (incl. world.random_actions()), from {result['steps']} uncaptured steps: "
    f"{result['method']}.",
    f"Times: {result['clock']}, medians over {result['config']['repeats']} rounds; % of the profiled steps.",
    "",
  ]
  rows = result["rows"][:top] if top else result["rows"]
  table = [
    [
      f"`{r['name']}`",
      r["kind"],
      f"{r['count']:g}",
      f"{r['total_ms']:.4f}",
      f"{r['mean_us']:.1f}",
      f"{r['pct']:.1f}",
    ]
    for r in rows
  ]
  if top and len(result["rows"]) > top:
    rest = result["rows"][top:]
    table.append(
      [
        f"({len(rest)} more)",
        "",
        f"{sum(r['count'] for r in rest):g}",
        f"{sum(r['total_ms'] for r in rest):.4f}",
        "",
        f"{sum(r['pct'] for r in rest):.1f}",
      ]
    )
  wall = result["profiled_step_ms"]
  other = wall - result["profiled_ms"]
  table += [
    [
      "**profiled total**",
      "",
      f"{result['launches_per_step']:g}",
      f"{result['profiled_ms']:.4f}",
      "",
      f"{100 * result['profiled_ms'] / wall:.1f}",
    ],
    ["host / other", "", "", f"{other:.4f}", "", f"{100 * other / wall:.1f}"],
    [f"**profiled steps ({result['clock']})**", "", "", f"{wall:.4f}", "", "100.0"],
  ]
  if result["clock"] != "GPU time (wall for steps)":
    w = result["profiled_wall_ms"]
    table.append(["profiled steps (wall)", "", "", f"{w:.4f}", "", f"{100 * w / wall:.1f}"])
  pct = f"{100 * step_ms / wall:.1f}"
  table.append(["uncaptured step, not profiled (wall)", "", "", f"{step_ms:.4f}", "", pct])
  if result["graph_step_ms"] is not None:
    g = result["graph_step_ms"]
    table.append(["**captured graph step (wall)**", "", "", f"{g:.4f}", "", f"{100 * g / wall:.1f}"])
  header = ["kernel / activity", "kind", "count", "total ms", "mean us", "% of step"]
  lines.append(bench.markdown_table(header, table))
  return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
  """CLI entry point: prints the table; writes `--out` JSON and `--trace` Chrome trace; returns the exit
  code."""
  # Warp's init banner and module-load lines (log level INFO in 1.19) would mix into the table.
  wp.config.quiet = True
  wp.config.log_level = max(wp.config.log_level, wp.LOG_WARNING)
  # A run cut short by `timeout` (the GPU job's time boxes) prints where it was, then ends. To the
  # process's own stderr: a captured sys.stderr (pytest) has no file descriptor.
  if sys.__stderr__ is not None:
    faulthandler.register(signal.SIGTERM, file=sys.__stderr__, chain=True)
  cfg = tyro.cli(Config, args=argv, prog="bitterwarp-profile", description=__doc__.split("\n\n")[0])
  if cfg.task not in task_registry.names():
    raise SystemExit(
      f"bitterwarp-profile: error: unknown task {cfg.task!r}; valid: {', '.join(task_registry.names())}"
    )
  if cfg.noslip not in bench.NOSLIP_VARIANTS:
    raise SystemExit(f"bitterwarp-profile: error: --noslip takes one of {', '.join(bench.NOSLIP_VARIANTS)}")
  with noslip_lib.installed_as(cfg.noslip == "tiled"):
    result = profile_step(cfg, argv)
  print(markdown(result, cfg.top))
  if cfg.trace is not None:
    print(f"\nChrome trace: {cfg.trace}", file=sys.stderr)
  if cfg.out is not None:
    cfg.out.parent.mkdir(parents=True, exist_ok=True)
    cfg.out.write_text(json.dumps(result, indent=2) + "\n")
  return 0


if __name__ == "__main__":
  sys.exit(main())

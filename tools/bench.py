"""Throughput of the batched env step against raw mujoco_warp (and, on the CPU, C MuJoCo).

For every task and world count it measures:
- the env step: `World.step` (one captured Warp graph: a CUDA graph on GPUs, an APIC graph
  replayed in C++ on the CPU) *including* `world.random_actions()` (one small kernel launched
  before each step), with the periodic `sync()` kept out (its cost is reported on its own,
  amortized over the default sync interval);
- the same env step uncaptured (`World(..., capture=False)`, every kernel launched from Python),
  side by side: captured/uncaptured is what the graph buys (`--no-uncaptured` skips it);
- raw `mjw.step` of the same model and nworld (its own `mjw.make_data`, same nconmax/njmax,
  started from the env's initial states, random ctrl drawn before each timed repeat); one
  `mjw.step` captured in a graph and replayed with `wp.capture_launch`, as mujoco_warp's own
  benchmark does;
- the env's physics alone on its own trajectory: the same random actions and action mapping
  (ctrl clipping, or MetaWorld's mocap), then the task's substeps of `mjw.step`, on the world's
  own Data, one captured graph per control step, nothing else (no `step1`, task kernels,
  bookkeeping or resets). Unlike raw, it follows the states the env visits, so env/physics is
  the cost of what the env adds;
- the cost of refilling the initial-state pool: `world.sync()` after every world reset, and
  `task.sample_initial` on all slots;
- on the CPU, once per task: dm_control's `env.step` and raw `mujoco.mj_step` on the task's MjModel.

`--noslip mujoco_warp tiled` times every task whose model runs a noslip pass (dog) twice, side by
side: with mujoco_warp's own pass and with `bitterwarp.kernels.noslip`'s tiled factor.

Every timed region is warmed up first (kernels compile on first use), fenced by
`wp.synchronize_device`, repeated, and reported as the median.

    python -m tools.bench --tasks cartpole-swingup hopper-hop --nworlds 1 16 64 --out bench.json
"""

from __future__ import annotations

import dataclasses
import datetime
import gc
import importlib.metadata
import json
import os
import pathlib
import platform
import shlex
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from typing import Annotated

import mujoco
import mujoco_warp as mjw
import numpy as np
import torch
import tyro
import warp as wp

from bitterwarp import tasks as task_registry
from bitterwarp.kernels import noslip as noslip_lib
from bitterwarp.kernels import world as world_lib

CPU_NWORLDS = (1, 16, 64, 256)
CUDA_NWORLDS = (1024, 4096, 8192)
CPU_STEPS = 10
CUDA_STEPS = 100


def _hint(default: str):
  """A flag's "(default: ...)" in words, where its value is a placeholder for a rule (printed once)."""
  return tyro.conf.arg(help_behavior_hint=f"(default: {default})")


@dataclasses.dataclass(frozen=True)
class Config:
  tasks: Annotated[tuple[str, ...], _hint("every registered task")] = ()
  """task names (see `bitterwarp.tasks.names()`)"""
  nworlds: Annotated[tuple[int, ...], _hint("1 16 64 256 on the CPU, 1024 4096 8192 on CUDA")] = ()
  """world counts"""
  steps: Annotated[int, _hint("10 on the CPU, 100 on CUDA")] = 0
  """control steps per timed repeat; raw mjw.step runs steps x n_substeps physics steps per repeat"""
  repeats: int = 5
  """timed repeats; the median is reported"""
  warmup: int = 3
  """untimed control steps before timing (kernels compile on first use)"""
  device: Annotated[str | None, _hint("Warp's preferred device")] = None
  """Warp device, e.g. "cpu" or "cuda:0"."""
  uncaptured: bool = True
  """also time the env step uncaptured (`capture=False`) and report the graph's speedup"""
  skip_dm_control: bool = False
  """skip the CPU references (dm_control env.step and C mujoco.mj_step)"""
  reference_steps: int = 200
  """control steps per timed repeat of the CPU references"""
  seed: int = 0
  """seed of the worlds and of the random controls"""
  noslip: tuple[str, ...] = ("tiled",)
  """noslip passes to time, side by side: "tiled" (`bitterwarp.kernels.noslip`, the World's
  default) and/or "mujoco_warp" (its own), installed for the env, raw and physics columns alike;
  a task where the tiled pass does not apply (noslip_iterations 0, nv < noslip.MIN_NV) gets one
  "mujoco_warp" row"""
  out: pathlib.Path | None = None
  """write the results as JSON to this path"""


# ---------------------------------------------------------------------------------------------
# Shared helpers (also used by tools/profile.py)
# ---------------------------------------------------------------------------------------------


def resolve_device(device: str | None) -> wp.Device:
  """The Warp device to run on: `device`, or Warp's preferred one (CUDA when present)."""
  wp.init()
  return wp.get_device(device) if device else wp.get_preferred_device()


def environment(device: wp.Device, argv: Sequence[str] | None = None, prog: str = "bitterwarp-bench") -> dict:
  """Device name, package versions, date and command line, for a result file.

  Args:
    device: the Warp device measured.
    argv: the arguments `main` was called with; None: this process's command line.
    prog: the program name shown before `argv` when it is given.
  """

  def version(dist: str) -> str | None:
    try:
      return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
      return None

  command = shlex.join(sys.orig_argv) if argv is None else shlex.join([prog, *argv])
  env = {
    "device": device.alias,
    "device_name": device.name,
    "cpu": _cpu_model(),
    "cpu_count": os.cpu_count(),
    "load_average_1min": os.getloadavg()[0],
    "python": platform.python_version(),
    "warp": wp.__version__,
    "mujoco_warp": version("mujoco-warp"),
    "mujoco": mujoco.__version__,
    "torch": torch.__version__,
    "dm_control": version("dm-control"),
    "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
    "command": command,
  }
  return env


def _cpu_model() -> str:
  try:
    with open("/proc/cpuinfo") as f:
      for line in f:
        if line.startswith("model name"):
          return line.split(":", 1)[1].strip()
  except OSError:
    pass
  return platform.processor() or platform.machine()


def median_seconds(fn: Callable[[], object], repeats: int, device: wp.Device) -> float:
  """Median wall time of `fn()` over `repeats` calls, each fenced by device synchronization."""
  return median_times(fn, repeats, device)[0]


def median_times(fn: Callable[[], object], repeats: int, device: wp.Device) -> tuple[float, float]:
  """Median wall and median thread CPU time of `fn()` over `repeats` synchronized calls.

  On the CPU device everything runs on this thread, so CPU time is the work done, without the
  waits of a shared machine (wall / CPU time = how much of a core the run got).
  """
  walls, cpus = [], []
  for _ in range(max(repeats, 1)):
    wp.synchronize_device(device)
    t0, c0 = time.perf_counter(), time.thread_time()
    fn()
    wp.synchronize_device(device)
    cpus.append(time.thread_time() - c0)
    walls.append(time.perf_counter() - t0)
  return statistics.median(walls), statistics.median(cpus)


def step_env(world: world_lib.World, steps: int) -> None:
  """`steps` env steps, each with fresh random actions (what the benchmark calls one env step)."""
  for _ in range(steps):
    world.random_actions()
    world.step()


def fmt(x: float | None) -> str:
  """A rate or time for a table: thousands separators for big numbers, 3 digits for small."""
  if x is None or not np.isfinite(x):
    return "-"
  return f"{x:,.0f}" if abs(x) >= 100 else f"{x:.3g}"


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
  lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
  lines += ["| " + " | ".join(r) + " |" for r in rows]
  return "\n".join(lines)


# ---------------------------------------------------------------------------------------------
# Measurements
# ---------------------------------------------------------------------------------------------


def bench_world(task_name: str, nworld: int, device: wp.Device, cfg: Config) -> dict:
  """Env step, raw mjw.step and pool refill of one task at one world count."""
  steps = cfg.steps or (CUDA_STEPS if device.is_cuda else CPU_STEPS)
  task = task_registry.make(task_name)
  # on_overflow="raise": overflowing worlds are counted below, not reset mid-measurement.
  world = world_lib.World(task, nworld, device=device.alias, seed=cfg.seed, on_overflow="raise")
  # The periodic sync is timed on its own below; keep it out of the step loop.
  sync_every = world.sync_every
  world.sync_every = 1 << 62
  n_sub = world.n_substeps

  step_env(world, cfg.warmup)
  t_env, cpu_env = median_times(lambda: step_env(world, steps), cfg.repeats, device)
  t_env, cpu_env = t_env / steps, cpu_env / steps
  overflow_worlds = int(np.count_nonzero(world.sticky_overflow.numpy() & int(world_lib.BUFFER_OVERFLOW)))

  uncaptured = _bench_uncaptured(task, nworld, steps, device, cfg) if cfg.uncaptured else None
  raw = _bench_raw(world, steps * n_sub, device, cfg)
  physics = _bench_physics(world, steps, device, cfg)

  # Pool refill: every slot stale, as after all worlds reset.
  with wp.ScopedDevice(device):
    world.sticky_overflow.zero_()  # measured above; sync() would raise on it
    all_slots = wp.ones(nworld, dtype=bool)

    def sync():
      world.pool_stale.fill_(1)
      world.sync()

    sync()
    t_sync = median_seconds(sync, cfg.repeats, device)
    task.sample_initial(world, all_slots, 1)
    t_sample = median_seconds(lambda: task.sample_initial(world, all_slots, 1), cfg.repeats, device)

  env_ctrl = nworld / t_env
  env_phys = env_ctrl * n_sub
  return {
    "task": task_name,
    "nworld": nworld,
    "n_substeps": n_sub,
    "steps": steps,
    "repeats": cfg.repeats,
    "env_step_ms": t_env * 1e3,
    "env_step_thread_cpu_ms": cpu_env * 1e3,
    "env_ctrl_steps_per_s": env_ctrl,
    "env_phys_steps_per_s": env_phys,
    "raw_step_ms": raw["step_s"] * 1e3,
    "raw_step_thread_cpu_ms": raw["cpu_s"] * 1e3,
    "raw_phys_steps_per_s": raw["phys_steps_per_s"],
    "env_over_raw": env_phys / raw["phys_steps_per_s"],
    "physics_phys_steps_per_s": physics["phys_steps_per_s"],
    "env_over_physics": env_phys / physics["phys_steps_per_s"],
    "sync_ms": t_sync * 1e3,
    "sample_initial_ms": t_sample * 1e3,
    "sync_every": sync_every,
    "sync_amortized_us_per_ctrl_step": t_sync * 1e6 / sync_every,
    "sync_amortized_fraction": t_sync / sync_every / t_env,
    "overflow_worlds": overflow_worlds,
    "raw_overflow_worlds": raw["overflow_worlds"],
    **(
      {"env_uncaptured_step_ms": uncaptured * 1e3, "capture_speedup": uncaptured / t_env}
      if uncaptured is not None
      else {}
    ),
  }


def _bench_uncaptured(task, nworld: int, steps: int, device: wp.Device, cfg: Config) -> float:
  """Seconds per env step of the same world built with `capture=False` (the module docstring)."""
  world = world_lib.World(task, nworld, device=device.alias, seed=cfg.seed, capture=False)
  world.sync_every = 1 << 62
  step_env(world, cfg.warmup)
  wall, _ = median_times(lambda: step_env(world, steps), cfg.repeats, device)
  return wall / steps


@wp.kernel(enable_backward=False)
def _advance_steps(
  # Data out:
  steps_out: wp.array(dtype=int),  # (nworld,)
):
  worldid = wp.tid()
  steps_out[worldid] = steps_out[worldid] + 1


def _bench_physics(world: world_lib.World, steps: int, device: wp.Device, cfg: Config) -> dict:
  """The env's action path and substeps on its own Data (see the module docstring)."""
  m, d, n = world.m, world.d, world.nworld
  apply_action = getattr(world.task, "apply_action", None)

  def body():
    world.random_actions()  # keyed by the step counter, advanced below: a fresh action each step
    if apply_action is not None:
      apply_action(world)
    elif world.mjm.nu:
      wp.launch(
        world_lib._set_ctrl, dim=(n, world.mjm.nu), inputs=[world.ctrlrange, world.actions], outputs=[d.ctrl]
      )
    for _ in range(world.n_substeps):
      mjw.step(m, d)
    wp.launch(_advance_steps, dim=n, outputs=[world.steps])

  with wp.ScopedDevice(device):
    body()
    with wp.ScopedCapture(device=device) as cap:
      body()
    graph = cap.graph
    one = lambda: wp.capture_launch(graph)

    def run():
      for _ in range(steps):
        one()

    wall, cpu = median_times(run, cfg.repeats, device)
  step_s = wall / steps / world.n_substeps
  return {"step_s": step_s, "cpu_s": cpu / steps / world.n_substeps, "phys_steps_per_s": n / step_s}


def _bench_raw(world: world_lib.World, nsteps: int, device: wp.Device, cfg: Config) -> dict:
  """Raw `mjw.step` on the world's model with its own Data, from the world's initial states."""
  mjm, m, n = world.mjm, world.m, world.nworld
  rng = np.random.default_rng(cfg.seed)
  lo_hi = world.ctrlrange.numpy()
  lo = np.where(np.isfinite(lo_hi[:, 0]), lo_hi[:, 0], -1.0)
  hi = np.where(np.isfinite(lo_hi[:, 1]), lo_hi[:, 1], 1.0)
  with wp.ScopedDevice(device):
    d = mjw.make_data(mjm, nworld=n, nconmax=world.nconmax, njmax=world.njmax)
    for name in ("qpos", "qvel", "act"):
      if getattr(d, name).size:
        wp.copy(getattr(d, name), getattr(world.d, name))
    ctrl = wp.zeros_like(d.ctrl)

    def new_ctrl():
      if mjm.nu:
        ctrl.assign(rng.uniform(lo, hi, size=(n, mjm.nu)).astype(np.float32))
        wp.copy(d.ctrl, ctrl)

    new_ctrl()
    for _ in range(cfg.warmup):
      mjw.step(m, d)  # compiles; the capture below needs loaded modules
    with wp.ScopedCapture(device=device) as cap:
      mjw.step(m, d)
    graph = cap.graph
    one = lambda: wp.capture_launch(graph)

    def run():
      for _ in range(nsteps):
        one()

    walls, cpus = [], []
    for _ in range(max(cfg.repeats, 1)):
      new_ctrl()  # outside the timed region
      wall, cpu = median_times(run, 1, device)
      walls.append(wall)
      cpus.append(cpu)
    step_s = statistics.median(walls) / nsteps
    # Worlds whose last step overflowed a buffer (mujoco_warp sets d.overflow per step).
    overflow = int(np.count_nonzero(d.overflow.numpy() & int(world_lib.BUFFER_OVERFLOW)))
  cpu_s = statistics.median(cpus) / nsteps
  return {"step_s": step_s, "cpu_s": cpu_s, "phys_steps_per_s": n / step_s, "overflow_worlds": overflow}


def bench_reference(task_name: str, cfg: Config) -> dict:
  """dm_control's `env.step` and C `mujoco.mj_step` of one task, single-threaded on the CPU."""
  task = task_registry.make(task_name)
  domain, name = getattr(task, "DOMAIN", ""), getattr(task, "TASK", "")
  rng = np.random.default_rng(cfg.seed)
  out: dict = {"task": task_name}
  n_sub = int(task.spec.n_substeps)
  steps = cfg.reference_steps
  if domain and name:
    from dm_control import suite

    # A fresh env: stepping the cached reference env would move its random state.
    env = suite.load(domain, name, task_kwargs={"random": cfg.seed})
    spec = env.action_spec()
    actions = rng.uniform(spec.minimum, spec.maximum, size=(steps, *spec.shape))
    env.reset()
    for a in actions[: cfg.warmup]:
      env.step(a)

    def run_env():
      for a in actions:
        env.step(a)

    t, cpu = median_times(run_env, cfg.repeats, wp.get_device("cpu"))
    t, cpu = t / steps, cpu / steps
    out["dm_control_ctrl_steps_per_s"] = 1.0 / t
    out["dm_control_phys_steps_per_s"] = n_sub / t
    out["dm_control_thread_cpu_us_per_ctrl_step"] = 1e6 * cpu

  mjm = task.mj_model()
  data = mujoco.MjData(mjm)
  mujoco.mj_resetData(mjm, data)
  lo, hi = mjm.actuator_ctrlrange[:, 0], mjm.actuator_ctrlrange[:, 1]
  limited = mjm.actuator_ctrllimited.astype(bool)
  lo, hi = np.where(limited, lo, -1.0), np.where(limited, hi, 1.0)
  nsteps = steps * n_sub
  data.ctrl[:] = rng.uniform(lo, hi)
  for _ in range(cfg.warmup):
    mujoco.mj_step(mjm, data)

  def run_mj():
    data.ctrl[:] = rng.uniform(lo, hi)
    for _ in range(nsteps):
      mujoco.mj_step(mjm, data)

  t, cpu = median_times(run_mj, cfg.repeats, wp.get_device("cpu"))
  out["mj_step_phys_steps_per_s"] = nsteps / t
  out["mj_step_thread_cpu_us_per_step"] = 1e6 * cpu / nsteps
  return out


def run(
  cfg: Config,
  argv: Sequence[str] | None = None,
  log: Callable[[str], None] | None = None,
  save: Callable[[dict], None] | None = None,
) -> dict:
  """Runs the whole benchmark; returns {"env": ..., "rows": [...], "reference": [...]}.

  `save`, if given, gets the result so far after every row, so a run stopped part-way keeps the
  rows it finished.
  """
  device = resolve_device(cfg.device)
  names = list(cfg.tasks) or task_registry.names()
  unknown = [n for n in names if n not in task_registry.names()]
  if unknown:
    raise KeyError(f"unknown tasks {unknown}; valid tasks: {', '.join(task_registry.names())}")
  nworlds = list(cfg.nworlds) or list(CUDA_NWORLDS if device.is_cuda else CPU_NWORLDS)
  bad = [v for v in cfg.noslip if v not in NOSLIP_VARIANTS]
  if bad or not cfg.noslip:
    raise ValueError(f"--noslip takes {' and/or '.join(NOSLIP_VARIANTS)}, got {list(cfg.noslip)}")
  log = log or (lambda s: print(s, file=sys.stderr, flush=True))
  result = {"env": environment(device, argv), "config": _jsonable(dataclasses.asdict(cfg)), "rows": []}
  result["reference"] = []
  for name in names:
    # Where the tiled pass does not apply it is mujoco_warp's: one row, under that name.
    variants = [v for v in cfg.noslip if v == "mujoco_warp" or _tiled_applies(name)] or ["mujoco_warp"]
    for n in nworlds:
      for variant in variants:
        t0 = time.perf_counter()
        with noslip_lib.installed_as(variant == "tiled"):
          row = bench_world(name, n, device, cfg)
        row["noslip"] = variant
        gc.collect()  # a World holds reference cycles; free its device memory before the next one
        result["rows"].append(row)
        phys = row.get("env_over_physics", float("nan"))
        log(
          f"{name} nworld={n} noslip={variant}: env {fmt(row['env_phys_steps_per_s'])} phys steps/s, "
          f"env/raw {row['env_over_raw']:.2f}, env/physics {phys:.2f} ({time.perf_counter() - t0:.0f} s)"
        )
        if save is not None:
          save(result)
    if device.is_cpu and not cfg.skip_dm_control:
      result["reference"].append(bench_reference(name, cfg))
  return result


NOSLIP_VARIANTS = ("mujoco_warp", "tiled")


def _tiled_applies(name: str) -> bool:
  """Whether the tiled noslip pass changes anything for the task's model."""
  mjm = task_registry.make(name).mj_model()
  return mjm.opt.noslip_iterations > 0 and mjm.nv >= noslip_lib.MIN_NV


def _jsonable(d: dict) -> dict:
  return {k: (str(v) if isinstance(v, pathlib.Path) else v) for k, v in d.items()}


def markdown(result: dict) -> str:
  """The results as Markdown tables (env vs raw, then the CPU references if any)."""
  env = result["env"]
  lines = [
    f"Device: {env['device_name']} ({env['device']}); warp {env['warp']}, mujoco_warp {env['mujoco_warp']}, "
    f"mujoco {env['mujoco']}, torch {env['torch']}; {env['date']}",
    "",
    "Env step = `World.step` incl. `world.random_actions()`, periodic sync excluded (see sync columns). "
    "Physics steps/s = worlds x control steps/s x substeps. Rates are wall-clock medians.",
    "",
  ]
  if env["device"] == "cpu":
    lines[-1:-1] = [
      f"CPU, 1-minute load average {env['load_average_1min']:.1f} on {env['cpu_count']} cores; core share = "
      "thread CPU time / wall time of the env step (below 1: the run waited for a core).",
    ]
  header = [
    "task",
    "nworld",
    "substeps",
    "env ctrl steps/s",
    "env phys steps/s",
    "raw mjw phys steps/s",
    "env/raw",
    "same-path physics phys steps/s",
    "env/physics",
    "sync ms",
    "sample_initial ms",
    "sync us/ctrl step",
  ]
  with_unc = any("capture_speedup" in r for r in result["rows"])
  if with_unc:
    header += ["uncaptured env ms", "captured/uncaptured speedup"]
  on_cpu = env["device"] == "cpu"
  if on_cpu:
    header.append("core share")
  rows = []
  for r in result["rows"]:
    flag = " (overflow!)" if r["overflow_worlds"] or r["raw_overflow_worlds"] else ""
    if r.get("noslip", "mujoco_warp") != "mujoco_warp":
      flag = f" [noslip {r['noslip']}]" + flag
    rows.append(
      [
        r["task"] + flag,
        str(r["nworld"]),
        str(r["n_substeps"]),
        fmt(r["env_ctrl_steps_per_s"]),
        fmt(r["env_phys_steps_per_s"]),
        fmt(r["raw_phys_steps_per_s"]),
        f"{r['env_over_raw']:.2f}",
        fmt(r.get("physics_phys_steps_per_s")),
        f"{r['env_over_physics']:.2f}" if "env_over_physics" in r else "",
        fmt(r["sync_ms"]),
        fmt(r["sample_initial_ms"]),
        f"{fmt(r['sync_amortized_us_per_ctrl_step'])} (every {r['sync_every']})",
      ]
      + (
        [fmt(r.get("env_uncaptured_step_ms")), f"{r.get('capture_speedup', float('nan')):.2f}"]
        if with_unc
        else []
      )
      + ([f"{r['env_step_thread_cpu_ms'] / r['env_step_ms']:.2f}"] if on_cpu else [])
    )
  lines.append(markdown_table(header, rows))
  if result.get("reference"):
    lines += ["", "CPU references, one world, single thread:", ""]
    ref_rows = [
      [
        r["task"],
        fmt(r.get("dm_control_ctrl_steps_per_s")),
        fmt(r.get("dm_control_phys_steps_per_s")),
        fmt(r["mj_step_phys_steps_per_s"]),
      ]
      for r in result["reference"]
    ]
    header = ["task", "dm_control env.step ctrl steps/s", "dm_control phys steps/s", "mj_step phys steps/s"]
    lines.append(markdown_table(header, ref_rows))
  return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
  """CLI entry point: prints the Markdown table and writes the `--out` JSON; returns the exit code."""
  # Warp's init banner and module-load lines (log level INFO in 1.19) would mix into the table.
  wp.config.quiet = True
  wp.config.log_level = max(wp.config.log_level, wp.LOG_WARNING)
  cfg = tyro.cli(Config, args=argv, prog="bitterwarp-bench", description=__doc__.split("\n\n")[0])
  unknown = [n for n in cfg.tasks if n not in task_registry.names()]
  if unknown:  # as `run` says it, but as one line
    raise SystemExit(
      f"bitterwarp-bench: error: unknown tasks {unknown}; valid: {', '.join(task_registry.names())}"
    )
  save = None
  if cfg.out is not None:
    cfg.out.parent.mkdir(parents=True, exist_ok=True)

    def save(result: dict) -> None:
      cfg.out.write_text(json.dumps(result, indent=2) + "\n")

  try:
    result = run(cfg, argv, save=save)
  except ValueError as e:
    raise SystemExit(f"bitterwarp-bench: {e}") from None
  print(markdown(result))
  if save is not None:
    save(result)
  return 0


if __name__ == "__main__":
  sys.exit(main())

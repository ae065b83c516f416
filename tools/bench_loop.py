"""The training iteration, part by part, beside the world step alone: the loop's benchmark.

    python -m tools.bench_loop --device cuda                     # hopper-hop, 10 seeds, RR 2
    python -m tools.bench_loop --device cuda --configs '*' --seeds 0 1 2 3 4 --variants concurrent
    python -m tools.bench_loop --device cpu --hidden 64 64 --batch-size 64 --seeds 0 1 --iters 20

For one population (a task, configs x seeds, one world per agent, the study's network and batch
sizes unless told otherwise) and each variant of the loop (`--variants`), a fresh `Trainer` is
built and run through its random phase into the policy phase, and this is measured:
- the build, the random phase (ms per iteration), the first policy iteration (graph capture and,
  with `compile`, the compile) and one evaluation point, each on its own;
- the policy iteration as the loop runs it (`Trainer._iteration`, median of `--repeats` spans of
  `--iters` iterations, the device synchronized at both ends), its agent env-steps/s and
  agent-updates/s, and the host's time to issue it (well under the iteration: the GPU sets the
  pace, and launching fewer graphs per iteration would not help);
- each part of it alone, replayed `--iters` times back to back: act, world step, store (with
  TOP's bandit), the RR x E updates (with the schedules), and the validation worlds' act, step and
  store (with `val_every = 1` they are rows of the training World, so their step is the world
  step's). Their sum against the iteration says how much of it overlaps;
- the kernels each part launches: CUDA kernels counted by torch's profiler on a GPU (the world
  step's solver loop runs as often as the state needs); on the CPU the op counts of
  `tools.op_count` (torch ops and Warp launches);
- the floor: a `World` of the population's worlds stepped alone with fixed actions, in the same run.

A variant is a `+`-joined list of loop settings: `serial` (every part on one stream),
`concurrent` (`TrainConfig.concurrent`, the default), `overlap` (`overlap_updates`, a labelled
departure), `compile` (`compile_update`), `eager` (no CUDA graphs), `ownval` (the validation
worlds in a `World` of their own: `shared_val_world`) and `tf32` (`tf32_matmuls`, a labelled
departure).
Every row prints the settings it really ran with.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import statistics
import sys
import tempfile
import time

import torch
import tyro
import warp as wp

from bitterwarp import tasks
from bitterwarp.kernels.world import World
from bitterwarp.trainer import loop, sweep

# Variant words and the `TrainConfig` fields they set.
VARIANT_FLAGS = {
  "serial": {"concurrent": False},
  "concurrent": {"concurrent": True},
  "overlap": {"overlap_updates": True},
  "compile": {"compile_update": True},
  "eager": {"cuda_graphs": False},
  "tf32": {"tf32_matmuls": True},
  "ownval": {"shared_val_world": False},
}
PARTS = ("act", "world_step", "store", "updates", "val_step")


@dataclasses.dataclass(frozen=True)
class Args:
  task: str = "hopper-hop"
  """Task (`bitterwarp.tasks.names()`)."""
  configs: tuple[str, ...] = ("none+none+none",)
  """Config names or fnmatch patterns ('*': all 80)."""
  seeds: tuple[int, ...] = tuple(range(10))
  """Seeds; P = configs x seeds agents."""
  rr: int = 2
  """Replay ratio (updates per env step of an agent)."""
  worlds_per_agent: int = 1
  """Training worlds per agent (the study: 1)."""
  hidden: tuple[int, ...] = (256, 256)
  """Hidden widths (the study: 256, 256)."""
  batch_size: int = 256
  """Transitions per agent per update (the study: 256)."""
  val_every: int = 1
  """Iterations per validation-world step (`TrainConfig.val_every`)."""
  variants: tuple[str, ...] = ("serial+ownval", "concurrent", "concurrent+compile", "overlap+compile")
  """Loop variants, each a `+`-joined list of serial, concurrent, overlap, compile, eager."""
  iters: int = 200
  """Iterations per timed span (whole iterations, and each part alone)."""
  repeats: int = 3
  """Timed spans of whole iterations (the median is reported)."""
  random_iters: int = 50
  """Timed random-phase iterations (after 3 untimed ones)."""
  capacity: int = 100_000
  """Replay slots per agent (the study's 1M would not fit a large population with no gain here)."""
  evaluate: bool = True
  """Time one evaluation point (the loop's default episodes and overestimation rollouts)."""
  kernels: bool = True
  """Count the kernels (CUDA) or ops (CPU) of each part."""
  device: str = "cuda"
  """"cuda", "cuda:k" or "cpu"."""
  out: str = ""
  """JSON file for the results ('': none)."""


class BenchError(ValueError):
  """Bad arguments, reported as one line."""


def variant_settings(variant: str) -> dict:
  """The `TrainConfig` fields of a variant name such as 'concurrent+compile'."""
  out = {}
  for word in variant.split("+"):
    if word not in VARIANT_FLAGS:
      raise BenchError(f"unknown variant word {word!r} in {variant!r}; valid: {', '.join(VARIANT_FLAGS)}")
    out.update(VARIANT_FLAGS[word])
  if "concurrent" not in out:
    out["concurrent"] = True
  return out


def check_device(device: str) -> None:
  if torch.device(device).type == "cuda":
    wp.init()
    if not torch.cuda.is_available() or not wp.is_cuda_available():
      raise BenchError(f"--device {device}: no CUDA device here (torch or Warp sees none); use --device cpu")


def train_config(args: Args, variant: str, out_dir: str) -> loop.TrainConfig:
  """The run a variant measures (raises ValueError on a bad task, config or size)."""
  E = args.worlds_per_agent
  random_steps = E * (3 + args.random_iters)
  return loop.TrainConfig(
    task=args.task,
    configs=tuple(sweep.expand_configs(args.configs)),
    seeds=args.seeds,
    replay_ratio=args.rr,
    total_steps=10**9,  # the bench calls the iterations itself: no end, evaluation or checkpoint
    worlds_per_agent=E,
    random_steps=random_steps,
    replay_capacity=args.capacity,
    val_capacity=args.capacity,
    val_every=args.val_every,
    hidden=args.hidden,
    batch_size=args.batch_size,
    device=args.device,
    out_dir=out_dir,
    progress=False,
    tensorboard=False,
    **variant_settings(variant),
  )


def _sync(device) -> None:
  if torch.device(device).type == "cuda":
    torch.cuda.synchronize(device)


def _spans(fn, device, n: int) -> tuple[float, float]:
  """(host, wall) seconds of n calls of fn: until the last call returned, and until the device
  finished too (synchronized before and after). Host well under wall: the device sets the pace."""
  _sync(device)
  t0 = time.perf_counter()
  for _ in range(n):
    fn()
  host = time.perf_counter() - t0
  _sync(device)
  return host, time.perf_counter() - t0


def _seconds(fn, device, n: int) -> float:
  """Wall seconds of n calls of fn, the device synchronized before and after."""
  return _spans(fn, device, n)[1]


def part_fns(tr: loop.Trainer) -> dict:
  """Each part of a policy iteration as a call that runs it alone (on the trainer's stream)."""
  g, cfg = tr._g, tr.cfg
  n_upd = tr.E * cfg.replay_ratio

  def store():
    g["store_train"]()
    g["observe_returns"]()

  def updates():
    if cfg.overlap_updates:
      g["snapshot"]()
    tr._updates(n_upd)

  def val_step():  # with one World for both sides, its step is the world step's
    g["act_val_policy"]()
    if tr.val_world is not tr.world:
      tr.val_world.step()
    g["store_val"]()

  return {
    "act": g["act_train_policy"],
    "world_step": tr.world.step,
    "store": store,
    "updates": updates,
    "val_step": val_step,
  }


def count_part_kernels(tr: loop.Trainer, fns: dict) -> dict[str, int | None]:
  """Kernels per part: CUDA kernels of one call (torch.profiler), or the CPU's op counts."""
  if torch.device(tr.device).type != "cuda":
    if tr.cfg.compile_update:  # compiled CPU code is C++ loops, which no op count sees
      return {}
    from bitterwarp.tools import op_count

    with op_count.hashes_as_one():
      out = {k: op_count.count_torch(fns[k]) for k in ("act", "store", "updates")}
      out["world_step"] = op_count.count_warp(lambda: op_count.step_uncaptured(tr.world))
      g = tr._g
      out["val_step"] = op_count.count_torch(g["act_val_policy"]) + op_count.count_torch(g["store_val"])
      if tr.val_world is not tr.world:
        out["val_step"] += op_count.count_warp(lambda: op_count.step_uncaptured(tr.val_world))
    return out
  from torch.profiler import ProfilerActivity, profile

  out = {}
  for k, fn in fns.items():
    try:
      with profile(activities=[ProfilerActivity.CUDA]) as prof:
        fn()
        _sync(tr.device)
    except Exception as e:  # noqa: BLE001 (no CUPTI: the timings stand without counts)
      print(f"kernel count of {k} failed: {type(e).__name__}: {e}", file=sys.stderr)
      out[k] = None
      continue
    out[k] = sum(
      1
      for e in prof.events()
      if e.device_type == torch.autograd.DeviceType.CUDA
      and not e.name.lower().startswith(("memcpy", "memset"))
    )
  return out


def floor_ms(args: Args, nworld: int) -> float:
  """ms per step of a `World` of nworld worlds alone (fixed random actions, captured step)."""
  world = World(tasks.make(args.task), nworld, device=args.device, seed=0)
  act = world.random_actions().clone()
  world.step(act)
  world.step(act)
  s = statistics.median(
    _seconds(lambda: world.step(act), args.device, args.iters) for _ in range(args.repeats)
  )
  return 1e3 * s / args.iters


def measure(args: Args, variant: str, root: str) -> dict:
  """Builds a fresh trainer for one variant and measures it (see the module docstring)."""
  dev = args.device
  _sync(dev)
  t0 = time.perf_counter()
  tr = loop.Trainer(train_config(args, variant, f"{root}/{variant}"), resume=False)
  _sync(dev)
  build_s = time.perf_counter() - t0
  cfg, P, E = tr.cfg, tr.P, tr.E
  for _ in range(3):
    tr._iteration()
  random_ms = 1e3 * _seconds(tr._iteration, dev, args.random_iters) / args.random_iters
  assert tr.steps_done >= cfg.random_steps, "the bench should be in the policy phase now"
  first_policy_s = _seconds(tr._iteration, dev, 1)
  for _ in range(3):  # the remaining graph captures (Graphed captures at its third call)
    tr._iteration()
  timed = [_spans(tr._iteration, dev, args.iters) for _ in range(args.repeats)]
  spans = [w for _, w in timed]
  it_ms = 1e3 * statistics.median(spans) / args.iters
  host_ms = 1e3 * statistics.median(h for h, _ in timed) / args.iters
  fns = part_fns(tr)
  parts = {k: 1e3 * _seconds(fn, dev, args.iters) / args.iters for k, fn in fns.items()}
  kernels = count_part_kernels(tr, fns) if args.kernels else {}
  eval_s = _seconds(tr.evaluate, dev, 1) if args.evaluate else float("nan")
  n_upd = E * cfg.replay_ratio
  return {
    "variant": variant,
    "settings": {
      "task": cfg.task,
      "P": P,
      "groups": len(tr.groups),
      "worlds_per_agent": E,
      "hidden": list(cfg.hidden),
      "batch_size": cfg.batch_size,
      "replay_ratio": cfg.replay_ratio,
      "val_every": cfg.val_every,
      "concurrent": cfg.concurrent,
      "overlap_updates": cfg.overlap_updates,
      "compile_update": cfg.compile_update,
      "tf32_matmuls": cfg.tf32_matmuls,
      "cuda_graphs": cfg.cuda_graphs,
      "shared_val_world": tr.val_world is tr.world,
    },
    "build_s": build_s,
    "random_iteration_ms": random_ms,
    "first_policy_iteration_s": first_policy_s,
    "iteration_ms": it_ms,
    "iteration_spans_ms": [1e3 * s / args.iters for s in spans],
    "host_ms": host_ms,
    "parts_ms": parts,
    "parts_sum_ms": sum(parts.values()) if cfg.val_every == 1 else sum(parts.values()) - parts["val_step"],
    "update_ms": parts["updates"] / n_upd,
    "kernels": kernels,
    "eval_s": eval_s,
    "agent_env_steps_per_s": P * E / (it_ms / 1e3),
    "agent_updates_per_s": P * n_upd / (it_ms / 1e3),
    "fallbacks": tr.fallbacks(),
  }


def table(rows: list[dict], floor: float) -> str:
  """The results as markdown: one row per variant, then the kernels and the one-off costs."""
  lines = [
    "| variant | iteration ms | x floor | act | world step | store | updates | val step | sum of parts "
    "| agent env-steps/s | agent-updates/s |",
    "|---|---|---|---|---|---|---|---|---|---|---|",
  ]
  for r in rows:
    p = r["parts_ms"]
    lines.append(
      f"| {r['variant']} | {r['iteration_ms']:.3f} | {r['iteration_ms'] / floor:.2f} | "
      + " | ".join(f"{p[k]:.3f}" for k in PARTS)
      + f" | {r['parts_sum_ms']:.3f} | {r['agent_env_steps_per_s']:,.0f} | {r['agent_updates_per_s']:,.0f} |"
    )
  lines += [
    "",
    "| variant | kernels: act | world step | store | updates | val step |",
    "|---|---|---|---|---|---|",
  ]
  for r in rows:
    k = r["kernels"]
    lines.append(f"| {r['variant']} | " + " | ".join(str(k.get(n, "")) for n in PARTS) + " |")
  lines += [
    "",
    "| variant | host ms/iteration | build s | random-phase ms/iteration | first policy iteration s "
    "| evaluation s | fell back to eager |",
    "|---|---|---|---|---|---|---|",
  ]
  for r in rows:
    lines.append(
      f"| {r['variant']} | {r['host_ms']:.3f} | {r['build_s']:.1f} | {r['random_iteration_ms']:.3f} | "
      f"{r['first_policy_iteration_s']:.2f} | {r['eval_s']:.2f} | {r['fallbacks'] or ''} |"
    )
  return "\n".join(lines)


def main(argv=None) -> int:
  args = tyro.cli(Args, args=argv)
  try:
    check_device(args.device)
    if args.rr < 1:
      raise BenchError(f"--rr must be >= 1, got {args.rr}")
    for v in args.variants:
      variant_settings(v)
    with tempfile.TemporaryDirectory() as root:
      train_config(args, args.variants[0], root)  # the task, configs and sizes, before any build
  except ValueError as e:  # BenchError, and TrainConfig's checks (they name the valid choices)
    print(f"bench_loop: error: {e}", file=sys.stderr)
    return 2
  if torch.device(args.device).type == "cpu":
    torch.set_num_threads(1)
  rows = []
  with tempfile.TemporaryDirectory() as root:
    for v in args.variants:
      r = measure(args, v, root)
      s = r["settings"]
      print(
        f"{v}: {s['task']}, P={s['P']} in {s['groups']} group(s), "
        f"{s['worlds_per_agent']} world(s) per agent, "
        f"hidden {tuple(s['hidden'])}, batch {s['batch_size']}, RR {s['replay_ratio']}, "
        f"val_every {s['val_every']}: {r['iteration_ms']:.3f} ms per iteration",
        flush=True,
      )
      rows.append(r)
      with contextlib.suppress(Exception):
        torch.cuda.empty_cache()
    P, E = rows[0]["settings"]["P"], args.worlds_per_agent
    floor = floor_ms(args, P * E)
  name = torch.cuda.get_device_name(args.device) if torch.device(args.device).type == "cuda" else "CPU"
  print(f"\n{name}; floor: the world step alone at {P * E} worlds: {floor:.3f} ms\n")
  print(table(rows, floor))
  if args.out:
    with open(args.out, "w") as f:
      meta = {
        "device": name,
        "date": time.strftime("%Y-%m-%d"),
        "argv": sys.argv[1:] if argv is None else argv,
      }
      json.dump({"args": dataclasses.asdict(args), **meta, "floor_ms": floor, "rows": rows}, f, indent=1)
  return 0


if __name__ == "__main__":
  raise SystemExit(main())

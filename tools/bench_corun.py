"""Training iterations of populations alone, co-run (`loop.run_together`) and compiled, side by side.

    python -m tools.bench_corun --device cuda --tasks hopper-hop acrobot-swingup

For each task, a population (configs x seeds, one world each, as the curve grids) is built fresh,
run past its random phase and the graphs' capture (and the compile, with `--compile-update`), and
then timed over `--steps` policy iterations, the device synchronized at both ends:
- `alone`: each task's population by itself;
- `together`: all of them in one `run_together`, one CUDA stream each (ms per iteration of all);
- `compiled`: each alone with `compile_update` (torch.compile of each group's update).
No evaluation falls inside the timed span. If `together` costs about the sum of the `alone` rows,
the populations' kernels do not overlap on the GPU; about the largest, they do.
"""

from __future__ import annotations

import dataclasses
import json
import tempfile
import time

import torch
import tyro

from bitterwarp.trainer import loop


@dataclasses.dataclass(frozen=True)
class Args:
  tasks: tuple[str, ...] = ("hopper-hop", "acrobot-swingup")
  """One population per task."""
  configs: tuple[str, ...] = ("none+none+none", "none+ln+res", "cdq+ln+res")
  """Configs of every population."""
  seeds: tuple[int, ...] = (0, 1, 2, 3, 4)
  """Seeds of every population."""
  random_steps: int = 1000
  """Random steps before the policy phase (not timed)."""
  warm_steps: int = 20
  """Policy iterations before the timed span (graph capture, compile)."""
  steps: int = 2000
  """Timed policy iterations."""
  modes: tuple[str, ...] = ("alone", "together", "compiled")
  """Which of alone, together, compiled to run."""
  device: str = "cuda"
  """Device."""
  out: str = ""
  """JSON file for the rows ('': none)."""


def _trainer(args: Args, task: str, out_dir: str, compile_update: bool) -> loop.Trainer:
  cfg = loop.TrainConfig(
    task=task,
    configs=args.configs,
    seeds=args.seeds,
    total_steps=10**9,  # never reached: `run(until=...)` stops it, so no final evaluation
    random_steps=args.random_steps,
    eval_interval=10**9,
    checkpoint_interval=10**9,
    replay_capacity=args.random_steps + args.warm_steps + args.steps + 1000,
    device=args.device,
    out_dir=out_dir,
    progress=False,
    tensorboard=False,
    compile_update=compile_update,
  )
  return loop.Trainer(cfg, resume=False)


def _sync(device: str) -> None:
  if torch.device(device).type == "cuda":
    torch.cuda.synchronize()


def measure(args: Args, tasks, together: bool, compile_update: bool, root: str) -> dict:
  """Builds fresh populations, warms them, and times `args.steps` policy iterations."""
  tag = f"{'together' if together else 'alone'}-{'compiled' if compile_update else 'eager'}"
  trainers = [_trainer(args, t, f"{root}/{tag}-{k}-{t}", compile_update) for k, t in enumerate(tasks)]
  warm = args.random_steps + args.warm_steps
  if together:
    loop.run_together(trainers, until=warm)
  else:
    for tr in trainers:
      tr.run(until=warm)
  _sync(args.device)
  t0 = time.perf_counter()
  if together:
    out = loop.run_together(trainers, until=warm + args.steps)
    bad = [o for o in out if isinstance(o, Exception)]
    if bad:
      raise bad[0]
  else:
    for tr in trainers:
      tr.run(until=warm + args.steps)
  _sync(args.device)
  wall = time.perf_counter() - t0
  return {
    "tasks": list(tasks),
    "together": together,
    "compile_update": compile_update,
    "iterations": args.steps,
    "ms_per_iteration": 1e3 * wall / args.steps,
    "fallbacks": {t: tr.fallbacks() for t, tr in zip(tasks, trainers, strict=True)},
  }


def main(argv=None) -> int:
  args = tyro.cli(Args, args=argv)
  rows = []
  with tempfile.TemporaryDirectory() as root:
    for mode in args.modes:
      if mode == "together":
        rows.append(measure(args, args.tasks, True, False, root))
      else:
        for t in args.tasks:
          rows.append(measure(args, (t,), False, mode == "compiled", root))
      for r in rows[-(1 if mode == "together" else len(args.tasks)) :]:
        label = "together" if r["together"] else ("compiled" if r["compile_update"] else "alone")
        fb = {t: f for t, f in r["fallbacks"].items() if f}
        print(f"| {label} | {', '.join(r['tasks'])} | {r['ms_per_iteration']:.3f} | {fb or ''} |", flush=True)
  if args.out:
    with open(args.out, "w") as f:
      json.dump({"args": dataclasses.asdict(args), "rows": rows}, f, indent=1)
  return 0


if __name__ == "__main__":
  raise SystemExit(main())

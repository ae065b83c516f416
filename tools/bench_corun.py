"""Training iterations of populations alone, co-run (`loop.run_together`) and compiled, side by side.

    python -m tools.bench_corun --device cuda --tasks hopper-hop acrobot-swingup

For each task, a population (configs x seeds, one world each, as the curve grids) is built fresh,
run past its random phase and the graphs' capture (and the compile, in the `compiled` mode), and
then timed over `--steps` policy iterations, the device synchronized at both ends:
- `alone`: each task's population by itself;
- `together`: all of them in one `run_together`, one CUDA stream each (ms per iteration of all);
- `compiled`: each alone with `compile_update` (torch.compile of each group's update).
The timed span ends as `run(until=...)` does, with each population's checkpoint write (a small
replay here; about 0.4 s for hopper-hop's 15 agents on a 2-core CPU), so a row is an upper bound.
With `--split-groups`, every learner group (the configs that stack into one set of weights) is a
population of its own: more, shorter chains to overlap, but a world step per group instead of
one per task. No evaluation falls inside the timed span. If `together` costs about the sum of the
`alone` rows, the populations' kernels do not overlap on the GPU; about the largest, they do.
"""

from __future__ import annotations

import dataclasses
import json
import tempfile
import time
from typing import Literal

import torch
import tyro

from bitterwarp.trainer import config, loop


@dataclasses.dataclass(frozen=True)
class Args:
  tasks: tuple[str, ...] = ("hopper-hop", "acrobot-swingup")
  """One population per task (or per task and learner group, `split_groups`)."""
  configs: tuple[str, ...] = ("none+none+none", "none+ln+res", "cdq+ln+res")
  """Configs of every task."""
  split_groups: bool = False
  """One population per task and learner group instead of one per task."""
  seeds: tuple[int, ...] = (0, 1, 2, 3, 4)
  """Seeds of every population."""
  random_steps: int = 1000
  """Random steps before the policy phase (not timed)."""
  warm_steps: int = 20
  """Policy iterations before the timed span (graph capture, compile)."""
  steps: int = 2000
  """Timed policy iterations."""
  val_every: int = 1
  """Iterations per validation-world step (`TrainConfig.val_every`; the curve grids: 4)."""
  modes: tuple[Literal["alone", "together", "compiled"], ...] = ("alone", "together", "compiled")
  """Which of alone, together, compiled to run."""
  device: str = "cuda"
  """Device."""
  out: str = ""
  """JSON file for the rows ('': none)."""


def populations(args: Args) -> list[tuple[str, tuple[str, ...]]]:
  """(task, configs) of every population."""
  if not args.split_groups:
    return [(t, tuple(args.configs)) for t in args.tasks]
  stacks = config.stack_groups(config.parse_many(list(args.configs)))
  return [(t, tuple(args.configs[i] for i in idx)) for t in args.tasks for idx in stacks]


def _trainer(args: Args, pop, out_dir: str, compile_update: bool) -> loop.Trainer:
  task, configs = pop
  cfg = loop.TrainConfig(
    task=task,
    configs=configs,
    seeds=args.seeds,
    total_steps=10**9,  # never reached: `run(until=...)` stops it, so no final evaluation
    random_steps=args.random_steps,
    eval_interval=10**9,
    checkpoint_interval=10**9,
    replay_capacity=args.random_steps + args.warm_steps + args.steps + 1000,
    val_every=args.val_every,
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


def measure(args: Args, pops, together: bool, compile_update: bool, root: str) -> dict:
  """Builds fresh populations (task, configs), warms them, and times `args.steps` policy iterations."""
  tag = f"{'together' if together else 'alone'}-{'compiled' if compile_update else 'eager'}"
  trainers = [_trainer(args, p, f"{root}/{tag}-{k}-{p[0]}", compile_update) for k, p in enumerate(pops)]
  names = [f"{t} ({' '.join(c)})" if args.split_groups else t for t, c in pops]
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
    "populations": names,
    "together": together,
    "compile_update": compile_update,
    "iterations": args.steps,
    "ms_per_iteration": 1e3 * wall / args.steps,
    "fallbacks": {n: tr.fallbacks() for n, tr in zip(names, trainers, strict=True)},
  }


def main(argv=None) -> int:
  args = tyro.cli(Args, args=argv)
  rows = []
  pops = populations(args)
  with tempfile.TemporaryDirectory() as root:
    for mode in args.modes:
      if mode == "together":
        mine = [measure(args, pops, True, False, root)]
      else:
        mine = [measure(args, [p], False, mode == "compiled", root) for p in pops]
      for r in mine:
        fb = {n: f for n, f in r["fallbacks"].items() if f}
        print(
          f"| {mode} | {' + '.join(r['populations'])} | {r['ms_per_iteration']:.3f} | {fb or ''} |",
          flush=True,
        )
      rows += mine
  if args.out:
    with open(args.out, "w") as f:
      json.dump({"args": dataclasses.asdict(args), "rows": rows}, f, indent=1)
  return 0


if __name__ == "__main__":
  raise SystemExit(main())

"""Random-action episodes at a task's default buffer sizes: do contacts or constraints overflow?

Each task carries nconmax/njmax defaults that must not overflow in 1,000 random-action
episodes. This runs `--episodes` episodes (one per world, all worlds stepped together), reads
the sticky overflow bits at every `sync()`, and reports the largest per-world constraint count
(`d.nefc`) and contact count seen, sampled every `--sample-every` steps, against the buffers.

    python -m tools.stress --tasks hopper-hop dog-run --episodes 1000 --device cuda
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import time

import tyro
import warp as wp

from bitterwarp import tasks as task_registry
from bitterwarp.kernels.world import BUFFER_OVERFLOW, ITERATION_OVERFLOW, World
from bitterwarp.tasks.dmc import contacts_per_world


@dataclasses.dataclass(frozen=True)
class Args:
  tasks: tuple[str, ...] = ("hopper-hop",)
  """Registered task names."""
  episodes: int = 1000
  """Random-action episodes per task (one world each)."""
  device: str = "cpu"
  """Warp device."""
  sample_every: int = 10
  """Control steps between reads of the per-world constraint and contact counts."""
  seed: int = 0
  """Seed of the worlds' random streams."""
  out: str | None = None
  """Write the results as JSON here."""


def stress(name: str, episodes: int, device: str, sample_every: int, seed: int) -> dict:
  """Runs the episodes and returns the maxima seen and the overflow outcome."""
  world = World(task_registry.make(name), episodes, device=device, seed=seed, sync_every=100)
  counts = wp.zeros(episodes, dtype=int, device=world.device)
  max_nefc = max_ncon = 0
  t0 = time.perf_counter()
  error = None
  iteration_worlds = 0
  try:
    for t in range(world.episode_len):
      world.random_actions()
      world.step()
      if t % sample_every == 0:
        max_nefc = max(max_nefc, int(world.d.nefc.numpy().max()))
        max_ncon = max(max_ncon, int(contacts_per_world(world.d, counts).numpy().max()))
        iters = (world.sticky_overflow.numpy() & int(ITERATION_OVERFLOW)) != 0
        iteration_worlds = max(iteration_worlds, int(iters.sum()))
    world.sync()
  except RuntimeError as e:  # OverflowError_ from World.check_overflow
    error = str(e)
  wp.synchronize_device(world.device)
  sticky = world.sticky_overflow.numpy()
  return {
    "task": name,
    "episodes": episodes,
    "device": world.device.name if world.device.is_cuda else "cpu",
    "nconmax": world.nconmax,
    "njmax": world.njmax,
    "max_nefc": max_nefc,
    "max_ncon": max_ncon,
    "buffer_overflow_worlds": int(((sticky & int(BUFFER_OVERFLOW)) != 0).sum()),
    "iteration_limit_worlds": iteration_worlds,
    "bad_resets": world.stats()["bad_resets"],
    "seconds": time.perf_counter() - t0,
    "error": error,
  }


def main(argv: list[str] | None = None) -> list[dict]:
  args = tyro.cli(Args, args=argv)
  rows = [stress(n, args.episodes, args.device, args.sample_every, args.seed) for n in args.tasks]
  print(f"| task | episodes | nconmax | max contacts | njmax | max nefc | overflowed worlds | "
        f"iteration-limit worlds | bad resets | s |   ({datetime.date.today()}, {rows[0]['device']})")
  print("|---|---|---|---|---|---|---|---|---|---|")
  for r in rows:
    print(f"| {r['task']} | {r['episodes']} | {r['nconmax']} | {r['max_ncon']} | {r['njmax']} | "
          f"{r['max_nefc']} | {r['buffer_overflow_worlds']} | {r['iteration_limit_worlds']} | "
          f"{r['bad_resets']} | {r['seconds']:.1f} |")
    if r["error"]:
      print("  error:", r["error"])
  if args.out:
    with open(args.out, "w") as f:
      json.dump(rows, f, indent=1)
  return rows


if __name__ == "__main__":
  main()

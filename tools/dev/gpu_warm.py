"""Compiles (or loads from Warp's kernel cache) every kernel a task's training run uses.

    python -m tools.dev.gpu_warm --tasks mw-reach mw-push --device cuda:0

A `World` with capture runs its whole step once before capturing it, and `sync` refills the
initial-state pool, so building one, stepping it and syncing it touches every kernel the trainer's
worlds launch. Run one process per task to compile several model families in parallel.
"""

from __future__ import annotations

import dataclasses
import time

import tyro

from bitterwarp import tasks
from bitterwarp.kernels.world import World


@dataclasses.dataclass(frozen=True)
class Args:
  tasks: tuple[str, ...] = ("hopper-hop",)
  """Task names."""
  device: str = "cuda:0"
  """Warp device."""
  nworld: int = 16
  """Worlds (kernels do not depend on the count)."""


def main(argv: list[str] | None = None) -> None:
  args = tyro.cli(Args, args=argv)
  for name in args.tasks:
    t0 = time.perf_counter()
    w = World(tasks.make(name), args.nworld, device=args.device, seed=0)
    w.random_actions()
    w.step()
    w.sync()
    print(f"{name}: kernels ready in {time.perf_counter() - t0:.1f} s", flush=True)


if __name__ == "__main__":
  main()

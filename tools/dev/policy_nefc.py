"""The largest constraint-row and contact counts a World reaches under a policy-like behaviour.

    python -m tools.dev.policy_nefc --task dog-run --worlds 8 --steps 1000

`tools/stress.py` measures the counts under uniform random actions; this one drives the worlds
with the behaviour of `tools/dev/parity_states.py` (per world a random linear-tanh policy of the
observation plus N(0, noise) action noise), the cheapest proxy for a policy mid-training. The
counts are mujoco_warp's own (`d.nefc` and the contacts per world, read after every control
step), with buffers far above the task's defaults so nothing is cut.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import torch
import tyro
import warp as wp

from bitterwarp import tasks
from bitterwarp.kernels import World
from bitterwarp.tasks.dmc import contacts_per_world


@dataclasses.dataclass(frozen=True)
class Args:
  task: str = "dog-run"
  """Task to drive."""
  worlds: int = 8
  """Worlds (one behaviour policy each)."""
  steps: int = 1000
  """Control steps (dog: one episode)."""
  noise: float = 0.3
  """Standard deviation of the action noise."""
  seed: int = 0
  """Seed of the policies and the noise."""
  nconmax: int = 256
  """Contacts per world (above the task's default, so nothing is cut)."""
  njmax: int = 2048
  """Constraint rows per world (above the task's default)."""


def main(args: Args) -> dict:
  task = tasks.make(args.task)
  world = World(task, args.worlds, device="cpu", seed=args.seed, nconmax=args.nconmax, njmax=args.njmax)
  g = torch.Generator().manual_seed(args.seed)
  obs_dim, nu = task.spec.obs_dim, task.spec.act_dim
  w = torch.randn(args.worlds, nu, obs_dim, generator=g) / obs_dim**0.5
  b = 0.5 * torch.randn(args.worlds, nu, generator=g)
  counts = wp.zeros(args.worlds, dtype=int)
  nefc = np.zeros(args.steps, dtype=int)
  ncon = np.zeros(args.steps, dtype=int)
  t0 = time.perf_counter()
  for t in range(args.steps):
    obs = world.torch.obs
    a = torch.tanh(torch.einsum("wao,wo->wa", w, obs) + b) + args.noise * torch.randn(
      args.worlds, nu, generator=g
    )
    world.step(a.clamp(-1.0, 1.0))
    nefc[t] = world.d.nefc.numpy().max()
    ncon[t] = contacts_per_world(world.d, counts).numpy().max()
  world.check_overflow()
  out = {
    "task": args.task,
    "world_steps": args.worlds * args.steps,
    "max_nefc": int(nefc.max()),
    "p99_nefc": float(np.quantile(nefc, 0.99)),
    "max_ncon": int(ncon.max()),
    "task_njmax": task.spec.njmax,
    "task_nconmax": task.spec.nconmax,
    "seconds": round(time.perf_counter() - t0, 1),
  }
  print(out)
  return out


if __name__ == "__main__":
  main(tyro.cli(Args))

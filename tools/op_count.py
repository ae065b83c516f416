"""How many kernels one training iteration launches, counted on the CPU, part by part.

A small population's iteration is a chain of tiny kernels: at 15 agents, a kernel's work is a few
microseconds, about what the GPU needs to start one, so the count sets the pace more than the
FLOPs do. This counts, for one population, the torch ops of each captured part (act, store, one
update of all config groups) and the Warp launches of one world step:
- torch ops through a `TorchDispatchMode`, views and allocations left out (they launch nothing);
  backward ops are counted where `autograd.grad` runs them;
- the counter-based hashes (`prng.draw_bits`, the replay's `hash_u32`) count as one op each, as
  on CUDA, where each is one fused kernel (`prng.checked`); on the CPU they are ~170 int64 ops;
- Warp launches, copies and fills through `tools.profile`'s `HostLaunchTimer` (Warp's helpers
  that launch inside one are counted once), launched from Python (`World._step_body`): the world's
  step is one captured graph on the CPU too, which launches nothing from Python. Solver loops run
  on the host here (`capture_while` on CUDA), so their count is that of the state stepped.

A CPU op count is a proxy for the CUDA kernel count, not the same number: a few CUDA ops launch
more than one kernel (cuBLAS, reductions) and fused optimizer ops launch one per tensor list.

    python -m tools.op_count --task hopper-hop --configs none+none+none none+ln+res cdq+ln+res
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import tempfile

import torch
import tyro
import warp as wp
from torch.utils._python_dispatch import TorchDispatchMode

from bitterwarp.tools import profile
from bitterwarp.trainer import prng, replay
from bitterwarp.trainer.loop import TrainConfig, Trainer

# Ops that make views or uninitialized tensors: no kernel.
_NO_KERNEL = frozenset(
  "view reshape _reshape_alias _unsafe_view unsqueeze squeeze expand transpose t permute slice select "
  "as_strided alias detach unflatten split split_with_sizes chunk unbind empty empty_like "
  "empty_strided lift_fresh".split()
)


@dataclasses.dataclass(frozen=True)
class Args:
  task: str = "hopper-hop"
  """Task of the population."""
  configs: tuple[str, ...] = ("none+none+none", "none+ln+res", "cdq+ln+res")
  """Its configs (stacked into one group per architecture, as in training)."""
  seeds: tuple[int, ...] = (0, 1, 2, 3, 4)
  """Its seeds."""


class OpCounter(TorchDispatchMode):
  """Counts the torch ops that launch work, by op name."""

  def __init__(self):
    super().__init__()
    self.ops: collections.Counter = collections.Counter()

  def __torch_dispatch__(self, func, types, args=(), kwargs=None):
    name = func.overloadpacket.__name__
    if name not in _NO_KERNEL:
      self.ops[name] += 1
    return func(*args, **(kwargs or {}))


def _one_kernel(fn):
  """`fn` with its ops counted as one (the fused CUDA kernel that stands for them)."""

  def wrapped(*args, **kwargs):
    with torch.utils._python_dispatch._disable_current_modes():
      out = fn(*args, **kwargs)
    mode = torch.utils._python_dispatch._get_current_dispatch_mode()
    if isinstance(mode, OpCounter):
      mode.ops["fused_hash"] += 1
    return out

  return wrapped


def count_torch(fn) -> int:
  """Torch ops that `fn()` launches (fused hashes as one each)."""
  with OpCounter() as c:
    fn()
  return sum(c.ops.values())


def count_warp(fn) -> int:
  """Warp launches, copies and fills that `fn()` makes (`tools.profile.HostLaunchTimer`'s records)."""
  with profile.HostLaunchTimer() as timer:
    fn()
  return len(timer.records)


def step_uncaptured(world) -> None:
  """One world step (with the actions in its buffer) with every launch from Python: what the
  step's captured graph replays."""
  with wp.ScopedDevice(world.device):
    world._step_body()


@contextlib.contextmanager
def hashes_as_one():
  """Counts the counter-based hashes as one op each, as on CUDA (one fused kernel each)."""
  saved = prng.draw_bits, replay.hash_u32
  prng.draw_bits, replay.hash_u32 = _one_kernel(prng.draw_bits), _one_kernel(replay.hash_u32)
  try:
    yield
  finally:
    prng.draw_bits, replay.hash_u32 = saved


def iteration_counts(task: str, configs, seeds, out_dir: str) -> dict[str, int]:
  """Op counts of one policy iteration's parts for a population on the CPU."""
  cfg = TrainConfig(
    task=task,
    configs=tuple(configs),
    seeds=tuple(seeds),
    total_steps=1000,
    random_steps=40,
    eval_interval=10**6,
    checkpoint_interval=10**6,
    replay_capacity=1000,
    device="cpu",
    out_dir=out_dir,
    progress=False,
    tensorboard=False,
  )
  t = Trainer(cfg, resume=False)
  for _ in range(45):  # past the random phase and the graphs' warm-up calls
    t._iteration()
  g = t._g
  with hashes_as_one():
    out = {
      "groups": len(t.groups),
      "act": count_torch(g["act_train_policy"]),
      "world_step": count_warp(lambda: step_uncaptured(t.world)),
      "store": count_torch(g["store_train"]) + count_torch(g["observe_returns"]),
      "update": count_torch(t._update_once),
    }
  rr = cfg.replay_ratio * cfg.worlds_per_agent
  out["iteration"] = out["act"] + out["world_step"] + out["store"] + rr * out["update"]
  return out


def main(argv=None) -> int:
  args = tyro.cli(Args, args=argv)
  torch.set_num_threads(1)
  with tempfile.TemporaryDirectory() as d:
    c = iteration_counts(args.task, args.configs, args.seeds, d)
  print(f"{args.task}, {len(args.configs)} configs x {len(args.seeds)} seeds, {c['groups']} group(s):")
  print("| part | ops (CPU count) |\n|---|---|")
  for k in ("act", "world_step", "store", "update", "iteration"):
    label = "iteration (act + step + store + RR x update)" if k == "iteration" else k
    print(f"| {label} | {c[k]} |")
  return 0


if __name__ == "__main__":
  raise SystemExit(main())

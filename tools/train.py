"""bitterwarp-train: train a population of SAC agents (configs x seeds) and log the study's metrics.

    bitterwarp-train                                  # the CPU demo below (a few minutes)
    bitterwarp-train --list-configs                   # the 80 config names, one a line
    bitterwarp-train --task hopper-hop --configs none+none+none cdq+ln+res --seeds 0 1 2 3 4 \\
        --total-steps 1000000 --eval-interval 10000 --random-steps 10000 --hidden 256 256 \\
        --batch-size 256 --worlds-per-agent 1 --val-every 1 --device cuda --name hopper-rr2
    python -m tools.train ...                         # the same, from the repository root

The run writes runs/<name>/: metrics.parquet (one row per agent and evaluation point), tb/
(TensorBoard scalars) and checkpoints/; started again with the same settings it resumes from the
newest valid checkpoint (`--no-resume` ignores them: give such a run a new `--name`). The progress
line shows env-steps/s and agent-updates/s summed over all agents.

Defaults: a short CPU demo, not the study. cartpole-swingup, 2 configs x 2 seeds, 6,000 env steps
per agent with 1,000 random steps, RR 2, an evaluation every 3,000 steps, and these labelled
departures from the study: 4 worlds per agent, hidden (64, 64), batch 64, 1,000 random steps, a
validation step every 4 iterations. Pass the study's values (as in the hopper example above) for a
real run. Every flag of `TrainConfig` (`bitterwarp.trainer.loop`) is available; `--help` lists
them.
"""

from __future__ import annotations

import dataclasses
import logging
import sys

import tyro

from bitterwarp.trainer.config import all_config_names
from bitterwarp.trainer.loop import TrainConfig

DEMO = TrainConfig(
  task="cartpole-swingup",
  configs=("none+none+none", "cdq+ln+res"),
  seeds=(0, 1),
  replay_ratio=2,
  total_steps=6_000,
  worlds_per_agent=4,
  eval_interval=3_000,
  eval_episodes=10,
  random_steps=1_000,
  replay_capacity=1_000_000,
  device="auto",
  name="demo",
  checkpoint_interval=3_000,
  log_interval=500,
  val_every=4,
  hidden=(64, 64),
  batch_size=64,
)


@dataclasses.dataclass(frozen=True)
class Args:
  train: TrainConfig = DEMO
  """The run (defaults: the CPU demo)."""
  list_configs: bool = False
  """Print the 80 config names, one a line, and exit."""
  threads: int = 1
  """torch CPU threads (1: reproducible run to run and the fastest for these small matmuls on a
  shared 2-core machine; 0 keeps torch's default)."""
  resume: bool = True
  """Resume from the newest valid checkpoint in the run directory, if any."""


def main(argv: list[str] | None = None) -> int:
  argv = sys.argv[1:] if argv is None else list(argv)
  if "--list-configs" in argv:  # before building anything
    print("\n".join(all_config_names()))
    return 0
  try:
    args = tyro.cli(Args, args=argv, config=(tyro.conf.OmitArgPrefixes,))
  except ValueError as exc:  # TrainConfig's checks: bad config name, task, sizes (nothing built yet)
    print(f"bitterwarp-train: error: {exc}", file=sys.stderr)
    return 2
  if args.list_configs:
    print("\n".join(all_config_names()))
    return 0

  import torch

  from bitterwarp.trainer.loop import Trainer

  logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
  if args.threads:
    torch.set_num_threads(args.threads)
  try:
    trainer = Trainer(args.train, resume=args.resume)
  except ValueError as exc:  # e.g. the run directory holds another run's checkpoint
    print(f"bitterwarp-train: error: {exc}", file=sys.stderr)
    return 2
  if trainer.resumed_from is not None:
    print(f"resumed from env step {trainer.resumed_from} in {trainer.out_dir}")
  summary = trainer.run()
  print(
    f"done: {summary['env_steps']} env steps and {summary['updates']} updates per agent, P={trainer.P}, "
    f"{summary['wall_s']:.1f} s; training {summary['env_steps_per_s']:,.0f} env-steps/s and "
    f"{summary['agent_updates_per_s']:,.0f} agent-updates/s (all agents, evaluation excluded), "
    f"{summary['policy_iteration_ms']:.3f} ms per iteration after the random phase "
    f"(the first, {summary['first_policy_iteration_s']:.2f} s with graph captures and compiles, left out); "
    f"stopped agents: {summary['stopped'] or 'none'}; rows: {summary['parquet']}"
  )
  for part, why in summary["fallbacks"].items():  # a part that runs eagerly after all
    print(f"  eager fallback: {part}: {why}")
  last = {}
  for r in summary["rows"]:
    last[(r["config"], r["seed"])] = r
  for (c, s), r in last.items():
    print(f"  {c} seed {s}: env step {r['env_steps']}, eval return {r['return']:.1f}")
  return 0


if __name__ == "__main__":
  sys.exit(main())

"""Train a population of SAC agents (configs x seeds) with the study's settings, and log its metrics.

    bitterwarp-train --task hopper-hop --configs none+none+none cdq+ln+res --seeds 0 1 2 3 4 \\
        --device cuda --name hopper-rr2          # the study's values: 1M steps, 256-256, batch 256, ...
    bitterwarp-train --task hopper-hop --configs '*+ln+res' --seeds 0 1 --name ln-res   # a pattern
    bitterwarp-train --preset demo                # a short CPU demo (a few minutes)
    bitterwarp-train --list-configs               # the 80 config names, one a line

Defaults are the study's (Nauman et al. 2024): one world per agent, hidden 256-256, batch 256,
10,000 random steps, RR 2, 1M env steps per agent, an evaluation every 10,000 steps, a validation
step every iteration. `--preset demo` starts from a short CPU run instead (cartpole-swingup, 2
configs x 2 seeds, 6,000 env steps, 4 worlds per agent, 64-64, batch 64: labelled departures);
any flag still overrides it.

The run writes runs/<name>/ (or --out-dir): metrics.parquet (one row per agent and evaluation
point), tb/ (TensorBoard scalars) and checkpoints/. The same command again resumes from the newest
valid checkpoint (`--no-resume` ignores them: give such a run a new --name). Ctrl-C or SIGTERM
writes a checkpoint first, then exits (130 / 143) with the command that resumes. The progress
line shows env-steps/s and agent-updates/s summed over all agents.
"""

from __future__ import annotations

import dataclasses
import logging
import shlex
import signal
import sys
from typing import Literal

import tyro

from bitterwarp.tools import _cli
from bitterwarp.trainer.config import all_config_names
from bitterwarp.trainer.loop import TrainConfig

PROG = "bitterwarp-train"
STUDY = TrainConfig()
# The CPU demo: a short run whose departures from the study are labelled in its log.
DEMO = TrainConfig(
  task="cartpole-swingup",
  configs=("none+none+none", "cdq+ln+res"),
  seeds=(0, 1),
  total_steps=6_000,
  worlds_per_agent=4,
  eval_interval=600,
  eval_episodes=5,
  overest_states=2,
  overest_rollouts=2,
  random_steps=1_000,
  name="demo",
  checkpoint_interval=3_000,
  log_interval=500,
  val_every=4,
  hidden=(64, 64),
  batch_size=64,
)
PRESETS = {"study": STUDY, "demo": DEMO}


@dataclasses.dataclass(frozen=True)
class Args:
  train: TrainConfig = STUDY
  """The run (defaults: the study's values, or the chosen --preset's)."""
  preset: Literal["study", "demo"] = "study"
  """Starting values of every run flag: study (the paper's settings) or demo (a short CPU run)."""
  allow_few_evals: bool = False
  """Allow fewer evaluation points than the report scores (10): a probe, not a study run."""
  list_configs: bool = False
  """Print the 80 config names, one a line, and exit."""
  threads: int = 1
  """torch CPU threads (1: reproducible run to run and the fastest for these small matmuls on a
  shared 2-core machine; 0 keeps torch's default)."""
  resume: bool = True
  """Resume from the newest valid checkpoint in the run directory, if any."""


def _preset_arg(argv: list[str]) -> str:
  for i, a in enumerate(argv):
    if a == "--preset" and i + 1 < len(argv):
      return argv[i + 1]
    if a.startswith("--preset="):
      return a.split("=", 1)[1]
  return "study"


def resume_command(argv: list[str]) -> str:
  """The command line that resumes this run (the same flags, without --no-resume)."""
  return shlex.join([PROG, *(a for a in argv if a != "--no-resume")])


def parse(argv: list[str]) -> Args:
  """The arguments of one call, checked before anything is built.

  Raises:
    ValueError: a bad value (an unknown preset, config or task, sizes, an --out-dir that is a
      file, too few evaluation points), with the fix in its message.
    SystemExit: a flag tyro cannot parse (tyro prints why).
  """
  preset = _preset_arg(argv)
  if preset not in PRESETS:
    raise ValueError(f"unknown --preset {preset!r}; choose one of {', '.join(PRESETS)}")
  default = Args(train=PRESETS[preset], preset=preset)
  args = tyro.cli(
    Args, args=argv, default=default, prog=PROG, description=__doc__, config=(tyro.conf.OmitArgPrefixes,)
  )
  cfg = args.train
  _cli.check_out_dir(cfg.run_dir, "--out-dir" if cfg.out_dir else "--name")
  _cli.check_eval_points(
    cfg.total_steps, cfg.eval_interval, "--total-steps and --eval-interval", args.allow_few_evals
  )
  return args


def main(argv: list[str] | None = None) -> int:
  argv = sys.argv[1:] if argv is None else list(argv)
  if "--list-configs" in argv:  # before building anything
    print("\n".join(all_config_names()))
    return 0
  try:
    args = parse(argv)
  except ValueError as exc:  # TrainConfig's checks and ours: names, task, sizes (nothing built yet)
    print(f"{PROG}: error: {exc}", file=sys.stderr)
    return 2
  if args.list_configs:
    print("\n".join(all_config_names()))
    return 0
  cfg = args.train

  _cli.quiet_start()
  import torch

  from bitterwarp.trainer.loop import Trainer, resolve_device, stop_on_signals

  logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
  if args.threads:
    torch.set_num_threads(args.threads)
  try:
    _cli.check_device(cfg.device)
    print(_cli.device_line(resolve_device(cfg.device)))
    trainer = Trainer(cfg, resume=args.resume)
  except ValueError as exc:  # e.g. the run directory holds another run's checkpoint
    print(f"{PROG}: error: {exc}", file=sys.stderr)
    return 2
  except KeyboardInterrupt:
    print(f"{PROG}: interrupted before training started; nothing to save", file=sys.stderr)
    return 130
  run_dir = trainer.out_dir.resolve()
  if trainer.resumed_from is not None:
    print(f"resumed from env step {trainer.resumed_from} in {run_dir}")
  else:
    print(f"run directory: {run_dir}")
  with stop_on_signals([trainer]):
    summary = trainer.run()
  if summary["interrupted"]:
    sig = signal.Signals(summary["interrupted"])
    print(
      f"{PROG}: {sig.name} at env step {summary['env_steps']}: checkpoint written in "
      f"{run_dir / 'checkpoints'}; resume with: {resume_command(argv)}",
      file=sys.stderr,
    )
    return 128 + int(sig)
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

"""Run the study grid (configs x tasks x replay ratios x seeds) to completion, resumably.

    bitterwarp-sweep --spec grid.toml --out runs/study              # local: one worker per GPU (or CPU)
    bitterwarp-sweep --spec grid.toml --out runs/study --dry-run    # populations, memory, estimated time
    bitterwarp-sweep --configs '*+ln+*' none+none+none --task hopper-hop --replay-ratio 2 16 \\
        --seeds 0 1 2 --total-steps 1000000 --eval-interval 10000 --out runs/ln
    bitterwarp-sweep --spec grid.toml --out runs/study --backend ray --ray-address auto   # a Ray cluster
    bitterwarp-sweep --out runs/study --status                       # the ledger, per population
    bitterwarp-report runs/study/results --out report/               # the study's figures

A spec or --task is required. Everything is checked before any compute (names, patterns, sizes,
the ledger's settings). Rerunning the same command resumes: finished runs are kept, interrupted
populations continue from their last checkpoint (Ctrl-C or SIGTERM makes the workers write one
first), failed ones retry up to --max-retries times. Flags override the spec file's values; the
flags carry bitterwarp-train's names (--task, --replay-ratio, --total-steps); the old --tasks,
--rr and --steps still work for a release, with a warning.
The spec is TOML: the grid keys at the top level, loop settings (TrainConfig fields) under [loop]:

    configs = ["none+none+none", "cdq+ln+res", "*+sn+*"]
    tasks = ["hopper-hop", "dog-run"]
    replay_ratios = [2, 16]
    seeds = [0, 1, 2]
    steps = 1_000_000
    eval_interval = 10_000
    max_pop = 32
    [loop]
    worlds_per_agent = 1
    checkpoint_interval = 50_000

Out dir: ledger.sqlite (the ledger), pops/<pop_id>/ (each population's loop run, checkpoints,
worker log, attempts.jsonl), results/ (one Parquet file per population; the folder is the
results dataset, `bitterwarp.trainer.results_schema.SCHEMA`). Exit code 0 when every run is done,
1 when some failed for good, 2 for a spec error, 3 when --stop-after stopped it with runs left.
See `bitterwarp.trainer.study.sweep` for the design.
"""

from __future__ import annotations

import dataclasses
import logging
import shlex
import signal
import sys
from pathlib import Path
from typing import Annotated, Literal

import tyro

from bitterwarp.tools import _cli
from bitterwarp.trainer.config import all_config_names
from bitterwarp.trainer.study import sweep

PROG = "bitterwarp-sweep"
# The old flag names of the grid, kept for a release (a warning line each time).
DEPRECATED = {
  "--tasks": "--task",
  "--rr": "--replay-ratio",
  "--replay-ratios": "--replay-ratio",
  "--steps": "--total-steps",
}

# Measured rates for `--dry-run`'s time estimate: docs/benchmarks.md, "Training loop at the study's
# sizes (NVIDIA H100 80GB HBM3, 2026-12-21)", `tools/bench_loop.py` on hopper-hop, hidden 256-256,
# batch 256, one world per agent, val_every 1, strict float32, the loop's default (eager) update.
# P -> (ms per iteration besides the updates, ms of RR 2's two updates).
H100_ITERATION_MS = {10: (4.811 - 2.644, 2.644), 640: (81.51 - 76.14, 76.14)}
H100_RANDOM_ITERATION_MS = 1.85  # a random-phase iteration at P = 10 (run A's one-off costs)
H100_EVAL_POINT_S = 6.1  # one evaluation point (10 episodes, 5 x 5 overestimation rollouts), P = 10


def _interpolate(P: int) -> tuple[float, float]:
  (p0, (r0, u0)), (p1, (r1, u1)) = sorted(H100_ITERATION_MS.items())
  f = (P - p0) / (p1 - p0)
  return r0 + f * (r1 - r0), u0 + f * (u1 - u0)


def estimate_seconds(plan: sweep.PopulationPlan, spec: sweep.SweepSpec) -> float:
  """A population's time on one H100 from the measured rates above (linear in P between the two
  measured sizes, updates in proportion to RR, evaluation points at the P = 10 figure)."""
  lp = spec.loop
  rest, updates = _interpolate(plan.n_agents)
  iters = -(-spec.steps // lp.worlds_per_agent)
  random_iters = min(-(-lp.random_steps // lp.worlds_per_agent), iters)
  policy_ms = max(rest, 0.1) + max(updates, 0.1) * plan.replay_ratio * lp.worlds_per_agent / 2
  random_ms = H100_RANDOM_ITERATION_MS * max(rest, 0.1) / H100_ITERATION_MS[10][0]
  points = -(-spec.steps // spec.eval_interval)
  return (random_iters * random_ms + (iters - random_iters) * policy_ms) / 1e3 + points * H100_EVAL_POINT_S


def _fmt_s(s: float) -> str:
  return f"{s / 3600:.1f} h" if s >= 3600 else f"{s / 60:.1f} min" if s >= 60 else f"{s:.0f} s"


@dataclasses.dataclass(frozen=True)
class Args:
  grid: Annotated[sweep.SweepSpec, tyro.conf.arg(name="")] = sweep.SweepSpec()
  """The grid (no task by default: --spec or --task names them)."""
  spec: Path | None = None
  """TOML grid spec; its values become the defaults of the grid and loop flags."""
  out: Path = Path("runs/sweep")
  """Sweep directory: ledger.sqlite, pops/, results/. Rerun with the same --out to resume."""
  backend: Literal["local", "ray"] = "local"
  """local: worker processes on this machine, one per GPU (else CPU); ray: Ray tasks, one per population."""
  workers: int = 0
  """Local CPU worker processes (0: 1); with GPUs there is one worker per visible GPU."""
  ray_address: str = ""
  """Ray cluster to join ("auto" for the one `ray start` made here, or "ray://head:10001"); empty: start a
  local Ray instance."""
  ray_num_cpus: int = 0
  """CPUs of the local Ray instance (0: all of the machine's)."""
  corun: int = 1
  """Populations one local worker runs together on its GPU, each on its own CUDA stream (their
  small kernels overlap); e.g. one per task of the grid. The Ray backend runs one per task."""
  stop_after: float = 0.0
  """Seconds after which running populations checkpoint and stop and no new ones start (0: no
  limit); the call then exits with code 3 and rerunning it resumes. For time-limited jobs."""
  max_retries: int = 2
  """Failed attempts (exception or dead worker) a population retries before it is marked failed."""
  threads: int = 1
  """torch CPU threads per worker (1: reproducible; 0: torch's default)."""
  progress: bool = True
  """Show the progress bar (agent env steps with rate and ETA; runs done, running, failed)."""
  dry_run: bool = False
  """Check the spec, print the populations it would add to the ledger, and exit."""
  status: bool = False
  """Print the ledger at --out (populations, status, attempts, failures, step) and exit."""
  list_configs: bool = False
  """Print the 80 config names, one a line, and exit."""
  allow_few_evals: bool = False
  """Allow fewer evaluation points per run than the report scores (10): a probe, not a study."""


class _Terminated(Exception):
  """SIGTERM reached the driver."""


def _raise_terminated(signum, frame):
  raise _Terminated


def _check_args(args: Args) -> None:
  """One-line errors for values tyro's types let through."""
  for name, low in (("workers", 0), ("corun", 1), ("max_retries", 0), ("threads", 0), ("ray_num_cpus", 0)):
    v = getattr(args, name)
    if v < low:
      raise _cli.CliError(f"--{name.replace('_', '-')} must be >= {low}, got {v}")
  if args.stop_after < 0:
    raise _cli.CliError(f"--stop-after must be >= 0 (0: no limit), got {args.stop_after}")
  _cli.check_out_dir(args.out, "--out")


def _dry_run(args: Args) -> None:
  runs, plans, warnings = sweep.plan(args.grid, args.out, max(args.workers, 1))
  for w in warnings:
    print(f"warning: {w}")
  print(f"{len(runs)} runs; {len(runs) - sum(p.n_agents for p in plans)} already in the ledger at {args.out}")
  print(f"{len(plans)} new population(s):")
  total_s = 0.0
  for p in plans:
    mem = p.n_agents * (sweep.agent_bytes(args.grid, p.task) + sweep.learner_bytes(args.grid, p.task))
    t = estimate_seconds(p, args.grid)
    total_s += t
    print(
      f"  {p.task} rr{p.replay_ratio} P={p.n_agents}: configs {', '.join(p.configs)}; seeds {list(p.seeds)}; "
      f"memory {sweep.fmt_bytes(mem)}; about {_fmt_s(t)} on one H100"
    )
  if plans:
    print(
      f"about {_fmt_s(total_s)} on one H100 for all, one population after another (estimates from the "
      f"H100 rates of docs/benchmarks.md, 2026-12-21, hopper-hop at 256-256; other tasks and sizes differ)"
    )


def _spec_arg(argv: list[str]) -> str | None:
  for i, a in enumerate(argv):
    if a == "--spec" and i + 1 < len(argv):
      return argv[i + 1]
    if a.startswith("--spec="):
      return a.split("=", 1)[1]
  return None


def main(argv: list[str] | None = None) -> int:
  argv = sys.argv[1:] if argv is None else list(argv)
  if "--list-configs" in argv:
    print("\n".join(all_config_names()))
    return 0
  argv = _cli.rename_deprecated(argv, DEPRECATED, PROG)
  default = Args()
  try:
    path = _spec_arg(argv)
    if path:
      default = Args(grid=sweep.load_spec(path), spec=Path(path))
  except sweep.SpecError as exc:
    print(f"{PROG}: error: {exc}", file=sys.stderr)
    return 2
  try:
    args = tyro.cli(Args, args=argv, default=default, prog=PROG, description=__doc__)
    _check_args(args)
  except ValueError as exc:  # TrainConfig-level checks of the loop settings, and ours
    print(f"{PROG}: error: {exc}", file=sys.stderr)
    return 2
  if args.status:
    if not (args.out / sweep.LEDGER_NAME).is_file():
      print(f"{PROG}: error: no ledger in {args.out}", file=sys.stderr)
      return 2
    print(sweep.status_table(args.out))
    return 0
  if not args.grid.tasks:
    print(
      f"usage: {PROG} --spec FILE [--out DIR] | {PROG} --task NAME ... [--configs ...] [--out DIR]",
      file=sys.stderr,
    )
    print(
      f"{PROG}: error: give a spec (--spec grid.toml) or the tasks (--task NAME ...); --help tells more",
      file=sys.stderr,
    )
    return 2
  try:
    g = args.grid
    _cli.check_eval_points(
      g.steps, g.eval_interval, "--total-steps and --eval-interval", args.allow_few_evals
    )
    _cli.check_device(g.loop.device, "--loop.device")
  except ValueError as exc:
    print(f"{PROG}: error: {exc}", file=sys.stderr)
    return 2
  _cli.quiet_start()
  from bitterwarp.trainer.loop import resolve_device

  print(_cli.device_line(resolve_device(g.loop.device)))
  logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
  resume = shlex.join([PROG, *argv])
  old_term = signal.signal(signal.SIGTERM, _raise_terminated)
  try:
    if args.dry_run:
      _dry_run(args)
      return 0
    summary = sweep.run_sweep(
      args.grid,
      args.out,
      backend=args.backend,
      workers=args.workers,
      ray_address=args.ray_address,
      ray_num_cpus=args.ray_num_cpus,
      max_retries=args.max_retries,
      threads=args.threads,
      progress=args.progress,
      corun=args.corun,
      stop_after=args.stop_after,
    )
  except sweep.SpecError as exc:
    print(f"{PROG}: error: {exc}", file=sys.stderr)
    return 2
  except (KeyboardInterrupt, _Terminated) as exc:
    name = "SIGTERM" if isinstance(exc, _Terminated) else "SIGINT"
    print(
      f"{PROG}: {name}: running populations checkpointed and stopped; resume with: {resume}", file=sys.stderr
    )
    return 143 if name == "SIGTERM" else 130
  finally:
    signal.signal(signal.SIGTERM, old_term)
  r = summary.runs
  print(
    f"runs: {r['done']} done, {r['failed']} failed, {r['pending'] + r['running']} left, in "
    f"{summary.populations} population(s), {summary.wall_s:.1f} s; results: {summary.results.resolve()}"
  )
  for pop_id, err in summary.failed:
    first = (err or "").strip().splitlines()[:1]
    print(f"  failed: {pop_id}: {first[0] if first else ''}")
  if summary.failed:
    return 1
  return 3 if r["pending"] + r["running"] else 0


if __name__ == "__main__":
  sys.exit(main())

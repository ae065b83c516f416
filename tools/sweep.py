"""bitterwarp-sweep: run the study grid (configs x tasks x replay ratios x seeds) to completion, resumably.

    bitterwarp-sweep --spec grid.toml --out runs/study              # local: one worker per GPU (or CPU)
    bitterwarp-sweep --spec grid.toml --out runs/study --dry-run    # the populations it would run
    bitterwarp-sweep --configs '*+ln+*' none+none+none --tasks hopper-hop --rr 2 16 --seeds 0 1 2 \\
        --steps 1000000 --eval-interval 10000 --out runs/ln
    bitterwarp-sweep --spec grid.toml --out runs/study --backend ray --ray-address auto   # a Ray cluster
    bitterwarp-sweep --out runs/study --status                       # the ledger, per population
    bitterwarp-report runs/study/results --out report/               # the study's figures

Everything is checked before any compute (names, patterns, sizes, the ledger's settings). Rerunning
the same command resumes: finished runs are kept, interrupted populations continue from their last
checkpoint, failed ones retry up to --max-retries times. Flags override the spec file's values.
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
import sys
from pathlib import Path
from typing import Annotated, Literal

import tyro

from bitterwarp.trainer.config import all_config_names
from bitterwarp.trainer.study import sweep


@dataclasses.dataclass(frozen=True)
class Args:
  grid: Annotated[sweep.SweepSpec, tyro.conf.arg(name="")] = sweep.SweepSpec()
  """The grid (defaults: one config, cartpole-swingup, 3 seeds; pass the study's values)."""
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
  default = Args()
  try:
    path = _spec_arg(argv)
    if path:
      default = Args(grid=sweep.load_spec(path), spec=Path(path))
  except sweep.SpecError as exc:
    print(f"bitterwarp-sweep: error: {exc}", file=sys.stderr)
    return 2
  try:
    args = tyro.cli(Args, args=argv, default=default, prog="bitterwarp-sweep")
  except ValueError as exc:  # TrainConfig-level checks of the loop settings
    print(f"bitterwarp-sweep: error: {exc}", file=sys.stderr)
    return 2
  if args.status:
    if not (args.out / sweep.LEDGER_NAME).is_file():
      print(f"bitterwarp-sweep: error: no ledger in {args.out}", file=sys.stderr)
      return 2
    print(sweep.status_table(args.out))
    return 0
  logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
  try:
    if args.dry_run:
      runs, plans, warnings = sweep.plan(args.grid, args.out, max(args.workers, 1))
      for w in warnings:
        print(f"warning: {w}")
      print(
        f"{len(runs)} runs; {len(runs) - sum(p.n_agents for p in plans)} already in the ledger at {args.out}"
      )
      print(f"{len(plans)} new population(s):")
      for p in plans:
        configs = ", ".join(p.configs)
        print(f"  {p.task} rr{p.replay_ratio} P={p.n_agents}: configs {configs}; seeds {list(p.seeds)}")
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
    print(f"bitterwarp-sweep: error: {exc}", file=sys.stderr)
    return 2
  except KeyboardInterrupt:
    print("bitterwarp-sweep: interrupted; rerun the same command to resume", file=sys.stderr)
    return 130
  r = summary.runs
  print(
    f"runs: {r['done']} done, {r['failed']} failed, {r['pending'] + r['running']} left, in "
    f"{summary.populations} population(s), {summary.wall_s:.1f} s; results: {summary.results}"
  )
  for pop_id, err in summary.failed:
    first = (err or "").strip().splitlines()[:1]
    print(f"  failed: {pop_id}: {first[0] if first else ''}")
  if summary.failed:
    return 1
  return 3 if r["pending"] + r["running"] else 0


if __name__ == "__main__":
  sys.exit(main())

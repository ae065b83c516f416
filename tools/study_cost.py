"""What the whole study costs in GPU hours, from measured training-loop iterations.

    python -m tools.study_cost    # docs/study/full_study.toml on docs/data/2026-12-21-loop-h200
    python -m tools.study_cost --spec SPEC --data DIR --memory-gb 80 --gpus 8 --nodes 1 4

The study (Nauman et al., 2024) is 80 configurations x 14 tasks x RR 2 and 16 x 10 seeds x 1M env
steps. The sweep's own planner (`trainer.study.sweep.pack`) cuts the spec's runs into populations that
fit one card's memory (a 1M-step replay per agent: about 400 hopper agents on 140 GB, but only
50-60 dog agents), and each population runs 1M iterations.

An iteration's time at P agents is modelled per part from `tools/bench_loop` rows (their `--out`
JSON files), fitted per task:

    iteration(P, RR) = world step(P) + rest(P) (act, store, validation) + RR x one update(P)

Each part is linear in P through a task's measured points (dog-run: P = 10 and 400). With one
point only, each part is scaled by P / P0: a lower bound below P0, since it drops the fixed costs.
A task with no file borrows a measured task's learner and its own env step from `BORROW` (an
estimate, marked as such in the table).
"""

from __future__ import annotations

import collections
import dataclasses
import glob
import json
import os
import sys

import numpy as np
import tyro

# Tasks without a measured file: (measured task whose learner they borrow, env step ms or None for
# the learner task's own). MetaWorld's env step: 1,024 worlds over the env's control steps/s at
# 1,024 worlds (H100, 2026-12-13, docs/benchmarks.md "The other tasks"), an upper bound for fewer
# worlds; its learner (obs 39, act 4) borrows hopper's (obs 15, act 4).
_MW_STEP_MS = 1024 / 180_000 * 1e3
BORROW = {
  "acrobot-swingup": ("hopper-hop", None),
  "humanoid-run": ("humanoid-walk", None),
  "dog-trot": ("dog-run", None),
  **{
    t: ("hopper-hop", _MW_STEP_MS)
    for t in (
      "mw-reach",
      "mw-push",
      "mw-hammer",
      "mw-sweep",
      "mw-coffee-push",
      "mw-stick-pull",
      "mw-hand-insert",
    )
  },
}
PARTS = ("world", "rest", "update")


@dataclasses.dataclass(frozen=True)
class Args:
  spec: str = "docs/study/full_study.toml"
  """The sweep spec to cost (its runs, steps and loop sizes)."""
  data: str = "docs/data/2026-12-21-loop-h200"
  """Folder of `tools/bench_loop --out` JSON files (any P and RR; the study's network sizes)."""
  memory_gb: float = 140.0
  """Memory of one card for the planner (an H200: about 140 GB)."""
  gpus: int = 8
  """GPUs per node, for the node and cluster rows."""
  nodes: tuple[int, ...] = (1, 4, 16)
  """Cluster sizes (nodes of `gpus` GPUs) to cost."""


@dataclasses.dataclass(frozen=True)
class Model:
  """One task's iteration model: each part's ms as a line in P, through the measured points."""

  points: dict[str, list[tuple[int, float]]]
  source: str

  def part(self, name: str, P: int) -> float:
    pts = sorted(self.points[name])
    if len(pts) == 1:
      ((p0, t0),) = pts
      return t0 * P / p0
    (p0, t0), (p1, t1) = pts[0], pts[-1]
    return t0 + (t1 - t0) * (P - p0) / (p1 - p0)

  def iteration_ms(self, P: int, rr: int) -> float:
    return self.part("world", P) + self.part("rest", P) + rr * self.part("update", P)


def load_models(folder: str) -> tuple[dict[str, Model], str]:
  """Reads bench_loop files; returns each measured task's model and the cards they ran on."""
  points: dict[str, dict[str, dict[int, float]]] = collections.defaultdict(
    lambda: collections.defaultdict(dict)
  )
  files, cards = collections.defaultdict(list), set()
  for path in sorted(glob.glob(os.path.join(folder, "*.json"))):
    with open(path) as f:
      run = json.load(f)
    row = run["rows"][0]
    st, parts = row["settings"], row["parts_ms"]
    P = st["P"]
    measured = {
      "world": parts["world_step"],
      "rest": parts["act"] + parts["store"] + parts["val_step"],
      "update": row["update_ms"],
    }
    for name, ms in measured.items():
      points[st["task"]][name].setdefault(P, ms)
    files[st["task"]].append(os.path.basename(path))
    cards.add(run["device"])
  if not points:
    raise ValueError(f"no bench_loop files in {folder}")
  models = {
    task: Model({n: sorted(pts[n].items()) for n in PARTS}, ", ".join(files[task]))
    for task, pts in points.items()
  }
  return models, " / ".join(sorted(cards))


def with_borrowed(measured: dict[str, Model]) -> dict[str, Model]:
  """Every study task's model: measured, or borrowed (see `BORROW`)."""
  out = dict(measured)
  for task, (learner, env_ms) in BORROW.items():
    if task in out or learner not in measured:
      continue
    m = measured[learner]
    points = dict(m.points)
    how = f"estimate: as {learner}"
    if env_ms is not None:
      points["world"] = [(1, env_ms), (1024, env_ms)]  # flat: the 1,024-world time bounds fewer
      how = f"estimate: learner of {learner}, env step from its control rate"
    out[task] = Model(points, how)
  return out


def main(argv: list[str] | None = None) -> int:
  args = tyro.cli(Args, args=argv)
  from bitterwarp.trainer.study import sweep

  try:
    models, card = load_models(args.data)
    spec = sweep.load_spec(args.spec)
    runs, _ = sweep.validate(spec)
    plans = sweep.pack(runs, spec, int(args.memory_gb * 1e9))
  except (OSError, ValueError, KeyError, sweep.SpecError) as e:
    print(f"study_cost: {e}", file=sys.stderr)
    return 2
  models = with_borrowed(models)
  if missing := sorted({p.task for p in plans} - set(models)):
    print(f"study_cost: no measurement or estimate for {missing}", file=sys.stderr)
    return 2
  cells: dict[tuple[str, int], list[float]] = collections.defaultdict(list)
  sizes: dict[tuple[str, int], list[int]] = collections.defaultdict(list)
  for p in plans:
    P = len(p.configs) * len(p.seeds)
    cells[p.task, p.replay_ratio].append(spec.steps * models[p.task].iteration_ms(P, p.replay_ratio) / 3.6e6)
    sizes[p.task, p.replay_ratio].append(P)
  print(
    f"{len(runs):,} runs of {args.spec} in {len(plans)} populations planned for {args.memory_gb:g} GB "
    f"per card; iteration model from {args.data} ({card}):\n"
  )
  print("| task | RR | populations x P | ms per iteration | GPU-hours | model from |")
  print("|---|---|---|---|---|---|")
  total = 0.0
  for (task, rr), hours in sorted(cells.items(), key=lambda kv: -sum(kv[1])):
    Ps = sizes[task, rr]
    P = int(np.median(Ps))
    total += sum(hours)
    print(
      f"| {task} | {rr} | {len(Ps)} x {P} | {models[task].iteration_ms(P, rr):.1f} | {sum(hours):,.0f} | "
      f"{models[task].source} |"
    )
  longest = max(h for hs in cells.values() for h in hs)
  print(
    f"\nWhole grid: {total:,.0f} GPU-hours = {total / 24:,.1f} days on one card, "
    f"{total / args.gpus / 24:,.1f} days on one {args.gpus}-GPU node."
  )
  for n in args.nodes:
    wall = max(total / (n * args.gpus), longest)
    print(
      f"- {n} node(s) of {args.gpus} GPUs: {wall:,.0f} h ({wall / 24:,.1f} days); the longest "
      f"single population takes {longest:,.0f} h"
    )
  return 0


if __name__ == "__main__":
  sys.exit(main())

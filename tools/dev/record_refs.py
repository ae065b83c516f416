"""Records the reference side of the rollout-return tests into tests/data/rollout_refs/<task>.json.

    python -m tools.dev.record_refs                                  # every task (~20 min, 2-core CPU)
    python -m tools.dev.record_refs --tasks humanoid-walk mw-hammer  # some

Each file holds the reference's per-episode returns (dm_control's random policy; metaworld's
scripted and random policies) with their seeds, episode counts and the versions of the packages
that made them; `tests/rollout_refs.py` defines the sizes and seeds (`REFS`), runs the episodes and
reads the files back. Rerun it after upgrading mujoco, dm_control, metaworld, gymnasium or numpy
(each task's `test_rollout_reference_is_live` fails until then), or after changing a paired task's
World layouts (mw-hammer: its episodes start from the World's layouts).
"""

from __future__ import annotations

import dataclasses
import os
import sys
import time

import tyro

TESTS = os.path.normpath(os.path.join(os.path.dirname(__file__), "..", "..", "tests"))
sys.path.insert(0, TESTS)  # the parity harness

import rollout_refs  # noqa: E402


@dataclasses.dataclass(frozen=True)
class Args:
  tasks: tuple[str, ...] = tuple(rollout_refs.REFS)
  """Tasks to record (keys of `rollout_refs.REFS`)."""


def main(args: Args) -> None:
  for name in args.tasks:
    t0 = time.perf_counter()
    rec = rollout_refs.record(name)
    print(f"{rollout_refs.path(name)}: {time.perf_counter() - t0:.1f} s, {rec['versions']}", flush=True)


if __name__ == "__main__":
  main(tyro.cli(Args))

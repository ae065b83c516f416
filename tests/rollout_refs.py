"""Recorded reference sides of the rollout-return checks (tests/data/rollout_refs/<task>.json).

A rollout check compares a World's episode returns with the reference's (dm_control's random-policy
episodes; metaworld's scripted and random episodes). The reference side is deterministic given
its seeds and the installed packages, so it is recorded once, with the package versions, by

    python -m tools.dev.record_refs                      # every file
    python -m tools.dev.record_refs --tasks mw-hammer    # some

and the checks read the file. Each task's `test_rollout_reference_is_live` replays the first
episodes live and asserts they equal the recorded ones (relative 1e-12), so a change of the
reference packages (or of the reference code) shows as a failure that names the versions and the
command above. When the installed versions differ from the recorded ones, every rollout assertion
message says so.

The reference side is seeded on its own: dm_control's task RNG is re-seeded with `env_seed` before
the first episode (the tests share a cached env, so its RNG state otherwise depends on the tests
that ran before), and each metaworld policy gets a fresh env built with its own seed.
"""

from __future__ import annotations

import dataclasses
import importlib.metadata
import json
import os

import numpy as np

import mw_parity
import parity

DATA = os.path.join(os.path.dirname(__file__), "data", "rollout_refs")
REGENERATE = "python -m tools.dev.record_refs"
# The packages each kind of reference runs on (numpy: the action RNG; gymnasium: metaworld's seeding).
PACKAGES = {
  "dmc": ("mujoco", "dm_control", "numpy"),
  "metaworld": ("mujoco", "metaworld", "gymnasium", "numpy"),
}
LIVE_EPISODES = 2  # episodes replayed live per DMC task (one per policy for metaworld)


@dataclasses.dataclass(frozen=True)
class DMCRef:
  """A dm_control task's recorded random-policy episodes.

  Attributes:
    episodes: recorded episodes.
    steps: control steps per episode (None: whole episodes, to dm_control's time limit).
    env_seed: seed of dm_control's task RNG (initial states) before the first episode.
    action_seed: seed of the uniform actions (`parity.random_returns_dm`).
  """

  episodes: int
  steps: int | None = None
  env_seed: int = 2
  action_seed: int = 2


@dataclasses.dataclass(frozen=True)
class MWRef:
  """A MetaWorld task's recorded scripted and random episodes.

  Attributes:
    env: metaworld's environment name.
    episodes: recorded episodes per policy.
    paired: episode i starts from the layout of world i of `mw_parity.world_rollouts(task, pol,
      episodes, world_seed)` (recorded as `rand_vecs`; the check asserts the World's are the same).
    world_seed: the World's seed of a paired recording.
    env_seed: seed of the fresh env of each policy (scripted: env_seed, random: env_seed + 1).
    action_seed: seed of the random policy's uniform actions.
  """

  env: str
  episodes: int
  paired: bool = False
  world_seed: int = 5
  env_seed: int = 0
  action_seed: int = 7


# Sizes: see each task test's rollout check for why.
REFS: dict[str, DMCRef | MWRef] = {
  "acrobot-swingup": DMCRef(300),
  "hopper-hop": DMCRef(100),
  "humanoid-walk": DMCRef(500),
  "quadruped-run": DMCRef(500),
  "dog-trot": DMCRef(100, steps=100),
  "mw-hand-insert": MWRef("hand-insert-v3", 100),
  "mw-reach": MWRef("reach-v3", 100),
  "mw-push": MWRef("push-v3", 100),
  "mw-coffee-push": MWRef("coffee-push-v3", 100),
  "mw-stick-pull": MWRef("stick-pull-v3", 100),
  "mw-hammer": MWRef("hammer-v3", 20, paired=True),
  "mw-sweep": MWRef("sweep-v3", 100),
}


def kind(name: str) -> str:
  return "dmc" if isinstance(REFS[name], DMCRef) else "metaworld"


def versions(k: str) -> dict[str, str]:
  return {p: importlib.metadata.version(p) for p in PACKAGES[k]}


def path(name: str) -> str:
  return os.path.join(DATA, f"{name}.json")


def _dmc_episodes(name: str, env, episodes: int) -> tuple[np.ndarray, np.ndarray]:
  r = REFS[name]
  env.task.random.seed(r.env_seed)
  return parity.random_returns_dm(env, episodes, seed=r.action_seed, steps=r.steps)


def _mw_episodes(name: str, policy: str, episodes: int, rand_vecs=None) -> tuple[np.ndarray, np.ndarray]:
  from bitterwarp.tasks import metaworld_ref

  r = REFS[name]
  scripted = policy == "scripted"
  env = metaworld_ref.make_env(r.env, seed=r.env_seed + (0 if scripted else 1))
  pol = metaworld_ref.policy(r.env) if scripted else None
  return mw_parity.ref_rollouts(env, pol, episodes, r.action_seed, rand_vecs)


def _paired_layouts(name: str) -> np.ndarray:
  """The layouts (random vectors) of a paired task's rollout worlds, scripted first."""
  from bitterwarp import tasks
  from bitterwarp.kernels.world import World

  r = REFS[name]
  task = tasks.make(name)
  world = World(task, 2 * r.episodes, device="cpu", seed=r.world_seed)
  return task.buffers(world).rand_vec.numpy().astype(np.float64)


def record(name: str) -> dict:
  """Runs the reference side of `name`'s rollout check and writes its file."""
  r = REFS[name]
  k = kind(name)
  out = {"task": name, "kind": k, "versions": versions(k), "command": f"{REGENERATE} --tasks {name}"}
  out.update(dataclasses.asdict(r))
  if k == "dmc":
    from bitterwarp import tasks

    rets, lens = _dmc_episodes(name, tasks.make(name).env, r.episodes)
    out.update(returns=rets.tolist(), lengths=lens.tolist())
  else:
    layouts = _paired_layouts(name) if r.paired else None
    for j, policy in enumerate(("scripted", "random")):
      rv = layouts[j * r.episodes : (j + 1) * r.episodes] if r.paired else None
      rets, succ = _mw_episodes(name, policy, r.episodes, rv)
      out[policy] = {"returns": rets.tolist(), "success": succ.tolist()}
      if rv is not None:
        out[policy]["rand_vecs"] = rv.tolist()
  os.makedirs(DATA, exist_ok=True)
  with open(path(name), "w") as f:
    json.dump(out, f, indent=0)
    f.write("\n")
  return out


def load(name: str) -> dict:
  """The recorded file of `name`, its lists as float64 arrays, with `note` (see `note`)."""
  with open(path(name)) as f:
    rec = json.load(f)
  for part in (rec, rec.get("scripted", {}), rec.get("random", {})):
    for key in ("returns", "lengths", "success", "rand_vecs"):
      if key in part:
        part[key] = np.asarray(part[key], dtype=np.int64 if key == "lengths" else np.float64)
  rec["note"] = note(rec)
  made = {k: rec[k] for k in dataclasses.asdict(REFS[name])}
  if made != dataclasses.asdict(REFS[name]):
    raise AssertionError(f"{path(name)} was made with {made}, not REFS' {REFS[name]}: run `{rec['command']}`")
  return rec


def note(rec: dict) -> str:
  """What an assertion message says about the recording: its versions against the installed ones."""
  now = versions(rec["kind"])
  diff = {p: (v, now[p]) for p, v in rec["versions"].items() if now.get(p) != v}
  where = f"reference recorded in tests/data/rollout_refs/{rec['task']}.json"
  if not diff:
    return f"{where} with the installed {rec['versions']}"
  changed = ", ".join(f"{p} {a} (installed {b})" for p, (a, b) in diff.items())
  return f"{where} with {changed}: regenerate it with `{rec['command']}`"


def check_live(name: str, env=None) -> dict:
  """The first episodes of the recording, replayed live, equal the recorded ones (rtol 1e-12).

  `env`: a DMC task's reference env (the tests' shared one; its task RNG is re-seeded).
  """
  rec = load(name)
  msg = (
    f"the live reference differs from the {rec['note']}; if the change is intended, run `{rec['command']}`"
  )
  if rec["kind"] == "dmc":
    rets, lens = _dmc_episodes(name, env, LIVE_EPISODES)
    np.testing.assert_array_equal(lens, rec["lengths"][:LIVE_EPISODES], err_msg=msg)
    np.testing.assert_allclose(rets, rec["returns"][:LIVE_EPISODES], rtol=1e-12, atol=0, err_msg=msg)
    return {"episodes": LIVE_EPISODES, "returns": rets.tolist()}
  report = {}
  for policy in ("scripted", "random"):
    part = rec[policy]
    rv = part["rand_vecs"][:1] if "rand_vecs" in part else None
    rets, succ = _mw_episodes(name, policy, 1, rv)
    np.testing.assert_allclose(rets, part["returns"][:1], rtol=1e-12, atol=0, err_msg=f"{policy}: {msg}")
    np.testing.assert_array_equal(succ, part["success"][:1], err_msg=f"{policy}: {msg}")
    report[policy] = float(rets[0])
  return report

"""Contact-rich, policy-like states of dog, humanoid and quadruped for the one-step parity test.

    python -m tools.dev.parity_states                # writes tests/data/parity_states_<task>.npz
    python -m tools.dev.parity_states --tasks dog-run --states 36

The states are what training visits, not the test suite's start distribution: mid-episode
states (`--first`..`--last` control steps into an episode) of dm_control's own physics under a
policy-like behaviour: per episode a random linear-tanh policy of the observation, a =
clip(tanh(W obs + b) + N(0, noise)), W ~ N(0, 1/obs_dim), b ~ N(0, 0.5). Of each task's states,
a third are taken as they are, a third get their hinge/slide joints perturbed by N(0, 0.2) rad
(then re-forwarded), a third get their velocities tripled: the harsh variants of issue #24.

Each file holds, per state: the physics state (qpos, qvel, act, ctrl, qacc_warmstart, time), the
action of the next step, the variant (0 as is, 1 perturbed, 2 tripled velocities), C MuJoCo's
contact and constraint counts at the state (ncon, nefc), the steps into the episode, and the
largest nefc C reached at any substep of the behaviour episodes (`max_nefc_rollout`, for the
task's buffer sizes). `tests/test_parity_states.py` steps both simulators from them.
"""

from __future__ import annotations

import dataclasses
import os
import time

import mujoco
import numpy as np
import tyro

from bitterwarp import tasks

VARIANTS = ("as_is", "perturbed", "fast")
DEFAULT_TASKS = ("dog-run", "humanoid-run", "quadruped-run")
OUT = os.path.join(os.path.dirname(__file__), "..", "..", "tests", "data")


@dataclasses.dataclass(frozen=True)
class Args:
  tasks: tuple[str, ...] = DEFAULT_TASKS
  """Tasks to sample (DMC tasks with a dm_control reference)."""
  states: int = 36
  """States per task (a multiple of 3: as-is, perturbed, fast)."""
  per_episode: int = 4
  """States taken per behaviour episode."""
  first: int = 200
  """Earliest control step of a state in its episode."""
  last: int = 950
  """Latest control step of a state in its episode."""
  noise: float = 0.3
  """Standard deviation of the action noise."""
  seed: int = 0
  """Seed of the policies, the noise, the sampled steps and the perturbations."""
  out: str = OUT
  """Folder of the .npz files."""


def _flat_obs(obs: dict) -> np.ndarray:
  return np.concatenate([np.asarray(v, dtype=np.float64).ravel() for v in obs.values()])


def _perturb(rng, m: mujoco.MjModel, d: mujoco.MjData, variant: int) -> None:
  if variant == 1:
    for j in range(m.njnt):
      if m.jnt_type[j] in (mujoco.mjtJoint.mjJNT_HINGE, mujoco.mjtJoint.mjJNT_SLIDE):
        d.qpos[m.jnt_qposadr[j]] += rng.normal(0.0, 0.2)
  elif variant == 2:
    d.qvel[:] *= 3.0
  mujoco.mj_forward(m, d)


def sample(name: str, args: Args) -> dict[str, np.ndarray]:
  """`args.states` states of task `name` (see the module docstring)."""
  task = tasks.make(name)
  env = task.env
  m, d = env.physics.model.ptr, env.physics.data.ptr
  rng = np.random.default_rng([args.seed, sum(map(ord, name))])
  spec = env.action_spec()
  lo, hi = spec.minimum, spec.maximum
  obs_dim, nu = task.spec.obs_dim, spec.shape[0]
  keys = ("qpos", "qvel", "act", "ctrl", "qacc_warmstart")
  out: dict[str, list] = {k: [] for k in (*keys, "time", "action", "variant", "ncon", "nefc", "step")}
  max_nefc = 0
  variant = 0
  while len(out["qpos"]) < args.states:
    w = rng.normal(0.0, 1.0 / np.sqrt(obs_dim), (nu, obs_dim))
    b = rng.normal(0.0, 0.5, nu)

    def act(obs, w=w, b=b):
      a = np.tanh(w @ _flat_obs(obs) + b) + rng.normal(0.0, args.noise, nu)
      return np.clip(a, lo, hi)

    ts = env.reset()
    at = set(rng.choice(np.arange(args.first, args.last + 1), args.per_episode, replace=False).tolist())
    for t in range(args.last + 1):
      if t in at and len(out["qpos"]) < args.states:
        saved = mujoco.MjData(m)
        mujoco.mj_copyData(saved, m, d)
        _perturb(rng, m, d, variant)
        a = act(env._task.get_observation(env.physics))
        for k in keys:
          out[k].append(getattr(d, k).copy())
        out["time"].append(d.time)
        out["action"].append(a)
        out["variant"].append(variant)
        out["ncon"].append(d.ncon)
        out["nefc"].append(d.nefc)
        out["step"].append(t)
        variant = (variant + 1) % len(VARIANTS)
        mujoco.mj_copyData(d, m, saved)  # the behaviour episode goes on unperturbed
      ts = env.step(act(ts.observation))
      max_nefc = max(max_nefc, int(d.nefc))
      if ts.last():
        break
  arrays = {k: np.asarray(v) for k, v in out.items()}
  arrays["max_nefc_rollout"] = np.array(max_nefc)
  return arrays


def main(args: Args) -> None:
  if args.states % len(VARIANTS):
    raise SystemExit(f"--states must be a multiple of {len(VARIANTS)}, got {args.states}")
  os.makedirs(args.out, exist_ok=True)
  for name in args.tasks:
    t0 = time.perf_counter()
    arrays = sample(name, args)
    path = os.path.join(args.out, f"parity_states_{name}.npz")
    np.savez_compressed(path, **arrays)
    print(
      f"{name}: {len(arrays['qpos'])} states, ncon max {arrays['ncon'].max()}, "
      f"nefc max {arrays['nefc'].max()} "
      f"(behaviour episodes: nefc max {int(arrays['max_nefc_rollout'])}) -> {os.path.relpath(path)} "
      f"in {time.perf_counter() - t0:.0f} s"
    )


if __name__ == "__main__":
  main(tyro.cli(Args))

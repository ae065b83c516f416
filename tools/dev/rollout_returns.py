"""Rollout returns of dog-run / dog-trot: dm_control against the World, same policy, same starts.

    python -m tools.dev.rollout_returns                          # both tasks, both policies, batch 0
    python -m tools.dev.rollout_returns --tasks dog-run --batch 1  # 64 more episodes, pooled with batch 0
    python -m tools.dev.rollout_returns --pool-only               # the pooled summaries of the batches

Issue #24: where mujoco_warp's contacts differ from C MuJoCo's (box-box, capsule-ellipsoid), one-step
parity cannot hold; this measures the effect on whole-episode returns instead. Per task, `episodes`
reset states are drawn by dm_control (`env.reset()`, seeded) and each is run for a whole episode
(1000 control steps) three times:
- C: dm_control from the reset state;
- W: the World (mujoco_warp, CPU) from the same state (`World.load_mujoco_states`), all episodes
  batched;
- C32: dm_control from the reset state rounded to float32 (qpos, qvel, act, qacc_warmstart; then
  dm_control's reset forward, actuation disabled): the chaos baseline. The World starts from the
  float32 state too, so C32 - C is how far returns drift from a rounding alone.

Policies (both deterministic given the episode, the same on all three sides, actions rounded to
float32 as the World applies them):
- `gait`: closed loop, a = clip(fb tanh(W obs + b) + amp sin(2 pi t / period + phase), -1, 1),
  one fixed W ~ N(0, 1/obs_dim), b ~ N(0, 0.5), phase ~ U[0, 2 pi) per task: the observation's
  differences feed back into the actions;
- `random`: open loop, a ~ U[-1, 1] drawn per episode and step (the same sequence on each side).

Reported per (task, policy): mean returns of each side, the percentile-bootstrap 99% CI of mean(W) -
mean(C) as independent samples (`tests/parity.py`'s `bootstrap_diff_ci`), the paired differences W - C
and C32 - C per episode (mean, std, paired bootstrap 99% CI of the mean; and W - C32), how much the dog
moves (mean root horizontal speed, mean forward velocity `torso_com_velocity[0]`, mean torso
height), and how fast paired episodes part (`divergence`: |W - C| and |C32 - C| of the return over the
first k steps). Each run writes `<task>_b<batch>.json` under `--out`, then `<task>.json`, every batch
of the task pooled (returns joined; the divergence stays per batch).
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import subprocess
import sys
import time

import mujoco
import numpy as np
import torch
import tyro

from bitterwarp import tasks
from bitterwarp.kernels.world import World

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "..", "tests"))
import parity  # noqa: E402

OUT = os.path.join(os.path.dirname(__file__), "..", "..", "docs", "data", "2026-12-24-dog-rollout-returns")
KEYS = ("qpos", "qvel", "act", "qacc_warmstart")


@dataclasses.dataclass(frozen=True)
class Args:
  tasks: tuple[str, ...] = ("dog-run", "dog-trot")
  """Tasks to run."""
  policies: tuple[str, ...] = ("gait", "random")
  """Policies to run (gait, random)."""
  episodes: int = 64
  """Episodes per task and policy (one World of this many worlds)."""
  steps: int = 1000
  """Control steps per episode (1000: a whole episode)."""
  fb: float = 0.3
  """Gait policy: weight of the observation feedback tanh(W obs + b)."""
  amp: float = 0.8
  """Gait policy: amplitude of the sinusoid."""
  period: int = 40
  """Gait policy: period of the sinusoid in control steps (40: 0.6 s)."""
  seed: int = 0
  """Seed of the gait policy's parameters (one policy for every batch)."""
  batch: int = 0
  """Batch of episodes: seeds the reset states and the random actions; batches of a task pool."""
  pool_only: bool = False
  """Only pool the batch files under `--out` into each task's summary."""
  nconmax: int = 256
  """Contacts per world of the World (above the task's default: violent states)."""
  njmax: int = 1024
  """Constraint rows per world of the World."""
  out: str = OUT
  """Folder of the JSON files."""


class Policy:
  """The deterministic policy of one task: `gait` (closed loop) or `random` (open loop)."""

  def __init__(self, kind: str, obs_dim: int, nu: int, episodes: int, steps: int, args: Args):
    rng = np.random.default_rng([args.seed, 1])
    self.kind, self.fb, self.amp, self.period = kind, args.fb, args.amp, args.period
    self.w = rng.normal(0.0, 1.0 / np.sqrt(obs_dim), (nu, obs_dim))
    self.b = rng.normal(0.0, 0.5, nu)
    self.phase = rng.uniform(0.0, 2.0 * np.pi, nu)
    if kind == "random":
      self.table = np.random.default_rng([args.batch, 2]).uniform(-1.0, 1.0, (episodes, steps, nu))
      self.table = self.table.astype(np.float32)
    elif kind != "gait":
      raise ValueError(f"unknown policy {kind!r}")

  def __call__(self, obs: np.ndarray, t: int, episode: np.ndarray) -> np.ndarray:
    """(n, nu) float32 actions for (n, obs_dim) observations at step t of episodes `episode`."""
    if self.kind == "random":
      return self.table[episode, t]
    z = np.tanh(obs.astype(np.float64) @ self.w.T + self.b)
    a = self.fb * z + self.amp * np.sin(2.0 * np.pi * t / self.period + self.phase)
    return np.clip(a, -1.0, 1.0).astype(np.float32)


def _reset_states(env, n: int, seed: int) -> list[mujoco.MjData]:
  env.task.random.seed(seed)
  states = []
  for _ in range(n):
    env.reset()
    states.append(parity.snapshot(env.physics.model.ptr, env.physics.data.ptr))
  return states


def _motion(spec) -> tuple[slice, slice]:
  sl = spec.obs_slices()
  return sl["torso_com_velocity"], sl["torso_pelvis_height"]


def run_world(task, states, policy: Policy, steps: int, args: Args) -> dict[str, np.ndarray]:
  n = len(states)
  world = World(task, n, device="cpu", seed=1, on_overflow="raise", nconmax=args.nconmax, njmax=args.njmax)
  world.load_mujoco_states(states)
  vel, height = _motion(task.spec)
  ret, speed, vx, h = (np.zeros(n) for _ in range(4))
  rew = np.zeros((n, steps))
  episode = np.arange(n)
  for t in range(steps):
    obs = world.torch.obs.numpy()
    world.step(torch.as_tensor(policy(obs, t, episode)))
    rew[:, t] = world.torch.reward.numpy()
    ret += rew[:, t]
    if t < steps - 1:  # the last step's outputs are those of the next episode's reset
      obs = world.torch.obs.numpy()
      speed += np.linalg.norm(world.d.qvel.numpy()[:, :2], axis=1)
      vx += obs[:, vel][:, 0]
      h += obs[:, height][:, 0]
  world.check_overflow()
  k = max(steps - 1, 1)
  return {"ret": ret, "rew": rew, "speed": speed / k, "vx": vx / k, "height": h / k}


def _dm_load_reset(env, state: mujoco.MjData, f32: bool) -> None:
  """A reset state into dm_control (after `env.reset()`), as dm_control's reset ends it."""
  d = env.physics.data.ptr
  for k in KEYS:
    v = getattr(state, k)
    getattr(d, k)[:] = v.astype(np.float32) if f32 else v
  d.ctrl[:] = state.ctrl
  d.time = state.time
  with env.physics.model.disable("actuation"):
    mujoco.mj_forward(env.physics.model.ptr, d)


def run_dm(task, states, policy: Policy, steps: int, f32: bool) -> dict[str, np.ndarray]:
  env = task.env
  vel, height = _motion(task.spec)
  out = {k: np.zeros(len(states)) for k in ("ret", "speed", "vx", "height")}
  out["rew"] = np.zeros((len(states), steps))
  for e, s in enumerate(states):
    env.reset()
    _dm_load_reset(env, s, f32)
    obs = parity.flat_obs(env._task.get_observation(env.physics))
    for t in range(steps):
      ts = env.step(policy(obs[None], t, np.array([e]))[0].astype(np.float64))
      out["rew"][e, t] = ts.reward or 0.0
      out["ret"][e] += out["rew"][e, t]
      obs = parity.flat_obs(ts.observation)
      if t < steps - 1:
        out["speed"][e] += np.linalg.norm(env.physics.data.qvel[:2])
        out["vx"][e] += obs[vel][0]
        out["height"][e] += obs[height][0]
  k = max(steps - 1, 1)
  for key in ("speed", "vx", "height"):
    out[key] /= k
  return out


def _paired(a: np.ndarray, b: np.ndarray) -> dict:
  """Mean, spread and percentile-bootstrap 99% CI (`parity.paired_diff_ci`) of the paired a - b."""
  d = a - b
  return {
    "mean": float(d.mean()),
    "std": float(d.std(ddof=1)),
    "mean_abs": float(np.abs(d).mean()),
    "ci99": list(parity.paired_diff_ci(a, b)),
  }


_SIDES = ("dm_control", "world", "dm_control_f32")
_MOTION = {"speed": "mean_root_speed", "vx": "mean_forward_velocity", "height": "mean_torso_height"}


def summarize(returns: dict[str, np.ndarray], motion: dict[str, dict[str, float]]) -> dict:
  """The report of one task and policy from per-episode returns and mean motion, per side."""
  c, w, c32 = (np.asarray(returns[k]) for k in _SIDES)
  lo, hi = parity.bootstrap_diff_ci(w, c)
  lo32, hi32 = parity.bootstrap_diff_ci(c32, c)
  side = {
    name: {"mean_return": float(r.mean()), "std_return": float(r.std(ddof=1)), **motion[name]}
    for name, r in zip(_SIDES, (c, w, c32), strict=True)
  }
  return {
    "episodes": int(c.size),
    "sides": side,
    "world_minus_dm_ci99": [lo, hi],
    "zero_inside": bool(lo <= 0.0 <= hi),
    "dm_f32_minus_dm_ci99": [lo32, hi32],
    "paired_world_minus_dm": _paired(w, c),
    "paired_dm_f32_minus_dm": _paired(c32, c),
    # Any perturbation of a start parts from C alike (W - C and C32 - C correlate): W against C32 is
    # the World against dm_control's own chaos.
    "paired_world_minus_dm_f32": _paired(w, c32),
    "returns": {k: np.asarray(returns[k]).tolist() for k in _SIDES},
  }


def divergence(c: np.ndarray, w: np.ndarray, c32: np.ndarray) -> dict:
  """How fast paired episodes part: |return over the first k steps, W - C| against C32 - C, per k.

  Rows of (episodes, steps) per-step rewards. A World whose physics parts from C's no faster than a
  float32 rounding of the start does is, over an episode, indistinguishable from C's own chaos.
  """
  out = {}
  cc, cw, c3 = (np.cumsum(x, axis=1) for x in (c, w, c32))
  for k in (10, 25, 50, 100, 200, 500, 1000):
    if k > c.shape[1]:
      break
    dw, d3 = np.abs(cw[:, k - 1] - cc[:, k - 1]), np.abs(c3[:, k - 1] - cc[:, k - 1])
    out[str(k)] = {
      "world_minus_dm_abs_median": float(np.median(dw)),
      "world_minus_dm_abs_mean": float(dw.mean()),
      "dm_f32_minus_dm_abs_median": float(np.median(d3)),
      "dm_f32_minus_dm_abs_mean": float(d3.mean()),
    }
  return out


def pool(out: str, name: str) -> dict | None:
  """Pools the batch files `<name>_b<k>.json` under `out` (returns joined; motion means of equal batches)."""
  paths = sorted(p for p in os.listdir(out) if p.startswith(f"{name}_b") and p.endswith(".json"))
  if not paths:
    return None
  batches = [json.load(open(os.path.join(out, p))) for p in paths]
  report = {k: batches[0][k] for k in ("task", "steps", "machine")}
  report |= {"batches": paths, "commits": sorted({b["commit"] for b in batches}), "policies": {}}
  for kind in sorted({kind for b in batches for kind in b["policies"]}):
    parts = {
      path: b["policies"][kind] for path, b in zip(paths, batches, strict=True) if kind in b["policies"]
    }
    returns = {k: np.concatenate([p["returns"][k] for p in parts.values()]) for k in _SIDES}
    motion = {
      k: {m: float(np.mean([p["sides"][k][m] for p in parts.values()])) for m in _MOTION.values()}
      for k in _SIDES
    }
    report["policies"][kind] = summarize(returns, motion)
    report["policies"][kind]["batches"] = list(parts)
    # (per-step rewards are not kept: the divergence is each batch's own)
    report["policies"][kind]["divergence_by_batch"] = {
      path: p["divergence"] for path, p in parts.items() if "divergence" in p
    }
  report["episodes"] = min(p["episodes"] for p in report["policies"].values())
  with open(os.path.join(out, f"{name}.json"), "w") as f:
    json.dump(report, f, indent=1)
  return report


def _commit() -> str:
  try:
    return subprocess.check_output(["git", "rev-parse", "HEAD"], text=True).strip()
  except (OSError, subprocess.CalledProcessError):
    return "unknown"


def main(args: Args) -> None:
  os.makedirs(args.out, exist_ok=True)
  for name in args.tasks if not args.pool_only else ():
    task = tasks.make(name)
    env = task.env
    states = _reset_states(env, args.episodes, args.batch)
    path = os.path.join(args.out, f"{name}_b{args.batch}.json")
    report = {
      "task": name,
      "episodes": args.episodes,
      "steps": args.steps,
      "args": dataclasses.asdict(args) | {"out": None},
      "commit": _commit(),
      "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPU cores, device cpu",
      "policies": {},
    }
    for kind in args.policies:
      policy = Policy(kind, task.spec.obs_dim, task.spec.act_dim, args.episodes, args.steps, args)
      t0 = time.perf_counter()
      c = run_dm(task, states, policy, args.steps, f32=False)
      c32 = run_dm(task, states, policy, args.steps, f32=True)
      t_dm = time.perf_counter() - t0
      t0 = time.perf_counter()
      w = run_world(task, states, policy, args.steps, args)
      t_w = time.perf_counter() - t0
      runs = dict(zip(_SIDES, (c, w, c32), strict=True))
      motion = {k: {m: float(r[key].mean()) for key, m in _MOTION.items()} for k, r in runs.items()}
      s = summarize({k: r["ret"] for k, r in runs.items()}, motion)
      s["divergence"] = divergence(c["rew"], w["rew"], c32["rew"])
      s["seconds"] = {"dm_control_two_runs": t_dm, "world": t_w}
      report["policies"][kind] = s
      with open(path, "w") as f:
        json.dump(report, f, indent=1)
      _print(name, kind, s)
  for name in args.tasks:
    pooled = pool(args.out, name)
    for kind, s in (pooled or {}).get("policies", {}).items():
      _print(f"{name} (pooled)", kind, s)


def _print(name: str, kind: str, s: dict) -> None:
  sd, pw, pc = s["sides"], s["paired_world_minus_dm"], s["paired_dm_f32_minus_dm"]
  print(
    f"{name} {kind}, {s['episodes']} episodes: return dm {sd['dm_control']['mean_return']:.2f} "
    f"world {sd['world']['mean_return']:.2f} dm_f32 {sd['dm_control_f32']['mean_return']:.2f}; "
    f"W-C CI99 [{s['world_minus_dm_ci99'][0]:.2f}, {s['world_minus_dm_ci99'][1]:.2f}]; "
    f"paired W-C {pw['mean']:.2f} +- {pw['std']:.2f}, C32-C {pc['mean']:.2f} +- {pc['std']:.2f}; "
    f"root speed dm {sd['dm_control']['mean_root_speed']:.2f} world {sd['world']['mean_root_speed']:.2f} m/s",
    flush=True,
  )


if __name__ == "__main__":
  main(tyro.cli(Args))

"""Parity harness: a bitterwarp task against its dm_control reference on the same states.

Every DMC task test calls these helpers, so each task is held to the same rules:
- scale: the largest |value| of an observation group over the test's states;
- kinematic groups and rewards: <= 1e-4 of scale on contact-free states (and after reset);
- force groups: <= 1e-3 of scale on >= 95% of all states, and every state outside that
  explained by a counted known cause (contact count or solver iteration count differs, in any
  substep of the control step; see NITER_OFFSETS);
- contact-free means no contact in either simulator at the start, in any substep, or at the end;
- contact states: the error distribution of next qpos/qvel is reported and bounded.

Set BITTERWARP_PARITY_OUT=<dir> to write each task's measured errors as JSON (docs/parity.md
is made from those files).
"""

from __future__ import annotations

import json
import os

import mujoco
import mujoco_warp as mjw
import numpy as np
import warp as wp

from bitterwarp.kernels.contacts import constraint_contacts_per_world
from bitterwarp.kernels.world import World

KIN_TOL = 1e-4
FORCE_TOL = 1e-3
FORCE_FRACTION = 0.95
# Solver iteration differences (mujoco_warp - C, per substep) that are not a known cause. mujoco_warp
# counts the Newton iteration whose line search returns alpha == 0 (and stops); C MuJoCo stops
# before counting it. So niter_w == niter_c + 1 is, often, the same solution: it is not accepted as
# an explanation, and such a state must meet the tolerance like any other (this rule only removes
# excuses). Measured (docs/mujoco_warp_parity.md): states whose only difference was this +1:
# hopper 81 / 150, quadruped-run 34 / 160, quadruped-walk 11 / 60, dog 18 / 120; none off tolerance.
NITER_OFFSETS = (0, 1)


def flat_obs(obs: dict) -> np.ndarray:
  return np.concatenate([np.asarray(v, dtype=np.float64).ravel() for v in obs.values()])


def dm_step(env, action: np.ndarray) -> tuple[float, np.ndarray]:
  """What dm_control's `Environment.step` does, without its episode bookkeeping."""
  env._task.before_step(action, env.physics)
  env.physics.step(env._n_sub_steps)
  env._task.after_step(env.physics)
  reward = float(env._task.get_reward(env.physics) or 0.0)
  return reward, flat_obs(env._task.get_observation(env.physics))


def dm_load(env, data: mujoco.MjData) -> None:
  """Puts a saved state into dm_control's physics and runs mj_forward."""
  d = env.physics.data.ptr
  for k in ("qpos", "qvel", "act", "ctrl", "qacc_warmstart"):
    getattr(d, k)[:] = getattr(data, k)
  d.time = data.time
  if env.physics.model.nmocap:
    d.mocap_pos[:] = data.mocap_pos
    d.mocap_quat[:] = data.mocap_quat
  mujoco.mj_forward(env.physics.model.ptr, d)


_STATE = mujoco.mjtState.mjSTATE_INTEGRATION


def snapshot(m: mujoco.MjModel, d: mujoco.MjData) -> mujoco.MjData:
  """d's state in a fresh MjData, forwarded: what `copy.deepcopy(d)` gives a loader.

  A deepcopy writes the whole arena (13 MB for acrobot, 48 MB for dog), so a few hundred saved states
  held gigabytes; a fresh MjData touches only what mj_forward writes. The full integration state
  (time, qpos, qvel, act, warm start, ctrl, applied forces, mocap) is copied, and so is sensordata,
  which `World.load_mujoco_states` reads as it is (after a reset, dm_control's forward ran with
  actuation disabled); the other derived fields are mj_forward's at that state.
  """
  state = np.empty(mujoco.mj_stateSize(m, _STATE))
  mujoco.mj_getState(m, d, state, _STATE)
  out = mujoco.MjData(m)
  mujoco.mj_setState(m, out, state, _STATE)
  mujoco.mj_forward(m, out)
  out.sensordata[:] = d.sensordata
  return out


def collect_states(env, n: int, seed: int, every: int = 7, perturb=None) -> list[mujoco.MjData]:
  """n states from random-action rollouts of the reference (on and off the start distribution).

  The first state of each episode is its reset state; later ones come every `every` steps.
  `perturb(rng, data)` may push a state off the scripted path (e.g. a falling humanoid).
  """
  rng = np.random.default_rng(seed)
  spec = env.action_spec()
  states: list[mujoco.MjData] = []
  env.reset()
  t = 0
  while len(states) < n:
    if t == 0 or t % every == 0:
      if perturb is not None and t > 0 and rng.random() < 0.3:
        perturb(rng, env.physics)
        mujoco.mj_forward(env.physics.model.ptr, env.physics.data.ptr)
      states.append(snapshot(env.physics.model.ptr, env.physics.data.ptr))
    ts = env.step(rng.uniform(spec.minimum, spec.maximum))
    t += 1
    if ts.last():
      env.reset()
      t = 0
  return states


def group_errors(spec, ref: np.ndarray, got: np.ndarray) -> dict[str, np.ndarray]:
  """Per-state max error of each observation group, relative to the group's scale."""
  out = {}
  for g in spec.obs_groups:
    sl = spec.obs_slices()[g.name]
    scale = max(np.abs(ref[:, sl]).max(), 1e-6)
    out[g.name] = np.abs(got[:, sl] - ref[:, sl]).max(axis=1) / scale
  return out


def check_reset_obs(task, env, states: list[mujoco.MjData]) -> dict:
  """Observation and reward at reset states.

  dm_control ends a reset with `Physics.after_reset`: mj_forward with actuation disabled.
  """
  world = World(task, len(states), device="cpu", seed=0)
  world.load_mujoco_states(states)
  ref = []
  for s in states:
    with env.physics.model.disable("actuation"):
      dm_load(env, s)
    ref.append(flat_obs(env._task.get_observation(env.physics)))
  ref = np.stack(ref)
  errs = group_errors(task.spec, ref, world.torch.obs.numpy())
  for g in task.spec.obs_groups:
    tol = KIN_TOL if g.kind == "kinematic" else FORCE_TOL
    frac = np.mean(errs[g.name] <= tol)
    need = 1.0 if g.kind == "kinematic" else FORCE_FRACTION
    assert frac >= need, f"{task.spec.name} reset {g.name}: max err {errs[g.name].max():.2e}"
  return {k: float(v.max()) for k, v in errs.items()}


def dm_step_substeps(env, action: np.ndarray) -> tuple[float, np.ndarray, np.ndarray, int]:
  """`dm_step` with dm_control's `legacy_step` replayed call for call, recording each substep.

  Returns the reward, the observation, (substeps, 2) rows of (ncon, solver iterations) after each
  substep's solve (the contacts it used), and the end state's ncon (after the final mj_step1).
  The calls are `Physics._step_with_up_to_date_position_velocity`'s, so the result is bitwise
  dm_control's.
  """
  physics = env.physics
  m, d = physics.model.ptr, physics.data.ptr
  n = env._n_sub_steps
  env._task.before_step(action, physics)
  rows = []
  with physics.check_invalid_state():
    if m.opt.integrator != mujoco.mjtIntegrator.mjINT_RK4:
      mujoco.mj_step2(m, d)
      rows.append((d.ncon, d.solver_niter[0]))
      n -= 1
    for _ in range(n):
      mujoco.mj_step(m, d)
      rows.append((d.ncon, d.solver_niter[0]))
    mujoco.mj_step1(m, d)
  env._task.after_step(physics)
  reward = float(env._task.get_reward(physics) or 0.0)
  return reward, flat_obs(env._task.get_observation(physics)), np.array(rows), int(d.ncon)


class _SubstepRecorder:
  """Records (contacts, solver iterations) after every `mjw.step` / `mjw.step2` the World runs on its
  Data.

  Wraps `mujoco_warp.step` for the duration of one `World.step` (no graph capture), so the counts
  come from the World's own substeps, not from a replay. Contacts are those that make constraint
  rows (C's `ncon`, also under a task's `contactfilter`).
  """

  def __init__(self, world: World):
    self.world = world
    self.rows: list[np.ndarray] = []
    self._ncon = wp.zeros(world.nworld, dtype=int, device=world.device)

  def ncon(self) -> np.ndarray:
    return constraint_contacts_per_world(self.world.d, self._ncon).numpy().copy()

  def __enter__(self):
    self._step, self._step2 = mjw.step, mjw.step2

    def recorded(fn):
      def step(m, d):
        fn(m, d)
        if d is self.world.d:
          self.rows.append(np.stack([self.ncon(), d.solver_niter.numpy()], axis=-1))

      return step

    # A split step (World.split_step) starts with `mjw.step2`: a substep too.
    mjw.step, mjw.step2 = recorded(self._step), recorded(self._step2)
    return self

  def __exit__(self, *exc):
    mjw.step, mjw.step2 = self._step, self._step2


def check_one_step(
  task,
  env,
  states: list[mujoco.MjData],
  seed: int = 0,
  qerr_bound: float = 0.05,
  extra_known: np.ndarray | None = None,
  world_kwargs: dict | None = None,
) -> dict:
  """One control step from the same states with the same actions, both simulators.

  Both are followed substep by substep: dm_control's `legacy_step` replayed call for call, and the
  World's own `mjw.step` calls recorded. A state is contact-free only if neither simulator had a
  contact at its start, in any substep, or at its end; its known cause is a contact count that
  differs in any substep (or at the end), or solver iterations that differ in any substep beyond
  mujoco_warp's counting offset (NITER_OFFSETS). `extra_known` (bool, one per state) adds causes the
  caller found elsewhere. A World buffer overflow fails the check (raise the World's njmax/nconmax
  through `world_kwargs` for states that need more than the task's defaults).
  """
  n = len(states)
  rng = np.random.default_rng(seed)
  spec = env.action_spec()
  actions = rng.uniform(spec.minimum, spec.maximum, size=(n, spec.shape[0]))
  ref_obs, ref_rew, ncon_before, ncon_end, sub_c, qpos_ref, qvel_ref = [], [], [], [], [], [], []
  for s, a in zip(states, actions, strict=True):
    dm_load(env, s)
    ncon_before.append(env.physics.data.ncon)
    r, o, rows, end = dm_step_substeps(env, a)
    ref_obs.append(o)
    ref_rew.append(r)
    sub_c.append(rows)
    ncon_end.append(end)
    qpos_ref.append(env.physics.data.qpos.copy())
    qvel_ref.append(env.physics.data.qvel.copy())
  ref_obs, ref_rew = np.stack(ref_obs), np.array(ref_rew)
  ncon_before, ncon_end, sub_c = map(np.array, (ncon_before, ncon_end, sub_c))

  world = World(task, n, device="cpu", seed=0, capture=False, on_overflow="raise", **(world_kwargs or {}))
  world.load_mujoco_states(states)
  import torch

  with _SubstepRecorder(world) as rec:
    world.step(torch.as_tensor(actions, dtype=torch.float32))
  world.check_overflow()
  got_obs = world.torch.obs.numpy().astype(np.float64)
  got_rew = world.torch.reward.numpy().astype(np.float64)
  sub_w = np.stack(rec.rows, axis=1)  # (n, substeps, 2)
  ncon_end_w = rec.ncon()
  assert sub_w.shape == sub_c.shape, (sub_w.shape, sub_c.shape)

  contact_free = (ncon_before == 0) & (sub_c[:, :, 0].max(axis=1) == 0) & (ncon_end == 0)
  contact_free &= (sub_w[:, :, 0].max(axis=1) == 0) & (ncon_end_w == 0)
  known_ncon = (sub_w[:, :, 0] != sub_c[:, :, 0]).any(axis=1) | (ncon_end_w != ncon_end)
  dniter = sub_w[:, :, 1] - sub_c[:, :, 1]
  known_niter = (~np.isin(dniter, NITER_OFFSETS)).any(axis=1)
  known = known_ncon | known_niter
  if extra_known is not None:
    known = known | np.asarray(extra_known, dtype=bool)
  errs = group_errors(task.spec, ref_obs, got_obs)
  rew_scale = max(np.abs(ref_rew).max(), 1e-6)
  rew_err = np.abs(got_rew - ref_rew) / rew_scale
  report = {
    "states": n,
    "contact_free": int(contact_free.sum()),
    "known_cause": int(known.sum()),
    "known_cause_ncon": int(known_ncon.sum()),
    "known_cause_niter": int((known_niter & ~known_ncon).sum()),
    # States whose iteration counts differ only by mujoco_warp's counting offset (not a cause).
    "niter_offset_only": int(((dniter != 0).any(axis=1) & ~known_niter).sum()),
    "groups": {},
  }
  for g in task.spec.obs_groups:
    e = errs[g.name]
    if g.kind == "kinematic":
      if contact_free.any():
        worst = e[contact_free].max()
        assert worst <= KIN_TOL, f"{task.spec.name} {g.name}: contact-free err {worst:.2e}"
      report["groups"][g.name] = {
        "kind": g.kind,
        "contact_free_max": float(e[contact_free].max()) if contact_free.any() else None,
        "all_p50": float(np.median(e)),
        "all_max": float(e.max()),
      }
    else:
      ok = e <= FORCE_TOL
      unexplained = ~ok & ~known
      report["groups"][g.name] = {
        "kind": g.kind,
        "within_tol": float(ok.mean()),
        "p50": float(np.median(e)),
        "max": float(e.max()),
        "unexplained": int(unexplained.sum()),
        "unexplained_max": float(e[unexplained].max()) if unexplained.any() else 0.0,
      }
      assert ok.mean() >= FORCE_FRACTION, f"{task.spec.name} {g.name}: only {ok.mean():.1%} within tol"
      assert not unexplained.any(), (
        f"{task.spec.name} {g.name}: {unexplained.sum()} states off by up to "
        f"{e[unexplained].max():.2e} with the same contacts and solver iterations"
      )
  if contact_free.any():
    assert rew_err[contact_free].max() <= KIN_TOL, f"reward err {rew_err[contact_free].max():.2e}"
  report["reward"] = {
    "contact_free_max": float(rew_err[contact_free].max()) if contact_free.any() else None,
    "all_max": float(rew_err.max()),
  }
  # Contact states: next-state errors, relative to each quantity's scale over the states.
  qpos_ref, qvel_ref = np.stack(qpos_ref), np.stack(qvel_ref)
  qpos_w, qvel_w = world.d.qpos.numpy(), world.d.qvel.numpy()
  qp = np.abs(qpos_w - qpos_ref).max(axis=1) / max(np.abs(qpos_ref).max(), 1e-6)
  qv = np.abs(qvel_w - qvel_ref).max(axis=1) / max(np.abs(qvel_ref).max(), 1e-6)
  contact = ~contact_free
  if contact.any():
    report["contact_qpos"] = _dist(qp[contact])
    report["contact_qvel"] = _dist(qv[contact])
    # Bound: the median contact state agrees closely; the worst stays within qerr_bound of scale.
    assert np.median(qp[contact]) <= 1e-3 and qp[contact].max() <= qerr_bound, report["contact_qpos"]
    qv_bound = max(qerr_bound, 0.2)
    assert np.median(qv[contact]) <= 1e-2 and qv[contact].max() <= qv_bound, report["contact_qvel"]
  return report


def _dist(x: np.ndarray) -> dict:
  return {"p50": float(np.median(x)), "p95": float(np.quantile(x, 0.95)), "max": float(x.max())}


def bootstrap_diff_ci(a: np.ndarray, b: np.ndarray, alpha: float = 0.01, n: int = 10000, seed: int = 0):
  """Percentile bootstrap CI of mean(a) - mean(b) (independent samples)."""
  rng = np.random.default_rng(seed)
  da = rng.choice(a, size=(n, a.size)).mean(axis=1)
  db = rng.choice(b, size=(n, b.size)).mean(axis=1)
  diff = da - db
  return float(np.quantile(diff, alpha / 2)), float(np.quantile(diff, 1 - alpha / 2))


def paired_diff_ci(a: np.ndarray, b: np.ndarray, alpha: float = 0.01, n: int = 10000, seed: int = 0):
  """Percentile bootstrap CI of mean(a - b) over paired samples."""
  d = np.asarray(a) - np.asarray(b)
  rng = np.random.default_rng(seed)
  m = rng.choice(d, size=(n, d.size)).mean(axis=1)
  return float(np.quantile(m, alpha / 2)), float(np.quantile(m, 1 - alpha / 2))


def random_returns_world(task, episodes: int, seed: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """Returns, lengths and truncation flags of `episodes` uniform-random episodes (one per world)."""
  world = World(task, episodes, device="cpu", seed=seed, on_overflow="raise")
  ret = np.zeros(episodes)
  length = np.zeros(episodes, dtype=int)
  finished = np.zeros(episodes, dtype=bool)
  trunc = np.zeros(episodes, dtype=bool)
  while not finished.all():
    world.random_actions()
    world.step()
    live = ~finished
    ret[live] += world.torch.reward.numpy()[live]
    length[live] += 1
    done = world.torch.done.numpy() & live
    trunc[done] = world.torch.truncated.numpy()[done] & ~world.torch.terminated.numpy()[done]
    finished |= done
  return ret, length, trunc


def random_returns_dm(
  env, episodes: int, seed: int = 2, steps: int | None = None
) -> tuple[np.ndarray, np.ndarray]:
  """Returns and lengths of `episodes` uniform-random dm_control episodes (at most `steps` steps each).

  The initial states come from the env's task RNG as it is: `rollout_refs` re-seeds it first.
  """
  rng = np.random.default_rng(seed)
  spec = env.action_spec()
  rets, lens = [], []
  for _ in range(episodes):
    ts = env.reset()
    r, n = 0.0, 0
    while not ts.last() and n != steps:
      ts = env.step(rng.uniform(spec.minimum, spec.maximum))
      r += ts.reward or 0.0
      n += 1
    rets.append(r)
    lens.append(n)
  return np.array(rets), np.array(lens)


def check_rollout_returns(task, episodes: int, ref: dict) -> dict:
  """Episode lengths and truncation agree; mean random-policy returns agree (bootstrap, 1%).

  `episodes` World episodes (one per world) against the recorded dm_control episodes `ref`
  (`rollout_refs.load`).
  """
  rw, lw, tw = random_returns_world(task, episodes)
  rd, ld = ref["returns"], ref["lengths"]
  assert (lw == task.spec.episode_len).all(), "a World episode ended before the time limit"
  assert (ld == task.spec.episode_len).all(), f"a recorded episode ended early; {ref['note']}"
  assert tw.all(), "a time-limit end must be a truncation, not a termination"
  lo, hi = bootstrap_diff_ci(rw, rd)
  report = {
    "episodes_world": episodes,
    "episodes_dm": int(rd.size),
    "mean_world": float(rw.mean()),
    "mean_dm": float(rd.mean()),
    "ci99": [lo, hi],
  }
  assert lo <= 0.0 <= hi, (report, ref["note"])
  return report


def check_initial_distribution(task, env, n: int, z: float = 4.5) -> dict:
  """Moments of initial qpos/qvel over n resets: means within z standard errors, stds within 15%.

  Angles near +-pi are compared through cos/sin, so a wrap-around does not count as a difference.
  """
  world = World(task, n, device="cpu", seed=3)
  wq, wv = world.d.qpos.numpy().astype(np.float64), world.d.qvel.numpy().astype(np.float64)
  dq, dv = [], []
  for _ in range(n):
    env.reset()
    dq.append(env.physics.data.qpos.copy())
    dv.append(env.physics.data.qvel.copy())
  dq, dv = np.stack(dq), np.stack(dv)
  worst = 0.0
  for a, b in ((np.cos(wq), np.cos(dq)), (np.sin(wq), np.sin(dq)), (wv, dv)):
    # The floor covers constant entries (e.g. qpos0 heights) that differ only by float32 rounding.
    se = np.sqrt(a.var(axis=0) / n + b.var(axis=0) / n) + 1e-6
    zscore = np.abs(a.mean(axis=0) - b.mean(axis=0)) / se
    worst = max(worst, float(zscore.max()))
    assert (zscore <= z).all(), f"{task.spec.name}: initial-state mean differs, z = {zscore.max():.1f}"
    sa, sb = a.std(axis=0), b.std(axis=0)
    big = np.maximum(sa, sb) > 1e-3
    assert (np.abs(sa - sb)[big] <= 0.15 * np.maximum(sa, sb)[big]).all(), f"{task.spec.name}: std differs"
  return {"resets": n, "max_mean_z": worst}


def write_report(name: str, report: dict) -> None:
  out = os.environ.get("BITTERWARP_PARITY_OUT")
  if not out:
    return
  os.makedirs(out, exist_ok=True)
  path = os.path.join(out, f"{name}.json")
  old = json.load(open(path)) if os.path.exists(path) else {}
  old.update(report)
  with open(path, "w") as f:
    json.dump(old, f, indent=1)

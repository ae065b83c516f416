"""One-step parity on contact-rich, policy-like states (tests/data/parity_states_*.npz).

The states come from `python -m tools.dev.parity_states` (dm_control's physics under a random
linear-tanh policy with action noise, 200-950 steps into an episode; a third as they are, a third
with perturbed joints, a third with tripled velocities). Each is put into a World with
`World.set_states` (no C MjData), stepped once with `World.step`, and compared with dm_control's
next state from the same arrays.

Per state: the kinematic error (largest over the kinematic observation groups, each relative to
its scale over the states) and the force-derived error (the same over force groups); and a chaos
floor, C MuJoCo against itself from the state rounded to float32, measured the same way. A state
is within tolerance if its error <= max(tol, 2 x its floor), tol = 1e-4 (kinematic), 1e-3 (force).
The asserted shares are what holds today on these states (docs/parity.md, "Policy-like
contact-rich states"); the issue's target (>= 99% kinematic, >= 95% force on dog) is reported
beside them.
"""

from __future__ import annotations

import os

import mujoco
import numpy as np
import pytest
import torch

import parity
from bitterwarp import tasks
from bitterwarp.kernels import OverflowError_, World

DATA = os.path.join(os.path.dirname(__file__), "data")
KIN_TOL, FORCE_TOL = parity.KIN_TOL, parity.FORCE_TOL
# Shares within tolerance (chaos floor included) that hold today, per task: (kinematic, force).
# Measured on 36 states each (CPU, mujoco 4.0.1, mujoco-warp 4.0.0): dog-run 31/36 and 34/36,
# humanoid-run 36/36, quadruped-run 36/36 and 36/36. The bounds leave one state of slack for
# another CPU's float rounding.
MIN_SHARE = {
  "dog-run": (30 / 36, 33 / 36),
  "humanoid-run": (35 / 36, None),
  "quadruped-run": (35 / 36, 35 / 36),
}
BUFFERS = {"dog-run": {"nconmax": 256, "njmax": 1024}}
STATE_KEYS = ("qpos", "qvel", "act", "ctrl", "qacc_warmstart")


def load_states(name: str) -> dict[str, np.ndarray]:
  with np.load(os.path.join(DATA, f"parity_states_{name}.npz")) as f:
    return {k: f[k] for k in f.files}


def _mjdata(m: mujoco.MjModel, s: dict, i: int, round32: bool = False) -> mujoco.MjData:
  d = mujoco.MjData(m)
  cast = (lambda x: np.asarray(x, np.float32).astype(np.float64)) if round32 else np.asarray
  for k in STATE_KEYS:
    getattr(d, k)[:] = cast(s[k][i])
  d.time = float(s["time"][i])
  mujoco.mj_forward(m, d)
  return d


def reference(task, s: dict, round32: bool = False) -> dict[str, np.ndarray]:
  """dm_control's step from each state (inputs rounded to float32 with `round32`)."""
  env = task.env
  env.reset()  # a task's episode constants (dog's stand height) are set at its first reset
  m = env.physics.model.ptr
  obs, qpos, qvel, rows, rew = [], [], [], [], []
  for i in range(len(s["qpos"])):
    parity.dm_load(env, _mjdata(m, s, i, round32))
    a = s["action"][i].astype(np.float32).astype(np.float64) if round32 else s["action"][i]
    r, o, sub, _ = parity.dm_step_substeps(env, a)
    obs.append(o)
    rew.append(r)
    rows.append(sub)
    qpos.append(env.physics.data.qpos.copy())
    qvel.append(env.physics.data.qvel.copy())
  return {"obs": np.stack(obs), "qpos": np.stack(qpos), "qvel": np.stack(qvel), "rows": np.stack(rows)}


def errors(spec, ref: dict, got: dict, scale_from: dict) -> dict[str, np.ndarray]:
  """Per-state kinematic and force errors of `got` against `ref`, relative to the scales of
  `scale_from` (the C reference, so the floor and the World's error share one scale)."""
  kin, force = [], []
  for g in spec.obs_groups:
    sl = spec.obs_slices()[g.name]
    scale = max(np.abs(scale_from["obs"][:, sl]).max(), 1e-6)
    e = np.abs(got["obs"][:, sl] - ref["obs"][:, sl]).max(axis=1) / scale
    (kin if g.kind == "kinematic" else force).append(e)
  out = {"kin": np.max(kin, axis=0)}
  if force:
    out["force"] = np.max(force, axis=0)
  for k in ("qpos", "qvel"):
    out[k] = np.abs(got[k] - ref[k]).max(axis=1) / max(np.abs(scale_from[k]).max(), 1e-6)
  return out


def world_step(task, s: dict, **world_kwargs) -> dict[str, np.ndarray]:
  n = len(s["qpos"])
  world = World(task, n, device="cpu", seed=0, capture=False, on_overflow="raise", **world_kwargs)
  world.set_states(s["qpos"], s["qvel"], s["act"], s["ctrl"], s["time"], qacc_warmstart=s["qacc_warmstart"])
  nefc0 = world.d.nefc.numpy().copy()
  with parity._SubstepRecorder(world) as rec:
    world.step(torch.as_tensor(s["action"], dtype=torch.float32))
  world.check_overflow()
  return {
    "obs": world.torch.obs.numpy().astype(np.float64),
    "qpos": world.d.qpos.numpy().astype(np.float64),
    "qvel": world.d.qvel.numpy().astype(np.float64),
    "rows": np.stack(rec.rows, axis=1),
    "nefc0": nefc0,
  }


def _share_report(s, err, floor, tol, key) -> dict:
  ok = err[key] <= np.maximum(tol, 2.0 * floor[key])
  per_variant = {v: float(ok[s["variant"] == i].mean()) for i, v in enumerate(("as_is", "perturbed", "fast"))}
  return {
    "within": float(ok.mean()),
    "within_plain_tol": float((err[key] <= tol).mean()),
    "per_variant": per_variant,
    "err": parity._dist(err[key]),
    "floor": parity._dist(floor[key]),
    "off_states": np.flatnonzero(~ok).tolist(),
  }


@pytest.mark.parametrize("name", list(MIN_SHARE))
def test_one_step_policy_states(name):
  task = tasks.make(name)
  s = load_states(name)
  ref = reference(task, s)
  ref32 = reference(task, s, round32=True)
  got = world_step(task, s, **BUFFERS.get(name, {}))
  err = errors(task.spec, ref, got, ref)
  floor = errors(task.spec, ref, ref32, ref)
  same_ncon = (got["rows"][:, :, 0] == ref["rows"][:, :, 0]).all(axis=1)
  report = {
    "states": len(s["qpos"]),
    "ncon_c": parity._dist(s["ncon"].astype(float)),
    "nefc_c_max": int(s["nefc"].max()),
    "nefc_world_max": int(got["nefc0"].max()),
    "nefc_c_rollout_max": int(s["max_nefc_rollout"]),
    "same_contact_counts": float(same_ncon.mean()),
    "kinematic": _share_report(s, err, floor, KIN_TOL, "kin"),
    "next_qpos": parity._dist(err["qpos"]),
    "next_qvel": parity._dist(err["qvel"]),
  }
  if "force" in err:
    report["force"] = _share_report(s, err, floor, FORCE_TOL, "force")
  parity.write_report(f"policy_states_{name}", report)
  print(name, report)
  min_kin, min_force = MIN_SHARE[name]
  assert report["kinematic"]["within"] >= min_kin, report["kinematic"]
  if min_force is not None:
    assert report["force"]["within"] >= min_force, report["force"]


def test_dog_state_over_default_buffers_raises():
  """A dog state that needs more constraint rows than the default njmax (512): loading it
  raises, naming the state and the buffer, instead of dropping rows."""
  task = tasks.make("dog-run")
  s = load_states("dog-run")
  m = task.mj_model()
  # The dog pushed into the floor: deep contacts all over the body, far more rows than 512.
  i = int(np.argmax(s["ncon"]))
  d = _mjdata(m, s, i)
  d.qpos[2] -= 0.25
  mujoco.mj_forward(m, d)
  assert d.nefc > task.spec.njmax, d.nefc
  world = World(task, 2, device="cpu", seed=0, capture=False)
  ok = _mjdata(m, s, 0)
  with pytest.raises(OverflowError_) as e:
    world.load_mujoco_states([ok, d])
  msg = str(e.value)
  assert "datas[1]" in msg and "njmax=512" in msg and "datas[0]" not in msg
  with pytest.raises(OverflowError_, match=r"state 1: \d+ rows"):
    world.set_states(np.stack([ok.qpos, d.qpos]), np.stack([ok.qvel, d.qvel]))

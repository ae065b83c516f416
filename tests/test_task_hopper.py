"""hopper-hop against dm_control's hopper.hop on the same states."""

import numpy as np
import pytest

import parity
import rollout_refs
from bitterwarp import tasks

NAME = "hopper-hop"


@pytest.fixture(scope="module")
def task():
  return tasks.make(NAME)


def _fall(rng, physics):
  # Off the scripted path: random joints and fast spins, so the hopper lands on its side.
  physics.data.qvel[:] += rng.normal(0.0, 3.0, physics.model.nv)


def test_reset_observation(task):
  env = task.env
  states = []
  for _ in range(40):
    env.reset()
    states.append(parity.snapshot(env.physics.model.ptr, env.physics.data.ptr))
  parity.write_report(NAME, {"reset": parity.check_reset_obs(task, env, states)})


def test_one_step(task):
  states = parity.collect_states(task.env, 150, seed=0, every=9, perturb=_fall)
  report = parity.check_one_step(task, task.env, states)
  assert report["contact_free"] > 0 and report["states"] - report["contact_free"] > 0
  parity.write_report(NAME, {"one_step": report})


def test_rollout_returns(task):
  # 100 World episodes against the 100 recorded dm_control ones (rollout_refs.REFS).
  report = parity.check_rollout_returns(task, 100, rollout_refs.load(NAME))
  parity.write_report(NAME, {"rollout": report})


def test_rollout_reference_is_live(task):
  rollout_refs.check_live(NAME, task.env)


def test_initial_distribution(task):
  parity.write_report(NAME, {"initial": parity.check_initial_distribution(task, task.env, 400)})


def test_spec(task):
  s = task.spec
  assert (s.obs_dim, s.act_dim, s.n_substeps, s.episode_len) == (15, 4, 4, 1000)
  assert [g.name for g in s.obs_groups] == ["position", "velocity", "touch"]
  assert np.isfinite(s.nconmax)

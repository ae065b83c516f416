"""dm_control's step order (`step2`, n - 1 `step`, `step1`) equals n full steps and a `step1`.

The split step starts from the previous step's `step1`, so a reset copies the pool's whole
per-world Data and moves its contacts into the world's contact list (kernels/world.py). On the
CPU the order of every float operation is the same, so the two orders agree bit for bit, resets,
bad-state resets and a resumed checkpoint included.
"""

import numpy as np
import pytest
import torch
import warp as wp

from bitterwarp import tasks
from bitterwarp.kernels import World


def _actions(step: int, n: int, nu: int) -> torch.Tensor:
  g = torch.Generator().manual_seed(500 + step)
  return torch.rand(n, nu, generator=g) * 2 - 1


def _assert_same(a: World, b: World) -> None:
  for key in ("obs", "final_obs", "reward", "done", "terminated", "truncated", "steps", "episode"):
    np.testing.assert_array_equal(getattr(b.torch, key).numpy(), getattr(a.torch, key).numpy(), err_msg=key)
  for key in ("qpos", "qvel", "act", "sensordata"):
    np.testing.assert_array_equal(getattr(b.d, key).numpy(), getattr(a.d, key).numpy(), err_msg=key)


@pytest.mark.parametrize(
  "name, split",
  [
    ("hopper-hop", True),
    ("humanoid-walk", True),
    ("quadruped-run", True),
    ("dog-run", True),
    # RK4: dm_control itself runs n mj_step and an mj_step1, so the default stays the full steps.
    ("acrobot-swingup", False),
    ("cartpole-swingup", False),
    # MetaWorld steps mj_step n times, and its mocap weld reads the previous velocity pass.
    ("mw-reach", False),
  ],
)
def test_split_step_equals_full_steps_across_resets(name, split):
  task = tasks.make(name)
  n, steps = 3, (7 if name == "dog-run" else 13)
  ref = World(task, n, seed=5, episode_len=4, split_step=False)
  new = World(task, n, seed=5, episode_len=4)
  assert new.split_step is split
  nu = ref.actions.shape[1]
  for k in range(steps):
    if k == 5:  # a bad state in world 1: reset within the episode, while the others go on
      wp.to_torch(ref.d.qvel)[1, 0] = float("nan")
      wp.to_torch(new.d.qvel)[1, 0] = float("nan")
    a = _actions(k, n, nu)
    ref.step(a)
    new.step(a)
    _assert_same(ref, new)
  assert ref.stats()["bad_resets"] == 1  # the bad reset happened
  assert ref.stats() == new.stats()


def test_split_step_forced_on_rk4_is_the_other_integration():
  # Forcing the split order on an RK4 model integrates the first substep with Euler (as
  # mj_step2 does): a different trajectory, which is why the default keeps the full steps.
  task = tasks.make("cartpole-swingup")
  ref = World(task, 2, seed=5, episode_len=50, split_step=False)
  new = World(task, 2, seed=5, episode_len=50, split_step=True)
  for k in range(3):
    a = _actions(k, 2, 1)
    ref.step(a)
    new.step(a)
  diff = np.abs(ref.d.qpos.numpy() - new.d.qpos.numpy()).max()
  assert 1e-6 < diff < 1e-2


def test_split_step_resume_after_reset_bit_exact():
  # The checkpoint restores the pool's states; a split step's reset copies the pool's derived
  # arrays too, which `load_state_dict` recomputes.
  task = tasks.make("hopper-hop")
  mk = lambda: World(task, 2, seed=3, episode_len=6)  # noqa: E731
  a = mk()
  assert a.split_step
  for k in range(6):
    a.step(_actions(k, 2, 4))
  assert a.torch.done.all()
  sd = a.state_dict()
  b = mk()
  b.load_state_dict(sd)
  for k in range(8):  # across the next reset too
    for w in (a, b):
      w.step(_actions(100 + k, 2, 4))
    _assert_same(a, b)


@pytest.mark.parametrize(
  "name", ["acrobot-swingup", "cartpole-swingup", "mw-reach", "mw-coffee-push", "mw-hand-insert"]
)
def test_kinematics_obs_pass_equals_step1(name):
  # acrobot, cartpole and MetaWorld read poses only: the pose pass in place of step1 changes no
  # output (coffee-push: a per-world model field; hand-insert: box-box contacts, a grasp).
  ref_task, new_task = tasks.make(name), tasks.make(name)
  ref_task.obs_pass = "step1"
  ref = World(ref_task, 3, seed=5, episode_len=4)
  new = World(new_task, 3, seed=5, episode_len=4)
  assert (ref.obs_pass, new.obs_pass) == ("step1", "kinematics")
  nu = ref.actions.shape[1]
  for k in range(11):
    if k == 5:
      wp.to_torch(ref.d.qvel)[1, 0] = float("nan")
      wp.to_torch(new.d.qvel)[1, 0] = float("nan")
    a = _actions(k, 3, nu)
    ref.step(a)
    new.step(a)
    _assert_same(ref, new)
    np.testing.assert_array_equal(new.d.xmat.numpy(), ref.d.xmat.numpy())
    np.testing.assert_array_equal(new.d.site_xpos.numpy(), ref.d.site_xpos.numpy())
    np.testing.assert_array_equal(new.d.geom_xpos.numpy(), ref.d.geom_xpos.numpy())

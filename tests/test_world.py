"""The batched world's mechanics: auto-reset, termination, bad states, overflow, save/restore.

cartpole is the cheapest model family to compile, so the mechanics run on it; hopper (contacts)
covers overflow.
"""

import numpy as np
import pytest
import torch
import warp as wp

from bitterwarp import tasks
from bitterwarp.kernels import OverflowError_, World
from bitterwarp.tasks.cartpole import Cartpole

N = 4


def _world(device, n=N, **kw):
  return World(tasks.make("cartpole-swingup"), n, device=device, seed=7, **kw)


def _fixed_actions(step: int, n: int, nu: int = 1) -> torch.Tensor:
  g = torch.Generator().manual_seed(1000 + step)
  return torch.rand(n, nu, generator=g) * 2 - 1


def test_unknown_task_lists_names():
  with pytest.raises(KeyError) as e:
    tasks.make("hopper-jump")
  msg = str(e.value)
  for name in ("hopper-hop", "cartpole-swingup"):
    assert name in msg


def test_suite_is_the_task_class_field():
  # The registry reads a task's suite from its class, without building it; a built task agrees.
  for name in tasks.names():
    assert tasks.suite(name) == ("metaworld" if name.startswith("mw-") else "dmc"), name
  assert tasks.make("cartpole-swingup").SUITE == tasks.suite("cartpole-swingup") == "dmc"
  assert tasks.task_class("cartpole-balance") is Cartpole
  with pytest.raises(KeyError, match="unknown task 'hopper-jump'"):
    tasks.suite("hopper-jump")


def test_zero_copy_views(device):
  w = _world(device)
  # A Warp write is seen by the torch view without a copy, and vice versa.
  w.obs.fill_(3.5)
  assert torch.all(w.torch.obs == 3.5)
  w.torch.actions.fill_(0.25)
  assert np.all(w.actions.numpy() == 0.25)
  assert w.torch.obs.data_ptr() == w.obs.ptr
  assert w.torch.actions.device.type == ("cuda" if "cuda" in device else "cpu")


def test_auto_reset_final_obs_and_truncation(device):
  T = 5
  short = _world(device, episode_len=T)
  long = _world(device, episode_len=1000)
  for t in range(T):
    a = _fixed_actions(t, N).to(short.torch.actions.device)
    short.step(a)
    long.step(a)
    if t < T - 1:
      assert not short.torch.done.any()
  done = short.torch.done.cpu()
  assert done.all()
  assert short.torch.truncated.cpu().all() and not short.torch.terminated.cpu().any()
  # final_obs is the true terminal observation: what the world would have shown without a reset.
  np.testing.assert_array_equal(short.torch.final_obs.cpu().numpy(), long.torch.obs.cpu().numpy())
  # obs is the first observation of episode 1, and the counters started again.
  assert (short.torch.steps.cpu() == 0).all() and (short.torch.episode.cpu() == 1).all()
  assert not np.allclose(short.torch.obs.cpu().numpy(), long.torch.obs.cpu().numpy())
  # The reward of the last transition is the reward of the terminal state, not of the reset one.
  np.testing.assert_array_equal(short.torch.reward.cpu().numpy(), long.torch.reward.cpu().numpy())
  # The next step continues normally.
  short.step(_fixed_actions(T, N).to(short.torch.actions.device))
  assert not short.torch.done.any() and (short.torch.steps.cpu() == 1).all()


@wp.kernel(enable_backward=False)
def _terminate_world0(steps_in: wp.array[int], terminated_out: wp.array[bool]):
  worldid = wp.tid()
  # The step counter is incremented after the task kernels: steps_in = steps before this one.
  if worldid == 0 and steps_in[worldid] == 2:
    terminated_out[worldid] = True


class _TerminatingCartpole(Cartpole):
  """cartpole whose world 0 terminates at its third step (a stand-in for a falling robot)."""

  def reward(self, world):
    super().reward(world)
    wp.launch(
      _terminate_world0,
      dim=world.nworld,
      inputs=[world.steps],
      outputs=[world.terminated],
      device=world.device,
    )


def test_termination_is_not_truncation(device):
  w = World(_TerminatingCartpole("cartpole-term", "swingup"), N, device=device, seed=7)
  for t in range(3):
    w.step(_fixed_actions(t, N).to(w.torch.actions.device))
  term, trunc, done = (x.cpu().numpy() for x in (w.torch.terminated, w.torch.truncated, w.torch.done))
  np.testing.assert_array_equal(term, [True, False, False, False])
  np.testing.assert_array_equal(trunc, [False] * N)
  np.testing.assert_array_equal(done, term)
  assert w.torch.steps.cpu().tolist() == [0, 3, 3, 3]
  assert w.torch.episode.cpu().tolist() == [1, 0, 0, 0]


def test_bad_state_is_reset_and_counted(device):
  w = _world(device)
  w.step(_fixed_actions(0, N).to(w.torch.actions.device))
  last_obs = w.torch.obs.cpu().clone()
  qvel = wp.to_torch(w.d.qvel)
  qvel[1, 0] = float("nan")
  qvel[2, 1] = 1e9  # exploded
  w.step(_fixed_actions(1, N).to(w.torch.actions.device))
  obs, rew = w.torch.obs.cpu(), w.torch.reward.cpu()
  assert torch.isfinite(obs).all() and torch.isfinite(rew).all()
  assert w.torch.bad.cpu().tolist() == [False, True, True, False]
  assert w.torch.truncated.cpu().tolist() == [False, True, True, False]
  assert rew[1] == 0 and rew[2] == 0
  # A bad world's final_obs is its last finite observation.
  np.testing.assert_array_equal(w.torch.final_obs.cpu()[1:3].numpy(), last_obs[1:3].numpy())
  assert w.stats()["bad_resets"] == 2
  assert w.torch.episode.cpu().tolist() == [0, 1, 1, 0]


def test_non_finite_action_does_not_poison(device):
  w = _world(device)
  a = _fixed_actions(0, N)
  a[0, 0] = float("nan")
  w.step(a.to(w.torch.actions.device))
  assert torch.isfinite(w.torch.obs).all() and not w.torch.bad.any()


def test_non_finite_actions_are_counted_per_world_and_applied_as_zero(device):
  """Each world counts its steps with a non-finite action entry; the step applies them as 0."""
  w, ref = _world(device), _world(device)
  dev = w.torch.actions.device
  assert w.stats()["nonfinite_actions"] == 0
  for t in range(3):
    a = _fixed_actions(t, N)
    clean = a.clone()
    if t == 0:
      a[0, 0] = float("nan")
    if t < 2:
      a[2, 0] = float("inf") if t == 0 else -float("inf")
    clean[~torch.isfinite(a)] = 0.0
    w.step(a.to(dev))
    ref.step(clean.to(dev))
    # The world leaves the action buffer as given: the raw values stay visible to the caller.
    assert torch.equal(w.torch.actions.cpu().isnan(), a.isnan())
    np.testing.assert_array_equal(w.torch.obs.cpu().numpy(), ref.torch.obs.cpu().numpy())
  assert w.torch.nonfinite_actions.cpu().tolist() == [1, 0, 2, 0]
  assert w.stats()["nonfinite_actions"] == 3 and ref.stats()["nonfinite_actions"] == 0
  assert w.stats()["bad_resets"] == 0
  # The counts travel with the world's state (checkpoints) and start again at reset.
  other = _world(device)
  other.load_state_dict(w.state_dict())
  assert other.torch.nonfinite_actions.cpu().tolist() == [1, 0, 2, 0]
  sd = w.state_dict()
  del sd["extra"]["nonfinite_actions"]  # a checkpoint written before the counts existed
  other.load_state_dict(sd)
  assert other.stats()["nonfinite_actions"] == 0
  w.reset()
  assert w.stats()["nonfinite_actions"] == 0


def test_wrong_action_shape_is_refused_and_array_likes_are_taken(device):
  w, ref = _world(device), _world(device)
  with pytest.raises(ValueError, match=r"actions must have shape \(N, act_dim\) = \(4, 1\).*got \(1,\)"):
    w.step(torch.zeros(1))  # one action for every world is not broadcast
  with pytest.raises(ValueError, match=r"= \(4, 1\).*got \(1, 4\)"):
    w.step(np.zeros((1, N), dtype=np.float32))
  assert (w.torch.steps.cpu() == 0).all()  # nothing was stepped
  a = _fixed_actions(0, N)
  w.step(a.tolist())  # a Python list of rows
  ref.step(a.to(ref.torch.actions.device))
  np.testing.assert_array_equal(w.torch.obs.cpu().numpy(), ref.torch.obs.cpu().numpy())
  w.step(a.numpy().astype(np.float64))
  ref.step(a.to(ref.torch.actions.device))
  np.testing.assert_array_equal(w.torch.obs.cpu().numpy(), ref.torch.obs.cpu().numpy())


def test_overflow_raises_clear_error():
  # hopper with room for one constraint row: the first ground contact overflows.
  w = World(
    tasks.make("hopper-hop"), 2, device="cpu", seed=0, njmax=1, nconmax=1, sync_every=10, on_overflow="raise"
  )
  with pytest.raises(OverflowError_) as e:
    for _ in range(200):
      w.random_actions()
      w.step()
  msg = str(e.value)
  assert "hopper-hop" in msg and "njmax" in msg and "nconmax=1" in msg


def test_overflow_resets_world_as_truncated():
  """on_overflow="reset" (the default): a step that overflows njmax ends that world's episode as
  truncated (not terminated) and resets it; stats() counts it, the next sync() warns, and the
  strict check finds nothing left to raise. (njmax=3: hopper's reset states here have no contact,
  its first floor contacts need more rows.)"""
  w = World(tasks.make("hopper-hop"), 2, device="cpu", seed=0, njmax=3, sync_every=1000, capture=False)
  for _ in range(100):
    before = w.overflow_resets.numpy().copy()
    w.random_actions()
    w.step()
    hit = w.overflow_resets.numpy() > before
    if hit.any():
      break
  else:
    pytest.fail("no overflow in 100 steps with njmax=3")
  assert w.torch.truncated.numpy()[hit].all() and w.torch.done.numpy()[hit].all()
  assert not w.torch.terminated.numpy()[hit].any()
  assert (w.torch.steps.numpy()[hit] == 0).all() and (w.torch.episode.numpy()[hit] == 1).all()
  assert w.stats()["overflow_resets"] == int(hit.sum())
  with pytest.warns(RuntimeWarning, match="overflowed a contact or constraint buffer"):
    w.sync()
  w.check_overflow()  # the policy handled the overflow: nothing for the strict check


def test_restore_overflow_names_state_and_buffer():
  """A saved state that needs more rows than the restoring world's njmax raises, naming both."""
  big = World(tasks.make("hopper-hop"), 2, device="cpu", seed=0, capture=False)
  for _ in range(40):  # hopper falls onto the floor: contact rows
    big.random_actions()
    big.step()
  assert (big.d.nefc.numpy() > 2).all()
  small = World(tasks.make("hopper-hop"), 2, device="cpu", seed=0, njmax=2, capture=False)
  with pytest.raises(OverflowError_) as e:
    small.restore(big.save(), np.array([1, -1]))
  msg = str(e.value)
  assert "saved world 1" in msg and "njmax=2" in msg and "hopper-hop" in msg


def test_save_restore_round_trip_bit_exact():
  w = _world("cpu")
  for t in range(3):
    w.step(_fixed_actions(t, N))
  snap = w.save()
  first = []
  for t in range(3, 8):
    w.step(_fixed_actions(t, N))
    first.append((w.torch.obs.clone(), w.torch.reward.clone()))
  w.restore(snap, np.arange(N))
  for t in range(3, 8):
    w.step(_fixed_actions(t, N))
    o, r = first[t - 3]
    assert torch.equal(w.torch.obs, o) and torch.equal(w.torch.reward, r)


def test_copy_one_world_into_others():
  w = _world("cpu")
  for t in range(4):
    w.step(_fixed_actions(t, N))
  snap = w.save()
  w.restore(snap, np.array([-1, 0, 0, -1]))  # worlds 1 and 2 become copies of world 0
  obs = w.torch.obs
  assert torch.equal(obs[1], obs[0]) and torch.equal(obs[2], obs[0]) and not torch.equal(obs[3], obs[0])
  a = torch.full((N, 1), 0.3)
  for _ in range(5):
    w.step(a)
  assert torch.equal(w.torch.obs[1], w.torch.obs[0]) and torch.equal(w.torch.obs[2], w.torch.obs[0])


def test_same_seed_same_episodes_independent_of_nworld():
  a = _world("cpu", n=2)
  b = _world("cpu", n=5)
  np.testing.assert_array_equal(a.torch.obs.numpy(), b.torch.obs[:2].numpy())
  for t in range(3):
    a.step(_fixed_actions(t, 5)[:2])
    b.step(_fixed_actions(t, 5))
  np.testing.assert_array_equal(a.torch.obs.numpy(), b.torch.obs[:2].numpy())
  # The random actions are keyed per world too.
  np.testing.assert_array_equal(a.random_actions().numpy(), b.random_actions()[:2].numpy())
  # A different seed gives different episodes.
  c = World(tasks.make("cartpole-swingup"), 2, device="cpu", seed=8)
  assert not np.allclose(c.torch.obs.numpy(), a.torch.obs.numpy())


def test_rng_keys_make_episodes_position_independent():
  # Worlds keyed 5 and 2 replay worlds 5 and 2 of a larger default-keyed world.
  big = _world("cpu", n=6)
  small = World(tasks.make("cartpole-swingup"), 2, device="cpu", seed=7, rng_keys=[5, 2])
  np.testing.assert_array_equal(small.torch.obs.numpy(), big.torch.obs[[5, 2]].numpy())
  np.testing.assert_array_equal(small.random_actions().numpy(), big.random_actions()[[5, 2]].numpy())
  with pytest.raises(ValueError, match="rng_keys"):
    World(tasks.make("cartpole-swingup"), 2, device="cpu", rng_keys=[1, 2, 3])


def test_state_dict_resume_after_reset_bit_exact_with_weld():
  # mw-reach drives its hand through a mocap weld: mujoco_warp's constraint rows read the previous
  # velocity pass (cvel, cdof_dot), which a reset must take from the pool as `restore` recomputes
  # them. The checkpoint is taken right after an auto-reset (and the sync that follows it).
  task = tasks.make("mw-reach")
  mk = lambda: World(task, 2, device="cpu", seed=3, episode_len=10)  # noqa: E731
  a = mk()
  for _ in range(10):
    a.random_actions()
    a.step()
  assert a.torch.done.all()
  sd = a.state_dict()
  b = mk()
  b.load_state_dict(sd)
  for _ in range(12):  # across the next reset too
    for w in (a, b):
      w.random_actions()
      w.step()
    assert torch.equal(b.torch.obs, a.torch.obs) and torch.equal(b.torch.reward, a.torch.reward)
    np.testing.assert_array_equal(b.d.qpos.numpy(), a.d.qpos.numpy())
    np.testing.assert_array_equal(b.d.qvel.numpy(), a.d.qvel.numpy())


def _task_arrays(task) -> dict[str, int]:
  """Addresses of the task's array attributes, and of its attributes' arrays (a joint table)."""
  out = {}
  for k, v in vars(task).items():
    if isinstance(v, wp.array):
      out[k] = v.ptr
    elif hasattr(v, "__dict__") and not isinstance(v, type):
      out.update({f"{k}.{j}": a.ptr for j, a in vars(v).items() if isinstance(a, wp.array)})
  return out


@pytest.mark.parametrize(
  "name",
  [
    "cartpole-swingup",
    "hopper-hop",
    "acrobot-swingup",
    "humanoid-walk",
    "quadruped-run",
    "dog-run",
    "mw-reach",
  ],
)
def test_worlds_sharing_a_task_keep_their_own_arrays(name, device):
  """The trainer builds its training, validation and evaluation worlds from one task object. A
  later world's `prepare` must leave every array an earlier world uses in place (a captured
  graph holds their addresses: replacing them was an illegal memory access on the GPU), and the
  first world steps exactly as it would alone."""
  task = tasks.make(name)
  first = World(task, 3, device=device, seed=7)
  before = _task_arrays(task)
  kept = dict(vars(task.kept(first))) if "_kept" in vars(task) else {}
  World(task, 5, device=device, seed=8)
  assert _task_arrays(task) == before, "a task attribute array was replaced by the second world"
  if kept:
    assert vars(task.kept(first)) == kept
  alone = World(tasks.make(name), 3, device=device, seed=7)
  for step in range(4):
    a = _fixed_actions(step, 3, first.spec.act_dim).to(first.torch.actions.device)
    first.step(a)
    alone.step(a)
  np.testing.assert_array_equal(first.torch.obs.cpu().numpy(), alone.torch.obs.cpu().numpy())


@pytest.mark.parametrize(
  "name", ["cartpole-swingup", "hopper-hop", "humanoid-walk", "mw-reach", "mw-coffee-push"]
)
def test_captured_step_equals_uncaptured(name, device):
  """The step is one captured Warp graph on every device (on the CPU, Warp's APIC graph replayed
  in C++). Across auto-resets and pool refills it gives exactly what launching every kernel from
  Python gives: hopper has contacts, humanoid a rejection-sampled pool, MetaWorld the mocap
  action and task reset hooks, coffee-push a per-world model field."""
  T, episode_len = 14, 5
  worlds = [
    World(tasks.make(name), 3, device=device, seed=7, episode_len=episode_len, sync_every=3, capture=c)
    for c in (True, False)
  ]
  assert worlds[0]._graph is not None and worlds[1]._graph is None
  for step in range(T):
    a = _fixed_actions(step, 3, worlds[0].spec.act_dim).to(worlds[0].torch.actions.device)
    views = []
    for w in worlds:
      w.step(a)
      v = w.torch
      views.append([x.cpu().numpy() for x in (v.obs, v.final_obs, v.reward, v.done, v.truncated)])
      views[-1] += [w.d.qpos.numpy(), w.d.qvel.numpy(), w.episode.numpy()]
    for got, want in zip(*views, strict=True):
      np.testing.assert_array_equal(got, want, err_msg=f"step {step}")
  assert worlds[0].episode.numpy().min() >= T // episode_len  # every world reset along the way


@pytest.mark.parametrize("name", ["cartpole-swingup", "humanoid-walk", "mw-reach"])
def test_worlds_of_two_seeds_in_one_world_step_as_two_worlds(name):
  """The trainer steps its training and validation worlds (two seeds, their own RNG keys) as one
  World. Through resets and pool refills each row must be what two Worlds give, random actions
  included; and two Worlds' checkpoints, joined end to end, resume as the one World."""
  task, T, ep = tasks.make(name), 12, 5
  kw = dict(device="cpu", episode_len=ep, sync_every=3)
  train = World(task, 3, seed=7, rng_keys=[4, 1, 9], **kw)
  val = World(task, 2, seed=8, rng_keys=[4, 1], **kw)
  both = World(task, 5, seed=7, rng_keys=[4, 1, 9, 4, 1], seeds=[7, 7, 7, 8, 8], **kw)
  np.testing.assert_array_equal(both.random_actions().numpy()[:3], train.random_actions().numpy())
  np.testing.assert_array_equal(both.random_actions().numpy()[3:], val.random_actions().numpy())
  for step in range(T):
    a = _fixed_actions(step, 5, both.spec.act_dim)
    if step == 7:  # a checkpoint of the two, loaded into a fresh joined World, goes on as `both`
      joined = World(task, 5, seed=7, rng_keys=[4, 1, 9, 4, 1], seeds=[0] * 5, **kw)
      joined.load_state_dict(World.concat_state_dicts([train.state_dict(), val.state_dict()]))
      np.testing.assert_array_equal(joined.rng_seed.numpy(), [7, 7, 7, 8, 8])
      both = joined
    train.step(a[:3])
    val.step(a[3:])
    both.step(a)
    for attr in ("obs", "final_obs", "reward", "done", "truncated", "episode"):
      got = getattr(both.torch, attr).numpy()
      np.testing.assert_array_equal(got[:3], getattr(train.torch, attr).numpy(), err_msg=f"{attr} {step}")
      np.testing.assert_array_equal(got[3:], getattr(val.torch, attr).numpy(), err_msg=f"{attr} {step}")
  assert both.episode.numpy().min() >= T // ep  # every world reset along the way
  with pytest.raises(ValueError, match="seeds"):
    World(task, 2, device="cpu", seeds=[1, 2, 3])


def test_pool_refill_overflow_names_initial_state():
  """A reset state that needs more rows than njmax raises at the refill that draws it, naming the
  pool slot and episode (hopper's randomized starts sometimes touch the floor: 8 rows > 3)."""
  w = World(tasks.make("hopper-hop"), 2, device="cpu", seed=0, njmax=3, sync_every=10, capture=False)
  with pytest.raises(OverflowError_, match=r"next initial state \(pool slot \d, episode \d+\): \d+ rows"):
    for _ in range(300):
      w.random_actions()
      w.step()

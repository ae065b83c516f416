"""The iteration's order on the CPU: the pipelined loop against the order it replaced, and the
labelled `overlap_updates` option (updates that sample before the step's store).

- Exact: `Trainer._iteration` runs the validation worlds in a branch of their own (on CUDA a
  stream beside the training step and the updates). On the CPU the branch runs first, in program
  order. The agents must equal, bit for bit, those of the order it replaced: act, training step,
  store, TOP's bandit, validation act, step and store, then the updates.
- `overlap_updates`: every update of iteration t samples the replay as it was before t's store,
  never the slots that store writes, also once the ring has wrapped; the run resumes bit-exactly.
"""

import pytest
import torch

from bitterwarp.kernels.world import World
from bitterwarp.trainer.loop import TrainConfig, Trainer
from trees import assert_tree_equal

torch.set_num_threads(1)


def _cfg(out_dir, **kw) -> TrainConfig:
  base = dict(
    task="cartpole-swingup",
    configs=("top+sn+sam", "cdq+ln+res"),
    seeds=(3, 4),
    replay_ratio=2,
    total_steps=120,
    worlds_per_agent=2,
    eval_interval=60,
    eval_episodes=2,
    random_steps=30,
    replay_capacity=10_000,
    device="cpu",
    out_dir=str(out_dir),
    checkpoint_interval=1_000,
    log_interval=50,
    val_every=2,
    overest_states=2,
    overest_rollouts=2,
    metric_batch=64,
    hidden=(32, 32),
    batch_size=64,
    episode_len=20,
    schedule_scale=1e-4,  # resets every 20 updates: the held schedules run too
    progress=False,
    tensorboard=False,
  )
  base.update(kw)
  return TrainConfig(**base)


def _replaced_iteration(t: Trainer) -> None:
  """The iteration in the order the pipelined loop replaced, from the trainer's own parts."""
  cfg, E, i = t.cfg, t.E, t.iteration
  random_phase = i * E < cfg.random_steps
  phase = "random" if random_phase else "policy"
  g = t._g
  g[f"act_train_{phase}"]()
  t.world.step(t._train.act)
  g["store_train"]()
  if not random_phase:
    g["observe_returns"]()
  if i % cfg.val_every == 0:
    g[f"act_val_{phase}"]()
    t.val_world.step(t._val.act)
    g["store_val"]()
  if not random_phase:
    t._updates(E * cfg.replay_ratio)
  t._iter_t.add_(1)
  t.iteration += 1


def _state(t: Trainer) -> dict:
  sd = t.state_dict()
  del sd["config"]
  return sd


def test_pipelined_iteration_equals_the_replaced_order(tmp_path):
  new, old = Trainer(_cfg(tmp_path / "new")), Trainer(_cfg(tmp_path / "old"))
  for _ in range(60):  # 15 random iterations, then 45 with updates, resets and TOP's bandit
    new._iteration()
    new._run_held_schedules()
    _replaced_iteration(old)
    old._run_held_schedules()
  resets = sum(int(st.resets.sum()) for st in new.population.states)
  assert resets > 0, "no reset happened: the test would miss them"
  assert_tree_equal(_state(new), _state(old))


def _joined_state(t: Trainer) -> dict:
  """A trainer's state with its world states as one World's, whatever the validation layout."""
  sd = _state(t)
  worlds = [sd.pop("world"), sd.pop("val_world")]
  sd["worlds"] = worlds[0] if worlds[1] is None else World.concat_state_dicts(worlds)
  sd["rows"] = _untimed(sd["rows"])
  return sd


def test_shared_validation_rows_equal_a_world_of_their_own(tmp_path):
  """With val_every 1 the validation worlds are rows of the training World: every number of the
  run equals that of the run with a validation World of its own, and a checkpoint of either
  layout resumes into the other, bit-exactly."""
  kw = dict(val_every=1, total_steps=80, eval_interval=40)
  shared = Trainer(_cfg(tmp_path / "s", **kw))
  own = Trainer(_cfg(tmp_path / "o", shared_val_world=False, **kw))
  assert shared.val_world is shared.world and own.val_world is not own.world
  assert len(shared.run()["rows"]) == 2 * 4  # two evaluation points of four agents
  own.run()
  want = _joined_state(shared)
  assert_tree_equal(_joined_state(own), want)
  for first, then in ((False, True), (True, False)):
    d = tmp_path / f"resume-{first}"
    Trainer(_cfg(d, shared_val_world=first, **kw)).run(until=50)
    resumed = Trainer(_cfg(d, shared_val_world=then, **kw))
    assert resumed.resumed_from == 50 and (resumed.val_world is resumed.world) == then
    resumed.run()
    assert_tree_equal(_joined_state(resumed), want)


def _untimed(rows):
  return [{k: v for k, v in r.items() if k != "eval_seconds"} for r in rows]


def _record_samples(t: Trainer) -> list:
  """Wraps the replay's sample: records (head before the iteration's store, sampled index)."""
  seen, sample = [], t.replay.sample

  def recording(*args, **kwargs):
    out = sample(*args, **kwargs)
    seen.append((t.replay.head.clone(), out["index"].clone()))
    return out

  t.replay.sample = recording
  return seen


@pytest.mark.parametrize("capacity", [10_000, 24])  # the second wraps each world's ring of 12
def test_overlap_updates_sample_before_the_store(tmp_path, capacity):
  t = Trainer(_cfg(tmp_path / "o", overlap_updates=True, replay_capacity=capacity))
  assert any("overlap_updates" in d for d in t.cfg.departures())
  seen = _record_samples(t)
  c = t.replay.sub_capacity
  for _ in range(60):
    n0 = len(seen)
    head = t.replay.head.clone()  # where this iteration's store writes: k = head % c, and k + 1
    t._iteration()
    t._run_held_schedules()
    for h, idx in seen[n0:]:
      assert torch.equal(h, head), "the updates sampled after the store"
      world, offset = idx // c, idx % c
      k = torch.gather(head, 1, world) % c
      assert not torch.any(offset == k) and not torch.any(offset == (k + 1) % c)
  assert len(seen) == 45 * 2 * 2  # policy iterations x E x RR
  if capacity < 100:
    assert bool((t.replay.head >= 2 * c).all()), "the ring should have wrapped twice"


def test_overlap_updates_resume_bit_exact(tmp_path):
  kw = dict(overlap_updates=True, total_steps=90)
  a = Trainer(_cfg(tmp_path / "A", **kw))
  a.run()
  b = Trainer(_cfg(tmp_path / "B", **kw))
  b.run(until=50)
  c = Trainer(_cfg(tmp_path / "B", **kw))
  assert c.resumed_from == 50
  c.run()
  sa, sc = _state(a), _state(c)
  for s in (sa, sc):
    s["rows"] = _untimed(s["rows"])
  assert_tree_equal(sa, sc)


def test_overlap_updates_changes_only_what_it_says(tmp_path):
  """Exact and overlapped runs agree through the random phase and differ after it."""
  exact, over = Trainer(_cfg(tmp_path / "e")), Trainer(_cfg(tmp_path / "o", overlap_updates=True))
  for _ in range(15):  # the random phase: no updates, nothing to overlap
    exact._iteration()
    over._iteration()
  assert_tree_equal(_state(exact)["replay"], _state(over)["replay"])
  for _ in range(3):
    exact._iteration()
    over._iteration()
  a, b = exact.population.states[0].critic["w0"], over.population.states[0].critic["w0"]
  assert not torch.equal(a, b)


def test_tf32_matmuls_is_a_labelled_departure_and_leaves_the_cpu_alone(tmp_path):
  """`tf32_matmuls` is listed among the run's departures; on CUDA it sets torch's process-wide
  TF32 switch for matrix products (checked in `tests/test_loop_cuda.py`'s runs), on the CPU it
  touches nothing."""
  before = torch.backends.cuda.matmul.allow_tf32
  cfg = _cfg(tmp_path, tf32_matmuls=True)
  assert any(d.startswith("tf32_matmuls") for d in cfg.departures())
  assert not any(d.startswith("tf32_matmuls") for d in _cfg(tmp_path).departures())
  Trainer(cfg)
  assert torch.backends.cuda.matmul.allow_tf32 == before

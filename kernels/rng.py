"""Per-world counter-based random numbers.

Every draw is a pure function of (seed, key, episode, stream), where `seed` is the world's seed
(`World.rng_seed`) and `key` its RNG key (`World.rng_key`: its index by default, or one the caller
chooses, e.g. from an agent's seed): no state is carried between draws, so a world's k-th
episode is the same whatever the number of worlds beside it or its position among them, and the
same seed gives the same episode every run.
"""

import warp as wp


@wp.func
def world_rng(seed: int, key: int, episode: int, stream: int) -> wp.uint32:
  """Returns a Warp RNG state keyed by (seed, world key, episode, stream)."""
  state = wp.rand_init(seed, key)
  state = wp.rand_init(int(wp.randi(state)), episode)
  return wp.rand_init(int(wp.randi(state)), stream)


@wp.kernel(enable_backward=False)
def uniform_actions(
  # Data in:
  seed_in: wp.array[int],
  episode_in: wp.array[int],
  key_in: wp.array[int],
  steps_in: wp.array[int],
  ctrlrange_in: wp.array2d[float],
  # Data out:
  action_out: wp.array2d[float],
):
  """Uniform random actions in the action range, keyed by (world key, episode, step)."""
  worldid, actid = wp.tid()
  # stream = step * nu + actuator keeps each draw's key unique (streams < 2^31).
  nu = action_out.shape[1]
  state = world_rng(
    seed_in[worldid] + 1, key_in[worldid], episode_in[worldid], steps_in[worldid] * nu + actid
  )
  lo = ctrlrange_in[actid, 0]
  hi = ctrlrange_in[actid, 1]
  action_out[worldid, actid] = lo + (hi - lo) * wp.randf(state)

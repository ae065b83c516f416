"""What a task is: its spec, and the kernels the world calls."""

from __future__ import annotations

import dataclasses
import types
import weakref

import mujoco
import warp as wp


@dataclasses.dataclass(frozen=True)
class ObsGroup:
  """One named group of the flat observation.

  Attributes:
    name: the reference's observation key (e.g. dm_control's "velocity").
    size: number of entries.
    kind: "kinematic" (positions, orientations, velocities, heights, ...) or "force"
      (touch, force, torque, accelerometer: acceleration-stage quantities). Parity
      tolerances differ by kind.
  """

  name: str
  size: int
  kind: str = "kinematic"


@dataclasses.dataclass(frozen=True)
class TaskSpec:
  """Static facts of a task, as its reference builds it.

  Attributes:
    name: registry name, e.g. "hopper-hop".
    obs_groups: the observation's groups, in the reference's order.
    act_dim: action dimension (actuators).
    n_substeps: physics steps per control step (control timestep / physics timestep).
    episode_len: control steps per episode (time limit / control timestep).
    nconmax: default contacts per world (mujoco_warp `nconmax`).
    njmax: default constraint rows per world (mujoco_warp `njmax`).
  """

  name: str
  obs_groups: tuple[ObsGroup, ...]
  act_dim: int
  n_substeps: int
  episode_len: int
  nconmax: int
  njmax: int

  @property
  def obs_dim(self) -> int:
    return sum(g.size for g in self.obs_groups)

  def obs_slices(self) -> dict[str, slice]:
    out, start = {}, 0
    for g in self.obs_groups:
      out[g.name] = slice(start, start + g.size)
      start += g.size
    return out


class Task:
  """Base class of all tasks. Subclasses fill in the kernels.

  A task never steps physics itself; `kernels.World` calls, in order each control step:
  `observe` (after the physics), `reward`; and on resets `sample_initial` (outside the
  captured step, at sync points) and `on_reset` (inside it, for task buffers).
  """

  spec: TaskSpec
  # The suite the task belongs to ("dmc", "metaworld"): the results table's `suite` column, by
  # which the report normalizes scores. A class constant, so the registry reads it without building
  # the task (`tasks.suite`); `DMCTask` and `MetaWorldTask` set it.
  SUITE: str

  def mj_model(self) -> mujoco.MjModel:
    raise NotImplementedError

  def prepare(self, world) -> None:
    """Allocates the task's own per-world buffers and constants on the world's device (`keep`)."""

  def keep(self, world, **items) -> types.SimpleNamespace:
    """Stores what `prepare` made for `world` (its buffers, constants on its device); `kept` reads it.

    A task object serves several worlds (the trainer's training, validation and evaluation worlds),
    so nothing per world or per device may live in a plain task attribute: the next world's
    `prepare` would replace it while this world's captured graph (CUDA or CPU) still holds the old arrays'
    addresses (2026-12-13, on the GPU: an illegal memory access in the trainer's first step).
    """
    store = self.__dict__.setdefault("_kept", weakref.WeakKeyDictionary())
    ns = store.setdefault(world, types.SimpleNamespace())
    ns.__dict__.update(items)
    return ns

  def kept(self, world) -> types.SimpleNamespace:
    """What `prepare` kept for `world` (`keep`); a world's initial-state pool shares its world's."""
    return self._kept[getattr(world, "world", world)]

  def observe(self, world) -> None:
    raise NotImplementedError

  def reward(self, world) -> None:
    raise NotImplementedError

  def sample_initial(self, world, slots: wp.array, offset: int) -> None:
    """Writes new initial states into `world.pool_*[w]` for every w with slots[w].

    Draw with `kernels.rng.world_rng(world.rng_seed[w], world.rng_key[w], world.episode[w] + offset,
    ...)`.
    """
    raise NotImplementedError

  def on_reset(self, world, mask: wp.array) -> None:
    """Called inside the captured step once the masked worlds (mask[w]) started a new episode
    from their pool slots, for task buffers a reset must set beyond what the world copies from
    the pool. Warp launches only (they are captured with the step); the default does nothing.
    """

  def state_arrays(self, world) -> dict[str, wp.array]:
    """The task's own per-world buffers that the next observation depends on."""
    return {}

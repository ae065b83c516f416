"""Population replay: one ring buffer per agent on the device, laid out agent-major [P, N, ...].

Layout. Agent p owns N slots; its E worlds each own a contiguous sub-ring of C = N / E slots
(slots [e C, (e + 1) C) of agent p belong to world p E + e, the world order of `World`). A slot
holds one observation, and, when it starts a transition, that transition's action, reward and
terminated flag. Each observation is stored once: the next observation of the transition in slot
k is the observation in slot k + 1 (mod C) of the same sub-ring.

Writing. `add` receives, per world, the step's (obs s_t, action a_t, reward r_t, next, terminated,
truncated), where `next` is the observation the transition leads to: `world.final_obs` for worlds
that finished (auto-reset replaced `world.obs` with the new episode's first observation), else
`world.obs`. It writes the transition at the world's write position k and `next` at k + 1, which
is marked as not starting a transition:
  - not done: the next `add` writes s_{t+1} (the same values) over slot k + 1 and starts its
    transition there, so the latest transition is sampleable at once and no copy remains;
  - done: slot k + 1 keeps the final observation and the write position skips it; the new episode's
    first observation goes to k + 2 at the next `add`.
So every slot flagged as a transition start has its true next observation in the following slot,
including terminated (no bootstrap) and truncated (bootstrap from the final observation)
transitions, across ring wrap-around. The cost: one extra slot per episode end, and one slot per
world holding the pending next observation. The write is the same for every world (no
data-dependent shapes), so `add` and `sample` run without host synchronization and can be
captured in a CUDA graph.

Sampling. Agent p draws slots uniformly over its filled slots and keeps the first one (of
`rounds` tries) that starts a transition; if none does (probability <= f^rounds, f the share of
non-transition slots, ~1/episode_len), it takes its latest transition. Random numbers come from a
counter-based hash keyed by (agent seed, counter, draw index), so agent p's samples depend only on
its own seed, counter and data, never on P.

Sampling beside a write (`snapshot`, then `sample(..., snapshot=True)`). A sampler that runs on
another CUDA stream while the next `add` writes must not read what that `add` changes. `snapshot`
copies the write positions, fill counts and latest-transition slots; a snapshot sample reads those
copies, and never picks the two slots per world that the next `add` writes (its write position k
and k + 1, which hold older transitions once the ring has wrapped). Before the wrap those slots
are never sampled anyway, so the draws equal a plain sample's taken at snapshot time; after it,
a draw that lands on them counts as a miss. The one other slot such a sample may read while
`add` writes it is the pending next observation at k, which `add` overwrites with the same
values.
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import torch

from bitterwarp.trainer import prng

_START = 1  # the slot starts a transition
_TERMINATED = 2  # that transition ended in a terminal state (no bootstrap)
_M32 = 0xFFFFFFFF


class ReplayMemoryError(MemoryError):
  """The requested population's replay does not fit in the device memory."""


# ---------------------------------------------------------------------------------------------
# Counter-based random numbers (torch ops, int64 holding 32-bit values)
# ---------------------------------------------------------------------------------------------


def _pcg(x: torch.Tensor) -> torch.Tensor:
  """PCG-style 32-bit integer hash (a bijection on [0, 2^32)).

  Inputs and outputs are int64 tensors holding values in [0, 2^32); every product stays below
  2^63, so no signed overflow happens.
  """
  state = (x * 747796405 + 2891336453) & _M32
  word = (((state >> ((state >> 28) + 4)) ^ state) * 277803737) & _M32
  return (word >> 22) ^ word


# `hash_u32` in one elementwise kernel over (seed [P, 1], counter [1, 1], j [1, n]): the same uint32
# arithmetic as `_pcg`, so the same bits (checked on first use per device, `prng.checked`).
_FUSED_HASH = r"""
template <typename T> T bw_replay_hash(T seed, T counter, T j) {
  auto pcg = [](unsigned int x) -> unsigned int {
    unsigned int state = x * 747796405u + 2891336453u;
    unsigned int word = ((state >> ((state >> 28) + 4)) ^ state) * 277803737u;
    return (word >> 22) ^ word;
  };
  unsigned int s_lo = (unsigned int)seed, s_hi = (unsigned int)(seed >> 32);
  unsigned int c_lo = (unsigned int)counter, c_hi = (unsigned int)(counter >> 32);
  unsigned int k1 = pcg(pcg(pcg(pcg(s_lo) ^ s_hi) ^ c_lo) ^ c_hi);
  unsigned int k2 = pcg(pcg(pcg(pcg(s_hi ^ 0x5BD1E995u) ^ s_lo) ^ pcg(c_lo ^ 0x68E31DA4u)) ^ c_hi);
  return (T)pcg(pcg(k1 ^ (unsigned int)j) ^ k2);
}
"""


def hash_u32(
  seeds: torch.Tensor, counter: torch.Tensor | int, n: int, fused: bool | None = None
) -> torch.Tensor:
  """n pseudo-random 32-bit integers per row, keyed by (seed, counter).

  Two independent 32-bit PCG chains give each (seed, counter) a 64-bit key, so keys of a long run
  do not collide; draw j is hash(hash(k1 ^ j) ^ k2).

  Args:
    seeds: per-agent seeds (P,) int64 (any value; all 64 bits are used).
    counter: a non-negative draw counter, an int or a 0-d int64 tensor (graph-friendly).
    n: number of draws per agent.
    fused: None: on CUDA, one fused kernel once checked equal to the torch ops (`prng.checked`);
      True or False forces a side.

  Returns:
    (P, n) int64 with values in [0, 2^32).
  """
  seeds = seeds.to(torch.int64)
  c = torch.as_tensor(counter, dtype=torch.int64, device=seeds.device)

  def fused_fn():
    j = prng.index_row(n, seeds.device)
    return prng.jit_fn(_FUSED_HASH)(seeds.reshape(-1, 1), c.reshape(1, 1), j)

  return prng.checked("replay_hash", seeds.device, lambda: _hash_u32(seeds, c, n), fused_fn, fused)


def _hash_u32(seeds: torch.Tensor, c: torch.Tensor, n: int) -> torch.Tensor:
  """`hash_u32` in torch ops: seeds (P,) and c (0-d) int64."""
  c_lo, c_hi = c & _M32, (c >> 32) & _M32
  s_lo, s_hi = seeds & _M32, (seeds >> 32) & _M32
  k1 = _pcg(_pcg(_pcg(s_lo) ^ s_hi) ^ c_lo)
  k1 = _pcg(k1 ^ c_hi)
  k2 = _pcg(_pcg(_pcg(s_hi ^ 0x5BD1E995) ^ s_lo) ^ _pcg(c_lo ^ 0x68E31DA4))
  k2 = _pcg(k2 ^ c_hi)
  j = torch.arange(n, dtype=torch.int64, device=seeds.device)
  return _pcg(_pcg(k1[:, None] ^ j[None, :]) ^ k2[:, None])


def uniform_below(u32: torch.Tensor, n: torch.Tensor) -> torch.Tensor:
  """Maps 32-bit draws to integers in [0, n) (multiply-shift; bias <= n / 2^32). n < 2^31."""
  return (u32 * n) >> 32


# ---------------------------------------------------------------------------------------------
# Memory plan
# ---------------------------------------------------------------------------------------------


def bytes_per_transition(obs_dim: int, act_dim: int, obs_dtype: torch.dtype = torch.float32) -> int:
  """Replay bytes per agent per stored transition (slot): obs once, action, reward, flags."""
  obs_bytes = torch.empty((), dtype=obs_dtype).element_size()
  return obs_dim * obs_bytes + act_dim * 4 + 4 + 1


def max_agents(
  capacity: int, obs_dim: int, act_dim: int, free_bytes: int, obs_dtype: torch.dtype = torch.float32
) -> int:
  """The largest population whose replays (`capacity` transitions each) fit in `free_bytes`."""
  return int(free_bytes // (capacity * bytes_per_transition(obs_dim, act_dim, obs_dtype)))


def free_device_bytes(device: torch.device | str) -> int:
  """Free memory of a device: CUDA's free memory, or the host's available memory for the CPU."""
  device = torch.device(device)
  if device.type == "cuda":
    return int(torch.cuda.mem_get_info(device)[0])
  try:
    with open("/proc/meminfo") as f:
      for line in f:
        if line.startswith("MemAvailable:"):
          return int(line.split()[1]) * 1024
  except OSError:
    pass
  return int(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))


def _gb(n: float) -> str:
  return f"{n / 1e9:.2f} GB"


# ---------------------------------------------------------------------------------------------
# The replay
# ---------------------------------------------------------------------------------------------


class Replay:
  """Ring buffers of P agents with E worlds each (see the module docstring).

  Attributes (device tensors):
    obs: observations (P, N, obs_dim), `obs_dtype`
    action: actions of transitions starting in each slot (P, N, act_dim) float32
    reward: rewards (P, N) float32
    flags: bit 0: the slot starts a transition; bit 1: it terminated (P, N) uint8
    head: unwrapped write position of each world's sub-ring (P, E) int64
    fill: filled slots of each sub-ring (P, E) int64
    last_start: slot of each world's latest transition (P, E) int64
    counter: sample counter used when `sample` gets none () int64
    seeds: per-agent random seeds (P,) int64
  """

  def __init__(
    self,
    npop: int,
    worlds_per_agent: int,
    capacity: int,
    obs_dim: int,
    act_dim: int,
    seeds: Sequence[int] | torch.Tensor,
    device: torch.device | str = "cpu",
    obs_dtype: torch.dtype = torch.float32,
    rounds: int = 8,
    free_bytes: int | None = None,
    reserve_fraction: float = 0.1,
  ):
    """Allocates the buffers, after checking that they fit.

    Args:
      npop: number of agents P.
      worlds_per_agent: worlds E feeding each agent's buffer.
      capacity: slots per agent, rounded up to a multiple of E (about one transition each; see
        the module docstring for the few slots that hold final or pending observations).
      obs_dim: observation size.
      act_dim: action size.
      seeds: per-agent sampling seeds (P,); give agent p the same seed in any population.
      device: torch device of the buffers.
      obs_dtype: torch.float32, or torch.bfloat16 to halve the observation store.
      rounds: sampling tries per draw before falling back to the latest transition.
      free_bytes: memory available for the replay; default: the device's free memory.
      reserve_fraction: share of `free_bytes` left to the learner.

    Raises:
      ReplayMemoryError: the buffers do not fit; the message names the largest P that does.
    """
    if npop < 1 or worlds_per_agent < 1:
      raise ValueError(f"need npop >= 1 and worlds_per_agent >= 1, got {npop}, {worlds_per_agent}")
    if obs_dtype not in (torch.float32, torch.bfloat16):
      raise ValueError(f"obs_dtype must be torch.float32 or torch.bfloat16, got {obs_dtype}")
    e = int(worlds_per_agent)
    sub = -(-int(capacity) // e)
    if sub < 2:
      raise ValueError(f"capacity {capacity} leaves fewer than 2 slots per world for {e} worlds per agent")
    if e * sub >= 2**31:
      raise ValueError(f"capacity {capacity} per agent exceeds 2^31 slots")
    seeds = torch.as_tensor(seeds, dtype=torch.int64)
    if seeds.shape != (npop,):
      raise ValueError(f"seeds must have shape ({npop},), got {tuple(seeds.shape)}")
    self.device = torch.device(device)
    self.npop, self.nenv, self.sub_capacity = int(npop), e, sub
    self.capacity = e * sub
    self.obs_dim, self.act_dim = int(obs_dim), int(act_dim)
    self.obs_dtype = obs_dtype
    self.rounds = int(rounds)
    self.bytes_per_transition = bytes_per_transition(self.obs_dim, self.act_dim, obs_dtype)
    self.bytes_per_agent = self.capacity * self.bytes_per_transition
    self._check_fits(free_bytes, reserve_fraction)

    p, n, dev = self.npop, self.capacity, self.device
    self.obs = torch.zeros((p, n, self.obs_dim), dtype=obs_dtype, device=dev)
    self.action = torch.zeros((p, n, self.act_dim), dtype=torch.float32, device=dev)
    self.reward = torch.zeros((p, n), dtype=torch.float32, device=dev)
    self.flags = torch.zeros((p, n), dtype=torch.uint8, device=dev)
    self.head = torch.zeros((p, e), dtype=torch.int64, device=dev)
    self.fill = torch.zeros((p, e), dtype=torch.int64, device=dev)
    self.last_start = torch.zeros((p, e), dtype=torch.int64, device=dev)
    self.counter = torch.zeros((), dtype=torch.int64, device=dev)
    self.seeds = seeds.to(dev)
    self._world_base = torch.arange(e, dtype=torch.int64, device=dev) * sub  # (E,)
    self._agent_base = torch.arange(p, dtype=torch.int64, device=dev) * n  # (P,)
    self._zero_flags = torch.zeros(p * e, dtype=torch.uint8, device=dev)
    # `snapshot` copies of head, fill and last_start, read by `sample(..., snapshot=True)`.
    self._snap = {
      k: torch.zeros((p, e), dtype=torch.int64, device=dev) for k in ("head", "fill", "last_start")
    }
    # Adds the host has seen, only for the empty-buffer check (a replayed CUDA graph's adds are
    # not counted: what matters is whether any add ran).
    self._adds = 0

  def _check_fits(self, free_bytes: int | None, reserve_fraction: float) -> None:
    free = free_device_bytes(self.device) if free_bytes is None else int(free_bytes)
    usable = int(free * (1.0 - reserve_fraction))
    need = self.npop * self.bytes_per_agent
    if need <= usable:
      return
    fits = max_agents(self.capacity, self.obs_dim, self.act_dim, usable, self.obs_dtype)
    dtype = str(self.obs_dtype).removeprefix("torch.")
    hint = ""
    if self.obs_dtype == torch.float32:
      bf16 = bytes_per_transition(self.obs_dim, self.act_dim, torch.bfloat16)
      hint = f", or obs_dtype=torch.bfloat16 ({bf16} B per transition)"
    raise ReplayMemoryError(
      f"replay for P={self.npop} agents does not fit on {self.device}: {self.capacity:,} transitions x "
      f"{self.bytes_per_transition} B (obs {self.obs_dim} x {dtype}, action {self.act_dim} x float32, "
      f"reward, flags) = {_gb(self.bytes_per_agent)} per agent, {_gb(need)} in all, but only "
      f"{_gb(usable)} of {_gb(free)} free are usable ({reserve_fraction:.0%} kept for the learner). "
      f"The largest population that fits is P={fits}. Lower the capacity{hint}."
    )

  def describe(self) -> str:
    """One line for the logs: the memory plan."""
    dtype = str(self.obs_dtype).removeprefix("torch.")
    return (
      f"replay: P={self.npop} x {self.capacity:,} transitions, {self.nenv} world(s) per agent, "
      f"{self.bytes_per_transition} B per agent per transition (obs {self.obs_dim} {dtype}, "
      f"action {self.act_dim}), {_gb(self.bytes_per_agent)} per agent, "
      f"{_gb(self.npop * self.bytes_per_agent)} in all on {self.device}"
    )

  # -- writing -------------------------------------------------------------------------------

  @torch.no_grad()
  def add(
    self,
    obs: torch.Tensor,
    action: torch.Tensor,
    reward: torch.Tensor,
    next_obs: torch.Tensor,
    terminated: torch.Tensor,
    truncated: torch.Tensor,
  ) -> None:
    """Stores one step of all P E worlds (world w = p E + e).

    Args:
      obs: observations the actions were taken in (P E, obs_dim).
      action: actions (P E, act_dim).
      reward: rewards (P E,).
      next_obs: the observation each transition leads to: the final observation where the world
        finished (terminated or truncated), else the world's observation after the step (P E, obs_dim).
      terminated: the episode ended in a terminal state, no bootstrap (P E,) bool.
      truncated: the episode was cut (time limit, reset), bootstrap from next_obs (P E,) bool.
    """
    p, e, c, n = self.npop, self.nenv, self.sub_capacity, self.capacity
    nw = p * e
    if obs.shape != (nw, self.obs_dim) or next_obs.shape != (nw, self.obs_dim):
      raise ValueError(
        f"obs and next_obs must be ({nw}, {self.obs_dim}), got {tuple(obs.shape)}, {tuple(next_obs.shape)}"
      )
    if action.shape != (nw, self.act_dim):
      raise ValueError(f"action must be ({nw}, {self.act_dim}), got {tuple(action.shape)}")
    if reward.shape != (nw,) or terminated.shape != (nw,) or truncated.shape != (nw,):
      raise ValueError(f"reward, terminated and truncated must be ({nw},)")
    k = self.head % c  # (P, E) write position in each sub-ring
    slot = self._world_base + k  # slot within the agent
    flat0 = (self._agent_base[:, None] + slot).reshape(nw)
    flat1 = (self._agent_base[:, None] + self._world_base + (k + 1) % c).reshape(nw)
    term = terminated.to(device=self.device, dtype=torch.bool)
    done = (term | truncated.to(device=self.device, dtype=torch.bool)).view(p, e)
    obs_flat = self.obs.view(p * n, self.obs_dim)
    obs_flat.index_copy_(0, flat0, obs.to(device=self.device, dtype=self.obs_dtype))
    obs_flat.index_copy_(0, flat1, next_obs.to(device=self.device, dtype=self.obs_dtype))
    f32 = {"device": self.device, "dtype": torch.float32}
    self.action.view(p * n, self.act_dim).index_copy_(0, flat0, action.to(**f32))
    self.reward.view(p * n).index_copy_(0, flat0, reward.to(**f32))
    flags = _START + _TERMINATED * term.to(torch.uint8)
    flat_flags = self.flags.view(p * n)
    flat_flags.index_copy_(0, flat0, flags)
    flat_flags.index_copy_(0, flat1, self._zero_flags)
    self.last_start.copy_(slot)
    torch.maximum(self.fill, torch.clamp(self.head + 2, max=c), out=self.fill)
    self.head.add_(1 + done.to(torch.int64))
    self._adds += 1

  # -- sampling ------------------------------------------------------------------------------

  @torch.no_grad()
  def snapshot(self) -> None:
    """Copies the write positions, fill counts and latest transitions for snapshot samples."""
    for k, t in self._snap.items():
      t.copy_(getattr(self, k))

  @torch.no_grad()
  def sample(
    self, batch_size: int, counter: int | torch.Tensor | None = None, snapshot: bool = False
  ) -> dict[str, torch.Tensor]:
    """Samples `batch_size` transitions per agent, uniformly from that agent's buffer.

    Args:
      batch_size: B.
      counter: the draw counter keying the random numbers (an int or a 0-d int64 device tensor);
        None uses `self.counter` and increments it.
      snapshot: sample the buffer as of the last `snapshot()`, leaving out the slots the next
        `add` writes, so that this may run beside that `add` (module docstring).

    Returns:
      obs (P, B, obs_dim) float32, action (P, B, act_dim), reward (P, B), next_obs
      (P, B, obs_dim) float32, terminated (P, B) bool (True: no bootstrap), and index (P, B), the
      sampled slots.
    """
    if self._adds == 0:
      raise RuntimeError("sample() before any add()")
    p, c, n, r = self.npop, self.sub_capacity, self.capacity, self.rounds
    if counter is None:
      counter = self.counter.clone()
      self.counter.add_(1)
    fill, last_start = (
      (self._snap["fill"], self._snap["last_start"]) if snapshot else (self.fill, self.last_start)
    )
    u = hash_u32(self.seeds, counter, batch_size * r)  # (P, B R)
    cum = torch.cumsum(fill, dim=1)  # (P, E)
    pos = uniform_below(u, cum[:, -1:])  # position among the agent's filled slots
    world = torch.searchsorted(cum, pos, right=True)  # (P, B R)
    offset = pos - (torch.gather(cum, 1, world) - torch.gather(fill, 1, world))
    slot = world * c + offset  # filled slots of a sub-ring are its first `fill`
    start = (torch.gather(self.flags, 1, slot) & _START) != 0
    if snapshot:  # not the two slots per world that the next `add` writes
      k = torch.gather(self._snap["head"], 1, world) % c
      start &= (offset != k) & (offset != (k + 1) % c)
    start = start.view(p, batch_size, r)
    first = torch.argmax(start.to(torch.int32), dim=2, keepdim=True)  # first start slot
    chosen = torch.gather(slot.view(p, batch_size, r), 2, first).squeeze(2)
    fallback = torch.gather(last_start, 1, world.view(p, batch_size, r)[:, :, -1])
    index = torch.where(start.any(dim=2), chosen, fallback)  # (P, B)
    nxt = (index // c) * c + (index % c + 1) % c
    flat = self._agent_base[:, None] + index
    flat_next = self._agent_base[:, None] + nxt
    obs_flat = self.obs.view(p * n, self.obs_dim)
    return {
      "obs": obs_flat[flat.view(-1)].view(p, batch_size, self.obs_dim).float(),
      "action": self.action.view(p * n, self.act_dim)[flat.view(-1)].view(p, batch_size, self.act_dim),
      "reward": torch.gather(self.reward, 1, index),
      "next_obs": obs_flat[flat_next.view(-1)].view(p, batch_size, self.obs_dim).float(),
      "terminated": (torch.gather(self.flags, 1, index) & _TERMINATED) != 0,
      "index": index,
    }

  def num_transitions(self) -> torch.Tensor:
    """Sampleable transitions per agent (P,) int64 (reads the whole flag array)."""
    return (self.flags & _START).sum(dim=1, dtype=torch.int64)

  # -- checkpoints ---------------------------------------------------------------------------

  def _meta(self) -> dict:
    return {
      "npop": self.npop,
      "worlds_per_agent": self.nenv,
      "capacity": self.capacity,
      "obs_dim": self.obs_dim,
      "act_dim": self.act_dim,
      "obs_dtype": str(self.obs_dtype),
      "rounds": self.rounds,
    }

  _TENSORS = ("obs", "action", "reward", "flags", "head", "fill", "last_start", "counter", "seeds")

  def state_dict(self) -> dict:
    """All buffers and counters (tensors are the live buffers: copy or save them at once)."""
    state = {name: getattr(self, name) for name in self._TENSORS}
    state["meta"] = self._meta()
    state["adds"] = self._adds
    return state

  @torch.no_grad()
  def load_state_dict(self, state: dict) -> None:
    """Copies a `state_dict` into the existing buffers (views and captured graphs stay valid)."""
    if state["meta"] != self._meta():
      raise ValueError(f"replay layout differs: checkpoint {state['meta']}, this replay {self._meta()}")
    for name in self._TENSORS:
      getattr(self, name).copy_(state[name])
    self._adds = int(state["adds"])

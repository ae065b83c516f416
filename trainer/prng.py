"""Per-agent counter-based random numbers in torch ops.

Every draw is a pure function of (agent seed, stream, counter, element index): no generator state
is carried, so agent p's numbers are the same whatever the population size P, and any draw can be
repeated (resume, tests). The hash is Chris Wellons' `lowbias32` integer finalizer, evaluated in
int64 with every product kept below 2^63, so it is exact and identical on CPU and CUDA.

Streams name what a draw is for (`Stream`); the counter is the agent's own event count for that
stream (its update count for actor noise, its reset count for initialization, ...).

On CUDA the integer hashing of a draw (`_bits`, with its `key`) runs as one fused elementwise
kernel (`torch.cuda.jiterator`, compiled by NVRTC on first use) instead of ~170 small int64 ops: an
update draws twice, and those launches were half of a small population's update. The fused kernel
computes the same uint32 arithmetic, so its bits equal the torch ops' exactly; the first use on
each device checks that on the draw itself, and falls back to the torch ops (with a warning) if
NVRTC is missing or the bits differ (`checked`; the replay's index hash uses the same).

Bit-exactness across P. PyTorch's CPU kernels run a vectorized body and a scalar tail, and
transcendental functions (log, cos, exp) may differ in the last ulp between the two. The draws
below keep every per-agent row a multiple of 64 elements so each row runs the same path whatever
P is; `lanes` does the same for per-agent scalars.
"""

from __future__ import annotations

import enum
import functools
import logging
import math

import torch

log = logging.getLogger(__name__)

_MASK32 = 0xFFFFFFFF
_LANES = 64  # elements per agent row for transcendental ops (>= 2 AVX-512 float vectors)


class Stream(enum.IntEnum):
  """What a draw is for. Values are part of the key: never renumber."""

  INIT = 1
  """Network initialization (counter: the agent's reset count; element index spans layers)."""
  ACTOR_NOISE = 2
  """Reparameterized actor samples at s in the update (counter: update count)."""
  TARGET_NOISE = 3
  """Actor samples at s' for the critic target (counter: update count)."""
  ACT = 4
  """Behaviour-policy samples in the environment loop (counter: env step)."""
  TOP_ARM = 5
  """TOP's bandit arm draw (counter: episode count)."""
  SN_INIT = 6
  """Spectral norm's power-iteration start vector (counter: reset count)."""


def _mul32(x: torch.Tensor, c: int) -> torch.Tensor:
  """(x * c) mod 2^32 for 0 <= x < 2^32, with every intermediate below 2^49."""
  lo, hi = c & 0xFFFF, c >> 16
  return (x * lo + (((x * hi) & 0xFFFF) << 16)) & _MASK32


def hash32(x: torch.Tensor) -> torch.Tensor:
  """lowbias32 finalizer on int64 tensors holding values in [0, 2^32)."""
  x = x & _MASK32
  x = x ^ (x >> 16)
  x = _mul32(x, 0x7FEB352D)
  x = x ^ (x >> 15)
  x = _mul32(x, 0x846CA68B)
  return x ^ (x >> 16)


def key(seed: torch.Tensor, stream: int, counter: torch.Tensor | int) -> torch.Tensor:
  """Per-agent 32-bit keys [P] from seeds [P], a stream id and counters ([P] or scalar)."""
  seed = seed.to(torch.int64)
  counter = torch.as_tensor(counter, dtype=torch.int64, device=seed.device)
  k = hash32(hash32(seed) ^ hash32(seed >> 32))
  k = hash32(k ^ hash32(torch.full_like(seed, int(stream))))
  k = hash32(k ^ hash32(counter & _MASK32))
  return hash32(k ^ hash32(counter >> 32))


def _bits(k: torch.Tensor, n: int) -> torch.Tensor:
  """n uniform 32-bit integers per key: [P] -> [P, n]."""
  idx = torch.arange(n, device=k.device, dtype=torch.int64)
  # `_mul32`, not `idx * 0x9E3779B9` (the same bits): inductor folds arange arithmetic into index
  # expressions, which Triton evaluates in int32, and a constant >= 2^31 there fails to compile
  # (H100, 2026-12-13). `_mul32`'s 16-bit halves fit, and int32 wrap-around is harmless: every
  # product is reduced mod 2^16 or 2^32 before it is used.
  return hash32(k[:, None] ^ hash32(_mul32(idx, 0x9E3779B9) + 1)[None, :])


# lowbias32 as in `hash32`, and `_bits(key(seed, stream, counter), n)` in one kernel: elementwise
# over (seed [P, 1], counter [P, 1], idx [1, n]), the stream baked in.
_FUSED_BITS = r"""
template <typename T> T bw_bits_{stream}(T seed, T counter, T idx) {{
  auto h = [](unsigned int x) -> unsigned int {{
    x ^= x >> 16; x *= 0x7feb352du; x ^= x >> 15; x *= 0x846ca68bu; x ^= x >> 16; return x;
  }};
  unsigned int k = h(h((unsigned int)seed) ^ h((unsigned int)(seed >> 32)));
  k = h(k ^ h({stream}u));
  k = h(k ^ h((unsigned int)counter));
  k = h(k ^ h((unsigned int)(counter >> 32)));
  return (T)h(k ^ h((unsigned int)(idx * 0x9E3779B9LL + 1)));
}}
"""
_fused_ok: dict[tuple[str, str], bool] = {}  # (kernel, device) -> checked and equal (False: torch ops)
_fused_on = True  # `use_fused`


def use_fused(enabled: bool) -> None:
  """Turns the fused CUDA kernels off (False: torch ops everywhere) or back on (checked on next use)."""
  global _fused_on
  _fused_ok.clear()
  _fused_on = enabled


def fused_state(kernel: str, device) -> bool | None:
  """Whether `kernel`'s fused version runs on `device`: True (checked equal), False, None (unchecked)."""
  return _fused_ok.get((kernel, str(device)), None if _fused_on else False)


def checked(kernel: str, device: torch.device, reference, fused_fn, fused: bool | None = None):
  """`fused_fn()` in place of `reference()` on CUDA, once its result equals the reference's there.

  The first eager call per (kernel, device) computes both and compares them exactly; a mismatch or
  an error (NVRTC missing, ...) switches the kernel to `reference` with a warning. Inside a CUDA
  graph capture an unchecked kernel is never checked: the capture records the reference ops.

  Args:
    kernel: the fused kernel's name (the key of its check).
    reference: the torch-op computation, a function of no arguments.
    fused_fn: the fused computation, the same result.
    fused: None as above; True or False forces one side.
  """
  if fused is not None:
    return fused_fn() if fused else reference()
  if torch.compiler.is_compiling():  # traced by `torch.compile`: inductor fuses the torch ops itself
    return reference()
  ok = fused_state(kernel, device)
  if device.type != "cuda" or ok is False or (ok is None and torch.cuda.is_current_stream_capturing()):
    return reference()
  if ok:
    return fused_fn()
  ref = reference()
  try:
    ok, why = bool(torch.equal(fused_fn(), ref)), "its result differs from the torch ops'"
  except Exception as e:  # NVRTC missing, ...
    ok, why = False, f"{type(e).__name__}: {e}"
  _fused_ok[(kernel, str(device))] = ok
  if not ok:
    log.warning("fused kernel %s unavailable on %s (%s); using torch ops", kernel, device, why)
  return ref


@functools.cache
def jit_fn(source: str):
  """A `torch.cuda.jiterator` elementwise function from its C++ source (compiled on first call)."""
  return torch.cuda.jiterator._create_jit_fn(source)


@functools.cache
def index_row(n: int, device: torch.device) -> torch.Tensor:
  """[1, n] int64 0, 1, ..., n - 1 on a device (cached: a static input of the fused kernels)."""
  return torch.arange(n, device=device, dtype=torch.int64)[None, :]


def draw_bits(seed: torch.Tensor, stream: int, counter, n: int, fused: bool | None = None) -> torch.Tensor:
  """`_bits(key(seed, stream, counter), n)`: [P, n] int64 holding uniform 32-bit integers.

  Args:
    fused: None: the fused kernel on CUDA once checked (`checked`); True or False forces a side.
  """
  dev = seed.device

  def fused_fn():
    s = seed.to(torch.int64).reshape(-1, 1)
    c = torch.as_tensor(counter, dtype=torch.int64, device=dev).reshape(-1, 1).expand_as(s)
    return jit_fn(_FUSED_BITS.format(stream=int(stream)))(s, c, index_row(n, dev))

  return checked("bits", dev, lambda: _bits(key(seed, stream, counter), n), fused_fn, fused)


def _padded(n: int) -> int:
  return max(_LANES, -(-n // _LANES) * _LANES)


def uniform(seed: torch.Tensor, stream: int, counter, shape: tuple[int, ...]) -> torch.Tensor:
  """Uniform draws in the open interval (0, 1): [P, *shape] float32, 24 random bits each."""
  n = math.prod(shape)
  b = draw_bits(seed, stream, counter, _padded(n))[:, :n]
  u = ((b >> 8).to(torch.float32) + 0.5) * (1.0 / 16777216.0)
  return u.reshape(seed.shape[0], *shape)


def normal(seed: torch.Tensor, stream: int, counter, shape: tuple[int, ...]) -> torch.Tensor:
  """Standard normal draws (Box-Muller): [P, *shape] float32."""
  n = math.prod(shape)
  m = _padded(-(-n // 2))
  b = draw_bits(seed, stream, counter, 2 * m)
  u = ((b >> 8).to(torch.float32) + 0.5) * (1.0 / 16777216.0)
  r = torch.sqrt(-2.0 * torch.log(u[:, :m]))
  t = (2.0 * math.pi) * u[:, m:]
  z = torch.cat([r * torch.cos(t), r * torch.sin(t)], dim=1)[:, :n]
  return z.reshape(seed.shape[0], *shape)


def lanes(fn, x: torch.Tensor) -> torch.Tensor:
  """Applies an elementwise transcendental `fn` to per-agent values x [P, ...k] bit-stably.

  Each value is broadcast to a row of 64 lanes, so the vectorized body computes it whatever P is.
  """
  y = fn(x.unsqueeze(-1).expand(*x.shape, _LANES).contiguous())
  return y[..., 0].contiguous()

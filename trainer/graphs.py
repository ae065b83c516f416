"""CUDA graphs for the training loop's hot paths, and concurrent streams for config groups.

A `Graphed` wraps a function of static tensors (every input and output lives at a fixed address
between calls: world views, replay buffers, learner state, preallocated sums). On CUDA its first
`warmup` calls run eagerly on a side stream (they do real work: cuBLAS handles, autograd and the
allocator settle), the next call captures the function in a `torch.cuda.CUDAGraph` and replays
it, and every later call only replays. Capture records kernels without running them, so a call
has the same effect whether it ran eagerly or replayed. On the CPU, or with `enabled=False`, the
function simply runs. The function must have no host syncs and no host-side effects beyond its
first calls (counters it keeps on the host would not advance on replay).

`fork` runs one function per config group, each on its own CUDA stream, and joins them: groups
are independent (every op is per agent), and a group of a few agents is far too small to fill
the GPU, so their kernels overlap. Inside a capture this makes parallel branches of the graph.

`run_to_end` drains the generators through which a trainer's and an evaluator's steps yield to
`loop.run_together`, which interleaves several trainers, each on its own stream.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence

import torch

log = logging.getLogger(__name__)


class Graphed:
  """Runs `fn()` eagerly for `warmup` calls, then as a captured CUDA graph (see module docstring).

  Args:
    fn: the function; returns any tree of tensors (the graph's static outputs after capture).
    device: the device its tensors live on; graphs only on CUDA.
    warmup: eager calls before the capture.
    enabled: False runs `fn` eagerly always.
    name: for the log line if capture fails (then it runs eagerly from there on).
  """

  def __init__(self, fn: Callable, device, warmup: int = 2, enabled: bool = True, name: str = ""):
    self.fn, self.warmup, self.name = fn, warmup, name or getattr(fn, "__name__", "fn")
    self.enabled = enabled and torch.device(device).type == "cuda"
    self.calls = 0
    self.graph: torch.cuda.CUDAGraph | None = None
    self.out = None
    self.error = ""
    self._side = torch.cuda.Stream(device=device) if self.enabled else None

  def __call__(self):
    if not self.enabled:
      return self.fn()
    if self.graph is not None:
      self.graph.replay()
      return self.out
    if self.calls < self.warmup:
      self.calls += 1
      side = self._side
      side.wait_stream(torch.cuda.current_stream())
      with torch.cuda.stream(side):
        out = self.fn()
      torch.cuda.current_stream().wait_stream(side)
      return out
    graph = torch.cuda.CUDAGraph()
    try:
      with torch.cuda.graph(graph):
        out = self.fn()
    except Exception as e:  # say so once, and keep training eagerly
      self.enabled, self.error = False, f"{type(e).__name__}: {e}"
      log.warning("CUDA graph capture of %s failed, running it eagerly: %s", self.name, self.error)
      torch.cuda.synchronize()
      return self.fn()
    self.graph, self.out = graph, out
    graph.replay()
    return out


def run_to_end(gen):
  """Runs a generator (a trainer's or an evaluator's steps) to its end; returns its return value."""
  while True:
    try:
      next(gen)
    except StopIteration as done:
      return done.value


def group_streams(device, n: int) -> list[torch.cuda.Stream] | None:
  """One stream per config group on CUDA (None on the CPU or for a single group)."""
  if torch.device(device).type != "cuda" or n < 2:
    return None
  return [torch.cuda.Stream(device=device) for _ in range(n)]


def fork(fns: Sequence[Callable], streams: Sequence[torch.cuda.Stream] | None) -> list:
  """Runs fns[g]() on streams[g] after the current stream's work, then joins; in order without streams.

  The caller's stream waits for every branch before it goes on, so tensors made in a branch are
  safe to use (and free) on it afterwards.
  """
  if streams is None:
    return [f() for f in fns]
  cur = torch.cuda.current_stream()
  out = []
  for f, s in zip(fns, streams, strict=True):
    s.wait_stream(cur)
    with torch.cuda.stream(s):
      out.append(f())
  for s in streams:
    cur.wait_stream(s)
  return out

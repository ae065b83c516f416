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

`Streams` holds a trainer's side streams (the validation worlds, the overlapped updates) with
their Warp twins, so that torch and Warp work of one branch go to the same CUDA stream.

`run_to_end` drains the generators through which a trainer's and an evaluator's steps yield to
`loop.run_together`, which interleaves several trainers, each on its own stream.
"""

from __future__ import annotations

import contextlib
import logging
import traceback
from collections.abc import Callable, Sequence

import torch
import warp as wp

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


_RECOMPILE_LIMIT = 64


class Compiled:
  """`fn` through `torch.compile` (fullgraph, static shapes), or eagerly if its first compile fails.

  A failed first compile (for instance inductor's code generation for one backend rejecting a
  graph that another compiles) warns once, keeps the reason in `error`, and runs `fn` eagerly from
  then on, as a failed CUDA graph capture does (`Graphed`). Compilation runs before any kernel, so
  no state has changed when it fails. Errors after a successful compile are raised as they are.

  Args:
    fn: the function.
    name: what it is, for the warning.
    autograd: trace `torch.autograd.grad` inside `fn` (dynamo's `trace_autograd_ops`).
  """

  def __init__(self, fn: Callable, name: str, autograd: bool = False):
    self._eager, self.name, self._autograd = fn, name, autograd
    self._fn = torch.compile(fn, fullgraph=True, dynamic=False)
    self._first = True
    self.error = ""

  @property
  def compiled(self) -> bool:
    """False once the compile failed and `fn` fell back to eager."""
    return not self.error

  def __call__(self, *args, **kwargs):
    if not self._first:
      return self._run(*args, **kwargs)
    try:
      out = self._run(*args, **kwargs)
    except torch._dynamo.exc.TorchDynamoException as e:
      self.error = _compile_error(e)
      log.warning("torch.compile of %s failed, running it eagerly: %s", self.name, self.error)
      self._fn = self._eager
      out = self._eager(*args, **kwargs)
    self._first = False
    return out

  def _run(self, *args, **kwargs):
    if self._fn is self._eager:
      return self._fn(*args, **kwargs)
    # One code object (say `Learner.update`) compiles once per learner group and input shape:
    # a large population has more of those than dynamo's default limit of 8 allows.
    dynamo = torch._dynamo.config.patch(trace_autograd_ops=self._autograd, recompile_limit=_RECOMPILE_LIMIT)
    # Inductor's loop reordering after fusion fails on the LayerNorm update's backward with a bare
    # assertion in its scheduler (`reorder_loops_by_dep_pair`; torch 2.11, 2026-12-21); without it
    # every network builder compiles (tools/dev/compile_probe.py on an H100).
    with dynamo, torch._inductor.config.patch(loop_ordering_after_fusion=False):
      return self._fn(*args, **kwargs)


def _compile_error(e: Exception) -> str:
  """One line: the compile error, its cause's first line, and where the cause was raised (a bare
  assertion inside inductor says nothing without its place)."""
  cause = getattr(e, "inner_exception", None) or e.__cause__ or e  # a backend's own error
  lines = str(cause).strip().splitlines()
  where = ""
  frames = traceback.extract_tb(cause.__traceback__) if cause.__traceback__ else []
  if frames:
    f = frames[-1]
    where = f" at {'/'.join(f.filename.split('/')[-3:])}:{f.lineno} ({f.line})"
  return f"{type(e).__name__} ({type(cause).__name__}: {lines[0] if lines else ''}{where})"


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


class Streams:
  """Side CUDA streams by name, each with its Warp twin (`wp.stream_from_torch`).

  `on(name)` makes the stream current for torch and Warp after it waits for the caller's stream,
  so that a branch starts after everything queued before it; `join(names)` makes the caller's
  stream wait for them. Without CUDA (or with `enabled=False`) every call is a no-op and the
  branches run in program order on the caller's stream.

  Args:
    device: torch device.
    names: the streams to make.
    enabled: False makes no streams.
  """

  def __init__(self, device, names: Sequence[str], enabled: bool = True):
    self.enabled = enabled and torch.device(device).type == "cuda"
    self._torch: dict[str, torch.cuda.Stream] = {}
    self._warp = {}
    if self.enabled:
      for n in names:
        s = torch.cuda.Stream(device=device)
        self._torch[n], self._warp[n] = s, wp.stream_from_torch(s)

  @contextlib.contextmanager
  def on(self, name: str):
    """Runs the block on stream `name`, after the work queued so far on the caller's stream."""
    if not self.enabled:
      yield
      return
    s = self._torch[name]
    s.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(s), wp.ScopedStream(self._warp[name], sync_enter=False):
      yield

  def event(self, name: str):
    """An event recorded now on stream `name` (None without streams)."""
    return self._torch[name].record_event() if self.enabled else None

  @staticmethod
  def wait(event) -> None:
    """Makes the caller's stream wait for `event` (from `event`; None: nothing to wait for)."""
    if event is not None:
      torch.cuda.current_stream().wait_event(event)

  def join(self, names: Sequence[str]) -> None:
    """Makes the caller's stream wait for everything queued on the named streams."""
    if self.enabled:
      cur = torch.cuda.current_stream()
      for n in names:
        cur.wait_stream(self._torch[n])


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

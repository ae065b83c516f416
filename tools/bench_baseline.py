"""What a user would run instead: N single-agent SAC processes on dm_control, on one GPU together.

    python -m tools.bench_baseline --device cuda --procs 10          # hopper-hop, RR 2
    python -m tools.bench_baseline --device cpu --procs 1 --hidden 64 --batch 64 --steps 50

Each process is a plain SAC written the usual way, as LeanRL's compiled SAC is
(`sac_continuous_action_torchcompile.py`): `nn.Linear` MLPs (two hidden layers of `--hidden`),
twin critics with Polyak targets, a tanh-Gaussian actor, a learned temperature, Adam
(`capturable=True`), a replay buffer on the device, and `--rr` updates per env step. The update
(critic step, then actor and temperature steps, then the targets) and the policy's forward go
through `torch.compile`, each then captured in a CUDA graph and replayed (LeanRL's
`CudaGraphModule` does the same); `--mode graph` skips the compile. The environment is
dm_control's own task on the CPU, one `env.step` at a time, so every step moves the observation
to the GPU and the action back.

The processes start together, run `--random-steps` uniform-random steps and `--warmup` policy
steps (the compile and the captures), wait for each other, then time `--steps` policy steps
each. Reported: each process's env-steps/s over its timed steps, and their sum.
"""

from __future__ import annotations

import dataclasses
import json
import math
import multiprocessing as mp
import statistics
import sys
import time
from typing import Literal

import numpy as np
import torch
import tyro


@dataclasses.dataclass(frozen=True)
class Args:
  task: str = "hopper-hop"
  """dm_control domain-task, as bitterwarp names it (`hopper-hop`)."""
  procs: int = 10
  """Processes (agents) at once."""
  rr: int = 2
  """Updates per env step."""
  hidden: int = 256
  """Hidden width (two layers)."""
  batch: int = 256
  """Batch per update."""
  random_steps: int = 1000
  """Uniform-random steps first (they fill the replay; not timed)."""
  warmup: int = 20
  """Policy steps before the timed span (compile, capture)."""
  steps: int = 500
  """Timed policy steps per process."""
  mode: Literal["compile", "graph"] = "compile"
  """compile: torch.compile, then a CUDA graph (LeanRL); graph: the eager update in a CUDA graph."""
  device: str = "cuda"
  """torch device of every process."""
  out: str = ""
  """JSON file for the results ('': none)."""


def _mlp(i: int, o: int, h: int, device) -> torch.nn.Module:
  nn = torch.nn
  return nn.Sequential(nn.Linear(i, h), nn.ReLU(), nn.Linear(h, h), nn.ReLU(), nn.Linear(h, o)).to(device)


def _flat_obs(ts) -> np.ndarray:
  return np.concatenate([np.asarray(v, dtype=np.float32).reshape(-1) for v in ts.observation.values()])


class Agent:
  """One SAC agent and its replay on `device` (see the module docstring)."""

  def __init__(self, obs_dim: int, act_dim: int, capacity: int, args: Args, seed: int):
    dev = self.device = torch.device(args.device)
    torch.manual_seed(seed)
    D, A, H = obs_dim, act_dim, args.hidden
    self.A, self.B = A, args.batch
    self.actor = _mlp(D, 2 * A, H, dev)
    self.q1, self.q2 = _mlp(D + A, 1, H, dev), _mlp(D + A, 1, H, dev)
    self.t1, self.t2 = _mlp(D + A, 1, H, dev), _mlp(D + A, 1, H, dev)
    self.t1.load_state_dict(self.q1.state_dict())
    self.t2.load_state_dict(self.q2.state_dict())
    self.log_alpha = torch.zeros((), device=dev, requires_grad=True)
    cuda = dev.type == "cuda"
    self.opt_q = torch.optim.Adam([*self.q1.parameters(), *self.q2.parameters()], lr=3e-4, capturable=cuda)
    self.opt_a = torch.optim.Adam(self.actor.parameters(), lr=3e-4, capturable=cuda)
    self.opt_t = torch.optim.Adam([self.log_alpha], lr=3e-4, capturable=cuda)
    # Replay rows: obs, action, reward, next obs, terminated (no DMC task terminates: always 0).
    self.width = 2 * D + A + 2
    self.buf = torch.zeros(capacity, self.width, device=dev)
    self.size = torch.zeros((), dtype=torch.int64, device=dev)
    self.D = D
    self.row = torch.zeros(self.width, device=dev)  # the staged transition (static for graphs)
    self.obs = torch.zeros(D, device=dev)  # the policy's input (static)
    self.n = 0
    self.capacity = capacity
    update, act = self._update, self._act
    if args.mode == "compile":
      update, act = torch.compile(update), torch.compile(act)
    self.update = _graphed(update, cuda)
    self.act = _graphed(act, cuda)

  def _pi(self, o):
    mu, raw = self.actor(o).chunk(2, dim=-1)
    log_std = -5.0 + 3.5 * (torch.tanh(raw) + 1.0)
    u = mu + log_std.exp() * torch.randn_like(mu)
    logp = (-0.5 * ((u - mu) / log_std.exp()).pow(2) - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
    logp = logp - (2.0 * (math.log(2.0) - u - torch.nn.functional.softplus(-2.0 * u))).sum(-1)
    return torch.tanh(u), logp

  def _act(self):
    with torch.no_grad():
      return self._pi(self.obs[None])[0][0]

  def _update(self):
    D, A = self.D, self.A
    idx = (torch.rand(self.B, device=self.device) * self.size).long()
    b = self.buf[idx]
    o, a, r, no, d = b[:, :D], b[:, D : D + A], b[:, D + A], b[:, D + A + 1 : 2 * D + A + 1], b[:, -1]
    alpha = self.log_alpha.exp().detach()
    with torch.no_grad():
      a2, lp2 = self._pi(no)
      x2 = torch.cat([no, a2], -1)
      y = r + 0.99 * (1 - d) * (torch.min(self.t1(x2), self.t2(x2)).squeeze(-1) - alpha * lp2)
    x = torch.cat([o, a], -1)
    lq = (self.q1(x).squeeze(-1) - y).pow(2).mean() + (self.q2(x).squeeze(-1) - y).pow(2).mean()
    self.opt_q.zero_grad(set_to_none=False)
    lq.backward()
    self.opt_q.step()
    an, lp = self._pi(o)
    xa = torch.cat([o, an], -1)
    la = (alpha * lp - torch.min(self.q1(xa), self.q2(xa)).squeeze(-1)).mean()
    self.opt_a.zero_grad(set_to_none=False)
    la.backward()
    self.opt_a.step()
    lt = -(self.log_alpha * (lp.detach() + A / 2.0)).mean()
    self.opt_t.zero_grad(set_to_none=False)
    lt.backward()
    self.opt_t.step()
    with torch.no_grad():
      for t, q in ((self.t1, self.q1), (self.t2, self.q2)):
        for pt, pq in zip(t.parameters(), q.parameters(), strict=True):
          pt.lerp_(pq, 0.005)

  def store(self, row: np.ndarray) -> None:
    self.row.copy_(torch.from_numpy(row), non_blocking=False)
    self.buf[self.n % self.capacity].copy_(self.row)
    self.n += 1
    self.size.fill_(min(self.n, self.capacity))

  def policy(self, obs: np.ndarray) -> np.ndarray:
    self.obs.copy_(torch.from_numpy(obs))
    return self.act().cpu().numpy()


def _graphed(fn, cuda: bool):
  """fn as a CUDA graph replay after three eager warm-up calls on a side stream (CPU: fn)."""
  if not cuda:
    return fn
  state = {"calls": 0, "graph": None, "out": None}

  def run():
    if state["graph"] is not None:
      state["graph"].replay()
      return state["out"]
    state["calls"] += 1
    if state["calls"] <= 3:
      s = torch.cuda.Stream()
      s.wait_stream(torch.cuda.current_stream())
      with torch.cuda.stream(s):
        out = fn()
      torch.cuda.current_stream().wait_stream(s)
      return out
    g = torch.cuda.CUDAGraph()
    with torch.cuda.graph(g):
      state["out"] = fn()
    state["graph"] = g
    g.replay()
    return state["out"]

  return run


def worker(args: Args, seed: int, barrier, results) -> None:
  """One process: env, agent, the random phase, warm-up, then the timed steps."""
  from dm_control import suite

  torch.set_num_threads(1)
  domain, task = args.task.split("-", 1)
  env = suite.load(domain, task, task_kwargs={"random": seed})
  spec = env.action_spec()
  A = spec.shape[0]
  ts = env.reset()
  obs = _flat_obs(ts)
  total = args.random_steps + args.warmup + args.steps
  agent = Agent(obs.size, A, total + 1, args, seed)
  rng = np.random.default_rng(seed)
  t0 = None
  t_start = time.perf_counter()
  for step in range(total):
    if step == args.random_steps + args.warmup:
      if agent.device.type == "cuda":
        torch.cuda.synchronize()
      warm_s = time.perf_counter() - t_start
      barrier.wait()
      t0 = time.perf_counter()
    a = rng.uniform(-1, 1, A).astype(np.float32) if step < args.random_steps else agent.policy(obs)
    ts = env.step(a)
    nobs = _flat_obs(ts)
    agent.store(np.concatenate([obs, a, [ts.reward or 0.0], nobs, [0.0]]).astype(np.float32))
    obs = nobs
    if ts.last():
      obs = _flat_obs(env.reset())
    if step >= args.random_steps:
      for _ in range(args.rr):
        agent.update()
  if agent.device.type == "cuda":
    torch.cuda.synchronize()
  wall = time.perf_counter() - t0
  finite = bool(torch.isfinite(agent.log_alpha).item())
  results.put({"seed": seed, "env_steps_per_s": args.steps / wall, "warmup_s": warm_s, "finite": finite})


def main(argv=None) -> int:
  args = tyro.cli(Args, args=argv)
  if torch.device(args.device).type == "cuda" and not torch.cuda.is_available():
    print(f"bench_baseline: error: --device {args.device}: no CUDA device here", file=sys.stderr)
    return 2
  if args.procs < 1 or args.rr < 1 or args.steps < 1:
    print("bench_baseline: error: --procs, --rr and --steps must be >= 1", file=sys.stderr)
    return 2
  ctx = mp.get_context("spawn")
  barrier, results = ctx.Barrier(args.procs), ctx.Queue()
  procs = [ctx.Process(target=worker, args=(args, s, barrier, results)) for s in range(args.procs)]
  for p in procs:
    p.start()
  rows = [results.get() for _ in procs]
  for p in procs:
    p.join()
  rows.sort(key=lambda r: r["seed"])
  rates = [r["env_steps_per_s"] for r in rows]
  name = torch.cuda.get_device_name(args.device) if torch.device(args.device).type == "cuda" else "CPU"
  print(
    f"{name}: {args.procs} process(es) of {args.task}, RR {args.rr}, hidden {args.hidden}x2, batch "
    f"{args.batch}, mode {args.mode}: {sum(rates):,.0f} env-steps/s in all; per process "
    f"median {statistics.median(rates):,.0f}, min {min(rates):,.0f}, max {max(rates):,.0f} "
    f"(warm-up {statistics.median(r['warmup_s'] for r in rows):.0f} s; all finite: "
    f"{all(r['finite'] for r in rows)})"
  )
  if args.out:
    with open(args.out, "w") as f:
      json.dump({"args": dataclasses.asdict(args), "device": name, "rows": rows}, f, indent=1)
  return 0


if __name__ == "__main__":
  raise SystemExit(main())

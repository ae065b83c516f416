"""Agent-updates/s of the population SAC update, with replay sampling inside the timed step.

For each population size P and precision, one timed step is `replay.sample(B)` followed by
`learner.update(state, batch)` for all P agents (one config group). On CUDA the step is
captured in one CUDA graph (`torch.cuda.graph`) and replayed; if capture fails, the eager time is
reported and the failure named. The replay holds `--capacity` random transitions per agent (a
full 1M-transition dog replay for 640 agents fits no card: the capacity is in every row).

FLOPs: a dense layer of [B, i] x [i, o] costs 2 B i o forward and 4 B i o backward. Per update
we count the critic pair (target forward on s', forward + backward on s), the actor (forward +
backward, plus the critics' forward + backward through a), as below in `update_flops`.

    python -m tools.bench_learner --device cuda --pops 1 10 64 640 --out learner.json
"""

from __future__ import annotations

import dataclasses
import datetime
import functools
import itertools
import json
import statistics
import sys
import time

import torch
import tyro

from bitterwarp.trainer import config as config_lib
from bitterwarp.trainer import graphs, prng
from bitterwarp.trainer.replay import Replay
from bitterwarp.trainer.sac import Learner, compiled_update


@dataclasses.dataclass(frozen=True)
class Args:
  pops: tuple[int, ...] = (1, 10, 64)
  """Population sizes P."""
  config: str = "none+none+none"
  """Config name of every agent (one stacked group)."""
  obs_dim: int = 223
  """Observation size (dog: 223)."""
  act_dim: int = 38
  """Action size (dog: 38)."""
  batch: int = 256
  """Batch size B per agent."""
  capacity: int = 10_000
  """Replay transitions per agent."""
  precisions: tuple[str, ...] = ("tf32", "bf16")
  """fp32 (strict), tf32 (fp32 storage, TF32 matmuls) and/or bf16 (autocast)."""
  device: str = "cpu"
  """torch device."""
  iters: int = 50
  """Timed updates per repeat."""
  repeats: int = 5
  """Repeats (median reported)."""
  graph: bool = True
  """Capture the step in a CUDA graph (CUDA only)."""
  baseline: bool = True
  """Also time a plain single-agent SAC (nn.Linear, torch.optim.Adam(capturable=True), one CUDA
  graph), the reference for the P = 1 ratio."""
  kernels: tuple[str, ...] = ("fused",)
  """"fused" (the fused random-bits kernel and multi-tensor Adam), "legacy" (torch-op hashing and
  one-tensor-at-a-time Adam, the same arithmetic) and/or "compiled" (the update through
  `torch.compile`, `sac.compiled_update`; equal up to rounding): side by side in one run."""
  groups: tuple[int, ...] = (1,)
  """Numbers G of config groups of P agents each, updated in one step, each on its own CUDA stream (as the
  loop runs a mixed population): P x G agents per row."""
  configs: tuple[str, ...] = ()
  """Instead of `config` x `groups`: these configs with P seeds each, in learner groups as the
  training loop forms them (`--stack`)."""
  stack: tuple[bool, ...] = (True,)
  """With `configs`: stack configs of one `config.stack_key` into one group (True), one group per
  config (False), or both side by side (True False)."""
  count_kernels: bool = True
  """Count the kernels one eager step launches (torch.profiler: CUDA kernels on a GPU; on the
  CPU, the aten ops that compute, i.e. leaf ops other than views and allocations)."""
  out: str | None = None
  """Write the rows as JSON."""


def update_flops(obs_dim: int, act_dim: int, hidden: int, batch: int) -> float:
  """Approximate FLOPs of one SAC update of one agent (matmuls only)."""

  def mlp(i, o):  # forward FLOPs of a 2-hidden-layer MLP
    return 2 * batch * (i * hidden + hidden * hidden + hidden * o)

  critic = 2 * mlp(obs_dim + act_dim, 1)  # the pair
  actor = mlp(obs_dim, 2 * act_dim)
  target = actor + critic  # a' ~ pi(s'), target critics
  critic_step = 3 * critic  # forward + backward
  actor_step = 3 * actor + 3 * critic  # through the critics
  return float(target + critic_step + actor_step)


def _fill(replay: Replay, P: int, obs_dim: int, act_dim: int, device, steps: int = 512) -> None:
  """Random transitions; the ring keeps its full size, so the memory plan is the real one."""
  torch.manual_seed(0)
  zeros = torch.zeros(P, dtype=torch.bool, device=device)
  for _ in range(min(steps, replay.capacity if hasattr(replay, "capacity") else steps)):
    obs = torch.randn(P, obs_dim, device=device)
    act = torch.rand(P, act_dim, device=device) * 2 - 1
    replay.add(obs, act, torch.rand(P, device=device), torch.randn(P, obs_dim, device=device), zeros, zeros)


def _capture(step, device, graph: bool):
  """(run, mode, note): the step as a CUDA graph replay when possible, else eager (and why)."""
  for _ in range(3):
    step()
  if device.type != "cuda" or not graph:
    return step, "eager", ""
  try:
    s = torch.cuda.Stream()
    s.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(s):
      for _ in range(3):
        step()
    torch.cuda.current_stream().wait_stream(s)
    g = torch.cuda.CUDAGraph()
    with torch.cuda.graph(g):
      step()
    return g.replay, "cuda-graph", ""
  except Exception as e:  # report, don't hide: the row says eager and why
    torch.cuda.synchronize()
    return step, "eager", f"graph capture failed: {type(e).__name__}: {str(e)[:160]}"


# Leaf aten ops that launch no kernel (views, metadata, allocation), left out of the CPU count.
_NO_KERNEL = {
  "aten::" + n
  for n in (
    "empty empty_strided empty_like as_strided view _reshape_alias reshape _unsafe_view expand slice "
    "select narrow split unsqueeze squeeze permute t transpose alias detach lift_fresh flatten "
    "resolve_conj resolve_neg result_type to _to_copy"
  ).split()
}


def count_kernels(step, device) -> int | None:
  """Kernels one call of step launches (on CUDA: CUDA kernel events; CPU: computing aten ops)."""
  from torch.profiler import ProfilerActivity, profile

  acts = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if device.type == "cuda" else [])
  try:
    with profile(activities=acts) as prof:
      step()
      if device.type == "cuda":
        torch.cuda.synchronize()
  except Exception as e:  # no CUPTI, say: the row keeps its timing
    print(f"kernel count failed: {type(e).__name__}: {e}", file=sys.stderr)
    return None
  if device.type == "cuda":
    return sum(1 for e in prof.events() if e.device_type == torch.autograd.DeviceType.CUDA)
  return sum(
    1
    for e in prof.events()
    if e.name.startswith("aten::") and not e.cpu_children and e.name not in _NO_KERNEL
  )


def _time(run, device, args: Args) -> float:
  """Median seconds per call over `repeats` rounds of `iters` calls."""
  times = []
  for _ in range(args.repeats):
    if device.type == "cuda":
      torch.cuda.synchronize()
    t0 = time.perf_counter()
    for _ in range(args.iters):
      run()
    if device.type == "cuda":
      torch.cuda.synchronize()
    times.append((time.perf_counter() - t0) / args.iters)
  return statistics.median(times)


def _group_specs(args: Args, P: int, groups: int, stack: bool) -> list[tuple]:
  """(Learner config argument, agents) per learner group of a row."""
  if not args.configs:
    return [(config_lib.parse(args.config), P)] * groups
  cfgs = [config_lib.parse(c) for c in args.configs]
  return [
    (cfgs[idx[0]] if len(idx) == 1 else [(cfgs[i], P) for i in idx], len(idx) * P)
    for idx in config_lib.stack_groups(cfgs, stack)
  ]


def bench_one(
  args: Args, P: int, precision: str, kernels: str = "fused", groups: int = 1, stack: bool = True
) -> dict:
  device = torch.device(args.device)
  torch.backends.cuda.matmul.allow_tf32 = precision == "tf32"
  torch.backends.cudnn.allow_tf32 = precision == "tf32"
  if kernels not in ("fused", "legacy", "compiled"):
    raise ValueError(f"unknown kernels {kernels!r}: fused, legacy or compiled")
  prng.use_fused(kernels != "legacy")
  parts, first = [], 0
  for spec, n in _group_specs(args, P, groups, stack):
    learner = Learner(spec, args.obs_dim, args.act_dim, device)
    for opt in (learner.actor_opt, learner.critic_opt, learner.alpha_opt):
      opt.multi_tensor = kernels != "legacy"
    seeds = list(range(first, first + n))
    first += n
    replay = Replay(n, 1, args.capacity, args.obs_dim, args.act_dim, seeds=seeds, device=device)
    _fill(replay, n, args.obs_dim, args.act_dim, device)
    update = compiled_update(learner) if kernels == "compiled" else learner.update
    parts.append((update, learner.init_state(seeds), replay))
  groups = len(parts)
  streams = graphs.group_streams(device, groups)
  autocast = torch.autocast(device.type, dtype=torch.bfloat16, enabled=precision == "bf16")

  def one(update, state, replay):
    with autocast:
      update(state, replay.sample(args.batch))

  def step():
    graphs.fork([functools.partial(one, *part) for part in parts], streams)

  step()  # first calls compile and settle (NVRTC, cuBLAS handles, the allocator)
  kernels_per_step = count_kernels(step, device) if args.count_kernels else None
  run, mode, note = _capture(step, device, args.graph)
  dt = _time(run, device, args)
  prng.use_fused(True)
  P_all = first
  flops = update_flops(args.obs_dim, args.act_dim, 256, args.batch) * P_all
  finite = all(bool(torch.isfinite(st.log_alpha).all()) for _, st, _ in parts)
  return {
    "P": P_all,
    "groups": groups,
    "configs": len(args.configs) or 1,
    "stacked": stack if args.configs else None,
    "kernels": kernels,
    "precision": precision,
    "mode": mode,
    "us_per_update": dt * 1e6,
    "agent_updates_per_s": P_all / dt,
    "tflops": flops / dt / 1e12,
    "replay_capacity_per_agent": args.capacity,
    "kernels_per_update": kernels_per_step,
    "finite": finite,
    "note": note,
  }


def _mlp(i: int, o: int, hidden: int, device) -> torch.nn.Module:
  nn = torch.nn
  layers = [nn.Linear(i, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(), nn.Linear(hidden, o)]
  return nn.Sequential(*layers).to(device)


def bench_baseline(args: Args, precision: str) -> dict:
  """A plain single-agent SAC update (twin critics, tanh-Gaussian actor, learned temperature,
  Polyak targets) written the usual way, as the P = 1 reference: replay sample, critic, actor and
  temperature steps and the target update, captured in one CUDA graph when on CUDA."""
  device = torch.device(args.device)
  torch.backends.cuda.matmul.allow_tf32 = precision == "tf32"
  torch.manual_seed(0)
  D, A, H, B = args.obs_dim, args.act_dim, 256, args.batch
  actor = _mlp(D, 2 * A, H, device)
  q1, q2 = _mlp(D + A, 1, H, device), _mlp(D + A, 1, H, device)
  t1, t2 = _mlp(D + A, 1, H, device), _mlp(D + A, 1, H, device)
  t1.load_state_dict(q1.state_dict())
  t2.load_state_dict(q2.state_dict())
  log_alpha = torch.zeros((), device=device, requires_grad=True)
  cuda = device.type == "cuda"
  opt_q = torch.optim.Adam([*q1.parameters(), *q2.parameters()], lr=3e-4, capturable=cuda)
  opt_a = torch.optim.Adam(actor.parameters(), lr=3e-4, capturable=cuda)
  opt_t = torch.optim.Adam([log_alpha], lr=3e-4, capturable=cuda)
  N = args.capacity
  buf = {
    "obs": torch.randn(N, D, device=device),
    "act": torch.rand(N, A, device=device) * 2 - 1,
    "rew": torch.rand(N, device=device),
    "nobs": torch.randn(N, D, device=device),
    "done": torch.zeros(N, device=device),
  }
  autocast = torch.autocast(device.type, dtype=torch.bfloat16, enabled=precision == "bf16")

  def pi(o):
    mu, raw = actor(o).chunk(2, dim=-1)
    log_std = -5.0 + 3.5 * (torch.tanh(raw) + 1.0)
    std = log_std.exp()
    u = mu + std * torch.randn_like(mu)
    logp = (-0.5 * ((u - mu) / std).pow(2) - log_std - 0.9189385).sum(-1)
    logp = logp - (2.0 * (0.6931472 - u - torch.nn.functional.softplus(-2.0 * u))).sum(-1)
    return torch.tanh(u), logp

  def step():
    idx = torch.randint(0, N, (B,), device=device)
    o, a, r, no, d = (buf[k][idx] for k in ("obs", "act", "rew", "nobs", "done"))
    with autocast:
      alpha = log_alpha.exp().detach()
      with torch.no_grad():
        a2, lp2 = pi(no)
        x2 = torch.cat([no, a2], -1)
        y = r + 0.99 * (1 - d) * (torch.min(t1(x2), t2(x2)).squeeze(-1) - alpha * lp2)
      x = torch.cat([o, a], -1)
      lq = (q1(x).squeeze(-1) - y).pow(2).mean() + (q2(x).squeeze(-1) - y).pow(2).mean()
    opt_q.zero_grad(set_to_none=False)
    lq.backward()
    opt_q.step()
    with autocast:
      an, lp = pi(o)
      xa = torch.cat([o, an], -1)
      la = (alpha * lp - torch.min(q1(xa), q2(xa)).squeeze(-1)).mean()
    opt_a.zero_grad(set_to_none=False)
    la.backward()
    opt_a.step()
    lt = -(log_alpha * (lp.detach() + A / 2.0)).mean()
    opt_t.zero_grad(set_to_none=False)
    lt.backward()
    opt_t.step()
    with torch.no_grad():
      for t, q in ((t1, q1), (t2, q2)):
        for pt, pq in zip(t.parameters(), q.parameters(), strict=True):
          pt.lerp_(pq, 0.005)

  step()  # first calls compile and settle (NVRTC, cuBLAS handles, the allocator)
  kernels_per_step = count_kernels(step, device) if args.count_kernels else None
  run, mode, note = _capture(step, device, args.graph)
  dt = _time(run, device, args)
  flops = update_flops(D, A, H, B)
  return {
    "P": 1,
    "precision": precision,
    "mode": f"baseline {mode}",
    "us_per_update": dt * 1e6,
    "agent_updates_per_s": 1 / dt,
    "tflops": flops / dt / 1e12,
    "replay_capacity_per_agent": N,
    "kernels_per_update": kernels_per_step,
    "finite": bool(torch.isfinite(log_alpha).all()),
    "note": note,
  }


def main(argv: list[str] | None = None) -> list[dict]:
  args = tyro.cli(Args, args=argv)
  name = torch.cuda.get_device_name() if args.device.startswith("cuda") else "cpu"
  rows = []
  shapes = [(G, True) for G in args.groups] if not args.configs else [(1, st) for st in args.stack]
  for P, (G, st), prec, kern in itertools.product(args.pops, shapes, args.precisions, args.kernels):
    try:
      rows.append(bench_one(args, P, prec, kern, G, st))
    except Exception as e:
      note = f"{type(e).__name__}: {e}"[:300]
      rows.append(
        {"P": P * G, "groups": G, "precision": prec, "kernels": kern, "mode": "failed", "note": note}
      )
    r = rows[-1]
    print(
      f"P={r['P']} {prec} {kern} {r.get('mode')} {r.get('agent_updates_per_s', float('nan')):.4g} "
      f"agent-updates/s {r.get('tflops', float('nan')):.3g} TFLOP/s {r.get('note', '')}",
      flush=True,
    )
  if args.baseline:
    for prec in args.precisions:
      try:
        rows.append(bench_baseline(args, prec))
      except Exception as e:
        note = f"{type(e).__name__}: {e}"[:300]
        rows.append({"P": 1, "precision": prec, "mode": "baseline failed", "note": note})
      r = rows[-1]
      us = r.get("us_per_update", float("nan"))
      print(f"baseline {prec} {r.get('mode')} {us:.4g} us/update {r.get('note', '')}", flush=True)
  print(
    f"\n{name}, {datetime.date.today()}, config {args.config}, obs {args.obs_dim}, act {args.act_dim}, "
    f"B {args.batch}: `{' '.join(sys.argv)}`\n"
  )
  print(
    "| P | groups | precision | kernels | mode | launches | µs/update | agent-updates/s | TFLOP/s | replay |"
  )
  print("|---|---|---|---|---|---|---|---|---|---|")
  for r in rows:
    kern = r.get("kernels", "plain")
    if r.get("mode", "").endswith("failed"):
      print(f"| {r['P']} | {r.get('groups', 1)} | {r['precision']} | {kern} | failed | | | | | {r['note']} |")
      continue
    print(
      f"| {r['P']} | {r.get('groups', 1)} | {r['precision']} | {kern} | {r['mode']} | "
      f"{r.get('kernels_per_update') or ''} | "
      f"{r['us_per_update']:.0f} | {r['agent_updates_per_s']:.4g} | {r['tflops']:.3g} | "
      f"{r['replay_capacity_per_agent']} |"
    )
  if args.out:
    with open(args.out, "w") as f:
      meta = {"device": name, "date": str(datetime.date.today()), "argv": sys.argv}
      json.dump({**meta, "rows": rows}, f, indent=1)
  return rows


if __name__ == "__main__":
  main()

"""Which network variants' SAC updates `torch.compile` takes on this machine, and why one fails.

    python -m tools.dev.compile_probe --device cuda

For each config (one per network builder: plain, LayerNorm, spectral norm, CReLU, SAM), the
update goes through `sac.compiled_update`, as the loop's `compile_update` runs it, once on a fixed
batch, and is compared with the eager update from the same state (relative error of the
parameters after the step). A compile that falls back to eager prints the reason with the place
it was raised. With `--ln-forms`, the LayerNorm configs are also tried with
the norm written as explicit mean and variance ops, to tell a problem of `F.layer_norm`'s lowering
from one elsewhere.
"""

from __future__ import annotations

import copy
import dataclasses
import time
import traceback

import torch
import tyro

from bitterwarp.trainer import config, nets, sac


@dataclasses.dataclass(frozen=True)
class Args:
  configs: tuple[str, ...] = (
    "none+ln+none",
    "none+sn+none",
    "none+none+crelu",
    "none+none+sam",
  )
  """Configs to compile (one learner group each)."""
  seeds: tuple[int, ...] = (0, 1, 2, 3, 4)
  """Agents per group."""
  obs_dim: int = 15
  act_dim: int = 4
  ln_forms: bool = False
  """Also try LayerNorm as explicit mean/variance ops."""
  device: str = "cuda"


def _manual_layer_norm(i, width, eps):
  gk, ck = f"g{i}", f"c{i}"

  def f(p, h):
    mu = h.mean(dim=-1, keepdim=True)
    d = h - mu
    var = (d * d).mean(dim=-1, keepdim=True)
    return d * torch.rsqrt(var + eps) * p[gk] + p[ck]

  return f


def _batch(P, B, D, A, device):
  g = torch.Generator().manual_seed(0)
  return {
    "obs": torch.randn(P, B, D, generator=g).to(device),
    "action": (torch.rand(P, B, A, generator=g) * 2 - 1).to(device),
    "reward": torch.randn(P, B, generator=g).to(device),
    "next_obs": torch.randn(P, B, D, generator=g).to(device),
    "terminated": (torch.rand(P, B, generator=g) < 0.1).float().to(device),
  }


def _flat(st):
  return torch.cat([t.detach().reshape(-1) for t in (*st.actor.values(), *st.critic.values())])


def probe(name: str, args: Args, form: str) -> str:
  cfg = config.parse(name)
  learner = sac.Learner(cfg, args.obs_dim, args.act_dim, args.device)
  st = learner.init_state(list(args.seeds))
  batch = _batch(len(args.seeds), cfg.sac.batch_size, args.obs_dim, args.act_dim, args.device)
  st_e = copy.deepcopy(st)
  learner.update(st_e, batch)
  up = sac.compiled_update(learner)  # the loop's own path (its inductor settings, its fallback)
  t0 = time.perf_counter()
  try:
    up(st, batch)
  except Exception:  # noqa: BLE001 (a failure after the compile: reported in full)
    tb = traceback.format_exc().strip().splitlines()
    return "FAILED after compiling\n    " + "\n    ".join(tb[-25:])
  if up.error:
    return f"fell back to eager: {up.error}"
  a, b = _flat(st), _flat(st_e)
  rel = float((a - b).norm() / b.norm())
  return (
    f"compiled in {time.perf_counter() - t0:.0f} s; relative difference to eager after one update {rel:.2e}"
  )


def main(argv=None) -> int:
  args = tyro.cli(Args, args=argv)
  torch.backends.cuda.matmul.allow_tf32 = False
  print(f"torch {torch.__version__} on {args.device}")
  forms = {"F.layer_norm": nets._layer_norm}
  if args.ln_forms:
    forms["mean/var ops"] = _manual_layer_norm
  for name in args.configs:
    for form, ln in forms.items():
      if form != "F.layer_norm" and "+ln+" not in name:
        continue
      nets._layer_norm = ln
      try:
        torch._dynamo.reset()
        print(f"{name} [{form}]: {probe(name, args, form)}", flush=True)
      finally:
        nets._layer_norm = forms["F.layer_norm"]
  return 0


if __name__ == "__main__":
  raise SystemExit(main())

"""Per-agent optimizers over population-stacked tensors: Adam(W), and the gradient step (plain or SAM).

torch's Adam keeps one step count per tensor; a stacked tensor holds many agents, and a reset of
some agents must restart their moments and bias correction alone. `Adam` therefore keeps its
moments per element and its bias-correction products per agent ([P]); a tensor of shape
[P * members, ...] broadcasts the agent's scalars over its members.

Order where the optimizer hooks meet (fixed here, tested in tests/test_regularizers.py):
  1. gradient at w (the loss's own gradient; its per-agent norm is the logged gradient norm);
  2. SAM only: ascend to w + rho * g / ||g|| (per agent), take the gradient there, restore w;
  3. decoupled weight decay at the restored w: p <- p * (1 - lr * lambda) (torch AdamW's order);
  4. the Adam step with the gradient of 1 (plain) or 2 (SAM).

Bias correction uses running products beta^t (one multiply per step, identical on every device
and for every P) rather than pow.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import torch

from bitterwarp.trainer.nets import per_agent_norm


@dataclasses.dataclass
class AdamState:
  """Adam's state for one parameter dict.

  Attributes:
    m: first moments, like the parameters.
    v: second moments, like the parameters.
    b1pow: beta1^t per agent [P] (1 at t = 0).
    b2pow: beta2^t per agent [P].
    steps: steps taken per agent [P] (int64; for logging and checkpoints).
  """

  m: dict[str, torch.Tensor]
  v: dict[str, torch.Tensor]
  b1pow: torch.Tensor
  b2pow: torch.Tensor
  steps: torch.Tensor


def per_member(x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
  """Agent scalars x [P] broadcast to a stacked tensor t [P * members, ...]."""
  k = t.shape[0] // x.shape[0]
  x = x.repeat_interleave(k) if k > 1 else x
  return x.view(-1, *([1] * (t.dim() - 1)))


def _members(x: torch.Tensor, ts: list[torch.Tensor]) -> list[torch.Tensor]:
  """`per_member(x, t)` for every t, with one repeat per member count."""
  rep: dict[int, torch.Tensor] = {}
  out = []
  for t in ts:
    k = t.shape[0] // x.shape[0]
    if k not in rep:
      rep[k] = x.repeat_interleave(k) if k > 1 else x
    out.append(rep[k].view(-1, *([1] * (t.dim() - 1))))
  return out


class Adam:
  """Adam with optional decoupled weight decay, per agent, in place.

  Args:
    lr: learning rate.
    betas: (beta1, beta2).
    eps: epsilon (added to sqrt(v_hat), as torch does).
    weight_decay: decoupled decay lambda (0: none; the decay op is then not built at all), or one
      lambda per agent (a stacked group of configs with and without WD): p <- p * (1 - lr lambda_p),
      a factor of exactly 1 where lambda_p = 0.
    multi_tensor: step with torch's multi-tensor `_foreach` ops (False: one tensor at a time, the
      same arithmetic with more launches; `tools.bench_learner --kernels legacy` times it).
  """

  def __init__(
    self,
    lr: float,
    betas=(0.9, 0.999),
    eps: float = 1e-8,
    weight_decay: float | Sequence[float] = 0.0,
    multi_tensor: bool = True,
  ):
    self.lr, self.b1, self.b2, self.eps = lr, betas[0], betas[1], eps
    self.multi_tensor = multi_tensor
    per_agent = [float(w) for w in weight_decay] if isinstance(weight_decay, Sequence) else None
    if per_agent is not None and len(set(per_agent)) == 1:
      weight_decay, per_agent = per_agent[0], None
    self.weight_decay = weight_decay
    self._factors = {}  # per-agent decay factors [P], one copy per device (made in `init`)
    self._per_agent = None
    if per_agent is not None:
      self._per_agent = [1.0 - lr * w for w in per_agent]
      self._decay = lambda ps: torch._foreach_mul_(ps, _members(self._factors[ps[0].device], ps))
    else:
      factor = 1.0 - lr * weight_decay
      self._decay = (lambda ps: torch._foreach_mul_(ps, factor)) if weight_decay else (lambda ps: None)

  def init(self, params: dict[str, torch.Tensor], P: int) -> AdamState:
    dev = next(iter(params.values())).device
    if self._per_agent is not None:
      if len(self._per_agent) != P:
        raise ValueError(f"{len(self._per_agent)} per-agent weight decays for {P} agents")
      self._factors.setdefault(dev, torch.tensor(self._per_agent, dtype=torch.float32, device=dev))
    return AdamState(
      m={k: torch.zeros_like(p) for k, p in params.items()},
      v={k: torch.zeros_like(p) for k, p in params.items()},
      b1pow=torch.ones(P, device=dev),
      b2pow=torch.ones(P, device=dev),
      steps=torch.zeros(P, dtype=torch.int64, device=dev),
    )

  @torch.no_grad()
  def step(self, params: dict[str, torch.Tensor], grads: dict[str, torch.Tensor], st: AdamState) -> None:
    st.b1pow.mul_(self.b1)
    st.b2pow.mul_(self.b2)
    st.steps.add_(1)
    step_size = self.lr / (1.0 - st.b1pow)  # [P]
    bc2_sqrt = torch.sqrt(1.0 - st.b2pow)  # [P]
    if not self.multi_tensor:
      for k, p in params.items():
        g, m, v = grads[k], st.m[k], st.v[k]
        m.lerp_(g, 1.0 - self.b1)
        v.mul_(self.b2).addcmul_(g, g, value=1.0 - self.b2)
        self._decay([p])
        denom = (v.sqrt() / per_member(bc2_sqrt, p)).add_(self.eps)
        p.sub_(per_member(step_size, p) * m / denom)
      return
    keys = list(params)
    ps, gs = [params[k] for k in keys], [grads[k] for k in keys]
    ms, vs = [st.m[k] for k in keys], [st.v[k] for k in keys]
    # The same ops, in the same order, as one tensor at a time (bit-identical), but as torch's
    # multi-tensor `_foreach` kernels: on CUDA one launch per op for all same-shape-paired lists.
    torch._foreach_lerp_(ms, gs, 1.0 - self.b1)
    torch._foreach_mul_(vs, self.b2)
    torch._foreach_addcmul_(vs, gs, gs, value=1.0 - self.b2)
    self._decay(ps)
    denom = torch._foreach_sqrt(vs)
    torch._foreach_div_(denom, _members(bc2_sqrt, ps))
    torch._foreach_add_(denom, self.eps)
    upd = torch._foreach_mul(ms, _members(step_size, ps))
    torch._foreach_div_(upd, denom)
    torch._foreach_sub_(ps, upd)

  @torch.no_grad()
  def reset(self, st: AdamState, mask: torch.Tensor) -> None:
    """Clears moments and step counts of the agents where mask [P] is true."""
    for d in (st.m, st.v):
      for t in d.values():
        t.masked_fill_(per_member(mask, t), 0.0)
    st.b1pow.masked_fill_(mask, 1.0)
    st.b2pow.masked_fill_(mask, 1.0)
    st.steps.masked_fill_(mask, 0)

  @torch.no_grad()
  def zero_moments(self, st: AdamState, masks: dict[str, torch.Tensor]) -> None:
    """Zeroes the moments where masks[name] (broadcastable to the parameter) is true."""
    for k, mk in masks.items():
      st.m[k].masked_fill_(mk, 0.0)
      st.v[k].masked_fill_(mk, 0.0)


def _grads(loss_fn, params: dict[str, torch.Tensor]):
  loss, aux = loss_fn(params)
  g = torch.autograd.grad(loss.sum(), list(params.values()))
  return loss, aux, dict(zip(params.keys(), g, strict=True))


class GradStep:
  """The plain gradient: returns (loss [P], aux, grads, grad norm [P]) of loss_fn at params.

  loss_fn(params) -> (per-agent loss [P], aux). The per-agent losses are summed, so each agent's
  gradient is that of its own loss, whatever P.
  """

  def __call__(self, loss_fn, params, P: int):
    loss, aux, g = _grads(loss_fn, params)
    return loss, aux, g, per_agent_norm(g.values(), P)


class SamStep:
  """SAM (Foret et al. 2021): the gradient at w + rho * g / ||g||, per agent; w is restored.

  Args:
    rho: neighbourhood radius.
  """

  def __init__(self, rho: float):
    self.rho = rho

  def __call__(self, loss_fn, params, P: int):
    loss, aux, g = _grads(loss_fn, params)
    norm = per_agent_norm(g.values(), P)
    scale = self.rho / (norm + 1e-12)  # [P]
    saved = {k: p.detach().clone() for k, p in params.items()}
    with torch.no_grad():
      for k, p in params.items():
        p.add_(g[k] * per_member(scale, p))
    _, _, g_sam = _grads(loss_fn, params)
    with torch.no_grad():
      for k, p in params.items():
        p.copy_(saved[k])  # exact restore; (w + e) - e can differ from w in the last bit
    return loss, aux, g_sam, norm

"""Population-stacked MLPs: M = P x members networks of one architecture, batched with `baddbmm`.

Parameters are plain tensors in a dict, stacked along a leading member axis M: agent p's k-th
network (k < members; the critic pair has members = 2) sits at index p * members + k, so an
agent's slice is contiguous and `t.view(P, -1)` groups everything of one agent.

  w{i}: [M, fan_in, fan_out]   b{i}: [M, 1, fan_out]   (linear i; x @ w + b)
  g{i}, c{i}: [M, 1, width]    (LayerNorm gain and bias of hidden layer i, when present)

Buffers (not trained): sn_u [M, fan_out], sn_v [M, fan_in] for the spectral-normalized linear.

The builder resolves every architectural choice once, into a list of per-layer functions:
hidden layer = linear -> LayerNorm (optional) -> ReLU or CReLU. CReLU doubles the activations,
so the next layer's fan-in doubles (the pre-activation widths stay as given). Spectral
normalization wraps the last hidden linear: W / sigma(W), sigma from one power-iteration vector
pair per network, advanced by `sn_step` (once per update, outside the loss, as torch's
`spectral_norm` does before its forward); gradients flow through sigma = v^T W u.

Initialization is torch.nn.Linear's default, U(-1/sqrt(fan_in), 1/sqrt(fan_in)) for weights and
biases, drawn from the agent's counter-based stream (`prng.Stream.INIT`, counter = the agent's
reset count), so an agent's initial weights do not depend on P.

Why baddbmm and not torch.func (measured once: CPU, torch 2.13, 1 thread, a shared 2-core
machine, 2026-12-13): forward + backward of a 17-256-256-1 ReLU MLP, batch 64 per agent, mean of 30:

  P = 1: stacked `baddbmm` 1.6 ms, `torch.func.stack_module_state` + `vmap(functional_call)` 2.4 ms
  P = 8: 5.8 ms vs 7.2 ms;  P = 32: 22 ms vs 29 ms.

`baddbmm` is faster, and it keeps explicit per-agent tensors, which the own Adam, SAM's per-agent
norm, resets and ReDo need; vmap would hide them. We keep stacked tensors.
"""

from __future__ import annotations

import dataclasses
import math

import torch
import torch.nn.functional as F

from bitterwarp.trainer import prng


@dataclasses.dataclass(frozen=True)
class MLPSpec:
  """Architecture of one stacked MLP family.

  Attributes:
    in_dim: input features.
    hidden: pre-activation widths of the hidden layers.
    out_dim: outputs.
    members: networks per agent (1 for the actor, 2 for the critic pair).
    net_id: distinguishes the random streams of different networks of one agent.
    layer_norm: LayerNorm after every hidden linear.
    crelu: concatenated ReLU instead of ReLU.
    spectral_norm: spectral normalization of the last hidden linear.
    ln_eps: LayerNorm epsilon.
  """

  in_dim: int
  hidden: tuple[int, ...]
  out_dim: int
  members: int = 1
  net_id: int = 0
  layer_norm: bool = False
  crelu: bool = False
  spectral_norm: bool = False
  ln_eps: float = 1e-5

  @property
  def n_linear(self) -> int:
    return len(self.hidden) + 1

  def fan_in(self, i: int) -> int:
    """Input width of linear i (doubled after a CReLU layer)."""
    if i == 0:
      return self.in_dim
    return self.hidden[i - 1] * (2 if self.crelu else 1)

  def fan_out(self, i: int) -> int:
    return self.hidden[i] if i < len(self.hidden) else self.out_dim


def _linear(x, w, b):
  return torch.baddbmm(b, x, w)


class StackedMLP:
  """One architecture, any population: init, forward, spectral-norm step, feature collection."""

  def __init__(self, spec: MLPSpec):
    self.spec = spec
    n_hidden = len(spec.hidden)
    self.sn_layer = n_hidden - 1 if spec.spectral_norm else None
    act = _crelu if spec.crelu else F.relu
    eps = spec.ln_eps

    # Resolve the per-layer pipeline once: no architectural flag is read in the forward.
    self._layers = []
    for i in range(n_hidden):
      lin = _sn_linear(i) if i == self.sn_layer else _plain_linear(i)
      if spec.layer_norm:
        self._layers.append(_compose(lin, _layer_norm(i, spec.hidden[i], eps), act))
      else:
        self._layers.append(_compose(lin, None, act))
    self._out = _plain_linear(n_hidden)
    self.sn_step = self._sn_step if spec.spectral_norm else _no_sn_step

  # -- parameters ---------------------------------------------------------------------------

  def shapes(self) -> dict[str, tuple[int, ...]]:
    """Per-network shapes (without the member axis)."""
    s = self.spec
    out = {}
    for i in range(s.n_linear):
      out[f"w{i}"] = (s.fan_in(i), s.fan_out(i))
      out[f"b{i}"] = (1, s.fan_out(i))
      if s.layer_norm and i < len(s.hidden):
        out[f"g{i}"] = (1, s.hidden[i])
        out[f"c{i}"] = (1, s.hidden[i])
    return out

  def init(self, seeds: torch.Tensor, counter: torch.Tensor | int) -> dict[str, torch.Tensor]:
    """Fresh parameters [P * members, ...] from each agent's stream (keyed by seed and counter)."""
    s = self.spec
    P, k = seeds.shape[0], s.members
    params = {}
    for j, (name, shape) in enumerate(self.shapes().items()):
      if name[0] in "wb":
        bound = 1.0 / math.sqrt(s.fan_in(int(name[1:])))
        stream = (int(prng.Stream.INIT) << 16) | (s.net_id << 8) | j
        u = prng.uniform(seeds, stream, counter, (k, *shape))
        params[name] = ((2.0 * u - 1.0) * bound).reshape(P * k, *shape)
      else:
        fill = 1.0 if name[0] == "g" else 0.0
        params[name] = torch.full((P * k, *shape), fill, device=seeds.device)
    return params

  def init_buffers(self, seeds: torch.Tensor, counter: torch.Tensor | int) -> dict[str, torch.Tensor]:
    """Spectral norm's power-iteration vectors (empty without spectral norm)."""
    if self.sn_layer is None:
      return {}
    s, i = self.spec, self.sn_layer
    P, k = seeds.shape[0], s.members
    stream = (int(prng.Stream.SN_INIT) << 16) | (s.net_id << 8)
    u = prng.normal(seeds, stream, counter, (k, s.fan_out(i))).reshape(P * k, -1)
    v = prng.normal(seeds, stream + 1, counter, (k, s.fan_in(i))).reshape(P * k, -1)
    return {"sn_u": F.normalize(u, dim=-1), "sn_v": F.normalize(v, dim=-1)}

  # -- forward ------------------------------------------------------------------------------

  def forward(self, params, buffers, x: torch.Tensor, collect: bool = False):
    """x [M, B, in_dim] -> [M, B, out_dim]; with collect, also the hidden activations.

    Args:
      params: the parameter dict.
      buffers: the buffer dict (spectral norm's vectors; may be empty).
      x: inputs, one batch per network.
      collect: also return the post-activation features of every hidden layer ([M, B, width],
        width doubled under CReLU).
    """
    feats = []
    h = x
    for layer in self._layers:
      h = layer(params, buffers, h)
      feats.append(h)
    out = self._out(params, buffers, h)
    return (out, feats) if collect else out

  @torch.no_grad()
  def _sn_step(self, params, buffers) -> None:
    """One power iteration per network, in place on the buffers (W is [M, in, out])."""
    w = params[f"w{self.sn_layer}"]
    v = F.normalize(torch.bmm(w, buffers["sn_u"].unsqueeze(-1)).squeeze(-1), dim=-1)
    u = F.normalize(torch.bmm(v.unsqueeze(1), w).squeeze(1), dim=-1)
    buffers["sn_v"].copy_(v)
    buffers["sn_u"].copy_(u)

  def sigma(self, params, buffers) -> torch.Tensor:
    """Spectral norm estimates v^T W u of the normalized layer, [M]."""
    w = params[f"w{self.sn_layer}"]
    return torch.bmm(torch.bmm(buffers["sn_v"].unsqueeze(1), w), buffers["sn_u"].unsqueeze(-1)).view(-1)


def _no_sn_step(params, buffers) -> None:
  return None


def _crelu(h):
  return torch.cat([F.relu(h), F.relu(-h)], dim=-1)


def _plain_linear(i):
  wk, bk = f"w{i}", f"b{i}"
  return lambda p, buf, x: _linear(x, p[wk], p[bk])


def _sn_linear(i):
  wk, bk = f"w{i}", f"b{i}"

  def f(p, buf, x):
    w = p[wk]
    sigma = torch.bmm(torch.bmm(buf["sn_v"].unsqueeze(1), w), buf["sn_u"].unsqueeze(-1))  # [M, 1, 1]
    return _linear(x, w / sigma, p[bk])

  return f


def _layer_norm(i, width, eps):
  gk, ck = f"g{i}", f"c{i}"
  return lambda p, h: F.layer_norm(h, (width,), eps=eps) * p[gk] + p[ck]


def _compose(lin, norm, act):
  if norm is None:
    return lambda p, buf, x: act(lin(p, buf, x))
  return lambda p, buf, x: act(norm(p, lin(p, buf, x)))


def expand_members(x: torch.Tensor, members: int) -> torch.Tensor:
  """[P, B, D] -> [P * members, B, D], each agent's batch repeated for its networks."""
  if members == 1:
    return x
  P = x.shape[0]
  return x.unsqueeze(1).expand(P, members, *x.shape[1:]).reshape(P * members, *x.shape[1:])


def per_agent_norm(tensors, P: int) -> torch.Tensor:
  """Euclidean norm over all tensors together, per agent: [P]. Tensors lead with P * members.

  One concatenation and one row reduction (on CUDA, two launches for any number of tensors).
  """
  flat = torch.cat([t.reshape(P, -1) for t in tensors], dim=1)
  return torch.linalg.vector_norm(flat, dim=1)

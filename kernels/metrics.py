"""Per-agent metric reductions over population-stacked tensors, as Warp kernels.

Every learner tensor leads with the population dimension P (agent-major). The wrappers below take
torch tensors, view them in place with `wp.from_torch` (no copy for contiguous float32 tensors;
other dtypes are cast to float32 first), launch on the tensor's device (on CUDA, on torch's
current stream, so no extra synchronization is needed) and return torch tensors on that device.

Reductions are deterministic: no atomics; partial sums are combined in a fixed order.

Definitions:
  - Dormant neurons (Sokar et al., 2023, "The Dormant Neuron Phenomenon in Deep Reinforcement
    Learning", Def. 3.1): neuron i of a layer with H neurons has score
    s_i = E_b|h_i(x_b)| / ((1/H) sum_j E_b|h_j(x_b)|), and is tau-dormant when s_i <= tau.
    `DORMANT_TAU` = 0.025 is the threshold the training loop logs, Sokar et al.'s default
    setting (their ReDo hyperparameter table: tau = 0.025 by default, 0.1 for high replay
    ratios). Pass `tau` to use another value. This is the metric's threshold, not ReDo's
    recycling threshold (`trainer.config.RedoConfig.tau`, 0 for SAC).
  - Feature rank (Kumar et al., 2021, "Implicit Under-Parameterization Inhibits Data-Efficient
    Deep RL"): srank_delta = min{k : sum_{i<=k} sigma_i >= (1 - delta) sum_i sigma_i}, delta = 0.01.
  - TD error mean: the study's overfitting metric is validation TD error / training TD error. We
    take mean squared TD error by default (the critic's own loss, so the ratio compares the loss on
    held-out and on trained-on data); `squared=False` gives mean |td|.
"""

from __future__ import annotations

import functools
from collections.abc import Iterable

import torch
import warp as wp

# The dormant-neuron metric's threshold: Sokar et al. (2023), default setting; the one definition
# of the logged value (see the module docstring).
DORMANT_TAU = 0.025
# Kumar et al. (2021).
SRANK_DELTA = 0.01
# Keeps the dormant score finite for a layer whose activations are all zero (then every neuron is
# dormant); the same guard as Sokar et al.'s reference code.
_SCORE_EPS = 1e-9
# Inside kernels, loop-carried variables are declared as `float(0.0)` / `int(0)`: Warp treats a
# bare literal as a constant that a dynamic loop may not mutate (hence the `noqa: UP018`).

# Threads per agent for the strided partial sums of the norm and TD reductions.
_NCHUNK_MAX = 256


# ---------------------------------------------------------------------------------------------
# Kernels
# ---------------------------------------------------------------------------------------------


@wp.kernel(enable_backward=False)
def _neuron_activity(
  # Data in:
  act_in: wp.array3d[float],
  # Data out:
  score_out: wp.array2d[float],
):
  """Mean |activation| over the batch per neuron.

  act_in: activations (P, B, H); score_out: (P, H). Neighbouring threads read neighbouring
  neurons, so the loads coalesce.
  """
  agentid, neuronid = wp.tid()
  nbatch = act_in.shape[1]
  s = float(0.0)  # noqa: UP018
  for b in range(nbatch):
    s += wp.abs(act_in[agentid, b, neuronid])
  score_out[agentid, neuronid] = s / float(nbatch)


@wp.kernel(enable_backward=False)
def _dormant(
  # Data in:
  tau: float,
  score_in: wp.array2d[float],
  # Data out:
  mask_out: wp.array2d[bool],
  count_out: wp.array[int],
):
  """Normalizes each agent's neuron scores by the layer mean and thresholds them at tau.

  score_in: mean |activation| (P, H); mask_out: dormant neurons (P, H); count_out: their number (P,).
  """
  agentid = wp.tid()
  nneuron = score_in.shape[1]
  total = float(0.0)  # noqa: UP018
  for i in range(nneuron):
    total += score_in[agentid, i]
  denom = total / float(nneuron) + wp.static(_SCORE_EPS)
  n = int(0)  # noqa: UP018
  for i in range(nneuron):
    d = score_in[agentid, i] / denom <= tau
    mask_out[agentid, i] = d
    if d:
      n += 1
  count_out[agentid] = n


@functools.cache
def _row_partial_kernel(op: str):
  """Strided partial sums of op(x) per agent row: x (P, M) -> partial (P, nchunk).

  Thread (p, c) sums elements c, c + nchunk, c + 2 nchunk, ... of row p, so a warp's loads are
  contiguous. op: "sq" (x^2) or "abs" (|x|).
  """
  if op not in ("sq", "abs"):
    raise ValueError(f"unknown op {op!r}")

  @wp.kernel(module="unique", enable_backward=False)
  def row_partial(
    # Data in:
    x_in: wp.array2d[float],
    # Data out:
    partial_out: wp.array2d[float],
  ):
    agentid, chunkid = wp.tid()
    nchunk = partial_out.shape[1]
    s = float(0.0)  # noqa: UP018
    for i in range(chunkid, x_in.shape[1], nchunk):
      v = x_in[agentid, i]
      if wp.static(op == "sq"):
        s += v * v
      else:
        s += wp.abs(v)
    partial_out[agentid, chunkid] = s

  return row_partial


@wp.kernel(enable_backward=False)
def _accumulate_rows(
  # Data in:
  partial_in: wp.array2d[float],
  # Data out:
  sum_out: wp.array[float],
):
  """sum_out[p] += sum of partial_in[p, :], in index order (deterministic)."""
  agentid = wp.tid()
  s = float(0.0)  # noqa: UP018
  for c in range(partial_in.shape[1]):
    s += partial_in[agentid, c]
  sum_out[agentid] = sum_out[agentid] + s


@wp.kernel(enable_backward=False)
def _finish(
  # Data in:
  scale: float,
  take_sqrt: bool,
  # Data out:
  x_out: wp.array[float],
):
  """x_out[p] = sqrt(x_out[p] * scale) if take_sqrt else x_out[p] * scale."""
  agentid = wp.tid()
  v = x_out[agentid] * scale
  if take_sqrt:
    v = wp.sqrt(v)
  x_out[agentid] = v


@wp.kernel(enable_backward=False)
def _srank(
  # Data in:
  delta: float,
  sv_in: wp.array2d[float],
  # Data out:
  rank_out: wp.array[int],
):
  """Smallest k whose leading singular values hold a (1 - delta) share of the total.

  sv_in: singular values (P, K), each row sorted descending; rank_out: (P,), 0 for an all-zero row.
  """
  agentid = wp.tid()
  nsv = sv_in.shape[1]
  total = float(0.0)  # noqa: UP018
  for k in range(nsv):
    total += sv_in[agentid, k]
  rank = int(0)  # noqa: UP018
  if total > 0.0:
    threshold = (1.0 - delta) * total
    # The same sequential sum as `total`, so the last partial sum equals it and the loop always
    # stops (threshold <= total).
    c = float(0.0)  # noqa: UP018
    rank = nsv
    for k in range(nsv):
      c += sv_in[agentid, k]
      if c >= threshold:
        rank = k + 1
        break
  rank_out[agentid] = rank


# ---------------------------------------------------------------------------------------------
# Torch wrappers
# ---------------------------------------------------------------------------------------------


def _f32(t: torch.Tensor) -> torch.Tensor:
  """A detached, contiguous float32 tensor (the same memory when `t` already is one)."""
  return t.detach().to(torch.float32).contiguous()


def _launch(kernel, dim, inputs, outputs, like: torch.Tensor) -> None:
  wp.init()  # a no-op once initialized
  device = wp.device_from_torch(like.device)
  stream = wp.stream_from_torch(like.device) if device.is_cuda else None
  wp.launch(kernel, dim=dim, inputs=inputs, outputs=outputs, device=device, stream=stream)


def _view(t: torch.Tensor) -> wp.array:
  wp.init()
  return wp.from_torch(t, requires_grad=False)


def dormant_neurons(activations: torch.Tensor, tau: float = DORMANT_TAU) -> tuple[torch.Tensor, torch.Tensor]:
  """Dormant-neuron ratio and masks of one layer per agent (Sokar et al., 2023).

  Args:
    activations: post-nonlinearity activations of one hidden layer (P, B, H) over a batch of B
      inputs (for CReLU, the concatenated 2H outputs).
    tau: dormancy threshold on the normalized score; default `DORMANT_TAU` = 0.025 (Sokar et al.).

  Returns:
    ratio: fraction of dormant neurons per agent (P,) float32.
    mask: dormant neurons (P, H) bool, the units ReDo re-initializes.
  """
  if activations.ndim != 3:
    raise ValueError(f"activations must be (P, B, H), got shape {tuple(activations.shape)}")
  npop, nbatch, nneuron = activations.shape
  if nbatch == 0 or nneuron == 0:
    raise ValueError(f"activations need B >= 1 and H >= 1, got shape {tuple(activations.shape)}")
  act = _f32(activations)
  score = torch.empty((npop, nneuron), dtype=torch.float32, device=act.device)
  mask = torch.empty((npop, nneuron), dtype=torch.bool, device=act.device)
  count = torch.empty(npop, dtype=torch.int32, device=act.device)
  if npop == 0:
    return count.float(), mask
  _launch(_neuron_activity, (npop, nneuron), [_view(act)], [_view(score)], act)
  _launch(_dormant, npop, [float(tau), _view(score)], [_view(mask), _view(count)], act)
  return count.to(torch.float32) / nneuron, mask


def dormant_ratio(layers: Iterable[torch.Tensor], tau: float = DORMANT_TAU) -> tuple[torch.Tensor, list]:
  """Dormant fraction over several hidden layers: all dormant neurons / all neurons, per agent.

  Args:
    layers: activations of each hidden layer, each (P, B, H_l).
    tau: dormancy threshold (see `dormant_neurons`).

  Returns:
    ratio (P,) float32 and the list of per-layer masks (P, H_l).
  """
  masks = [dormant_neurons(a, tau)[1] for a in layers]
  if not masks:
    raise ValueError("dormant_ratio needs at least one layer")
  dormant = sum(m.sum(dim=1, dtype=torch.int64) for m in masks)
  total = sum(m.shape[1] for m in masks)
  return dormant.to(torch.float32) / total, masks


def _row_reduce(tensors: list[torch.Tensor], op: str, out: torch.Tensor) -> None:
  """out[p] += sum over tensors and elements of op(x[p, ...])."""
  kernel = _row_partial_kernel(op)
  npop = out.shape[0]
  for t in tensors:
    x = _f32(t).reshape(npop, -1)
    if x.shape[1] == 0:
      continue
    nchunk = min(_NCHUNK_MAX, x.shape[1])
    partial = torch.empty((npop, nchunk), dtype=torch.float32, device=x.device)
    _launch(kernel, (npop, nchunk), [_view(x)], [_view(partial)], x)
    _launch(_accumulate_rows, npop, [_view(partial)], [_view(out)], x)


def l2_norm(tensors: Iterable[torch.Tensor | None]) -> torch.Tensor:
  """Global L2 norm per agent over a list of stacked tensors (parameters or their gradients).

  Args:
    tensors: tensors (P, ...) with a common leading P; None entries (parameters without a
      gradient) are skipped.

  Returns:
    sqrt(sum over tensors and elements of x^2) per agent (P,) float32.
  """
  ts = [t for t in tensors if t is not None]
  if not ts:
    raise ValueError("l2_norm needs at least one tensor")
  npop, device = ts[0].shape[0], ts[0].device
  for t in ts:
    if t.ndim == 0 or t.shape[0] != npop or t.device != device:
      raise ValueError(
        f"every tensor must be (P={npop}, ...) on {device}, got {tuple(t.shape)} on {t.device}"
      )
  out = torch.zeros(npop, dtype=torch.float32, device=device)
  if npop == 0:
    return out
  _row_reduce(ts, "sq", out)
  _launch(_finish, npop, [1.0, True], [_view(out)], out)
  return out


def td_error_mean(td: torch.Tensor, squared: bool = True) -> torch.Tensor:
  """Mean TD error per agent.

  Args:
    td: TD errors Q(s, a) - target (P, B) (for two critics, flatten them into B).
    squared: mean of td^2 (default; the critic loss, used for the study's overfitting ratio
      validation TD / training TD); False gives mean |td|.

  Returns:
    (P,) float32.
  """
  if td.ndim != 2 or td.shape[1] == 0:
    raise ValueError(f"td must be (P, B) with B >= 1, got shape {tuple(td.shape)}")
  npop, nbatch = td.shape
  out = torch.zeros(npop, dtype=torch.float32, device=td.device)
  if npop == 0:
    return out
  _row_reduce([td], "sq" if squared else "abs", out)
  _launch(_finish, npop, [1.0 / nbatch, False], [_view(out)], out)
  return out


def srank_from_singular_values(sv: torch.Tensor, delta: float = SRANK_DELTA) -> torch.Tensor:
  """srank threshold (Kumar et al., 2021) per agent from sorted singular values.

  Args:
    sv: singular values (P, K), each row sorted descending (as `torch.linalg.svdvals` gives them).
    delta: the share of the spectrum that may be dropped; default 0.01 (Kumar et al.).

  Returns:
    (P,) int32: the smallest k with sum_{i<=k} sv_i >= (1 - delta) * sum_i sv_i (0 for all-zero rows).
  """
  if sv.ndim != 2 or sv.shape[1] == 0:
    raise ValueError(f"sv must be (P, K) with K >= 1, got shape {tuple(sv.shape)}")
  s = _f32(sv)
  out = torch.empty(s.shape[0], dtype=torch.int32, device=s.device)
  if s.shape[0]:
    _launch(_srank, s.shape[0], [float(delta), _view(s)], [_view(out)], s)
  return out


def srank(features: torch.Tensor, delta: float = SRANK_DELTA) -> torch.Tensor:
  """srank of each agent's feature matrix (P, B, H): `torch.linalg.svdvals`, then the kernel."""
  if features.ndim != 3:
    raise ValueError(f"features must be (P, B, H), got shape {tuple(features.shape)}")
  return srank_from_singular_values(torch.linalg.svdvals(features.detach().float()), delta)

"""mujoco_warp's noslip pass with the mass-matrix Cholesky factor computed by one thread block per world.

mujoco_warp's `solver.noslip` starts with `_noslip_factor_m`: one thread per world densifies the
(nv, nv) inertia matrix and Cholesky-factors it in global memory. With dog's nv = 79 that kernel
alone is most of a control step on the GPU (docs/benchmarks.md). Here the same factor comes from
two parallel launches: every (world, i, j) thread writes one entry of the dense matrix, then one
thread block per world loads it as a tile and factors it with `wp.tile_cholesky` in shared
memory. Everything after the factor is mujoco_warp's own kernels, launched exactly as
`solver.noslip` launches them.

`install()` puts `noslip` in place of mujoco_warp's (`mujoco_warp._src.solver.noslip`, which
`solver.solve` calls after its main iterations when `opt.noslip_iterations > 0`). It is the
default: `bitterwarp.kernels.world` installs it on import (dog's control step 1.5-2.3x faster on
an H200, docs/benchmarks.md); `install(False)` or `installed_as(False)` puts mujoco_warp's back.
The tiled path runs only where it is written for: nv >= `MIN_NV`, no sleeping, not the discrete
integrator; every other call goes to mujoco_warp's own `noslip`. The factor equals mujoco_warp's
to float rounding (the sums run in another order), and so does the whole pass
(tests/test_noslip.py).
"""

from __future__ import annotations

import contextlib
import functools

import warp as wp
from mujoco_warp._src import solver, support, types

# Below this nv the one-thread factor is cheap and the block's shared memory buys little.
MIN_NV = 32

# Threads per world of the tiled factor.
BLOCK_DIM = 128

_MUJOCO_WARP_NOSLIP = solver.noslip


@wp.kernel(enable_backward=False)
def _dense_m(
  # Model:
  M_rownnz: wp.array[int],
  M_rowadr: wp.array[int],
  M_colind: wp.array[int],
  # Data in:
  M_in: wp.array2d[float],
  # Out:
  dense_out: wp.array3d[float],
):
  """dense[worldid] = M of world `worldid`, both triangles (M_colind holds the lower one)."""
  worldid, i, j = wp.tid()
  if j > i:
    return
  val = float(0.0)
  rowadr = M_rowadr[i]
  for k in range(M_rownnz[i]):
    if M_colind[rowadr + k] == j:
      val = M_in[worldid, rowadr + k]
  dense_out[worldid, i, j] = val
  dense_out[worldid, j, i] = val


@functools.cache
def _tile_cholesky(nv: int):
  """The tiled factor for models of `nv` dofs (tile shapes are compile-time constants)."""

  @wp.kernel(module="unique", enable_backward=False)
  def kernel(
    # In:
    dense_in: wp.array3d[float],
    # Out:
    noslip_L_out: wp.array3d[float],
  ):
    """noslip_L[worldid] = the lower Cholesky factor L of M = L L' (upper triangle zero)."""
    worldid = wp.tid()
    a = wp.tile_load(dense_in[worldid], shape=(nv, nv))
    lower = wp.tile_cholesky(a)
    wp.tile_store(noslip_L_out[worldid], lower)

  return kernel


def factor_m(m: types.Model, d: types.Data, noslip_L: wp.array) -> None:
  """Writes the dense lower Cholesky factor of every world's M into noslip_L (nworld, nv, nv)."""
  dense = wp.empty((d.nworld, m.nv, m.nv), dtype=float)
  wp.launch(
    _dense_m, dim=(d.nworld, m.nv, m.nv), inputs=[m.M_rownnz, m.M_rowadr, m.M_colind, d.M], outputs=[dense]
  )
  wp.launch_tiled(
    _tile_cholesky(m.nv), dim=[d.nworld], inputs=[dense], outputs=[noslip_L], block_dim=BLOCK_DIM
  )


def applies(m: types.Model) -> bool:
  """Whether the tiled path serves this model (else mujoco_warp's own noslip runs)."""
  return (
    m.nv >= MIN_NV
    and not (m.opt.enableflags & types.EnableBit.SLEEP)
    and m.opt.integrator != types.IntegratorType.DISCRETE
  )


def noslip(m: types.Model, d: types.Data) -> None:
  """mujoco_warp's `solver.noslip` (same arguments, same outputs) with the tiled factor."""
  if not applies(m):
    return _MUJOCO_WARP_NOSLIP(m, d)
  if d.njmax == 0 or m.nv == 0:
    return

  # From here on: mujoco_warp 4.0's solver.noslip, with sleep = False.
  noslip_L = wp.empty((d.nworld, m.nv, m.nv), dtype=float)
  noslip_Y = wp.empty((d.nworld, d.njmax, m.nv), dtype=float)
  noslip_A = wp.empty((d.nworld, d.njmax), dtype=types.vec5)
  inertia_scale = wp.empty((d.nworld,), dtype=float)
  sleep = False

  wp.launch(
    solver._inertia_scale, dim=d.nworld, inputs=[m.nv, m.M_rownnz, m.M_rowadr, d.M], outputs=[inertia_scale]
  )
  factor_m(m, d, noslip_L)
  wp.launch(
    solver._noslip_minv_jt(m.is_sparse, sleep),
    dim=(d.nworld, d.njmax),
    inputs=[
      m.nv,
      m.M_rowadr,
      m.M_colind,
      d.nefc,
      d.efc.J_rownnz,
      d.efc.J_rowadr,
      d.efc.J_colind,
      d.efc.J,
      d.dof_cdof,
      noslip_L,
    ],
    outputs=[noslip_Y],
  )
  wp.launch(
    solver._noslip_delassus(m.is_sparse),
    dim=(d.nworld, d.njmax),
    inputs=[
      m.nv,
      d.nefc,
      d.contact.dim,
      d.contact.efc_address,
      d.efc.type,
      d.efc.id,
      d.efc.J_rownnz,
      d.efc.J_rowadr,
      d.efc.J_colind,
      d.efc.J,
      noslip_Y,
    ],
    outputs=[noslip_A],
  )
  wp.launch(
    solver._noslip_qacc_init(sleep),
    dim=(d.nworld, m.nv),
    inputs=[d.nefc, d.qacc_smooth, d.efc.force, d.dof_cdof, d.njmax, noslip_Y],
    outputs=[d.qacc],
  )
  wp.launch(
    solver._noslip_solve(m.is_sparse, sleep),
    dim=d.nworld,
    inputs=[
      m.nv,
      m.opt.noslip_tolerance,
      m.opt.noslip_iterations,
      d.nefc,
      d.contact.friction,
      d.contact.dim,
      d.efc.type,
      d.efc.id,
      d.efc.J_rownnz,
      d.efc.J_rowadr,
      d.efc.J_colind,
      d.efc.J,
      d.efc.D,
      d.efc.aref,
      d.efc.frictionloss,
      d.njmax,
      noslip_Y,
      noslip_A,
      inertia_scale,
    ],
    outputs=[d.solver_niter, d.qacc, d.efc.force],
  )
  wp.launch(
    solver._noslip_qacc_qfrc(m.is_sparse, sleep),
    dim=(d.nworld, m.nv),
    inputs=[
      d.nefc,
      d.qacc_smooth,
      d.efc.J_rownnz,
      d.efc.J_rowadr,
      d.efc.J_colind,
      d.efc.J,
      d.efc.force,
      d.dof_cdof,
      d.njmax,
      noslip_Y,
    ],
    outputs=[d.qacc, d.qfrc_constraint],
  )
  wp.launch(
    solver._noslip_state,
    dim=(d.nworld, d.njmax),
    inputs=[
      m.opt.impratio_invsqrt,
      d.nefc,
      d.contact.friction,
      d.contact.dim,
      d.contact.efc_address,
      d.efc.type,
      d.efc.id,
      d.efc.frictionloss,
      d.efc.force,
      d.njmax,
    ],
    outputs=[d.efc.state],
  )
  # efc.Ma = M @ qacc is the right-hand side for the integrators
  support.mul_m(m, d, d.efc.Ma, d.qacc)


def install(enable: bool = True) -> None:
  """Puts the tiled `noslip` in mujoco_warp's solver (enable=False: mujoco_warp's own back).

  Process-wide, and read when a step is captured: install before building the worlds.
  """
  solver.noslip = noslip if enable else _MUJOCO_WARP_NOSLIP


def installed() -> bool:
  return solver.noslip is noslip


@contextlib.contextmanager
def installed_as(tiled: bool):
  """`install(tiled)` for the block, then the pass that was in place before."""
  before = installed()
  install(tiled)
  try:
    yield
  finally:
    install(before)

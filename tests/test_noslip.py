"""The tiled noslip pass (kernels/noslip.py) equals mujoco_warp's own on dog and humanoid states."""

import mujoco_warp as mjw
import numpy as np
import pytest
import torch
import warp as wp
from mujoco_warp._src import solver

from bitterwarp import tasks
from bitterwarp.kernels import World, noslip


def _stepped_world(name: str) -> World:
  w = World(tasks.make(name), 3, seed=2, capture=False)
  g = torch.Generator().manual_seed(0)
  for _ in range(4):
    w.step(torch.rand(3, w.actions.shape[1], generator=g) * 2 - 1)
  return w


@pytest.fixture(params=["dog-run", "humanoid-walk"])
def world(request, monkeypatch):
  w = _stepped_world(request.param)
  if w.m.opt.noslip_iterations == 0:  # humanoid: dm_control runs no noslip; turn it on here
    w.m.opt.noslip_iterations = 4
  monkeypatch.setattr(noslip, "MIN_NV", 1)  # humanoid's nv = 27 is below the default
  return w


def test_tiled_factor_equals_mujoco_warp(world):
  m, d = world.m, world.d
  mjw.forward(m, d)
  ref = wp.empty((d.nworld, m.nv, m.nv), dtype=float)
  wp.launch(
    solver._noslip_factor_m(False),
    dim=d.nworld,
    inputs=[m.nv, m.M_rownnz, m.M_rowadr, m.M_colind, d.nefc, d.M, d.dof_cdof],
    outputs=[ref],
  )
  new = wp.zeros_like(ref)
  noslip.factor_m(m, d, new)
  live = d.nefc.numpy() > 0  # mujoco_warp leaves worlds without constraint rows unfactored
  assert live.any()
  r, n = np.tril(ref.numpy()[live]), new.numpy()[live]
  np.testing.assert_allclose(n, r, rtol=2e-5, atol=2e-5 * np.abs(r).max())
  assert np.all(np.triu(n, 1) == 0)


def test_tiled_noslip_equals_mujoco_warp(world, monkeypatch):
  m, d = world.m, world.d
  assert noslip.applies(m) and m.opt.noslip_iterations > 0
  out = {}
  for tiled in (False, True):
    monkeypatch.setattr(solver, "noslip", noslip.noslip if tiled else noslip._MUJOCO_WARP_NOSLIP)
    mjw.forward(m, d)  # the same state both times: forward does not integrate
    out[tiled] = {k: getattr(d, k).numpy().copy() for k in ("qacc", "qfrc_constraint")}
    out[tiled]["efc_force"] = d.efc.force.numpy().copy()
    out[tiled]["nefc"] = d.nefc.numpy().copy()
  assert out[True]["nefc"].sum() > 0
  np.testing.assert_array_equal(out[True]["nefc"], out[False]["nefc"])
  for k in ("qacc", "qfrc_constraint", "efc_force"):
    ref = out[False][k]
    np.testing.assert_allclose(out[True][k], ref, rtol=1e-3, atol=1e-4 * (1 + np.abs(ref).max()), err_msg=k)


def test_installed_by_default_and_back():
  assert noslip.installed() and solver.noslip is noslip.noslip  # bitterwarp.kernels.world's default
  with noslip.installed_as(False):
    assert solver.noslip is noslip._MUJOCO_WARP_NOSLIP
    with noslip.installed_as(True):
      assert noslip.installed()
    assert not noslip.installed()
  assert noslip.installed()

"""tools.aot_cache: CUDA kernels compiled ahead of time on a machine without a GPU."""

import os

import numpy as np
import pytest
import warp as wp

from bitterwarp.tools import aot_cache


@wp.kernel(module="unique", enable_backward=False)
def _scale(
  # Data in:
  x_in: wp.array(dtype=float),  # (n,)
  # Data out:
  y_out: wp.array(dtype=float),  # (n,)
):
  i = wp.tid()
  y_out[i] = 2.0 * x_in[i]


def test_recorder_keeps_requested_block_sizes_and_restores_launch():
  launch, tiled = wp.launch, wp.launch_tiled
  x = wp.array(np.arange(4, dtype=np.float32), device="cpu")
  y = wp.zeros(4, dtype=float, device="cpu")
  with aot_cache.LaunchRecorder(wp) as rec:
    wp.launch(_scale, dim=4, inputs=[x], outputs=[y], device="cpu", block_dim=64)
    wp.launch(_scale, dim=4, inputs=[x], outputs=[y], device="cpu")
  assert wp.launch is launch and wp.launch_tiled is tiled
  np.testing.assert_allclose(y.numpy(), 2.0 * np.arange(4))
  # The CPU ran the launch at block size 1; the recorder kept what a GPU launch would use.
  assert rec.block_dims[id(_scale.module)] == {64}
  mods = {(m.name, bd) for m, bd in aot_cache.variants(wp, rec) if m is _scale.module}
  assert mods == {(_scale.module.name, None), (_scale.module.name, 64)}


def test_compiles_sm90_binaries_under_the_names_a_gpu_looks_up(tmp_path, monkeypatch):
  wp.init()
  if wp._src.context.runtime.toolkit_version is None:
    pytest.skip("this Warp build has no NVRTC")
  monkeypatch.setattr(wp.config, "kernel_cache_dir", str(tmp_path))
  module = _scale.module
  for bd in (None, 64):
    assert aot_cache.compile_variant(wp, module, bd, 90)
    assert not aot_cache.compile_variant(wp, module, bd, 90)  # cached now
  for bd in (256, 64):  # Warp's default CUDA block size, and the recorded one
    folder = tmp_path / module.get_module_identifier(bd)
    assert any(f.endswith(".sm90.cubin") for f in os.listdir(folder)), os.listdir(folder)
  assert module.get_module_identifier(256) != module.get_module_identifier(64)
  pieces = aot_cache.pack(str(tmp_path), 0.0, 90, str(tmp_path / "out"))
  assert [os.path.basename(p) for p in pieces] == ["warpcache-new.tar.xz.00"]

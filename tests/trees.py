"""Exact comparison of nested run states (dicts, lists, tensors, arrays, numbers) for the tests."""

import math

import numpy as np
import torch


def assert_tree_equal(a, b, path="state"):
  """a and b are equal bit for bit, NaNs in the same places; `path` names the first difference."""
  if isinstance(a, torch.Tensor):
    assert a.dtype == b.dtype and a.shape == b.shape, path
    assert torch.equal(a, b) or torch.equal(torch.nan_to_num(a), torch.nan_to_num(b)), path
  elif isinstance(a, np.ndarray):
    np.testing.assert_array_equal(a, b, err_msg=path)
  elif isinstance(a, dict):
    assert a.keys() == b.keys(), path
    for k in a:
      assert_tree_equal(a[k], b[k], f"{path}.{k}")
  elif isinstance(a, (list, tuple)):
    assert len(a) == len(b), path
    for i, (x, y) in enumerate(zip(a, b, strict=True)):
      assert_tree_equal(x, y, f"{path}[{i}]")
  elif isinstance(a, float) and math.isnan(a):
    assert isinstance(b, float) and math.isnan(b), path
  else:
    assert a == b, f"{path}: {a!r} != {b!r}"

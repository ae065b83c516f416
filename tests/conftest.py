import ctypes
import os
import sys

import pytest
import torch

sys.path.insert(0, os.path.dirname(__file__))  # the parity harness lives beside the tests

torch.set_num_threads(1)

# glibc raises its mmap threshold each time a large mmapped block is freed; after the first freed
# MjData or World buffer, blocks of that size come from the heap and stay resident when freed, and
# the suite's memory only grew (past 13 GB). A fixed threshold (M_MMAP_THRESHOLD = -3) keeps them
# mmapped, so what a test frees goes back to the OS.
if sys.platform == "linux":
  try:
    ctypes.CDLL(None).mallopt(-3, 1 << 20)
  except (AttributeError, OSError):  # not glibc
    pass


def _devices():
  import warp as wp

  wp.init()
  return ["cpu"] + (["cuda"] if wp.is_cuda_available() else [])


DEVICES = _devices()


@pytest.fixture(params=DEVICES)
def device(request):
  return request.param

"""GPU smoke check: the captured step equals the uncaptured one, and resets happen in the graph.

    python tools/dev/gpu_smoke.py    # on a CUDA machine
"""

import time

import torch
import warp as wp

from bitterwarp import tasks
from bitterwarp.kernels import World


def main(name: str = "hopper-hop", nworld: int = 1024, device: str = "cuda") -> None:
  t = time.time()
  wc = World(tasks.make(name), nworld, device=device, seed=0, episode_len=10)
  wu = World(tasks.make(name), nworld, device=device, seed=0, episode_len=10, capture=False)
  built = round(time.time() - t, 1)
  print(name, "build both", built, "s; graph captured:", wc._graph is not None, flush=True)
  print(" initial obs max diff", (wc.torch.obs - wu.torch.obs).abs().max().item())
  for s in range(25):
    wu.torch.actions.copy_(wc.random_actions())
    wc.step()
    wu.step()
    if s in (8, 9, 10, 24):
      diff = (wc.torch.obs - wu.torch.obs).abs().max().item()
      finite = bool(torch.isfinite(wc.torch.obs).all())
      print(
        f" step {s}: steps {wc.torch.steps[:2].tolist()} episode {wc.torch.episode[:2].tolist()} "
        f"done {int(wc.torch.done.sum())} max diff {diff:.2e} finite {finite}",
        flush=True,
      )
  print(" stats", wc.sync(), wu.sync(), flush=True)
  print(wp.get_device(device).name)


if __name__ == "__main__":
  main()

"""mujoco_warp's contact list against C MuJoCo's on the same states, per contact kind.

    python -m tools.dev.contact_diff --task dog-run                 # every state of the file
    python -m tools.dev.contact_diff --task dog-run --states 5 8 14

The states are `tests/data/parity_states_<task>.npz` (`tools/dev/parity_states.py`). Both sides
are compared at two configurations: at the state (one `forward` each: C's `mj_forward`, the
World's `set_states`) and after one physics substep with the state's action (C: `mj_step`, then
`mj_forward`; that configuration is then loaded into the World, so both collide the same
geometry), where issue #24 saw new self-contacts appear. Contacts are grouped by geom pair; the
kinds are the pair's geom types. Only contacts
that make constraint rows count on the World's side (the `ContactType.CONSTRAINT` bit, C's
`ncon` under `kernels.contacts.install`). Per kind: pairs in contact on either side, pairs whose
contact count differs, contacts on each side, and on pairs with equal counts the largest
differences of `dist`, `pos` and the normal (the frame's first row). Per state: the relative
difference of `qacc` at the state (the first substep's acceleration).
"""

from __future__ import annotations

import collections
import dataclasses
import os

import mujoco
import numpy as np
import tyro

from bitterwarp import tasks
from bitterwarp.kernels import World

DATA = os.path.join(os.path.dirname(__file__), "..", "..", "tests", "data")
_CONSTRAINT = 1  # mujoco_warp ContactType.CONSTRAINT (not exported)
KEYS = ("qpos", "qvel", "act", "ctrl", "qacc_warmstart")


@dataclasses.dataclass(frozen=True)
class Args:
  task: str = "dog-run"
  """Task whose state file to read."""
  states: tuple[int, ...] = ()
  """State indices (default: all)."""
  nconmax: int = 256
  """Contacts per world of the World."""
  njmax: int = 1024
  """Constraint rows per world of the World."""


def _type_name(m: mujoco.MjModel, g: int) -> str:
  return mujoco.mjtGeom(m.geom_type[g]).name.removeprefix("mjGEOM_").lower()


def _c_contacts(d: mujoco.MjData) -> list[tuple]:
  return [
    (int(c.geom[0]), int(c.geom[1]), float(c.dist), np.array(c.pos), np.array(c.frame[:3]))
    for c in d.contact[: d.ncon]
    if c.exclude == 0
  ]


def _w_contacts(d, world: int) -> list[tuple]:
  n = int(d.nacon.numpy()[0])
  wid = d.contact.worldid.numpy()[:n]
  typ = d.contact.type.numpy()[:n]
  geom = d.contact.geom.numpy()[:n]
  dist = d.contact.dist.numpy()[:n]
  pos = d.contact.pos.numpy()[:n]
  frame = d.contact.frame.numpy()[:n]
  keep = np.flatnonzero((wid == world) & ((typ & _CONSTRAINT) != 0))
  return [(int(geom[i, 0]), int(geom[i, 1]), float(dist[i]), pos[i], frame[i, 0]) for i in keep]


def compare(m: mujoco.MjModel, c: list[tuple], w: list[tuple], table: dict, label: str = "") -> None:
  """Adds one state's contact lists to the per-kind `table`; prints the pairs whose counts differ."""
  by_pair: dict = collections.defaultdict(lambda: ([], []))
  for side, lst in ((0, c), (1, w)):
    for g1, g2, dist, pos, normal in lst:
      key = (min(g1, g2), max(g1, g2))
      by_pair[key][side].append((dist, pos, normal if g1 <= g2 else -normal))
  for (g1, g2), (cs, ws) in by_pair.items():
    kind = "-".join(sorted((_type_name(m, g1), _type_name(m, g2))))
    row = table.setdefault(kind, collections.Counter(dist=0.0, pos=0.0, normal=0.0, deepest=0.0))
    row["pairs"] += 1
    row["contacts_c"] += len(cs)
    row["contacts_w"] += len(ws)
    row["deepest"] = max(row["deepest"], -min(x[0] for x in cs + ws))
    if len(cs) != len(ws):
      names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) for g in (g1, g2)]
      print(
        f"  {label}: {kind} {names[0]}-{names[1]} (geoms {g1}, {g2}): C {len(cs)} contacts "
        f"(dist {[round(x[0], 4) for x in cs]}), World {len(ws)} (dist {[round(x[0], 4) for x in ws]})"
      )
      row["pairs_count_differs"] += 1
      row["only_c" if len(cs) > len(ws) else "only_w"] += abs(len(cs) - len(ws))
      continue
    for dist, pos, normal in cs:  # nearest World contact of the pair
      j = int(np.argmin([np.linalg.norm(pos - p) for _, p, _ in ws]))
      row["dist"] = max(row["dist"], abs(dist - ws[j][0]))
      row["pos"] = max(row["pos"], float(np.linalg.norm(pos - ws[j][1])))
      row["normal"] = max(row["normal"], float(np.linalg.norm(normal - ws[j][2])))


def _print(title: str, table: dict) -> None:
  print(f"\n{title}\n")
  print(
    "| kind | pairs | pairs with another count | contacts C | contacts W | only C | only W | "
    "deepest (m) | max d dist (m) | max d pos (m) | max d normal |"
  )
  print("|---|---|---|---|---|---|---|---|---|---|---|")
  for kind, r in sorted(table.items()):
    print(
      f"| {kind} | {r['pairs']} | {r['pairs_count_differs']} | {r['contacts_c']} | {r['contacts_w']} | "
      f"{r['only_c']} | {r['only_w']} | {r['deepest']:.3f} | {r['dist']:.1e} | {r['pos']:.1e} | "
      f"{r['normal']:.1e} |"
    )


def main(args: Args) -> None:
  with np.load(os.path.join(DATA, f"parity_states_{args.task}.npz")) as f:
    s = {k: f[k] for k in f.files}
  idx = list(args.states) or list(range(len(s["qpos"])))
  s = {k: (v[idx] if v.ndim else v) for k, v in s.items()}
  n = len(idx)
  task = tasks.make(args.task)
  m = task.mj_model()
  world = World(task, n, device="cpu", seed=0, capture=False, nconmax=args.nconmax, njmax=args.njmax)
  world.set_states(s["qpos"], s["qvel"], s["act"], s["ctrl"], s["time"], qacc_warmstart=s["qacc_warmstart"])
  qacc_w = world.d.qacc.numpy().astype(np.float64)
  at_state, after_one = {}, {}
  datas = []
  for i in range(n):
    d = mujoco.MjData(m)
    for k in KEYS:
      getattr(d, k)[:] = s[k][i]
    d.time = float(s["time"][i])
    mujoco.mj_forward(m, d)
    compare(m, _c_contacts(d), _w_contacts(world.d, i), at_state, label=f"state {idx[i]}, at the state")
    rel = np.abs(qacc_w[i] - d.qacc).max() / max(np.abs(d.qacc).max(), 1e-9)
    print(f"state {idx[i]}: ncon C {d.ncon} W {len(_w_contacts(world.d, i))}, qacc rel diff {rel:.1e}")
    lo, hi = m.actuator_ctrlrange.T
    d.ctrl[:] = np.clip(s["action"][i], lo, hi)
    mujoco.mj_step(m, d)
    mujoco.mj_forward(m, d)
    datas.append(d)
  # The configuration after one substep, C's, loaded into the World too: both collide the same
  # geometry (the World's own substep would differ by float32 rounding first).
  world.set_states(
    np.stack([d.qpos for d in datas]),
    np.stack([d.qvel for d in datas]),
    np.stack([d.act for d in datas]),
    np.stack([d.ctrl for d in datas]),
    np.array([d.time for d in datas]),
    qacc_warmstart=np.stack([d.qacc_warmstart for d in datas]),
  )
  for i, d in enumerate(datas):
    compare(m, _c_contacts(d), _w_contacts(world.d, i), after_one, label=f"state {idx[i]}, after one substep")
  _print(f"{args.task}, {n} states: contacts at the state", at_state)
  _print(f"{args.task}, {n} states: contacts after one substep", after_one)


if __name__ == "__main__":
  main(tyro.cli(Args))

"""Constraint rows and solver result of mujoco_warp against C MuJoCo where the contact sets match.

    python -m tools.dev.efc_diff --task dog-run    # the states of tests/data/parity_states_dog-run.npz

Issue #24 traced dog's one-step misses to the narrowphase (box-box manifold points, capsule-ellipsoid
depths: `tools/dev/contact_diff.py`). This asks whether the rest of the pipeline agrees: on the states
whose constraint-making contacts match in count per geom pair (`contact_diff`'s matching), one forward
each (C's `mj_forward`, the World's `set_states`) at the state, then per state:
- nefc and the row count per constraint type (equal, or not);
- solver iterations;
- the rows' forces, matched row for row: contact rows through their contact (geom pair, nearest
  position; a contact's rows are contiguous in both), other rows by (type, id, occurrence); the
  largest difference relative to the state's largest |efc_force| in C;
- qfrc_constraint, qacc_smooth (the unconstrained acceleration, no solver in it) and qacc, largest
  difference relative to C's largest |value|.
The chaos floor is C MuJoCo against itself from the state rounded to float32, measured the same way.
States with a capsule-ellipsoid contact are flagged (their depths differ by up to 0.1 mm in
mujoco_warp, `docs/mujoco_warp_parity.md`).
"""

from __future__ import annotations

import collections
import dataclasses
import json
import os

import mujoco
import numpy as np
import tyro

from bitterwarp import tasks
from bitterwarp.kernels import World
from tools.dev.contact_diff import _CONSTRAINT, DATA, KEYS, _type_name

_CONTACT_TYPES = (
  mujoco.mjtConstraint.mjCNSTR_CONTACT_FRICTIONLESS,
  mujoco.mjtConstraint.mjCNSTR_CONTACT_PYRAMIDAL,
  mujoco.mjtConstraint.mjCNSTR_CONTACT_ELLIPTIC,
)


@dataclasses.dataclass(frozen=True)
class Args:
  task: str = "dog-run"
  """Task whose state file to read."""
  nconmax: int = 256
  """Contacts per world of the World."""
  njmax: int = 1024
  """Constraint rows per world of the World."""
  out: str = ""
  """JSON file of the per-state rows (empty: print only)."""


def _c_side(m, d) -> tuple[list, dict]:
  """C's contacts (pair, pos, first row, rows) and its non-contact rows {(type, id, k): force}."""
  cons = []
  for c in d.contact[: d.ncon]:
    if c.exclude == 0 and c.efc_address >= 0:
      nrow = 1 if c.dim == 1 else 2 * (c.dim - 1)
      g1, g2 = int(c.geom[0]), int(c.geom[1])
      cons.append(
        ((min(g1, g2), max(g1, g2)), np.array(c.pos), d.efc_force[c.efc_address : c.efc_address + nrow])
      )
  other, seen = {}, collections.Counter()
  for r in range(d.nefc):
    t = int(d.efc_type[r])
    if t in _CONTACT_TYPES:
      continue
    key = (t, int(d.efc_id[r]))
    other[(*key, seen[key])] = float(d.efc_force[r])
    seen[key] += 1
  return cons, other


def _w_side(wd, world: int) -> tuple[list, dict]:
  n = int(wd.nacon.numpy()[0])
  wid, typ = wd.contact.worldid.numpy()[:n], wd.contact.type.numpy()[:n]
  geom, pos, dim = wd.contact.geom.numpy()[:n], wd.contact.pos.numpy()[:n], wd.contact.dim.numpy()[:n]
  adr = wd.contact.efc_address.numpy()[:n]
  force = wd.efc.force.numpy()[world]
  cons = []
  for i in np.flatnonzero((wid == world) & ((typ & _CONSTRAINT) != 0)):
    nrow = 1 if dim[i] == 1 else 2 * (dim[i] - 1)
    g1, g2 = int(geom[i, 0]), int(geom[i, 1])
    cons.append(
      ((min(g1, g2), max(g1, g2)), pos[i].astype(np.float64), force[adr[i, :nrow]].astype(np.float64))
    )
  nefc = int(wd.nefc.numpy()[world])
  etype, eid = wd.efc.type.numpy()[world, :nefc], wd.efc.id.numpy()[world, :nefc]
  other, seen = {}, collections.Counter()
  for r in range(nefc):
    t = int(etype[r])
    if t in _CONTACT_TYPES:
      continue
    key = (t, int(eid[r]))
    other[(*key, seen[key])] = float(force[r])
    seen[key] += 1
  return cons, other


def _pair_counts(cons: list) -> collections.Counter:
  return collections.Counter(p for p, _, _ in cons)


def _row_diff(c: tuple[list, dict], w: tuple[list, dict]) -> float:
  """Largest |force difference| over matched rows (contacts of a pair matched by nearest position)."""
  (cc, co), (wc, wo) = c, w
  worst = 0.0
  by_pair = collections.defaultdict(list)
  for p, pos, f in wc:
    by_pair[p].append((pos, f))
  for p, pos, f in cc:
    j = int(np.argmin([np.linalg.norm(pos - q) for q, _ in by_pair[p]]))
    worst = max(worst, float(np.abs(f - by_pair[p][j][1]).max()))
  if set(co) != set(wo):
    return float("nan")
  for k, f in co.items():
    worst = max(worst, abs(f - wo[k]))
  return worst


def _types(types: np.ndarray) -> dict[int, int]:
  return dict(sorted(collections.Counter(int(t) for t in types).items()))


def main(args: Args) -> None:
  with np.load(os.path.join(DATA, f"parity_states_{args.task}.npz")) as f:
    s = {k: f[k] for k in f.files}
  n = len(s["qpos"])
  task = tasks.make(args.task)
  m = task.mj_model()
  world = World(task, n, device="cpu", seed=0, capture=False, nconmax=args.nconmax, njmax=args.njmax)
  world.set_states(s["qpos"], s["qvel"], s["act"], s["ctrl"], s["time"], qacc_warmstart=s["qacc_warmstart"])
  wd = world.d
  qacc_w, qfrc_w = wd.qacc.numpy().astype(np.float64), wd.qfrc_constraint.numpy().astype(np.float64)
  qsmooth_w = wd.qacc_smooth.numpy().astype(np.float64)
  niter_w, nefc_w = wd.solver_niter.numpy(), wd.nefc.numpy()
  rows = []
  for i in range(n):
    sides = {}
    for label, cast in (("c", np.float64), ("c32", np.float32)):
      d = mujoco.MjData(m)
      for k in KEYS:
        getattr(d, k)[:] = s[k][i].astype(cast)
      d.time = float(s["time"][i])
      mujoco.mj_forward(m, d)
      sides[label] = d
    c, c32 = sides["c"], sides["c32"]
    cs, ws, fs = _c_side(m, c), _w_side(wd, i), _c_side(m, c32)
    matched = _pair_counts(cs[0]) == _pair_counts(ws[0])
    kinds = {"-".join(sorted((_type_name(m, g1), _type_name(m, g2)))) for (g1, g2), _, _ in cs[0]}
    fscale = max(np.abs(c.efc_force[: c.nefc]).max(), 1e-9) if c.nefc else 1.0
    qscale, frc_scale = max(np.abs(c.qacc).max(), 1e-9), max(np.abs(c.qfrc_constraint).max(), 1e-9)
    sscale = max(np.abs(c.qacc_smooth).max(), 1e-9)
    row = {
      "state": i,
      "variant": int(s["variant"][i]),
      "ncon_c": len(cs[0]),
      "ncon_w": len(ws[0]),
      "contacts_match": bool(matched),
      "capsule_ellipsoid": "capsule-ellipsoid" in kinds,
      "nefc_c": int(c.nefc),
      "nefc_w": int(nefc_w[i]),
      "types_match": _types(c.efc_type[: c.nefc]) == _types(wd.efc.type.numpy()[i, : nefc_w[i]]),
      "niter_c": int(c.solver_niter[0]),
      "niter_w": int(niter_w[i]),
      "qacc": float(np.abs(qacc_w[i] - c.qacc).max() / qscale),
      "qfrc_constraint": float(np.abs(qfrc_w[i] - c.qfrc_constraint).max() / frc_scale),
      "floor_qacc": float(np.abs(c32.qacc - c.qacc).max() / qscale),
      "qacc_smooth": float(np.abs(qsmooth_w[i] - c.qacc_smooth).max() / sscale),
      "floor_qacc_smooth": float(np.abs(c32.qacc_smooth - c.qacc_smooth).max() / sscale),
      "floor_qfrc_constraint": float(np.abs(c32.qfrc_constraint - c.qfrc_constraint).max() / frc_scale),
    }
    if matched:
      row["efc_force"] = _row_diff(cs, ws) / fscale
      same32 = _pair_counts(fs[0]) == _pair_counts(cs[0])
      row["floor_efc_force"] = _row_diff(cs, fs) / fscale if same32 else None
    rows.append(row)
    print(
      f"state {i} (variant {row['variant']}): ncon C {row['ncon_c']} W {row['ncon_w']}"
      f"{' matched' if matched else ' DIFFER'}{' +caps-ell' if row['capsule_ellipsoid'] else ''}; "
      f"nefc C {row['nefc_c']} W {row['nefc_w']}; niter C {row['niter_c']} W {row['niter_w']}; "
      f"efc_force {row.get('efc_force', np.nan):.1e} (floor {row.get('floor_efc_force') or np.nan:.1e}); "
      f"qfrc_constraint {row['qfrc_constraint']:.1e} (floor {row['floor_qfrc_constraint']:.1e}); "
      f"qacc_smooth {row['qacc_smooth']:.1e}; qacc {row['qacc']:.1e} (floor {row['floor_qacc']:.1e})",
      flush=True,
    )
  for label, sel in (
    (
      "matched, no capsule-ellipsoid",
      [r for r in rows if r["contacts_match"] and not r["capsule_ellipsoid"]],
    ),
    ("matched, with capsule-ellipsoid", [r for r in rows if r["contacts_match"] and r["capsule_ellipsoid"]]),
    ("contact sets differ", [r for r in rows if not r["contacts_match"]]),
  ):
    if not sel:
      continue

    def q(key, sel=sel):
      v = np.array([r[key] for r in sel if r.get(key) is not None], dtype=float)
      return f"p50 {np.median(v):.1e} max {v.max():.1e}" if v.size else "-"

    print(
      f"\n{label}: {len(sel)} states; nefc equal {sum(r['nefc_c'] == r['nefc_w'] for r in sel)}, "
      f"types equal {sum(r['types_match'] for r in sel)}, "
      f"niter equal {sum(r['niter_c'] == r['niter_w'] for r in sel)}"
      f"\n  efc_force {q('efc_force')} (floor {q('floor_efc_force')})"
      f"\n  qfrc_constraint {q('qfrc_constraint')} (floor {q('floor_qfrc_constraint')})"
      f"\n  qacc_smooth {q('qacc_smooth')} (floor {q('floor_qacc_smooth')})"
      f"\n  qacc {q('qacc')} (floor {q('floor_qacc')})"
    )
  if args.out:
    with open(args.out, "w") as f:
      json.dump(rows, f, indent=1)


if __name__ == "__main__":
  main(tyro.cli(Args))

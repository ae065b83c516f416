"""tools/dev/carry.py: a run folder packed, sent in call-sized pieces, gathered, split and unpacked.

The resume of a real sweep from a carried folder is in tests/test_sweep.py
(`test_sweep_carried_between_machines_resumes_to_the_reference_results`).
"""

import filecmp
import json

import numpy as np
import pytest
import torch

from bitterwarp.tools.dev import carry
from bitterwarp.trainer import checkpoint


def _run_folder(root):
  """A sweep-shaped folder: a ledger, results, two populations with checkpoints; returns it."""
  run = root / "mwc"
  rng = np.random.default_rng(0)
  (run / "results").mkdir(parents=True)
  (run / "ledger.sqlite").write_bytes(rng.bytes(3000))
  (run / "results" / "p0000.parquet").write_bytes(rng.bytes(500))
  for pop, steps in (("p0000", (100, 200)), ("p0001", (100, 200, 300))):
    d = run / "pops" / pop / "run" / "checkpoints"
    d.mkdir(parents=True)
    (run / "pops" / pop / "attempts.jsonl").write_text('{"resumed_from": null}\n')
    mgr = checkpoint.CheckpointManager(d, keep=5)
    for s in steps:  # random floats (incompressible) and a zero block (a replay not yet full)
      x = torch.from_numpy(rng.standard_normal(60_000).astype(np.float32))
      mgr.save({"x": x, "z": torch.zeros(200_000)}, s)
    (d / ".ckpt-000000000400.ckpt.123.tmp").write_bytes(b"partial")  # an interrupted write
  # p0001's newest checkpoint is corrupt: the pack keeps the newest that verifies (step 200).
  bad = run / "pops" / "p0001" / "run" / "checkpoints" / "ckpt-000000000300.ckpt"
  data = bytearray(bad.read_bytes())
  data[-10] ^= 0xFF
  bad.write_bytes(bytes(data))
  return run


def _calls(pack_dir, root, max_mib, max_files):
  """`send` into one folder per call until nothing is left; returns the folders."""
  outs = []
  for k in range(100):
    outs.append(root / f"call{k:02d}")
    if carry.send(pack_dir, outs[-1], max_mib=max_mib, max_files=max_files) == 0:
      return outs
  raise AssertionError("send never finished")


def test_round_trip_keeps_the_newest_valid_checkpoints_only(tmp_path):
  run = _run_folder(tmp_path)
  manifest = json.loads(carry.pack(run, tmp_path / "pack", piece_mib=0.1).read_text())
  assert manifest["checkpoints"] == [
    "pops/p0000/run/checkpoints/ckpt-000000000200.ckpt",
    "pops/p0001/run/checkpoints/ckpt-000000000200.ckpt",
  ]
  assert len(manifest["pieces"]) >= 3
  assert all(p["bytes"] <= 0.1 * carry.MiB for p in manifest["pieces"])
  # Each call brings back at most 2 files (the manifest and one piece) of 0.25 MiB.
  calls = _calls(tmp_path / "pack", tmp_path, max_mib=0.25, max_files=2)
  assert len(calls) == len(manifest["pieces"])
  assert all(len(list(c.iterdir())) <= 2 for c in calls)
  got = carry.gather(tuple(calls), "mwc", tmp_path / "gathered")
  folders = carry.split(got.parent, tmp_path / "in", max_mib=0.25)
  assert all(sum(f.stat().st_size for f in d.iterdir()) <= 0.25 * carry.MiB for d in folders)
  # On the next machine the folders land in one place, one call each.
  landed = tmp_path / "carry_in"
  landed.mkdir()
  for d in folders:
    for f in d.iterdir():
      (landed / f.name).write_bytes(f.read_bytes())
  new = carry.unpack(landed, tmp_path / "machine2" / "mwc")
  kept = {str(p.relative_to(new)) for p in new.rglob("*") if p.is_file()}
  expected = {str(p.relative_to(run)) for p in run.rglob("*") if p.is_file()}
  expected -= {
    "pops/p0000/run/checkpoints/ckpt-000000000100.ckpt",
    "pops/p0001/run/checkpoints/ckpt-000000000100.ckpt",
    "pops/p0001/run/checkpoints/ckpt-000000000300.ckpt",
    "pops/p0000/run/checkpoints/.ckpt-000000000400.ckpt.123.tmp",
    "pops/p0001/run/checkpoints/.ckpt-000000000400.ckpt.123.tmp",
  }
  assert kept == expected
  for rel in kept:
    assert filecmp.cmp(run / rel, new / rel, shallow=False), rel
  step, state = checkpoint.load_latest(new / "pops" / "p0001" / "run" / "checkpoints")
  assert step == 200 and state["z"].abs().sum() == 0


def test_missing_or_altered_pieces_and_an_existing_target_are_refused(tmp_path):
  run = _run_folder(tmp_path)
  manifest = json.loads(carry.pack(run, tmp_path / "pack", piece_mib=0.1).read_text())
  calls = _calls(tmp_path / "pack", tmp_path, max_mib=0.25, max_files=2)
  last = manifest["pieces"][-1]["file"]
  (calls[-1] / last).unlink()  # the last call never came back
  with pytest.raises(carry.CarryError, match=f"{last}: missing"):
    carry.gather(tuple(calls), "mwc", tmp_path / "gathered")
  with pytest.raises(carry.CarryError, match="no pack manifest for 'other'"):
    carry.gather(tuple(calls), "other", tmp_path / "g2")
  # An altered piece, caught before anything is extracted.
  full = tmp_path / "pack"
  first = full / manifest["pieces"][0]["file"]
  data = bytearray(first.read_bytes())
  data[5] ^= 1
  first.write_bytes(bytes(data))
  with pytest.raises(carry.CarryError, match="SHA-256 differs"):
    carry.unpack(full, tmp_path / "m2")
  assert not (tmp_path / "m2").exists()
  data[5] ^= 1
  first.write_bytes(bytes(data))
  # Never over an existing run.
  (tmp_path / "m3").mkdir()
  with pytest.raises(carry.CarryError, match="exists"):
    carry.unpack(full, tmp_path / "m3")
  with pytest.raises(carry.CarryError, match="no pack manifest for 'other'"):
    carry.unpack(full, tmp_path / "m4", name="other")
  assert carry.unpack(full, tmp_path / "m4", name="mwc").is_dir()
  assert sorted(p.name for p in tmp_path.glob(".m4.*")) == []  # no temporary left beside it


def test_cli_reports_errors_without_a_traceback(tmp_path):
  with pytest.raises(SystemExit, match="carry: no run folder"):
    carry.main(["pack", str(tmp_path / "nothing"), "--out", str(tmp_path / "p")])

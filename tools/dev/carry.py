"""Carries an unfinished run between machines in pieces small enough for a device call.

    python -m tools.dev.carry pack /tmp/mwc --out /tmp/pack_mwc          # on the GPU machine
    python -m tools.dev.carry send /tmp/pack_mwc --to $OUT               # each call: the next pieces
    python -m tools.dev.carry gather /work/.device --name mwc --to .device/carry/mwc   # here
    python -m tools.dev.carry split .device/carry/mwc --into .device/in  # here: one folder per call
    python -m tools.dev.carry unpack /tmp/carry_in --into /tmp/mwc       # on the next GPU machine

A borrowed GPU machine loses its disk when it is handed back, and a call to it moves at most 64
MiB each way (8 files of 16 MiB back). A run longer than one machine's time (the learning
curves: 150k-200k env steps at about 10 ms per iteration) then resumes only if its checkpoints come
back in pieces and go out again next time.
- `pack` tars a run folder (a sweep's out folder, or one `tools.train` run) with only the newest
  checkpoint that verifies in each `checkpoints/` folder, compresses it (xz; most of a replay
  buffer that is not yet full is zeros), and splits it into 14-MiB pieces with a manifest of
  SHA-256 digests.
- `send` copies the pieces not yet sent into a call's $OUT, within its limits, and says how many
  are left; the next calls send the rest.
- `gather` collects one pack's pieces from the folders the calls brought back and checks each.
- `split` lays the pieces out in folders of at most one call's load, each with the manifest.
- `unpack` checks that every piece is there and intact, then extracts the run into a fresh folder
  (next to the target, renamed into place), never over an existing run.
The resumed run is the same run: the ledger and `Trainer` pick up from the carried checkpoints.
"""

from __future__ import annotations

import hashlib
import json
import lzma
import os
import shutil
import subprocess
import tarfile
import tempfile
import time
from pathlib import Path
from typing import Annotated

import tyro

from bitterwarp.trainer import checkpoint

MiB = 1 << 20
MANIFEST = "manifest.json"  # suffix: <name>.manifest.json


class CarryError(RuntimeError):
  pass


def _sha256(path: Path) -> str:
  h = hashlib.sha256()
  with open(path, "rb") as f:
    while chunk := f.read(8 * MiB):
      h.update(chunk)
  return h.hexdigest()


def _members(run: Path) -> tuple[list[Path], list[str]]:
  """Files of `run` to carry: all but older checkpoints and temporaries; and the checkpoints kept."""
  keep, skip = [], set()
  for d in sorted(p for p in run.rglob("checkpoints") if p.is_dir()):
    mgr = checkpoint.CheckpointManager(d, sweep=False)
    found = mgr.checkpoints()
    newest = None
    for _, path in reversed(found):
      try:
        checkpoint.verify_checkpoint(path)
        newest = path
        break
      except checkpoint.CorruptCheckpointError:
        continue
    skip.update(p for _, p in found if p != newest)
    skip.update(d.glob(".*.tmp"))
    if newest is not None:
      keep.append(str(newest.relative_to(run)))
  files = sorted(p for p in run.rglob("*") if p.is_file() and p not in skip)
  return files, keep


def pack(run: Path, out: Path, piece_mib: float = 14, name: str = "") -> Path:
  """Packs `run` into `out`: <name>-<stamp>.tar.xz.NN pieces and <name>-<stamp>.manifest.json.

  Args:
    run: the run folder.
    out: folder for the pieces (created; an older pack there is removed).
    piece_mib: piece size in MiB (a device call brings back files of at most 16 MiB).
    name: the pack's name (default: the run folder's name).

  Returns:
    The manifest's path.
  """
  run, out = Path(run), Path(out)
  if not run.is_dir():
    raise CarryError(f"no run folder at {run}")
  name = name or run.name
  files, kept = _members(run)
  if not files:
    raise CarryError(f"{run} holds no files")
  stamp = time.strftime("%Y%m%d%H%M%S", time.gmtime())
  base = f"{name}-{stamp}"
  if out.exists():
    shutil.rmtree(out)
  out.mkdir(parents=True)
  t0 = time.perf_counter()
  with tempfile.TemporaryDirectory(dir=out) as tmp:
    tar_path, xz_path = Path(tmp) / "run.tar", Path(tmp) / "run.tar.xz"
    with tarfile.open(tar_path, "w", format=tarfile.PAX_FORMAT) as tf:
      for f in files:
        tf.add(f, arcname=str(f.relative_to(run)), recursive=False)
    raw = tar_path.stat().st_size
    _compress(tar_path, xz_path)
    pieces = []
    with open(xz_path, "rb") as src:
      for k in range(10_000):
        data = src.read(max(int(piece_mib * MiB), 1))
        if not data:
          break
        piece = out / f"{base}.tar.xz.{k:02d}"
        piece.write_bytes(data)
        pieces.append({"file": piece.name, "bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()})
  manifest = {
    "name": name,
    "base": base,
    "created": time.time(),
    "source": str(run),
    "files": len(files),
    "tar_bytes": raw,
    "checkpoints": kept,
    "pieces": pieces,
  }
  path = out / f"{base}.{MANIFEST}"
  path.write_text(json.dumps(manifest, indent=1) + "\n")
  packed = sum(p["bytes"] for p in pieces)
  print(
    f"packed {run}: {len(files)} files, {len(kept)} checkpoint(s), {raw / MiB:,.1f} MiB -> "
    f"{packed / MiB:,.1f} MiB in {len(pieces)} piece(s), {time.perf_counter() - t0:.1f} s"
  )
  return path


def _compress(src: Path, dst: Path) -> None:
  """xz, multithreaded when the `xz` program is there; else Python's lzma (same format)."""
  if shutil.which("xz"):
    with open(dst, "wb") as f:
      subprocess.run(["xz", "-T0", "-1", "-c", str(src)], stdout=f, check=True)
    return
  with open(src, "rb") as fi, lzma.open(dst, "wb", preset=1) as fo:
    shutil.copyfileobj(fi, fo, 8 * MiB)


def _manifests(folder: Path, recursive: bool = False) -> list[dict]:
  found = []
  for p in sorted(Path(folder).rglob(f"*.{MANIFEST}") if recursive else Path(folder).glob(f"*.{MANIFEST}")):
    m = json.loads(p.read_text())
    m["_path"] = p
    found.append(m)
  return found


def _one_manifest(folder: Path, name: str = "") -> dict:
  found = [m for m in _manifests(folder) if not name or m["name"] == name]
  if not found:
    raise CarryError(f"no pack manifest{' for ' + repr(name) if name else ''} in {folder}")
  return max(found, key=lambda m: m["created"])


def send(pack_dir: Path, to: Path, max_mib: float = 60, max_files: int = 8) -> int:
  """Copies the manifest and the next unsent pieces of the pack in `pack_dir` into `to`.

  Args:
    pack_dir: a folder that `pack` wrote.
    to: the call's output folder ($OUT).
    max_mib: bytes this call may still bring back, in MiB.
    max_files: files it may still bring back (the manifest counts as one).

  Returns:
    Pieces left to send after this call.
  """
  pack_dir, to = Path(pack_dir), Path(to)
  m = _one_manifest(pack_dir)
  log = pack_dir / "sent.txt"
  sent = set(log.read_text().split()) if log.exists() else set()
  to.mkdir(parents=True, exist_ok=True)
  shutil.copy2(m["_path"], to / m["_path"].name)
  budget, files, now = max_mib * MiB - m["_path"].stat().st_size, max_files - 1, []
  for p in m["pieces"]:
    if p["file"] in sent:
      continue
    if files < 1 or p["bytes"] > budget:
      break
    shutil.copy2(pack_dir / p["file"], to / p["file"])
    budget, files = budget - p["bytes"], files - 1
    now.append(p["file"])
  with open(log, "a") as f:
    f.writelines(n + "\n" for n in now)
  left = len(m["pieces"]) - len(sent) - len(now)
  print(f"sent {len(now)} piece(s) of {m['base']}; {left} left" + (" (call again)" if left else ""))
  return left


def _check(folder: Path, m: dict) -> list[str]:
  """Problems with the pieces of manifest `m` in `folder` (missing or altered); [] if none."""
  bad = []
  for p in m["pieces"]:
    f = Path(folder) / p["file"]
    if not f.exists():
      bad.append(f"{p['file']}: missing")
    elif f.stat().st_size != p["bytes"] or _sha256(f) != p["sha256"]:
      bad.append(f"{p['file']}: size or SHA-256 differs from the manifest")
  return bad


def gather(sources: tuple[Path, ...], name: str, to: Path) -> Path:
  """Collects the newest pack named `name` from `sources` (folders, searched recursively) into `to`.

  Returns the manifest's path in `to`; raises `CarryError` naming any piece that is missing or
  altered (the pack then cannot be unpacked: fetch the rest, or the run resumes from older work).
  """
  manifests = [m for src in sources for m in _manifests(src, recursive=True) if m["name"] == name]
  if not manifests:
    raise CarryError(f"no pack manifest for {name!r} under {', '.join(map(str, sources))}")
  m = max(manifests, key=lambda m: m["created"])
  found = {p.name: p for src in sources for p in Path(src).rglob(f"{m['base']}.tar.xz.*")}
  to = Path(to)
  to.mkdir(parents=True, exist_ok=True)
  for old in to.iterdir():  # another pack of this name: not this one's
    if old.is_file() and not old.name.startswith(m["base"]):
      old.unlink()
  shutil.copy2(m["_path"], to / m["_path"].name)
  for p in m["pieces"]:
    if p["file"] in found and not (to / p["file"]).exists():
      shutil.copy2(found[p["file"]], to / p["file"])
  bad = _check(to, m)
  if bad:
    raise CarryError(f"pack {m['base']} in {to} is incomplete: " + "; ".join(bad))
  total = sum(p["bytes"] for p in m["pieces"])
  print(f"gathered {m['base']}: {len(m['pieces'])} piece(s), {total / MiB:,.1f} MiB, all verified")
  return to / m["_path"].name


def split(pack_dir: Path, into: Path, max_mib: float = 57) -> list[Path]:
  """Lays a gathered pack out as `into`/1, `into`/2, ...: each at most `max_mib`, each with the manifest.

  57 MiB: four 14-MiB pieces, and 7 MiB of a call's 64 MiB left for the working tree (2.7 MB now).
  """
  pack_dir, into = Path(pack_dir), Path(into)
  m = _one_manifest(pack_dir)
  bad = _check(pack_dir, m)
  if bad:
    raise CarryError(f"pack {m['base']} in {pack_dir} is incomplete: " + "; ".join(bad))
  if into.exists():
    shutil.rmtree(into)
  folders, size = [], max_mib * MiB
  for p in m["pieces"]:
    if p["bytes"] + m["_path"].stat().st_size > max_mib * MiB:
      raise CarryError(f"{p['file']} ({p['bytes'] / MiB:.1f} MiB) does not fit one call of {max_mib} MiB")
    if size + p["bytes"] > max_mib * MiB:
      folders.append(into / str(len(folders) + 1))
      folders[-1].mkdir(parents=True)
      shutil.copy2(m["_path"], folders[-1] / m["_path"].name)
      size = m["_path"].stat().st_size
    shutil.copy2(pack_dir / p["file"], folders[-1] / p["file"])
    size += p["bytes"]
  print(f"split {m['base']} into {len(folders)} folder(s): " + " ".join(str(f) for f in folders))
  return folders


def unpack(pack_dir: Path, into: Path, name: str = "") -> Path:
  """Checks every piece in `pack_dir` against its manifest, then extracts the run to `into`.

  `into` must not exist yet (an existing run is never overwritten): the run is extracted into a
  temporary folder beside it and renamed into place, so a failure leaves nothing half-written.
  With `name`, only a pack of that name is taken.
  """
  pack_dir, into = Path(pack_dir), Path(into)
  m = _one_manifest(pack_dir, name)
  bad = _check(pack_dir, m)
  if bad:
    raise CarryError(f"pack {m['base']} in {pack_dir} is incomplete: " + "; ".join(bad))
  if into.exists():
    raise CarryError(f"{into} exists: unpack into a new folder (an existing run is never overwritten)")
  into.parent.mkdir(parents=True, exist_ok=True)
  tmp = Path(tempfile.mkdtemp(prefix=f".{into.name}.", dir=into.parent))
  try:
    xz_path = tmp / ".run.tar.xz"
    with open(xz_path, "wb") as f:  # the pieces in manifest order, each checked above
      for p in m["pieces"]:
        f.write((pack_dir / p["file"]).read_bytes())
    run = tmp / "run"
    with lzma.open(xz_path) as fx, tarfile.open(fileobj=fx, mode="r|") as tf:
      tf.extractall(run, filter="data")
    xz_path.unlink()
    for rel in m["checkpoints"]:
      checkpoint.verify_checkpoint(run / rel)
    os.replace(run, into)
  finally:
    shutil.rmtree(tmp, ignore_errors=True)
  print(f"unpacked {m['base']} into {into}: {m['files']} files, {len(m['checkpoints'])} checkpoint(s)")
  return into


def _cli_pack(
  run: Annotated[Path, tyro.conf.Positional], out: Path, piece_mib: float = 14, name: str = ""
) -> None:
  """Packs a run folder into pieces (see the module docstring)."""
  pack(run, out, piece_mib, name)


def _cli_send(
  pack_dir: Annotated[Path, tyro.conf.Positional], to: Path, max_mib: float = 60, max_files: int = 8
) -> None:
  """Copies the next unsent pieces into a call's output folder."""
  send(pack_dir, to, max_mib, max_files)


def _cli_gather(sources: Annotated[tuple[Path, ...], tyro.conf.Positional], name: str, to: Path) -> None:
  """Collects and verifies one pack's pieces from the folders that calls brought back."""
  gather(sources, name, to)


def _cli_split(pack_dir: Annotated[Path, tyro.conf.Positional], into: Path, max_mib: float = 57) -> None:
  """Lays a pack out in folders of one call's load each."""
  split(pack_dir, into, max_mib)


def _cli_unpack(pack_dir: Annotated[Path, tyro.conf.Positional], into: Path, name: str = "") -> None:
  """Verifies a pack and extracts its run into a new folder."""
  unpack(pack_dir, into, name)


def main(argv: list[str] | None = None) -> None:
  cmds = {
    "pack": _cli_pack, "send": _cli_send, "gather": _cli_gather, "split": _cli_split, "unpack": _cli_unpack,
  }  # fmt: skip
  try:
    tyro.extras.subcommand_cli_from_dict(cmds, args=argv)
  except CarryError as e:
    raise SystemExit(f"carry: {e}") from None


if __name__ == "__main__":
  main()

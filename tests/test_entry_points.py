"""The user's path through the entry points: train a tiny run, report it, evaluate and watch its agents.

Every command of pyproject's [project.scripts] is run in-process as its console script runs it
(`sys.exit(main())`): success exits 0, bad input exits non-zero with a one-line message. One
command also runs as a subprocess through the same wrapper.
"""

from __future__ import annotations

import importlib
import os
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from bitterwarp.tools import eval as eval_cli
from bitterwarp.tools import train as train_cli
from bitterwarp.trainer import results_schema

REPO = Path(__file__).resolve().parents[1]
SCRIPTS = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"]
TASK = "cartpole-swingup"
# A tiny CPU run: 2 configs x 2 seeds, 300 env steps (evaluation points at 150 and 300, a
# checkpoint at each: fewer points than the report scores, so --allow-few-evals), 100-step episodes.
TINY = [
  "--task", TASK, "--configs", "none+none+none", "cdq+ln+res", "--seeds", "0", "1",
  "--total-steps", "300", "--eval-interval", "150", "--checkpoint-interval", "150", "--random-steps", "100",
  "--worlds-per-agent", "2", "--hidden", "32", "32", "--batch-size", "32", "--metric-batch", "32",
  "--eval-episodes", "2", "--overest-states", "1", "--overest-rollouts", "1", "--episode-len", "100",
  "--replay-capacity", "10000", "--val-capacity", "2000", "--device", "cpu", "--no-progress",
  "--allow-few-evals",
]  # fmt: skip


def _exit_status(fn, argv, capsys) -> tuple[int, str, str]:
  """(exit status, stdout, stderr) of `sys.exit(fn(argv))`, as the console script runs it: the
  interpreter exits 0 on None, the int itself, or 1 after printing anything else to stderr."""
  try:
    ret = fn(argv)
  except SystemExit as exc:
    ret = exc.code
  out, err = capsys.readouterr()
  if ret is None:
    return 0, out, err
  if isinstance(ret, int):
    return ret, out, err
  return 1, out, err + f"{ret}\n"


def _one_line_error(err: str, needle: str) -> None:
  assert "Traceback" not in err, err
  lines = [line for line in err.splitlines() if line.strip()]
  hits = [line for line in lines if needle in line]
  assert len(hits) == 1, err
  assert lines[-1] == hits[0], err  # the message ends the output, on one line


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
  """The tiny run, trained through bitterwarp-train's main (its success case)."""
  out = tmp_path_factory.mktemp("tiny") / "run"
  rc = train_cli.main([*TINY, "--out-dir", str(out)])
  assert rc == 0
  return out


def _cases(run: Path, tmp: Path) -> dict[str, tuple[list[str], list[str], str]]:
  """Per entry point: (argv that succeeds, argv that fails, text of the failure's message)."""
  (tmp / "folder").mkdir(exist_ok=True)
  (tmp / "folder" / "a.txt").write_text("a")
  return {
    "bitterwarp-bench": (
      ["--tasks", TASK, "--nworlds", "1", "--steps", "1", "--repeats", "1", "--warmup", "1",
       "--reference-steps", "2", "--device", "cpu", "--out", str(tmp / "bench.json")],
      ["--tasks", "no-such-task", "--device", "cpu"], "unknown tasks ['no-such-task']",
    ),
    "bitterwarp-profile": (
      ["--task", TASK, "--nworld", "1", "--steps", "1", "--repeats", "1", "--warmup", "1", "--device", "cpu"],
      ["--task", "no-such-task", "--device", "cpu"], "unknown task 'no-such-task'",
    ),
    "bitterwarp-train": (
      # The tiny run's directory holds a run of four agents, not of two.
      ["--list-configs"], [*TINY, "--seeds", "0", "--out-dir", str(run)], "is of another run",
    ),
    "bitterwarp-report": (
      [str(run), "--out", str(tmp / "report"), "--reps", "20"], [str(tmp / "nothing")], "no results at",
    ),
    "bitterwarp-curves": (
      [str(run / "metrics.parquet"), "--out", str(tmp / "curves")], [str(tmp / "nothing")], "no results at",
    ),
    "bitterwarp-carry": (
      ["pack", str(tmp / "folder"), "--out", str(tmp / "pack")],
      ["pack", str(tmp / "nothing"), "--out", str(tmp / "pack2")], "carry:",
    ),
    "bitterwarp-sweep": (["--list-configs"], ["--spec", str(tmp / "nothing.toml")], "nothing.toml"),
    "bitterwarp-eval": (
      [str(run), "--episodes", "1", "--out", str(tmp / "eval.parquet")], [str(tmp / "nothing")], "no run at",
    ),
  }  # fmt: skip


@pytest.mark.parametrize("name", sorted(SCRIPTS))
def test_entry_point_exit_codes(name, tiny_run, tmp_path, capsys):
  """Success exits 0 (a returned Path or DataFrame would exit 1); bad input non-zero, in one line."""
  cases = _cases(tiny_run, tmp_path)
  assert name in cases, f"{name} is a console script without a case here: add one"
  module, func = SCRIPTS[name].split(":")
  main = getattr(importlib.import_module(module), func)
  ok, bad, needle = cases[name]
  status, out, err = _exit_status(main, ok, capsys)
  assert status == 0, (out, err)
  assert "DataFrame" not in err and "PosixPath" not in err
  status, out, err = _exit_status(main, bad, capsys)
  assert status != 0, (out, err)
  _one_line_error(err, needle)


def _console_script(name: str, args: list[str]) -> subprocess.CompletedProcess:
  """Runs `name` as pip's generated console script does: `sys.exit(main())`."""
  module, func = SCRIPTS[name].split(":")
  code = f"import sys; from {module} import {func}; sys.argv[0] = {name!r}; sys.exit({func}())"
  env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
  return subprocess.run(
    [sys.executable, "-c", code, *args], capture_output=True, text=True, env=env, cwd=REPO, timeout=600
  )


def test_report_console_script_exits_0_on_a_train_run(tiny_run, tmp_path):
  """The report of a train run's metrics.parquet (the issue's failing command), as a process."""
  p = _console_script("bitterwarp-report", [str(tiny_run / "metrics.parquet"), "--out", str(tmp_path / "r")])
  assert p.returncode == 0, p.stderr
  assert p.stdout.strip().endswith("index.html") and (tmp_path / "r" / "index.html").is_file()
  page = (tmp_path / "r" / "index.html").read_text()
  assert "Learning curves" in page and f"curves_{TASK}_rr2_return.png" in page
  p = _console_script("bitterwarp-report", [str(tmp_path / "nothing")])
  assert p.returncode != 0
  _one_line_error(p.stderr, "no results at")


def test_train_run_writes_the_results_schema(tiny_run):
  """metrics.parquet has the sweep's columns first (final metric names, config parts, run_id)."""
  t = pq.read_table(tiny_run / results_schema.RUN_FILE)
  assert t.schema.names[: len(results_schema.COLUMNS)] == list(results_schema.COLUMNS)
  results_schema.check(t.schema)
  assert not set(results_schema.RENAMED) & set(t.schema.names)
  rows = t.to_pylist()
  assert {r["run_id"] for r in rows} == {
    results_schema.run_id(TASK, 2, c, s) for c in ("none+none+none", "cdq+ln+res") for s in (0, 1)
  }
  assert all(r["config"] == f"{r['critic']}+{r['network']}+{r['plasticity']}" for r in rows)


# ---------------------------------------------------------------------------------------------
# bitterwarp-eval
# ---------------------------------------------------------------------------------------------


def test_eval_reproduces_the_runs_last_evaluation(tiny_run, tmp_path, capsys):
  """With the run's own seed and episode count, the returns are those of its last evaluation point:
  the agents are restored exactly, and evaluated as the loop evaluates them."""
  last = pq.read_table(tiny_run / "metrics.parquet").to_pandas()
  last = last[last["eval_index"] == last["eval_index"].max()].set_index("agent")
  seed = 0 + 2 + int(last["eval_index"].iloc[0])  # env_seed + 2 + the point's index
  out = tmp_path / "eval.parquet"
  before = sorted(p.name for p in tiny_run.rglob("*"))
  assert eval_cli.main([str(tiny_run), "--episodes", "2", "--seed", str(seed), "--out", str(out)]) == 0
  assert sorted(p.name for p in tiny_run.rglob("*")) == before  # the run directory is only read
  rows = pq.read_table(out).to_pandas().set_index("agent")
  assert list(rows.index) == [0, 1, 2, 3]
  assert (rows["env_steps"] == 300).all() and (rows["episodes"] == 2).all()
  np.testing.assert_array_equal(rows["return"], last["return"])
  np.testing.assert_array_equal(rows["run_id"], last["run_id"])
  assert rows["success"].isna().all()  # DMC
  table = capsys.readouterr().out
  assert "checkpoint at env step 300" in table and "| 3 | cdq+ln+res | 1 | 300 |" in table


def test_eval_selects_agents(tiny_run, tmp_path, capsys):
  out = tmp_path / "e.parquet"
  argv = [str(tiny_run), "--episodes", "1", "--configs", "cdq+ln+res", "--seeds", "1", "--out", str(out)]
  assert eval_cli.main(argv) == 0
  rows = pq.read_table(out).to_pylist()
  assert [(r["agent"], r["config"], r["seed"]) for r in rows] == [(3, "cdq+ln+res", 1)]
  assert eval_cli.main([str(tiny_run), "--episodes", "1", "--agents", "0", "2", "--out", str(out)]) == 0
  assert [r["agent"] for r in pq.read_table(out).to_pylist()] == [0, 2]
  capsys.readouterr()
  for argv, needle in (
    (["--agents", "9"], "the run has agents 0..3"),
    (["--configs", "top+sn+sam"], "the run has cdq+ln+res, none+none+none"),
    (["--agents", "0", "--seeds", "1"], "no agent matches"),
    (["--episodes", "0"], "--episodes must be at least 1"),
    (["--video", str(tmp_path / "v.avi")], "give a .mp4 or .gif"),
  ):
    assert eval_cli.main([str(tiny_run), *argv]) == 2
    _one_line_error(capsys.readouterr().err, needle)
  empty = tmp_path / "no-checkpoint"
  empty.mkdir()
  assert eval_cli.main([str(empty)]) == 2
  _one_line_error(capsys.readouterr().err, "no valid checkpoint")


def _gl_or_skip() -> str:
  try:
    return eval_cli.gl_backend(gpu=False)
  except eval_cli.EvalError as exc:
    pytest.skip(f"no offscreen OpenGL library: {exc}")


def test_eval_video_renders_the_agent(tiny_run, tmp_path):
  """A few frames on the CPU, as a process (MUJOCO_GL left to the tool), written as .mp4 and PNG."""
  backend = _gl_or_skip()
  imageio_ffmpeg = pytest.importorskip("imageio_ffmpeg", reason="the video extra is not installed")
  import imageio.v3 as iio

  video, still = tmp_path / "a.mp4", tmp_path / "a.png"
  args = [str(tiny_run), "--agents", "2", "--episodes", "1", "--out", str(tmp_path / "e.parquet")]
  args += [
    "--video",
    str(video),
    "--still",
    str(still),
    "--video-steps",
    "12",
    "--width",
    "96",
    "--height",
    "64",
  ]
  env_gl = os.environ.pop("MUJOCO_GL", None)
  try:
    p = _console_script("bitterwarp-eval", args)
  finally:
    if env_gl is not None:
      os.environ["MUJOCO_GL"] = env_gl
  assert p.returncode == 0, p.stderr[-3000:]
  assert re.search(rf"^video: MUJOCO_GL={backend} \(CPU rendering\)$", p.stdout, re.M), p.stdout
  assert "12 frames of agent 2, cdq+ln+res seed 0" in p.stdout
  reader = imageio_ffmpeg.read_frames(str(video))
  meta = next(reader)
  assert meta["size"] == (96, 64) and len(list(reader)) == 12
  img = iio.imread(still)
  assert img.shape == (64, 96, 3) and img.std() > 10  # a scene, not a blank frame


def test_rendered_frames_follow_the_states(tiny_run, tmp_path):
  """In-process rendering: the frame changes with the state; a camera the model lacks is refused."""
  backend = _gl_or_skip()
  trainer, _ = eval_cli.load_trainer(tiny_run, "cpu", scratch=tmp_path)
  states = eval_cli.episode_states(trainer, 0, seed=0, steps=3)
  assert states["qpos"].shape == (3, trainer.world.mjm.nq)
  moved = {k: v.copy() for k, v in states.items()}
  moved["qpos"][:, 0] += 0.5  # the cart 0.5 m to the side
  mjm = trainer.task.mj_model()
  a = eval_cli.render(mjm, states, 64, 48, "", backend)
  b = eval_cli.render(mjm, moved, 64, 48, "", backend)
  assert a.shape == (3, 48, 64, 3) and a.dtype == np.uint8
  assert np.abs(a.astype(int) - b.astype(int)).mean() > 1
  with pytest.raises(eval_cli.EvalError, match="cameras"):
    eval_cli.render(mjm, states, 64, 48, "no-such-camera", backend)


def test_checkpoint_rows_of_older_code_resume_in_the_schema(tiny_run):
  """A checkpoint written before the loop logged the final names: its rows come back renamed, with
  the config parts and run_id; rows of today's checkpoints come back as they are."""
  from bitterwarp.trainer.loop import _upgrade_rows

  rows = pq.read_table(tiny_run / results_schema.RUN_FILE).to_pylist()
  derived = ("critic", "network", "plasticity", "run_id")
  old = [
    {
      {"dormant_ratio": "dormant_critic", "srank": "srank_critic"}.get(k, k): v
      for k, v in r.items()
      if k not in derived
    }
    for r in rows
  ]
  got = _upgrade_rows(old)
  assert all(set(g) == set(r) for g, r in zip(got, rows, strict=True))
  for g, r in zip(got, rows, strict=True):
    assert all(g[k] == r[k] or (g[k] != g[k] and r[k] != r[k]) for k in r), r["run_id"]
  assert _upgrade_rows(rows) == rows and list(_upgrade_rows(rows)[0]) == list(rows[0])

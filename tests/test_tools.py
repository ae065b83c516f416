"""tools/bench.py and tools/profile.py on the CPU with tiny sizes."""

import dataclasses
import json
import math
import os
import subprocess
import sys

import mujoco
import numpy as np
import pytest
import torch
import warp as wp

from bitterwarp.tools import bench, profile

TASK = "cartpole-swingup"
REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _positive_finite(x):
  return isinstance(x, float) and math.isfinite(x) and x > 0


def test_bench_main(tmp_path, capsys):
  out = tmp_path / "bench.json"
  argv = ["--tasks", TASK, "--nworlds", "1", "2", "--steps", "2", "--repeats", "2", "--warmup", "1"]
  argv += ["--reference-steps", "20", "--device", "cpu", "--out", str(out)]
  bench.main(argv)
  table = capsys.readouterr().out
  result = json.loads(out.read_text())

  env = result["env"]
  assert env["device_name"] == wp.get_device("cpu").name
  assert (env["warp"], env["mujoco"]) == (wp.__version__, mujoco.__version__)
  assert env["mujoco_warp"] and env["torch"] and env["date"]
  assert env["command"].startswith("bitterwarp-bench --tasks " + TASK)

  rows = result["rows"]
  assert [(r["task"], r["nworld"]) for r in rows] == [(TASK, 1), (TASK, 2)]
  for r in rows:
    for key in (
      "env_ctrl_steps_per_s",
      "env_phys_steps_per_s",
      "raw_phys_steps_per_s",
      "env_over_raw",
      "sync_ms",
      "sample_initial_ms",
      "sync_amortized_us_per_ctrl_step",
      "env_step_thread_cpu_ms",
      "raw_step_thread_cpu_ms",
      "env_uncaptured_step_ms",
      "capture_speedup",
    ):
      assert _positive_finite(r[key]), (key, r[key])
    np.testing.assert_allclose(r["capture_speedup"], r["env_uncaptured_step_ms"] / r["env_step_ms"])
    assert r["n_substeps"] == 1 and r["sync_every"] == 1000
    np.testing.assert_allclose(r["env_phys_steps_per_s"], r["env_ctrl_steps_per_s"] * r["n_substeps"])
    np.testing.assert_allclose(r["env_ctrl_steps_per_s"], r["nworld"] / (r["env_step_ms"] / 1e3))
    np.testing.assert_allclose(r["env_over_raw"], r["env_phys_steps_per_s"] / r["raw_phys_steps_per_s"])
    np.testing.assert_allclose(r["sync_amortized_us_per_ctrl_step"], 1e3 * r["sync_ms"] / r["sync_every"])
    # The env step does the raw steps' work plus step1 and the task's kernels, so per physics step
    # it can't cost much less (thread CPU time: immune to the waits of a shared machine).
    assert r["env_step_thread_cpu_ms"] / r["n_substeps"] > 0.5 * r["raw_step_thread_cpu_ms"]
    assert r["overflow_worlds"] == 0 and r["raw_overflow_worlds"] == 0

  (ref,) = result["reference"]
  assert ref["task"] == TASK
  for key in ("dm_control_ctrl_steps_per_s", "dm_control_phys_steps_per_s", "mj_step_phys_steps_per_s"):
    assert _positive_finite(ref[key]), (key, ref[key])
  # dm_control's env.step runs mj_step plus Python; raw mj_step per physics step is faster.
  assert ref["mj_step_phys_steps_per_s"] > ref["dm_control_phys_steps_per_s"]

  # One Markdown row per measurement, and the reference table.
  lines = table.splitlines()
  assert sum(line.startswith(f"| {TASK} | 1 |") for line in lines) == 1
  assert sum(line.startswith(f"| {TASK} | 2 |") for line in lines) == 1
  assert any(line.startswith("| task | dm_control env.step") for line in lines)
  assert table.strip() == bench.markdown(result).strip()


@pytest.mark.parametrize("name", [TASK, "hopper-hop"])
def test_profile_main(name, tmp_path, capsys):
  out, trace = tmp_path / "profile.json", tmp_path / "trace.json"
  steps = 2
  # repeats=2: the median of two is their mean, so row medians add up to the total's median.
  argv = ["--task", name, "--nworld", "2", "--steps", str(steps), "--repeats", "2", "--warmup", "1"]
  argv += ["--device", "cpu", "--out", str(out), "--trace", str(trace)]
  profile.main(argv)
  table = capsys.readouterr().out
  result = json.loads(out.read_text())

  assert (result["task"], result["nworld"], result["clock"]) == (name, 2, "thread CPU time")
  rows = {r["name"]: r for r in result["rows"]}
  assert len(rows) == len(result["rows"])  # aggregated by name
  n_sub = result["n_substeps"]
  # Kernels of the env step with known counts per control step.
  assert rows["uniform_actions"]["count"] == 1
  assert rows["_set_ctrl"]["count"] == 1
  assert rows["_finish_step"]["count"] == 1
  assert rows["_check_state"]["count"] == 1
  assert rows["_observe"]["count"] == 1 and rows["_reward"]["count"] == 1
  # mujoco_warp's kernels are seen too: at least one position pass (transmission) per physics step.
  assert rows["_transmission.kernel"]["count"] >= n_sub
  for r in result["rows"]:
    assert r["count"] > 0 and r["total_ms"] >= 0 and math.isfinite(r["mean_us"])

  total = sum(r["total_ms"] for r in result["rows"])
  np.testing.assert_allclose(total, result["profiled_ms"], rtol=1e-9)
  np.testing.assert_allclose(sum(r["pct"] for r in result["rows"]), 100 * total / result["profiled_step_ms"])
  # The launches are timed inside the step (same clock): they fill most of it, never more.
  ratio = result["profiled_ms"] / result["profiled_step_ms"]
  assert 0.3 < ratio <= 1.0 + 1e-3, ratio
  assert _positive_finite(result["step_ms"]) and _positive_finite(result["profiled_wall_ms"])
  assert result["graph_step_ms"] is None

  lines = table.splitlines()
  assert any(line.startswith("| `_set_ctrl` | kernel | 1 |") for line in lines)
  assert any(line.startswith("| **profiled total** |") for line in lines)

  events = json.loads(trace.read_text())["traceEvents"]
  launches = sum(r["count"] for r in result["rows"]) * steps
  assert len(events) == pytest.approx(launches)
  assert all(e["dur"] >= 0 for e in events)


def test_host_launch_timer_restores_warp():
  originals = (wp.launch, wp.launch_tiled, wp.copy, wp.array.zero_, wp.array.fill_)
  a = wp.zeros(3, dtype=float, device="cpu")
  b = wp.empty_like(a)
  with profile.HostLaunchTimer() as timer:
    a.fill_(2.0)
    wp.copy(b, a)
    assert wp.launch is not originals[0]
  assert (wp.launch, wp.launch_tiled, wp.copy, wp.array.zero_, wp.array.fill_) == originals
  np.testing.assert_array_equal(b.numpy(), [2.0, 2.0, 2.0])
  assert [(n, k) for n, k, *_ in timer.records] == [("array.fill_", "memset"), ("wp.copy", "memcpy")]


def test_kernel_label():
  assert profile.kernel_label("_solve_init_dof__locals__kernel_92449250") == "_solve_init_dof.kernel"
  assert profile.kernel_label("_set_ctrl") == "_set_ctrl"


@pytest.mark.parametrize("module", ["tools.bench", "tools.profile"])
def test_runs_as_module(module):
  """`python -m tools.bench` from the repository root (the folder imports as `tools`)."""
  done = subprocess.run(
    [sys.executable, "-m", module, "--help"], cwd=REPO, capture_output=True, text=True, timeout=120
  )
  assert done.returncode == 0, done.stderr
  assert "--device" in done.stdout and "--out" in done.stdout


def test_bench_learner_rows(tmp_path):
  """Groups multiply the agents of a row, both kernel variants run, launches are counted, and
  the legacy variant leaves the fused path on afterwards."""
  from bitterwarp.tools import bench_learner
  from bitterwarp.trainer import prng

  out = tmp_path / "learner.json"
  argv = ["--pops", "2", "--groups", "1", "2", "--obs-dim", "5", "--act-dim", "2", "--precisions", "fp32"]
  argv += ["--kernels", "fused", "legacy", "--iters", "1", "--repeats", "1", "--out", str(out)]
  rows = bench_learner.main(argv)
  mine = [r for r in rows if r.get("kernels") in ("fused", "legacy")]
  assert [(r["P"], r["groups"], r["kernels"]) for r in mine] == [
    (2, 1, "fused"),
    (2, 1, "legacy"),
    (4, 2, "fused"),
    (4, 2, "legacy"),
  ]
  assert all(r["finite"] and r["kernels_per_update"] > 100 for r in rows), rows
  # Two groups launch each group's kernels once: about twice one group's.
  assert 1.8 < mine[2]["kernels_per_update"] / mine[0]["kernels_per_update"] < 2.2
  assert rows[-1]["mode"].startswith("baseline")
  assert json.loads(out.read_text())["rows"][0]["P"] == 2
  assert prng.fused_state("bits", "cuda:0") is not False


@pytest.mark.parametrize("template", ["grid", "curves_dmc", "curves_mw", "curves_dog"])
def test_gpu_job_fills_study_templates_into_valid_specs(template, tmp_path):
  """`tools/dev/gpu_job.sh study`'s placeholder substitution (its own sed line, run here) turns each
  docs/study template into a spec the sweep accepts, with 20 evaluation points and the header
  comment left as written."""
  from bitterwarp.trainer.study import sweep

  root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
  job = open(os.path.join(root, "tools", "dev", "gpu_job.sh")).read()
  line = next(ln for ln in job.splitlines() if ln.strip().startswith('sed -e "/^#/!s/@STEPS@/'))
  src = os.path.join(root, "docs", "study", f"{template}.toml.in")
  script = f'steps=6000; rnd=1200; TASKS=\'"hopper-hop", "mw-reach"\'\n{line.rstrip(chr(92)).strip()} "{src}"'
  out = subprocess.run(["bash", "-c", script], capture_output=True, text=True, check=True).stdout
  assert "@" not in "\n".join(ln for ln in out.splitlines() if not ln.startswith("#"))
  assert out.splitlines()[0] == open(src).read().splitlines()[0]  # comments untouched
  (tmp_path / "g.toml").write_text(out)
  spec = sweep.load_spec(tmp_path / "g.toml")
  runs, _ = sweep.validate(spec)
  assert spec.tasks == ("hopper-hop", "mw-reach") and spec.steps == 6000
  assert spec.steps // spec.eval_interval == 20 and runs


def test_op_count_is_independent_of_the_population_size(tmp_path):
  """Stacked agents share every kernel: one update launches as many ops for 4 agents as for 2
  (tools/op_count.py), and the fused hashes count once per draw, not per int64 op. (P = 1 saves a
  few copies: some `contiguous` and `reshape` calls are views there.)"""
  from bitterwarp.tools import op_count

  two = op_count.iteration_counts(TASK, ("none+none+none",), (0, 1), str(tmp_path / "a"))
  four = op_count.iteration_counts(TASK, ("none+none+none",), (0, 1, 2, 3), str(tmp_path / "b"))
  assert two["groups"] == four["groups"] == 1
  for part in ("act", "world_step", "store", "update"):
    assert two[part] == four[part] > 0, part
  # Two critic-target rules stacked in one group (per-agent beta) cost a few ops, not a group's.
  mixed = op_count.iteration_counts(TASK, ("none+none+none", "cdq+none+none"), (0, 1), str(tmp_path / "c"))
  assert mixed["groups"] == 1 and two["update"] <= mixed["update"] < two["update"] + 20
  # The counter sees real work: an update has far more ops than acting. Outside `iteration_counts`
  # a draw is the ~170 int64 torch ops that CUDA runs as one fused kernel.
  assert two["update"] > 4 * two["act"]
  with op_count.OpCounter() as c:
    from bitterwarp.trainer import prng

    prng.draw_bits(torch.zeros(2, dtype=torch.int64), prng.Stream.ACT, 0, 64)
  assert sum(c.ops.values()) > 100


def test_bench_corun_rows(tmp_path, capsys):
  """One row per task alone and one for all together, each timed over the policy iterations only
  (past the random phase), written to the JSON file and printed as table rows."""
  from bitterwarp.tools import bench_corun

  out = tmp_path / "corun.json"
  argv = ["--device", "cpu", "--tasks", TASK, TASK, "--configs", "none+none+none", "--seeds", "0"]
  argv += ["--random-steps", "30", "--warm-steps", "3", "--steps", "4", "--val-every", "2"]
  argv += ["--modes", "alone", "together"]
  assert bench_corun.main([*argv, "--out", str(out)]) == 0
  rows = json.loads(out.read_text())["rows"]
  assert [(r["together"], len(r["populations"])) for r in rows] == [(False, 1), (False, 1), (True, 2)]
  assert all(r["iterations"] == 4 and r["ms_per_iteration"] > 0 and not r["compile_update"] for r in rows)
  assert capsys.readouterr().out.count("| together |") == 1
  # --split-groups: one population per task and learner group (LayerNorm does not stack with plain).
  args = bench_corun.Args(
    tasks=("a", "b"), configs=("none+none+none", "none+ln+res", "cdq+ln+res", "cdq+none+none")
  )
  assert bench_corun.populations(dataclasses.replace(args, split_groups=True)) == [
    ("a", ("none+none+none", "cdq+none+none")),
    ("a", ("none+ln+res", "cdq+ln+res")),
    ("b", ("none+none+none", "cdq+none+none")),
    ("b", ("none+ln+res", "cdq+ln+res")),
  ]
  assert bench_corun.populations(args) == [("a", args.configs), ("b", args.configs)]


def test_bench_loop_measures_every_part(tmp_path, capsys):
  """One variant on the CPU at tiny sizes: every part timed and counted, the floor measured, the
  settings it ran with recorded; the table rows printed."""
  from bitterwarp.tools import bench_loop

  out = tmp_path / "loop.json"
  argv = [
    "--device",
    "cpu",
    "--task",
    TASK,
    "--seeds",
    "0",
    "1",
    "--hidden",
    "32",
    "32",
    "--batch-size",
    "64",
  ]
  argv += ["--iters", "3", "--repeats", "1", "--random-iters", "2", "--variants", "serial", "overlap"]
  argv += ["--no-evaluate", "--out", str(out)]
  assert bench_loop.main(argv) == 0
  res = json.loads(out.read_text())
  assert res["floor_ms"] > 0
  serial, overlap = res["rows"]
  assert serial["settings"] == {**serial["settings"], "P": 2, "hidden": [32, 32], "concurrent": False}
  assert overlap["settings"]["overlap_updates"] and overlap["settings"]["concurrent"]
  for r in res["rows"]:
    assert r["iteration_ms"] > 0 and all(r["parts_ms"][k] > 0 for k in bench_loop.PARTS)
    assert r["agent_updates_per_s"] == pytest.approx(2 * r["agent_env_steps_per_s"])
    # op counts: the world step (Warp launches) and an update (2 of them per iteration) dominate;
    # the validation worlds step with the training ones (val_every 1): their part is act and store
    k = r["kernels"]
    assert k["world_step"] > 100 and k["updates"] > 4 * k["act"] > 0 and 0 < k["val_step"] < k["world_step"]
  assert capsys.readouterr().out.count("| overlap |") == 3


@pytest.mark.parametrize(
  "argv,message",
  [
    (["--task", "hopper-hopp"], "unknown task 'hopper-hopp'; valid tasks:"),
    (["--configs", "none+ln+dropout"], "dropout"),
    (["--rr", "0"], "--rr must be >= 1"),
    (["--variants", "fast"], "unknown variant word 'fast'"),
    (["--device", "cuda"], "no CUDA device"),
  ],
)
def test_bench_loop_bad_input_is_one_line(argv, message, capsys):
  if "cuda" in argv and torch.cuda.is_available():
    pytest.skip("this machine has CUDA")
  from bitterwarp.tools import bench_loop

  dev = [] if "--device" in argv else ["--device", "cpu"]
  assert bench_loop.main([*dev, *argv]) == 2
  err = capsys.readouterr().err.strip().splitlines()
  assert len(err) == 1 and err[0].startswith("bench_loop: error:") and message in err[0], err


def test_bench_baseline_processes_run_and_report(tmp_path, capsys):
  """Two plain single-agent SAC processes on dm_control (CPU, tiny), started together."""
  from bitterwarp.tools import bench_baseline

  out = tmp_path / "baseline.json"
  argv = ["--device", "cpu", "--procs", "2", "--hidden", "32", "--batch", "32", "--random-steps", "40"]
  argv += [
    "--warmup",
    "2",
    "--steps",
    "10",
    "--mode",
    "graph",
    "--task",
    "cartpole-swingup",
    "--out",
    str(out),
  ]
  assert bench_baseline.main(argv) == 0
  rows = json.loads(out.read_text())["rows"]
  assert [r["seed"] for r in rows] == [0, 1]
  assert all(r["env_steps_per_s"] > 0 and r["finite"] for r in rows)
  assert "2 process(es) of cartpole-swingup" in capsys.readouterr().out


def test_bench_noslip_variants_side_by_side(tmp_path, monkeypatch, capsys):
  # cartpole runs no noslip pass; pretend the tiled one applies, to see the rows it adds.
  monkeypatch.setattr(bench, "_tiled_applies", lambda name: True)
  out = tmp_path / "bench.json"
  argv = ["--tasks", TASK, "--nworlds", "2", "--steps", "1", "--repeats", "1", "--warmup", "1"]
  argv += ["--device", "cpu", "--skip-dm-control", "--no-uncaptured", "--noslip", "mujoco_warp", "tiled"]
  bench.main(argv + ["--out", str(out)])
  rows = json.loads(out.read_text())["rows"]
  assert [(r["task"], r["nworld"], r["noslip"]) for r in rows] == [
    (TASK, 2, "mujoco_warp"),
    (TASK, 2, "tiled"),
  ]
  assert all(_positive_finite(r["env_over_physics"]) for r in rows)
  table = capsys.readouterr().out
  assert sum(line.startswith(f"| {TASK} [noslip tiled] | 2 |") for line in table.splitlines()) == 1
  from bitterwarp.kernels import noslip

  assert noslip.installed()  # the default, put back after the mujoco_warp rows
  with pytest.raises(SystemExit, match="--noslip takes"):
    bench.main(argv[:-2] + ["--noslip", "fast"])


def test_bench_saves_each_row_as_it_ends():
  # A GPU call stopped at its time limit keeps the rows it finished: `save` sees every one.
  cfg = bench.Config(
    tasks=(TASK,),
    nworlds=(1, 2),
    steps=1,
    repeats=1,
    warmup=1,
    device="cpu",
    skip_dm_control=True,
    uncaptured=False,
  )
  seen = []
  result = bench.run(cfg, save=lambda r: seen.append([(row["task"], row["nworld"]) for row in r["rows"]]))
  assert seen == [[(TASK, 1)], [(TASK, 1), (TASK, 2)]]
  assert len(result["rows"]) == 2

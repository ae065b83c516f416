"""bitterwarp-sweep on the CPU: spec checks, packing, the ledger, the kill loop, the Ray backend.

The tiny grid: 4 configs x 2 seeds on cartpole-swingup at RR 1, packed with max_pop 4 into two
populations of 2 configs x 2 seeds, 480 env steps per agent (8 worlds per agent, so 60
iterations), test-only sizes (hidden 32, batch 64, 20-step episodes), a checkpoint every 40 steps.
One uninterrupted local run (the reference) is compared bit for bit with a run SIGKILLed at
least 5 times (process group: driver and worker) and with a Ray run (local instance, 2 CPUs) in
which one Ray worker is killed mid-population.
"""

import dataclasses
import json
import os
import random
import shutil
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from bitterwarp.tools import sweep as sweep_cli
from bitterwarp.trainer import checkpoint, config, results_schema
from bitterwarp.trainer import run_log as runlog
from bitterwarp.trainer.study import sweep

SPEC = """
configs = ["none+none+none", "cdq+ln+res", "top+sn+sam", "gpl+wd+crelu"]
tasks = ["cartpole-swingup"]
replay_ratios = [1]
seeds = [0, 1]
steps = 480
eval_interval = 160
max_pop = 4

[loop]
worlds_per_agent = 8
eval_episodes = 2
random_steps = 40
replay_capacity = 10000
device = "cpu"
checkpoint_interval = 40
log_interval = 80
val_every = 4
overest_states = 2
overest_rollouts = 2
metric_batch = 128
hidden = [32, 32]
batch_size = 64
episode_len = 20
tensorboard = false
"""
STEPS = 480
N_RUNS = 8


@pytest.fixture(scope="module")
def spec_file(tmp_path_factory):
  path = tmp_path_factory.mktemp("spec") / "grid.toml"
  path.write_text(SPEC)
  return path


def _cmd(spec_file, out, *extra):
  base = [sys.executable, "-m", "bitterwarp.tools.sweep", "--spec", str(spec_file), "--out", str(out)]
  return [*base, "--no-progress", "--allow-few-evals", *extra]


def _run(cmd, log_path, timeout=420):
  with open(log_path, "ab") as f:
    proc = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, timeout=timeout)
  return proc.returncode


def _log_tail(path, n=4000):
  return Path(path).read_bytes()[-n:].decode(errors="replace")


def _ledger(out):
  return sweep.Ledger(Path(out) / sweep.LEDGER_NAME)


def _assert_tables_equal(a, b):
  """Bit-equal results (NaN where NaN), same columns and types."""
  assert a.schema.equals(b.schema), (a.schema, b.schema)
  assert a.num_rows == b.num_rows
  for name in a.column_names:
    x = a[name].to_numpy(zero_copy_only=False)
    y = b[name].to_numpy(zero_copy_only=False)
    if x.dtype.kind == "f":
      np.testing.assert_array_equal(x.view(np.uint64), y.view(np.uint64), err_msg=name)  # bits, NaN too
    else:
      np.testing.assert_array_equal(x, y, err_msg=name)


def _assert_completed_once(out):
  led = _ledger(out)
  try:
    runs = led.runs()
    assert len(runs) == N_RUNS and all(r["status"] == "done" for r in runs)
    pops = led.populations()
    assert len(pops) == 2 and all(p["status"] == "done" for p in pops)
    done = [e["pop_id"] for e in led.events("done")]
    assert sorted(done) == sorted(p["pop_id"] for p in pops), done  # each population finished exactly once
    for p in pops:
      assert sweep._check_result(Path(out), p) == ""
    return led.events()
  finally:
    led.close()


# ---------------------------------------------------------------------------------------------
# Spec checks, packing, the ledger (no training)
# ---------------------------------------------------------------------------------------------


def _spec(**kw):
  loop = kw.pop("loop", {})
  base = dict(configs=("none+none+none",), tasks=("cartpole-swingup",), seeds=(0, 1), steps=200)
  base.update(eval_interval=50, **kw)
  return sweep.SweepSpec(**base, loop=sweep.LoopSettings(**{"random_steps": 10, "device": "cpu", **loop}))


@pytest.mark.parametrize(
  "kw, match",
  [
    (dict(configs=("cdq+bn+res",)), r"unknown network part 'bn'.*--list-configs"),
    (dict(configs=("*+bn+*",)), r"matches none of the 80 configs"),
    (dict(tasks=("cheetah-run",)), r"unknown task 'cheetah-run'; valid tasks: .*hopper-hop"),
    (dict(seeds=(0, 0)), r"seeds repeats a value"),
    (dict(replay_ratios=(0,)), r"replay ratio 0 must be a positive int"),
    (
      dict(steps=10),
      r"no agent would make a single update; raise --total-steps or lower --loop.random-steps",
    ),
    (dict(loop={"device": "cuda:1"}), r"use auto, cpu or cuda"),
    (dict(loop={"overest_states": 20}), r"loop settings: overest_states \(20\) must be <= eval_episodes"),
    (dict(max_pop=-1), r"max_pop must be >= 0"),
  ],
)
def test_invalid_specs_fail_before_compute_with_the_fix(kw, match):
  with pytest.raises(sweep.SpecError, match=match):
    sweep.validate(_spec(**kw))


def test_spec_file_keys_checked(tmp_path):
  bad = tmp_path / "bad.toml"
  bad.write_text('configs = ["none+none+none"]\nhidden = [32, 32]\n')
  with pytest.raises(sweep.SpecError, match=r"'hidden'; it is a loop setting: put it under \[loop\]"):
    sweep.load_spec(bad)
  bad.write_text('configs = ["none+none+none"]\n[loop]\ntask = "hopper-hop"\n')
  with pytest.raises(
    sweep.SpecError, match=r"unknown loop setting 'task'; set it at the top level as 'tasks'"
  ):
    sweep.load_spec(bad)
  bad.write_text("replay_ratio = [2]\n")
  with pytest.raises(sweep.SpecError, match=r"did you mean 'replay_ratios'"):
    sweep.load_spec(bad)


def test_cli_spec_error_exits_2_and_builds_nothing(tmp_path, capsys):
  out = tmp_path / "never"
  rc = sweep_cli.main(
    ["--configs", "*+ln+*", "none+xx+none", "--task", "cartpole-swingup", "--out", str(out)]
  )
  assert rc == 2
  err = capsys.readouterr().err
  assert "unknown network part 'xx'" in err and "--list-configs" in err
  assert not out.exists()


def test_patterns_expand_against_the_80_names():
  names = config.all_config_names()
  ln = sweep.expand_configs(["*+ln+*"])
  assert ln == [n for n in names if n.split("+")[1] == "ln"] and len(ln) == 20
  # Names and patterns mix; order is first appearance, without repeats.
  got = sweep.expand_configs(["cdq+ln+res", "cdq+*+res", "none+none+none"])
  assert got == ["cdq+ln+res"] + [f"cdq+{n}+res" for n in ("none", "sn", "wd")] + ["none+none+none"]


def test_packing_respects_max_pop_and_the_memory_plan():
  spec = _spec(configs=("none+none+*",), seeds=(0, 1, 2), max_pop=7)  # 5 configs x 3 seeds
  runs, _ = sweep.validate(spec)
  per_agent = sweep.agent_bytes(spec, "cartpole-swingup") + sweep.learner_bytes(spec, "cartpole-swingup")
  plans = sweep.pack(runs, spec, device_bytes=10**12)  # memory no limit: max_pop decides
  assert [p.n_agents for p in plans] == [6, 6, 3]  # 2 configs x 3 seeds fit 7; 5 configs -> 2, 2, 1
  assert sorted(r.run_id for p in plans for r in p.runs()) == sorted(r.run_id for r in runs)
  assert all(p.seeds == (0, 1, 2) for p in plans)
  # Memory for 2 agents only (memory_fraction 0.5): seeds split into (0, 1), (2), one config each.
  plans = sweep.pack(runs, spec, device_bytes=2 * (2 * per_agent) + 1)
  assert {p.seeds for p in plans} == {(0, 1), (2,)} and all(len(p.configs) == 1 for p in plans)
  assert len(plans) == 10 and max(p.n_agents for p in plans) == 2
  with pytest.raises(sweep.SpecError, match=r"--loop.replay-capacity, or raise --memory-gb"):
    sweep.pack(runs, spec, device_bytes=per_agent)


def test_memory_plan_counts_the_networks_and_names_real_sizes():
  """A 4096^3 network does not fit a 4 GB card: the plan says so with the figures (not "0.00 GB")."""
  spec = _spec(tasks=("hopper-hop",), loop={"hidden": (4096, 4096, 4096)})
  runs, _ = sweep.validate(spec)
  learner = sweep.learner_bytes(spec, "hopper-hop")
  assert learner > 1e9  # ~ 14 copies of 2 x 33.6M weights in float32, and the activations
  with pytest.raises(
    sweep.SpecError, match=r"needs 2\.\d+ GB \(replay [\d.]+ kB, networks, optimizer and"
  ) as e:
    sweep.pack(runs, spec, device_bytes=4 * 10**9)
  assert "0.00 GB" not in str(e.value) and "planned per device (50% of 4 GB)" in str(e.value)
  assert [sweep.fmt_bytes(n) for n in (512, 23_400, 2.58e9)] == ["512 B", "23.4 kB", "2.58 GB"]


def test_split_groups_packs_one_population_per_learner_group():
  cfgs = ("none+none+none", "none+ln+res", "cdq+ln+res", "cdq+none+res")
  spec = _spec(configs=cfgs, seeds=(0, 1), split_groups=True)
  runs, _ = sweep.validate(spec)
  plans = sweep.pack(runs, spec, device_bytes=10**12)
  # none+none+none and cdq+none+res share a network and gradient step; the two +ln+ configs another.
  assert [p.configs for p in plans] == [("none+none+none", "cdq+none+res"), ("none+ln+res", "cdq+ln+res")]
  assert sorted(r.run_id for p in plans for r in p.runs()) == sorted(r.run_id for r in runs)
  # max_pop still caps each group's population; without stacking, every config is a group.
  capped = sweep.pack(runs, dataclasses.replace(spec, max_pop=2), device_bytes=10**12)
  assert [p.configs for p in capped] == [
    (c,) for c in ("none+none+none", "cdq+none+res", "none+ln+res", "cdq+ln+res")
  ]
  solo = _spec(configs=cfgs, seeds=(0, 1), split_groups=True, loop={"stack_configs": False})
  assert [p.configs for p in sweep.pack(runs, solo, device_bytes=10**12)] == [(c,) for c in cfgs]
  whole = sweep.pack(runs, dataclasses.replace(spec, split_groups=False), device_bytes=10**12)
  assert [p.configs for p in whole] == [cfgs]


def test_ledger_settings_clash_and_kill_mid_transaction(tmp_path):
  spec = _spec(configs=("none+none+none", "cdq+ln+res"))
  _, plans, _ = sweep.plan(spec, tmp_path)
  led = _ledger(tmp_path)
  ids = led.add(spec, plans)
  led.close()
  assert ids == ["p0000"] and plans[0].n_agents == 4
  # The same runs with other settings are refused, naming the setting and the fix.
  other = _spec(configs=("none+none+none", "cdq+ln+res"), loop={"hidden": (64, 64)})
  with pytest.raises(sweep.SpecError, match=r"loop.hidden: \[256, 256\] then, \[64, 64\] now.*new --out"):
    sweep.plan(other, tmp_path)
  # A new seed adds only its runs, in a new population.
  more = _spec(configs=("none+none+none", "cdq+ln+res"), seeds=(0, 1, 2))
  _, plans2, _ = sweep.plan(more, tmp_path)
  assert [(p.configs, p.seeds) for p in plans2] == [(("none+none+none", "cdq+ln+res"), (2,))]
  # A process killed inside a transaction leaves the last committed state.
  code = (
    "import os, signal, sys\n"
    "from bitterwarp.trainer.study import sweep\n"
    "led = sweep.Ledger(sys.argv[1])\n"
    "led.start('p0000', 'w')\n"
    "led.conn.execute('BEGIN IMMEDIATE')\n"
    "led._set_pop('p0000', status='done', result_file='x')\n"
    "led._set_runs('p0000', status='done')\n"
    "os.kill(os.getpid(), signal.SIGKILL)\n"
  )
  proc = subprocess.run([sys.executable, "-c", code, str(tmp_path / sweep.LEDGER_NAME)], capture_output=True)
  assert proc.returncode == -signal.SIGKILL
  led = _ledger(tmp_path)
  try:
    assert led.conn.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    assert led.conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    p = led.population("p0000")
    assert (p["status"], p["attempts"], p["result_file"]) == ("running", 1, None)
    assert {r["status"] for r in led.runs()} == {"running"}
    # The next driver turns the orphaned 'running' back into 'pending', counting no failure.
    assert led.recover(tmp_path) == ["p0000"]
    p = led.population("p0000")
    assert (p["status"], p["failures"]) == ("pending", 0) and led.events("interrupted")
  finally:
    led.close()


def test_a_population_that_failed_runs_alone(tmp_path):
  """Co-run populations share a CUDA context, which a fault ends for all of them: a retry gets a
  worker of its own, and fresh populations are bundled without it."""
  spec = _spec(configs=("none+none+none",), seeds=(0, 1, 2, 3), max_pop=1)
  _, plans, _ = sweep.plan(spec, tmp_path)
  led = _ledger(tmp_path)
  try:
    ids = led.add(spec, plans)
    assert len(ids) == 4
    mine = set(ids)
    bundle = lambda: [p["pop_id"] for p in sweep._bundle(led, mine, {}, set(), 3)]  # noqa: E731
    assert bundle() == ids[:3]
    for pid in ids[:2]:  # both failed in one bundle (one poisoned context), back to pending
      led.start(pid, "w")
      assert not led.failure(pid, "AcceleratorError: CUDA error: an illegal memory access", 3)
    assert bundle() == [ids[0]]
    assert [p["pop_id"] for p in sweep._bundle(led, mine, {}, {ids[0]}, 3)] == [ids[1]]
    assert [p["pop_id"] for p in sweep._bundle(led, mine, {}, {ids[0], ids[1]}, 3)] == ids[2:]
  finally:
    led.close()


# ---------------------------------------------------------------------------------------------
# Real sweeps
# ---------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def reference(spec_file, tmp_path_factory):
  """The tiny grid, uninterrupted, local backend (one CPU worker)."""
  out = tmp_path_factory.mktemp("ref") / "sweep"
  log_path = out.parent / "log.txt"
  rc = _run(_cmd(spec_file, out, "--workers", "2"), log_path)  # the kill loop below runs on one worker
  assert rc == 0, _log_tail(log_path)
  return out, sweep.read_results(out)


def test_reference_results_follow_the_schema(reference):
  out, table = reference
  results_schema.check(table.schema)
  assert table.schema.names[: len(results_schema.COLUMNS)] == list(results_schema.COLUMNS)
  assert table.num_rows == N_RUNS * 3  # evaluation points at 160, 320, 480
  assert table["nonfinite_actions"].to_pylist() == [0] * table.num_rows  # the loop's extra column
  assert sorted(set(table["run_id"].to_pylist())) == sorted(
    f"cartpole-swingup/rr1/{c}/seed{s}"
    for c in ("none+none+none", "cdq+ln+res", "top+sn+sam", "gpl+wd+crelu")
    for s in (0, 1)
  )
  rows = table.to_pylist()
  assert {r["suite"] for r in rows} == {"dmc"} and all(np.isnan(r["success"]) for r in rows)
  assert all(r["config"] == f"{r['critic']}+{r['network']}+{r['plasticity']}" for r in rows)
  # The loop's own rows (a train run's metrics.parquet) have the same schema and values.
  loop_table = pq.read_table(out / "pops" / "p0000" / "run" / runlog.PARQUET_NAME)
  assert loop_table.schema.names[: len(results_schema.COLUMNS)] == list(results_schema.COLUMNS)
  by_key = {(r["config"], r["seed"], r["env_steps"]): r for r in rows}
  for lr in loop_table.to_pylist():
    r = by_key[(lr["config"], lr["seed"], lr["env_steps"])]
    same = [k for k in results_schema.COLUMNS if r[k] == lr[k] or (r[k] != r[k] and lr[k] != lr[k])]
    assert same == list(results_schema.COLUMNS), lr["run_id"]
  # The report reads the dataset folder.
  from bitterwarp.trainer.study import report

  df = report.load_results(out / "results")
  assert len(df) == table.num_rows
  _assert_completed_once(out)


def _attempts(out) -> list[tuple[float, Path]]:
  pops = Path(out) / "pops"
  dirs = sorted(pops.glob("p*")) if pops.is_dir() else []
  return [(a["time"], d) for d in dirs for a in sweep.read_attempts(d)]


def _ckpt_names(d: Path) -> set[str]:
  try:
    return set(os.listdir(d / "run" / "checkpoints"))
  except OSError:
    return set()


def _kill_when(proc, out, mode, rng, timeout=240):
  """Waits for the moment `mode` names, SIGKILLs the sweep's process group; returns where it landed.

  Modes: "startup" (a random delay after launch: imports, ledger, worker start), "train" (a random
  delay after a worker began training), "checkpoint" (the first checkpoint write that this call
  sees start or finish, polled every millisecond), "result" (a worker has written its result: the
  driver is about to record it, or is recording it).
  """
  t0 = time.monotonic()
  n_before = len(_attempts(out))
  landing = {"mode": mode}
  if mode in ("startup", "train"):
    landing["delay"] = round(rng.uniform(0.3, 4.0) if mode == "startup" else rng.uniform(0.2, 4.0), 2)
  seen: dict[Path, set[str]] = {}
  pop, t_attempt = None, None
  while proc.poll() is None and time.monotonic() - t0 < timeout:
    now = time.monotonic()
    if mode == "startup":
      if now - t0 >= landing["delay"]:
        break
    else:
      att = _attempts(out)
      if len(att) > n_before:  # a worker of this launch is training: follow the newest
        if max(att)[1] != pop:
          pop, t_attempt = max(att)[1], now
        names = _ckpt_names(pop)
        if mode == "train" and now - t_attempt >= landing["delay"]:
          break
        if mode == "checkpoint":
          before = seen.setdefault(pop, names)
          if any(n.endswith(".tmp") for n in names):
            landing["trigger"] = "temporary file of a checkpoint write"
            break
          if {n for n in names - before if not n.endswith(".tmp")}:
            landing["trigger"] = "new checkpoint file"
            break
        if mode == "result" and (pop / "result.json").exists():
          landing["trigger"] = "worker wrote its result"
          break
    time.sleep(0.001 if mode == "checkpoint" else 0.02)
  if proc.poll() is not None:
    landing["landed"] = "sweep had already exited"
    return landing
  os.killpg(proc.pid, signal.SIGKILL)
  proc.wait()
  landing["t"] = round(time.monotonic() - t0, 2)
  if pop is not None:
    names = _ckpt_names(pop)
    steps = [int(n[5:-5]) for n in names if n.startswith("ckpt-") and n.endswith(".ckpt")]
    landing.update(pop=pop.name, newest_checkpoint=max(steps, default=None))
    landing["tmp_left"] = sorted(n for n in names if n.endswith(".tmp"))
  return landing


def test_kill_loop_finishes_every_run_once_bit_exact(reference, spec_file, tmp_path):
  ref_out, ref_table = reference
  out = tmp_path / "sweep"
  log_path = tmp_path / "log.txt"
  rng = random.Random(20261213)
  modes = ["train", "checkpoint", "startup", "train", "result", "checkpoint"]
  landings = []
  for mode in modes:
    with open(log_path, "ab") as f:
      proc = subprocess.Popen(
        _cmd(spec_file, out), stdout=f, stderr=subprocess.STDOUT, start_new_session=True
      )
    try:
      landings.append(_kill_when(proc, out, mode, rng))
    finally:
      if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
  print("\nkill landings:\n" + "\n".join(json.dumps(x, sort_keys=True) for x in landings))
  kills = [x for x in landings if "t" in x]
  assert len(kills) >= 5, landings
  assert sum(x["mode"] == "train" and bool(x.get("pop")) for x in kills) >= 2  # mid-training
  assert (
    sum(x["mode"] == "checkpoint" and bool(x.get("trigger")) for x in kills) >= 2
  )  # around checkpoint writes
  rc = _run(_cmd(spec_file, out), log_path)
  assert rc == 0, _log_tail(log_path)

  events = _assert_completed_once(out)
  kinds = [e["kind"] for e in events]
  assert "failure" not in kinds and "failed" not in kinds  # kills of the whole sweep are no failures
  assert kinds.count("interrupted") >= sum(1 for x in kills if x.get("pop"))
  attempts = [a for d in sorted((out / "pops").glob("p*")) for a in sweep.read_attempts(d)]
  print("attempts:\n" + "\n".join(json.dumps(a, sort_keys=True) for a in attempts))
  assert all(a["corrupt_skipped"] == [] for a in attempts)  # no corrupt checkpoint was ever met
  resumed = [a["resumed_from"] for a in attempts if a["resumed_from"] is not None]
  assert any(0 < r < STEPS for r in resumed), resumed  # interrupted populations continued mid-run
  for d in (out / "pops").glob("p*"):
    for _, path in checkpoint.CheckpointManager(d / "run" / "checkpoints", sweep=False).checkpoints():
      checkpoint.verify_checkpoint(path)
  _assert_tables_equal(sweep.read_results(out), ref_table)

  # Rerunning a finished sweep redoes nothing.
  started = kinds.count("started")
  assert _run(_cmd(spec_file, out), log_path) == 0
  led = _ledger(out)
  try:
    assert len(led.events("started")) == started and len(led.events("done")) == 2
  finally:
    led.close()


def test_failed_population_retried_then_failed_and_the_rest_goes_on(reference, spec_file, tmp_path):
  import shutil

  ref_out, ref_table = reference
  out = tmp_path / "sweep"
  # p0001 is complete on disk (its ledger entry lost): it must finish from its final checkpoint at once.
  shutil.copytree(ref_out / "pops" / "p0001", out / "pops" / "p0001")
  # p0000's directory holds p0001's checkpoints: the loop refuses them, every attempt fails.
  shutil.copytree(
    ref_out / "pops" / "p0001" / "run" / "checkpoints", out / "pops" / "p0000" / "run" / "checkpoints"
  )
  log_path = tmp_path / "log.txt"
  rc = _run(_cmd(spec_file, out, "--max-retries", "1", "--workers", "2"), log_path)
  assert rc == 1, _log_tail(log_path)
  led = _ledger(out)
  try:
    p0, p1 = led.populations()
    assert (p0["status"], p0["attempts"], p0["failures"]) == ("failed", 2, 2)
    assert "is of another run" in p0["error"] and "configs" in p0["error"]
    assert (p1["status"], p1["attempts"], p1["failures"]) == ("done", 1, 0)
    runs = {r["run_id"]: r for r in led.runs()}
    assert sum(r["status"] == "failed" and "another run" in r["error"] for r in runs.values()) == 4
    kinds = [e["kind"] for e in led.events() if e["pop_id"] == "p0000"]
    assert [k for k in kinds if k in ("failure", "failed")] == ["failure", "failed"]
  finally:
    led.close()
  assert sweep.read_attempts(out / "pops" / "p0001")[-1]["resumed_from"] == STEPS
  got = sweep.read_results(out)
  keep = [i for i, p in enumerate(ref_table["pop_id"].to_pylist()) if p == "p0001"]
  _assert_tables_equal(got, ref_table.take(keep))


def test_ray_backend_survives_a_killed_worker(reference, spec_file, tmp_path):
  import ray  # noqa: F401 (the dev extra installs it; fail loudly where it is missing)

  ref_out, ref_table = reference
  out = tmp_path / "sweep"
  log_path = tmp_path / "log.txt"
  cmd = _cmd(spec_file, out, "--backend", "ray", "--ray-num-cpus", "2")
  with open(log_path, "ab") as f:
    proc = subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, start_new_session=True)
  killed = None
  try:
    t0 = time.monotonic()
    while proc.poll() is None and killed is None and time.monotonic() - t0 < 300:
      for d in sorted((out / "pops").glob("p*")) if (out / "pops").is_dir() else []:
        att = sweep.read_attempts(d)
        steps = [int(n[5:-5]) for n in _ckpt_names(d) if n.startswith("ckpt-") and n.endswith(".ckpt")]
        if att and steps and 0 < max(steps) < STEPS - 120:  # mid-run, with a checkpoint to resume
          os.kill(att[0]["pid"], signal.SIGKILL)
          killed = (d.name, att[0]["pid"], max(steps))
          break
      time.sleep(0.02)
    assert killed is not None, _log_tail(log_path)
    rc = proc.wait(timeout=400)
  finally:
    if proc.poll() is None:
      os.killpg(proc.pid, signal.SIGKILL)
      proc.wait()
  assert rc == 0, _log_tail(log_path)
  print(f"\nkilled Ray worker pid {killed[1]} of {killed[0]} at checkpoint step {killed[2]}")
  events = _assert_completed_once(out)
  fails = [e for e in events if e["kind"] == "failure"]
  assert [e["pop_id"] for e in fails] == [killed[0]] and "Ray" in json.loads(fails[0]["detail"])["error"]
  att = sweep.read_attempts(out / "pops" / killed[0])
  assert len(att) == 2 and att[1]["pid"] != killed[1]
  assert att[1]["resumed_from"] >= killed[2]  # continued from its checkpoint, not from the start
  assert all(a["corrupt_skipped"] == [] for a in att)
  _assert_tables_equal(sweep.read_results(out), ref_table)
  with sqlite3.connect(out / sweep.LEDGER_NAME) as conn:
    assert conn.execute("SELECT SUM(attempts) FROM populations").fetchone()[0] == 3


def _start_up_s(out, budget: float) -> float:
  """Seconds from the start of the last call's `--stop-after` clock to its worker's first iteration
  (the attempt record follows the trainer's build; task.json holds the deadline)."""
  pops = sorted(Path(out).glob("pops/p*"))
  stop_at = json.loads((pops[0] / "task.json").read_text())["stop_at"]
  return max(sweep.read_attempts(d)[-1]["time"] for d in pops) - (stop_at - budget)


@pytest.fixture(scope="module")
def carried_corun(reference, spec_file, tmp_path_factory):
  """One sweep for the two tests below, as when each call runs on a new machine whose disk goes with
  it: both populations co-run in one worker (`--corun 2`); each call that stops at `--stop-after`
  (exit 3) is followed by packing the sweep folder (`tools.dev.carry`), sending it back in pieces
  of at most 2 files a call, gathering them and unpacking them into a new folder (the next
  machine), and the old one is deleted. Returns (the last folder, the calls' exit codes, the log).

  The calls' deadlines, whatever the CPU: the first (1 s) passes while the worker starts (imports,
  kernel load), so it stops after its first iteration, mid-run; the second is twice the first's
  start-up, so it stops mid-training where training takes longer than start-up (it may also run
  to the end); the third has none. A fixed first budget of 12 s ran the whole grid without a stop
  on an idle CPU, and went mostly to start-up on a slow one.
  """
  from bitterwarp.tools.dev import carry

  tmp = tmp_path_factory.mktemp("carried")
  out, log_path = tmp / "m0" / "sweep", tmp / "log.txt"
  codes, budgets, budget = [], [], 1.0
  for k in range(3):
    stop = ["--stop-after", f"{budget:.1f}"] if budget else []
    codes.append(_run(_cmd(spec_file, out, "--corun", "2", *stop), log_path))
    budgets.append(budget)
    if codes[-1] != 3:
      break
    budget = 2 * _start_up_s(out, budget) if k == 0 else 0
    carry.pack(out, tmp / f"pack{k}", piece_mib=0.5)
    calls = []
    for j in range(100):
      calls.append(tmp / f"call{k}_{j}")
      if carry.send(tmp / f"pack{k}", calls[-1], max_mib=1, max_files=2) == 0:
        break
    got = carry.gather(tuple(calls), "sweep", tmp / f"gathered{k}")
    new = tmp / f"m{k + 1}" / "sweep"
    carry.unpack(got.parent, new)
    shutil.rmtree(out.parent)
    out = new
  print(f"\ncarried co-run sweep: --stop-after {budgets} (0: none), exit codes {codes}")
  return out, codes, log_path


def test_corun_with_stop_after_resumes_to_the_reference_results(reference, carried_corun):
  """Both populations co-run in one worker (`--corun 2`), the call stops at `--stop-after` with
  checkpoints (exit 3, no failure counted), and reruns resume: the results equal the reference's."""
  _, ref_table = reference
  out, codes, log_path = carried_corun
  assert codes[-1] == 0 and 3 in codes, (codes, _log_tail(log_path))
  events = _assert_completed_once(out)
  led = _ledger(out)
  try:
    assert all(p["failures"] == 0 for p in led.populations())
    workers = {p["worker"] for p in led.populations()}
  finally:
    led.close()
  assert len(workers) == 1, workers  # one slot ran both populations
  assert any(e["kind"] == "requeued" and "deadline" in (e["detail"] or "") for e in events)
  _assert_tables_equal(sweep.read_results(out), ref_table)


def test_sweep_carried_between_machines_resumes_to_the_reference_results(reference, carried_corun):
  """The sweep of `carried_corun`, carried to a new folder after every call that stopped: the runs
  resume from the carried checkpoints, and the results equal the reference's."""
  _, ref_table = reference
  out, codes, log_path = carried_corun
  assert codes[-1] == 0 and 3 in codes, (codes, _log_tail(log_path))
  assert out.parent.name == f"m{len(codes) - 1}"  # the last call ran in the last carried folder
  _assert_completed_once(out)
  pops = sorted((out / "pops").glob("p*"))
  resumed = [a["resumed_from"] for d in pops for a in sweep.read_attempts(d) if a["resumed_from"] is not None]
  assert any(0 < r < STEPS for r in resumed), resumed  # continued mid-run from carried checkpoints
  _assert_tables_equal(sweep.read_results(out), ref_table)


def test_corun_worker_reports_a_population_it_cannot_build_and_runs_the_rest(tmp_path):
  """A co-run bundle where one population's directory holds another run's checkpoint: that one
  gets its error, the other trains to the end and returns its results."""
  import dataclasses

  loop = {"eval_episodes": 1, "overest_states": 0, "episode_len": 15, "hidden": (16, 16),
          "batch_size": 16, "checkpoint_interval": 30, "replay_capacity": 500, "metric_batch": 32,
          "tensorboard": False}  # fmt: skip
  spec = _spec(steps=60, loop=loop)

  def task(pop_id, seeds):
    tc = dataclasses.asdict(sweep.train_config(spec, "cartpole-swingup", 1, ("none+none+none",), seeds))
    tc.pop("out_dir")
    tc.pop("name")
    return {"pop_id": pop_id, "train_config": tc}

  good, bad = tmp_path / "good", tmp_path / "bad"
  sweep.run_population(task("bad", (7,)), bad)  # leaves a checkpoint of seeds (7,) in bad/run
  out = sweep.run_populations([task("good", (0, 1)), task("bad", (8,))], [good, bad])
  assert isinstance(out[1], ValueError) and "another run" in str(out[1])
  data, info = out[0]
  assert len(data) > 0 and info["stopped"] == {}
  for d in (good, bad):  # both locks were released
    sweep._DirLock(d / "worker.lock").release()


def test_spec_hash_of_earlier_ledgers_still_matches():
  """Ledgers written before `overlap_updates` and `tf32_matmuls` existed hold these spec hashes
  (computed by the code of commit 9b25f26): the same specs must hash the same, so those sweeps
  resume; setting a new option is another spec."""
  s = sweep.SweepSpec(
    configs=("none+none+none", "cdq+ln+res"),
    tasks=("hopper-hop",),
    seeds=(0, 1),
    steps=20000,
    eval_interval=2000,
  )
  assert sweep.spec_hash(s) == "3ac8eeeff74b2feb"
  raw = {"configs": ["none+none+none"], "tasks": ["cartpole-swingup"], "steps": 5000, "eval_interval": 500}
  s2 = sweep.spec_from_dict({**raw, "loop": {"hidden": [64, 64], "compile_update": True}})
  assert sweep.spec_hash(s2) == "e6fd308f0cdb8527"
  for option in ("overlap_updates", "tf32_matmuls"):
    other = sweep.spec_from_dict({**raw, "loop": {"hidden": [64, 64], "compile_update": True, option: True}})
    assert sweep.spec_hash(other) != sweep.spec_hash(s2), option
  # Where the validation worlds live changes no number: not part of the hash.
  same = sweep.spec_from_dict(
    {**raw, "loop": {"hidden": [64, 64], "compile_update": True, "shared_val_world": False}}
  )
  assert sweep.spec_hash(same) == sweep.spec_hash(s2)


def test_sweep_written_before_the_study_package_resumes(tmp_path):
  """tests/data/sweep_before_study: a sweep that the code of commit 28d59dd (sweep.py still in
  trainer/) stopped at env step 8 with a checkpoint. Today's code resumes it from that checkpoint
  to the end: the ledger, task.json and the checkpoint all still read."""
  src = Path(__file__).parent / "data" / "sweep_before_study"
  out = tmp_path / "run"
  shutil.copytree(src / "run", out)
  rc = _run(_cmd(src / "spec.toml", out), tmp_path / "log.txt")
  assert rc == 0, _log_tail(tmp_path / "log.txt")
  led = _ledger(out)
  try:
    assert [r["status"] for r in led.runs()] == ["done", "done"]
  finally:
    led.close()
  attempts = sweep.read_attempts(out / "pops" / "p0000")
  assert attempts[0]["resumed_from"] is None  # the first attempt, written before the move
  assert attempts[-1]["resumed_from"] is not None, attempts[-1]  # resumed, not restarted from 0
  table = sweep.read_results(out)
  assert table.num_rows == 2 * 4  # 2 runs x evaluation points at 80, 160, 240, 320
  assert sorted(set(table["env_steps"].to_pylist())) == [80, 160, 240, 320]


def _sigint_stops(out) -> set[tuple[str, int]]:
  """(population, env step) of each "SIGINT at env step" line in the workers' logs (a co-run
  worker logs in its first population's)."""
  stops = set()
  for log_file in sorted(Path(out).glob("pops/*/worker.log")):
    for ln in log_file.read_text().splitlines():
      if ": SIGINT at env step " in ln:
        stops.add((ln.split()[1].rstrip(":"), int(ln.split("at env step ")[1].split(":")[0])))
  return stops


def _ctrl_c(spec_file, out, log_path, extra, ready) -> set[tuple[str, int]]:
  """Starts the sweep, waits for `ready(out)`, sends Ctrl-C (SIGINT to the driver's process group, as
  a terminal sends it) and checks what follows: each worker checkpoints at its current step and
  logs so, the driver exits 130 with the command that resumes, no failure is counted. Returns the
  (population, step) stops of this call."""
  before = _sigint_stops(out)
  size = log_path.stat().st_size if log_path.exists() else 0
  with open(log_path, "ab") as f:
    proc = subprocess.Popen(
      _cmd(spec_file, out, *extra), stdout=f, stderr=subprocess.STDOUT, start_new_session=True
    )
  try:
    t0 = time.monotonic()
    while not ready(out):
      assert proc.poll() is None, _log_tail(log_path)
      assert time.monotonic() - t0 < 300
      time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGINT)
    assert proc.wait(timeout=180) == 130, _log_tail(log_path)
  finally:
    if proc.poll() is None:
      os.killpg(proc.pid, signal.SIGKILL)
      proc.wait()
  text = log_path.read_bytes()[size:].decode(errors="replace")
  assert (
    "bitterwarp-sweep: SIGINT: running populations checkpointed and stopped; resume with: bitterwarp-sweep "
    in text
  )
  assert "Traceback" not in text
  stops = _sigint_stops(out) - before
  for pop, step in stops:
    assert f"ckpt-{step:012d}.ckpt" in _ckpt_names(out / "pops" / pop)  # the checkpoint of the signal's step
  assert {pop for pop, _ in stops} == {"p0000", "p0001"} and all(0 < s < STEPS for _, s in stops), stops
  led = _ledger(out)
  try:
    assert all(p["failures"] == 0 and p["status"] != "running" for p in led.populations())
  finally:
    led.close()
  return stops


def _newest_steps(out) -> dict[str, int]:
  """The env step of each population's newest checkpoint (populations with one)."""
  steps: dict[str, int] = {}
  for p in Path(out).glob("pops/*/run/checkpoints/ckpt-*.ckpt"):
    pop = p.parents[2].name
    steps[pop] = max(steps.get(pop, 0), int(p.name[5:-5]))
  return steps


def test_ctrl_c_checkpoints_the_workers_then_resumes_to_the_reference_results(reference, spec_file, tmp_path):
  """Ctrl-C mid-run, twice: first while one worker co-runs both populations (`--corun 2`), then,
  resumed, while each population has a worker of its own (`--workers 2`); each time every worker
  checkpoints at its current step and exits 130 (`_ctrl_c`). The rerun ends at the reference results."""
  ref_out, ref_table = reference
  out, log_path = tmp_path / "sweep", tmp_path / "log.txt"
  # Both populations are training: each has a checkpoint.
  first = _ctrl_c(spec_file, out, log_path, ["--corun", "2"], lambda o: len(_newest_steps(o)) == 2)
  at = dict(first)
  # Both resumed populations have trained past where they stopped.
  later = lambda o: all(_newest_steps(o).get(p, 0) > s for p, s in at.items())  # noqa: E731
  second = _ctrl_c(spec_file, out, log_path, ["--workers", "2"], later)
  assert all(s > at[p] for p, s in second), (first, second)
  pids = {p: [a["pid"] for a in sweep.read_attempts(out / "pops" / p)] for p in ("p0000", "p0001")}
  assert pids["p0000"][0] == pids["p0001"][0] and pids["p0000"][1] != pids["p0001"][1], pids  # one, then two
  assert _run(_cmd(spec_file, out, "--workers", "2"), log_path) == 0, _log_tail(log_path)
  _assert_tables_equal(sweep.read_results(out), ref_table)


def test_former_module_names_are_the_moved_modules():
  """`bitterwarp.trainer.sweep` and `.report` (before trainer/study/) name the moved modules, and a
  worker started under the former name by an earlier driver runs the moved worker."""
  from bitterwarp.trainer import report as old_report
  from bitterwarp.trainer import sweep as old_sweep
  from bitterwarp.trainer.study import report as new_report

  assert old_sweep is sweep and old_report is new_report
  # The former entry point runs the moved module's (here: its usage line, given no worker).
  proc = subprocess.run(
    [sys.executable, "-m", "bitterwarp.trainer.sweep"], capture_output=True, text=True, timeout=120
  )
  assert proc.returncode != 0 and "usage: python -m bitterwarp.trainer.study.sweep worker" in proc.stderr

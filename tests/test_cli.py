"""The command-line front of bitterwarp-train and bitterwarp-sweep: defaults, flag names, help,
start-up output, the progress line, signals, the sweep's status and dry run, one-line errors.

The signal test runs a tiny CPU run (cartpole-swingup, 16-16 networks, 20-step episodes) in a
subprocess, interrupts it with SIGINT and then SIGTERM, and resumes it to the end.
"""

import io
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from bitterwarp.tools import _cli
from bitterwarp.tools import report as report_cli
from bitterwarp.tools import sweep as sweep_cli
from bitterwarp.tools import train as train_cli
from bitterwarp.trainer import checkpoint, config, loop, sweep
from bitterwarp.trainer.loop import TrainConfig, Trainer

REPO = Path(__file__).resolve().parents[1]

# A tiny run: 2 worlds, 20-step episodes, an evaluation point every 80 steps (5 in all: fewer than
# the report scores, hence --allow-few-evals). The signal test stops it after the first point
# (SIGINT) and after the next (SIGTERM), then resumes it to the end.
TINY_STEPS = 400
TINY = [
  "--task", "cartpole-swingup", "--configs", "none+none+none", "--seeds", "0",
  "--total-steps", str(TINY_STEPS), "--worlds-per-agent", "2", "--random-steps", "40",
  "--eval-interval", "80", "--eval-episodes", "1", "--overest-states", "0", "--episode-len", "20",
  "--hidden", "16", "16", "--batch-size", "16", "--metric-batch", "32", "--log-interval", "80",
  "--checkpoint-interval", "100000", "--device", "cpu", "--val-every", "4", "--allow-few-evals",
]  # fmt: skip


def _tiny_cfg(out, **kw):
  base = dict(
    task="cartpole-swingup", configs=("none+none+none",), seeds=(0,), total_steps=240, worlds_per_agent=2,
    random_steps=40, eval_interval=40, eval_episodes=1, overest_states=0, episode_len=20, hidden=(16, 16),
    batch_size=16, metric_batch=32, log_interval=40, checkpoint_interval=80, device="cpu", val_every=4,
    out_dir=str(out), progress=False,
  )  # fmt: skip
  base.update(kw)
  return TrainConfig(**base)


def _scalars(tb_dir, tag):
  from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

  acc = EventAccumulator(str(tb_dir), size_guidance={"scalars": 0})
  acc.Reload()
  return [e.step for e in acc.Scalars(tag)]


# ---------------------------------------------------------------------------------------------
# Defaults, names, help (no training)
# ---------------------------------------------------------------------------------------------


def test_train_defaults_are_the_study_and_the_demo_a_preset(tmp_path):
  args = train_cli.parse(["--task", "hopper-hop"])
  study = args.train
  assert (study.worlds_per_agent, study.hidden, study.batch_size, study.val_every) == (1, (256, 256), 256, 1)
  assert (study.total_steps, study.eval_interval, study.random_steps) == (1_000_000, 10_000, 10_000)
  assert study.departures() == []
  # TrainConfig's copies of the SAC values come from SACConfig; departures compare with them.
  sac = config.SACConfig()
  assert (study.hidden, study.batch_size, study.random_steps, study.replay_ratio) == (
    sac.hidden, sac.batch_size, sac.random_steps, sac.replay_ratio,
  )  # fmt: skip
  demo = train_cli.parse(["--preset", "demo", "--hidden", "32", "32"]).train
  assert demo.task == "cartpole-swingup" and demo.worlds_per_agent == 4 and demo.hidden == (32, 32)
  assert any(d.startswith("worlds_per_agent=4") for d in demo.departures())
  with pytest.raises(ValueError, match="unknown --preset 'tiny'"):
    train_cli.parse(["--preset", "tiny"])


def test_train_takes_config_patterns():
  cfg = train_cli.parse(["--configs", "*+ln+res", "none+none+none", "--task", "hopper-hop"]).train
  assert cfg.configs == ("none+ln+res", "cdq+ln+res", "top+ln+res", "gpl+ln+res", "none+none+none")
  assert TrainConfig(configs=("cdq+*+res",)).configs == tuple(f"cdq+{n}+res" for n in config.NETWORK_CHOICES)
  with pytest.raises(ValueError, match="matches none of the 80 configs"):
    TrainConfig(configs=("*+bn+*",))


def test_sweep_takes_train_flag_names_and_warns_on_the_old_ones(tmp_path, capsys):
  out = tmp_path / "s"
  common = ["--configs", "none+none+none", "--seeds", "0", "--out", str(out), "--dry-run"]
  new = ["--task", "hopper-hop", "--replay-ratio", "2", "16", "--total-steps", "200000", *common]
  assert sweep_cli.main(new) == 0
  got_new = capsys.readouterr()
  assert "deprecated" not in got_new.err
  old = ["--tasks", "hopper-hop", "--rr", "2", "16", "--steps=200000", *common]
  assert sweep_cli.main(old) == 0
  got_old = capsys.readouterr()
  for flag, name in (("--tasks", "--task"), ("--rr", "--replay-ratio"), ("--steps", "--total-steps")):
    assert f"bitterwarp-sweep: warning: {flag} is deprecated, use {name}" in got_old.err
  assert got_old.out == got_new.out and "hopper-hop rr16 P=1" in got_new.out
  assert not out.exists()  # a dry run writes nothing


def test_help_shows_the_program_name_and_the_description(capsys):
  for cli, prog, example in (
    (train_cli, "bitterwarp-train", "bitterwarp-train --preset demo"),
    (sweep_cli, "bitterwarp-sweep", "bitterwarp-sweep --spec grid.toml --out runs/study --dry-run"),
  ):
    with pytest.raises(SystemExit) as e:
      cli.main(["--help"])
    assert e.value.code == 0
    text = capsys.readouterr().out
    assert text.startswith(f"usage: {prog} "), text[:200]
    assert example in text and "tools/" not in text.splitlines()[0]


@pytest.mark.parametrize("module", ["bench", "profile"])
def test_bench_and_profile_print_each_default_once(module):
  env = dict(os.environ, PYTHONPATH=str(REPO), COLUMNS="200")
  cmd = [sys.executable, "-m", f"tools.{module}", "--help"]
  text = subprocess.run(
    cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=120, check=True
  ).stdout
  flat = " ".join(text.replace("│", " ").split())
  assert "(default: Warp's preferred device)" in flat
  for line in flat.split(" --"):
    assert line.count("(default:") <= 1, line


def test_bare_sweep_requires_a_spec_or_tasks(tmp_path, capsys):
  out = tmp_path / "never"
  assert sweep_cli.main(["--out", str(out), "--dry-run"]) == 2
  err = capsys.readouterr().err
  assert "usage: bitterwarp-sweep --spec FILE" in err and "give a spec (--spec grid.toml) or the tasks" in err
  assert not out.exists()


def test_dry_run_gives_memory_and_an_h100_estimate(tmp_path, capsys):
  argv = ["--task", "hopper-hop", "--configs", "none+none+none", "cdq+ln+res", "--seeds", "0", "1"]
  assert sweep_cli.main([*argv, "--out", str(tmp_path / "s"), "--dry-run", "--memory-gb", "80"]) == 0
  out = capsys.readouterr().out
  spec = sweep.SweepSpec(configs=("none+none+none", "cdq+ln+res"), tasks=("hopper-hop",), seeds=(0, 1))
  plan = sweep.PopulationPlan("hopper-hop", 2, ("none+none+none", "cdq+ln+res"), (0, 1))
  mem = 4 * (sweep.agent_bytes(spec, "hopper-hop") + sweep.learner_bytes(spec, "hopper-hop"))
  t = sweep_cli.estimate_seconds(plan, spec)
  assert f"memory {sweep.fmt_bytes(mem)}; about {sweep_cli._fmt_s(t)} on one H100" in out
  assert "docs/benchmarks.md, 2026-12-21" in out
  # The estimate follows the measured rates: P = 10 at RR 2 runs at docs/benchmarks.md's 4.811 ms
  # per policy iteration, plus the random phase and 100 evaluation points.
  p10 = sweep.PopulationPlan("hopper-hop", 2, ("none+none+none",), tuple(range(10)))
  want = (10_000 * 1.85 + 990_000 * 4.811) / 1e3 + 100 * 6.1
  np.testing.assert_allclose(sweep_cli.estimate_seconds(p10, spec), want, rtol=1e-9)
  p10_rr16 = sweep.PopulationPlan("hopper-hop", 16, ("none+none+none",), tuple(range(10)))
  want16 = (10_000 * 1.85 + 990_000 * (4.811 - 2.644 + 8 * 2.644)) / 1e3 + 100 * 6.1  # updates x 8
  np.testing.assert_allclose(sweep_cli.estimate_seconds(p10_rr16, spec), want16, rtol=1e-9)


# ---------------------------------------------------------------------------------------------
# One-line errors (exit 2, nothing built)
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
  "argv, message",
  [
    (["--workers", "-1"], "--workers must be >= 0, got -1"),
    (["--corun", "0"], "--corun must be >= 1, got 0"),
    (["--max-retries", "-1"], "--max-retries must be >= 0, got -1"),
    (["--eval-interval", "500000"], "give 2 evaluation point(s) per agent; the report scores the mean of"),
    (["--loop.device", "cuda"], "--loop.device cuda: no CUDA GPU is visible here"),
  ],
)  # fmt: skip
def test_sweep_bad_values_are_one_line_errors(argv, message, tmp_path, capsys):
  if "cuda" in argv and _cuda_here():
    pytest.skip("a CUDA GPU is visible")
  out = tmp_path / "never"
  assert sweep_cli.main(["--task", "hopper-hop", "--out", str(out), *argv]) == 2
  err = capsys.readouterr().err
  assert message in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err
  assert not out.exists()


def _cuda_here() -> bool:
  import torch

  return torch.cuda.is_available()


def test_train_bad_input_is_one_line_errors(tmp_path, capsys):
  afile = tmp_path / "afile"
  afile.write_text("x")
  cases = [
    (["--out-dir", str(afile)], f"--out-dir {afile}: {afile} is a file, not a folder"),
    (["--out-dir", str(afile / "run")], "is a file, not a folder"),
    (["--eval-interval", "200000"], "give 5 evaluation point(s) per agent; the report scores the mean of"),
  ]  # fmt: skip
  if not _cuda_here():
    cases.append(
      (["--device", "cuda", "--out-dir", str(tmp_path / "r")], "--device cuda: no CUDA GPU is visible")
    )
  for argv, message in cases:
    assert train_cli.main(argv) == 2, argv
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
  assert not (tmp_path / "r").exists()
  # The few-points check has a way out for probes.
  assert train_cli.parse(["--eval-interval", "200000", "--allow-few-evals"]).train.eval_interval == 200000


def test_report_bad_input_is_one_line_errors(tmp_path, capsys):
  empty = tmp_path / "empty"
  empty.mkdir()
  text = tmp_path / "rows.parquet"
  text.write_text("not parquet")
  for argv, message in (
    ([str(empty)], "holds no Parquet files"),
    ([str(text)], "is not a Parquet file"),
    ([str(empty), "--baseline", "none+bn+none"], "holds no Parquet files"),
  ):
    with pytest.raises(SystemExit) as e:
      report_cli.main([*argv, "--out", str(tmp_path / "rep")])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1
  args = report_cli.Args(results=(text,), baseline="none+bn+none")
  text.write_bytes(b"PAR1")
  assert "--baseline: invalid config name 'none+bn+none'" in report_cli._input_error(args)


# ---------------------------------------------------------------------------------------------
# The loop: progress line, TensorBoard on resume, every checkpoint corrupt
# ---------------------------------------------------------------------------------------------


def test_eta_is_not_extrapolated_from_the_random_phase():
  from tqdm import tqdm

  f = io.StringIO()
  bar = tqdm(total=1000, file=f, mininterval=0, miniters=1)
  loop._random_phase_bar(bar)
  for _ in range(10):  # random steps: fast
    time.sleep(0.01)
    bar.update(50)
  line = f.getvalue().split("\r")[-1]
  assert "random phase: ETA after it" in line and "<" not in line  # tqdm's "elapsed<remaining"
  loop._policy_phase_bar(bar)
  time.sleep(0.2)
  bar.update(10)  # policy steps: 50 per second
  d = bar.format_dict
  assert 10 / 0.4 < d["rate"] < 10 / 0.2 + 1e-9
  remaining = (d["total"] - d["n"]) / d["rate"]
  assert remaining > 490 / 50 * 0.5  # random-phase rate (~5,000/s) would give ~0.1 s
  assert "<" in f.getvalue().split("\r")[-1]
  bar.close()


def test_resume_keeps_the_evaluation_point_at_the_resume_step(tmp_path):
  out = tmp_path / "run"
  Trainer(_tiny_cfg(out)).run(until=120)  # a checkpoint at 120, after the evaluation at 120
  t = Trainer(_tiny_cfg(out))
  assert t.resumed_from == 120
  t.run()
  tag = "eval/return/none+none+none/seed0"
  assert _scalars(out / "tb", tag) == [40, 80, 120, 160, 200, 240]


def test_every_checkpoint_corrupt_is_said_purged_and_logged_once(tmp_path, caplog):
  out = tmp_path / "run"
  Trainer(_tiny_cfg(out)).run(until=160)
  ckpts = checkpoint.CheckpointManager(out / "checkpoints", sweep=False).checkpoints()
  assert len(ckpts) == 2
  for _, p in ckpts:
    data = bytearray(p.read_bytes())
    data[-10] ^= 0xFF
    p.write_bytes(bytes(data))
  with caplog.at_level("WARNING"):
    t = Trainer(_tiny_cfg(out))
  assert t.resumed_from is None and t.purged
  assert "every checkpoint in" in caplog.text and "starts again from env step 0" in caplog.text
  assert sorted(p.name for p in (out / "checkpoints" / "corrupt").iterdir()) == [p.name for _, p in ckpts]
  assert not (out / "metrics.parquet").exists()
  t.run()
  tag = "eval/return/none+none+none/seed0"
  assert _scalars(out / "tb", tag) == [40, 80, 120, 160, 200, 240]  # each point once


# ---------------------------------------------------------------------------------------------
# Signals: a train run checkpoints and names the command that resumes
# ---------------------------------------------------------------------------------------------


def _wait_for(pred, proc, timeout=240):
  t0 = time.monotonic()
  while not pred():
    assert proc.poll() is None, proc.communicate()
    assert time.monotonic() - t0 < timeout
    time.sleep(0.05)


def test_train_checkpoints_on_sigint_and_sigterm_then_resumes(tmp_path):
  out = tmp_path / "run"
  env = dict(os.environ, PYTHONPATH=str(REPO))
  env.pop("MUJOCO_GL", None)
  cmd = [sys.executable, "-m", "tools.train", *TINY, "--out-dir", str(out), "--no-progress"]
  parquet = out / "metrics.parquet"
  steps = []
  for sig, code in ((signal.SIGINT, 130), (signal.SIGTERM, 143)):
    before = parquet.stat().st_mtime_ns if parquet.exists() else 0
    proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    _wait_for(lambda b=before: parquet.exists() and parquet.stat().st_mtime_ns != b, proc)
    proc.send_signal(sig)
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == code, stderr
    line = [ln for ln in stderr.splitlines() if "resume with:" in ln]
    assert len(line) == 1 and line[0].startswith(f"bitterwarp-train: {sig.name} at env step "), stderr
    assert line[0].endswith("resume with: bitterwarp-train " + " ".join(cmd[3:])), line[0]
    assert "Traceback" not in stderr and "KeyboardInterrupt" not in stderr
    step = int(line[0].split("at env step ")[1].split(":")[0])
    ckpt = checkpoint.CheckpointManager(out / "checkpoints", sweep=False).checkpoints()[-1]
    assert ckpt[0] == step and 0 < step < TINY_STEPS  # the checkpoint at the signal's (none is scheduled)
    steps.append(step)
    # The quiet start: one device line, none of Warp's, absl's or GLFW's noise on a CPU machine.
    assert "device: cpu" in stdout.splitlines()[0]
    for noise in ("CUDA driver", "absl", "DISPLAY", "GLFWError"):
      assert noise not in stderr + stdout, noise
    if sig == signal.SIGINT:
      assert f"run directory: {out.resolve()}" in stdout
    else:
      assert f"resumed from env step {steps[0]} in {out.resolve()}" in stdout
  proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
  assert proc.returncode == 0, proc.stderr
  assert f"resumed from env step {steps[1]}" in proc.stdout and steps[1] > steps[0]
  tag = "eval/return/none+none+none/seed0"
  assert _scalars(out / "tb", tag) == list(range(80, TINY_STEPS + 1, 80))  # every point once, resumed too


# ---------------------------------------------------------------------------------------------
# The sweep: a dead driver, corrupt checkpoints in the driver's output
# ---------------------------------------------------------------------------------------------


def _ledger_with_a_running_population(out):
  spec = sweep.SweepSpec(
    tasks=("cartpole-swingup",),
    seeds=(0,),
    steps=200,
    eval_interval=20,
    loop=sweep.LoopSettings(random_steps=10),
  )
  runs, _ = sweep.validate(spec)
  plans = sweep.pack(runs, spec, 10**12)
  out.mkdir()
  led = sweep.Ledger(out / sweep.LEDGER_NAME)
  try:
    (pop_id,) = led.add(spec, plans)
    led.start(pop_id, "host:cpu#0")
  finally:
    led.close()
  return pop_id


def test_status_tells_a_dead_driver_from_a_live_one(tmp_path, capsys):
  out = tmp_path / "s"
  pop_id = _ledger_with_a_running_population(out)
  lock = sweep._DirLock(out / sweep.LOCK_NAME)  # a live driver holds the lock
  try:
    assert sweep.driver_alive(out) == f"{os.getpid()} {os.uname().nodename}"
    live = sweep.status_table(out)
  finally:
    lock.release()
  assert f"{pop_id} " in live and " running " in live and "(driver " in live
  # The driver died (its lock went with it): the population it ran is dead, not running.
  assert sweep.driver_alive(out) is None
  assert sweep_cli.main(["--out", str(out), "--status"]) == 0
  dead = capsys.readouterr().out
  row = [ln for ln in dead.splitlines() if ln.startswith(pop_id)][0]
  assert " dead " in row and " running " not in row
  assert "no driver is running (1 were running when it died: rerun the sweep to resume them)" in dead


def test_driver_reports_corrupt_checkpoints_its_workers_skipped(tmp_path):
  out = tmp_path / "s"
  d = sweep.pop_dir(out, "p0001")
  d.mkdir(parents=True)
  msg = "skipping corrupt checkpoint: ckpt-000000000080.ckpt: payload SHA-256 mismatch"
  sweep._append_line(d / "attempts.jsonl", {"pid": 1, "corrupt_skipped": []})
  sweep._append_line(d / "attempts.jsonl", {"pid": 2, "corrupt_skipped": [msg]})

  class Bar:
    lines: list = []

    def write(self, m):
      self.lines.append(m)

  bar, seen = Bar(), {}
  sweep._report_attempts(out, "p0001", seen, bar)
  sweep._report_attempts(out, "p0001", seen, bar)  # said once
  assert bar.lines == [f"population p0001: {msg}"] and seen == {"p0001": 2}


def test_quiet_start_helpers(tmp_path):
  assert _cli.rename_deprecated(["--rr=2", "--x", "--rr"], {"--rr": "--replay-ratio"}, "p") == [
    "--replay-ratio=2", "--x", "--replay-ratio",
  ]  # fmt: skip
  _cli.check_out_dir(tmp_path / "new" / "deeper", "--out")  # a folder yet to be made is fine
  assert json.loads(json.dumps(sweep_cli.DEPRECATED))["--steps"] == "--total-steps"

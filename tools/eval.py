"""bitterwarp-eval: evaluate a trained run's agents from its newest checkpoint, and watch one.

    bitterwarp-eval runs/demo                              # every agent, 10 episodes each
    bitterwarp-eval runs/demo --configs cdq+ln+res --seeds 0 --episodes 20
    bitterwarp-eval runs/demo --agents 1 --video agent1.mp4 --still agent1.png

Loads the run's newest valid checkpoint (`RUN_DIR/checkpoints`), rebuilds its `Trainer` from the
configuration saved there and restores it, then runs `--episodes` evaluation episodes of every
agent's deterministic policy (tanh of the actor's mean), as the run's own evaluation points do
(`trainer.evaluator.Evaluator`, without the overestimation rollouts). Prints one row per chosen
agent (return mean and std over the episodes, and the success rate on MetaWorld) and writes the
rows as Parquet (`--out`, default RUN_DIR/eval.parquet). The run directory is only read. With
`--seed` the run's own evaluation seed (env_seed + 2 + the point's index) and its episode count,
the returns are those of the run's evaluation point at the checkpoint's step.

From Python, `load_trainer` gives the restored `Trainer` (built from the checkpoint's saved
`TrainConfig` in a scratch directory, then `load_state_dict`); its `evaluate()` runs the run's next
evaluation point, with every metric of the study:

    from bitterwarp.tools.eval import load_trainer
    trainer, step = load_trainer("runs/demo")
    rows = trainer.evaluate()

`--video out.mp4` renders one episode of the first chosen agent with MuJoCo's renderer
(`mujoco.Renderer`, offscreen). The OpenGL backend comes from MUJOCO_GL when it is set to egl or
osmesa; unset, EGL on a GPU machine and OSMesa (software) on a CPU one, whichever of the two has
its library installed (Debian: libegl1, libosmesa6). Writing .mp4 needs the `video` extra
(`pip install 'bitterwarp[video]'`: imageio and imageio-ffmpeg); .gif needs imageio alone.
"""

from __future__ import annotations

import contextlib
import ctypes.util
import dataclasses
import os
import pathlib
import sys
import tempfile
from collections.abc import Sequence
from typing import Annotated

import numpy as np
import tyro

DEFAULT_OUT = "eval.parquet"


@dataclasses.dataclass(frozen=True)
class Args:
  run_dir: Annotated[pathlib.Path, tyro.conf.Positional]
  """The run directory (bitterwarp-train's runs/<name>, or a sweep population's pops/<id>/run)."""
  agents: tuple[int, ...] = ()
  """Agents by index (the `agent` column of metrics.parquet); default: all."""
  configs: tuple[str, ...] = ()
  """Only agents of these configurations."""
  seeds: tuple[int, ...] = ()
  """Only agents of these seeds."""
  episodes: int = 10
  """Evaluation episodes per agent."""
  seed: int = 0
  """Seed of the episodes' initial states (the run's own evaluation point i used env_seed + 2 + i)."""
  out: pathlib.Path | None = None
  """Parquet file of the rows (default: RUN_DIR/eval.parquet)."""
  device: str = ""
  """Device to evaluate on (default: the run's own)."""
  video: pathlib.Path | None = None
  """Render one episode of the first chosen agent to this file (.mp4 or .gif)."""
  still: pathlib.Path | None = None
  """Also save one frame of that episode (the middle one) as a PNG."""
  video_steps: int = 0
  """Control steps to render (0: the whole episode)."""
  width: int = 480
  """Frame width in pixels."""
  height: int = 360
  """Frame height in pixels."""
  camera: str = ""
  """Camera name or index (default: the model's first camera, else a free camera)."""
  fps: float = 0.0
  """Frames per second of the video (0: real time, one frame per control step)."""


class EvalError(ValueError):
  """Bad input to bitterwarp-eval; the message says what to fix."""


# ---------------------------------------------------------------------------------------------
# Loading and evaluating
# ---------------------------------------------------------------------------------------------


def load_trainer(run_dir: str | os.PathLike, device: str = "", scratch: str | os.PathLike | None = None):
  """The run's `Trainer`, restored from its newest valid checkpoint; (trainer, checkpoint step).

  The trainer writes nothing to `run_dir`: its own directory is `scratch` (a temporary one if None),
  so a run still training there is not disturbed.
  """
  from bitterwarp.trainer import checkpoint
  from bitterwarp.trainer.loop import TrainConfig, Trainer

  run_dir = pathlib.Path(run_dir)
  if not run_dir.is_dir():
    raise EvalError(f"no run at {run_dir}: pass the directory that bitterwarp-train wrote (runs/<name>)")
  found = checkpoint.load_latest(run_dir / "checkpoints", map_location="cpu")
  if found is None:
    raise EvalError(f"no valid checkpoint in {run_dir / 'checkpoints'}: the run has not saved one yet")
  step, sd = found
  fields = {f.name for f in dataclasses.fields(TrainConfig)}
  saved = {k: tuple(v) if isinstance(v, list) else v for k, v in sd["config"].items() if k in fields}
  if device:
    saved["device"] = device
  sd = {**sd, "config": {**sd["config"], "device": saved["device"]}}
  scratch = scratch or tempfile.mkdtemp(prefix="bitterwarp-eval-")
  cfg = TrainConfig(**{**saved, "out_dir": str(scratch), "progress": False, "tensorboard": False})
  trainer = Trainer(cfg, resume=False)
  trainer.load_state_dict(sd)
  return trainer, step


def choose(trainer, agents=(), configs=(), seeds=()) -> list[int]:
  """Indices of the agents that pass every filter (an empty filter passes all)."""
  P = trainer.P
  bad = [a for a in agents if not 0 <= a < P]
  if bad:
    raise EvalError(f"--agents {bad}: the run has agents 0..{P - 1}")
  known_c = sorted({c for c, _ in trainer.agent_list})
  known_s = sorted({s for _, s in trainer.agent_list})
  for name, want, known in (("configs", configs, known_c), ("seeds", seeds, known_s)):
    missing = [w for w in want if w not in known]
    if missing:
      raise EvalError(f"--{name} {missing}: the run has {', '.join(map(str, known))}")
  out = [
    p
    for p, (c, s) in enumerate(trainer.agent_list)
    if (not agents or p in agents) and (not configs or c in configs) and (not seeds or s in seeds)
  ]
  if not out:
    raise EvalError("no agent matches --agents, --configs and --seeds together")
  return out


def evaluate(trainer, chosen: Sequence[int], episodes: int, seed: int) -> list[dict]:
  """`episodes` evaluation episodes of every agent (batched), as rows of the `chosen` ones."""
  import torch

  from bitterwarp.trainer import evaluator, results_schema

  cfg = trainer.cfg
  ev = evaluator.Evaluator(
    trainer.task,
    [s for _, s in trainer.agent_list],
    episodes,
    0,
    0,
    trainer.device,
    cfg.episode_len or None,
    cfg.sac_config().gamma,
    cfg.cuda_graphs,
  )
  live = torch.from_numpy(~trainer.stopped).to(trainer.device)
  out = ev.run(trainer.population, trainer.groups, 0, live, seed=seed)
  host = {k: v.detach().double().cpu().numpy() for k, v in out.items()}
  steps = trainer.env_steps()
  rows = []
  for p in chosen:
    c, s = trainer.agent_list[p]
    stopped = bool(trainer.stopped[p])
    rows.append({
      "task": cfg.task, "suite": ev.suite, "config": c, "seed": int(s), "agent": p,
      "replay_ratio": cfg.replay_ratio, "run_id": results_schema.run_id(cfg.task, cfg.replay_ratio, c, s),
      "env_steps": int(steps[p]), "stopped": stopped, "episodes": episodes, "eval_seed": seed,
      **{k: float("nan") if stopped else float(host[k][p]) for k in ("return", "return_std", "success")},
    })  # fmt: skip
  return rows


def table(rows: list[dict]) -> str:
  """The rows as a Markdown table."""
  mw = any(r["suite"] == "metaworld" for r in rows)
  head = "| agent | config | seed | env steps | return | std |" + (" success |" if mw else "")
  lines = [head, "|" + "---|" * (head.count("|") - 1)]
  for r in rows:
    line = f"| {r['agent']} | {r['config']} | {r['seed']} | {r['env_steps']:,} | {r['return']:.1f} | "
    line += f"{r['return_std']:.1f} |" + (f" {r['success']:.2f} |" if mw else "")
    lines.append(line + (" stopped" if r["stopped"] else ""))
  return "\n".join(lines)


# ---------------------------------------------------------------------------------------------
# Rendering
# ---------------------------------------------------------------------------------------------

_GL_LIBS = {"egl": "EGL", "osmesa": "OSMesa"}


def gl_backend(gpu: bool) -> str:
  """The offscreen OpenGL backend: MUJOCO_GL if it names egl or osmesa, else EGL on a GPU machine
  and OSMesa on a CPU one, whichever has its library installed (the other one otherwise)."""
  env = os.environ.get("MUJOCO_GL", "").lower().strip()
  if env in _GL_LIBS:
    return env
  order = ("egl", "osmesa") if gpu else ("osmesa", "egl")
  for name in order:
    if ctypes.util.find_library(_GL_LIBS[name]):
      return name
  raise EvalError(
    "no offscreen OpenGL library for --video: install EGL (Debian: libegl1) or OSMesa (libosmesa6)"
  )


@contextlib.contextmanager
def _gl(backend: str):
  """Makes `mujoco.Renderer` use `backend`'s context, whatever MUJOCO_GL was at `import mujoco`."""
  from mujoco.rendering.classic import gl_context

  if backend == "egl":
    from mujoco.egl import GLContext
  else:
    from mujoco.osmesa import GLContext
  saved = getattr(gl_context, "GLContext", None)
  gl_context.GLContext = GLContext
  try:
    yield
  finally:
    gl_context.GLContext = saved


def episode_states(trainer, agent: int, seed: int, steps: int = 0) -> dict[str, np.ndarray]:
  """One evaluation episode of every agent (world p: agent p, keyed as the evaluation's episode 0);
  the physical state of `agent`'s world before each control step: qpos [T, nq], mocap_pos and
  mocap_quat [T, nmocap, ...], and on MetaWorld the episode's goal [3]."""
  import torch

  from bitterwarp.kernels.world import World

  cfg = trainer.cfg
  w = World(
    trainer.task,
    trainer.P,
    device=trainer.device,
    seed=0,
    episode_len=cfg.episode_len or None,
    rng_keys=[s for _, s in trainer.agent_list],
  )
  w.reset(seed=seed)
  T = min(steps or w.episode_len, w.episode_len)
  pop, out = trainer.population, {"qpos": [], "mocap_pos": [], "mocap_quat": []}
  goal = None
  if hasattr(trainer.task, "buffers"):  # MetaWorld: the episode's goal (a site of the model)
    goal = trainer.task.buffers(w).goal.numpy()[agent].copy()
  for _ in range(T):
    out["qpos"].append(w.d.qpos.numpy()[agent].copy())
    out["mocap_pos"].append(w.d.mocap_pos.numpy()[agent].copy())
    out["mocap_quat"].append(w.d.mocap_quat.numpy()[agent].copy())
    with torch.no_grad():
      obs = w.torch.obs.view(trainer.P, 1, -1)
      act = [
        ln.act_deterministic(st, obs[sl])
        for ln, st, sl in zip(pop.learners, pop.states, trainer.groups, strict=True)
      ]
      w.step(torch.cat(act).reshape(trainer.P, -1))
  states = {k: np.stack(v) for k, v in out.items()}
  if goal is not None:
    states["goal"] = goal
  return states


def render(mjm, states: dict[str, np.ndarray], width: int, height: int, camera: str, backend: str):
  """Frames [T, height, width, 3] uint8 of the states (`episode_states`), with `mujoco.Renderer`."""
  import mujoco

  mjm.vis.global_.offwidth = max(mjm.vis.global_.offwidth, width)
  mjm.vis.global_.offheight = max(mjm.vis.global_.offheight, height)
  if "goal" in states:
    sid = mujoco.mj_name2id(mjm, mujoco.mjtObj.mjOBJ_SITE, "goal")
    if sid >= 0:
      mjm.site_pos[sid] = states["goal"]
  cam: int | str = camera if camera and not camera.lstrip("-").isdigit() else int(camera or 0)
  if isinstance(cam, str) and mujoco.mj_name2id(mjm, mujoco.mjtObj.mjOBJ_CAMERA, cam) < 0:
    names = [mjm.camera(i).name for i in range(mjm.ncam)]
    raise EvalError(f"--camera {cam!r}: the model has the cameras {names or 'none'}")
  if isinstance(cam, int) and cam >= mjm.ncam:
    raise EvalError(f"--camera {cam}: the model has {mjm.ncam} camera(s) (-1: a free camera)")
  if mjm.ncam == 0 and not camera:
    cam = -1
  d = mujoco.MjData(mjm)
  with _gl(backend):
    r = mujoco.Renderer(mjm, height=height, width=width)
  frames = []
  try:
    for t in range(len(states["qpos"])):
      d.qpos[:] = states["qpos"][t]
      if mjm.nmocap:
        d.mocap_pos[:] = states["mocap_pos"][t]
        d.mocap_quat[:] = states["mocap_quat"][t]
      mujoco.mj_forward(mjm, d)
      r.update_scene(d, camera=cam)
      frames.append(r.render().copy())
  finally:
    r.close()
  return np.stack(frames)


def check_video_deps(path: pathlib.Path) -> None:
  """Raises EvalError unless the packages that write `path` (.mp4 or .gif) are installed."""
  need = ["imageio"] + (["imageio_ffmpeg"] if path.suffix.lower() == ".mp4" else [])
  for name in need:
    try:
      __import__(name)
    except ImportError:
      raise EvalError(f"--video {path.name} needs {name}: pip install 'bitterwarp[video]'") from None


def write_video(frames: np.ndarray, path: pathlib.Path, fps: float) -> None:
  """Writes frames [T, H, W, 3] as .mp4 (H.264, through imageio-ffmpeg) or .gif."""
  import imageio.v3 as iio

  check_video_deps(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  if path.suffix.lower() == ".gif":
    iio.imwrite(path, frames, duration=1000.0 / fps, loop=0)
  else:
    iio.imwrite(path, frames, fps=fps, codec="libx264", macro_block_size=8)


# ---------------------------------------------------------------------------------------------
# The CLI
# ---------------------------------------------------------------------------------------------


def _check(args: Args) -> None:
  if args.episodes < 1:
    raise EvalError(f"--episodes must be at least 1, got {args.episodes}")
  if args.width < 16 or args.height < 16:
    raise EvalError(f"--width and --height must be at least 16, got {args.width} x {args.height}")
  if args.video is not None and args.video.suffix.lower() not in (".mp4", ".gif"):
    raise EvalError(f"--video {args.video}: give a .mp4 or .gif file")
  if args.still is not None and args.video is None:
    raise EvalError("--still saves a frame of the --video episode: give --video too")


def main(argv: Sequence[str] | None = None) -> int:
  """CLI entry point: prints the table, writes the Parquet rows (and the video); returns the exit code."""
  args = tyro.cli(Args, args=argv, prog="bitterwarp-eval", description=__doc__.split("\n\n")[0])
  try:
    _check(args)
    return _run(args)
  except EvalError as exc:
    print(f"bitterwarp-eval: error: {exc}", file=sys.stderr)
    return 2


def _run(args: Args) -> int:
  import pyarrow as pa
  import pyarrow.parquet as pq

  if args.video is not None:  # before the run's compute: a missing package fails at once
    check_video_deps(args.video)
  with tempfile.TemporaryDirectory(prefix="bitterwarp-eval-") as scratch:
    trainer, step = load_trainer(args.run_dir, args.device, scratch)
    chosen = choose(trainer, args.agents, args.configs, args.seeds)
    print(f"{args.run_dir}: checkpoint at env step {step}, {trainer.cfg.task}, device {trainer.device}")
    rows = evaluate(trainer, chosen, args.episodes, args.seed)
    print(table(rows))
    out = args.out or args.run_dir / DEFAULT_OUT
    out.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_pylist(rows), out)
    print(f"rows: {out}")
    if args.video is not None:
      import torch

      gpu = torch.device(trainer.device).type == "cuda"
      backend = gl_backend(gpu)
      print(f"video: MUJOCO_GL={backend} ({'GPU' if backend == 'egl' and gpu else 'CPU'} rendering)")
      p = chosen[0]
      states = episode_states(trainer, p, args.seed, args.video_steps)
      frames = render(trainer.task.mj_model(), states, args.width, args.height, args.camera, backend)
      dt = trainer.world.mjm.opt.timestep * trainer.world.n_substeps
      write_video(frames, args.video, args.fps or 1.0 / dt)
      c, s = trainer.agent_list[p]
      print(f"video: {args.video} ({len(frames)} frames of agent {p}, {c} seed {s})")
      if args.still is not None:
        import imageio.v3 as iio

        args.still.parent.mkdir(parents=True, exist_ok=True)
        iio.imwrite(args.still, frames[len(frames) // 2])
        print(f"frame: {args.still} (control step {len(frames) // 2})")
  return 0


if __name__ == "__main__":
  sys.exit(main())

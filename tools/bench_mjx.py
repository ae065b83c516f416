"""The env step that JAX users would pick: MuJoCo Playground's DMC tasks, stepped by MJX.

    python tools/bench_mjx.py --nworlds 1024 8192          # in an environment of its own (below)

Playground (`playground` 0.2.0, `mujoco-mjx` 4.1.0, `mujoco` 4.1.0, JAX) is not one of
bitterwarp's dependencies: it needs another MuJoCo than bitterwarp's pin (4.0.1), so this script
imports nothing of bitterwarp and runs in an environment of its own (`pip install playground==0.2.0
mujoco-mjx==4.1.0 mujoco==4.1.0 jax`). For each task, implementation (`impl`: "jax" is MJX
proper, "warp" is MJX's MuJoCo Warp backend, Playground's default) and world count, the worlds are
reset from keys, then `--steps` control steps with uniform random actions run in one jitted
`lax.scan` (no host work between steps), timed after a warm-up scan; the median of `--repeats`
is reported as control steps/s. Each row also prints the task's physics options, which Playground
changes from dm_control's for speed (`--describe`).
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

TASKS = {
  "hopper-hop": "HopperHop",
  "acrobot-swingup": "AcrobotSwingup",
  "cartpole-swingup": "CartpoleSwingup",
  "humanoid-walk": "HumanoidWalk",
  "humanoid-run": "HumanoidRun",
}


def physics_options(env) -> dict:
  """The physics options of a Playground env's MjModel (its own XML, not dm_control's)."""
  import mujoco

  m = env.mj_model
  o = m.opt
  return {
    "timestep": float(o.timestep),
    "substeps": round(float(env.dt) / float(o.timestep)),
    "integrator": mujoco.mjtIntegrator(o.integrator).name,
    "solver": mujoco.mjtSolver(o.solver).name,
    "iterations": int(o.iterations),
    "ls_iterations": int(o.ls_iterations),
    "cone": mujoco.mjtCone(o.cone).name,
    "noslip_iterations": int(o.noslip_iterations),
    "ngeom": int(m.ngeom),
    "contype_geoms": int((m.geom_contype != 0).sum()),
  }


def measure(task: str, impl: str, nworld: int, steps: int, repeats: int) -> dict:
  import jax
  import jax.numpy as jnp
  from mujoco_playground import registry

  env = registry.load(TASKS[task], config_overrides={"impl": impl})
  reset = jax.jit(jax.vmap(env.reset))
  vstep = jax.vmap(env.step)

  @jax.jit
  def roll(state, key):
    def body(carry, k):
      a = jax.random.uniform(k, (nworld, env.action_size), minval=-1.0, maxval=1.0)
      return vstep(carry, a), None

    state, _ = jax.lax.scan(body, state, jax.random.split(key, steps))
    return state

  t0 = time.perf_counter()
  state = reset(jax.random.split(jax.random.PRNGKey(0), nworld))
  state = roll(state, jax.random.PRNGKey(1))  # compile and warm up
  jax.block_until_ready(state)
  compile_s = time.perf_counter() - t0
  times = []
  for r in range(repeats):
    t = time.perf_counter()
    state = roll(state, jax.random.PRNGKey(2 + r))
    jax.block_until_ready(state)
    times.append(time.perf_counter() - t)
  dt = statistics.median(times)
  finite = bool(jnp.isfinite(state.obs).all()) if hasattr(state, "obs") else None
  return {
    "task": task,
    "env": TASKS[task],
    "impl": impl,
    "nworld": nworld,
    "ctrl_steps_per_s": nworld * steps / dt,
    "ms_per_step": 1e3 * dt / steps,
    "compile_s": compile_s,
    "finite": finite,
    "physics": physics_options(env),
    "device": str(jax.devices()[0]),
  }


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  p.add_argument("--tasks", nargs="+", default=list(TASKS), choices=list(TASKS))
  p.add_argument("--impls", nargs="+", default=["jax", "warp"], choices=["jax", "warp"])
  p.add_argument("--nworlds", nargs="+", type=int, default=[1024, 8192])
  p.add_argument("--steps", type=int, default=100, help="control steps per timed scan")
  p.add_argument("--repeats", type=int, default=3)
  p.add_argument("--out", default="")
  a = p.parse_args(argv)
  rows = []
  print("| task | impl | worlds | control steps/s | ms per step | compile s | physics |")
  print("|---|---|---|---|---|---|---|")
  for task in a.tasks:
    for impl in a.impls:
      for n in a.nworlds:
        try:
          r = measure(task, impl, n, a.steps, a.repeats)
        except Exception as e:  # noqa: BLE001 (a row that fails says why; the others still run)
          r = {"task": task, "impl": impl, "nworld": n, "error": f"{type(e).__name__}: {str(e)[:200]}"}
          print(f"| {task} | {impl} | {n} | failed: {r['error']} | | | |", flush=True)
          rows.append(r)
          continue
        ph = r["physics"]
        desc = (
          f"{ph['substeps']} x {ph['timestep']} s, {ph['integrator']}, {ph['solver']} {ph['iterations']} it "
          f"(ls {ph['ls_iterations']}), {ph['cone']}, noslip {ph['noslip_iterations']}"
        )
        print(
          f"| {task} | {impl} | {n} | {r['ctrl_steps_per_s']:,.0f} | {r['ms_per_step']:.3f} | "
          f"{r['compile_s']:.0f} | {desc} |",
          flush=True,
        )
        rows.append(r)
  if a.out:
    with open(a.out, "w") as f:
      json.dump(rows, f, indent=1)
  return 0


if __name__ == "__main__":
  raise SystemExit(main())

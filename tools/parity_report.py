"""Turns the parity tests' JSON reports into the Markdown tables of docs/parity.md.

    BITTERWARP_PARITY_OUT=out/parity python -m pytest tests/test_task_*.py
    python -m tools.parity_report out/parity > docs/parity_tables.md
"""

from __future__ import annotations

import dataclasses
import json
import pathlib

import tyro


@dataclasses.dataclass(frozen=True)
class Args:
  folder: tyro.conf.Positional[pathlib.Path]
  """Folder of <task>.json files written by the parity tests (BITTERWARP_PARITY_OUT)."""


def _e(x) -> str:
  return "–" if x is None else f"{x:.1e}"


def task_section(name: str, r: dict) -> str:
  lines = [f"### {name}", ""]
  if "reset" in r:
    worst = ", ".join(f"{k} {_e(v)}" for k, v in r["reset"].items())
    lines.append(f"- After reset (max error / scale): {worst}.")
  one = r.get("one_step")
  if one:
    lines.append(
      f"- One step from {one['states']} states ({one['contact_free']} contact-free; "
      f"{one['known_cause']} with a counted known cause: contact count or solver iterations differ):"
    )
    lines += ["", "  | group | kind | contact-free max | all states p50 | all states max | within 1e-3 |",
              "  |---|---|---|---|---|---|"]
    for g, v in one["groups"].items():
      if v["kind"] == "kinematic":
        lines.append(f"  | {g} | kinematic | {_e(v['contact_free_max'])} | {_e(v['all_p50'])} | "
                     f"{_e(v['all_max'])} | |")
      else:
        lines.append(f"  | {g} | force | | {_e(v['p50'])} | {_e(v['max'])} | {v['within_tol']:.1%} |")
    rew = one["reward"]
    lines.append(f"  | reward | | {_e(rew['contact_free_max'])} | | {_e(rew['all_max'])} | |")
    lines.append("")
    for key in ("contact_qpos", "contact_qvel"):
      if key in one:
        d = one[key]
        lines.append(f"- Contact states, next {key.split('_')[1]} error / scale: p50 {_e(d['p50'])}, "
                     f"p95 {_e(d['p95'])}, max {_e(d['max'])}.")
  if "rollout" in r:
    ro = r["rollout"]
    split = f"{ro.get('episodes_world')} (bitterwarp) / {ro.get('episodes_dm')} (dm_control)"
    eps = ro.get("episodes", split)
    steps = f" of {ro['steps']} steps" if "steps" in ro else ""
    lines.append(
      f"- Random-policy return over {eps} episodes{steps}: bitterwarp {ro['mean_world']:.3f}, "
      f"dm_control {ro['mean_dm']:.3f}; 99% bootstrap CI of the difference "
      f"[{ro['ci99'][0]:.3f}, {ro['ci99'][1]:.3f}] (contains 0)."
    )
  if "initial" in r:
    ini = r["initial"]
    lines.append(f"- Initial states over {ini['resets']} resets: largest mean difference z = "
                 f"{ini['max_mean_z']:.2f} (limit 4.5), standard deviations within 15%.")
  lines.append("")
  return "\n".join(lines)


def mw_section(name: str, r: dict) -> str:
  """A MetaWorld report (tests/mw_parity.py's keys)."""
  lines = [f"### {name}", ""]
  if "reset_state" in r:
    rs = r["reset_state"]
    lines.append(f"- Reset from the same random vector (max error / scale): qpos {_e(rs.get('qpos'))}, "
                 f"obs {_e(rs.get('obs'))}.")
  if "reset_distribution" in r:
    rd = r["reset_distribution"]
    lines.append(f"- Reset distribution over {rd['resets']} resets: smallest KS p = {rd['min_ks_p']:.3f}.")
  ss = r.get("same_state")
  if ss:
    worst = max(ss["obs"].items(), key=lambda kv: kv[1])
    lines.append(
      f"- Same state, {ss['states']} states ({ss['success_states']} success states): worst obs group "
      f"{worst[0]} {_e(worst[1])}, reward {_e(ss['reward_max'])}; success flag agrees on all."
    )
  one = r.get("one_step")
  if one:
    lines.append(
      f"- One step, {one['states']} states ({one['contact_free']} contact-free, {one.get('resting', 0)} "
      f"resting, {one['contact']} contact): obs {_e(one['obs_free_max'])} contact-free, "
      f"{_e(one.get('obs_resting_max'))} resting; reward {_e(one.get('reward_exact_max'))} off contact; "
      f"success agrees on {one.get('success_agree', float('nan')):.0%}."
    )
    for key in ("obs_contact", "qpos_contact", "qvel_contact", "reward_contact"):
      if key in one:
        d = one[key]
        lines.append(f"  - contact states, {key.split('_')[0]} error / scale: p50 {_e(d['p50'])}, "
                     f"p95 {_e(d['p95'])}, max {_e(d['max'])}.")
  for pol, ro in r.get("rollouts", {}).items():
    lo, hi = ro["return_ci99"]
    split = f"{ro.get('episodes_world')} (bitterwarp) / {ro.get('episodes_ref')} (metaworld)"
    eps = ro.get("episodes", split)
    lines.append(
      f"- {pol.capitalize()} policy, {eps} episodes: return {ro['return_world']:.1f} (bitterwarp) "
      f"vs {ro['return_ref']:.1f} (metaworld), 99% CI of the difference [{lo:.1f}, {hi:.1f}]; success "
      f"{ro['success_world']:.2f} vs {ro['success_ref']:.2f}."
    )
  lines.append("")
  return "\n".join(lines)


def main(argv: list[str] | None = None) -> str:
  args = tyro.cli(Args, args=argv)
  out = []
  for path in sorted(args.folder.glob("*.json")):
    report = json.loads(path.read_text())
    section = mw_section if path.stem.startswith("mw-") else task_section
    out.append(section(path.stem, report))
  text = "\n".join(out)
  print(text)
  return text


if __name__ == "__main__":
  main()

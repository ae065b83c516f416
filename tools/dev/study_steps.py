"""Env steps per agent for a time-boxed GPU study call, from a training probe's output line.

    python tools/dev/study_steps.py PROBE_FILE SECONDS N_POPULATIONS

SECONDS is the study's whole device time, over all the calls it will take.

The probe (`tools.train ... | grep ^done`) reports the policy-phase time per iteration of one
P = 80 hopper population. We assume N co-run populations take 0.5 + 0.5 N times as long per
round (kernels overlap, the host does not), times 3.5 for the 20 evaluations (each steps the
worlds 2 T times: the episodes and the overestimation rollouts) and the rest. The 3.5 is
calibrated on the first GPU study (H100, 2026-12-13, docs/study/): 3 populations, 6,000 steps,
125 ms per step against a 17.9-ms probe. The evaluations' share falls as runs grow, so it is
conservative for longer ones. We keep 150 s for
building, checkpoints and the way back. Rounded down to 1,000 (so steps / 20 is a whole number
of env steps); at least 10,000 (the grids' random phase is steps / 5 below 50k) and at most 200,000.
"""

import re
import sys

text = open(sys.argv[1]).read()
left, n = float(sys.argv[2]), int(sys.argv[3])
m = re.search(r"([0-9.]+) ms per iteration after the random phase", text)
ms = float(m.group(1)) if m else 10.0
per_step = ms * 1e-3 * (0.5 + 0.5 * n) * 3.5
steps = int(max(left - 150, 0) / per_step) // 1000 * 1000
print(min(max(steps, 10_000), 200_000))

"""tools/study_cost: the iteration model goes through its measured points; bad input is one line."""

import json
import pathlib

import pytest
from numpy.testing import assert_allclose

from bitterwarp.tools import study_cost

DATA = pathlib.Path(__file__).parents[1] / "docs" / "data" / "2026-12-21-loop-h200"


def test_model_reproduces_each_measured_row():
  models, card = study_cost.load_models(str(DATA))
  assert card == "NVIDIA H200"
  for path in sorted(DATA.glob("*.json")):
    row = json.loads(path.read_text())["rows"][0]
    st = row["settings"]
    got = models[st["task"]].iteration_ms(st["P"], st["replay_ratio"])
    # The parts' sum as measured (each part timed alone), one update standing for each of the RR.
    parts = row["parts_ms"]
    want = parts["world_step"] + parts["act"] + parts["store"] + parts["val_step"]
    want += st["replay_ratio"] * row["update_ms"]
    assert_allclose(got, want, rtol=0.02, err_msg=path.name)


def test_borrowed_tasks_are_marked_as_estimates():
  models = study_cost.with_borrowed(study_cost.load_models(str(DATA))[0])
  assert models["dog-trot"].source.startswith("estimate")
  assert models["mw-push"].source.startswith("estimate")
  # A borrowed env step is flat in P (the 1,024-world time bounds fewer worlds).
  assert models["mw-push"].part("world", 10) == pytest.approx(models["mw-push"].part("world", 1000))
  assert not models["hopper-hop"].source.startswith("estimate")


def test_empty_folder_is_a_one_line_error(tmp_path, capsys):
  assert study_cost.main(["--data", str(tmp_path)]) == 2
  err = capsys.readouterr().err.strip()
  assert err.startswith("study_cost: no bench_loop files") and "\n" not in err

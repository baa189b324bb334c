"""experiments/run_summary.py against hand-computed figures on a synthetic run directory."""
import importlib.util
import json
import os

import pytest
from paths import TESTS

HERE = TESTS
spec = importlib.util.spec_from_file_location("run_summary", os.path.join(HERE, "..", "experiments", "run_summary.py"))
run_summary = importlib.util.module_from_spec(spec)
spec.loader.exec_module(run_summary)


def _write(tmp_path, rows):
    (tmp_path / "config.json").write_text(json.dumps({"task": "walker_walk", "seeds": 3, "num_envs": 20}))
    (tmp_path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))


def test_speeds_and_evals_by_hand(tmp_path):
    _write(tmp_path, [
        {"kind": "train", "iteration": 125, "frames": 5000, "seconds": 60.0},
        {"kind": "train", "iteration": 250, "frames": 10000, "seconds": 40.0},
        {"kind": "eval", "eval": 0, "frames": 5000, "eval_return": [10.0, None, 30.0]},
        {"kind": "train", "iteration": 375, "frames": 15000, "seconds": 60.0}])
    s = run_summary.summarise(str(tmp_path))
    assert s["frames_per_seed"] == 15000 and s["intervals"] == 3
    assert s["end_to_end_fps_per_seed"] == pytest.approx(15000 / 160)
    assert s["steady_fps_per_seed"] == pytest.approx(10000 / 100)  # without the first interval
    assert s["evals"] == [(5000, [10.0, None, 30.0])] and s["final_eval"] == [10.0, None, 30.0]


def test_empty_run_is_a_one_line_error(tmp_path):
    _write(tmp_path, [])
    with pytest.raises(SystemExit, match="no train rows"):
        run_summary.summarise(str(tmp_path))
    with pytest.raises(SystemExit, match="no config.json"):
        run_summary.summarise(str(tmp_path / "missing"))

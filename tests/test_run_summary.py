"""experiments/run_summary.py against hand-computed figures on a synthetic run directory."""
import importlib.util
import json
import os

import pytest

HERE = os.path.dirname(__file__)
spec = importlib.util.spec_from_file_location("run_summary", os.path.join(HERE, "..", "experiments", "run_summary.py"))
run_summary = importlib.util.module_from_spec(spec)
spec.loader.exec_module(run_summary)


def _write(tmp_path, rows):
    (tmp_path / "config.json").write_text(json.dumps({"task": "walker_walk", "seeds": 3, "num_envs": 20}))
    (tmp_path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))


def test_speeds_and_evals_by_hand(tmp_path):
    _write(tmp_path, [
        {"chunk": 1, "frames": 5000, "seconds": 60.0, "fps_per_seed": 83.3},
        {"chunk": 2, "frames": 10000, "seconds": 40.0, "fps_per_seed": 125.0, "eval_return": [10.0, None, 30.0],
         "eval_seconds": 10.0},
        {"chunk": 3, "frames": 15000, "seconds": 60.0, "fps_per_seed": 83.3}])
    s = run_summary.summarise(str(tmp_path))
    assert s["frames_per_seed"] == 15000 and s["chunks"] == 3
    assert s["train_fps_per_seed"] == pytest.approx(15000 / 160)
    assert s["steady_train_fps_per_seed"] == pytest.approx(10000 / 100)  # without the compiling first chunk
    assert s["end_to_end_fps_per_seed"] == pytest.approx(15000 / 170)
    assert s["evals"] == [(10000, [10.0, None, 30.0])] and s["final_eval"] == [10.0, None, 30.0]


def test_empty_run_is_a_one_line_error(tmp_path):
    _write(tmp_path, [])
    with pytest.raises(SystemExit, match="no rows"):
        run_summary.summarise(str(tmp_path))
    with pytest.raises(SystemExit, match="not found"):
        run_summary.summarise(str(tmp_path / "missing"))

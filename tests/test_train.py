"""End to end: a tiny run writes every artefact; resume equals an uninterrupted run; CLI errors."""
import dataclasses
import json
import os

import numpy as np
import pytest

from cibc_jax import train as T
from cibc_jax.config import AgentConfig

TINY = T.TrainConfig(task="cartpole_balance", frames=2048, seeds=2, num_envs=2, init_steps=64,
                     batch_size=32, replay_capacity=2000, updates_per_step=0.5, eval_every=1024,
                     eval_episodes=2, ckpt_every=1024, chunk_frames=1024, height=32, width=32,
                     agent=AgentConfig(hidden_dim=64, transfer_channels=8, transfer_every=10,
                                       encoder_adv_every=10))
STATIC = {"seconds", "fps_per_seed", "eval_seconds"}  # timings


@pytest.fixture(scope="module")
def full_run(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("full"))
    return out, T.train(TINY, out, progress=False)


def test_tiny_run_writes_every_artefact(full_run):
    out, rows = full_run
    for name in ("config.json", "metrics.jsonl", "curve.png", "eval.gif", "transfer.png"):
        assert os.path.getsize(os.path.join(out, name)) > 0, name
    assert len(rows) == 2 and rows[-1]["frames"] == 2048
    assert len(rows[-1]["eval_return"]) == 2  # one mean return per seed
    assert all(0 <= r <= 1000 for r in rows[-1]["eval_return"])
    assert np.isfinite(rows[-1]["critic_loss"]).all()
    assert rows[-1]["critic_loss"][0] != rows[-1]["critic_loss"][1]  # seeds are independent
    assert sorted(os.listdir(os.path.join(out, "checkpoints"))) == ["chunk_000001", "chunk_000002"]
    cfg = T.load_config(out)
    assert cfg == TINY


def test_resume_gives_the_same_metrics_as_an_uninterrupted_run(full_run, tmp_path):
    _, rows = full_run
    out = str(tmp_path / "resumed")
    first = T.train(TINY, out, progress=False, max_chunks=1)
    second = T.train(TINY, out, resume=True, progress=False)
    resumed = first + second
    assert [r["chunk"] for r in resumed] == [1, 2]
    for a, b in zip(rows, resumed):
        assert {k: v for k, v in a.items() if k not in STATIC} == {k: v for k, v in b.items() if k not in STATIC}


def test_corrupt_checkpoint_is_a_one_line_error_and_nothing_is_overwritten(full_run, tmp_path):
    import shutil
    out = str(tmp_path / "corrupt")
    shutil.copytree(full_run[0], out)
    ckpt = os.path.join(out, "checkpoints", "chunk_000002")
    for root, _, files in os.walk(ckpt):
        for f in files:
            with open(os.path.join(root, f), "wb") as fh:
                fh.write(b"garbage")
    before = open(os.path.join(out, "metrics.jsonl")).read()
    with pytest.raises(SystemExit, match="could not be read"):
        T.train(TINY, out, resume=True, progress=False)
    assert open(os.path.join(out, "metrics.jsonl")).read() == before


def test_nan_stops_with_a_message_naming_where():
    with pytest.raises(SystemExit, match="NaN in critic_loss"):
        T._check_finite({"physics_finite": True, "critic_loss": np.array([1.0, np.nan])}, T.Run("x"))
    with pytest.raises(SystemExit, match="NaN in the physics"):
        T._check_finite({"physics_finite": False}, T.Run("x"))


def test_replay_that_does_not_fit_is_refused_with_its_size():
    cfg = dataclasses.replace(TINY, replay_capacity=10**9, height=84, width=84)
    with pytest.raises(SystemExit, match="lower --replay-capacity"):
        T.check_replay_fits(cfg, T.derive(cfg))


@pytest.mark.parametrize("argv, message", [
    (["--task", "walker_fly"], "unknown task 'walker_fly'"),
    (["--frames", "0"], "--frames must be >= 1"),
    (["--seeds", "-1"], "--seeds must be >= 1"),
    (["--augment", "crop"], "invalid choice"),
])
def test_bad_cli_input_is_a_clear_error(argv, message, capsys):
    with pytest.raises(SystemExit) as err:
        T.main(argv + ["--no-progress"])
    assert err.value.code == 2
    assert message in capsys.readouterr().err


def test_existing_run_directory_is_refused(full_run, capsys):
    with pytest.raises(SystemExit):
        T.main(["--task", "cartpole_balance", "--out", full_run[0]])
    assert "pass --resume" in capsys.readouterr().err


def test_resume_of_a_non_run_directory_is_refused(tmp_path, capsys):
    with pytest.raises(SystemExit):
        T.main(["--resume", str(tmp_path)])
    assert "no config.json" in capsys.readouterr().err


def test_help_documents_every_flag(capsys):
    with pytest.raises(SystemExit) as err:
        T.main(["--help"])
    assert err.value.code == 0
    text = capsys.readouterr().out
    for flag in ("--task", "--frames", "--seeds", "--num-envs", "--no-style", "--no-content", "--augment",
                 "--out", "--resume", "--overwrite"):
        assert flag in text


def test_config_json_round_trips(full_run):
    with open(os.path.join(full_run[0], "config.json")) as f:
        raw = json.load(f)
    assert raw["agent"]["transfer_every"] == 10 and raw["task"] == "cartpole_balance"

"""The tiny training config the loop tests share (not a test module: helpers import it too)."""
from cibc_jax.config import CIBCConfig, SACConfig, TrainConfig

# cartpole at 32x32: the cheapest task to compile. 2 seeds x 2 envs, 16 frames per iteration,
# 128 iterations; evaluations after iterations 64 and 128; checkpoints every 32 iterations.
TINY = TrainConfig(task="cartpole_balance", action_repeat=8, frames=2048, seeds=2, num_envs=2, init_steps=64,
                   batch_size=32,
                   replay_capacity=2000, updates_per_step=0.5, eval_every=1024, eval_episodes=2, ckpt_every=512,
                   keep_checkpoints=2, height=32, width=32,
                   agent=SACConfig(hidden_dim=64), cibc=CIBCConfig(transfer_channels=8, transfer_every=10,
                                                                   encoder_adv_every=10))

# The same run as command-line flags.
TINY_FLAGS = ["--task", "cartpole_balance", "--action-repeat", "8", "--frames", "2048", "--seeds", "2", "--num-envs", "2",
              "--init-steps", "64", "--batch-size", "32", "--replay-capacity", "2000", "--updates-per-step", "0.5",
              "--eval-every", "1024", "--eval-episodes", "2", "--ckpt-every", "512", "--keep-checkpoints", "2",
              "--size", "32", "--hidden-dim", "64", "--transfer-channels", "8", "--transfer-every", "10",
              "--encoder-adv-every", "10"]

# The SAC base at its smallest (1 seed, hidden 32, 50 iterations): for tests of the machinery
# around a run (checkpoint damage, SLURM jobs), not of the agent. The flags are the same config, so
# tests/corrupt_resume.py and the SLURM jobs of tests/test_sweep.py compile the same programs, and
# whichever runs second finds them in the suite's compilation cache.
SMALL = TrainConfig(task="cartpole_balance", action_repeat=8, frames=800, seeds=1, num_envs=2, init_steps=32,
                    batch_size=16, replay_capacity=1000, updates_per_step=0.5, eval_every=400, eval_episodes=1,
                    ckpt_every=200, keep_checkpoints=2, height=32, width=32, agent=SACConfig(hidden_dim=32), cibc=None)
SMALL_FLAGS = ["--task", "cartpole_balance", "--action-repeat", "8", "--frames", "800", "--seeds", "1", "--num-envs", "2",
               "--init-steps", "32", "--batch-size", "16", "--replay-capacity", "1000", "--updates-per-step", "0.5",
               "--eval-every", "400", "--eval-episodes", "1", "--ckpt-every", "200", "--keep-checkpoints", "2",
               "--size", "32", "--hidden-dim", "32", "--no-cibc"]

TIMINGS = {"seconds", "fps_per_seed", "logged_at", "device"}  # differ between otherwise identical runs


def without_timings(rows):
    return [{k: v for k, v in r.items() if k not in TIMINGS} for r in rows]


def as_logged(rows):
    """Rows without timings, in a canonical order: an evaluation's row is written when its episodes
    end, which falls in whichever chunk is running then, so its place among the rows varies."""
    return sorted(without_timings(rows), key=lambda r: (r["kind"], r.get("eval", -1), r["iteration"]))

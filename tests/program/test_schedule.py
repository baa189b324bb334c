"""Frames -> iterations: numbers honoured where they fit an iteration, rounded once (and said) where not."""
import dataclasses
from fractions import Fraction

from cibc_jax.program.schedule import make_schedule
from tiny import TINY


def test_whole_numbers_are_honoured():
    s = make_schedule(TINY)  # 2 envs x action repeat 8 = 16 frames per iteration
    assert s.frames_per_iteration == 16 and s.total_iterations == 128 and s.notes == ()
    assert s.eval_iterations == (0, 64, 128) and s.checkpoint_iterations == (32, 64, 96, 128)
    assert s.updates_per_iteration == 1
    assert [s.next_stop(i) for i in (0, 32, 33, 127, 128)] == [32, 64, 64, 128, 128]


def test_frames_that_do_not_fit_are_rounded_once_and_said():
    s = make_schedule(dataclasses.replace(TINY, frames=2000, eval_every=1000))
    assert s.total_iterations == 125 and s.frames(s.total_iterations) == 2000
    # The first iteration boundary after 1000 frames (1008), then the end (2000): not 1984 and 2976.
    assert [s.frames(i) for i in s.eval_iterations] == [0, 1008, 2000]
    assert len(s.notes) == 1 and "--eval-every 1000" in s.notes[0]
    s = make_schedule(dataclasses.replace(TINY, frames=2001))
    assert s.frames(s.total_iterations) == 2016 and "running 2016 frames" in s.notes[0]


def test_fractional_updates_per_iteration_are_kept_exactly():
    s = make_schedule(dataclasses.replace(TINY, num_envs=3, updates_per_step=0.5))
    assert s.updates_per_iteration == Fraction(3, 2) and not any("updates" in note for note in s.notes)
    s = make_schedule(dataclasses.replace(TINY, num_envs=1, updates_per_step=0.5))
    assert s.updates_per_iteration == Fraction(1, 2)
    s = make_schedule(dataclasses.replace(TINY, updates_per_step=0.3333333))
    assert s.updates_per_iteration == 2 * Fraction(1, 3) and "runs as 1/3" in s.notes[-1]


def test_updates_this_iteration_honours_any_rate_exactly():
    import jax.numpy as jnp

    from cibc_jax.program.loop import updates_this_iteration
    for rate, expected in [(Fraction(1, 2), [0, 1, 0, 1, 0, 1]), (Fraction(3, 2), [1, 2, 1, 2, 1, 2]),
                           (Fraction(2, 3), [0, 1, 1, 0, 1, 1]), (Fraction(2), [2] * 6)]:
        counts = []
        for i in range(6):
            every, extra = updates_this_iteration(rate, jnp.int32(i))
            counts.append(every + int(extra))
        assert counts == expected, rate
        assert sum(counts) == 6 * rate  # exactly the rate over whole periods


def test_cohorts_by_hand():
    # Evaluations after iterations 0, 25, 50 of episodes of 125 agent steps: an evaluation holds its
    # slot for 126 iterations, so all three overlap (K = 3); 0..100 needs K = 5; with 25-step episodes
    # a slot is free again 26 iterations on, so K = 2.
    cfg = dataclasses.replace(TINY, seeds=1, frames=800, eval_every=400)   # 16 frames per iteration
    assert make_schedule(cfg).eval_iterations == (0, 25, 50)
    assert make_schedule(cfg).cohorts(125) == 3
    assert make_schedule(dataclasses.replace(cfg, frames=1600)).cohorts(125) == 5
    assert make_schedule(dataclasses.replace(cfg, frames=1600)).cohorts(25) == 2
    assert make_schedule(dataclasses.replace(cfg, frames=1600)).cohorts(24) == 1


def test_a_longer_run_extends_one_on_its_grid_and_says_why_not_otherwise():
    short, longer = (make_schedule(dataclasses.replace(TINY, frames=f)) for f in (2048, 3072))
    assert short.extension_problem(longer) is None
    off_grid = make_schedule(dataclasses.replace(TINY, frames=2000, eval_every=1024))  # ends at 2000, off the grid
    problem = off_grid.extension_problem(make_schedule(dataclasses.replace(TINY, frames=4096, eval_every=1024)))
    assert "2000 frames" in problem and "not on the evaluation grid" in problem and "\n" not in problem
    assert longer.extension_problem(short) is not None  # shorter is no extension


def test_a_run_no_longer_than_its_warm_up_is_warned_of_in_one_line():
    assert make_schedule(TINY).warnings == ()
    # The README's CPU cartpole line cut to 4000 frames: 500 agent steps at action repeat 8, warm-up 1000.
    s = make_schedule(dataclasses.replace(TINY, frames=4000, num_envs=1, init_steps=1000))
    (line,) = s.warnings
    assert line == ("this run trains nothing: its 500 agent steps per seed (--frames 4000 / action repeat 8) do not "
                    "exceed the 1000 of random warm-up; lower --init-steps or raise --frames")
    assert make_schedule(dataclasses.replace(TINY, frames=8016, num_envs=1, init_steps=1000)).warnings == ()

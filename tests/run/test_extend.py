"""extend: a shorter run's carry as a longer run's, cohort slots rebuilt where the longer run needs more."""
import numpy as np

from cibc_jax.program import loop
from cibc_jax.run.extend import extended_carry


def _layout(cohorts, n_evals):
    return loop.Layout(seeds=2, num_envs=2, eval_episodes=1, cohorts=cohorts, eval_iterations=tuple(range(n_evals)),
                       episode_steps=5, updates=1, init_steps=0, batch_size=4, seed_loop="map")


def _carry(layout, index, fill):
    s, k, e, n = layout.seeds, layout.cohorts, layout.eval_episodes, len(layout.eval_iterations)
    envs = s * layout.envs_per_seed
    evals = loop.Evals(policy={"w": np.full((s, k, 3), fill, np.float32)}, index=np.asarray(index, np.int32),
                       restarting=np.zeros((s, k), bool), ended=np.zeros((s, k, e), bool),
                       returns=np.full((s, k, e), fill, np.float32), results=np.full((s, n), 7.0, np.float32),
                       done=np.ones((s, n), bool), video=np.zeros((s, 2, 1), np.uint8),
                       video_index=np.full((s,), 2, np.int32))
    return loop.Carry(agents={"a": np.ones(s)}, buffers=None, env_state={"q": np.arange(envs, dtype=np.float32) + fill},
                      key=np.zeros((s, 2), np.uint32), eval_key=np.zeros((s, 2), np.uint32), iteration=np.int32(9),
                      stats=None, evals=evals)


def test_same_cohorts_pad_the_results_with_evaluations_to_come():
    old_layout, new_layout = _layout(2, 3), _layout(2, 5)
    old = _carry(old_layout, [[1, 2], [1, 2]], 100.0)
    new = extended_carry(old, old_layout, new_layout, _carry(new_layout, [[-1, -1]] * 2, 0.0))
    assert new.evals.results.shape == (2, 5) and np.isnan(new.evals.results[:, 3:]).all()
    assert (new.evals.results[:, :3] == 7).all() and new.evals.done[:, :3].all() and not new.evals.done[:, 3:].any()
    assert new.env_state is old.env_state and new.evals.index is old.evals.index


def test_more_cohorts_move_each_running_evaluation_to_its_slot_in_the_longer_run():
    # Per seed: 2 training envs, then one env per cohort. Old K = 2 with evaluations 3 (slot 1) and
    # 4 (slot 0) running; the longer run's K = 3 puts them in slots 0 and 1; slot 2 starts free.
    old_layout, new_layout = _layout(2, 5), _layout(3, 7)
    old = _carry(old_layout, [[4, 3], [4, 3]], 100.0)           # envs per seed 4: q = 100 .. 107
    fresh = _carry(new_layout, [[-1, -1, -1]] * 2, 0.0)          # envs per seed 5: q = 0 .. 9
    old.evals.returns[:, 0] = 40.0
    old.evals.returns[:, 1] = 30.0
    new = extended_carry(old, old_layout, new_layout, fresh)
    assert new.evals.index.tolist() == [[3, 4, -1], [3, 4, -1]]
    assert new.evals.returns[:, :, 0].tolist() == [[30.0, 40.0, 0.0]] * 2
    assert (new.evals.policy["w"][:, :2] == 100).all() and (new.evals.policy["w"][:, 2] == 0).all()
    q = new.env_state["q"].reshape(2, 5)
    # training envs from the old run; eval 3's env (old slot 1: q 103 / 107) now in slot 0, eval 4's
    # (old slot 0: 102 / 106) in slot 1; slot 2 keeps the fresh env (4 / 9)
    assert q.tolist() == [[100, 101, 103, 102, 4], [104, 105, 107, 106, 9]]
    assert new.evals.results.shape == (2, 7) and new.agents is old.agents and int(new.iteration) == 9
    assert new.evals.video_index.tolist() == [2, 2]


def test_a_buffer_sized_to_the_shorter_run_grows_keeping_every_transition():
    """A run's buffers hold only its own transitions (TrainConfig.replay_size); extended, they grow:
    the same transitions sample to the same batches, the new slots are empty."""
    import jax
    import jax.numpy as jnp

    from cibc_jax.program import replay
    from cibc_jax.run.extend import grown_buffers

    def filled(capacity, steps):
        buf = replay.init(capacity, 2, (4, 4, 3), 1, 3, episode_steps=2)
        buf = replay.start_episodes(buf, jnp.full((2, 4, 4, 3), 9, jnp.uint8))
        for t in range(steps):
            frame = jnp.full((2, 4, 4, 3), t + 1, jnp.uint8)
            last = jnp.full((2,), t % 2 == 1)
            buf = replay.insert(buf, jnp.full((2, 1), float(t)), jnp.full((2,), float(t)), frame, last & False, last,
                                jnp.full((2, 4, 4, 3), 50 + t, jnp.uint8))
        return jax.tree.map(lambda x: x[None], buf)     # one seed
    small, large = filled(2 * 5, 5), filled(2 * 12, 0)   # 5 per env, full; room for 12 per env
    grown = jax.tree.map(jnp.asarray, grown_buffers(small, large))
    assert grown.frames.shape == large.frames.shape and grown.starts.shape == large.starts.shape
    one = lambda b: jax.tree.map(lambda x: x[0], b)  # noqa: E731
    same = filled(2 * 12, 5)                           # the same 5 steps into the larger buffer
    for key in jax.random.split(jax.random.PRNGKey(0), 3):
        np.testing.assert_array_equal(replay.valid_mask(one(grown)), replay.valid_mask(one(same)))
        got, want = replay.sample(one(grown), key, 8), replay.sample(one(same), key, 8)
        jax.tree.map(np.testing.assert_array_equal, got, want)
    assert grown_buffers(small, small) is small

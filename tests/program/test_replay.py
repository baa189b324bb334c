"""Replay buffer: wrap-around, frame stacks at episode boundaries, termination vs truncation, sampling."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cibc_jax.program import replay

H = W = 4
K = 3


def _frame(value):
    return np.full((H, W, 3), value % 256, np.uint8)


def simulate(n_envs, capacity, steps, episode_len, terminate_at=None, seed=0):
    """Run a fake env stream through the buffer and keep a brute-force log of every transition.

    Frame values encode (env, global step) so every frame is distinct. Returns the buffer and,
    per env, a list of transitions (obs frames, next frames, action, reward, terminal).
    """
    rng = np.random.default_rng(seed)
    buf = replay.init(capacity, n_envs, (H, W, 3), 1, K, episode_len)
    insert = jax.jit(replay.insert)
    counter = 1
    current = [[] for _ in range(n_envs)]  # frames of the current episode so far
    first = []
    for e in range(n_envs):
        first.append(_frame(counter)); counter += 1
        current[e] = [first[-1]]
    buf = replay.start_episodes(buf, jnp.asarray(np.stack(first)))
    log = [[] for _ in range(n_envs)]
    t_in_ep = np.zeros(n_envs, int)
    episode = np.zeros(n_envs, int)
    for _ in range(steps):
        next_frames, resets, actions, rewards, terms, lasts = [], [], [], [], [], []
        for e in range(n_envs):
            nf = _frame(counter); counter += 1
            t_in_ep[e] += 1
            term = terminate_at is not None and rng.random() < terminate_at
            last = term or t_in_ep[e] >= episode_len
            a, r = rng.uniform(-1, 1, (1,)), rng.uniform()
            ep = current[e]
            stack = lambda frames, t: np.concatenate([frames[max(t - j, 0)] for j in range(K - 1, -1, -1)], -1)
            t = len(ep) - 1
            log[e].append(dict(obs=stack(ep, t), next_obs=stack(ep + [nf], t + 1), action=a, reward=r, terminal=term,
                               episode=int(episode[e]), last=last))
            if last:
                rf = _frame(counter); counter += 1
                current[e] = [rf]
                t_in_ep[e] = 0
                episode[e] += 1
            else:
                rf = np.zeros((H, W, 3), np.uint8)
                current[e] = ep + [nf]
            next_frames.append(nf); resets.append(rf); actions.append(a); rewards.append(r)
            terms.append(term); lasts.append(last)
        buf = insert(buf, jnp.asarray(np.stack(actions), jnp.float32), jnp.asarray(rewards, jnp.float32),
                     jnp.asarray(np.stack(next_frames)), jnp.asarray(terms), jnp.asarray(lasts),
                     jnp.asarray(np.stack(resets)))
    return buf, log


def _check_against_log(buf, log, steps):
    cap = buf.capacity_per_env
    mask = np.asarray(replay.valid_mask(buf))
    for e in range(buf.num_envs):
        for slot in range(cap):
            if not mask[e, slot]:
                continue
            absolute = (steps - 1) - ((steps - 1 - slot) % cap)
            ref = log[e][absolute]
            got = replay.gather(buf, jnp.array([e]), jnp.array([slot]))
            np.testing.assert_array_equal(got["obs"][0], ref["obs"])
            np.testing.assert_array_equal(got["next_obs"][0], ref["next_obs"])
            np.testing.assert_allclose(got["action"][0], ref["action"], rtol=1e-6)
            assert float(got["terminal"][0]) == float(ref["terminal"])
    return mask


def test_frame_stacks_match_brute_force_across_episode_boundaries():
    steps = 23
    buf, log = simulate(n_envs=2, capacity=2 * 40, steps=steps, episode_len=5)
    mask = _check_against_log(buf, log, steps)
    assert mask.sum() == 2 * steps  # nothing wrapped yet: every transition is valid


def test_wrap_around_keeps_only_transitions_with_complete_stacks():
    steps, cap_per_env = 37, 10
    buf, log = simulate(n_envs=2, capacity=2 * cap_per_env, steps=steps, episode_len=6)
    mask = _check_against_log(buf, log, steps)
    # The newest cap_per_env transitions are stored; those whose stack reaches past the oldest
    # retained slot are excluded.
    assert 0 < mask.sum(axis=1).min() <= cap_per_env
    assert int(buf.inserted) == steps


def test_termination_vs_truncation():
    steps = 30
    buf, log = simulate(n_envs=3, capacity=3 * 40, steps=steps, episode_len=7, terminate_at=0.15, seed=3)
    _check_against_log(buf, log, steps)
    term = np.asarray(buf.terminal)[:, :steps]
    # Terminations are stored as such; time-limit ends are not terminal (bootstrapped).
    expected = np.array([[tr["terminal"] for tr in log[e]] for e in range(3)])
    np.testing.assert_array_equal(term, expected)
    assert expected.any() and not expected.all()


def test_sampling_is_uniform_over_valid_entries():
    steps = 25
    buf, _ = simulate(n_envs=2, capacity=2 * 12, steps=steps, episode_len=4)
    mask = np.asarray(replay.valid_mask(buf)).reshape(-1)
    n_valid = mask.sum()
    draws = 40000
    env, slot = replay.sample_indices(buf, jax.random.PRNGKey(0), draws)
    flat = np.asarray(env) * buf.capacity_per_env + np.asarray(slot)
    counts = np.bincount(flat, minlength=mask.size)
    assert counts[~mask].sum() == 0
    expected = draws / n_valid
    # chi-square over valid slots (df = n_valid - 1); 99.9% quantile bound for ~20 df is ~45.
    chi2 = ((counts[mask] - expected) ** 2 / expected).sum()
    assert chi2 < 3 * n_valid
    batch = replay.sample(buf, jax.random.PRNGKey(1), 16)
    assert batch["obs"].shape == (16, H, W, 3 * K) and batch["obs"].dtype == jnp.uint8


def test_memory_estimate_and_bad_capacity():
    # Frames dominate: 100k frames of 84x84x3 bytes, plus the 202 episode-start frames (1000 / 500 + 2 per env).
    exact = replay.nbytes(100_000, 1, (84, 84, 3), 6, 3, 500)
    frames = (100_000 + 100_000 // 500 + 2) * 84 * 84 * 3
    per_transition = 6 * 4 + 4 + 1 + 4 + 4  # action, reward, terminal, episode time, episode
    assert exact == frames + 100_000 * per_transition + 2 * 4 + 4
    with pytest.raises(ValueError, match="smaller than the number of envs"):
        replay.init(2, 4, (H, W, 3), 1, K, 5)


@pytest.mark.parametrize("n, terminate_at", [(3, None), (3, 0.2), (2, 0.1)])
def test_n_step_windows_match_brute_force(n, terminate_at):
    """Every n-step window the buffer calls valid, and only those, is a run of n transitions of one
    episode (or fewer, ending in a termination) still in the buffer; its return, discount and
    next observation are the hand-computed ones."""
    steps, cap_per_env, gamma = 33, 14, 0.9
    buf, log = simulate(n_envs=2, capacity=2 * cap_per_env, steps=steps, episode_len=6, terminate_at=terminate_at,
                        seed=5)
    one_step = np.asarray(replay.valid_mask(buf))
    mask = np.asarray(replay.valid_mask(buf, n))
    cap = buf.capacity_per_env
    checked = 0
    for e in range(2):
        for slot in range(cap):
            i = (steps - 1) - ((steps - 1 - slot) % cap)  # absolute index of the transition in the slot
            window, ok = [], one_step[e, slot]
            for j in range(n):
                if i + j >= steps or log[e][i + j]["episode"] != log[e][i]["episode"]:
                    ok = False
                    break
                window.append(log[e][i + j])
                if window[-1]["terminal"]:
                    break
            assert mask[e, slot] == ok, (e, slot, i)
            if not ok:
                continue
            got = replay.gather(buf, jnp.array([e]), jnp.array([slot]), n, gamma)
            ret = sum(gamma ** j * tr["reward"] for j, tr in enumerate(window))
            ended = window[-1]["terminal"]
            np.testing.assert_allclose(float(got["reward"][0]), ret, rtol=1e-5)
            assert float(got["terminal"][0]) == float(ended)
            np.testing.assert_allclose(float(got["discount"][0]), 0.0 if ended else gamma ** len(window), rtol=1e-6)
            np.testing.assert_array_equal(got["obs"][0], window[0]["obs"])
            np.testing.assert_array_equal(got["next_obs"][0], window[-1]["next_obs"])
            np.testing.assert_allclose(got["action"][0], window[0]["action"], rtol=1e-6)
            checked += 1
    assert checked > 5 and mask.sum() < one_step.sum()  # windows that cross a time limit are excluded
    env, slot = replay.sample_indices(buf, jax.random.PRNGKey(0), 500, n)
    assert mask[np.asarray(env), np.asarray(slot)].all()


def test_a_buffer_of_exactly_what_a_run_stores_samples_as_a_larger_one_does():
    """TrainConfig.replay_size caps the buffers at the transitions a run inserts: with no slot ever
    overwritten, the same key draws the same batches (n-step windows, episode starts) as from a
    buffer eight times larger, so the cap changes memory and nothing the agent sees. (Episodes of a
    fixed length, as DMC's: the episode-start slots are sized by it.)"""
    steps, n_envs = 12, 2
    exact, _ = simulate(n_envs, n_envs * steps, steps, episode_len=5)
    larger, _ = simulate(n_envs, 8 * n_envs * steps, steps, episode_len=5)
    assert exact.capacity_per_env == steps and larger.capacity_per_env == 8 * steps
    for n_step in (1, 3):
        for seed in range(3):
            key = jax.random.key(seed)
            got = replay.sample(exact, key, 64, n_step=n_step)
            np.testing.assert_equal(jax.tree.map(np.asarray, got),
                                    jax.tree.map(np.asarray, replay.sample(larger, key, 64, n_step=n_step)))
    # One slot too few and the oldest transitions are overwritten: the draws differ.
    wrapped, _ = simulate(n_envs, n_envs * (steps - 1), steps, episode_len=5)
    a, b = replay.sample(wrapped, jax.random.key(0), 64), replay.sample(larger, jax.random.key(0), 64)
    assert not np.array_equal(np.asarray(a["obs"]), np.asarray(b["obs"]))


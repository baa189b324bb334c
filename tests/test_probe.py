"""The style-bias probe (cibc_jax.probe, probe_stats): its statistics by construction, features that
ignore or see only colour, renders that change only the pixels, and the command on a real run."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cibc_jax import probe, probe_stats
from cibc_jax.config import ConfigError


def test_ridge_r2_is_near_1_for_a_linear_map_and_near_0_or_below_for_noise():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(500, 20))
    y = x @ rng.normal(size=(20, 3)) + 0.05 * rng.normal(size=(500, 3))
    (fit,) = probe_stats.ridge_r2(x[:400], y[:400], [(x[400:], y[400:])])
    assert fit > 0.99
    (noise,) = probe_stats.ridge_r2(x[:400], rng.normal(size=(400, 3)), [(x[400:], rng.normal(size=(100, 3)))])
    assert noise < 0.05
    # Far more features than samples (the dual form): a target the features hold linearly is found.
    latent = rng.normal(size=(300, 5))
    wide = latent @ rng.normal(size=(5, 2000)) + 0.01 * rng.normal(size=(300, 2000))
    (found,) = probe_stats.ridge_r2(wide[:200], latent[:200, :2], [(wide[200:], latent[200:, :2])])
    assert found > 0.99


def test_r2_by_hand():
    y = np.array([[1.0], [2.0], [3.0]])
    assert probe_stats.r2(y, y, np.array([2.0])) == 1.0
    assert probe_stats.r2(y, np.full_like(y, 2.0), np.array([2.0])) == 0.0
    # against the training mean 0: SS = 14, SSE of predicting 2 everywhere = 2
    assert abs(probe_stats.r2(y, np.full_like(y, 2.0), np.array([0.0])) - (1 - 2 / 14)) < 1e-12


def _synthetic(style_weight: float, n=96, k=32, d=24, seed=0):
    """Features = a map of the state plus `style_weight` x a map of the colour setting (default
    colours: setting 0's)."""
    rng = np.random.default_rng(seed)
    physics = rng.normal(size=(n, 4))
    colours = rng.uniform(size=(k + 1, 12))
    a, b = rng.normal(size=(4, d)), rng.normal(size=(12, d))
    default = physics @ a + style_weight * (colours[0] @ b)
    held = np.arange(n) >= 3 * n // 4
    shifted = np.stack([physics[held] @ a + style_weight * (c @ b) for c in colours[1:9]])
    styled = np.stack([physics[held][:8] @ a + style_weight * (c @ b) for c in colours[1:]])
    return default, shifted, styled, physics, colours[1:], held


def test_features_that_ignore_colour_have_no_style_sensitivity_and_keep_their_content():
    f = probe_stats.figures(*_synthetic(0.0), np.random.default_rng(1))
    assert f["style_sensitivity"] == 0.0
    assert f["content_r2_default"] > 0.99 and abs(f["content_r2_shifted"] - f["content_r2_default"]) < 1e-9
    assert f["style_r2"] < 0.05                       # nothing of the colours is in them


def test_features_that_follow_colour_are_style_sensitive_and_decode_it():
    f = probe_stats.figures(*_synthetic(5.0), np.random.default_rng(1))
    assert f["style_sensitivity"] > 1.0 and f["style_r2"] > 0.9
    assert f["content_r2_shifted"] < f["content_r2_default"]


def test_summary_is_the_mean_and_student_t_interval_over_seeds():
    per_seed = [{m: v for m in probe_stats.METRICS} for v in (1.0, 2.0, 3.0)]
    s = probe_stats.summary(per_seed)["style_sensitivity"]
    assert s["mean"] == 2.0 and s["n"] == 3 and abs(s["ci95"] - 4.302653 / np.sqrt(3)) < 1e-5


def test_bad_settings_are_one_line():
    with pytest.raises(ConfigError, match="colors"):
        probe.ProbeSettings(colors="medium")
    with pytest.raises(ConfigError, match="at least 2 episodes"):
        probe.ProbeSettings(episodes=1)
    with pytest.raises(ConfigError, match="at least 4 colour settings"):
        probe.ProbeSettings(settings=2)
    from tiny import TINY
    for field, value, message in (("probe_settings", 101, "<= 100"), ("probe_states", 2, ">= 4"),
                                  ("probe_every", -1, ">= 0")):
        with pytest.raises(ConfigError, match=f"{field} must be {message}"):
            dataclasses.replace(TINY, **{field: value})


@pytest.mark.parametrize("name", ["sac", "drqv2", "curl"])
def test_every_agent_gives_the_features_its_heads_read(name):
    from cibc_jax.agent import make_agent
    from cibc_jax.defaults import defaults_for
    cfg = defaults_for(name, "cartpole_balance", cibc=name == "sac")
    small = dict(hidden_dim=32, **({"image_size": 32} if name == "curl" else {}))
    cfg = dataclasses.replace(cfg, agent=dataclasses.replace(cfg.agent, **small))
    agent = make_agent(cfg)
    size = 40 if name == "curl" else 32
    state = agent.init(jax.random.PRNGKey(0), (size, size, 9), 1)
    policy = agent.policy_params(state)
    obs = jax.random.randint(jax.random.PRNGKey(1), (5, size, size, 9), 0, 256).astype(jnp.uint8)
    f = agent.policy_features(policy, obs)
    assert f.shape == (5, 9 * 9 * 32) and f.dtype == jnp.float32     # four 3x3 convs of 32 px, stride 2 first
    assert bool(jnp.all(f >= 0)) and float(jnp.std(f)) > 0           # ReLU features, not constant


@dataclasses.dataclass(frozen=True)
class MeanColour:
    """An agent that acts as `inner` does but whose features are each channel's mean colour."""
    inner: object

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def policy_features(self, policy, obs):
        return jnp.mean(obs.astype(jnp.float32), axis=(-3, -2))


@pytest.fixture(scope="module")
def tiny_prober():
    from cibc_jax import envs
    from cibc_jax.agent import make_agent
    from tiny import TINY
    agent = MeanColour(make_agent(TINY))
    env = envs.make(TINY.task, **TINY.env_kwargs(training=False))
    settings = probe.ProbeSettings(states=32, episodes=4, settings=4)
    prober = probe.Prober(TINY, agent, settings)
    return prober, probe.untrained_policies(TINY, agent.inner, env, TINY.seeds), env


@pytest.mark.slow
def test_renders_of_a_state_change_only_its_pixels_and_the_mean_colour_is_style(tiny_prober):
    """A state's default re-render is what the env showed the policy; in another setting the same
    physics (qpos, qvel) renders to other pixels. Features of the mean colour move further with a
    colour change than with another state: style sensitivity above 1."""
    prober, policies, env = tiny_prober
    (state, *_) = prober.states(policies)
    default, shifted, styled = prober.observations(state)
    assert default.shape == (32, 32, 32, 9) and shifted.shape == (4, 8, 32, 32, 9) and styled.shape[0] == 4
    held = np.flatnonzero(state["held"])
    assert (shifted != default[held][None]).mean() > 0.2                  # another colour: other pixels
    # The physics of the shifted renders is the held state's own (the same stacks are rendered).
    key = jax.random.PRNGKey(3)
    first = env.reset(key)
    qpos, qvel = (np.tile(np.asarray(x)[None, None], (1, 3, 1)) for x in (first.data.qpos, first.data.qvel))
    task = {f"task/{n}": np.tile(np.asarray(v)[None, None], (1, 3) + (1,) * np.ndim(v))
            for n, v in first.info["task"].items()}
    again = prober._renders({"qpos": qpos, "qvel": qvel, **task}, prober.rows[:1])[0, 0]
    np.testing.assert_array_equal(again, np.asarray(first.obs))
    figures = prober.measure(policies)["trained"]
    assert len(figures) == 2 and all(f["style_sensitivity"] > 1.0 for f in figures), figures

"""The style-bias probe (cibc_jax.probe, probe_states, probe_measure, probe_stats): its statistics by
construction and against estimators built to leak, content targets that see every joint of every
task, every agent's layers, renders that change only the pixels, and the pooled, paired measure."""
import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from cibc_jax import probe
from cibc_jax.probing import measure as probe_measure, states as probe_states, stats as probe_stats
from cibc_jax.config import ConfigError


# ------------------------------------------------------------------------------------ ridge and R²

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


def test_r2_by_hand_and_pooled_over_folds():
    y = np.array([[1.0], [2.0], [3.0]])
    assert probe_stats.r2(y, y, np.array([2.0])) == 1.0
    assert probe_stats.r2(y, np.full_like(y, 2.0), np.array([2.0])) == 0.0
    # against the training mean 0: SS = 14, SSE of predicting 2 everywhere = 2
    assert abs(probe_stats.r2(y, np.full_like(y, 2.0), np.array([0.0])) - (1 - 2 / 14)) < 1e-12
    # pooled: the sums first (1 - (1 + 9) / (4 + 16)), not the mean of 1 - 1/4 and 1 - 9/16
    assert probe_stats.r2_of(1 + 9, 4 + 16) == 0.5 != np.mean([1 - 1 / 4, 1 - 9 / 16])
    assert np.isnan(probe_stats.r2_of(3.0, 0.0))


def test_folds_keep_whole_groups_together():
    groups = np.repeat([7, 3, 9, 3, 5], 4)
    folds = probe_stats.group_folds(groups, 4)
    for g in np.unique(groups):
        assert len(np.unique(folds[groups == g])) == 1
    assert len(np.unique(folds)) == 4


def _episodes_with_a_nuisance(seed):
    """Smooth trajectories (the content) seen through noisy features, beside features that let a fit
    memorise each episode's trajectory over time (an episode code times a basis of time): neighbours
    in time share them, other episodes do not."""
    rng = np.random.default_rng(seed)
    episodes, steps = 16, 40
    t = np.linspace(0, 1, steps)
    basis = np.exp(-((t[:, None] - np.linspace(0, 1, 12)[None]) ** 2) / (2 * 0.05 ** 2))
    xs, ys = [], []
    for _ in range(episodes):
        y = np.sin(2 * np.pi * rng.uniform(1, 3, 3) * t[:, None] + rng.uniform(0, 2 * np.pi, 3))
        memo = (basis[:, :, None] * rng.normal(size=40)[None, None]).reshape(steps, -1) * 3.0
        xs.append(np.concatenate([np.repeat(y + 0.7 * rng.normal(size=y.shape), 10, axis=1), memo], 1))
        ys.append(y)
    return np.concatenate(xs), np.concatenate(ys), np.repeat(np.arange(episodes), steps)


@pytest.mark.parametrize("seed", range(4))
def test_the_content_penalty_chosen_by_episode_does_not_reward_memorising_episodes(seed):
    """Folds over samples (neighbouring, nearly equal states in different folds: the shipped probe's)
    choose the smallest penalty and predict held-out episodes worse than the mean; folds by episode
    choose a larger one, which carries over."""
    x, y, episode = _episodes_with_a_nuisance(seed)
    held = episode >= 12
    grouped = probe_stats.Ridge(x[~held], y[~held], episode[~held])
    leaky = probe_stats.Ridge(x[~held], y[~held], np.arange(int((~held).sum())))
    grouped_r2, leaky_r2 = (probe_stats.r2_of(*f.errors(x[held], y[held])) for f in (grouped, leaky))
    assert grouped.lam > leaky.lam and grouped_r2 > 0.2 and leaky_r2 < 0.0, (grouped_r2, leaky_r2)


def _settings_with_one_target_each(seed, leaky=False):
    """32 settings x 8 renders: the colours show linearly but noisily; each setting also has a code of
    its own (no colour in it) that a fit can memorise its target by."""
    rng = np.random.default_rng(seed)
    k, m, c = 32, 8, 12
    colours = rng.uniform(size=(k, c))
    mix, codes = rng.normal(size=(c, 24)), rng.normal(size=(k, 50)) * 0.3
    styled = np.stack([np.concatenate([colours[s] @ mix + rng.normal(size=(m, 24)),
                                       codes[s] + 0.1 * rng.normal(size=(m, 50))], 1) for s in range(k)])
    return styled, colours


@pytest.mark.parametrize("seed", range(3))
def test_the_style_penalty_chosen_by_setting_does_not_reward_memorising_settings(seed):
    styled, colours = _settings_with_one_target_each(seed)
    errors = probe_stats.style_errors(styled, colours)
    grouped = probe_stats.r2_of(sum(errors["sse"]), sum(errors["ss"]))
    # The same outer folds with the inner folds over samples (every setting in every fold): the leak.
    k, m = styled.shape[:2]
    setting, x, y = np.repeat(np.arange(k), m), styled.reshape(k * m, -1), np.repeat(colours, m, axis=0)
    outer, sse, ss = probe_stats.group_folds(setting, probe_stats.STYLE_FOLDS), 0.0, 0.0
    for f in np.unique(outer):
        test = outer == f
        fit = probe_stats.Ridge(x[~test], y[~test], np.arange(int((~test).sum())))
        e, s = fit.errors(x[test], y[test])
        sse, ss = sse + e, ss + s
    leaky = probe_stats.r2_of(sse, ss)
    assert grouped > 0.2 and leaky < grouped - 0.3, (grouped, leaky)
    assert min(errors["lambdas"]) > probe_stats.LAMBDAS[0]


def test_each_inner_fold_is_centred_and_standardised_on_its_own_fitting_samples():
    """Features with no information and a target mean per setting: folds centred on the whole
    training set (the validation fold included) scored R² near +0.1; honest folds score about 0.
    And the inner R² equals one computed fold by fold from scratch."""
    rng = np.random.default_rng(0)
    setting = np.repeat(np.arange(24), 32)
    y = np.repeat(rng.uniform(size=(24, 12)), 32, axis=0)
    x = rng.normal(size=(len(y), 40))
    fit = probe_stats.Ridge(x, y, setting)
    assert max(fit.cv_r2) < 0.01, fit.cv_r2
    folds, sse, ss = probe_stats.group_folds(setting, probe_stats.INNER_FOLDS), 0.0, 0.0
    for f in np.unique(folds):
        h = folds == f
        mx, my, sy = x[~h].mean(0), y[~h].mean(0), y[~h].std(0)
        xc = x[~h] - mx
        (alpha,) = probe_stats._solves(xc @ xc.T, (y[~h] - my) / sy, [fit.lam])
        sse += np.sum(((y[h] - my) / sy - (x[h] - mx) @ xc.T @ alpha) ** 2)
        ss += np.sum(((y[h] - my) / sy) ** 2)
    assert abs(fit.cv_r2[probe_stats.LAMBDAS.index(fit.lam)] - (1 - sse / ss)) < 1e-9


def test_a_penalty_at_the_grids_edge_is_flagged_and_the_grid_reaches_up():
    assert max(probe_stats.LAMBDAS) >= 1e4
    rng = np.random.default_rng(0)
    x = rng.normal(size=(80, 5))
    fit = probe_stats.Ridge(x, x @ rng.normal(size=(5, 2)), np.arange(80))   # noiseless: the smallest wins
    assert fit.lam == probe_stats.LAMBDAS[0] and fit.at_edge
    noise = probe_stats.Ridge(x, rng.normal(size=(80, 2)), np.arange(80))     # nothing to fit: a large one
    assert noise.lam >= 100 and all(r <= 0.05 for r in noise.cv_r2)


# ------------------------------------------------------------------------------------ distances

def test_distances_numerator_and_denominator_by_hand_and_the_denoising_factor():
    default = np.array([[0.0, 0.0], [3.0, 4.0]])
    held = np.array([True, False])
    shifted = np.array([[[1.0, 0.0]], [[0.0, 2.0]]])      # state 0 in two settings: moved 1 and 2
    record = probe_stats.distances(default, shifted, held, np.array([1, 0]))
    assert record["style_sq"] == [1.0, 4.0] and record["style_d"] == [1.0, 2.0]
    assert record["content_sq"] == 25.0 and record["content_d"] == 5.0
    f = probe_stats.figures_of({**record})
    assert f["style_sensitivity"] == 2.5 / 25.0
    assert abs(f["denoising_factor"] - (5.0 - 1.5) / (5.0 + 1.5)) < 1e-12
    assert probe_stats.figures_of(record, shift_settings=[1, 1])["style_sensitivity"] == 4.0 / 25.0


def test_a_dead_or_collapsed_layer_is_nan_with_its_reason_not_a_perfect_zero():
    held = np.array([True, False, False])
    dead = probe_stats.distances(np.zeros((3, 4)), np.zeros((2, 1, 4)), held, np.array([1, 2, 0]))
    assert probe_stats.degenerate(dead).startswith("dead")
    assert np.isnan(probe_stats.figures_of(dead)["style_sensitivity"])
    same = np.ones((3, 4))
    collapsed = probe_stats.distances(same, same[held][None] + 0.5, held, np.array([1, 2, 0]))
    assert probe_stats.degenerate(collapsed).startswith("collapse")
    assert np.isnan(probe_stats.figures_of(collapsed)["denoising_factor"])


def test_the_numerator_and_denominator_tell_less_colour_from_more_content():
    """Content units 10x larger: the ratio falls 100x with the colour response unchanged; the record
    says which (the numerator stays, the denominator grows)."""
    rng = np.random.default_rng(0)
    content, colour = rng.normal(size=(64, 3)), rng.normal(size=(8, 3))
    held = np.arange(64) >= 48
    def layer(scale):
        default = np.concatenate([scale * content, np.zeros((64, 3))], 1)
        shifted = np.stack([np.concatenate([scale * content[held], np.tile(c, (16, 1))], 1) for c in colour])
        return probe_stats.distances(default, shifted, held, (np.arange(64) + 7) % 64)
    small, large = layer(1.0), layer(10.0)
    assert np.allclose(small["style_sq"], large["style_sq"]) and abs(large["content_sq"] / small["content_sq"] - 100) < 1e-6
    ratio = probe_stats.figures_of(small)["style_sensitivity"] / probe_stats.figures_of(large)["style_sensitivity"]
    assert abs(ratio - 100) < 1e-6


def _records(style_sq_by_seed):
    return [{"layer": {"style_sq": list(v), "style_d": list(np.sqrt(v)), "content_sq": 1.0, "content_d": 1.0,
                       "scale_sq": 1.0}} for v in style_sq_by_seed]


def test_intervals_are_student_t_over_seeds_widened_by_the_settings():
    """One setting: exactly the Student t interval over 3 seeds (a bootstrap of 3 seeds covered the
    truth 74% of the time). Seeds that agree over settings that do not: not a point."""
    from scipy import stats
    rng = np.random.default_rng(0)
    out = probe_stats.interval(_records([[0.1], [0.2], [0.3]]), "layer", rng, draws=50)["style_sensitivity"]
    half = stats.t.ppf(0.975, 2) * 0.1 / np.sqrt(3)
    assert abs(out["mean"] - 0.2) < 1e-12 and abs(out["hi"] - out["mean"] - half) < 1e-9 and out["n"] == 3
    spread = probe_stats.interval(_records([[0.1, 0.5, 0.9, 0.3]] * 3), "layer", rng, draws=200)["style_sensitivity"]
    assert abs(spread["mean"] - 0.45) < 1e-12 and spread["hi"] - spread["lo"] > 0.2 and spread["seeds_sd"] == 0.0
    # Two runs (Welch): one seed each would say nothing about the seeds; three give t over Welch's df.
    a, b = _records([[0.30], [0.32], [0.28]]), _records([[0.10], [0.14], [0.12]])
    diff = probe_stats.interval(a, "layer", rng, minus=b, draws=50)["style_sensitivity"]
    assert abs(diff["mean"] - 0.18) < 1e-12 and diff["lo"] > 0 and diff["n"] == [3, 3]


def test_a_paired_difference_pairs_seeds_and_leaves_out_a_degenerate_one():
    """Trained seed 0 collapsed (NaN): the difference is the mean of seeds 1 and 2's own differences."""
    trained = _records([[0.5], [0.4], [0.6]])
    trained[0]["layer"]["content_sq"] = 0.0                      # collapse: its ratios are NaN
    initial = _records([[9.0], [0.5], [0.7]])
    out = probe_stats.interval(trained, "layer", np.random.default_rng(0), minus=initial, paired=True,
                               draws=20)["style_sensitivity"]
    assert abs(out["mean"] - (-0.1)) < 1e-12 and out["n"] == 2


# ------------------------------------------------------------------------------------ targets

def test_content_targets_by_hand_and_without_constant_or_affine_copies():
    qpos = np.array([[0.0, np.pi / 2, 1.0, 0.0, 0.0, 0.0]])   # a slide, a hinge, a ball joint at rest
    y = probe_states.content_targets(qpos, np.array([[1.0, 2.0, 0.0, 0.0, 0.0]]), np.array([[[0.5, 0.0, -1.0]]]),
                                     np.array([1.5]), [probe_states.SLIDE, probe_states.HINGE, probe_states.BALL],
                                     [0, 1, 2])
    np.testing.assert_allclose(y, [[0.5, 0, -1, 1.5, np.cos(np.pi / 2), 1.0, *np.eye(3).ravel(), 1, 2, 0, 0, 0]], atol=1e-12)
    # q and -q are one orientation: one rotation matrix (a sign-fixed quaternion jumps at w = 0)
    q = np.array([[0.0, 0.0, 0.0, 1.0], [0.0, 0.0, 0.0, -1.0], [0.01, 0.0, 0.0, 1.0], [-0.01, 0.0, 0.0, 1.0]])
    m = probe_states.rotation_matrices(q)
    np.testing.assert_allclose(m[0], m[1]) and np.testing.assert_allclose(m[2], m[3], atol=1e-3)
    keep = probe_stats.clean_columns(np.array([[1.0, 5.0, 1.0, 2.0, 0.0], [2.0, 5.0, 2.0, 3.0, 1.0],
                                               [4.0, 5.0, 4.0, 5.0, 0.0]]))
    assert keep.tolist() == [True, False, False, False, True]   # constant, a copy, an affine copy dropped


@pytest.mark.parametrize("task", sorted(__import__("cibc_jax.envs.tasks", fromlist=["TASKS"]).TASKS))
def test_two_states_that_differ_in_one_joint_only_get_different_targets(task):
    """What the camera shows of each joint moved alone (a hinge by 0.3 rad, a slide by 5 cm, a free
    joint's position and its orientation apart) changes the targets; the one exception is a
    horizontal move that a tracking camera follows whole (walker's, cheetah's, hopper's root x:
    nothing drawn moves against the camera). The shipped probe's bodies' frames missed an end
    link's own rotation: cartpole's pole angle was no target."""
    from cibc_jax.envs.render import visible_objects
    from cibc_jax.envs.tasks import REGISTRY
    spec = REGISTRY[task]()
    model = spec.load_model()
    spec.adjust_model(model)
    data, camera = mujoco.MjData(model), spec.camera_id
    geoms, sites = visible_objects(model)

    def shown(qpos):
        data.qpos[:] = qpos
        mujoco.mj_forward(model, data)
        origin = data.cam_xpos[camera].copy()
        positions = np.concatenate([data.geom_xpos[geoms], data.site_xpos[sites]]) - origin
        return probe_states.content_targets(qpos[None], np.zeros((1, model.nv)), positions[None], origin[None, 2],
                                            model.jnt_type, model.jnt_qposadr)[0], origin
    base = model.qpos0.copy()
    reference, origin = shown(base)
    for j in range(model.njnt):
        at, kind = model.jnt_qposadr[j], model.jnt_type[j]
        moves = {probe_states.HINGE: [(at, 0.3)], probe_states.SLIDE: [(at, 0.05)],
                 probe_states.FREE: [(at, 0.05), (at + 2, 0.05), "rotate"], probe_states.BALL: ["rotate"]}[kind]
        for move in moves:
            q = base.copy()
            if move == "rotate":
                start = at + (3 if kind == probe_states.FREE else 0)
                mujoco.mju_mulQuat(q[start:start + 4], np.array([np.cos(0.15), 0.0, 0.0, np.sin(0.15)]),
                                   base[start:start + 4].copy())
            else:
                q[move[0]] += move[1]
            targets, moved = shown(q)
            followed = model.cam_mode[camera] != 0 and abs(moved[2] - origin[2]) < 1e-9 and \
                np.abs(moved - origin).max() > 0.02
            assert np.abs(targets - reference).max() > 1e-6 or followed, (task, model.joint(j).name, move)


# ------------------------------------------------------------------------------------ settings and layers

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


@pytest.mark.parametrize("name,cibc", [("sac", True), ("sac", False), ("drqv2", False), ("curl", False)])
def test_every_agent_gives_the_layers_the_probe_reads(name, cibc):
    """conv: what acting reads; representation: G_f, the input of the critics' heads (CIBC's
    losses act on it); action: the policy's mean action; q: both critics' Q of it; each equal to the
    agent's own functions."""
    from cibc_jax.agent import make_agent
    from cibc_jax.config.defaults import defaults_for
    cfg = defaults_for(name, "cartpole_balance", cibc=cibc)
    small = dict(hidden_dim=32, **({"image_size": 32} if name == "curl" else {}))
    cfg = dataclasses.replace(cfg, agent=dataclasses.replace(cfg.agent, **small))
    agent = make_agent(cfg)
    size = 40 if name == "curl" else 32
    state = agent.init(jax.random.PRNGKey(0), (size, size, 9), 1)
    policy = agent.policy_params(state)
    obs = jax.random.randint(jax.random.PRNGKey(1), (5, size, size, 9), 0, 256).astype(jnp.uint8)
    layers = agent.probe_layers(state, obs)
    assert set(layers) == {"conv", "representation", "action", "q"}
    base = getattr(agent, "base", agent)
    view = obs if name != "curl" else __import__("cibc_jax.networks.curl", fromlist=["center_crop"]).center_crop(obs, 32)
    np.testing.assert_allclose(layers["conv"], agent.policy_features(policy, obs), rtol=1e-6)
    np.testing.assert_allclose(layers["representation"], base.features(base.encoder_params(getattr(state, "base", state)),
                                                                       view, 1), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(layers["action"], agent.act(policy, obs, jax.random.PRNGKey(2), deterministic=True),
                               rtol=1e-5, atol=1e-6)
    assert layers["q"].shape == (5, 2) and layers["representation"].shape == (5, cfg.agent.feature_dim)
    assert all(v.dtype == jnp.float32 for v in layers.values())


# ------------------------------------------------------------------------------------ renders and the measure

@dataclasses.dataclass(frozen=True)
class MeanColour:
    """An agent that acts as `inner` does but whose representation is each channel's mean colour."""
    inner: object

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def probe_layers(self, state, obs):
        return {**self.inner.probe_layers(state, obs), "representation": jnp.mean(obs.astype(jnp.float32), axis=(-3, -2))}


@pytest.fixture(scope="module")
def tiny():
    from cibc_jax.program import carry
    from cibc_jax import envs
    from cibc_jax.agent import make_agent
    from tiny import TINY
    agent = make_agent(TINY)
    env = envs.make(TINY.task, **TINY.env_kwargs(training=False))
    initial = jax.jit(lambda: carry.initial_agents(agent, env, TINY.seeds, TINY.seed))()
    other = jax.jit(lambda: carry.initial_agents(agent, env, TINY.seeds, TINY.seed + 1))()
    settings = probe.ProbeSettings(states=32, episodes=4, settings=4)
    return {"cfg": TINY, "agent": agent, "env": env, "initial": initial, "other": other, "settings": settings}


@pytest.mark.slow
def test_renders_of_a_state_change_only_its_pixels_and_the_mean_colour_is_style(tiny):
    """A state's default re-render is what the env showed the policy; in another setting the same
    physics (qpos, qvel) renders to other pixels. A representation of the mean colour moves further
    with a colour change than with another state (sensitivity above 1, denoising factor below 0)."""
    from cibc_jax.program import loop
    cfg, agent, env = tiny["cfg"], tiny["agent"], tiny["env"]
    prober = probe_states.Prober(cfg, MeanColour(agent), tiny["settings"])
    parts = prober.states(loop.policies(agent, tiny["initial"], cfg.seeds))
    pooled = probe_states.pool(parts)
    default, shifted, styled = prober.observations(pooled)
    n = 2 * 4 * 4   # 2 seeds x 4 episodes x 4 states (32 per run, over its seeds)
    assert default.shape == (n, 32, 32, 9) and shifted.shape == (4, int(pooled["held"].sum()), 32, 32, 9)   # min(8, settings)
    assert styled.shape[0] == 4 and len(np.unique(pooled["episode"])) == 8
    held = np.flatnonzero(pooled["held"])
    assert (shifted != default[held][None]).mean() > 0.2                  # another colour: other pixels
    first = env.reset(jax.random.PRNGKey(3))
    qpos, qvel = (np.tile(np.asarray(x)[None, None], (1, 3, 1)) for x in (first.data.qpos, first.data.qvel))
    task = {f"task/{k}": np.tile(np.asarray(v)[None, None], (1, 3) + (1,) * np.ndim(v)) for k, v in first.info["task"].items()}
    np.testing.assert_array_equal(prober.render({"qpos": qpos, "qvel": qvel, **task}, prober.rows[:1])[0, 0],
                                  np.asarray(first.obs))
    _, (records,) = probe.measure([{"cfg": cfg, "agent": MeanColour(agent), "agents": tiny["initial"]}], tiny["settings"])
    for r in records["trained"]:
        f = probe_stats.figures_of(r["representation"])
        assert f["style_sensitivity"] > 1.0 and f["denoising_factor"] < 0.0, f
        assert r["pixels"]["dimension"] == 32 * 32 * 9 and r["representation"]["content"]["lambda"] in probe_stats.LAMBDAS


@pytest.mark.slow
def test_several_runs_are_measured_on_one_pooled_set_and_an_encoder_against_itself_differs_by_nothing(tiny):
    """Two sources: their states pooled (each seed of each contributes), every encoder measured on all
    of them; a run compared with itself differs by 0 (its interval, over seeds drawn apart, about 0);
    another's difference is not 0; trained against initial is paired by seed (here the same agents:
    exactly 0, a zero interval)."""
    cfg, agent = tiny["cfg"], tiny["agent"]
    a = {"cfg": cfg, "agent": agent, "agents": tiny["initial"], "initial": tiny["initial"]}
    b = {"cfg": cfg, "agent": agent, "agents": tiny["other"]}
    described, (ra, rb) = probe.measure([a, b], tiny["settings"])
    assert described["states"] == 2 * 32 and described["episodes"] == 2 * 2 * 4
    rng = np.random.default_rng(0)
    same = probe_measure.paired(ra["trained"], ra["trained"], rng)["representation"]["style_sensitivity"]
    assert same["mean"] == 0.0 and same["lo"] < 0.0 < same["hi"]   # two runs' seeds are drawn apart
    other = probe_measure.paired(ra["trained"], rb["trained"], rng)["conv"]["style_sensitivity"]
    assert other["mean"] != 0.0
    summary = probe_measure.summarise(ra, rng)
    zero = summary["trained_minus_initial"]["representation"]["denoising_factor"]   # trained is initial here
    assert zero["mean"] == 0.0 and zero["lo"] == zero["hi"] == 0.0
    assert set(summary["trained"]) == {"pixels", "conv", "representation", "action", "q"}

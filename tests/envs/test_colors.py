"""DMC-GB's colour shifts (envs/colors.py, the renderer's settings, the env's per-episode draw).

Parity: dm_control renders DMC-GB's edit of its materials.xml and skybox.xml (written here
independently, as attribute substitutions on the XML text) with its own OpenGL renderer (OSMesa);
our frame at the same state under the same setting should be as close to it as our frame in the
default colours is to dm_control's default one, region by region (sky, the `self` body, the floor).
"""
from __future__ import annotations

import json
import os
import re

import chex
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from dm_control import mujoco as dm_mujoco
from dm_control import suite

from cibc_jax import envs
from cibc_jax.envs import colors
from cibc_jax.envs.tasks import REGISTRY

SIZE = 84
HARD = (0, 37, 71)    # the settings of color_hard checked against dm_control
STATES = (9, 29)      # control steps of a random rollout at which frames are compared


def _hard_json():
    with open(os.path.join(os.path.dirname(colors.__file__), "data", "dmcgb", "color_hard.json")) as f:
        return json.load(f)


def dmcgb_edit(assets: dict, setting: dict) -> dict:
    """DMC-GB's edit (its settings.py), independently: the attributes substituted in the XML text."""
    def sub(text, element, attr, value):
        return re.sub(rf'(<{element}[^>]*?){attr}="[^"]*"', lambda m: m.group(1) + f'{attr}="{value}"', text,
                      count=1, flags=re.S)
    rgb = lambda v: f"{v[0]} {v[1]} {v[2]}"  # noqa: E731
    out = dict(assets)
    m = out[colors.MATERIALS].decode()
    m = sub(m, 'texture name="grid"', "rgb1", rgb(setting["grid_rgb1"]))
    m = sub(m, 'texture name="grid"', "rgb2", rgb(setting["grid_rgb2"]))
    m = sub(m, 'material name="self"', "rgba", rgb(setting["self_rgb"]) + " 1")
    k = sub(out[colors.SKYBOX].decode(), 'texture name="skybox"', "rgb1", rgb(setting["skybox_rgb"]))
    out[colors.MATERIALS], out[colors.SKYBOX] = m.encode(), k.encode()
    return out


# ---------------------------------------------------------------------------- settings and their checks

def test_named_sets_are_dmcgbs_hundred_settings_in_field_order():
    hard = colors.named("hard")
    chex.assert_shape(hard, (100, 4, 3))
    chex.assert_shape(colors.named("easy"), (100, 4, 3))
    first = _hard_json()[0]
    np.testing.assert_array_equal(hard[0], np.asarray([first[k] for k in colors.FIELDS], np.float32))
    assert hard.min() >= 0 and hard.max() <= 1


@pytest.mark.parametrize("spec, message", [
    ("medium", "unknown colour set 'medium'; expected one of easy, hard, default or a setting dict"),
    ([{"grid_rgb1": [0, 0, 0], "grid_rgb2": [0, 0, 0], "self_rgb": [0, 0, 0]}],
     "colour setting 0 lacks skybox_rgb (a setting has grid_rgb1, grid_rgb2, self_rgb, skybox_rgb)"),
    ([{"grid_rgb1": [0, 0, 0], "grid_rgb2": [0, 0, 0], "self_rgb": [1.5, 0, 0], "skybox_rgb": [0, 0, 0]}],
     "colour setting 0's self_rgb [1.5, 0.0, 0.0] is outside [0, 1]"),
    ([{"grid_rgb1": [0, 0], "grid_rgb2": [0, 0, 0], "self_rgb": [0, 0, 0], "skybox_rgb": [0, 0, 0]}],
     "colour setting 0's grid_rgb1 is [0, 0]; expected three numbers in [0, 1]"),
    ([], "colors is an empty list; pass None for the default colours"),
])
def test_bad_specs_are_one_line_errors_before_anything_compiles(spec, message):
    with pytest.raises(colors.ColorError) as err:
        envs.make("cartpole_balance", colors=spec)
    assert str(err.value) == message and "\n" not in str(err.value)


def test_palette_concatenates_parts_and_says_where_each_is():
    default = np.full((4, 3), 0.5, np.float32)
    table, ranges = colors.palette(["default", "hard", "easy"], default)
    chex.assert_shape(table, (201, 4, 3))
    assert ranges == {"default": (0, 1), "hard": (1, 100), "easy": (101, 100)}
    np.testing.assert_array_equal(table[0], default)
    np.testing.assert_array_equal(table[1:101], colors.named("hard"))
    assert colors.palette(None, default)[0].shape == (0, 4, 3)


def test_our_asset_edit_compiles_the_same_colours_as_dmcgbs():
    task = REGISTRY["walker_walk"]()
    setting = _hard_json()[5]
    ours = task.load_model(lambda a: colors.edit_assets(a, setting))
    theirs = task.load_model(lambda a: dmcgb_edit(a, setting))
    for name in ("grid", "skybox"):
        np.testing.assert_array_equal(colors.texture_pixels(ours, name), colors.texture_pixels(theirs, name))
    np.testing.assert_allclose(ours.mat_rgba, theirs.mat_rgba, atol=1e-7)


def test_probe_reproduces_mujocos_shifted_textures():
    """The grid's roles give MuJoCo's compiled checker texel for texel; the sky's rgb1 weights give
    its gradient within one byte (the weights themselves are read from bytes)."""
    task = REGISTRY["cartpole_swingup"]()
    probe = colors.probe(task.load_model, task.common_assets())
    np.testing.assert_array_equal(probe.default, colors.as_rows(
        {"grid_rgb1": [.1, .2, .3], "grid_rgb2": [.2, .3, .4], "self_rgb": [.7, .5, .3], "skybox_rgb": [.4, .6, .8]}))
    for i in (0, 50, 99):
        setting = _hard_json()[i]
        model = task.load_model(lambda a: dmcgb_edit(a, setting))
        rows = colors.as_rows(setting)
        checker = np.stack([rows[0], rows[1], probe.grid_mark])
        grid = np.floor(checker[probe.grid_roles] * np.float32(255))
        np.testing.assert_array_equal(grid, colors.texture_pixels(model, "grid"))
        sky = colors.texture_pixels(model, "skybox").astype(np.float32)
        stars = sky.min(-1) == 255    # the gradient's random marks, which the renderer leaves out
        predicted = np.floor(probe.sky_weight[..., None] * rows[3] * 255)
        assert np.abs(predicted - sky)[~stars].max() <= 1


# ---------------------------------------------------------------------------- the env

DEFAULT_ROWS, FORCED_ROWS, HARD_ROWS = (0, 1), (1, 1), (2, 100)   # the module env's palette


@pytest.fixture(scope="module")
def pendulum():
    """pendulum at 16 px (the cheapest physics to compile), without colours and with a palette of
    ['default', one forced setting, DMC-GB's hard set], and their jitted reset and step, shared."""
    kw = dict(height=16, width=16)
    plain = envs.make("pendulum_swingup", **kw)
    shifted = envs.make("pendulum_swingup", colors=["default", _hard_json()[3], "hard"], **kw)
    assert shifted.color_ranges == {"default": DEFAULT_ROWS, "setting 1": FORCED_ROWS, "hard": HARD_ROWS}
    return dict(plain=plain, env=shifted, plain_reset=jax.jit(plain.reset), plain_step=jax.jit(plain.step),
                reset=jax.jit(shifted.reset), step=jax.jit(shifted.step))


@pytest.mark.slow   # two resets and two steps compiled: ~26 s cold
def test_default_setting_renders_bit_identical_frames(pendulum):
    key, action = jax.random.PRNGKey(7), jnp.ones(1)
    a = pendulum["plain_reset"](key)
    b = pendulum["reset"](key, jnp.asarray(DEFAULT_ROWS))
    np.testing.assert_array_equal(a.obs, b.obs)
    np.testing.assert_array_equal(a.data.qpos, b.data.qpos)  # the colour draw leaves the physics draw alone
    for _ in range(3):
        a, b = pendulum["plain_step"](a, action), pendulum["step"](b, action)
    np.testing.assert_array_equal(a.obs, b.obs)
    assert "color" not in a.info and int(b.info["color"]) == 0


def test_a_forced_setting_shifts_every_frame_and_leaves_segmentation(pendulum):
    env, key = pendulum["env"], jax.random.PRNGKey(1)
    a = pendulum["plain_reset"](key)
    b = pendulum["reset"](key, jnp.asarray(FORCED_ROWS))
    assert int(b.info["color"]) == 1
    assert np.abs(a.obs.astype(int) - b.obs).mean() > 5
    b2 = pendulum["step"](b, jnp.zeros(1))
    np.testing.assert_array_equal(b2.obs[..., :6], b.obs[..., 3:])   # the stack shifts, the colours stay
    render = jax.jit(env.render)
    np.testing.assert_array_equal(render(b2.data, 1), b2.obs[..., -3:])
    assert np.abs(render(b2.data, 0).astype(int) - b2.obs[..., -3:]).mean() > 5
    np.testing.assert_array_equal(jax.jit(pendulum["plain"].render_segmentation)(a.data),
                                  jax.jit(env.render_segmentation)(b.data))


def test_the_draw_is_uniform_over_resets_and_stays_in_its_set(pendulum):
    env = pendulum["env"]
    draw = jax.jit(jax.vmap(lambda k, cs: env._draw_color(k, cs)[0], in_axes=(0, None)))
    keys = jax.random.split(jax.random.PRNGKey(0), 5000)
    rows = np.asarray(draw(keys, jnp.asarray(HARD_ROWS))) - HARD_ROWS[0]
    counts = np.bincount(rows, minlength=100)
    chi2 = ((counts - 50.0) ** 2 / 50.0).sum()
    assert chi2 < 148.2, chi2                  # chi-square, 99 dof, p = 0.001
    assert rows.min() == 0 and rows.max() == 99
    # The draw is the reset's, and reset_to draws it from its key too.
    state = pendulum["reset"](keys[3], jnp.asarray(HARD_ROWS))
    assert int(state.info["color"]) == rows[3] + HARD_ROWS[0]
    again = jax.jit(lambda q, v, k: env.reset_to(q, v, key=k, color_set=jnp.asarray(HARD_ROWS)))(
        state.data.qpos, state.data.qvel, keys[3])
    assert int(again.info["color"]) == rows[3] + HARD_ROWS[0]
    np.testing.assert_array_equal(again.obs, state.obs)


def test_one_program_serves_every_setting(pendulum):
    env = pendulum["env"]

    @jax.jit
    @chex.assert_max_traces(n=1)
    def step(state, action):
        return env.step(state, action)

    state = pendulum["reset"](jax.random.PRNGKey(0), jnp.asarray(HARD_ROWS))
    frames = set()
    for row in (2, 19, 101):
        out = step(state.replace(info={**state.info, "color": jnp.int32(row)}), jnp.zeros(1))
        frames.add(np.asarray(out.obs[..., -3:]).tobytes())
    assert len(frames) == 3                    # three settings, three different frames, one trace


@pytest.mark.slow   # the batched step with its reset compiled: ~30 s cold
def test_auto_reset_redraws_each_episode_within_each_envs_set(pendulum):
    env = pendulum["env"]
    batched = envs.VmapAutoReset(env, 4)
    sets = jnp.asarray([HARD_ROWS, HARD_ROWS, DEFAULT_ROWS, (90, 10)])
    state = jax.jit(batched.reset_from_keys)(jax.random.split(jax.random.PRNGKey(2), 4), sets)
    step = jax.jit(batched.step)
    rows, everyone = [np.asarray(state.info["color"])], jnp.ones(4, bool)
    for _ in range(4):                         # a restart every step: a new episode each time
        state = step(state, jnp.zeros((4, 1)), everyone)
        rows.append(np.asarray(state.info["color"]))
        np.testing.assert_array_equal(state.info["color_set"], sets)
    # Each new episode's first frame is rendered in its own setting.
    frames = jax.jit(jax.vmap(env.render))(state.data, state.info["color"])
    np.testing.assert_array_equal(frames, state.obs[..., -3:])
    rows = np.stack(rows)
    assert (rows[:, :2] >= 2).all() and (rows[:, 2] == 0).all() and ((rows[:, 3] >= 90) & (rows[:, 3] < 100)).all()
    assert len(np.unique(rows[:, 0])) > 1      # a new setting per episode


def test_train_colors_give_the_training_envs_a_set_and_leave_the_evaluation_envs_default():
    """`--train-colors easy`: the palette holds the easy set; the training envs draw from it each
    episode (as the evaluation envs of a shift do), every evaluation cohort's default envs stay
    default; without it and without `--eval-colors` there is no palette at all."""
    import dataclasses

    from cibc_jax.program import carry
    from cibc_jax.config import TrainConfig
    cfg = TrainConfig(task="pendulum_swingup", train_colors="easy", eval_colors=("hard",))
    assert cfg.env_kwargs()["colors"] == ("default", "hard", "easy") and "colors" not in cfg.env_kwargs(training=False)
    assert TrainConfig(task="pendulum_swingup", train_colors="hard", eval_colors=("hard",)).palette_sets == ("hard",)
    assert "colors" not in TrainConfig(task="pendulum_swingup").env_kwargs()

    class Env:   # the ranges a palette ("default", "hard", "easy") gives
        color_ranges = {"default": (0, 1), "hard": (1, 100), "easy": (101, 100)}
    layout = carry.Layout(seeds=2, num_envs=3, eval_episodes=1, cohorts=2, eval_iterations=(0,), episode_steps=10,
                          updates=1, init_steps=0, batch_size=2, seed_loop="map", eval_colors=("hard",),
                          train_colors="easy")
    sets = np.asarray(carry.color_sets(layout, Env())).reshape(2, -1, 2)
    np.testing.assert_array_equal(sets[:, :3], [[(101, 100)] * 3] * 2)          # training: easy
    np.testing.assert_array_equal(sets[:, 3:], [[(0, 1), (1, 100)] * 2] * 2)    # cohorts: default, hard
    assert carry.color_sets(dataclasses.replace(layout, eval_colors=(), train_colors="none"), Env()) is None


# ---------------------------------------------------------------------------- parity with dm_control

def _rollout_states(task: str):
    t = REGISTRY[task]()
    dm = suite.load(t.domain, t.name, task_kwargs={"random": 0})
    rng, spec = np.random.default_rng(0), dm.action_spec()
    dm.reset()
    states = []
    for i in range(max(STATES) + 1):
        dm.step(rng.uniform(spec.minimum, spec.maximum))
        if i in STATES:
            states.append((dm.physics.data.qpos.copy(), dm.physics.data.qvel.copy()))
    return t, states, dm.physics


def _regions(env, seg):
    m = env.sim.mj_model
    mat = np.where(seg >= 0, m.geom_matid[np.maximum(seg, 0)], -2)
    named = {r: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_MATERIAL, r) for r in ("self", "grid")}
    return {"sky": seg < 0, "self": mat == named["self"], "floor": mat == named["grid"]}


def colour_parity(task: str, hard_rows=HARD) -> dict:
    """Our frames against dm_control's, at default colours and under each setting: whole-frame mean
    |difference| and, per region, the mean colour's largest channel difference (0-255 units)."""
    t, states, rollout_physics = _rollout_states(task)
    settings = [None] + [_hard_json()[i] for i in hard_rows]
    env = envs.make(task, height=SIZE, width=SIZE, colors=["default"] + settings[1:])
    sources = env.task_state_source
    task_state = {k: np.array(getattr(rollout_physics.named.model, f)[n], np.float32) for k, (f, n) in sources.items()}
    render = jax.jit(lambda q, v, c: env.render(env.data_from_state(q, v, **task_state), c))
    segment = jax.jit(lambda q, v: env.render_segmentation(env.data_from_state(q, v, **task_state)))
    xml, assets = t.xml_and_assets()
    out = []
    for row, setting in enumerate(settings):
        physics = dm_mujoco.Physics.from_xml_string(xml, assets if setting is None else dmcgb_edit(assets, setting))
        t.adjust_model(physics.model.ptr)
        for k, (f, n) in sources.items():
            getattr(physics.named.model, f)[n] = task_state[k]
        for s, (q, v) in enumerate(states):
            physics.data.qpos[:], physics.data.qvel[:] = q, v
            physics.forward()
            ref = physics.render(SIZE, SIZE, camera_id=env.renderer.camera_id).astype(np.float32)
            got = np.asarray(render(q, v, row), np.float32)
            regions = _regions(env, np.asarray(segment(q, v)))
            out.append(dict(row=row, state=s, frame=float(np.abs(got - ref).mean()),
                            regions={r: (got[m].mean(0), ref[m].mean(0)) for r, m in regions.items() if m.sum() >= 20}))
    return out


def _report(task: str, figures: list) -> None:
    """With COLOR_PARITY_REPORT=PATH, each task's figures go to PATH.TASK.json (docs/DESIGN.md's table)."""
    target = os.environ.get("COLOR_PARITY_REPORT")
    if target:
        rows = [dict(f, regions={r: [np.abs(a - b).max().item(), a.tolist(), b.tolist()]
                                 for r, (a, b) in f["regions"].items()}) for f in figures]
        with open(f"{target}.{task}.json", "w") as out:
            json.dump(rows, out, indent=1)


def _check_parity(task: str):
    figures = colour_parity(task)
    _report(task, figures)
    default = {f["state"]: f for f in figures if f["row"] == 0}
    for f in figures:
        if f["row"] == 0:
            continue
        base = default[f["state"]]
        # As close as the default colours: the whole frame, and each region's mean colour.
        assert f["frame"] <= base["frame"] + 2.0, (task, f["row"], f["frame"], base["frame"])
        moved = False
        for r, (ours, theirs) in f["regions"].items():
            base_ours, base_theirs = base["regions"][r]
            gap, base_gap = np.abs(ours - theirs).max(), np.abs(base_ours - base_theirs).max()
            assert gap <= base_gap + 10.0, (task, f["row"], r, gap, base_gap)
            # The shift is really applied: our region moved as dm_control's did, and leaving the
            # setting out (our default frame) would be further off than the bound allows.
            change_ours, change_theirs = ours - base_ours, theirs - base_theirs
            if np.linalg.norm(change_theirs) > 15:
                cos = change_ours @ change_theirs / (np.linalg.norm(change_ours) * np.linalg.norm(change_theirs))
                assert cos > 0.9, (task, f["row"], r, change_ours, change_theirs)
                moved |= np.abs(base_ours - theirs).max() > base_gap + 10.0
        assert moved, (task, f["row"], "no region moved enough to tell a shifted frame from a default one")
    return figures


@pytest.mark.slow   # our 84 px render compiled per task and dm_control's renders: 10-30 s each
@pytest.mark.parametrize("task", ["cartpole_swingup", "walker_walk", "finger_spin", "reacher_easy", "quadruped_walk"])
def test_shifted_frames_match_dm_control_as_the_default_ones_do(task):
    _check_parity(task)

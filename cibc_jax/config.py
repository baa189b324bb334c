"""Frozen configuration dataclasses, validated in `__post_init__`. Derived values are computed, never stored.

Every invalid value raises `ConfigError` (a `ValueError`) naming the field, so that a
library user gets a typed exception and the CLI can print it as one line.
"""
from __future__ import annotations

import dataclasses
import math
import typing
from typing import Literal


def _f(default, help: str):
    """A dataclass field with its `--help` text (the CLI builds its flags from these)."""
    return dataclasses.field(default=default, metadata={"help": help})


# The convs' operand shapes (cibc_jax.networks.tensor_cores); one help text for every agent's field.
ConvLayout = Literal["auto", "plain", "pad", "s2d"]
_CONV_LAYOUT_HELP = ("the convs' operands in tensor-core shapes, the same function: 'pad' (9 channels -> 16 with zeros), "
                     "'s2d' (the stride-2 first conv as a 2x2 conv over 2x2 blocks, 36 -> 40 channels; others as 'pad'), "
                     "'plain', or 'auto' (plain on the CPU, s2d on GPUs)")


class ConfigError(ValueError):
    """A configuration value that cannot work. The message names the field and the fix."""


def _at_least(obj, minimum, *names):
    for name in names:
        value = getattr(obj, name)
        if value < minimum:
            raise ConfigError(f"{name} must be >= {minimum}, got {value}")


def _positive(obj, *names):
    for name in names:
        value = getattr(obj, name)
        if not value > 0:
            raise ConfigError(f"{name} must be > 0, got {value}")


def _choice(obj, name, choices):
    value = getattr(obj, name)
    if value not in choices:
        raise ConfigError(f"{name} must be one of {', '.join(map(repr, choices))}, got {value!r}")


def _literal_choices(obj):
    """Every field typed `Literal[...]` holds one of its values (the type is the one list of choices)."""
    hints = typing.get_type_hints(type(obj))
    for field in dataclasses.fields(obj):
        if typing.get_origin(hints[field.name]) is Literal:
            _choice(obj, field.name, typing.get_args(hints[field.name]))


def _unit_interval(obj, *names):
    for name in names:
        if not 0.0 < getattr(obj, name) <= 1.0:
            raise ConfigError(f"{name} must be in (0, 1], got {getattr(obj, name)}")


@dataclasses.dataclass(frozen=True)
class SACConfig:
    """SAC with a pixel encoder (SAC-AE's without the decoder): the base CIBC was shown on.
    Sources: CURL (Laskin et al. 2020) and SAC-AE (Yarats et al. 2019)."""

    # Feature extractor G_f (SAC-AE / CURL encoder).
    num_filters: int = _f(32, "conv channels of the encoder G_f (CURL)")
    num_conv_layers: int = _f(4, "CURL: 3x3 convs, strides 2,1,1,1, VALID")
    feature_dim: int = _f(50, "encoder output features (CURL)")
    # Actor / critic MLPs.
    hidden_dim: int = _f(1024, "actor/critic MLP width (CURL)")
    hidden_layers: int = _f(2, "actor/critic hidden layers (CURL)")
    log_std_min: float = _f(-10.0, "policy log-std lower bound (CURL)")
    log_std_max: float = _f(2.0, "policy log-std upper bound (CURL)")
    # Optimisation.
    critic_lr: float = _f(1e-3, "critic and encoder Adam step (CURL; 2e-4 for cheetah)")
    actor_lr: float = _f(1e-3, "actor Adam step (CURL; 2e-4 for cheetah)")
    alpha_lr: float = _f(1e-4, "temperature Adam step (CURL)")
    alpha_beta1: float = _f(0.5, "CURL's Adam beta1 for the temperature")
    init_temperature: float = _f(0.1, "initial SAC temperature alpha (CURL)")
    discount: float = _f(0.99, "discount gamma (CURL)")
    critic_tau: float = _f(0.01, "target Q soft-update rate (CURL)")
    encoder_tau: float = _f(0.05, "target encoder soft-update rate (CURL)")
    actor_update_every: int = _f(2, "updates between actor/temperature steps (CURL)")
    target_update_every: int = _f(2, "updates between target soft updates (CURL)")
    # Options.
    augment: Literal["none", "shift"] = _f("none", "image augmentation of replay batches: none or DrQ's random shift")
    shift_pad: int = _f(4, "random-shift padding in pixels (DrQ)")
    conv_impl: Literal["xla", "seedwise", "patches"] = _f("xla", "encoder convs: 'xla' (cuDNN on GPUs), 'seedwise' (the same convs, one plain conv per seed under --seed-loop vmap instead of a grouped conv) or 'patches' (patch extraction + matmul: vmapped seeds share one batched matmul)")
    compute_dtype: Literal["float32", "bfloat16"] = _f("float32", "dtype of convs and matmuls (params, losses and optimiser states stay float32)")
    conv_layout: ConvLayout = _f("auto", _CONV_LAYOUT_HELP)

    def __post_init__(self):
        _at_least(self, 1, "num_filters", "num_conv_layers", "feature_dim", "hidden_dim",
                  "actor_update_every", "target_update_every")
        _at_least(self, 0, "hidden_layers", "shift_pad")
        _positive(self, "critic_lr", "actor_lr", "alpha_lr", "init_temperature")
        _unit_interval(self, "discount", "critic_tau", "encoder_tau", "alpha_beta1")
        if not self.log_std_min < self.log_std_max:
            raise ConfigError(f"log_std_min {self.log_std_min} must be below log_std_max {self.log_std_max}")
        _literal_choices(self)

    def min_image_size(self) -> int:
        """The smallest image side the encoder accepts: a 3x3 stride-2 VALID conv leaves
        floor((h - 3) / 2) + 1, and each further 3x3 VALID conv takes 2 off; at least 1 must remain."""
        return 4 * (self.num_conv_layers - 1) + 3


@dataclasses.dataclass(frozen=True)
class DrQV2Config:
    """DrQ-v2 (Yarats et al. 2021), as facebookresearch/drqv2's `cfgs/config.yaml` sets it; per-task
    values (n-step, the std schedule's length) come from its `cfgs/task` (cibc_jax.defaults)."""

    num_filters: int = _f(32, "conv channels of DrQ-v2's encoder")
    feature_dim: int = _f(50, "the actor's and critic's trunk width")
    hidden_dim: int = _f(1024, "actor/critic MLP width")
    lr: float = _f(1e-4, "Adam step of the encoder, actor and critic")
    critic_tau: float = _f(0.01, "target critic soft-update rate (critic_target_tau)")
    std_start: float = _f(1.0, "the exploration std schedule linear(start, end, steps): start")
    std_end: float = _f(0.1, "the std schedule's end")
    std_steps: int = _f(500_000, "agent steps over which the std falls (easy tasks 100000, medium 500000)")
    std_clip: float = _f(0.3, "noise clip of the policy samples in the losses (stddev_clip)")
    n_step: int = _f(3, "n-step returns (1 for the walker tasks)")
    discount: float = _f(0.99, "discount gamma")
    shift_pad: int = _f(4, "random-shift padding in pixels")
    compute_dtype: Literal["float32", "bfloat16"] = _f("float32", "dtype of convs and matmuls (params, losses and optimiser states stay float32)")
    conv_layout: ConvLayout = _f("auto", _CONV_LAYOUT_HELP)

    def __post_init__(self):
        _at_least(self, 1, "num_filters", "feature_dim", "hidden_dim", "std_steps", "n_step")
        _at_least(self, 0, "shift_pad")
        _positive(self, "lr", "std_start", "std_end", "std_clip")
        _unit_interval(self, "critic_tau", "discount")
        _literal_choices(self)

    def min_image_size(self) -> int:
        return 4 * 3 + 3  # four 3x3 VALID convs, the first of stride 2


@dataclasses.dataclass(frozen=True)
class CURLConfig:
    """CURL (Laskin et al. 2020), as MishaLaskin/curl's train.py and the paper's hyperparameter table
    set it (per-task learning rate and batch size: cibc_jax.defaults)."""

    num_filters: int = _f(32, "conv channels of the encoder")
    num_conv_layers: int = _f(4, "3x3 convs, strides 2,1,1,1, VALID")
    feature_dim: int = _f(50, "encoder output features")
    hidden_dim: int = _f(1024, "actor/critic MLP width")
    log_std_min: float = _f(-10.0, "policy log-std lower bound")
    log_std_max: float = _f(2.0, "policy log-std upper bound")
    critic_lr: float = _f(1e-3, "critic Adam step (2e-4 for cheetah)")
    actor_lr: float = _f(1e-3, "actor Adam step (2e-4 for cheetah)")
    encoder_lr: float = _f(1e-3, "the contrastive step's Adam step of the encoder and W (2e-4 for cheetah)")
    alpha_lr: float = _f(1e-4, "temperature Adam step")
    critic_beta1: float = _f(0.9, "critic Adam beta1")
    actor_beta1: float = _f(0.9, "actor Adam beta1")
    alpha_beta1: float = _f(0.5, "temperature Adam beta1")
    init_temperature: float = _f(0.1, "initial SAC temperature alpha")
    discount: float = _f(0.99, "discount gamma")
    critic_tau: float = _f(0.01, "target Q soft-update rate")
    encoder_tau: float = _f(0.05, "target (momentum) encoder soft-update rate")
    actor_update_every: int = _f(2, "updates between actor/temperature steps")
    target_update_every: int = _f(2, "updates between target soft updates")
    curl_update_every: int = _f(1, "updates between contrastive steps (cpc_update_freq)")
    image_size: int = _f(84, "the random (training) and centre (acting) crop of the --size render")
    compute_dtype: Literal["float32", "bfloat16"] = _f("float32", "dtype of convs and matmuls (params, losses and optimiser states stay float32)")
    conv_layout: ConvLayout = _f("auto", _CONV_LAYOUT_HELP)

    def __post_init__(self):
        _at_least(self, 1, "num_filters", "num_conv_layers", "feature_dim", "hidden_dim", "actor_update_every",
                  "target_update_every", "curl_update_every")
        _positive(self, "critic_lr", "actor_lr", "encoder_lr", "alpha_lr", "init_temperature")
        _unit_interval(self, "discount", "critic_tau", "encoder_tau", "critic_beta1", "actor_beta1", "alpha_beta1")
        if not self.log_std_min < self.log_std_max:
            raise ConfigError(f"log_std_min {self.log_std_min} must be below log_std_max {self.log_std_max}")
        _at_least(self, 4 * (self.num_conv_layers - 1) + 3, "image_size")
        _literal_choices(self)

    def min_image_size(self) -> int:
        return self.image_size  # the render must hold the crop


@dataclasses.dataclass(frozen=True)
class CIBCConfig:
    """The CIBC wrapper over a base agent: the style and content transfer networks, their InfoNCE
    updates and the encoder's adversarial term. Sources: the CIBC paper, SagNet (Nam et al. 2021)
    for the style/content modules, CURL for the bilinear InfoNCE."""

    style: bool = _f(True, "the style transfer network G_fs (it mixes feature statistics between images, "
                           "SR) and its losses (off: the paper's Fig. 4 ablation)")
    content: bool = _f(True, "the content transfer network G_fc (it keeps an image's statistics and swaps "
                             "its content, CR) and its losses (off: the paper's Fig. 4 ablation)")
    transfer_channels: int = _f(32, "conv channels of G_fs / G_fc (our reading, docs/DESIGN.md)")
    transfer_layers: int = _f(3, "3x3 SAME conv layers of G_fs / G_fc")
    style_lr: float = _f(1e-3, "Adam step of the style transfer network G_fs, which climbs the style InfoNCE (the paper's lambda_s)")
    content_lr: float = _f(1e-3, "Adam step of the content transfer network G_fc, which descends the content InfoNCE (lambda_c)")
    transfer_every: int = _f(100, "updates between the transfer networks' steps (the paper's T_s; it found 100 works)")
    encoder_adv_every: int = _f(100, "updates between the encoder's adversarial steps (T_e; by default together "
                                     "with the transfer networks' steps)")
    adversary_lr: float = _f(1e-3, "lambda_f, the Adam step of the encoder's (and W_s's) adversarial step, "
                                   "its own optimiser (the base encoder's 1e-3)")
    adv_style_weight: float = _f(0.1, "weight of the style term in the encoder's adversarial loss: how hard the encoder learns to match an "
                                     "image with its re-styled copies (the paper's lambda_1; SagNet's 0.1)")
    adv_content_weight: float = _f(0.1, "weight of the content term in the encoder's adversarial loss: how hard it learns not to tell "
                                       "content-swapped images apart (lambda_2)")
    style_alpha: float | Literal["uniform"] = _f("uniform", "style randomisation's (SR) mixing weight alpha "
                                                            "between an image's own statistics and another's: 'uniform' draws U(0, 1) per sample (SagNet)")
    norm_eps: float = _f(1e-5, "epsilon inside the sqrt of the per-channel std that style and content randomisation (SR, CR) use")

    def __post_init__(self):
        _at_least(self, 1, "transfer_channels", "transfer_layers", "transfer_every", "encoder_adv_every")
        _at_least(self, 0, "adv_style_weight", "adv_content_weight")
        _positive(self, "style_lr", "content_lr", "adversary_lr", "norm_eps")
        if not (self.style or self.content):
            raise ConfigError("CIBC needs the style or the content branch (or both); for the base agent "
                              "alone use --no-cibc")
        if self.style_alpha != "uniform":
            try:
                ok = 0.0 < float(self.style_alpha) <= 1.0
            except (TypeError, ValueError):
                ok = False
            if not ok:
                raise ConfigError(f"style_alpha must be 'uniform' or in (0, 1], got {self.style_alpha!r}")


# The base agents by name: `--agent NAME`, and `"name"` in config.json's `agent` entry.
AGENT_CONFIGS: dict[str, type] = {"sac": SACConfig, "drqv2": DrQV2Config, "curl": CURLConfig}


def agent_name(config) -> str:
    """The registry name of a base agent's config (its class)."""
    for name, klass in AGENT_CONFIGS.items():
        if type(config) is klass:
            return name
    raise ConfigError(f"agent config of unknown type {type(config).__name__}; "
                      f"known: {', '.join(AGENT_CONFIGS)}")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """One training run. `python -m cibc_jax.train --help` lists every field as a flag."""

    task: str = _f("walker_walk", "a name in cibc_jax.envs.TASKS")
    frames: int = _f(500_000, "env frames (control steps) per seed")
    seeds: int = _f(1, "independent seeds trained in one program")
    num_envs: int = _f(1, "envs per seed")
    init_steps: int = _f(1000, "agent steps of uniform random actions (CURL)")
    batch_size: int = _f(512, "replay batch per update (CURL's final runs)")
    replay_capacity: int = _f(100_000, "transitions per seed (CURL); a run that stores fewer (frames / action repeat) holds only those")
    updates_per_step: float = _f(1.0, "updates per agent step (CURL: 1)")
    eval_every: int = _f(10_000, "frames between evaluations")
    eval_episodes: int = _f(10, "deterministic episodes per evaluation and seed")
    ckpt_every: int = _f(50_000, "frames between checkpoints")
    keep_checkpoints: int = _f(2, "the newest K checkpoints are kept (each holds the replay buffers)")
    chunk_seconds: float = _f(5.0, "wall time one compiled chunk aims at (how fast a stop is honoured)")
    height: int = _f(84, "image height")
    width: int = _f(84, "image width")
    frame_stack: int = _f(3, "frames stacked into one observation")
    action_repeat: int = _f(0, "agent step = this many control steps; 0: the task's default")
    seed: int = _f(0, "base PRNG seed")
    seed_loop: Literal["map", "vmap"] = _f("map", "how one device runs its seeds: 'map' (one after another) or 'vmap'")
    eval_colors: tuple[str, ...] = _f((), "DMC-GB colour sets ('easy', 'hard') whose evaluation episodes run beside "
                                          "the default ones, in the same program")
    train_colors: Literal["none", "easy", "hard"] = _f("none", "DMC-GB colour set each training episode draws its "
                                                       "setting from (domain randomisation); 'none': the default colours")
    probe_every: int = _f(0, "frames between style-bias probes of the encoder (cibc_jax.probe), each at an "
                             "evaluation point: 0 for none")
    probe_states: int = _f(512, "physics states per seed each probe measures")
    probe_settings: int = _f(32, "DMC-GB colour settings each probe renders its states in")
    probe_colors: Literal["easy", "hard"] = _f("hard", "the DMC-GB set the probe's settings come from")
    agent: SACConfig = dataclasses.field(default_factory=SACConfig)  # the base agent's config (any in AGENT_CONFIGS)
    cibc: CIBCConfig | None = dataclasses.field(default_factory=CIBCConfig)  # None: the base agent alone

    def __post_init__(self):
        from cibc_jax.envs.tasks import REGISTRY, TASKS  # light: no model is loaded

        if self.task not in REGISTRY:
            raise ConfigError(f"unknown task {self.task!r}; valid tasks: {', '.join(TASKS)}")
        _at_least(self, 1, "frames", "seeds", "num_envs", "batch_size", "replay_capacity", "eval_every",
                  "eval_episodes", "ckpt_every", "keep_checkpoints", "frame_stack")
        _at_least(self, 0, "init_steps", "action_repeat", "seed", "probe_every")
        _at_least(self, 4, "probe_states", "probe_settings")
        if self.probe_settings > 100:
            raise ConfigError(f"probe_settings must be <= 100 (DMC-GB's sets have 100 settings), got {self.probe_settings}")
        _positive(self, "updates_per_step", "chunk_seconds")
        agent_name(self.agent)
        smallest = self.agent.min_image_size()
        for name in ("height", "width"):
            if getattr(self, name) < smallest:
                need = (f"CURL's {smallest}x{smallest} crop needs it" if isinstance(self.agent, CURLConfig)
                        else "the encoder's 3x3 convs need it")
                raise ConfigError(f"{name} must be >= {smallest} ({need}), got {getattr(self, name)}")
        _literal_choices(self)
        from cibc_jax.envs.colors import NAMES as COLOR_SETS
        object.__setattr__(self, "eval_colors", tuple(self.eval_colors))   # config.json holds a list
        for name in self.eval_colors:
            if name not in COLOR_SETS:
                raise ConfigError(f"eval_colors: unknown colour set {name!r}; expected {' or '.join(COLOR_SETS)}")
        if len(set(self.eval_colors)) != len(self.eval_colors):
            raise ConfigError(f"eval_colors names a colour set twice: {list(self.eval_colors)}")
        agent_name(self.agent)
        if self.cibc is not None and not isinstance(self.cibc, CIBCConfig):
            raise ConfigError(f"cibc must be a CIBCConfig or None, got {type(self.cibc).__name__}")
        repeat = self.resolved_action_repeat
        from cibc_jax.envs.env import EPISODE_CONTROL_STEPS
        if EPISODE_CONTROL_STEPS % repeat:
            raise ConfigError(f"action_repeat {repeat} does not divide the {EPISODE_CONTROL_STEPS}-step episode; "
                              f"use one of {[d for d in range(1, 11) if EPISODE_CONTROL_STEPS % d == 0]}")
        if self.replay_capacity < self.batch_size:
            raise ConfigError(f"replay_capacity {self.replay_capacity} must be >= batch_size {self.batch_size}")
        if self.replay_capacity < self.num_envs:
            raise ConfigError(f"replay_capacity {self.replay_capacity} must be >= num_envs {self.num_envs}")

    @property
    def resolved_action_repeat(self) -> int:
        """The action repeat this run uses: the field, or the task's default where it is 0."""
        if self.action_repeat:
            return self.action_repeat
        from cibc_jax.envs.tasks import REGISTRY
        return REGISTRY[self.task]().action_repeat

    def env_kwargs(self, training: bool = True) -> dict:
        """`envs.make`'s keywords for this run's envs. The training program's (`training`) have, with
        `eval_colors` or `train_colors`, a palette of the default colours and each set (the training
        envs draw the default row, or each episode a setting of `train_colors`); otherwise
        (evaluation from a checkpoint) dm_control's own colours."""
        kwargs = dict(height=self.height, width=self.width, frame_stack=self.frame_stack,
                      action_repeat=self.resolved_action_repeat)
        if self.palette_sets and training:
            kwargs["colors"] = ("default", *self.palette_sets)
        return kwargs

    @property
    def palette_sets(self) -> tuple[str, ...]:
        """The DMC-GB sets the training program's palette holds beside the default colours: each
        `eval_colors` set, and `train_colors` where it is on."""
        extra = () if self.train_colors == "none" or self.train_colors in self.eval_colors else (self.train_colors,)
        return (*self.eval_colors, *extra)

    @property
    def agent_steps(self) -> int:
        """Agent steps (transitions) per seed the run takes: whole iterations of `num_envs` envs."""
        per_iteration = self.num_envs * self.resolved_action_repeat
        return math.ceil(self.frames / per_iteration) * self.num_envs

    @property
    def replay_size(self) -> int:
        """Transitions per seed the replay buffer holds: `replay_capacity`, or the run's own agent
        steps where those are fewer (a buffer larger than the run can fill is memory for nothing)."""
        return min(self.replay_capacity, self.agent_steps)

    @property
    def agent_name(self) -> str:
        return agent_name(self.agent)

    def to_dict(self) -> dict:
        """Plain JSON-able values: the base agent's config carries its registry name under `name`."""
        out = dataclasses.asdict(self)
        out["agent"] = {"name": self.agent_name, **out["agent"]}
        return out

    @classmethod
    def from_dict(cls, raw: dict) -> "TrainConfig":
        """The inverse of `to_dict`; unknown or missing fields are a `ConfigError` naming them.

        Also reads the config.json of runs written before agents and CIBC were separate parts
        (one `agent` entry holding SAC's and CIBC's fields, no `cibc` entry)."""
        raw = dict(raw)
        agent = dict(raw.pop("agent", {}))
        if "cibc" not in raw:  # the earlier layout
            cibc_fields = {f.name for f in dataclasses.fields(CIBCConfig)}
            old = {k: agent.pop(k) for k in list(agent) if k in cibc_fields}
            raw["cibc"] = None if not (old.get("style", True) or old.get("content", True)) else old
        cibc = raw.pop("cibc")
        name = agent.pop("name", "sac")
        if name not in AGENT_CONFIGS:
            raise ConfigError(f"unknown agent {name!r} in the config; known: {', '.join(AGENT_CONFIGS)}")
        checks = [(cls, raw, ""), (AGENT_CONFIGS[name], agent, "agent.")]
        if cibc is not None:
            checks.append((CIBCConfig, cibc, "cibc."))
        for klass, values, where in checks:
            known = {f.name for f in dataclasses.fields(klass)}
            unknown = sorted(set(values) - known)
            if unknown:
                raise ConfigError(f"unknown config field(s) {', '.join(where + u for u in unknown)}")
        return cls(**raw, agent=AGENT_CONFIGS[name](**agent), cibc=None if cibc is None else CIBCConfig(**cibc))


def differences(a, b, prefix: str = "") -> list[str]:
    """Fields where two configs (dataclasses or dicts) differ, as 'name: a != b' lines."""
    da = dataclasses.asdict(a) if dataclasses.is_dataclass(a) else dict(a)
    db = dataclasses.asdict(b) if dataclasses.is_dataclass(b) else dict(b)
    out = []
    for key in sorted(set(da) | set(db)):
        va, vb = da.get(key, "<missing>"), db.get(key, "<missing>")
        if isinstance(va, tuple):   # JSON keeps a tuple as a list
            va = list(va)
        if isinstance(vb, tuple):
            vb = list(vb)
        if isinstance(va, dict) and isinstance(vb, dict):
            out += differences(va, vb, prefix + key + ".")
        elif va != vb and not (isinstance(va, float) and isinstance(vb, float) and math.isclose(va, vb)):
            out.append(f"{prefix}{key}: {va!r} != {vb!r}")
    return out

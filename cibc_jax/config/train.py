"""One training run's config (`TrainConfig`), and the differences between two configs."""
from __future__ import annotations

import dataclasses
import math
from typing import Literal

from cibc_jax.config.agents import AGENT_CONFIGS, CIBCConfig, CURLConfig, SACConfig, agent_name
from cibc_jax.config.fields import ConfigError, _at_least, _f, _literal_choices, _positive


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

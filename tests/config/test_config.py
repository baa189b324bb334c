"""Config validation: every bad value is a ConfigError naming its field."""
import dataclasses
import json

import pytest

from cibc_jax.config import CIBCConfig, ConfigError, SACConfig, TrainConfig, differences


@pytest.mark.parametrize("kwargs, message", [
    (dict(task="walker_fly"), "unknown task 'walker_fly'"),
    (dict(frames=0), "frames must be >= 1"),
    (dict(num_envs=0), "num_envs must be >= 1"),
    (dict(eval_every=0), "eval_every must be >= 1"),
    (dict(ckpt_every=-5), "ckpt_every must be >= 1"),
    (dict(keep_checkpoints=0), "keep_checkpoints must be >= 1"),
    (dict(init_steps=-1), "init_steps must be >= 0"),
    (dict(updates_per_step=0), "updates_per_step must be > 0"),
    (dict(height=14), "height must be >= 15"),
    (dict(width=8), "width must be >= 15"),
    (dict(action_repeat=7), "does not divide the 1000-step episode"),
    (dict(replay_capacity=100, batch_size=512), "replay_capacity 100 must be >= batch_size 512"),
    (dict(seed_loop="pmap"), "seed_loop must be one of"),
    (dict(eval_colors=("medium",)), "eval_colors: unknown colour set 'medium'; expected easy or hard"),
])
def test_train_config_rejects(kwargs, message):
    with pytest.raises(ConfigError, match=message):
        TrainConfig(**kwargs)


@pytest.mark.parametrize("klass, kwargs, message", [
    (CIBCConfig, dict(transfer_every=0), "transfer_every must be >= 1"),
    (SACConfig, dict(critic_lr=0.0), "critic_lr must be > 0"),
    (SACConfig, dict(discount=1.5), r"discount must be in \(0, 1\]"),
    (SACConfig, dict(log_std_min=3.0), "log_std_min 3.0 must be below"),
    (SACConfig, dict(augment="crop"), "augment must be one of"),
    (CIBCConfig, dict(style_alpha=2.0), "style_alpha must be 'uniform' or in"),
    (CIBCConfig, dict(style=False, content=False), "for the base agent alone use --no-cibc"),
    (SACConfig, dict(num_conv_layers=0), "num_conv_layers must be >= 1"),
])
def test_agent_configs_reject(klass, kwargs, message):
    with pytest.raises(ConfigError, match=message):
        klass(**kwargs)


def test_min_image_size_follows_the_encoder():
    assert SACConfig().min_image_size() == 15  # 15 -> 7 -> 5 -> 3 -> 1
    TrainConfig(height=15, width=15)
    assert TrainConfig(agent=SACConfig(num_conv_layers=2), height=7, width=7).height == 7


def test_round_trip_and_differences():
    cfg = TrainConfig(task="cheetah_run", agent=SACConfig(critic_lr=2e-4))
    assert TrainConfig.from_dict(cfg.to_dict()) == cfg
    assert cfg.to_dict()["agent"]["name"] == "sac" and cfg.agent_name == "sac"
    base_only = dataclasses.replace(cfg, cibc=None)
    assert TrainConfig.from_dict(base_only.to_dict()) == base_only
    assert cfg.resolved_action_repeat == 4
    with pytest.raises(ConfigError, match="unknown config field.*agent.colour"):
        TrainConfig.from_dict({**cfg.to_dict(), "agent": {"colour": 1}})
    with pytest.raises(ConfigError, match="unknown agent 'ppo'"):
        TrainConfig.from_dict({**cfg.to_dict(), "agent": {"name": "ppo"}})
    assert differences(cfg, dataclasses.replace(cfg, seeds=3)) == ["seeds: 1 != 3"]
    assert differences(cfg, cfg) == []
    # A tuple field comes back from JSON as a list: the same config, no difference.
    shifted = dataclasses.replace(cfg, eval_colors=("hard",))
    written = json.loads(json.dumps(shifted.to_dict()))
    assert TrainConfig.from_dict(written) == shifted and differences(shifted.to_dict(), written) == []


def test_configs_written_before_the_agents_were_split_still_read():
    """Early runs wrote one `agent` entry with SAC's and CIBC's fields and no `cibc` entry."""
    old = {k: v for k, v in TrainConfig().to_dict().items() if k != "cibc"}
    old["agent"] = {**{k: v for k, v in old["agent"].items() if k != "name"},
                    **dataclasses.asdict(CIBCConfig(transfer_every=7))}
    assert TrainConfig.from_dict(old) == TrainConfig(cibc=CIBCConfig(transfer_every=7))
    old["agent"].update(style=False, content=False)  # the SAC-AE ablation of those days
    assert TrainConfig.from_dict(old).cibc is None

"""CIBC as an `Agent`: the protocol's methods over `AgentState`, and the transfer-image picture."""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from cibc_jax.agent import state as agent_state
from cibc_jax.agent import updates
from cibc_jax.agent.contrastive import content_randomize, style_randomize
from cibc_jax.agent.losses import to_unit
from cibc_jax.agent.protocol import REPLAY_BATCH_KEYS
from cibc_jax.config import AgentConfig


@dataclasses.dataclass(frozen=True)
class CIBC:
    """Contrastive Inductive Bias Controlling Networks on SAC (see docs/DESIGN.md)."""

    config: AgentConfig = AgentConfig()
    batch_keys: tuple[str, ...] = REPLAY_BATCH_KEYS

    def init(self, key, obs_shape, action_size) -> agent_state.AgentState:
        return agent_state.init(key, obs_shape, action_size, self.config)

    def act(self, state, obs, key, deterministic: bool = False):
        return updates.act(state, obs, key, deterministic)

    def update(self, state, batch, key):
        return updates.update(state, batch, key)

    @property
    def update_block(self) -> int:
        """`update_many` takes blocks of this many updates (the actor/target period)."""
        return updates.block_size(self.config)

    def update_many(self, state, batches, keys):
        return updates.update_many(state, batches, keys)

    def shared_axes(self, state):
        # Seeds update in lockstep; one unbatched counter keeps the schedule's conds real conds.
        return jax.tree.map(lambda _: 0, state).replace(step=None)

    def artefact_images(self, state, obs):
        return transfer_images(state, obs)


def _display(x: jax.Array) -> jax.Array:
    """Maps (B, H, W, C >= 3) -> uint8 RGB of each newest frame, min-max scaled per image."""
    x = x[..., -3:].astype(jnp.float32)
    lo = jnp.min(x, axis=(1, 2, 3), keepdims=True)
    hi = jnp.max(x, axis=(1, 2, 3), keepdims=True)
    return jnp.round((x - lo) / jnp.maximum(hi - lo, 1e-8) * 255).astype(jnp.uint8)


def transfer_images(state: agent_state.AgentState, obs: jax.Array) -> dict[str, jax.Array]:
    """What the transfer networks make of `obs` (B, H, W, C) uint8, each row restyled by another row.

    `style (SR)`: SR(G_fs(x_i), G_fs(x_{B-1-i})) at alpha = 0.5 (eqs. 2-6);
    `content (CR)`: CR(G_fc(x_i), G_fc(x_{B-1-i})) (eq. 10). Newest frame, display-scaled.
    """
    m, eps = state.modules, state.config.norm_eps
    images = to_unit(obs)
    out = {}
    if state.style is not None:
        y = m.transfer.apply({"params": state.style["net"]}, images)
        out["style (SR)"] = _display(style_randomize(y, y[::-1], 0.5, eps))
    if state.content is not None:
        y = m.transfer.apply({"params": state.content["net"]}, images)
        out["content (CR)"] = _display(content_randomize(y, y[::-1], eps))
    return out

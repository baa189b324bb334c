"""Flax modules: the encoder G_f, the transfer nets G_fs/G_fc, the actor and the critic."""
from cibc_jax.networks.actor_critic import Actor, Critic
from cibc_jax.networks.encoder import Encoder
from cibc_jax.networks.transfer import TransferNet

__all__ = ["Actor", "Critic", "Encoder", "TransferNet"]

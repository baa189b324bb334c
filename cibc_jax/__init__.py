"""cibc_jax: Contrastive Inductive Bias Controlling Networks for pixel RL, in JAX on MuJoCo MJX."""
__version__ = "0.1.0"

"""The base agents' configs (SAC, DrQ-v2, CURL) and CIBC's, frozen and validated."""
from __future__ import annotations

import dataclasses
from typing import Literal

from cibc_jax.config.fields import (_CONV_LAYOUT_HELP, ConfigError, ConvLayout, _at_least, _f,  # noqa: F401
                                    _literal_choices, _positive, _unit_interval)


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
    values (n-step, the std schedule's length) come from its `cfgs/task` (cibc_jax.config.defaults)."""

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
    set it (per-task learning rate and batch size: cibc_jax.config.defaults)."""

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

"""Frozen configuration dataclasses. Derived values are properties, never written back."""
from __future__ import annotations

import dataclasses
from typing import Literal


@dataclasses.dataclass(frozen=True)
class AgentConfig:
    """CIBC on SAC. Sources: CURL (Laskin et al. 2020), SAC-AE (Yarats et al. 2019),
    SagNet (Nam et al. 2021) for the style/content modules, and the CIBC paper."""

    # Feature extractor G_f (SAC-AE / CURL encoder).
    num_filters: int = 32              # CURL
    num_conv_layers: int = 4           # CURL: 3x3 convs, strides 2,1,1,1, VALID
    feature_dim: int = 50              # CURL
    # Actor / critic MLPs.
    hidden_dim: int = 1024             # CURL
    hidden_layers: int = 2             # CURL
    log_std_min: float = -10.0         # CURL
    log_std_max: float = 2.0           # CURL
    # Optimisation.
    critic_lr: float = 1e-3            # CURL (2e-4 for cheetah)
    actor_lr: float = 1e-3             # CURL
    alpha_lr: float = 1e-4             # CURL
    alpha_beta1: float = 0.5           # CURL's Adam beta1 for the temperature
    init_temperature: float = 0.1      # CURL
    discount: float = 0.99             # CURL
    critic_tau: float = 0.01           # CURL
    encoder_tau: float = 0.05          # CURL
    actor_update_every: int = 2        # CURL
    target_update_every: int = 2       # CURL
    # CIBC transfer networks (our reading: small SAME-padded conv nets, obs -> obs-shaped map).
    style: bool = True                 # ablation flag (paper Fig. 4)
    content: bool = True               # ablation flag (paper Fig. 4)
    transfer_channels: int = 32
    transfer_layers: int = 3
    style_lr: float = 1e-3             # lambda_s, gradient-ascent step size of G_fs
    content_lr: float = 1e-3           # lambda_c, gradient-descent step size of G_fc
    transfer_every: int = 100          # T_s (the paper found 100 works)
    encoder_adv_every: int = 100       # T_e (our default: with the transfer update)
    adv_style_weight: float = 0.1      # lambda_1 (SagNet's adversarial weight)
    adv_content_weight: float = 0.1    # lambda_2
    style_alpha: float | Literal["uniform"] = "uniform"  # SR mixing: SagNet samples U(0, 1) per sample
    norm_eps: float = 1e-5             # epsilon inside the sqrt of SR/CR's std (eqs. 2-6, 10)
    # Options.
    augment: Literal["none", "shift"] = "none"  # DrQ random shift
    shift_pad: int = 4                 # DrQ
    compute_dtype: Literal["float32", "bfloat16"] = "float32"  # convs/matmuls; params and losses fp32

    def __post_init__(self):
        for name in ("actor_update_every", "target_update_every", "transfer_every", "encoder_adv_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.augment not in ("none", "shift"):
            raise ValueError(f"augment must be 'none' or 'shift', got {self.augment!r}")
        if self.compute_dtype not in ("float32", "bfloat16"):
            raise ValueError(f"compute_dtype must be 'float32' or 'bfloat16', got {self.compute_dtype!r}")
        if self.style_alpha != "uniform" and not 0.0 < float(self.style_alpha) <= 1.0:
            raise ValueError(f"style_alpha must be 'uniform' or in (0, 1], got {self.style_alpha!r}")

    @property
    def transfer(self) -> bool:
        return self.style or self.content

"""`tolerance` against dm_control's, for every sigmoid, on random inputs."""
import numpy as np
import pytest
from dm_control.utils import rewards as dm_rewards

from cibc_jax.envs.rewards import SIGMOIDS, tolerance

BOUNDS = [(0.0, 0.0), (-1.0, 2.0), (1.2, float("inf")), (-float("inf"), 0.5)]


@pytest.mark.parametrize("sigmoid", SIGMOIDS)
@pytest.mark.parametrize("bounds", BOUNDS)
@pytest.mark.parametrize("margin", [0.0, 0.3, 2.0])
def test_tolerance_matches_dm_control(sigmoid, bounds, margin):
    rng = np.random.default_rng(hash((sigmoid, bounds, margin)) % 2**32)
    x = rng.normal(0, 3, size=257).astype(np.float32)
    value_at_margin = 0.0 if sigmoid in ("linear", "quadratic", "cosine") and margin == 2.0 else 0.2
    ours = np.asarray(tolerance(x, bounds=bounds, margin=margin, sigmoid=sigmoid,
                                value_at_margin=value_at_margin))
    ref = dm_rewards.tolerance(x.astype(np.float64), bounds=bounds, margin=margin, sigmoid=sigmoid,
                               value_at_margin=value_at_margin)
    np.testing.assert_allclose(ours, ref, atol=1e-6, rtol=1e-5)


def test_tolerance_hand_values():
    # gaussian with value_at_margin 0.1: exactly 0.1 at distance == margin, 1 inside.
    assert float(tolerance(3.0, bounds=(0, 1), margin=2.0)) == pytest.approx(0.1, rel=1e-6)
    assert float(tolerance(0.5, bounds=(0, 1), margin=2.0)) == 1.0
    # linear with value_at_margin 0: 1 - d at distance d (in margins).
    assert float(tolerance(11.5, bounds=(10, float("inf")), margin=10, sigmoid="linear",
                           value_at_margin=0)) == 1.0
    assert float(tolerance(5.0, bounds=(10, float("inf")), margin=10, sigmoid="linear",
                           value_at_margin=0)) == pytest.approx(0.5)


@pytest.mark.parametrize("kwargs, match", [
    (dict(bounds=(1.0, 0.0)), "lower bound"),
    (dict(margin=-1.0), "non-negative"),
    (dict(margin=1.0, sigmoid="nope"), "unknown sigmoid"),
    (dict(margin=1.0, sigmoid="gaussian", value_at_margin=0.0), "value_at_margin"),
])
def test_tolerance_rejects_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        tolerance(0.0, **kwargs)

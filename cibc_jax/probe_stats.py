"""The probe's statistics (`cibc_jax.probe`): style sensitivity and out-of-sample ridge R², numpy only.

Definitions and why these: docs/DESIGN.md, "The style-bias probe".
"""
from __future__ import annotations

import numpy as np

METRICS = ("style_sensitivity", "content_r2_default", "content_r2_shifted", "style_r2")
LAMBDAS = (1e-4, 1e-3, 1e-2, 1e-1, 1.0, 10.0)   # ridge penalties, times the mean kernel diagonal
STYLE_FOLDS = 4
STYLE_STATES = 32    # held-out states whose renders in every setting the style regression sees
SHIFT_SETTINGS = 8   # the settings the sensitivity and the shifted content R² render the held-out states in

def style_sensitivity(default: np.ndarray, shifted: np.ndarray, pairs: np.ndarray) -> float:
    """mean_{i,k} ||f(x_i^k) - f(x_i)||² / mean_i ||f(x_i) - f(x_pairs[i])||² for features `default`
    (N, D) and `shifted` (K, N, D); `pairs[i] != i` names another state."""
    style = np.mean(np.sum((shifted - default[None]) ** 2, axis=-1))
    content = np.mean(np.sum((default - default[pairs]) ** 2, axis=-1))
    return float(style / max(content, 1e-30))


def _standardise(train: np.ndarray, *others: np.ndarray):
    mean, std = train.mean(0), train.std(0)
    std = np.where(std > 1e-8 * max(1.0, float(np.abs(mean).max(initial=0.0))), std, np.inf)
    return [(a - mean) / std for a in (train, *others)], std


def r2(y: np.ndarray, predicted: np.ndarray, reference_mean: np.ndarray) -> float:
    """1 - SSE / SS around `reference_mean` (the training targets' mean), both summed over the
    targets (the variance-weighted R²: a target that barely varies where it is tested cannot
    dominate, as it would in a mean of per-target ratios)."""
    total = float(np.sum((y - reference_mean) ** 2))
    if total <= 1e-12:
        return float("nan")
    return float(1.0 - np.sum((y - predicted) ** 2) / total)


def _solves(gram: np.ndarray, y: np.ndarray, lambdas) -> list[np.ndarray]:
    """Dual ridge coefficients (gram + lam * mean diagonal * I)^-1 y for each penalty, by one eigh."""
    w, v = np.linalg.eigh(gram)
    scale = max(float(np.trace(gram)) / len(gram), 1e-12)
    vy = v.T @ y
    return [v @ (vy / (np.maximum(w, 0.0) + lam * scale)[:, None]) for lam in lambdas]


def ridge_r2(x_train: np.ndarray, y_train: np.ndarray, tests: list[tuple[np.ndarray, np.ndarray]],
             lambdas=LAMBDAS, folds: int = 3) -> list[float]:
    """Out-of-sample R² of ridge regression from `x_train` to `y_train` on each (x, y) of `tests`;
    features centred and targets standardised on the training set, the penalty chosen by `folds`-fold
    cross-validation inside it (in the dual form: the features may far outnumber the samples)."""
    # Features centred, not scaled: a feature nearly constant where the fit is made (a ReLU unit off
    # in its states) would otherwise be scaled up by 1 / its tiny std and blow up the predictions on
    # held-out states where it is on. Targets standardised, so that each counts alike.
    mean = x_train.mean(0)
    x_train, x_tests = x_train - mean, [x - mean for x, _ in tests]
    (y_train, *y_tests), _ = _standardise(y_train, *[y for _, y in tests])
    x_train, x_tests = np.nan_to_num(x_train), [np.nan_to_num(x) for x in x_tests]
    y_train, y_tests = np.nan_to_num(y_train), [np.nan_to_num(y) for y in y_tests]
    gram = x_train @ x_train.T
    order = np.arange(len(x_train))
    scores = np.zeros((folds, len(lambdas)))
    for f in range(folds):
        held = order % folds == f
        fit = gram[np.ix_(~held, ~held)]
        for j, alpha in enumerate(_solves(fit, y_train[~held], lambdas)):
            scores[f, j] = r2(y_train[held], gram[np.ix_(held, ~held)] @ alpha, y_train[~held].mean(0))
    best = int(np.nanargmax(np.nanmean(scores, axis=0)))
    (alpha,) = _solves(gram, y_train, [lambdas[best]])
    return [r2(y, (x @ x_train.T) @ alpha, np.zeros(y_train.shape[1])) for x, y in zip(x_tests, y_tests)]


def figures(default: np.ndarray, shifted: np.ndarray, styled: np.ndarray, physics: np.ndarray,
            colours: np.ndarray, held: np.ndarray, rng: np.random.Generator) -> dict:
    """The probe's four figures for one encoder, from its features of
    `default` (N, D): every state in default colours;
    `shifted` (K', M, D): the `held` states (a mask of N, M of them: the episodes the content
        regression does not fit on) in each of the first K' settings;
    `styled` (K, M', D): a few states in each of all K settings (the style regression's samples),
    with targets `physics` (N, P) and the K settings' `colours` (K, C)."""
    n, k = default.shape[0], shifted.shape[0]
    pairs = (np.arange(n) + rng.integers(1, n, n)) % n          # another state for each
    content_default, content_shifted = ridge_r2(
        default[~held], physics[~held],
        [(default[held], physics[held]), (shifted.reshape(-1, shifted.shape[-1]), np.tile(physics[held], (k, 1)))])
    fold = np.arange(styled.shape[0]) % STYLE_FOLDS
    y = np.repeat(colours[:, None], styled.shape[1], axis=1)     # (K, M', C)
    style = []
    for f in range(STYLE_FOLDS):
        train, test = fold != f, fold == f
        (score,) = ridge_r2(styled[train].reshape(-1, styled.shape[-1]), y[train].reshape(-1, y.shape[-1]),
                            [(styled[test].reshape(-1, styled.shape[-1]), y[test].reshape(-1, y.shape[-1]))])
        style.append(score)
    sensitivity = np.mean(np.sum((shifted - default[held][None]) ** 2, axis=-1)) / max(
        np.mean(np.sum((default - default[pairs]) ** 2, axis=-1)), 1e-30)
    return {"style_sensitivity": float(sensitivity), "content_r2_default": content_default,
            "content_r2_shifted": content_shifted, "style_r2": float(np.nanmean(style))}


def summary(per_seed: list[dict]) -> dict:
    """Each figure's mean, 95% half-width (Student t over seeds) and seed count."""
    from cibc_jax.artefacts import mean_and_ci
    out = {}
    for name in METRICS:
        values = np.asarray([[s[name] for s in per_seed]], float)
        mean, half = mean_and_ci(values)
        out[name] = {"mean": float(mean[0]), "ci95": float(half[0]), "n": int(np.isfinite(values).sum())}
    return out

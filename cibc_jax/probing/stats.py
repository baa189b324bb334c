"""The probe's statistics (`cibc_jax.probe`), numpy only: distances under a colour change and under a
change of state, out-of-sample ridge R² whose penalty is chosen without leaks, and intervals over
seeds and colour settings.

Definitions, why these, and what each figure can and cannot show: docs/DESIGN.md, "The style-bias probe".
"""
from __future__ import annotations

import numpy as np

LAMBDAS = tuple(10.0 ** k for k in range(-4, 5))   # ridge penalties 1e-4 .. 1e4, times the mean kernel diagonal
INNER_FOLDS = 4      # the penalty's cross-validation inside a fit, over whole groups (episodes, settings)
STYLE_FOLDS = 4      # the style regression's outer folds over the settings
STYLE_STATES = 32    # held-out states whose renders in every setting the style regression sees
SHIFT_SETTINGS = 8   # the settings the distances and the shifted content R² render the held-out states in
COLLAPSE = 1e-10     # a denominator below this share of the features' mean square is degenerate
BOOTSTRAP = 2000     # resamples of seeds and settings behind each interval


# ------------------------------------------------------------------------------------ targets

def clean_columns(y: np.ndarray) -> np.ndarray:
    """The mask of columns of `y` (N, P) to keep as regression targets: none that is constant over the
    states (a fixed body, a joint at its limit throughout) and none that repeats an earlier kept one."""
    keep, kept = np.zeros(y.shape[1], bool), []
    for j in range(y.shape[1]):
        column = y[:, j]
        scale = max(1.0, float(np.abs(column).max(initial=0.0)))
        if float(np.std(column)) <= 1e-9 * scale:
            continue
        if any(np.allclose(column, y[:, k], rtol=0.0, atol=1e-9 * scale) for k in kept):
            continue
        keep[j] = True
        kept.append(j)
    return keep


# ------------------------------------------------------------------------------------ ridge without leaks

def group_folds(groups: np.ndarray, folds: int) -> np.ndarray:
    """Each sample's fold: whole groups (an episode's states, a setting's renders) go to one fold, the
    sorted groups dealt to `folds` folds in turn (fewer where there are fewer groups)."""
    _, inverse = np.unique(np.asarray(groups), return_inverse=True)
    return inverse % max(2, min(folds, int(inverse.max(initial=0)) + 1))


def sse_ss(y: np.ndarray, predicted: np.ndarray, reference_mean: np.ndarray) -> tuple[float, float]:
    """(squared error, squares around `reference_mean`), summed over samples and targets."""
    return float(np.sum((y - predicted) ** 2)), float(np.sum((y - reference_mean) ** 2))


def r2_of(sse: float, ss: float) -> float:
    """1 - SSE / SS, pooled: the sums over every fold or setting first, then the ratio; NaN where the
    targets do not vary."""
    return float(1.0 - sse / ss) if ss > 1e-12 else float("nan")


def r2(y: np.ndarray, predicted: np.ndarray, reference_mean: np.ndarray) -> float:
    """The variance-weighted R² of one prediction against the training targets' mean."""
    return r2_of(*sse_ss(y, predicted, reference_mean))


def _solves(gram: np.ndarray, y: np.ndarray, lambdas) -> list[np.ndarray]:
    """Dual ridge coefficients (gram + lam * mean diagonal * I)^-1 y for each penalty, by one eigh."""
    w, v = np.linalg.eigh(gram)
    scale = max(float(np.trace(gram)) / len(gram), 1e-12)
    vy = v.T @ y
    return [v @ (vy / (np.maximum(w, 0.0) + lam * scale)[:, None]) for lam in lambdas]


class Ridge:
    """Ridge regression in the dual form (the features may far outnumber the samples): features
    centred and targets standardised on the training samples; the penalty chosen by `INNER_FOLDS`-fold
    cross-validation over whole `groups` (never a sample of one episode or setting in the fit and
    another in the validation), by the R² pooled over the folds. `lam` is the penalty chosen and
    `at_edge` says it is the grid's first or last (the grid may then be too narrow)."""

    def __init__(self, x: np.ndarray, y: np.ndarray, groups: np.ndarray, lambdas=LAMBDAS, folds: int = INNER_FOLDS):
        x, y = np.nan_to_num(np.asarray(x, float)), np.nan_to_num(np.asarray(y, float))
        self.x_mean, self.y_mean = x.mean(0), y.mean(0)
        std = y.std(0)
        self.y_std = np.where(std > 1e-8 * np.maximum(1.0, np.abs(self.y_mean)), std, np.inf)
        self.x = x - self.x_mean
        ys = (y - self.y_mean) / self.y_std
        gram = self.x @ self.x.T
        fold = group_folds(groups, folds)
        sse, ss = np.zeros(len(lambdas)), 0.0
        for f in np.unique(fold):
            held = fold == f
            fit = gram[np.ix_(~held, ~held)]
            ss += sse_ss(ys[held], 0.0, ys[~held].mean(0))[1]
            for j, alpha in enumerate(_solves(fit, ys[~held], lambdas)):
                sse[j] += sse_ss(ys[held], gram[np.ix_(held, ~held)] @ alpha, 0.0)[0]
        self.cv_r2 = [r2_of(e, ss) for e in sse]
        best = int(np.nanargmax(self.cv_r2)) if np.isfinite(self.cv_r2).any() else 0
        self.lam, self.at_edge = float(lambdas[best]), best in (0, len(lambdas) - 1)
        (self.alpha,) = _solves(gram, ys, [lambdas[best]])

    def standardised(self, y: np.ndarray) -> np.ndarray:
        return np.nan_to_num((np.asarray(y, float) - self.y_mean) / self.y_std)

    def predict(self, x: np.ndarray) -> np.ndarray:
        """Predicted standardised targets of features `x`."""
        return (np.nan_to_num(np.asarray(x, float)) - self.x_mean) @ self.x.T @ self.alpha

    def errors(self, x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
        """(SSE, SS) of the prediction on (x, y), SS around the training targets' mean (zero, standardised)."""
        return sse_ss(self.standardised(y), self.predict(x), 0.0)

    def choice(self) -> dict:
        return {"lambda": self.lam, "at_edge": bool(self.at_edge)}


def ridge_r2(x_train, y_train, tests, groups=None, lambdas=LAMBDAS, folds: int = INNER_FOLDS) -> list[float]:
    """Out-of-sample R² of `Ridge` (folds over `groups`; each sample its own group where None) on each
    (x, y) of `tests`."""
    groups = np.arange(len(x_train)) if groups is None else groups
    fit = Ridge(x_train, y_train, groups, lambdas, folds)
    return [r2_of(*fit.errors(x, y)) for x, y in tests]


# ------------------------------------------------------------------------------------ one encoder, one layer

def distances(default: np.ndarray, shifted: np.ndarray, held: np.ndarray, pairs: np.ndarray) -> dict:
    """How far a colour change and a change of state move features. `default` (N, D): every state in
    default colours; `shifted` (K', M, D): the `held` states (a mask of N) in each of K' settings;
    `pairs[i] != i` names another state. Per setting k: the mean squared and the mean Euclidean
    distance between a held state and itself in setting k (`style_sq`, `style_d`); over the states:
    the same between a state and another (`content_sq`, `content_d`); and the features' mean square."""
    own = default[held][None]
    style = np.sqrt(np.sum((shifted - own) ** 2, axis=-1))          # (K', M)
    content = np.sqrt(np.sum((default - default[pairs]) ** 2, axis=-1))
    return {"style_sq": np.mean(style ** 2, axis=1).tolist(), "style_d": np.mean(style, axis=1).tolist(),
            "content_sq": float(np.mean(content ** 2)), "content_d": float(np.mean(content)),
            "scale_sq": float(np.mean(np.sum(default ** 2, axis=-1)))}


def degenerate(record: dict) -> str | None:
    """Why a layer's ratios are undefined (NaN), or None: every feature zero, or states that differ
    mapping to one point (a collapse of the representation)."""
    if record["scale_sq"] <= 0.0:
        return "dead: every feature is zero on every state"
    if record["content_sq"] <= COLLAPSE * record["scale_sq"]:
        return "collapse: different states give the same features"
    return None


def content_errors(default, shifted, held, targets, episodes) -> dict:
    """The content regression of one layer: ridge from default-colour features to the standardised
    targets, fitted on the states of the episodes not held out (folds by episode); (SSE, SS) on the
    held-out states in default colours and in each of the K' settings."""
    fit = Ridge(default[~held], targets[~held], episodes[~held])
    shifted_errors = [fit.errors(s, targets[held]) for s in shifted]
    sse, ss = fit.errors(default[held], targets[held])
    return {"sse_default": sse, "ss_default": ss, "sse_shifted": [e for e, _ in shifted_errors],
            "ss_shifted": [s for _, s in shifted_errors], **fit.choice()}


def style_errors(styled: np.ndarray, colours: np.ndarray) -> dict:
    """The style regression of one layer: ridge from the features of a few states in each of K
    settings (`styled` (K, M', D)) to the setting's colours (K, C), `STYLE_FOLDS` outer folds over the
    settings (each predicted by a fit that saw none of its renders; inner folds by setting too);
    (SSE, SS) per setting, as each was predicted."""
    k, m = styled.shape[:2]
    setting = np.repeat(np.arange(k), m)
    x, y = styled.reshape(k * m, -1), np.repeat(colours, m, axis=0)
    outer = group_folds(setting, STYLE_FOLDS)
    sse, ss, choices = np.zeros(k), np.zeros(k), []
    for f in np.unique(outer):
        test = outer == f
        fit = Ridge(x[~test], y[~test], setting[~test])
        choices.append(fit.choice())
        for s in np.unique(setting[test]):
            rows = test & (setting == s)
            sse[s], ss[s] = fit.errors(x[rows], y[rows])
    return {"sse": sse.tolist(), "ss": ss.tolist(), "lambdas": [c["lambda"] for c in choices],
            "at_edge": any(c["at_edge"] for c in choices)}


# ------------------------------------------------------------------------------------ figures

FIGURES = ("style_sensitivity", "denoising_factor", "content_r2_default", "content_r2_shifted", "style_r2")
METRICS = FIGURES   # the names a training run's probe rows carry (of the representation layer)


def figures_of(record: dict, shift_settings=None, style_settings=None) -> dict:
    """A layer's figures from its record, over the given settings (indices, repeats allowed: a
    bootstrap draw; default all):
    - style_sensitivity: mean style_sq / content_sq (0: a colour change does not move the features);
    - denoising_factor: (d- - d+) / (d- + d+), d+ = mean style_d, d- = content_d (Luo et al., RLC 2025,
      "Understanding Behavioral Metric Learning": 1 when a colour change moves nothing, 0 when it
      moves the features as far as a new state does, negative beyond);
    - content_r2_default / content_r2_shifted / style_r2: the pooled out-of-sample R².
    NaN where the record is degenerate (and for R² where the layer has no regression)."""
    shift = np.arange(len(record["style_sq"])) if shift_settings is None else np.asarray(shift_settings)
    bad = degenerate(record)
    out = {name: float("nan") for name in FIGURES}
    if bad is None:
        plus = float(np.mean(np.asarray(record["style_d"])[shift]))
        out["style_sensitivity"] = float(np.mean(np.asarray(record["style_sq"])[shift]) / record["content_sq"])
        out["denoising_factor"] = (record["content_d"] - plus) / (record["content_d"] + plus)
    content = record.get("content")
    if content:
        out["content_r2_default"] = r2_of(content["sse_default"], content["ss_default"])
        out["content_r2_shifted"] = r2_of(float(np.sum(np.asarray(content["sse_shifted"])[shift])),
                                          float(np.sum(np.asarray(content["ss_shifted"])[shift])))
    style = record.get("style")
    if style:
        pick = np.arange(len(style["sse"])) if style_settings is None else np.asarray(style_settings)
        out["style_r2"] = r2_of(float(np.sum(np.asarray(style["sse"])[pick])), float(np.sum(np.asarray(style["ss"])[pick])))
    return out


def _draws(rng: np.random.Generator, n: int, draws: int) -> np.ndarray:
    return rng.integers(0, n, (draws, n))


def interval(records_by_seed: list[dict], layer: str, rng: np.random.Generator, minus: list[dict] | None = None,
             paired: bool = False, draws: int = BOOTSTRAP) -> dict:
    """Each figure's mean over seeds and its 95% bootstrap interval, resampling the seeds and the
    colour settings together. With `minus` (another encoder's records on the same states): the
    difference of the means, the seeds of each side drawn apart (`paired`: the same seed indices,
    e.g. a run's trained encoders against their own initial ones)."""
    def mean_of(records, seeds_idx, shift, style):
        values = [figures_of(records[i][layer], shift, style) for i in seeds_idx]
        return {f: float(np.nanmean([v[f] for v in values])) if any(np.isfinite(v[f]) for v in values)
                else float("nan") for f in FIGURES}
    first = records_by_seed[0][layer]
    k_shift, k_style = len(first["style_sq"]), len(first["style"]["sse"]) if first.get("style") else 1
    n = len(records_by_seed)
    point = mean_of(records_by_seed, range(n), None, None)
    if minus is not None:
        other = mean_of(minus, range(len(minus)), None, None)
        point = {f: point[f] - other[f] for f in FIGURES}
    samples = {f: [] for f in FIGURES}
    with np.errstate(invalid="ignore"):
        for _ in range(draws):
            shift, style = rng.integers(0, k_shift, k_shift), rng.integers(0, k_style, k_style)
            seeds_a = rng.integers(0, n, n)
            value = mean_of(records_by_seed, seeds_a, shift, style)
            if minus is not None:
                seeds_b = seeds_a if paired else rng.integers(0, len(minus), len(minus))
                taken = mean_of(minus, seeds_b, shift, style)
                value = {f: value[f] - taken[f] for f in FIGURES}
            for f in FIGURES:
                samples[f].append(value[f])
    out = {}
    for f in FIGURES:
        s = np.asarray(samples[f], float)
        s = s[np.isfinite(s)]
        lo, hi = (np.percentile(s, [2.5, 97.5]).tolist() if len(s) else (float("nan"), float("nan")))
        out[f] = {"mean": point[f], "lo": lo, "hi": hi, "n": n if minus is None else [n, len(minus)]}
    return out

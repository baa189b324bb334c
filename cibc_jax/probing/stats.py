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
SETTING_DRAWS = 500  # resamples of the colour settings behind each interval's settings variance


# ------------------------------------------------------------------------------------ targets

def clean_columns(y: np.ndarray, tolerance: float = 1e-5) -> np.ndarray:
    """The mask of columns of `y` (N, P) to keep as regression targets: none that is constant over the
    states (a fixed body, a joint at its limit throughout) and none that is an affine function of an
    earlier kept one (|correlation| within `tolerance` of 1: pendulum's pole x is its sin), so that
    no degree of freedom counts twice once the targets are standardised."""
    keep, kept = np.zeros(y.shape[1], bool), []
    for j in range(y.shape[1]):
        column = np.asarray(y[:, j], float)
        scale = max(1.0, float(np.abs(column).max(initial=0.0)))
        std = float(np.std(column))
        if not np.isfinite(std) or std <= 1e-7 * scale:
            continue
        z = (column - column.mean()) / std
        if any(abs(float(np.mean(z * k))) >= 1.0 - tolerance for k in kept):
            continue
        keep[j] = True
        kept.append(z)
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


def _scale(y: np.ndarray) -> np.ndarray:
    """Each target's standard deviation, infinite (the target ignored) where it does not vary."""
    mean, std = y.mean(0), y.std(0)
    return np.where(std > 1e-8 * np.maximum(1.0, np.abs(mean)), std, np.inf)


def _centred(raw: np.ndarray, fit: np.ndarray, held: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """From the uncentred Gram matrix, the Gram matrices of features centred on the `fit` samples'
    mean: fit x fit, and held x fit (no statistic of the held-out samples enters the fit)."""
    k_ff, k_hf = raw[np.ix_(fit, fit)], raw[np.ix_(held, fit)]
    col = k_ff.mean(0)          # <x_j, m> for the fit samples j
    total = col.mean()          # <m, m>
    k_ff = k_ff - col[None] - col[:, None] + total
    k_hf = k_hf - k_hf.mean(1, keepdims=True) - col[None] + total
    return k_ff, k_hf


class Ridge:
    """Ridge regression in the dual form (the features may far outnumber the samples): features
    centred and targets standardised on the training samples; the penalty chosen by `INNER_FOLDS`-fold
    cross-validation over whole `groups` (never a sample of one episode or setting in the fit and
    another in the validation; each fold's features centred and targets standardised on its own
    fitting samples), by the R² pooled over the folds. `lam` is the penalty chosen and
    `at_edge` says it is the grid's first or last (the grid may then be too narrow)."""

    def __init__(self, x: np.ndarray, y: np.ndarray, groups: np.ndarray, lambdas=LAMBDAS, folds: int = INNER_FOLDS):
        x, y = np.nan_to_num(np.asarray(x, float)), np.nan_to_num(np.asarray(y, float))
        if len(np.unique(np.asarray(groups))) < 2:
            raise ValueError("a ridge fit needs at least 2 groups (episodes or settings) to choose its penalty")
        self.x_mean, self.y_mean, self.y_std = x.mean(0), y.mean(0), _scale(y)
        self.x = x - self.x_mean
        raw = x @ x.T   # uncentred: each inner fold centres on its own fitting samples
        fold = group_folds(groups, folds)
        sse, ss = np.zeros(len(lambdas)), 0.0
        for f in np.unique(fold):
            held, fit = fold == f, fold != f
            gram_fit, gram_cross = _centred(raw, fit, held)
            mean, scale = y[fit].mean(0), _scale(y[fit])
            y_fit, y_held = (y[fit] - mean) / scale, np.nan_to_num((y[held] - mean) / scale)
            ss += float(np.sum(y_held ** 2))
            for j, alpha in enumerate(_solves(gram_fit, y_fit, lambdas)):
                sse[j] += float(np.sum((y_held - gram_cross @ alpha) ** 2))
        self.cv_r2 = [r2_of(e, ss) for e in sse]
        best = int(np.nanargmax(self.cv_r2)) if np.isfinite(self.cv_r2).any() else 0
        self.lam, self.at_edge = float(lambdas[best]), best in (0, len(lambdas) - 1)
        (self.alpha,) = _solves(self.x @ self.x.T, np.nan_to_num((y - self.y_mean) / self.y_std), [lambdas[best]])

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
    values = [record["scale_sq"], record["content_sq"], *record["style_sq"]]
    if not np.all(np.isfinite(values)):
        return "non-finite: the layer gives NaN or inf"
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


def _seed_values(records_by_seed: list[dict], layer: str, shift=None, style=None) -> np.ndarray:
    """(seeds, figures) of each seed's figures over the given settings (NaN where undefined)."""
    return np.asarray([[figures_of(r[layer], shift, style)[f] for f in FIGURES] for r in records_by_seed], float)


def _mean_var(x: np.ndarray) -> tuple[float, float, int]:
    """(mean, variance with ddof 1, count) of the finite values of x (NaN where too few)."""
    x = x[np.isfinite(x)]
    mean = float(x.mean()) if len(x) else float("nan")
    return mean, float(x.var(ddof=1)) if len(x) > 1 else float("nan"), len(x)


def _estimate(a: np.ndarray, b: np.ndarray | None, paired: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray, list]:
    """Per figure: (point, the seeds' variance of it, its degrees of freedom, seeds used), from
    per-seed values `a` (and `b`): a mean over seeds, a difference of two runs' means (Welch), or the
    mean of per-seed differences (paired: a seed counts only where both sides are finite)."""
    point, var, df, used = [], [], [], []
    for j in range(a.shape[1]):
        if b is None or paired:
            m, v, n = _mean_var(a[:, j] if b is None else a[:, j] - b[:, j])
            point.append(m)
            var.append(v / n if n > 1 else float("nan"))
            df.append(n - 1.0)
            used.append(n)
            continue
        (ma, va, na), (mb, vb, nb) = _mean_var(a[:, j]), _mean_var(b[:, j])
        sa, sb = (va / na if na > 1 else float("nan")), (vb / nb if nb > 1 else float("nan"))
        welch = (sa + sb) ** 2 / (sa ** 2 / (na - 1) + sb ** 2 / (nb - 1)) if na > 1 and nb > 1 and sa + sb > 0 \
            else min(na, nb) - 1.0
        point.append(ma - mb)
        var.append(sa + sb)
        df.append(welch)
        used.append([na, nb])
    return np.asarray(point), np.asarray(var), np.asarray(df, float), used


def interval(records_by_seed: list[dict], layer: str, rng: np.random.Generator, minus: list[dict] | None = None,
             paired: bool = False, draws: int = SETTING_DRAWS) -> dict:
    """Each figure's mean over seeds and its 95% interval: Student t over the seeds (the seeds are the
    replication; a bootstrap of 3 seeds would be far too narrow), its variance widened by the colour
    settings' own (the point's variance over `draws` resamples of the settings at fixed seeds). With
    `minus` (another set of encoders on the same states): the difference of the runs' means, Welch's
    degrees of freedom; `paired`: the mean of per-seed differences (e.g. a run's trained encoders
    against their own initial ones), a seed used only where both sides are defined. `n`: the seeds used."""
    from scipy import stats as st
    first = records_by_seed[0][layer]
    k_shift, k_style = len(first["style_sq"]), len(first["style"]["sse"]) if first.get("style") else 1
    b_all = None if minus is None else _seed_values(minus, layer)
    point, var, df, n = _estimate(_seed_values(records_by_seed, layer), b_all, paired)
    resampled = []
    for _ in range(draws):
        shift, style = rng.integers(0, k_shift, k_shift), rng.integers(0, k_style, k_style)
        b = None if minus is None else _seed_values(minus, layer, shift, style)
        resampled.append(_estimate(_seed_values(records_by_seed, layer, shift, style), b, paired)[0])
    resampled = np.asarray(resampled, float).reshape(len(resampled), len(FIGURES))
    out = {}
    for j, f in enumerate(FIGURES):
        settings_var = _mean_var(resampled[:, j])[1] if draws > 1 else 0.0
        settings_var = settings_var if np.isfinite(settings_var) else 0.0
        seeds_var = var[j] if np.isfinite(var[j]) else 0.0   # one seed: the settings alone (said by n)
        half = float(st.t.ppf(0.975, max(df[j], 1.0)) * np.sqrt(seeds_var + settings_var)) \
            if np.isfinite(point[j]) else float("nan")
        out[f] = {"mean": float(point[j]), "lo": float(point[j]) - half, "hi": float(point[j]) + half, "n": n[j],
                  "seeds_sd": float(np.sqrt(seeds_var)), "settings_sd": float(np.sqrt(settings_var))}
    return out

"""The probe's measurement: every layer of each encoder (`Agent.probe_layers`, and the raw pixels)
on one pooled set of states, the layers' records (probe_stats), and the runs' summaries with
intervals over seeds and settings, trained against initial and run against run.

A record holds what the figures are made of, per layer: the distances under each colour setting
and under a change of state (numerators and denominators apart), and at `REGRESSED` layers the
regressions' squared errors per setting and the penalties they chose (`probe_stats`).
"""
from __future__ import annotations

import numpy as np

from cibc_jax.probing import states
from cibc_jax.probing import stats as ps

LAYERS = ("pixels", "conv", "representation", "action", "q")
REGRESSED = ("conv", "representation")   # the layers whose content and style regressions are fitted
FEATURE_CHUNK = 256                      # observations per feature call (one program for every count)


class Layers:
    """The compiled `probe_layers` of an agent: each layer's features of uint8 observations, in
    chunks of FEATURE_CHUNK (the last padded), float64 (..., D) per layer."""

    def __init__(self, agent):
        import jax
        self._layers = jax.jit(agent.probe_layers)

    def __call__(self, state, obs: np.ndarray) -> dict:
        flat = obs.reshape((-1,) + obs.shape[-3:])
        n, pad = len(flat), -len(flat) % FEATURE_CHUNK
        if pad:
            flat = np.concatenate([flat, np.zeros((pad,) + flat.shape[1:], flat.dtype)])
        parts = [self._layers(state, flat[i:i + FEATURE_CHUNK]) for i in range(0, len(flat), FEATURE_CHUNK)]
        out = {name: np.concatenate([np.asarray(p[name], np.float32).reshape(len(p[name]), -1) for p in parts])[:n]
               for name in parts[0]}
        return {name: v.reshape(obs.shape[:-3] + (-1,)).astype(np.float64) for name, v in out.items()}


def layers_for(agent) -> Layers:
    from cibc_jax.program import programs
    return programs.cached("probe_layers", (agent,), lambda: Layers(agent))


def pixel_record(observations, held: np.ndarray, pairs: np.ndarray, chunk: int = 256) -> dict:
    """The raw pixels' distances (/255, the reference scale), the same for every encoder, in chunks
    (a float copy of every render at once would not fit at 84 px)."""
    default, shifted, _ = observations
    flat = lambda a: a.reshape(a.shape[:-3] + (-1,)).astype(np.float32) / 255.0  # noqa: E731
    own = default[held]

    def norms(a, b):
        return np.concatenate([np.sqrt(np.sum((flat(a[i:i + chunk]) - flat(b[i:i + chunk])) ** 2, axis=-1))
                               for i in range(0, len(a), chunk)])
    style = np.stack([norms(s, own) for s in shifted])
    content = norms(default, default[pairs])
    scale = float(np.mean(np.concatenate([np.sum(flat(default[i:i + chunk]) ** 2, axis=-1)
                                          for i in range(0, len(default), chunk)])))
    record = {"style_sq": np.mean(style ** 2, axis=1).tolist(), "style_d": np.mean(style, axis=1).tolist(),
              "content_sq": float(np.mean(content ** 2)), "content_d": float(np.mean(content)), "scale_sq": scale,
              "dimension": int(np.prod(default.shape[-3:]))}
    record["reason"] = ps.degenerate(record)
    return record


def encoder_record(layers, state, observations, pooled: dict, colours: np.ndarray, pairs: np.ndarray,
                   pixels: dict | None = None) -> dict:
    """Every layer's record for one encoder (`state`: one seed's agent state) on the pooled states'
    `observations` (default, shifted, styled); `pixels` (`pixel_record`) joins them as the reference."""
    default, shifted, styled = (layers(state, o) for o in observations)
    held = pooled["held"]
    out = {} if pixels is None else {"pixels": pixels}
    for name in LAYERS:
        if name not in default:
            continue
        record = ps.distances(default[name], shifted[name], held, pairs)
        record["dimension"] = int(default[name].shape[-1])
        record["reason"] = ps.degenerate(record)
        finite = all(np.isfinite(a).all() for a in (default[name], shifted[name], styled[name]))
        if name in REGRESSED and finite:
            record["content"] = ps.content_errors(default[name], shifted[name], held, pooled["targets"],
                                                  pooled["episode"])
            record["style"] = ps.style_errors(styled[name], colours)
        out[name] = record
    return out


def content_pairs(n: int, seed: int) -> np.ndarray:
    """Another state for each of n states (the change of state the distances compare with)."""
    rng = np.random.default_rng([seed, 5])
    return (np.arange(n) + rng.integers(1, n, n)) % n


def summarise(records: dict, rng: np.random.Generator) -> dict:
    """The run's summary: for its trained and its initial encoders, and their difference paired by
    seed, each layer's figures with their interval (`probe_stats.interval`)."""
    trained, initial = records["trained"], records.get("initial")
    out = {"trained": {}, "initial": {}, "trained_minus_initial": {}}
    for layer in trained[0]:
        out["trained"][layer] = ps.interval(trained, layer, rng)
        if initial:
            out["initial"][layer] = ps.interval(initial, layer, rng)
            out["trained_minus_initial"][layer] = ps.interval(trained, layer, rng, minus=initial, paired=True)
    return out


def paired(records_a: list[dict], records_b: list[dict], rng: np.random.Generator) -> dict:
    """Run A's trained encoders against run B's on the same states: per layer, the difference of the
    figures' means and its interval (seeds of each run drawn apart, settings together)."""
    return {layer: ps.interval(records_a, layer, rng, minus=records_b) for layer in records_a[0] if layer in records_b[0]}


def per_seed_figures(records: list[dict]) -> list[dict]:
    """Each seed's figures per layer (all settings), with its numerator, denominator and reason."""
    out = []
    for record in records:
        seed = {}
        for layer, r in record.items():
            seed[layer] = {**ps.figures_of(r), "style_sq": float(np.mean(r["style_sq"])), "content_sq": r["content_sq"],
                           "style_d": float(np.mean(r["style_d"])), "content_d": r["content_d"], "reason": r["reason"]}
            if r.get("content"):
                seed[layer]["content_lambda"] = r["content"]["lambda"]
                seed[layer]["content_lambda_at_edge"] = r["content"]["at_edge"]
                seed[layer]["style_lambdas"] = r["style"]["lambdas"]
                seed[layer]["style_lambda_at_edge"] = r["style"]["at_edge"]
        out.append(seed)
    return out


def _unstack(agent, states, s: int):
    """Seed s's agent state of `states` stacked by seed (shared leaves, e.g. a step counter, as they are)."""
    from cibc_jax.program import seeds
    return seeds.seed_at(states, agent.shared_axes(states), s)


def measure(sources: list[dict], settings: states.ProbeSettings) -> tuple[dict, list[dict]]:
    """Every source's encoders on one pooled set of states. A source is {"cfg", "agent", "agents"
    (trained, stacked by seed), optionally "initial" (its frame-0 agents)}; returns (the pooled states'
    description, per source {"trained": [record per seed], "initial": [...]})."""
    from cibc_jax.program import loop
    parts = []
    for i, source in enumerate(sources):
        prober = states.prober_for(source["cfg"], source["agent"], settings)
        parts += prober.states(loop.policies(source["agent"], source["agents"], source["cfg"].seeds), source=i)
    pooled = states.pool(parts, settings.seed)
    fitted = np.unique(pooled["episode"][~pooled["held"]])
    if len(fitted) < 2:
        from cibc_jax.config import ConfigError
        raise ConfigError(f"the probe fits its content regression on the episodes it does not hold out and needs "
                          f"at least 2 of them, here {len(fitted)}: raise --episodes (a quarter of each seed's are held out)")
    prober = states.prober_for(sources[0]["cfg"], sources[0]["agent"], settings)
    observations = prober.observations(pooled)
    pairs = content_pairs(len(pooled["held"]), settings.seed)
    pixels = pixel_record(observations, pooled["held"], pairs)
    out = []
    for source in sources:
        layers = layers_for(source["agent"])
        records = {}
        for kind, stacked in (("trained", source["agents"]), ("initial", source.get("initial"))):
            if stacked is not None:
                records[kind] = [encoder_record(layers, _unstack(source["agent"], stacked, s), observations, pooled,
                                                prober.colours,
                                                pairs, pixels) for s in range(source["cfg"].seeds)]
        out.append(records)
    described = {"states": int(len(pooled["held"])), "held_out": int(pooled["held"].sum()),
                 "target_columns": pooled["target_columns"], "episodes": int(len(np.unique(pooled["episode"])))}
    return described, out

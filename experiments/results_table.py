"""Build docs/RESULTS.md from the committed run records under results/, and one overlay plot per task.

    python experiments/results_table.py [--results results] [--out docs/RESULTS.md] [--plots docs/results]

A record is any directory below `results/` with a run's config.json and metrics.jsonl (plus its
curve.png and run_summary.json). Records of the same task, variant and setting pool their seeds.
For each (task, frames, variant) the table gives the mean return and a Student-t 95% interval
over seeds of the evaluation at exactly those frames, and the number of seeds, next to the
published numbers. Records under `results/cpu/` are CPU-scale checks that the loop learns at
all; they get their own section and are no claim about the paper.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys

import numpy as np

# CURL's Table 1 (Laskin, Srinivas and Abbeel 2020, "CURL: Contrastive Unsupervised
# Representations for Reinforcement Learning", arXiv:2004.04136, ICML 2020): mean ± standard
# deviation over 10 seeds at 500k and 100k environment steps (= frames here), for CURL and
# SAC+AE (Yarats et al. 2019) as CURL reports it.
PUBLISHED_SOURCE = "CURL (Laskin et al. 2020, arXiv:2004.04136), Table 1: mean ± std over 10 seeds"
PUBLISHED = {
    ("finger_spin", 500_000): {"CURL": (926, 45), "SAC+AE": (884, 128)},
    ("cartpole_swingup", 500_000): {"CURL": (841, 45), "SAC+AE": (735, 63)},
    ("reacher_easy", 500_000): {"CURL": (929, 44), "SAC+AE": (627, 58)},
    ("cheetah_run", 500_000): {"CURL": (518, 28), "SAC+AE": (550, 34)},
    ("walker_walk", 500_000): {"CURL": (902, 43), "SAC+AE": (847, 48)},
    ("ball_in_cup_catch", 500_000): {"CURL": (959, 27), "SAC+AE": (794, 58)},
    ("finger_spin", 100_000): {"CURL": (767, 56), "SAC+AE": (740, 64)},
    ("cartpole_swingup", 100_000): {"CURL": (582, 146), "SAC+AE": (311, 11)},
    ("reacher_easy", 100_000): {"CURL": (538, 233), "SAC+AE": (274, 14)},
    ("cheetah_run", 100_000): {"CURL": (299, 48), "SAC+AE": (267, 24)},
    ("walker_walk", 100_000): {"CURL": (403, 24), "SAC+AE": (394, 22)},
    ("ball_in_cup_catch", 100_000): {"CURL": (769, 43), "SAC+AE": (391, 82)},
}
# DreamerV2's own per-seed scores (danijar/dreamerv2 `scores/dmc-vision-dreamerv2.json`, MIT;
# results/published/dreamerv2/README.md): 5 seeds, an evaluation every 30k env frames, 64x64 images.
DREAMER_FILE = os.path.join("published", "dreamerv2", "dmc-vision-dreamerv2.json")
DREAMER_NAMES = {"cup_catch": "ball_in_cup_catch"}
DREAMER_SOURCE = ("DreamerV2 (Hafner et al. 2021, danijar/dreamerv2's published per-seed scores, 64x64 images): each "
                  "seed's return linearly interpolated between its 30k-frame evaluations (90k and 120k for 100k; 480k "
                  "and 510k for 500k), then the same Student-t 95% interval over its seeds, n = its seeds")
# MR.Q (Fujimoto et al. 2025, "Towards General-Purpose Model-Free Reinforcement Learning", ICLR 2025),
# facebookresearch/MRQ at 8a44a7d, results/dmc-visual_results.txt (CC BY-NC 4.0: cited, not copied): mean ±
# Student-t 95% half-width over its 10 seeds at 100k and 500k frames (50k and 250k agent steps, action repeat 2).
MRQ_SOURCE = ("MR.Q (Fujimoto et al. 2025, ICLR; facebookresearch/MRQ's published per-seed results, CC BY-NC 4.0, "
              "cited): mean ± Student-t 95% interval over its 10 seeds, 84x84 images, action repeat 2")
MRQ = {
    "ball_in_cup_catch": ((194, 90), (897, 160)), "cartpole_balance": ((986, 8), (997, 2)),
    "cartpole_balance_sparse": ((931, 109), (1000, 0)), "cartpole_swingup": ((477, 121), (845, 26)),
    "cartpole_swingup_sparse": ((0, 0), (752, 36)), "cheetah_run": ((254, 31), (671, 26)),
    "finger_spin": ((744, 177), (916, 79)), "finger_turn_easy": ((206, 106), (857, 54)),
    "finger_turn_hard": ((155, 92), (830, 95)), "hopper_hop": ((1, 1), (166, 49)),
    "hopper_stand": ((11, 13), (704, 222)), "pendulum_swingup": ((715, 129), (840, 20)),
    "quadruped_run": ((136, 42), (433, 29)), "quadruped_walk": ((143, 40), (667, 107)),
    "reacher_easy": ((449, 133), (928, 49)), "reacher_hard": ((126, 57), (883, 72)),
    "walker_run": ((165, 15), (517, 49)), "walker_stand": ((892, 54), (976, 3)),
    "walker_walk": ((568, 58), (953, 10)),
}
MRQ_N = 10
# The paper's Figure 3 compares CIBC with DreamerV2 on six tasks it does not name; the PlaNet six here.
FIGURE3_TASKS = ("cartpole_swingup", "reacher_easy", "cheetah_run", "finger_spin", "ball_in_cup_catch", "walker_walk")

# DMC-GB's table (Hansen & Wang 2021; nicklashansen/dmcontrol-generalization-benchmark's README at
# ff9c0aa, MIT): mean ± std of returns under color_hard after 500k frames, action repeat 4,
# every method trained in the default colours.
DMCGB_SOURCE = ("DMC-GB (Hansen & Wang 2021, nicklashansen/dmcontrol-generalization-benchmark's table): mean ± std "
                "under color_hard after 500k frames at action repeat 4, trained in the default colours")
DMCGB_METHODS = ("CURL", "RAD", "DrQ", "PAD", "SODA", "SVEA")
DMCGB = {
    "walker_walk": ((445, 99), (400, 61), (520, 91), (468, 47), (697, 66), (760, 145)),
    "walker_stand": ((662, 54), (644, 88), (770, 71), (797, 46), (930, 12), (942, 26)),
    "cartpole_swingup": ((454, 110), (590, 53), (586, 52), (630, 63), (831, 21), (837, 23)),
    "ball_in_cup_catch": ((231, 92), (541, 29), (365, 210), (563, 50), (892, 37), (961, 7)),
    "finger_spin": ((691, 12), (667, 154), (776, 134), (803, 72), (901, 51), (977, 5)),
}
SHIFT = "eval_return_color_hard"
VARIANTS = ("full", "no-style", "no-content", "sac base")  # the paper's Figure 4 ablation (its "SAC-AE" bar: the base alone)
FRAMES = (100_000, 500_000)

# DrQ-v2's own per-seed curves (facebookresearch/drqv2 `curves/`, MIT; results/published/drqv2/README.md).
DRQV2_DIR = os.path.join("published", "drqv2")
DRQV2_NAMES = {"cup_catch": "ball_in_cup_catch"}   # theirs -> ours; every other file is dmc_<our task>.csv
DRQV2_SOURCE = ("DrQ-v2 (Yarats et al. 2021, facebookresearch/drqv2's published per-seed curves): mean ± "
                "the same Student-t 95% interval over its seeds as ours, n = its seeds")


def published_drqv2(root: str) -> dict:
    """{our task: {frames: returns per seed}} from DrQ-v2's CSVs under `root/published/drqv2`."""
    import csv
    import glob

    curves = {}
    for path in sorted(glob.glob(os.path.join(root, DRQV2_DIR, "dmc_*.csv"))):
        theirs = os.path.basename(path)[len("dmc_"):-len(".csv")]
        by_frames = curves.setdefault(DRQV2_NAMES.get(theirs, theirs), {})
        with open(path, newline="") as f:
            for row in csv.DictReader(f):
                by_frames.setdefault(int(float(row["frame"])), []).append(float(row["episode_reward"]))
    return curves


def published_dreamerv2(root: str) -> dict:
    """{our task: {frames: returns per seed}} of DreamerV2's scores at 100k and 500k frames (each seed
    interpolated linearly between its neighbouring evaluations), and {our task: {frames: returns}} on its grid."""
    path = os.path.join(root, DREAMER_FILE)
    if not os.path.isfile(path):
        return {}, {}
    with open(path) as f:
        runs = json.load(f)
    at, grid = {}, {}
    for run in runs:
        if run.get("method") != "dreamerv2" or not run["task"].startswith("dmc_"):
            continue
        theirs = run["task"][len("dmc_"):]
        task = DREAMER_NAMES.get(theirs, theirs)
        xs, ys = np.asarray(run["xs"], float), np.asarray(run["ys"], float)
        for frames in FRAMES:
            if xs[0] <= frames <= xs[-1]:
                at.setdefault(task, {}).setdefault(frames, []).append(float(np.interp(frames, xs, ys)))
        for x, y in zip(xs, ys):
            grid.setdefault(task, {}).setdefault(int(x), []).append(float(y))
    return at, grid


def published_band(curve: dict) -> tuple:
    """(frames, mean, half-width) of a published curve ({frames: returns per seed}: DrQ-v2's, DreamerV2's),
    for `artefacts.plot_runs`'s bands."""
    from cibc_jax.run.artefacts import mean_and_ci

    frames = sorted(curve)
    width = max(len(curve[f]) for f in frames)
    returns = np.full((len(frames), width), np.nan)
    for i, f in enumerate(frames):
        returns[i, :len(curve[f])] = curve[f]
    mean, half = mean_and_ci(returns)
    return np.asarray(frames), mean, half


def variant_of(cfg: dict) -> str:
    """The paper's names on SAC (full CIBC, the no-style / no-content ablations, 'sac base' = the base
    alone, the paper's "SAC-AE" bar; ours has no autoencoder); on another base its name, '+cibc' and the ablation. Reads both config.json layouts
    (before agents were parts, CIBC's fields sat in `agent`)."""
    agent = cfg.get("agent", {})
    base = agent.get("name", "sac")
    cibc = cfg["cibc"] if "cibc" in cfg else agent
    colours = cfg.get("train_colors", "none")
    trained_in = "" if colours in (None, "none") else f", trained in {colours} colours"
    if cibc is None:
        return ("sac base" if base == "sac" else base) + trained_in
    style, content = cibc.get("style", True), cibc.get("content", True)
    if base == "sac":
        return {(True, True): "full", (False, True): "no-style", (True, False): "no-content",
                (False, False): "sac base"}[(style, content)] + trained_in
    return base + "+cibc" + {(True, True): "", (False, True): " no-style", (True, False): " no-content"}[
        (style, content)] + trained_in


def setting_of(cfg: dict, commit: str | None = None) -> str:
    """The run's setting; with the commit of its code (its source.json) where known, so that runs of
    different code are never pooled."""
    agent = cfg.get("agent", {})
    return (f"{cfg.get('num_envs', 1)} env/seed, batch {cfg.get('batch_size')}, {cfg.get('height')}px, "
            f"{agent.get('compute_dtype', 'float32')}" + (f", code {commit}" if commit else ""))


def read_json(path: str) -> dict:
    if not os.path.isfile(path):
        return {}
    with open(path) as f:
        return json.load(f)


@dataclasses.dataclass
class Record:
    path: str
    task: str
    variant: str
    setting: str
    cpu: bool
    evals: dict  # frames -> returns per seed (None where a seed has no value)
    device: str | None
    shifted: dict = dataclasses.field(default_factory=dict)  # frames -> returns per seed under color_hard


def find_records(root: str) -> list[Record]:
    from cibc_jax.run import run_dir as rd

    records = []
    for here, dirs, files in sorted(os.walk(root)):
        dirs.sort()
        if rd.CONFIG not in files or rd.METRICS not in files:
            continue
        cfg = rd.read_config_json(here)
        eval_rows = rd.read_rows(here, "eval")
        evals = {r["frames"]: r["eval_return"] for r in eval_rows}
        shifted = {r["frames"]: r[SHIFT] for r in eval_rows if SHIFT in r}
        device = read_json(os.path.join(here, "run_summary.json")).get("device")
        commit = read_json(os.path.join(here, "source.json")).get("commit")   # gpu_slot.sh owed writes it
        cpu = os.path.relpath(here, root).split(os.sep)[0] == "cpu"
        records.append(Record(here, cfg["task"], variant_of(cfg), setting_of(cfg, commit), cpu, evals, device,
                              shifted))
    return records


def random_policy(root: str, task: str, cpu: bool) -> dict | None:
    """The random-policy record (experiments/random_policy.py's JSON) beside a task's records, if any."""
    path = os.path.join(root, "cpu" if cpu else "", task, "random.json")
    if not os.path.isfile(path):
        return None
    with open(path) as f:
        return json.load(f)


def pooled(records: list[Record], frames: int, shifted: bool = False) -> np.ndarray:
    values = [v for r in records for v in (r.shifted if shifted else r.evals).get(frames, []) if v is not None]
    return np.asarray(values, float)


def figure3_table(records: list[Record], dreamer: dict) -> list[str]:
    """The paper's Figure 3: CIBC (full, on SAC) against DreamerV2, on the PlaNet six."""
    lines = ["## The paper's Figure 3: CIBC against DreamerV2", "",
             "The paper compares CIBC with DreamerV2 in sample efficiency on six DMC tasks that its text does not "
             "name; here they are the PlaNet six (CURL's Table 1), an assumption. DreamerV2 as in the tables above "
             "(its images are 64x64, ours 84x84).", "",
             "| task | frames | CIBC full (ours) | setting | DreamerV2 (published) |", "|---|---|---|---|---|"]
    full = [r for r in records if r.variant == "full"]
    for task in FIGURE3_TASKS:
        for frames in FRAMES:
            ours = [(s, rs) for (t, s), by in groups(full).items() if t == task
                    for v, rs in by.items() if pooled(rs, frames).size]
            theirs = cell(np.asarray(dreamer.get(task, {}).get(frames, []), float))
            for setting, rs in ours or [("—", [])]:
                lines.append(f"| {task} | {frames // 1000}k | {cell(pooled(rs, frames))} | {setting} | {theirs} |")
    return lines + [""]


def shift_table(records: list[Record]) -> list[str]:
    """Our returns in the default colours and under color_hard, at each of our frames, beside DMC-GB's."""
    lines = ["| task | setting | ours | frames | default colours | color_hard | "
             + " | ".join(f"{m} (published)" for m in DMCGB_METHODS) + " |",
             "|---" * (6 + len(DMCGB_METHODS)) + "|"]
    seen = set()
    for (task, setting), by in sorted(groups(records).items()):
        for variant, rs in sorted(by.items()):
            for frames in sorted({f for r in rs for f in r.shifted} & set(FRAMES)):
                theirs = [f"{m} ± {sd}" for m, sd in DMCGB.get(task, ())] or ["—"] * len(DMCGB_METHODS)
                lines.append(f"| {task} | {setting} | {column_title(variant)} | {frames // 1000}k | "
                             f"{cell(pooled(rs, frames))} | {cell(pooled(rs, frames, shifted=True))} | "
                             + " | ".join(theirs) + " |")
                seen.add(task)
    for task, published in DMCGB.items():
        if task not in seen:
            lines.append(f"| {task} | — | — | — | — | — | " + " | ".join(f"{m} ± {sd}" for m, sd in published) + " |")
    return lines


PROBE_FIGURES = ("style_sensitivity", "denoising_factor", "content_r2_default", "content_r2_shifted", "style_r2")
PROBE_LAYERS = ("pixels", "conv", "representation", "action", "q")
HEADS_INPUT = "representation"   # G_f's output: what the critics' heads read (the control's layer)


def probe_records(records: list[Record]) -> tuple[list[tuple[Record, dict]], list[str]]:
    """(record, probe JSON) for every probe_<frames>.json of the probe's current form (its summary holds
    trained, initial and their paired difference) in the records' directories; and the paths of
    older ones (other definitions)."""
    import glob
    out, older = [], []
    for r in records:
        for path in sorted(glob.glob(os.path.join(r.path, "probe_*.json"))):
            probe = read_json(path)
            if "trained_minus_initial" in probe.get("summary", {}) and isinstance(probe.get("paired", []), list):
                out.append((r, probe))
            elif probe.get("summary"):
                older.append(path)
    return out, older


def probe_cell(m: dict) -> str:
    if m is None or m.get("mean") is None or not np.isfinite(m["mean"]):
        return "—"
    return f"{m['mean']:.3g} [{m['lo']:.3g}, {m['hi']:.3g}]"


def _label(r: Record, probe: dict) -> str:
    return f"{column_title(r.variant)}, {probe['frames'] // 1000}k"


def _mate(found: list[tuple[Record, dict]], r: Record, other: dict):
    """The record a probe's other run is: the same task, the same frames, the folder of that name
    (beside `r` first); None where it is not among the records."""
    same = [(m, p) for m, p in found if m.task == r.task and p["frames"] == other["frames"]
            and os.path.basename(os.path.normpath(m.path)) == other["name"]]
    beside = [(m, p) for m, p in same if os.path.dirname(m.path) == os.path.dirname(r.path)]
    return (beside or same or [None])[0]


def control_lines(found: list[tuple[Record, dict]]) -> list[str]:
    """The positive control first: a run trained in shifted colours against the same agent trained in
    the default ones, on common states: the style sensitivity at the heads' inputs (the actor's: the
    conv features; the critics': G_f) must fall, the paired interval excluding 0, or the probe is blind."""
    lines = []
    for r, probe in found:
        if "trained in" not in r.variant:
            continue
        base = r.variant.split(", trained in")[0]
        for other in probe.get("paired", []):
            if other.get("train_colors", "none") != "none":
                continue
            mate = _mate(found, r, other)
            if mate is None:
                lines += [f"**Positive control ({r.task}): the default-colour run it was probed with ({other['name']}) is "
                          f"not among the records, so the control cannot be read.**", ""]
                continue
            if mate[0].variant != base:
                continue
            cells = {layer: other["layers"][layer]["style_sensitivity"] for layer in ("conv", "representation")}
            sees = [layer for layer, d in cells.items() if d["hi"] < 0]
            opposite = [layer for layer, d in cells.items() if d["lo"] > 0]
            verdict = ("Both intervals exclude 0: the probe sees the reduction that training in shifted colours makes."
                       if len(sees) == 2 else
                       f"**The {' and '.join(opposite)} interval{'s' if len(opposite) > 1 else ''} exclude{'' if len(opposite) > 1 else 's'} "
                       "0 the other way: the run trained in shifted colours is more style-sensitive there, not less, "
                       "so the probe's other readings below cannot bear a claim.**" if opposite else
                       f"**Only the {sees[0]} interval excludes 0.**" if sees else
                       "**Neither interval excludes 0: the probe does not see the reduction that training in shifted "
                       "colours should make, so its other readings below cannot bear a claim.**")
            lines += [f"**Positive control ({r.task}, {probe['frames'] // 1000}k frames, {probe['pooled']['states']} common "
                      f"states): {column_title(r.variant)} minus {column_title(base)}, style sensitivity at the heads' "
                      f"inputs: conv (the actor's) {probe_cell(cells['conv'])}, G_f (the critics') "
                      f"{probe_cell(cells['representation'])}.** {verdict}", ""]
    return lines


def probe_table(records: list[Record], root: str = "results") -> list[str]:
    """Each probe: per layer, the trained encoders, the run's initial ones and their difference paired
    by seed (mean [95% interval over seeds and settings]); then each pair of runs on common states."""
    found, older = probe_records(records)
    lines = control_lines(found) if found else ["No probe of the current form yet."]
    order = sorted(found, key=lambda rp: (rp[0].task, not rp[0].cpu, rp[0].setting, rp[1]["frames"], rp[0].variant))
    if found:
        lines += ["| task | scale | setting | run | layer | encoder | " + " | ".join(PROBE_FIGURES).replace("_", " ")
                  + " | n |", "|---" * (7 + len(PROBE_FIGURES)) + "|"]
    for r, probe in order:
        for layer in PROBE_LAYERS:
            for kind, name in (("trained", "trained"), ("initial", "initial"), ("trained_minus_initial", "trained − initial")):
                figures = probe["summary"].get(kind, {}).get(layer)
                if not figures:
                    continue
                n = figures[PROBE_FIGURES[0]]["n"]
                lines.append(f"| {r.task} | {'CPU' if r.cpu else 'GPU'} | {r.setting} | {_label(r, probe)} | {layer} | "
                             f"{name} | " + " | ".join(probe_cell(figures.get(f)) for f in PROBE_FIGURES) +
                             f" | {n if not isinstance(n, list) else n[0]} |")
    pairs = [(r, probe, other) for r, probe in order for other in probe.get("paired", [])]
    if pairs:
        lines += ["", "Runs against each other on their common states (trained encoders; Welch over each run's "
                      "seeds, widened by the settings):", "",
                  "| task | run | minus | layer | " + " | ".join(PROBE_FIGURES).replace("_", " ") + " |",
                  "|---" * (4 + len(PROBE_FIGURES)) + "|"]
        for r, probe, other in pairs:
            mate = _mate(found, r, other)
            name = _label(*mate) if mate else other["name"]
            for layer in ("conv", "representation", "action", "q"):
                if layer in other["layers"]:
                    lines.append(f"| {r.task} | {_label(r, probe)} | {name} | {layer} | "
                                 + " | ".join(probe_cell(other["layers"][layer].get(f)) for f in PROBE_FIGURES) + " |")
    if older:
        lines += ["", "Not shown: probes of an earlier form (other targets, folds and layers): "
                  + ", ".join(os.path.relpath(p, root) for p in older) + "."]
    return lines


def cell(values: np.ndarray) -> str:
    from cibc_jax.run.artefacts import mean_and_ci

    if values.size == 0:
        return "—"
    mean, half = mean_and_ci(values[None])
    return f"{mean[0]:.0f} ± {half[0]:.0f} (n={values.size})" if values.size > 1 else f"{mean[0]:.0f} (n=1)"


def groups(records: list[Record]) -> dict:
    out = {}
    for r in records:
        out.setdefault((r.task, r.setting), {}).setdefault(r.variant, []).append(r)
    return out


def columns(records: list[Record]) -> list[str]:
    """Our columns: the paper's four on SAC, then any other base (DrQ-v2, CURL, with or without CIBC) recorded."""
    return list(VARIANTS) + sorted({r.variant for r in records} - set(VARIANTS))


def column_title(variant: str) -> str:
    if variant == "sac base":
        return "SAC base, no CIBC"
    return f"CIBC {variant}" if variant in VARIANTS else {"drqv2": "our DrQ-v2", "curl": "our CURL"}.get(
        variant, f"our {variant.replace('drqv2', 'DrQ-v2').replace('curl', 'CURL').replace('+cibc', ' + CIBC')}")


def mrq_cell(task: str, frames: int) -> str:
    value = MRQ.get(task)
    if value is None:
        return "—"
    mean, half = value[FRAMES.index(frames)]
    return f"{mean} ± {half} (n={MRQ_N})"


def gpu_table(records: list[Record], drqv2: dict | None = None, dreamer: dict | None = None) -> list[str]:
    drqv2, dreamer = drqv2 or {}, dreamer or {}
    ours_columns = columns(records)
    lines = []
    for frames in FRAMES:
        lines += [f"### {frames // 1000}k frames", "",
                  "| task | setting | " + " | ".join(column_title(v) for v in ours_columns)
                  + " | DrQ-v2 (published) | DreamerV2 (published) | MR.Q (published) | CURL (published) "
                    "| SAC+AE (published) |",
                  "|---" * (7 + len(ours_columns)) + "|"]
        grouped = groups(records)
        keys = sorted({(t, s) for (t, s), by in grouped.items()
                       if any(pooled(rs, frames).size for rs in by.values())}
                      | {(t, "—") for (t, f) in PUBLISHED if f == frames}
                      | {(t, "—") for t, curve in drqv2.items() if frames in curve}
                  | {(t, "—") for t in MRQ})
        for task, setting in keys:
            by_variant = grouped.get((task, setting), {})
            if setting == "—" and any(t == task and s != "—" for t, s in keys):
                continue  # the task has records; their row carries the published numbers
            ours = [cell(pooled(by_variant.get(v, []), frames)) for v in ours_columns]
            published = PUBLISHED.get((task, frames), {})
            theirs = [f"{m} ± {s}" if (m, s) != (None, None) else "—"
                      for m, s in (published.get(k, (None, None)) for k in ("CURL", "SAC+AE"))]
            drq = cell(np.asarray(drqv2.get(task, {}).get(frames, []), float))
            dream = cell(np.asarray(dreamer.get(task, {}).get(frames, []), float))
            lines.append(f"| {task} | {setting} | " + " | ".join(ours + [drq, dream, mrq_cell(task, frames)] + theirs)
                         + " |")
        lines.append("")
    return lines


def cpu_table(records: list[Record], root: str) -> list[str]:
    lines = ["| task | setting | variant | frames | eval return | random policy |", "|---|---|---|---:|---|---|"]
    for (task, setting), by in sorted(groups(records).items()):
        rnd = random_policy(root, task, cpu=True)
        random_cell = f"{rnd['mean']:.0f} ± {rnd['ci95']:.0f} ({rnd['episodes']} episodes)" if rnd else "—"
        for variant, rs in sorted(by.items()):
            frames = max(f for r in rs for f in r.evals) if any(r.evals for r in rs) else None
            lines.append(f"| {task} | {setting} | {variant} | {frames or '—'} | "
                         f"{cell(pooled(rs, frames)) if frames else '—'} | {random_cell} |")
    return lines


def build(root: str, out: str, plots: str | None) -> str:
    from cibc_jax.run import artefacts

    records = find_records(root)
    drqv2 = published_drqv2(root)
    dreamer, dreamer_grid = published_dreamerv2(root)
    gpu = [r for r in records if not r.cpu]
    cpu = [r for r in records if r.cpu]
    lines = ["# Results", "",
             f"Generated by `python experiments/results_table.py` from the run records under `{root}/`; "
             "do not edit by hand.", "",
             "Ours: mean eval return (10 deterministic episodes per seed) at exactly the given frames, ± the "
             "half-width of a Student-t 95% confidence interval over seeds, n = seeds. Published: "
             f"{PUBLISHED_SOURCE} — a standard deviation, not an interval. {DRQV2_SOURCE}. {DREAMER_SOURCE}. "
             f"{MRQ_SOURCE}.", ""]
    if drqv2:
        from cibc_jax import envs
        missing = sorted(set(envs.TASKS) - set(drqv2))
        lines += [f"DrQ-v2's curves cover {len(set(envs.TASKS) & set(drqv2))} of our {len(envs.TASKS)} tasks "
                  f"({'none missing' if not missing else 'missing: ' + ', '.join(missing)}; its `cup_catch` is "
                  "our ball_in_cup_catch); each task's curve below shows them as a grey band, and DreamerV2's as a brown one.", ""]
    lines += ["## GPU runs", ""]
    if gpu:
        devices = sorted({r.device for r in gpu if r.device})
        if devices:
            lines += [f"Devices: {', '.join(devices)}.", ""]
    else:
        lines += ["No GPU run has been recorded yet: every row below holds only the published numbers.", ""]
    lines += gpu_table(gpu, drqv2, dreamer)
    lines += figure3_table(gpu, dreamer)
    lines += ["## Under colour shift (DMC-GB color_hard)", "",
              "Each evaluation of a run trained with `--eval-colors hard` also runs its episodes in DMC-GB's "
              "`color_hard` colours (a setting of 100 drawn per episode: floor, body and sky), from the same "
              "initial states as its default-colour episodes; training sees only the default colours, as for "
              "every method below, except the rows trained in DMC-GB's easy colours (`--train-colors easy`, a "
              "setting drawn per training episode: domain randomisation, the probe's positive control). "
              f"Ours: mean ± Student-t 95% interval over seeds, n = seeds. {DMCGB_SOURCE}. "
              "The protocols differ: DMC-GB's numbers are after 500k frames at action repeat 4 for every "
              "task; ours are at the frames given, with PlaNet's action repeats (walker 2, cartpole 8, the "
              "others as in the table above). SODA and SVEA train with extra augmentation (overlays, random "
              "convolutions); CURL, RAD, DrQ and PAD, like CIBC, do not.", ""]
    lines += shift_table(gpu)
    lines += [""]
    lines += ["## Style bias of the encoder", "",
              "`python -m cibc_jax.probe RUN [RUN ...]` on the runs' checkpoints (DESIGN.md, 'The style-bias "
              "probe', says what each figure can and cannot show): every layer of the trained encoders and of the "
              "run's own initial (frame-0) encoders, all on one pooled set of states from the runs' policies. "
              "Style sensitivity: the squared distance a DMC-GB colour change moves a layer over the one a change "
              "of state does (0: style ignored); denoising factor (Luo et al. 2025): (d− − d+)/(d− + d+) of the "
              "same distances unsquared (1: style ignored, 0: as far as a new state). Content R²: ridge to the "
              "physics state on held-out episodes in default and shifted colours; style R²: ridge to the "
              "setting's colours on held-out settings (folds by episode and by setting; R² at the conv and "
              "representation layers only). Mean [95% interval: Student t over seeds, widened by the colour settings' "
              "variance; n = seeds].", ""]
    lines += probe_table(records, root)
    lines += [""]
    lines += ["## CPU-scale learning check", "",
              "A small set-up trained on a CPU to show that the loop learns at all (reward, termination and "
              "replay plumbing), against a uniformly random policy on the same task and settings. "
              "**It is no claim about the paper's numbers.**", ""]
    lines += cpu_table(cpu, root) if cpu else ["No CPU-scale record yet."]
    notes = os.path.join(root, "NOTES.md")  # findings written by hand beside the generated tables
    if os.path.isfile(notes):
        with open(notes) as f:
            lines += ["", f.read().strip()]
    if plots:
        os.makedirs(plots, exist_ok=True)
        lines += ["", "## Curves", ""]
        by_task = {}
        for r in records:
            by_task.setdefault((r.task, r.cpu), []).append(r)
        for (task, cpu_scale), rs in sorted(by_task.items()):
            name = f"{task}{'_cpu' if cpu_scale else ''}.png"
            rnd = random_policy(root, task, cpu_scale)
            references = {"random policy": rnd["mean"]} if rnd else {}
            curve = drqv2.get(task) if not cpu_scale else None
            bands = {f"DrQ-v2, published ({max(len(v) for v in curve.values())} seeds)": published_band(curve)} \
                if curve else {}
            dream = dreamer_grid.get(task) if not cpu_scale else None
            if dream:
                bands[f"DreamerV2, published ({max(len(v) for v in dream.values())} seeds)"] = published_band(dream)
            artefacts.plot_runs([r.path for r in rs], os.path.join(plots, name),
                                labels=[f"{r.variant} ({r.setting})" for r in rs],
                                title=f"{task}{' (CPU-scale)' if cpu_scale else ''}", references=references,
                                bands=bands)
            lines.append(f"![{task}]({os.path.relpath(os.path.join(plots, name), os.path.dirname(out) or '.')})")
    text = "\n".join(lines) + "\n"
    os.makedirs(os.path.dirname(out) or ".", exist_ok=True)
    with open(out, "w") as f:
        f.write(text)
    return text


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--results", default="results")
    p.add_argument("--out", default="docs/RESULTS.md")
    p.add_argument("--plots", default="docs/results")
    args = p.parse_args(argv)
    build(args.results, args.out, args.plots)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

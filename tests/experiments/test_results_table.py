"""experiments/results_table.py builds RESULTS.md from run records alone (fixture records here)."""
import importlib.util
import json
import os
import sys

import numpy as np
from paths import TESTS

HERE = TESTS
spec = importlib.util.spec_from_file_location("results_table", os.path.join(HERE, "..", "experiments", "results_table.py"))
results_table = importlib.util.module_from_spec(spec)
sys.modules["results_table"] = results_table  # dataclasses look their module up by name
spec.loader.exec_module(results_table)


def _record(path, task, returns_by_frames, style=True, content=True, num_envs=20):
    os.makedirs(path, exist_ok=True)
    cfg = {"task": task, "seeds": 3, "num_envs": num_envs, "batch_size": 512, "height": 84,
           "agent": {"style": style, "content": content, "compute_dtype": "bfloat16"}}
    with open(os.path.join(path, "config.json"), "w") as f:
        json.dump(cfg, f)
    with open(os.path.join(path, "metrics.jsonl"), "w") as f:
        for i, (frames, returns) in enumerate(sorted(returns_by_frames.items())):
            f.write(json.dumps({"kind": "train", "iteration": i, "frames": frames, "seconds": 1.0}) + "\n")
            f.write(json.dumps({"kind": "eval", "eval": i, "frames": frames, "eval_return": returns}) + "\n")


def test_table_pools_seeds_and_sits_beside_the_published_numbers(tmp_path):
    root = tmp_path / "results"
    _record(str(root / "walker_walk" / "full" / "a"), "walker_walk", {100_000: [400.0, 420.0, 440.0]})
    _record(str(root / "walker_walk" / "full" / "b"), "walker_walk", {100_000: [460.0]})
    _record(str(root / "walker_walk" / "sac-ae"), "walker_walk", {100_000: [300.0, 310.0, 320.0]},
            style=False, content=False)
    _record(str(root / "cpu" / "cartpole_balance" / "full"), "cartpole_balance", {20_000: [700.0, 800.0]})
    (root / "cpu" / "cartpole_balance" / "random.json").write_text(
        json.dumps({"mean": 250.0, "ci95": 20.0, "episodes": 30}))
    text = results_table.build(str(root), str(tmp_path / "RESULTS.md"), str(tmp_path / "plots"))
    at_100k = text[text.index("### 100k"):text.index("### 500k")]
    [row] = [line for line in at_100k.splitlines() if line.startswith("| walker_walk")]
    # Pooled over the two full records: 4 seeds, mean 430, t_{0.975,3} * s / 2 with s = 25.82 -> 41.
    values = np.array([400.0, 420.0, 440.0, 460.0])
    from scipy import stats
    half = stats.t.ppf(0.975, 3) * values.std(ddof=1) / 2
    assert f"430 ± {half:.0f} (n=4)" in row
    assert "310 ± 25 (n=3)" in row        # the SAC-AE ablation: s = 10, t_{0.975,2} * 10 / sqrt(3) = 24.8
    assert "403 ± 24" in row and "394 ± 22" in row  # CURL and SAC+AE at 100k, CURL's Table 1
    # Published-only rows for tasks without records; the 500k table has walker's published row.
    assert any(line.startswith("| cheetah_run | — |") and "299 ± 48" in line for line in text.splitlines())
    assert "902 ± 43" in text
    # The CPU check is its own, labelled section with the random policy beside it.
    cpu = text[text.index("## CPU-scale"):]
    assert "no claim about the paper" in cpu and "750 ± " in cpu and "250 ± 20 (30 episodes)" in cpu
    assert os.path.getsize(tmp_path / "plots" / "walker_walk.png") > 0
    at_500k = text[text.index("### 500k"):text.index("## The paper's Figure 3")]
    [row] = [line for line in at_500k.splitlines() if line.startswith("| walker_walk")]
    assert row.split(" | ")[2:6] == ["—"] * 4                   # no 500k record: none of ours
    assert "953 ± 10 (n=10)" in row                               # MR.Q's, cited


def test_variant_names_follow_the_ablation_flags():
    assert results_table.variant_of({"agent": {"style": False, "content": True}}) == "no-style"
    assert results_table.variant_of({"agent": {"style": False, "content": False}}) == "sac base"
    # today's layout: the base agent by name, CIBC's fields apart (None: the base alone)
    assert results_table.variant_of({"agent": {"name": "sac"}, "cibc": None}) == "sac base"
    assert results_table.variant_of({"agent": {"name": "drqv2"}, "cibc": None}) == "drqv2"
    assert results_table.variant_of({"agent": {"name": "drqv2"}, "cibc": {"style": True, "content": True}}) == "drqv2+cibc"
    assert results_table.variant_of({"agent": {"name": "sac"}, "cibc": {"style": False, "content": True}}) == "no-style"
    assert results_table.variant_of({}) == "full"


def _drqv2_csv(path, task, rows):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "w") as f:
        f.write(",agent,task,seed,frame,episode_reward,hour\n")
        for i, (seed, frame, ret) in enumerate(rows):
            f.write(f"{i},DrQ-v2,{task},{seed},{frame},{ret},0.1\n")


def test_drqv2_published_curves_sit_beside_ours_with_a_t_interval(tmp_path):
    root = tmp_path / "results"
    pub = root / "published" / "drqv2"
    _drqv2_csv(str(pub / "dmc_walker_walk.csv"), "walker_walk",
               [(s, f, r) for s, base in ((1, 100.0), (2, 200.0), (3, 300.0))
                for f, r in ((0, 20.0), (100000, base), (500000, base * 3))])
    _drqv2_csv(str(pub / "dmc_cup_catch.csv"), "cup_catch", [(1, 100000, 500.0), (2, 100000, 700.0)])
    _record(str(root / "walker_walk" / "full"), "walker_walk", {0: [25.0, 30.0], 100_000: [150.0, 170.0]})
    drq = root / "walker_walk" / "drqv2"
    _record(str(drq), "walker_walk", {100_000: [180.0, 220.0]})
    cfg = json.loads((drq / "config.json").read_text())
    (drq / "config.json").write_text(json.dumps({**cfg, "agent": {"name": "drqv2", "compute_dtype": "bfloat16"},
                                                 "cibc": None}))
    text = results_table.build(str(root), str(tmp_path / "RESULTS.md"), str(tmp_path / "plots"))
    at_100k = text[text.index("### 100k"):text.index("### 500k")]
    header = [line for line in at_100k.splitlines() if line.startswith("| task")][0]
    assert "our DrQ-v2" in header and "DrQ-v2 (published)" in header
    [row] = [line for line in at_100k.splitlines() if line.startswith("| walker_walk")]
    from scipy import stats
    half = stats.t.ppf(0.975, 2) * 100.0 / np.sqrt(3)     # 100, 200, 300: s = 100
    assert f"200 ± {half:.0f} (n=3)" in row               # DrQ-v2's published seeds at exactly 100k
    assert "200 ± " in row and "160 ± " in row             # our DrQ-v2 (180, 220) and CIBC (150, 170)
    [cup] = [line for line in at_100k.splitlines() if line.startswith("| ball_in_cup_catch")]
    assert "600 ± " in cup and "(n=2)" in cup             # cup_catch is ours ball_in_cup_catch
    at_500k = text[text.index("### 500k"):text.index("## CPU-scale")]
    assert f"600 ± {3 * half:.0f} (n=3)" in at_500k
    assert "cover 2 of our 19 tasks" in text and "missing: ball_in_cup_catch" not in text and "missing: " in text
    frames, mean, ci = results_table.published_band(results_table.published_drqv2(str(root))["walker_walk"])
    np.testing.assert_allclose(frames, [0, 100000, 500000])
    np.testing.assert_allclose(mean, [20.0, 200.0, 600.0])
    np.testing.assert_allclose(ci, [0.0, half, 3 * half], atol=1e-9)
    assert os.path.getsize(tmp_path / "plots" / "walker_walk.png") > 0


def test_records_of_different_code_are_not_pooled(tmp_path):
    root = tmp_path / "results"
    for name, commit, returns in (("old", "136bfcb", [100.0, 120.0]), ("new", "abc1234", [300.0, 340.0]),
                                  ("new_more", "abc1234", [320.0])):
        _record(str(root / "walker_walk" / name), "walker_walk", {100_000: returns})
        (root / "walker_walk" / name / "source.json").write_text(json.dumps({"commit": commit}))
    text = results_table.build(str(root), str(tmp_path / "RESULTS.md"), None)
    at_100k = text[text.index("### 100k"):text.index("### 500k")]
    rows = {line.split(" | ")[1]: line for line in at_100k.splitlines() if line.startswith("| walker_walk")}
    assert sorted(rows) == ["20 env/seed, batch 512, 84px, bfloat16, code 136bfcb",
                            "20 env/seed, batch 512, 84px, bfloat16, code abc1234"]
    assert "110 ±" in rows["20 env/seed, batch 512, 84px, bfloat16, code 136bfcb"]
    assert "320 ± 50 (n=3)" in rows["20 env/seed, batch 512, 84px, bfloat16, code abc1234"]   # t_{.975,2}*20/sqrt 3


def test_colour_shift_section_sits_beside_dmcgbs_table(tmp_path):
    root = tmp_path / "results"
    path = root / "walker_walk" / "base"
    _record(str(path), "walker_walk", {100_000: [100.0, 120.0]}, style=False, content=False)
    with open(path / "metrics.jsonl", "a") as f:   # the same evaluation under color_hard
        f.write(json.dumps({"kind": "eval", "eval": 9, "frames": 100_000, "eval_return": [100.0, 120.0],
                            "eval_return_color_hard": [60.0, 80.0]}) + "\n")
    text = results_table.build(str(root), str(tmp_path / "RESULTS.md"), None)
    section = text[text.index("## Under colour shift"):text.index("## CPU-scale")]
    [row] = [line for line in section.splitlines() if line.startswith("| walker_walk")]
    assert "| 100k |" in row and "70 ±" in row and "(n=2)" in row
    assert "445 ± 99" in row and "760 ± 145" in row           # DMC-GB's CURL and SVEA under color_hard
    assert any(line.startswith("| finger_spin | — |") and "977 ± 5" in line for line in section.splitlines())


def test_dreamerv2_is_read_by_interpolation_and_figure3_has_the_planet_six(tmp_path):
    root = tmp_path / "results"
    published = root / "published" / "dreamerv2"
    published.mkdir(parents=True)
    xs = [30_000.0 * k for k in range(1, 20)]          # 30k ... 570k
    runs = [{"task": "dmc_walker_walk", "method": "dreamerv2", "seed": str(s),
             "xs": xs, "ys": [x / 1000.0 + 10 * s for x in xs]} for s in range(3)]
    runs.append({"task": "dmc_cup_catch", "method": "dreamerv2", "seed": "0", "xs": xs, "ys": [500.0] * len(xs)})
    (published / "dmc-vision-dreamerv2.json").write_text(json.dumps(runs))
    at, grid = results_table.published_dreamerv2(str(root))
    # 100k lies between 90k and 120k: 100 + 10 s per seed, by linear interpolation.
    np.testing.assert_allclose(at["walker_walk"][100_000], [100.0, 110.0, 120.0])
    np.testing.assert_allclose(at["walker_walk"][500_000], [500.0, 510.0, 520.0])
    assert at["ball_in_cup_catch"][100_000] == [500.0] and grid["walker_walk"][30_000] == [30.0, 40.0, 50.0]
    text = results_table.build(str(root), str(tmp_path / "RESULTS.md"), None)
    figure3 = text[text.index("## The paper's Figure 3"):text.index("## Under colour shift")]
    assert "PlaNet six" in figure3
    assert [line.split(" | ")[0][2:] for line in figure3.splitlines() if "| 100k |" in line] \
        == list(results_table.FIGURE3_TASKS)
    from scipy import stats
    half = stats.t.ppf(0.975, 2) * 10.0 / np.sqrt(3)
    assert f"110 ± {half:.0f} (n=3)" in figure3


def test_style_bias_section_puts_the_control_first_and_lists_each_layer_and_pair(tmp_path):
    """The probe's records (per layer: trained, initial, paired difference; runs against each other):
    a control pair (the base trained in shifted colours against the base) comes first and says
    whether the probe sees it; an older record's form is named, not tabled."""
    root = tmp_path / "results"
    cpu = root / "cpu" / "cartpole_balance"
    base, easy = cpu / "base", cpu / "base_easy"
    _record(str(base), "cartpole_balance", {60_000: [380.0, 390.0]}, style=False, content=False)
    _record(str(easy), "cartpole_balance", {60_000: [300.0, 310.0]}, style=False, content=False)
    config = json.loads((easy / "config.json").read_text())
    (easy / "config.json").write_text(json.dumps({**config, "train_colors": "easy"}))

    def figures(value):
        return {f: {"mean": value, "lo": value - 0.1, "hi": value + 0.1, "n": 3} for f in results_table.PROBE_FIGURES}

    def probe(path, sensitivity, other, difference):
        layers = {layer: figures(sensitivity) for layer in results_table.PROBE_LAYERS}
        (path / "probe_60000.json").write_text(json.dumps(
            {"frames": 60000, "probe_commit": "abc1234", "pooled": {"states": 1024},
             "summary": {"trained": layers, "initial": {layer: figures(1.0) for layer in layers},
                         "trained_minus_initial": {layer: figures(sensitivity - 1.0) for layer in layers}},
             "paired": [{"run": str(other), "name": other.name, "frames": 60000,
                         "train_colors": "easy" if other.name == "base_easy" else "none",
                         "layers": {layer: figures(difference) for layer in ("conv", "representation", "action", "q")}}]}))
    probe(base, 0.3, easy, 0.2)
    probe(easy, 0.1, base, -0.2)
    (base / "probe_20000.json").write_text(json.dumps({"frames": 20000, "summary": {"trained": {}}}))
    text = results_table.build(str(root), str(tmp_path / "RESULTS.md"), None)
    section = text[text.index("## Style bias of the encoder"):text.index("## CPU-scale")]
    body = section.split("|", 1)[0]
    assert "Positive control" in body and "-0.2 [-0.3, -0.1]" in body and "Both intervals exclude 0" in body
    probe(easy, 0.5, base, 0.2)   # the shifted-colour run more style-sensitive: the other way, also a failure
    text = results_table.build(str(root), str(tmp_path / "RESULTS.md"), None)
    body = text[text.index("## Style bias of the encoder"):text.index("## CPU-scale")].split("|", 1)[0]
    assert "0.2 [0.1, 0.3]" in body and "conv and representation intervals exclude 0 the other way" in body
    assert "cannot bear a claim" in body and "Both intervals exclude 0" not in body
    probe(easy, 0.1, base, -0.2)
    rows = [line for line in section.splitlines() if line.startswith("| cartpole_balance | CPU")]
    assert len(rows) == 2 * 5 * 3   # two runs x five layers x (trained, initial, paired difference)
    assert any("| representation | trained | 0.1 [0, 0.2] |" in r for r in rows)
    pairs = [line for line in section.splitlines() if line.startswith("| cartpole_balance | ") and "minus" not in line
             and line.count("|") == 4 + len(results_table.PROBE_FIGURES) + 1]
    assert len(pairs) == 2 * 4
    assert "Not shown: probes of an earlier form" in section and "base/probe_20000.json" in section
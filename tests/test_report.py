"""The report is a pure function of the per-episode log: its numbers are recomputed from the JSONL."""

from __future__ import annotations

import csv
import random

import pytest

from any2policy.eval.pairings import parse_pairings
from any2policy.eval.records import EpisodeRecord, append_record, read_records
from any2policy.eval.report import summary_lines, write_report
from any2policy.eval.stats import wilson_interval


def _synthetic_log(path, seed=0):
    """A log with known outcomes: 3 policies x 19 pairings x 2 tasks (one stock, one family) x 5 seeds."""
    rng = random.Random(seed)
    truth = {}
    for policy, p_success in (("any2policy", 0.7), ("blind", 0.2), ("instruction-blind", 0.35)):
        pairings = parse_pairings("all") if policy == "any2policy" else parse_pairings("text:image")
        for pairing in pairings:
            for task, family in (("drawer-open", ""), ("reach-goal-red", "reach-goal")):
                for s in range(5):
                    ok = rng.random() < p_success
                    truth.setdefault((policy, pairing.name), []).append(ok)
                    append_record(path, EpisodeRecord(policy, task, family, pairing.name, 1000 + s, ok,
                                                      steps=rng.randint(20, 100), ret=rng.random()))
    return truth


def test_report_recomputed_from_log(tmp_path):
    log = tmp_path / "episodes.jsonl"
    truth = _synthetic_log(log)
    recs = read_records([log])
    paths = write_report(recs, tmp_path)
    rows = {(r["policy"], r["pairing"], r["scope"]): r for r in csv.DictReader(paths["csv"].read_text().splitlines())}
    blind = sum(truth[("blind", "text:image")]) / len(truth[("blind", "text:image")])
    for (policy, pairing), oks in truth.items():
        row = rows[(policy, pairing, "all")]
        assert int(row["n"]) == len(oks) and int(row["successes"]) == sum(oks)
        lo, hi = wilson_interval(sum(oks), len(oks))
        assert float(row["ci_low"]) == pytest.approx(lo, abs=1e-4)
        assert float(row["ci_high"]) == pytest.approx(hi, abs=1e-4)
        if policy == "any2policy":
            assert float(row["margin_vs_blind"]) == pytest.approx(sum(oks) / len(oks) - blind, abs=1e-4)
    # Stock and multi-goal tasks are reported separately and add up to `all`.
    for pairing in ("text:image", "audio:pointcloud"):
        n = sum(int(rows[("any2policy", pairing, s)]["successes"]) for s in ("stock", "multi-goal"))
        assert n == int(rows[("any2policy", pairing, "all")]["successes"])
    md = paths["md"].read_text()
    for title in ("Table 1 layout", "Table 4 layout", "multi-goal families", "Controls", "Text -> Image",
                  "Audio -> Point Cloud", "Video -> Video"):
        assert title in md
    assert paths["heatmap_any2policy_all"].stat().st_size > 1000
    assert paths["combinations_any2policy_all"].stat().st_size > 1000
    assert len(summary_lines(recs)) == 19 + 2


def test_report_follows_the_log(tmp_path):
    """Flip one episode in the log: the report changes by exactly that episode."""
    log = tmp_path / "episodes.jsonl"
    _synthetic_log(log, seed=1)
    recs = read_records([log])
    before = {(r["policy"], r["pairing"], r["scope"]): int(r["successes"])
              for r in csv.DictReader(write_report(recs, tmp_path / "a")["csv"].read_text().splitlines())}
    target = next(r for r in recs if r.policy == "any2policy" and r.pairing == "text:image" and not r.success)
    target.success = True
    after = {(r["policy"], r["pairing"], r["scope"]): int(r["successes"])
             for r in csv.DictReader(write_report(recs, tmp_path / "b")["csv"].read_text().splitlines())}
    changed = {k for k in before if before[k] != after[k]}
    assert changed == {("any2policy", "text:image", s) for s in ("all", target.group, f"task:{target.task}")}


def test_torn_last_line_is_ignored(tmp_path):
    log = tmp_path / "episodes.jsonl"
    append_record(log, EpisodeRecord("p", "t", "", "text:image", 1, True, 10, 1.0))
    with open(log, "a") as f:
        f.write('{"policy": "p", "task"')  # a kill mid-write
    assert len(read_records([log])) == 1
    # the resumed run appends after it: the fragment goes, no episode is lost and the log stays readable
    for seed in (2, 3):
        append_record(log, EpisodeRecord("p", "t", "", "text:image", seed, False, 10, 0.0))
    assert [r.seed for r in read_records([log])] == [1, 2, 3]


def _report_from_log(records, folder) -> str:
    """results.md as written from an episodes.jsonl holding `records`."""
    log = folder / "episodes.jsonl"
    for r in records:
        append_record(log, r)
    write_report(read_records([log]), folder)
    return (folder / "results.md").read_text()


def test_scene_use_counts_goals_reached_beyond_one_per_scene(tmp_path):
    """A policy that goes to one target per scene, whatever is asked, scores 0 beyond one per scene; one
    that follows the instruction reaches several goals of a scene. The table is in results.md."""
    from any2policy.eval.report import scene_use

    goals = ("reach-blue", "reach-green", "reach-yellow")
    records = []
    for seed in range(4):
        for i, task in enumerate(goals):
            # "ignores": always the target (seed % 3) -> success only on that goal; "follows": all but seed 0's
            records.append(EpisodeRecord("ignores", task, "reach-colors", "text:image", seed, i == seed % 3, 10, 0.0))
            records.append(EpisodeRecord("follows", task, "reach-colors", "text:image", seed, seed > 0, 10, 0.0))
    records.append(EpisodeRecord("follows", "drawer-open", "", "text:image", 0, True, 10, 0.0))  # stock: not counted
    use = scene_use(records)
    ign, fol = use[("ignores", "text:image", "reach-colors")], use[("follows", "text:image", "reach-colors")]
    assert (ign.episodes, ign.successes, ign.scenes, ign.scenes_won, ign.beyond_one) == (12, 4, 4, 4, 0)
    assert (fol.successes, fol.scenes_won, fol.beyond_one) == (9, 3, 6)
    assert len(use) == 2
    md = _report_from_log(records, tmp_path)
    assert "goals reached per scene" in md
    assert "| follows | text:image | reach-colors | 9/12 | 3/4 | 6 |" in md


def test_first_targets_are_counted_per_family_and_pairing(tmp_path):
    """The report counts the logged first targets; logs written before the field show '-'."""
    from any2policy.eval.report import scene_use

    firsts = ["named", "another", "another", "none"]
    records = [EpisodeRecord("p", "reach-blue", "reach-colors", "text:image", s, f == "named", 10, 0.0,
                             extra={"first_target": f}) for s, f in enumerate(firsts)]
    records += [EpisodeRecord("old", "reach-blue", "reach-colors", "text:image", 0, False, 10, 0.0)]
    use = scene_use(records)
    assert use[("p", "text:image", "reach-colors")].first == {"named": 1, "another": 2, "none": 1}
    md = _report_from_log(records, tmp_path)
    assert "| p | text:image | reach-colors | 1/4 | 1/4 | 0 | 1 / 2 / 1 |" in md
    assert "| old | text:image | reach-colors | 0/1 | 0/1 | 0 | - |" in md
    line = next(x for x in summary_lines(records) if x.startswith("p "))
    assert line.endswith("families, first target named/another/none: 1 / 2 / 1 (named in 1 of 3 reaching one); "
                         "scenes with a success 1/4, 0 beyond one per scene")
    assert "first target" not in next(x for x in summary_lines(records) if x.startswith("old "))


def test_a_control_run_on_several_pairings_counts_each_scene_once():
    """The same blind episode logged under three pairings is one scene: pooled, its n tripled and the
    margin's yardstick looked three times as sure."""
    from any2policy.eval.report import control_rates

    recs = [EpisodeRecord("blind", "drawer-open", "", pairing, seed, seed == 0, 10, 0.0)
            for pairing in ("text:image", "text:video", "text:pointcloud") for seed in range(4)]
    recs.append(EpisodeRecord("blind", "drawer-open", "", "text:image", 9, True, 10, 0.0))
    assert control_rates(recs)[("blind", "all")] == 2 / 5  # seeds 0..3 once each, plus seed 9


def test_cells_using_training_instruction_assets_are_listed(tmp_path):
    """A task without a held-out goal image is evaluated with a training one (flagged per episode):
    results.md says which cells mix them in; with none, no such section."""
    held = [EpisodeRecord("any2policy", "reach-blue", "reach-colors", "image_goal:image", s, False, 10, 0.0)
            for s in range(3)]
    seen = [EpisodeRecord("any2policy", "reach-blue", "reach-colors", "image_goal:image", 10 + s, False, 10, 0.0,
                          extra={"image_goal_split": "train"}) for s in range(2)]
    md = _report_from_log(held + seen, tmp_path / "a")
    assert "## Instructions seen in training" in md and "| any2policy | image_goal:image | image_goal | 2 of 5 |" in md
    assert "Instructions seen in training" not in _report_from_log(held, tmp_path / "b")


def test_margins_are_paired_on_the_scenes_both_were_run_on(tmp_path):
    """A control run on more seeds than the policy is compared on the shared ones: pooled, seeds the policy
    never saw moved its margin. A cell with episodes the control never ran says over how many it is."""
    from any2policy.eval.report import control_margins

    pol = [EpisodeRecord("any2policy", "drawer-open", "", "text:image", s, s < 2, 10, 0.0) for s in range(4)]
    # blind wins seeds 0 and 4-7: pooled 5/8 = 62 %, on the policy's seeds 0-3 only 1/4
    blind = [EpisodeRecord("blind", "drawer-open", "", "text:image", s, s == 0 or s >= 4, 10, 0.0) for s in range(8)]
    m = control_margins(pol + blind)[("any2policy", "text:image", "all", "blind")]
    assert (m.points, m.scenes) == (pytest.approx(2 / 4 - 1 / 4), 4)
    paths = write_report(pol + blind, tmp_path / "a")
    row = next(r for r in csv.DictReader(paths["csv"].read_text().splitlines())
               if (r["policy"], r["scope"]) == ("any2policy", "all"))
    assert float(row["margin_vs_blind"]) == pytest.approx(0.25) and row["margin_scenes_vs_blind"] == "4"
    assert row["margin_vs_instruction_blind"] == ""  # never run: no margin, not a margin over 0
    # its interval: the differences 0, +1, 0, 0 of the 4 shared scenes, resampled
    assert "50 [15-85] (+25 [+0, +75] vs blind)" in paths["md"].read_text()
    # the control ran on only seeds 0-1 of the policy's 0-3: margin over 2 of 4, and the cell says so
    md = _report_from_log(pol + blind[:2], tmp_path / "b")
    assert "50 [15-85] (+50 [+0, +100] vs blind on 2/4)" in md
    assert "| blind | all | 2/2 |" not in md and "| blind | all | 1/2 |" in md


def test_old_logs_read_and_swap_episodes_stay_out_of_the_cells(tmp_path):
    """A line written before the swap control and the training seed reads as an own-instruction episode of
    training seed 0; a swap episode of the same scene is another episode (resume) and counts in the swap
    gap only, never in a cell's success rate, its margins or its scene use."""
    import json

    from any2policy.eval.report import scene_use, summarise, swap_gaps

    log = tmp_path / "episodes.jsonl"
    log.write_text(json.dumps({"policy": "p", "task": "reach-blue", "family": "reach-colors", "pairing": "text:image",
                               "seed": 1, "success": True, "steps": 5, "return": 0.0}) + "\n")
    (old,) = read_records([log])
    assert (old.condition, old.instruction_task, old.train_seed, old.instructed) == ("own", "", 0, "reach-blue")
    append_record(log, EpisodeRecord("p", "reach-blue", "reach-colors", "text:image", 1, False, 100, 0.0,
                                     condition="swap", instruction_task="reach-green"))
    recs = read_records([log])
    assert len({r.key for r in recs}) == 2
    cell = summarise(recs)[("p", "text:image", "all")]
    assert (cell.n, cell.successes) == (1, 1) and scene_use(recs)[("p", "text:image", "reach-colors")].episodes == 1
    gap = swap_gaps(recs)[("p", "text:image", "family:reach-colors")]
    assert (gap.pairs, gap.own_successes, gap.swap_successes, gap.gap.estimate) == (1, 1, 0, 1.0)


def test_margins_pair_on_training_seeds_and_clustered_cells_show_the_bootstrap(tmp_path):
    """The policy at training seeds 0 and 1, the control at seed 0 only: the margin is over the seed-0
    episodes (`on 6/12`). A family cell (three goals a scene) pooling two seeds shows the bootstrap interval
    beside Wilson's; results.csv has both, the margins' intervals and the counts of seeds and units."""
    goals = ("reach-yellow", "reach-blue", "reach-green")
    pol = [EpisodeRecord("p", t, "reach-colors", "text:image", s, ts == 0, 10, 0.0, train_seed=ts)
           for ts in (0, 1) for s in (1, 2) for t in goals]
    blind = [EpisodeRecord("blind", t, "reach-colors", "text:image", s, False, 10, 0.0) for s in (1, 2) for t in goals]
    paths = write_report(pol + blind, tmp_path)
    md = paths["md"].read_text()
    row = next(r for r in csv.DictReader(paths["csv"].read_text().splitlines()) if (r["policy"], r["scope"]) == ("p", "all"))
    assert (row["train_seeds"], row["units"], row["margin_scenes_vs_blind"]) == ("2", "4", "6")
    assert float(row["margin_vs_blind"]) == 1.0 and float(row["margin_low_vs_blind"]) == 1.0
    # seed 0 all won, seed 1 all lost: resampling the seeds gives 0 %, 50 % or 100 %
    assert (float(row["boot_low"]), float(row["boot_high"])) == (0.0, 1.0)
    lo, hi = wilson_interval(6, 12)
    assert f"50 [{100 * lo:.0f}-{100 * hi:.0f}] {{0-100}} (+100 [+100, +100] vs blind on 6/12)" in md
    assert "bootstrap interval} where episodes share a test scene" in md

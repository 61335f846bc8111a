"""The accuracy matrix (issue 19): the generator covers the matrix and is reproducible, the scorer counts what
a reader would count by hand, and the quick matrix runs end to end with the bundled model."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from reco.geometry import AXES
from reco_monitor.accuracy import (COMBINED, KINDS, MatrixConfig, MatrixRun, changed_runs, format_matrix,
                                   generate_matrix, issue_goals, quick_config, run_matrix, score_matrix,
                                   select_cases, write_matrix)

ONE_SITE = MatrixConfig(sites=("intersection-a",), random_sites=0)


def test_the_generator_covers_every_axis_kind_and_magnitude_plus_calm_and_combined_cases():
    cases = generate_matrix(ONE_SITE, seed=3)
    cells = {(c.kind, c.axis, c.multiple) for c in cases if c.kind is not None}
    assert cells == {(k, a, m) for k in KINDS for a in AXES for m in (1.0, 3.0)}
    assert sum(c.cell == "calm" for c in cases) == 1
    assert {c.cell for c in cases if c.cell.startswith("combined")} == {f"combined {name}" for name in COMBINED}
    reference_end = ONE_SITE.duration_s / 4  # the tracker's reference window on a short log
    for case in cases:
        assert case.scenario.image_size == (480, 272)
        if case.kind is None:
            continue
        (truth,) = case.truth
        assert truth.axis == case.axis
        assert truth.source == case.kind
        assert truth.kind == ("transient" if case.kind == "jitter" else "persistent")
        assert abs(truth.amplitude) == pytest.approx(case.multiple * case.tolerances[case.axis], rel=1e-3)
        assert truth.start_s > reference_end


def test_the_combined_cases_carry_both_true_changes():
    cases = {c.cell: c for c in generate_matrix(ONE_SITE, seed=3)}
    pitch_tz = cases["combined pitch-then-tz"].truth
    assert [(t.kind, t.axis) for t in pitch_tz] == [("persistent", "pitch"), ("persistent", "tz")]
    assert pitch_tz[0].start_s < pitch_tz[1].start_s
    yaw_tx = cases["combined yaw-with-tx"].truth
    assert {(t.kind, t.axis) for t in yaw_tx} == {("persistent", "yaw"), ("persistent", "tx")}
    assert yaw_tx[0].start_s == yaw_tx[1].start_s
    burst, step = sorted(cases["combined step-in-burst"].truth, key=lambda t: t.kind, reverse=True)
    assert (burst.kind, step.kind) == ("transient", "persistent")
    assert burst.start_s < step.start_s < burst.end_s


def test_random_sites_span_the_issues_ranges_with_and_without_buildings_and_both_traffic_levels():
    config = MatrixConfig(sites=(), random_sites=4, cells=(("step", "yaw", 3.0),), calm=0, combined=())
    cases = generate_matrix(config, seed=11)
    assert len({c.site for c in cases}) == 4
    for case in cases:
        assert 4.0 <= case.site_info["height_m"] <= 12.0
        assert 6.0 <= case.site_info["depression_deg"] <= 20.0
    assert {c.site_info["buildings"] for c in cases} == {True, False}
    assert {c.site_info["traffic_per_lane"] for c in cases} == {config.light_traffic, config.heavy_traffic}


def test_every_second_random_site_stands_on_sloped_ground_and_the_flat_cases_stay_as_they_were(tmp_path):
    import dataclasses
    import re

    from reco_monitor.scenario import parse_scenario
    from reco_monitor.simulate import simulate

    config = MatrixConfig(sites=(), random_sites=4, cells=(("step", "yaw", 3.0),), calm=0, combined=())
    cases = generate_matrix(config, seed=11)
    breaks = {c.site: c.site_info["grade_break_m"] for c in cases}
    assert breaks["random-0"] is None and breaks["random-2"] is None
    assert 30.0 <= breaks["random-1"] <= 90.0 and 30.0 <= breaks["random-3"] <= 90.0
    all_flat = generate_matrix(dataclasses.replace(config, random_sloped_every=0), seed=11)
    flat = [c.scenario.text for c in cases if breaks[c.site] is None]
    assert flat == [c.scenario.text for c in all_flat if c.site in ("random-0", "random-2")]
    # the scenario file carries the profile, and the simulator renders it
    sloped = next(c for c in cases if c.site == "random-1")
    assert "ground = { breaks_m = [" in sloped.scenario.text
    text = re.sub(r"duration_s = .*", "duration_s = 0.2", re.sub(r"start_s = .*", "start_s = 0.1", sloped.scenario.text))
    simulate(parse_scenario(text, "sloped.toml"), tmp_path / "sloped.mcap")
    assert (tmp_path / "sloped.mcap").stat().st_size > 0


def test_the_matrix_is_the_same_for_a_seed_and_new_for_another():
    texts = [c.scenario.text for c in generate_matrix(ONE_SITE, seed=5)]
    assert texts == [c.scenario.text for c in generate_matrix(ONE_SITE, seed=5)]
    other = [c.scenario.text for c in generate_matrix(ONE_SITE, seed=6)]
    assert len(other) == len(texts)
    assert not set(other) & set(texts)


def episodes(*rows):
    return pd.DataFrame.from_records(
        [{"camera": "cam0", "kind": k, "axis": a, "region": "both", "start_s": s, "end_s": None, "peak": 0.0,
          "level": level} for k, a, s, level in rows],
        columns=["camera", "kind", "axis", "region", "start_s", "end_s", "peak", "level"])


@pytest.fixture()
def hand_scored():
    """The quick cases with episode lists made by hand: the yaw step found and measured 0.05 deg high, the
    pitch step read as height, the height step found with its blip as a transient, the yaw burst found but
    also raised as drift, the calm log quiet."""
    cases = {c.cell: c for c in generate_matrix(quick_config(), seed=7)}
    yaw, pitch, tz = (cases[f"step {a} 3x"].truth[0] for a in ("yaw", "pitch", "tz"))
    burst = cases["jitter yaw 3x"].truth[0]
    runs = [
        MatrixRun(cases["step yaw 3x"], "fused", episodes(("persistent", "yaw", yaw.start_s + 1.0,
                                                           yaw.amplitude + 0.05))),
        MatrixRun(cases["step pitch 3x"], "fused", episodes(("persistent", "tz", pitch.start_s, 0.2))),
        MatrixRun(cases["step tz 3x"], "fused", episodes(("transient", "tz", tz.start_s, 0.0),
                                                         ("persistent", "tz", tz.start_s - 0.5, tz.amplitude))),
        MatrixRun(cases["jitter yaw 3x"], "fused", episodes(("transient", "yaw", burst.start_s + 0.4, 0.0),
                                                            ("persistent", "yaw", burst.start_s + 1.0, 0.3))),
        MatrixRun(cases["calm"], "fused", episodes()),
    ]
    return score_matrix(runs, quick_config())


def confusion(score, kind):
    part = score.confusion[(score.confusion["kind"] == kind) & (score.confusion["logs"] > 0)]
    return {r["true_axis"]: {c: int(r[c]) for c in list(AXES) + ["none", "logs"] if r[c]} for _, r in part.iterrows()}


def test_the_confusion_matrices_count_logs_by_true_and_reported_axis(hand_scored):
    assert confusion(hand_scored, "persistent") == {
        "yaw": {"logs": 1, "yaw": 1},
        "pitch": {"logs": 1, "tz": 1},
        "tz": {"logs": 1, "tz": 1},
        "none": {"logs": 2, "yaw": 1, "none": 1},  # the burst raised as drift, the calm log quiet
    }
    assert confusion(hand_scored, "transient") == {
        "yaw": {"logs": 1, "yaw": 1},
        "none": {"logs": 4, "tz": 1, "none": 3},  # the height step's blip
    }


def test_the_cells_give_recall_false_episodes_level_and_onset_errors_and_the_goals(hand_scored):
    cells = hand_scored.cells.set_index("cell")
    assert cells.loc["step yaw 3x", "recall"] == 1.0
    assert cells.loc["step yaw 3x", "level_err_mean"] == pytest.approx(0.05, abs=1e-9)
    assert cells.loc["step yaw 3x", "onset_err_mean_s"] == pytest.approx(1.0, abs=1e-9)
    assert bool(cells.loc["step yaw 3x", "goal_met"])
    assert cells.loc["step pitch 3x", "recall"] == 0.0
    assert cells.loc["step pitch 3x", "false_persistent_other_axes"] == 1
    assert not bool(cells.loc["step pitch 3x", "goal_met"])
    assert cells.loc["step tz 3x", "onset_err_mean_s"] == pytest.approx(-0.5, abs=1e-9)
    assert cells.loc["jitter yaw 3x", "recall"] == 1.0
    assert cells.loc["jitter yaw 3x", "unmatched_persistent"] == 1
    assert not bool(cells.loc["jitter yaw 3x", "goal_met"])
    assert bool(cells.loc["calm", "goal_met"])
    why = hand_scored.runs.set_index("cell")["why"]
    assert "persistent pitch missed" in why["step pitch 3x"] and "false persistent tz" in why["step pitch 3x"]


def test_the_issue_goals_are_counted_from_the_runs(hand_scored):
    goals = issue_goals(hand_scored).set_index("goal")
    assert goals.loc["recall persistent 3x yaw", "value"] == 1.0 and goals.loc["recall persistent 3x yaw", "met"]
    assert goals.loc["recall persistent 3x pitch", "value"] == 0.0 and not goals.loc["recall persistent 3x pitch", "met"]
    # the pitch step read as tz and the burst read as a yaw drift: the persistent matrix's off-diagonal
    assert goals.loc["persistent on an axis that did not move", "value"] == 2
    # the height step's blip is a transient matched to no burst: 1 in 5 logs of 20 s = 6 per 10 min
    assert goals.loc["false transients per 10 min", "value"] == pytest.approx(6.0)
    assert not goals.loc["false transients per 10 min", "met"]
    assert goals.loc["recall burst 3x yaw", "value"] == 1.0
    assert goals.loc["calm logs with an episode", "value"] == 0


def test_onsets_more_than_a_second_early_and_levels_beyond_10_percent_miss_the_goal():
    cases = {c.cell: c for c in generate_matrix(quick_config(), seed=7)}
    yaw = cases["step yaw 3x"].truth[0]
    goal = quick_config().level_goal("yaw", yaw.amplitude)
    assert goal == pytest.approx(max(0.1, 0.1 * abs(yaw.amplitude)))
    runs = [MatrixRun(cases["step yaw 3x"], "fused", episodes(("persistent", "yaw", yaw.start_s - 1.5, yaw.amplitude))),
            MatrixRun(cases["step yaw 3x"], "reco", episodes(("persistent", "yaw", yaw.start_s + 4.5,
                                                              yaw.amplitude + 1.2 * goal)))]
    rows = score_matrix(runs, quick_config()).runs.set_index("estimator")
    assert "onset off by -1.5 s" in rows.loc["fused", "why"]
    assert "level off" in rows.loc["reco", "why"] and "onset" not in rows.loc["reco", "why"]


def test_a_log_with_two_true_axes_of_a_kind_stays_out_of_that_kinds_matrix():
    case = next(c for c in generate_matrix(ONE_SITE, seed=3) if c.cell == "combined pitch-then-tz")
    pitch, tz = case.truth
    score = score_matrix([MatrixRun(case, "fused", episodes(("persistent", "pitch", pitch.start_s, pitch.amplitude),
                                                            ("persistent", "tz", tz.start_s, tz.amplitude)))])
    assert confusion(score, "persistent") == {}
    assert confusion(score, "transient") == {"none": {"logs": 1, "none": 1}}
    assert score.cells.iloc[0]["recall"] == 1.0


def test_the_report_prints_and_writes_csv_and_json(hand_scored, tmp_path):
    text = format_matrix(hand_scored)
    assert "persistent episodes, true axis" in text and "step pitch 3x" in text
    paths = write_matrix(hand_scored, tmp_path, generate_matrix(quick_config(), seed=7))
    assert {p.name for p in paths} == {"accuracy_confusion.csv", "accuracy_cells.csv", "accuracy_runs.csv",
                                       "accuracy_goals.csv", "accuracy.json"}
    doc = json.loads((tmp_path / "accuracy.json").read_text())
    assert len(doc["runs"]) == 5 and len(doc["cases"]) == 5
    assert pd.read_csv(tmp_path / "accuracy_cells.csv")["cell"].tolist() == hand_scored.cells["cell"].tolist()


def test_a_subset_is_chosen_by_case_name_and_a_pattern_that_matches_nothing_is_refused():
    cases = generate_matrix(ONE_SITE, seed=3)
    chosen = select_cases(cases, ["step-t[yz]-3x", "calm"])
    assert [c.cell for c in chosen] == [c.cell for c in cases if c.cell in ("step ty 3x", "step tz 3x", "calm")]
    assert select_cases(cases, []) == cases
    with pytest.raises(ValueError, match="no case of this matrix matches 'random-7'"):
        select_cases(cases, ["calm", "random-7"])
    with pytest.raises(ValueError, match="not a regular expression"):
        select_cases(cases, ["step-(yaw"])


def test_runs_whose_goal_changed_since_an_earlier_table_are_named_fixed_or_broken(hand_scored):
    now = hand_scored.runs
    before = now.copy()
    yaw = before["case"].str.contains("step-yaw")
    calm = before["case"].str.contains("calm")
    assert now.loc[yaw, "goal"].all() and now.loc[calm, "goal"].all()
    before.loc[yaw, ["goal", "why"]] = [False, "persistent yaw missed"]  # it was missed then, is found now
    before.loc[calm, ["goal", "why"]] = [True, ""]
    now = now.copy()
    now.loc[calm, ["goal", "why"]] = [False, "false transient tz"]  # and the calm log broke
    changed = changed_runs(now, before.iloc[::-1])  # matched by name, not by row order
    assert changed.set_index("change")[["before", "after"]].to_dict("index") == {
        "fixed": {"before": "persistent yaw missed", "after": "ok"},
        "broken": {"before": "ok", "after": "false transient tz"}}
    assert changed_runs(now, before[~calm]).shape[0] == 1  # a run the earlier table lacks is left out
    with pytest.raises(ValueError, match="lacks the column"):
        changed_runs(now, before.drop(columns=["why"]))


def test_a_subsets_tables_are_written_beside_the_whole_matrixs(hand_scored, tmp_path):
    cases = generate_matrix(quick_config(), seed=7)
    write_matrix(hand_scored, tmp_path, cases)
    write_matrix(hand_scored, tmp_path, cases, stem="accuracy_only")
    assert {p.name for p in tmp_path.iterdir()} >= {"accuracy_runs.csv", "accuracy_only_runs.csv",
                                                    "accuracy.json", "accuracy_only.json"}
    with pytest.raises(ValueError, match="stem"):
        write_matrix(hand_scored, tmp_path, cases, stem="../elsewhere")


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    """``reco-monitor accuracy --quick --seed 7`` with the bundled model and the default (fused) estimator."""
    from click.testing import CliRunner

    from reco_monitor.cli import main

    out = tmp_path_factory.mktemp("accuracy") / "quick"
    result = CliRunner().invoke(main, ["accuracy", "--quick", "--seed", "7", "--out", str(out), "--quiet"])
    assert result.exit_code == 0, result.output
    return out, result.output


@pytest.mark.slow
def test_the_quick_matrix_runs_end_to_end_and_meets_the_issue_s_goals(quick_run):
    """Issue 19's bounds on the quick cells: every persistent change found on its axis alone, dated within
    [-1 s, +5 s], measured within max(0.1 deg, 10 %) / max(0.05 m, 10 %) (the height step too: it was read as
    -0.18 m plus a false pitch drift before the hypotheses of the homography); the burst found as transient
    with no drift; the calm log quiet; no persistent episode on an axis that did not move."""
    out, output = quick_run
    assert "persistent episodes, true axis" in output and "Issue 19's goals" in output
    cells = pd.read_csv(out / "accuracy_cells.csv").set_index("cell")
    for cell in ("step yaw 3x", "step pitch 3x", "step tz 3x", "jitter yaw 3x", "calm"):
        assert bool(cells.loc[cell, "goal_met"]), (cell, output)
    confusion = pd.read_csv(out / "accuracy_confusion.csv").set_index(["kind", "true_axis"])
    labels = list(AXES) + ["none"]
    for axis in ("yaw", "pitch", "tz"):
        row = confusion.loc[("persistent", axis), labels]
        assert row[axis] == 1 and row.sum() == 1, (axis, output)  # on its axis alone
    assert confusion.loc[("persistent", "none"), "none"] == 2  # the burst and the calm log raise no drift
    assert confusion.loc[("transient", "yaw"), "yaw"] == 1
    goals = pd.read_csv(out / "accuracy_goals.csv").set_index("goal")
    for goal in ("recall persistent 3x yaw", "recall persistent 3x pitch", "recall persistent 3x tz",
                 "persistent on an axis that did not move", "level within goal (share of found drifts)",
                 "onset within goal (share of found drifts)", "recall burst 3x yaw", "calm logs with an episode"):
        assert bool(goals.loc[goal, "met"]), (goal, output)


@pytest.mark.slow
def test_the_quick_matrix_raises_at_most_one_false_transient_per_ten_minutes(quick_run):
    """It raised one (height, on the pitch step's log) until tracked frames kept the held explanation
    (2026-12-23); the quick cells of seed 0 still raise one (reco_monitor/RESULTS.md, "Limits: the history of
    each")."""
    out, output = quick_run
    goals = pd.read_csv(out / "accuracy_goals.csv").set_index("goal")
    assert bool(goals.loc["false transients per 10 min", "met"]), output


def test_the_command_refuses_an_unknown_estimator_or_site_in_one_line(tmp_path):
    from click.testing import CliRunner

    from reco_monitor.cli import main

    result = CliRunner().invoke(main, ["accuracy", "--estimators", "magic", "--out", str(tmp_path)])
    assert result.exit_code == 1 and "--estimators: unknown magic" in result.output
    result = CliRunner().invoke(main, ["accuracy", "--sites", "nowhere", "--out", str(tmp_path)])
    assert result.exit_code == 1 and "unknown site 'nowhere'" in result.output


@pytest.mark.slow
def test_one_cell_again_gives_the_same_verdict_and_says_what_changed_since_the_whole_run(quick_run):
    from click.testing import CliRunner

    from reco_monitor.cli import main

    out, _ = quick_run
    args = ["accuracy", "--quick", "--seed", "7", "--out", str(out), "--quiet", "--only", "calm",
            "--against", str(out / "accuracy_runs.csv")]
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 0, result.output
    assert "0 fixed, 0 broken" in result.output
    runs = pd.read_csv(out / "accuracy_only_runs.csv")
    assert runs["case"].str.contains("calm").all() and len(runs) == 1
    assert len(pd.read_csv(out / "accuracy_runs.csv")) == 5  # the whole quick matrix's table is still there
    refused = CliRunner().invoke(main, ["accuracy", "--quick", "--out", str(out), "--only", "nowhere"])
    assert refused.exit_code == 1 and "no case of this matrix matches 'nowhere'" in refused.output


def test_an_earlier_table_that_is_not_a_runs_table_is_refused_before_anything_is_replayed(tmp_path):
    from click.testing import CliRunner

    from reco_monitor.cli import main

    cells = tmp_path / "accuracy_cells.csv"
    cells.write_text("estimator,cell,logs\nfused,calm,1\n")
    result = CliRunner().invoke(main, ["accuracy", "--quick", "--out", str(tmp_path / "out"), "--against",
                                       str(cells), "--checkpoint", str(tmp_path / "absent.pt")])
    # refused for the table, before the (missing) checkpoint is even looked at
    assert result.exit_code == 1, result.output
    assert f"{cells}: the earlier runs table lacks the column(s) case, goal, why" in result.output
    assert not (tmp_path / "out" / "logs").exists()


def test_repeats_draw_every_cell_afresh():
    cases = generate_matrix(MatrixConfig(sites=("junction-d",), random_sites=0, seeds=2, calm=1, combined=(),
                                         cells=(("ramp", "yaw", 3.0),)), seed=2)
    assert [c.cell for c in cases] == ["ramp yaw 3x", "calm", "ramp yaw 3x", "calm"]
    assert cases[0].scenario.seed != cases[2].scenario.seed


def test_sloped_sites_join_the_matrix_with_their_grade_break():
    cases = generate_matrix(MatrixConfig(sites=("intersection-a-sloped",), random_sites=0, calm=1, combined=(),
                                         cells=(("step", "tz", 3.0),)), seed=5)
    assert [c.cell for c in cases] == ["step tz 3x", "calm"]
    assert all('site = "intersection-a-sloped"' in c.scenario.text for c in cases)
    assert cases[0].site_info["grade_break_m"] == pytest.approx(35.0)
    flat = generate_matrix(MatrixConfig(sites=("intersection-a",), random_sites=0, calm=1, combined=(), cells=()), seed=5)
    assert flat[0].site_info["grade_break_m"] is None


@pytest.mark.slow
def test_logs_spread_over_worker_processes_give_the_runs_of_one_process_in_the_cases_order(tmp_path):
    config = MatrixConfig(cells=(("step", "yaw", 3.0),), sites=("intersection-a",), random_sites=0, calm=1,
                          combined=(), duration_s=16.0, fps=5.0)
    cases = generate_matrix(config, seed=3)
    one = run_matrix(cases, work_dir=tmp_path / "one", threads=1)
    two = run_matrix(cases, work_dir=tmp_path / "two", threads=1, workers=2)
    assert [r.case.name for r in two] == [c.name for c in cases] == [r.case.name for r in one]
    assert any(len(r.episodes) for r in one)  # the steps are found: the comparison is not of empty tables
    for a, b in zip(one, two):
        pd.testing.assert_frame_equal(a.episodes, b.episodes)
        assert a.tolerances == b.tolerances
    assert sorted(p.name for p in (tmp_path / "two" / "logs").glob("*.mcap")) == \
        sorted(p.name for p in (tmp_path / "one" / "logs").glob("*.mcap"))


@pytest.mark.parametrize("workers", ["1", "2"])
def test_a_bad_checkpoint_is_refused_in_one_line_before_anything_is_simulated(tmp_path, workers):
    from click.testing import CliRunner

    from reco_monitor.cli import main

    bad = tmp_path / "not-a-model.pt"
    bad.write_bytes(b"this is not a checkpoint")
    result = CliRunner().invoke(main, ["accuracy", "--quick", "--workers", workers, "--checkpoint", str(bad),
                                       "--out", str(tmp_path / "out"), "--quiet"])
    assert result.exit_code == 1 and "not-a-model.pt" in result.output, result.output
    assert len(result.output.strip().splitlines()) == 1
    assert not (tmp_path / "out" / "logs").exists()


def test_the_matrix_s_vibration_is_given_per_axis_in_display_units():
    config = MatrixConfig(noise_axes=("yaw", "tz"), noise_sigma=(0.02, 0.003))
    np.testing.assert_array_equal(config.noise_sigma_by_axis(), [0.0, 0.0, 0.02, 0.0, 0.0, 0.003])

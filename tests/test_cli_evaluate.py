"""`reco evaluate` end to end on the tiny model: the table, results.json, and a fixed validation split."""

import json

from click.testing import CliRunner

from reco.cli import main


def test_evaluate_prints_the_table_and_writes_results_on_a_chosen_split(tiny_checkpoint, tmp_path, monkeypatch):
    monkeypatch.setenv("HOME", str(tmp_path))  # the rendered split is cached under ~/.cache
    out = tmp_path / "results.json"
    args = ["evaluate", "--checkpoint", str(tiny_checkpoint), "--data", "synthetic:val:1234", "--limit", "4",
            "--perturb", "yaw", "--mean", "0,2", "--variant", "none", "--variant", "soft", "--markdown",
            "--precision", "fp32", "--out", str(out)]
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 0, result.output
    rows = [line for line in result.output.splitlines() if line.startswith("| none") or line.startswith("| soft")]
    assert len(rows) == 4  # two variants x two means
    payload = json.loads(out.read_text())
    assert payload["data"] == "synthetic:val:1234" and len(payload["settings"]) == 4
    assert {s["ap_rule"] for s in payload["settings"]} == {"devkit"}  # the published numbers' rule by default
    assert list((tmp_path / ".cache" / "reco-monitor").glob("val-*-1234-4-*.npz"))  # that split was rendered


def test_evaluate_refuses_a_split_seed_that_is_not_a_number(tiny_checkpoint):
    result = CliRunner().invoke(main, ["evaluate", "--checkpoint", str(tiny_checkpoint), "--data",
                                       "synthetic:val:abc", "--limit", "2"])
    assert result.exit_code != 0
    assert "whole number" in result.output and "Traceback" not in result.output


def test_evaluate_takes_the_exact_curve_rule_on_request(tiny_checkpoint, tmp_path, monkeypatch):
    monkeypatch.setenv("HOME", str(tmp_path))
    out = tmp_path / "results.json"
    args = ["evaluate", "--checkpoint", str(tiny_checkpoint), "--data", "synthetic:val:1234", "--limit", "2",
            "--perturb", "none", "--precision", "fp32", "--ap-rule", "exact-curve", "--out", str(out)]
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 0, result.output
    assert json.loads(out.read_text())["settings"][0]["ap_rule"] == "exact-curve"
    refused = CliRunner().invoke(main, [*args[:-4], "--ap-rule", "voc"])
    assert refused.exit_code != 0 and "Traceback" not in refused.output

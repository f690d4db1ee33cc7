import json

from attclf.cli import main as cli_main


def test_demo_command_runs_and_writes_its_outputs(tmp_path, capsys):
    out = tmp_path / "demo"
    assert cli_main(["demo", "--roads", "2", "--steps", "40", "--output", str(out)]) == 0
    summary = json.loads((out / "clf_qp_demo.json").read_text())
    assert (out / "clf_qp_demo.png").stat().st_size > 10_000
    assert len(summary["roads"]) == 2 and all(r["steps"] == 40 for r in summary["roads"])
    # Starting up to 1.5 m off centre, the CLF-QP brings the car back within the lane.
    assert summary["max_abs_d"] < 2.0
    assert "mean |d|" in capsys.readouterr().out


def test_cli_lists_subcommands_and_rejects_unknown(capsys):
    assert cli_main(["--help"]) == 0
    assert "demo" in capsys.readouterr().out
    assert cli_main(["no-such-command"]) == 2

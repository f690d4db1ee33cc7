import json

import numpy as np
import onnxruntime as ort
import pytest
import torch

from attclf.cli import main
from attclf.commands import export
from attclf.policies import BackboneConfig, HeadConfig, PolicyConfig, build_policy
from attclf.policies.checkpoint import save_checkpoint


def tiny_net(kind: str):
    torch.manual_seed(0)
    return build_policy(PolicyConfig(kind=kind, backbone=BackboneConfig(
        height=16, width=32, channels=(4, 4, 4, 4, 4), lstm_hidden=8, pool=(1, 2)), heads=HeadConfig(hidden=(16,))))


def test_export_writes_verified_graphs(tmp_path, capsys):
    """``attclf export`` end to end on a tiny att-CLF (state) checkpoint: both files, a report
    whose every runtime is within tolerance of the PyTorch policy, and files that load back
    and agree on a new state."""
    ckpt = tmp_path / "best.pt"
    save_checkpoint(ckpt, tiny_net("att_clf_state"))
    out = tmp_path / "exported"
    assert main(["export", str(ckpt), "--output", str(out), "--frames", "6", "--episode-steps", "3"]) == 0
    report = json.loads((out / "export.json").read_text())
    assert report["kind"] == "att_clf_state" and report["source"] == str(ckpt)
    assert report["code_version"]["attclf"]
    runtimes = {r["name"]: r for r in report["check"]["runtimes"]}
    assert set(runtimes) == {"pytorch policy", "onnxruntime", "torch.export (.pt2)", "step module (eager)"}
    assert report["check"]["frames_replayed"] == 6 and report["check"]["episodes"] == 2
    assert all(r["max_abs_diff"] <= 1e-5 for r in runtimes.values())
    batched = report["check"]["batched"]
    assert {(r["name"], r["batch"]) for r in batched} == {
        (n, b) for n in ("pytorch policy", "onnxruntime", "torch.export (.pt2)") for b in (1, 8, 64)}
    assert all(r["max_abs_diff"] <= 1e-5 and r["steps_per_s"] > 0 for r in batched)
    assert report["inputs"]["state"]["shape"] == ["B", 5] and report["outputs"]["u"]["shape"] == ["B", 2]
    assert "onnxruntime" in capsys.readouterr().out

    session = ort.InferenceSession(str(out / "policy.onnx"), providers=["CPUExecutionProvider"])
    program = torch.export.load(out / "policy.pt2").module()
    state = torch.tensor([[0.3, 0.05, 9.0, 0.02, 0.01], [-0.4, 0.0, 7.0, -0.05, -0.02], [0.0, 0.1, 8.0, 0.0, 0.0]])
    got = session.run(None, {"state": state.numpy()})[0]
    with torch.no_grad():
        ref = program(state)
    assert got.shape == (3, 2) and np.isfinite(got).all() and np.abs(got - ref.numpy()).max() <= 1e-5


def test_export_names_a_missing_checkpoint(tmp_path, capsys):
    with pytest.raises(ValueError, match="no checkpoint at .*none.pt"):
        export.main([str(tmp_path / "none.pt"), "--output", str(tmp_path / "out")])
    assert main(["export", str(tmp_path / "none.pt"), "--output", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "none.pt" in err


def test_export_rejects_a_bad_tolerance(tmp_path):
    with pytest.raises(ValueError, match="tolerance must be > 0"):
        export.main([str(tmp_path / "x.pt"), "--output", str(tmp_path / "out"), "--tolerance", "0"])

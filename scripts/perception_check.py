"""Does an image policy see the lane? On the validation split: attclf.experiments.perception.perception_quality
(corr/RMSE of d, mu, kappa; corr(d_hat, delta); corr with the estimate from a frozen image), for
V-E2E the frozen-image test on u_omega, for all a ridge probe of d from the LSTM features (fit on
train windows); optionally the closed-loop mean |d| over the first N held-out episodes.

usage: ATTCLF_DATA=runs/demo/data python scripts/perception_check.py NAME=CKPT [...] [--episodes N] [--steps S] [--out J]
"""
from __future__ import annotations

import argparse
import json
import os
import time

import torch

from attclf.data import SequenceDataset
from attclf.experiments.perception import perception_quality
from attclf.policies import policy_inputs
from attclf.policies.checkpoint import load_net

DATA = os.environ.get("ATTCLF_DATA", "runs/demo/data")
KIND_NAME = {"v_e2e": "v-e2e", "e2e_clf": "e2e-clf", "att_clf_image": "att-clf-image", "att_clf_state": "att-clf-state"}

def ve2e_quality(net, ds, max_windows=200):
    """V-E2E has no d head: frozen-image corr of u_omega, and corr(u_omega, delta)."""
    us, fr, dl = [], [], []
    fixed = ds[0]["image"][:1]
    with torch.inference_mode():
        for i in range(0, len(ds), max(1, len(ds) // max_windows)):
            it = ds[i]
            o = net(policy_inputs(net.kind, it["state"][None], it["image"][None]))
            f = net(policy_inputs(net.kind, it["state"][None], fixed.expand_as(it["image"])[None]))
            us.append(o.u[0, :, 1].double())
            fr.append(f.u[0, :, 1].double())
            dl.append(it["state"][:, 4].double())

    def c(a, b):
        return float(torch.corrcoef(torch.stack((torch.cat(a), torch.cat(b))))[0, 1])

    return {"u_omega": {"corr_frozen": c(us, fr), "corr_delta": c(us, dl)}}

def feats(net, ds, max_windows=200):
    F, D = [], []
    with torch.inference_mode():
        for i in range(0, len(ds), max(1, len(ds) // max_windows)):
            it = ds[i]
            f, _ = net.backbone(it["image"][None])
            F.append(f[0].double())
            D.append(it["state"][:, 1].double())
    return torch.cat(F), torch.cat(D)

def probe_d(net, tr, va):
    """Linear probe (ridge) of d from the LSTM features: fit on train windows, corr on val."""
    Xt, yt = feats(net, tr)
    Xv, yv = feats(net, va)
    mu, sd = Xt.mean(0), Xt.std(0).clamp(min=1e-6)
    A = torch.cat([(Xt - mu) / sd, torch.ones(len(Xt), 1, dtype=Xt.dtype)], 1)
    w = torch.linalg.solve(A.T @ A + 1e-2 * torch.eye(A.shape[1], dtype=A.dtype), A.T @ yt)
    pred = torch.cat([(Xv - mu) / sd, torch.ones(len(Xv), 1, dtype=Xv.dtype)], 1) @ w
    return float(torch.corrcoef(torch.stack((pred, yv)))[0, 1])

def main() -> None:
    torch.set_num_threads(1)
    ap = argparse.ArgumentParser()
    ap.add_argument("ckpts", nargs="+")
    ap.add_argument("--episodes", type=int, default=0)
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--out", default="")
    a = ap.parse_args()
    ds = SequenceDataset(DATA, split="val", seq_len=8)
    trs = SequenceDataset(DATA, split="train", seq_len=8)
    res = {}
    for entry in a.ckpts:
        name, path = entry.split("=", 1)
        net = load_net(path)
        q = {}
        if net.kind == "v_e2e":
            q.update(ve2e_quality(net, ds))
            print(f"{name:28s} V-E2E u_omega: corr(u_omega, u_omega frozen image) {q['u_omega']['corr_frozen']:.2f}, "
                  f"corr(u_omega, delta) {q['u_omega']['corr_delta']:.2f}", flush=True)
        if "d" in net.mlp.names:
            q.update(perception_quality(net, ds))
        q["probe_d_val_corr"] = probe_d(net, trs, ds)
        res[name] = {"kind": net.kind, "perception": q}
        if "d" in q:
            d = q["d"]
            print(f"{name:28s} corr(d) {d['corr']:.2f} rmse_d {d['rmse']:.3f} corr(mu) {q['mu']['corr']:.2f} "
                  f"corr(kappa) {q['kappa']['corr']:.2f} corr(d_hat,delta) {d['corr_delta']:.2f} frozen {d['corr_frozen']:.2f} probe(d) {q['probe_d_val_corr']:.2f}", flush=True)
        else:
            print(f"{name:28s} probe(d) {q['probe_d_val_corr']:.2f}", flush=True)
    if a.episodes:
        from attclf.evaluation import SuiteConfig, parse_controllers
        from attclf.evaluation.runner import evaluate_controllers
        suite = SuiteConfig(episodes=a.episodes, steps=a.steps, scenario="normal")
        for entry in a.ckpts:
            name, path = entry.split("=", 1)
            spec = parse_controllers([KIND_NAME[res[name]["kind"]]], [path])
            t0 = time.time()
            r = evaluate_controllers(spec, suite, workers=1, progress=False)
            c = next(iter(r["controllers"].values()))
            res[name]["closed_loop"] = {"mean_abs_d": c["mean_deviation_m"], "interventions_per_episode": c["interventions_per_episode"],
                                        "per_episode": [e["mean_abs_d"] for e in c["episodes"]]}
            print(f"{name:28s} closed loop {a.episodes}x{a.steps}: mean|d| {c['mean_deviation_m']:.3f} m, "
                  f"interventions/ep {c['interventions_per_episode']:.2f}, per-ep {[round(e['mean_abs_d'],3) for e in c['episodes']]} ({time.time()-t0:.0f}s)", flush=True)
    if a.out:
        with open(a.out, "w") as fh:
            json.dump(res, fh, indent=1)


if __name__ == "__main__":
    main()

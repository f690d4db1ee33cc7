"""Train one policy on the demo data with demo_preset() + overrides; prints the wall time.

usage: ATTCLF_DATA=runs/demo/data python scripts/train_variant.py OUT KIND [key=value ...]
keys: lr, epochs, seed, threads (default 1), warmup_steps, sensors (0/1: HeadConfig.sensors_to_estimates),
state_mean (nll/l2), nll (the state-loss weight). docs/policies.md, "Known problem".
"""
import json, os, sys, time
from dataclasses import replace
import torch
from attclf.train import demo_preset, fit, open_datasets

out, kind, *kv = sys.argv[1:]
o = dict(x.split("=", 1) for x in kv)
c = demo_preset()
heads = c.policy.heads
if "sensors" in o:
    heads = replace(heads, sensors_to_estimates=bool(int(o["sensors"])))
loss = c.loss
if "state_mean" in o:
    loss = replace(loss, state_mean=o["state_mean"])
if "nll" in o:
    loss = replace(loss, nll=float(o["nll"]))
c = replace(c, policy=replace(c.policy, kind=kind, heads=heads), loss=loss, data=os.environ.get("ATTCLF_DATA", "runs/demo/data"),
            output=out, threads=int(o.get("threads", 1)), progress=False,
            seed=int(o.get("seed", c.seed)), lr=float(o.get("lr", c.lr)), epochs=int(o.get("epochs", c.epochs)),
            warmup_steps=int(o.get("warmup_steps", c.warmup_steps)))
tr, va = open_datasets(c)
t0 = time.perf_counter()
r = fit(c, tr, va)
wall = time.perf_counter() - t0
print(json.dumps({"out": out, "kind": kind, "overrides": o, "wall_s": wall, "best_val": r.best_val,
                  "mean_scale": r.net and json.load(open(f"{out}/config.json"))["loss"]["mean_scale"],
                  "epochs_train_s": [h["train_s"] for h in r.history]}))

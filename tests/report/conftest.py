"""The fake run folder the report tests read: crafted results of every method (3 training seeds
x 3 episodes, normal and sun glare), training histories, figures and notes."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from attclf.report import write_report

# Our numbers for the fake run: the image-based order holds, the state-based one fails
# (att-CLF (state) worse than CLF), UP helps under glare.
DEV = {"nmpc": 0.012, "clf": 0.140, "att-clf-state": 0.160, "v-e2e": 0.50, "e2e-clf": 0.30, "e2e-clf-uref": 0.25,
       "att-clf-image": 0.20, "att-clf-image+up": 0.19, "e2e-clf+oracle": 0.11, "e2e-clf-uref+oracle": 0.09,
       "att-clf-image+oracle": 0.08}
MS = {"nmpc": 41.3, "clf": 0.412, "att-clf-state": 1.87, "v-e2e": 1.2, "e2e-clf": 3.3, "e2e-clf-uref": 3.4,
      "att-clf-image": 3.4, "att-clf-image+up": 12.5, "e2e-clf+oracle": 3.3, "e2e-clf-uref+oracle": 3.4,
      "att-clf-image+oracle": 3.5}
OBS = {"nmpc": "state", "clf": "state", "att-clf-state": "state"}


def fake_controller(name: str, dev: float, interventions: float, tv: float, seed0: int = 1000) -> dict:
    lam = np.linspace(0, 2, 41)
    p = 1 - np.exp(-lam / dev)
    eps = [{"seed": seed0 + i, "mean_abs_d": dev * (1 + 0.1 * (i - 1)), "max_abs_d": 3 * dev,
            "interventions": int(round(interventions)) + (i % 2), "steps": 300} for i in range(3)]
    return {"observation": OBS.get(name, "image"), "mean_deviation_m": dev, "mean_deviation_until_exit_m": 0.9 * dev,
            "interventions_per_episode": interventions, "off_lane_rate": 0.02,
            "inference_ms_median": MS[name], "inference_ms_p95": 1.3 * MS[name],
            "deviation_curve": {"lambda_m": lam.tolist(), "p": p.tolist()},
            "deviation_auc": float(np.sum((p[1:] + p[:-1]) * np.diff(lam)) / 2 / 2.0),
            "smoothness": {"mean_abs_du_omega": 0.05 * tv, "mean_abs_du_a": 0.1, "steering_tv": tv},
            "episodes": eps}


def fake_suite(scenario: str) -> dict:
    return {"name": "heldout-v1", "episodes": 3, "seed": 1000, "steps": 300, "dt": 0.1, "scenario": scenario,
            "versions": {"attclf": "0.1.0", "torch": "2.13.0", "machine": "2-core CPU"}}


# Further training seeds of a learned method: every episode of seed k scaled by SPREAD[k] (their
# mean is 1, so a method's mean over seeds is its DEV), interventions unchanged.
SPREAD = (1.0, 1.01, 0.99)


def with_seeds(controllers: dict, seeds: int) -> dict:
    """``controllers`` plus ``name@k`` (k < seeds) for every learned one, as ``attclf reproduce --seeds`` names them."""
    out = dict(controllers)
    for name, c in controllers.items():
        if name in OBS and name != "att-clf-state":
            continue
        for k in range(1, seeds):
            ck = json.loads(json.dumps(c))
            for ep in ck["episodes"]:
                ep["mean_abs_d"] *= SPREAD[k]
            ck["mean_deviation_m"] *= SPREAD[k]
            out[f"{name}@{k}"] = ck
    return out


def variants_of(results: dict, name: str) -> list[dict]:
    """The controllers of method ``name`` for every training seed."""
    return [c for n, c in results["controllers"].items() if n == name or n.startswith(f"{name}@")]


def fake_results(seeds: int = 3) -> dict:
    return {"suite": fake_suite("normal"), "controllers": with_seeds(
        {n: fake_controller(n, d, 1.0 if "att" in n else 3.0, 2.0) for n, d in DEV.items()}, seeds)}


def fake_glare(seeds: int = 3) -> dict:
    c = {"v-e2e": fake_controller("v-e2e", 0.9, 5.0, 6.0),
         "att-clf-image": fake_controller("att-clf-image", 0.7, 2.0, 5.0),
         "att-clf-image+up": fake_controller("att-clf-image+up", 0.5, 1.0, 3.0)}
    return {"suite": fake_suite("sun-glare"), "controllers": with_seeds(c, seeds)}


def _png(path: Path, color: tuple[int, int, int]) -> None:
    import imageio.v3 as iio

    img = np.zeros((60, 100, 3), np.uint8)
    img[:] = color
    img[20:40, 30:70] = 255
    path.parent.mkdir(parents=True, exist_ok=True)
    iio.imwrite(path, img)


def make_fake_run(root: Path) -> Path:
    """Write a complete fake run folder at ``root``."""
    root.mkdir(parents=True)
    (root / "results.json").write_text(json.dumps(fake_results()))
    (root / "results_sun-glare.json").write_text(json.dumps(fake_glare()))
    for kind in ("att_clf_state", "v_e2e", "e2e_clf", "e2e_clf_uref", "att_clf_image"):
        d = root / "train" / kind
        d.mkdir(parents=True)
        lines = ["epoch,step,train_loss,val_loss,train_control,val_control"]
        lines += [f"{e},{10 * e},{1 / e},{1.2 / e},{0.5 / e},{0.6 / e}" for e in range(1, 6)]
        (d / "history.csv").write_text("\n".join(lines) + "\n")
    _png(root / "attention_profile.png", (40, 90, 160))
    _png(root / "attention_profile_state.png", (40, 90, 160))
    _png(root / "uncertainty_density.png", (160, 90, 40))
    _png(root / "frames" / "v-e2e_0000.png", (30, 120, 30))
    _png(root / "frames" / "att-clf-image_0000.png", (90, 90, 90))
    import imageio.v3 as iio

    (root / "drives").mkdir()
    iio.imwrite(root / "drives" / "att-clf-image.gif",
                np.stack([np.full((40, 60, 3), 40 * i, np.uint8) for i in range(4)]), loop=0)
    (root / "notes.md").write_text("# Findings\n\nThe **state** order fails: see `claims.md`.\n\n"
                                   "- item one\n- item <b>two</b>\n")
    return root


@pytest.fixture
def run_dir(tmp_path: Path) -> Path:
    """A complete fake run folder."""
    return make_fake_run(tmp_path / "demo")


@pytest.fixture(scope="module")
def written(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A complete fake run folder with its report written once (drawing the figures is the slow
    part of these tests); tests that use it only read it."""
    root = make_fake_run(tmp_path_factory.mktemp("written") / "demo")
    write_report(root)
    return root

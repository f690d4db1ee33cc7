"""``attclf reproduce``: data, training, evaluation and the report in one resumable run.

Stages, in order, each recorded in ``<output>/stages.json`` when it finishes so an
interrupted run picks up where it stopped (and the stages themselves resume: dataset chunks,
training epochs, evaluation episodes):

1. ``data``        NMPC-labelled guided dataset (``attclf generate``)
2. ``train-<kind>`` the four policies (``attclf train``)
3. ``eval-normal``  all seven methods on the held-out suite (``results.json``)
4. ``eval-glare``   the robustness study under sun glare (``results_sun-glare.json``)
5. ``figures``      attention profile, uncertainty density, sample frames, drive GIFs
6. ``report``       tables, figures and ``report.html``
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Callable, Literal

import numpy as np
import torch

from attclf.config import add_dataclass_args, dataclass_from_args

# Policy kinds (attclf.policies) and the evaluation's controller names for them.
from attclf.evaluation.registry import POLICY_KINDS as KINDS, controller_name  # noqa: E402
NORMAL_METHODS = ("nmpc", "clf", "att-clf-state", "v-e2e", "e2e-clf", "att-clf-image", "att-clf-image+up")
GLARE_METHODS = ("v-e2e", "att-clf-image", "att-clf-image+up")


@dataclass(frozen=True)
class ReproduceConfig:
    """One reproduction of the paper's results on our simulator.

    Attributes:
        preset: ``demo`` (about 16 minutes on a 2-core CPU), ``paper`` (the paper's scale) or
            ``tiny`` (a smoke run of every stage in about a minute; tests).
        output: run folder (default ``runs/<preset>``).
        episodes: held-out evaluation episodes per method and scenario (0: the preset's).
        steps: steps per evaluation episode.
        workers: worker processes for data generation and evaluation.
        uncertainty_samples: state samples of uncertainty propagation (the ``+up`` method).
        train_epochs: training epochs per policy (0: the preset's).
        drive_steps: steps of each saved drive video (0: no videos).
        seed: seed of the training runs.
    """

    preset: Literal["demo", "paper", "tiny"] = "demo"
    output: str = ""
    episodes: int = 0
    steps: int = 300
    workers: int = 2
    uncertainty_samples: int = 50
    train_epochs: int = 0
    drive_steps: int = 150
    seed: int = 0

    def __post_init__(self) -> None:
        if self.preset not in ("demo", "paper", "tiny"):
            raise ValueError(f"ReproduceConfig.preset must be demo, paper or tiny, got {self.preset!r}")
        for name in ("episodes", "train_epochs", "drive_steps"):
            if getattr(self, name) < 0:
                raise ValueError(f"ReproduceConfig.{name} must be >= 0, got {getattr(self, name)!r}")
        if self.steps < 1 or self.workers < 0 or self.uncertainty_samples < 2:
            raise ValueError(f"ReproduceConfig needs steps >= 1, workers >= 0, uncertainty_samples >= 2; got "
                             f"{self.steps}, {self.workers}, {self.uncertainty_samples}")

    @property
    def run_dir(self) -> Path:
        return Path(self.output or f"runs/{self.preset}")

    @property
    def suite_steps(self) -> int:
        return 20 if self.preset == "tiny" else self.steps

    @property
    def suite_episodes(self) -> int:
        return self.episodes or {"demo": 10, "paper": 100, "tiny": 2}[self.preset]


class Stages:
    """Which stages of a run folder are finished, persisted in ``stages.json``."""

    def __init__(self, run_dir: Path, config: ReproduceConfig) -> None:
        self.path = run_dir / "stages.json"
        run_dir.mkdir(parents=True, exist_ok=True)
        state = {"config": asdict(config), "done": {}}
        if self.path.exists():
            try:
                state = json.loads(self.path.read_text())
            except json.JSONDecodeError as exc:
                raise ValueError(f"{self.path} is corrupted ({exc}); delete it to rerun every stage") from exc
            if state.get("config") != asdict(config):
                raise ValueError(f"{run_dir} holds a run with another config ({state.get('config')}); "
                                 "use another --output or delete the folder")
        self.state = state

    def done(self, name: str) -> bool:
        return name in self.state["done"]

    def run(self, name: str, fn: Callable[[], dict | None]) -> None:
        if self.done(name):
            print(f"[reproduce] {name}: done earlier, skipped")
            return
        print(f"[reproduce] {name} ...", flush=True)
        t0 = time.perf_counter()
        info = fn() or {}
        self.state["done"][name] = {"seconds": round(time.perf_counter() - t0, 1), **info}
        tmp = self.path.with_suffix(".tmp")
        tmp.write_text(json.dumps(self.state, indent=2))
        tmp.replace(self.path)
        print(f"[reproduce] {name}: {self.state['done'][name]['seconds']} s", flush=True)


# ------------------------------------------------------------------------------ stages


def stage_data(cfg: ReproduceConfig) -> dict:
    from attclf.data import PRESETS, generate

    gen_cfg = replace(PRESETS[cfg.preset](), output=str(cfg.run_dir / "data"), workers=max(cfg.workers, 1))
    if cfg.preset == "tiny":  # the evaluation's camera: policies see the same frames in both
        gen_cfg = replace(gen_cfg, height=64, width=160, episodes=8, split=(0.5, 0.5, 0.0), progress=False)
    summary = generate(gen_cfg)
    return {k: v for k, v in asdict(summary).items() if isinstance(v, (int, float, str))}


def train_config(cfg: ReproduceConfig, kind: str):
    from attclf.training import PRESETS

    if cfg.preset == "tiny":  # two optimizer steps
        base = replace(PRESETS["demo"](), epochs=1, max_batches=2, seq_len=4, batch_size=2, warmup_steps=2,
                       progress=False)
    else:
        base = PRESETS[cfg.preset]()
    out = cfg.run_dir / "train" / kind
    t = replace(base, policy=replace(base.policy, kind=kind), data=str(cfg.run_dir / "data"), output=str(out),
                seed=cfg.seed, resume=(out / "last.pt").exists())
    return replace(t, epochs=cfg.train_epochs) if cfg.train_epochs else t


def stage_train(cfg: ReproduceConfig, kind: str) -> dict:
    from attclf.training import fit, open_datasets

    t = train_config(cfg, kind)
    train_set, val_set = open_datasets(t)
    result = fit(t, train_set, val_set)
    return {"best_val": result.best_val, "epochs": len(result.history),
            "samples_per_s": float(np.mean([h["samples_per_s"] for h in result.history]))}


def checkpoints(cfg: ReproduceConfig, methods: tuple[str, ...]) -> list[str]:
    """``NAME=PATH`` for the learned controllers among ``methods`` (``+up`` shares its base's)."""
    bases = {m.split("+")[0] for m in methods}
    return [f"{controller_name(k)}={cfg.run_dir / 'train' / k / 'best.pt'}" for k in KINDS if controller_name(k) in bases]


def stage_evaluate(cfg: ReproduceConfig, scenario: str, methods: tuple[str, ...], output: Path) -> dict:
    from attclf.evaluation import EvaluateConfig, SuiteConfig, evaluate, format_table, parse_controllers

    specs = parse_controllers(list(methods), checkpoints(cfg, methods), uncertainty_samples=cfg.uncertainty_samples)
    suite = SuiteConfig(episodes=cfg.suite_episodes, steps=cfg.suite_steps, scenario=scenario)
    results = evaluate(specs, suite, EvaluateConfig(output=str(output), workers=cfg.workers, record_episodes=2,
                                                     uncertainty=cfg.uncertainty_samples))
    print(format_table(results))
    return {"methods": len(methods), "episodes": suite.episodes}


def stage_figures(cfg: ReproduceConfig) -> dict:
    from attclf.data import SequenceDataset
    from attclf.drive import drive
    from attclf.evaluation import parse_controllers
    from attclf.policies.attention import attention_profile, plot_attention_profile
    from attclf.policies.checkpoint import load_net
    from attclf.sim.contact_sheet import ContactSheetConfig, make_sheet

    run = cfg.run_dir
    nets = {k: load_net(run / "train" / k / "best.pt") for k in ("att_clf_state", "e2e_clf", "att_clf_image")}
    net = nets["att_clf_image"]
    val = SequenceDataset(run / "data", split="val", seq_len=train_config(cfg, "att_clf_image").seq_len)
    plot_attention_profile(attention_profile(net, val), run / "attention_profile.png",
                           title="att-CLF (image): attention against lateral offset d (validation set)")
    plot_attention_profile(attention_profile(nets["att_clf_state"], val),
                           run / "attention_profile_state.png",
                           title="att-CLF (state): attention against lateral offset d (validation set)")
    _uncertainty_figure(net, val, run / "uncertainty_density.png", cfg.uncertainty_samples)
    perception = {k: perception_quality(nets[k], val) for k in ("e2e_clf", "att_clf_image")}
    (run / "notes.md").write_text(notes(perception))

    frames = run / "frames"
    frames.mkdir(exist_ok=True)
    import imageio.v3 as iio

    for scenario, glare_rows in (("normal", 0), ("sun-glare", 2)):
        sheet, _ = make_sheet(ContactSheetConfig(rows=2, cols=4, glare_rows=glare_rows, seed=1_000_000))
        iio.imwrite(frames / f"{scenario}.png", sheet)
    videos = 0
    if cfg.drive_steps:
        drives = run / "drives"
        drives.mkdir(exist_ok=True)
        names = ("clf", "v-e2e", "att-clf-image")
        specs = parse_controllers(list(names), checkpoints(cfg, names))
        for spec in specs:
            drive(spec, steps=cfg.drive_steps, path=drives / f"{spec.name}.gif")
            videos += 1
    return {"videos": videos}


def perception_quality(net, dataset, max_windows: int = 200) -> dict[str, dict[str, float]]:
    """How well an image policy's state heads see the road: correlation and RMSE of the
    estimated ``d, mu, kappa`` against the truth over (up to ``max_windows``) windows.

    Also two shortcut detectors for ``d``: its correlation with the steering sensor
    ``delta`` (which the heads also get), and with the estimate the same windows give when
    every image is replaced by one fixed frame (``frozen``; near 1 means the image does not
    move the estimate at all).
    """
    from attclf.policies import policy_inputs

    keys = ("d", "mu", "kappa", "frozen_d", "delta")
    est, true = {k: [] for k in keys}, {k: [] for k in ("d", "mu", "kappa", "delta")}
    cols = {"d": 1, "mu": 2, "kappa": 5, "delta": 4}
    fixed = dataset[0]["image"][:1]
    with torch.inference_mode():
        for i in range(0, len(dataset), max(1, len(dataset) // max_windows)):
            item = dataset[i]
            heads, _ = net.heads(policy_inputs(net.kind, item["state"][None], item["image"][None]), None)
            frozen, _ = net.heads(policy_inputs(net.kind, item["state"][None], fixed.expand_as(item["image"])[None]), None)
            for k in ("d", "mu", "kappa"):
                est[k].append(getattr(heads, f"{k}_mean")[0].double())
            est["frozen_d"].append(frozen.d_mean[0].double())
            for k in true:
                true[k].append(item["state"][:, cols[k]].double())

    def corr(a: torch.Tensor, b: torch.Tensor) -> float:
        return float(torch.corrcoef(torch.stack((a, b)))[0, 1]) if a.std() > 0 and b.std() > 0 else 0.0

    out = {}
    for k in ("d", "mu", "kappa"):
        e, x = torch.cat(est[k]), torch.cat(true[k])
        out[k] = {"corr": corr(e, x), "rmse": float((e - x).pow(2).mean().sqrt()), "std": float(x.std())}
    d_hat = torch.cat(est["d"])
    out["d"]["corr_delta"] = corr(d_hat, torch.cat(true["delta"]))
    out["d"]["corr_frozen"] = corr(d_hat, torch.cat(est["frozen_d"]))
    return out


def notes(perception: dict[str, dict[str, dict[str, float]]]) -> str:
    """``notes.md`` for the report: what to keep in mind when reading this run's numbers."""
    lines = ["**Reading this run**", "",
             "Perception of the image policies on the validation set (estimate vs truth):", "",
             "| policy | corr(d) | RMSE d [m] | corr(mu) | RMSE mu [rad] | corr(kappa) | corr(d_hat, delta) "
             "| corr(d_hat, d_hat with a frozen image) |", "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for kind, q in perception.items():
        lines.append(f"| {controller_name(kind)} | {q['d']['corr']:.2f} | {q['d']['rmse']:.3f} | {q['mu']['corr']:.2f} | "
                     f"{q['mu']['rmse']:.3f} | {q['kappa']['corr']:.2f} | {q['d'].get('corr_delta', float('nan')):.2f} | "
                     f"{q['d'].get('corr_frozen', float('nan')):.2f} |")
    lines.append("")
    shortcut = [controller_name(k) for k, q in perception.items() if q["d"].get("corr_frozen", 0.0) > 0.8]
    if shortcut:
        lines += [f"- {', '.join(shortcut)}: replacing every image by one fixed frame barely changes the d "
                  "estimate (last column): the heads read d from the steering sensor delta, not from the "
                  "image (docs/policies.md, 'Known problem').", ""]
    blind = [controller_name(k) for k, q in perception.items() if q["d"]["corr"] < 0.5]
    if blind:
        lines += [f"- {', '.join(blind)} did not learn to see the lane (corr(d) < 0.5): at this scale the "
                  "image-based comparisons rank policies that cannot perceive, and say nothing for or "
                  "against stability attention. The `paper` preset (200k frames, 30 epochs) is the test "
                  "of those claims.", ""]
    lines += ["- On a curve the paper's lane-keeping CLF has no zero: steady cornering needs mu = -beta, so "
              "V >= c1 beta^2 and the QP's slack absorbs it (tests/test_clf.py).",
              "- Inference times are one CPU thread of a 2-core machine; the paper's are a 2080Ti GPU.",
              "- The paper's interventions and glare numbers are from its real car; ours from the simulator."]
    return "\n".join(lines) + "\n"


def _uncertainty_figure(net, dataset, path: Path, samples: int) -> None:
    """The paper's Fig. 4b on one validation frame: the frame with the widest d estimate."""
    from attclf.policies import policy_inputs
    from attclf.uncertainty import UncertaintyConfig, plot_propagation, propagate

    best, best_var = None, -np.inf
    with torch.inference_mode():
        for i in range(0, len(dataset), max(1, len(dataset) // 32)):
            item = dataset[i]
            heads, _ = net.heads(policy_inputs(net.kind, item["state"][None], item["image"][None]), None)
            var = float(heads.d_logvar[0, -1])
            if var > best_var:
                best, best_var = heads, var
    # Head outputs are (1, T, ...): the last frame of the window.
    h = {k: v[0, -1].double() for k, v in vars(best).items() if isinstance(v, torch.Tensor)}
    mean = torch.stack([h["d_mean"], h["mu_mean"], h["kappa_mean"]])
    log_var = torch.stack([h["d_logvar"], h["mu_logvar"], h["kappa_logvar"]])
    c = net.config.clf
    result = propagate(mean, log_var, *(float(h[k]) for k in ("v", "delta", "k1", "k2", "c1")), h["u_ref"],
                       UncertaintyConfig(num_samples=max(samples, 100)), torch.Generator().manual_seed(0),
                       eps=c.eps, H=(c.H_a, c.H_omega), slack_weight=c.slack_weight, params=net.config.vehicle)
    plot_propagation(result, path)


def stage_report(cfg: ReproduceConfig) -> dict:
    from attclf.report import table1_text, write_report

    path = write_report(cfg.run_dir)
    print(table1_text(cfg.run_dir))
    print(f"report: {path}")
    return {"report": str(path)}


def run(cfg: ReproduceConfig) -> Path:
    torch.set_num_threads(1)
    run_dir = cfg.run_dir
    stages = Stages(run_dir, cfg)
    t0 = time.perf_counter()
    stages.run("data", lambda: stage_data(cfg))
    for kind in KINDS:
        stages.run(f"train-{kind}", lambda kind=kind: stage_train(cfg, kind))
    stages.run("eval-normal", lambda: stage_evaluate(cfg, "normal", NORMAL_METHODS, run_dir / "results.json"))
    stages.run("eval-glare", lambda: stage_evaluate(cfg, "sun-glare", GLARE_METHODS,
                                                    run_dir / "results_sun-glare.json"))
    stages.run("figures", lambda: stage_figures(cfg))
    stages.run("report", lambda: stage_report(cfg))
    print(f"[reproduce] finished in {time.perf_counter() - t0:.0f} s (this invocation); report: "
          f"{run_dir / 'report.html'}")
    return run_dir / "report.html"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="attclf reproduce", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    add_dataclass_args(parser, ReproduceConfig)
    cfg = dataclass_from_args(parser.parse_args(argv), ReproduceConfig)
    run(cfg)
    return 0

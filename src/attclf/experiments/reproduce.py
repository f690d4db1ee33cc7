"""``attclf reproduce``: data, training, evaluation and the report in one resumable run.

Stages, in order, each recorded in ``<output>/stages.json`` when it finishes so an
interrupted run picks up where it stopped (and the stages themselves resume: dataset chunks,
training epochs, evaluation episodes):

1. ``data``         NMPC-labelled guided dataset (``attclf generate``)
   ``perception-data`` perception frames rendered without the expert (``--perception pretrained``)
   ``perception[@k]`` the perception stage of training seed k, shared by every image policy of
   that seed, side by side with the ``att_clf_state`` trainings (which need no images; they run
   in this step with ``--perception none`` too, so each seed's teacher exists before its student)
2. ``train-<kind>`` the learned policies (``attclf train``), ``train-<kind>@k`` for the k-th
   further training seed; one torch thread each, ``workers`` of them side by side
3. ``eval-normal``  all methods (every seed) on the held-out suite (``results.json``), with the
   modular row ``att-clf-state+perception`` (each seed's perception stage into its state policy)
   when the run has perception stages
4. ``eval-glare``   the robustness study under sun glare (``results_sun-glare.json``)
5. ``figures``      attention profile, uncertainty density, sample frames, drive GIFs
6. ``report``       tables, figures and ``report.html``

The ``obstacles`` preset trains its own policies on obstacle data and runs
:mod:`attclf.experiments.obstacles`'s stages in place of 3-5.

Every sub-config (data, training, suites, controllers) is built and validated before the run
folder is touched; the folder is locked for the run.
"""

from __future__ import annotations

import functools
import time
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np

from attclf import atomic
from attclf.experiments.config import GLARE_METHODS, OBSTACLE_METHODS, ReproduceConfig
from attclf.experiments.plan import (
    controller_specs,
    data_config,
    make_plan,
    perception_checkpoint,
    perception_config,
    perception_data_config,
    perception_threads,
    suite_config,
    train_config,
    train_dir,
)
from attclf.experiments.stages import Stages
from attclf.experiments.threads import torch_threads
from attclf.methods import (
    IMAGE_KINDS,
    controller_name,
    seeded,
)
from attclf.runlock import run_lock


def _perception_task(task: tuple) -> dict:
    t0 = time.perf_counter()
    if task[0] == "perception":
        from attclf.training.perception import train_perception

        record = train_perception(perception_config(task[1], task[2], task[3]))
        info = {"train_s": record["train_s"], "load_s": record["load_s"], "steps": record["steps"],
                **{f"val_rmse_{q}": record["val_expert"]["all"][q] for q in ("d", "mu", "kappa")}}
    else:
        info = stage_train(task[1], task[2], task[3], progress=False)
    return {"seconds": round(time.perf_counter() - t0, 1), **info}


def _task_stage(task: tuple) -> str:
    return seeded("perception", task[2]) if task[0] == "perception" else f"train-{seeded(task[2], task[3])}"


def stage_perception_all(cfg: ReproduceConfig, stages: Stages) -> None:
    """``perception-data``, then every seed's ``perception[@k]`` stage, side by side on the
    workers with the ``train-att_clf_state[@k]`` stages (the one policy that needs no encoder).

    The state trainings run here, before any image policy, with ``--perception none`` too: the
    image att-CLF of seed k may be taught by ``att_clf_state@k`` (``cfg.teacher``)."""
    import torch

    from attclf.workers import run_tasks

    pretrained = cfg.perception == "pretrained"

    def frames() -> dict:
        from attclf.data.perception import generate_perception

        s = generate_perception(perception_data_config(cfg))
        return {"frames": s.total_frames, "frames_per_s": round(s.frames_per_s, 1) if s.frames else None}

    if pretrained:
        stages.run("perception-data", frames)
    stage_seeds = [k for k in range(cfg.n_seeds) if pretrained and not stages.done(seeded("perception", k))]
    threads = perception_threads(cfg.workers, len(stage_seeds))
    tasks: list[tuple] = [("perception", cfg, k, threads) for k in stage_seeds]
    tasks += [("train", cfg, kind, k) for k in range(cfg.n_seeds) for kind in cfg.kinds if kind not in IMAGE_KINDS]
    todo = [t for t in tasks if not stages.done(_task_stage(t))]
    if not todo:
        return
    print(f"[reproduce] {'perception stages and ' * pretrained}state-policy trainings: {len(todo)} task(s) ...",
          flush=True)

    from tqdm import tqdm

    # A perception stage runs for minutes with nothing to print; the bar counts finished tasks.
    bar = tqdm(total=len(todo), desc="stages", unit="task", disable=cfg.preset == "tiny")

    def record(task: tuple, info: dict) -> None:
        name = _task_stage(task)
        stages.finish(name, info.pop("seconds"), info)
        bar.update(1)
        bar.write(f"[reproduce] {name}: {(stages.record(name) or {}).get('seconds')} s")

    try:
        if cfg.workers <= 1:
            for t in todo:
                record(t, _perception_task(t))
            return
        run_tasks(_perception_task, todo, init=torch.set_num_threads, init_args=(1,),
                  workers=min(cfg.workers, len(todo)), on_result=record, backend=cfg.backend,
                  address=cfg.address or None, what="task", label=_task_stage)
    finally:
        bar.close()


def perception_notes(cfg: ReproduceConfig, nets: dict) -> str:
    """The ``notes.md`` section of the test-split RMSE of d, mu, kappa of every estimating
    policy (through its LSTM, windows of the training ``seq_len``) and of the seed's perception
    stage (single frames), by road marking and by |d| bin ("" when the split is empty)."""
    from attclf.data.perception import load_frames
    from attclf.data.schema import DatasetError
    from attclf.training.perception_scores import format_scores, score, score_windows

    try:
        test = load_frames(cfg.run_dir / "data", "test")
    except DatasetError:
        return ""
    seq_len = train_config(cfg, "att_clf_image").seq_len
    rows = {controller_name(k): score_windows(net, test, seq_len) for k, net in nets.items()
            if k in ("e2e_clf", "e2e_clf_uref", "att_clf_image")}
    path = perception_checkpoint(cfg)
    spread = ""
    if cfg.perception == "pretrained" and path.exists():
        from attclf.policies.modular import load_perception_net
        from attclf.report.perception_stats import rmse_interval
        from attclf.training.perception_scores import road_errors

        stage = load_perception_net(path)
        rows["perception stage (single frame)"] = score(stage, test)
        errors = road_errors(stage, test)
        if len(errors.road) > 1:
            spread = (f"\nThe stage's single-frame RMSE d over these {len(errors.road)} roads, 95 % interval over roads: "
                      f"{rmse_interval([errors]).text()} m ({int((~errors.edge_line).sum())} of them without edge "
                      "lines; few roads hold few of the rare kinds that read coarsest, docs/report.md).\n")
    return "\n" + format_scores(rows, f"Perception on the test split ({len(test)} frames, "
                                       f"{len(set(test.road.tolist()))} episodes; seed 0)") + spread


# ------------------------------------------------------------------------------ stages


def stage_data(cfg: ReproduceConfig) -> dict:
    from attclf.data import generate

    summary = generate(data_config(cfg))
    return {k: v for k, v in asdict(summary).items() if isinstance(v, (int, float, str))}


def stage_train(cfg: ReproduceConfig, kind: str, k: int = 0, progress: bool = True) -> dict:
    from attclf.training import fit, open_datasets

    t = train_config(cfg, kind, k)
    t = t if progress else replace(t, progress=False)
    train_set, val_set = open_datasets(t)
    result = fit(t, train_set, val_set)
    return {"best_val": result.best_val, "epochs": len(result.history),
            "samples_per_s": float(np.mean([h["samples_per_s"] for h in result.history]))}


def _train_task(task: tuple[ReproduceConfig, str, int]) -> dict:
    t0 = time.perf_counter()
    info = stage_train(*task, progress=False)
    return {"seconds": round(time.perf_counter() - t0, 1), **info}


def stage_train_all(cfg: ReproduceConfig, stages: Stages) -> None:
    """Every ``train-<kind>[@k]`` stage: one after another with ``workers <= 1``, else on
    ``workers`` supervised processes (or Ray tasks), each recorded as it finishes.

    A training's result depends on its config alone (one thread each), so the weights do
    not depend on how many run at once; an interrupted stage resumes from its ``last.pt``.
    """
    import torch
    from tqdm import tqdm

    from attclf.workers import run_tasks

    tasks = [(kind, k) for k in range(cfg.n_seeds) for kind in cfg.kinds]
    todo = [t for t in tasks if not stages.done(f"train-{seeded(*t)}")]
    if cfg.workers <= 1 or len(todo) <= 1:
        for kind, k in tasks:
            stages.run(f"train-{seeded(kind, k)}", functools.partial(stage_train, cfg, kind, k))
        return
    for t in tasks:
        if t not in todo:
            print(f"[reproduce] train-{seeded(*t)}: done earlier, skipped")
    workers = min(cfg.workers, len(todo))
    print(f"[reproduce] training {len(todo)} policies, {workers} at a time ...", flush=True)
    bar = tqdm(total=len(todo), desc="train", unit="policy", disable=cfg.preset == "tiny")

    def record(task: tuple[ReproduceConfig, str, int], info: dict) -> None:
        name = f"train-{seeded(*task[1:])}"
        stages.finish(name, info.pop("seconds"), info)
        bar.update(1)
        done = stages.record(name)
        bar.write(f"[reproduce] {name}: {done['seconds'] if done else '?'} s")

    try:
        run_tasks(_train_task, [(cfg, kind, k) for kind, k in todo], init=torch.set_num_threads, init_args=(1,),
                  workers=workers, on_result=record, backend=cfg.backend, address=cfg.address or None,
                  what="training", label=lambda t: f"training {seeded(*t[1:])}")
    finally:
        bar.close()


def stage_evaluate(cfg: ReproduceConfig, scenario: str, methods: tuple[str, ...], output: Path) -> dict:
    from attclf.evaluation import EvaluateConfig, evaluate, format_table

    specs = controller_specs(cfg, methods)
    suite = suite_config(cfg, scenario)
    results = evaluate(specs, suite, EvaluateConfig(output=str(output), workers=cfg.workers, record_episodes=2,
                                                     uncertainty=cfg.uncertainty_samples, backend=cfg.backend,
                                                     address=cfg.address, device=cfg.device,
                                                     runner=cfg.eval_runner))
    print(format_table(results))
    return {"methods": len(specs), "episodes": suite.episodes}


def stage_figures(cfg: ReproduceConfig, stages: Stages) -> dict:
    from attclf.data import DatasetError, SequenceDataset
    from attclf.experiments.drive import drive
    from attclf.experiments.perception import linear_probe, perception_quality, uncertainty_figure
    from attclf.policies.attention import attention_profile, plot_attention_profile
    from attclf.policies.checkpoint import load_net
    from attclf.report.notes import notes
    from attclf.sim.contact_sheet import ContactSheetConfig, make_sheet

    run = cfg.run_dir
    estimating = ("e2e_clf", "e2e_clf_uref", "att_clf_image")
    nets = {k: load_net(train_dir(cfg, k) / "best.pt") for k in ("att_clf_state", "v_e2e", *estimating)}
    net = nets["att_clf_image"]
    seq_len = train_config(cfg, "att_clf_image").seq_len
    # The validation split chose best.pt; what the report says about the networks comes from
    # the test split, which neither training nor the choice of checkpoint has seen.
    test = SequenceDataset(run / "data", split="test", seq_len=seq_len)
    if len(test) == 0:
        raise DatasetError(f"{run / 'data'}: the test split has no window of {seq_len} frames; the figures and "
                           "the perception scores need one (more episodes, or a larger test share)")
    plot_attention_profile(attention_profile(net, test), run / "attention_profile.png",
                           title="att-CLF (image): attention against lateral offset d (test split)")
    plot_attention_profile(attention_profile(nets["att_clf_state"], test),
                           run / "attention_profile_state.png",
                           title="att-CLF (state): attention against lateral offset d (test split)")
    uncertainty_figure(net, test, run / "uncertainty_density.png", cfg.uncertainty_samples)
    perception = {controller_name(k): perception_quality(nets[k], test) for k in estimating}
    probes = {"v-e2e": linear_probe(nets["v_e2e"], SequenceDataset(run / "data", split="train", seq_len=seq_len),
                                    test)}
    atomic.write_text(run / "notes.md", notes(perception, (stages.record("eval-normal") or {}).get("machine"), probes,
                                              teacher=cfg.teacher) + perception_notes(cfg, nets))

    frames = run / "frames"
    frames.mkdir(exist_ok=True)
    import imageio.v3 as iio

    for scenario, glare_rows in (("normal", 0), ("sun-glare", 2)):
        sheet, _ = make_sheet(ContactSheetConfig(rows=2, cols=4, glare_rows=glare_rows, seed=1_000_000))
        atomic.write_bytes(frames / f"{scenario}.png", iio.imwrite("<bytes>", sheet, extension=".png"))
    videos = 0
    if cfg.drive_steps:
        drives = run / "drives"
        drives.mkdir(exist_ok=True)
        names = ("clf", "v-e2e", "att-clf-image")
        for spec in controller_specs(replace(cfg, seeds=1), names):
            drive(spec, steps=cfg.drive_steps, path=drives / f"{spec.name}.gif")
            videos += 1
    return {"videos": videos}


def stage_report(cfg: ReproduceConfig) -> dict:
    from attclf.report import table1_text, write_report
    from attclf.report.writer import obstacles_text

    path = write_report(cfg.run_dir)
    print(obstacles_text(cfg.run_dir) if cfg.obstacles else table1_text(cfg.run_dir))
    print(f"report: {path}")
    return {"report": str(path)}


def reproduce(cfg: ReproduceConfig) -> Path:
    """Run (or finish) the reproduction ``cfg`` in ``cfg.run_dir``; returns ``report.html``'s path.

    Raises:
        attclf.errors.UserError: the folder holds another run, or another process is using it.
    """
    make_plan(cfg)
    run_dir = cfg.run_dir
    t0 = time.perf_counter()
    with run_lock(run_dir, "attclf reproduce"), torch_threads(1):
        stages = Stages(run_dir, cfg)
        stages.run("data", lambda: stage_data(cfg))
        stage_perception_all(cfg, stages)
        stage_train_all(cfg, stages)
        if cfg.obstacles:
            from attclf.experiments.obstacles import stage_obstacle_reference, stage_obstacle_tracks
            from attclf.report.run_folder import RESULTS_OBSTACLES

            stages.run("eval-obstacles", lambda: stage_evaluate(cfg, "obstacles", OBSTACLE_METHODS,
                                                                run_dir / RESULTS_OBSTACLES))
            stages.run("obstacle-reference", lambda: stage_obstacle_reference(cfg))
            stages.run("obstacle-tracks", lambda: stage_obstacle_tracks(cfg))
        else:
            stages.run("eval-normal", lambda: stage_evaluate(cfg, "normal", cfg.normal_methods,
                                                             run_dir / "results.json"))
            stages.run("eval-glare", lambda: stage_evaluate(cfg, "sun-glare", GLARE_METHODS,
                                                            run_dir / "results_sun-glare.json"))
            stages.run("figures", lambda: stage_figures(cfg, stages))
        stages.run("report", lambda: stage_report(cfg))
    print(f"[reproduce] finished in {time.perf_counter() - t0:.0f} s (this invocation); report: "
          f"{run_dir / 'report.html'}")
    return run_dir / "report.html"

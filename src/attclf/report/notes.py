"""``notes.md`` of a run: what to keep in mind when reading its numbers, generated from what the
run measured (perception quality of the image policies, where the evaluation ran)."""

from __future__ import annotations

from typing import Any

Perception = dict[str, dict[str, dict[str, float]]]


def machine_line(machine: dict[str, Any] | None) -> str:
    """Where the inference times were measured, from the run's own record (``stages.json``)."""
    if not machine:
        return "- The run did not record the machine its inference times were measured on."
    cpu = machine.get("processor") or machine.get("machine") or "an unnamed CPU"
    return (f"- Inference times were measured on {cpu} ({machine.get('system', '?')}, "
            f"{machine.get('cpu_count', '?')} logical CPUs), {machine.get('torch_threads', '?')} torch thread(s) per "
            f"evaluation worker, {machine.get('workers', '?')} worker(s); the paper's on an NVIDIA 2080Ti GPU.")


def _row(name: str, q: dict[str, dict[str, float]]) -> str:
    cell = lambda v, f: "—" if v is None else format(v, f)  # noqa: E731
    return (f"| {name} | {q['d']['corr']:.2f} | {q['d']['rmse']:.3f} | {q['mu']['corr']:.2f} | {q['mu']['rmse']:.3f} "
            f"| {q['kappa']['corr']:.2f} | {q['kappa']['rmse']:.4f} | {cell(q['d'].get('corr_delta'), '.2f')} "
            f"| {cell(q['d'].get('corr_frozen'), '.2f')} |")


def teacher_line(teacher: bool) -> str:
    """Whether the run's image att-CLF was trained with the privileged teacher."""
    if teacher:
        return ("- att-CLF (image) was trained with the privileged teacher: the att-CLF (state) of its seed "
                "supervised its attention and u_ref (docs/policies.md, 'The privileged teacher'); the other "
                "image policies were not.")
    return "- att-CLF (image) was trained without the privileged teacher (`--teacher false`), like the other policies."


def notes(perception: Perception, machine: dict[str, Any] | None = None, probes: Perception | None = None,
          teacher: bool | None = None) -> str:
    """``notes.md`` for the report.

    Args:
        perception: ``{controller name: quality}`` with quality as returned by
            :func:`attclf.experiments.perception.perception_quality`.
        machine: the evaluation stage's record of the machine (platform, CPU count, torch
            threads, workers) or None.
        probes: ``{controller name: quality}`` of linear probes of image features
            (:func:`attclf.experiments.perception.linear_probe`), listed as extra rows.
        teacher: whether the image att-CLF had the privileged teacher (None: not said).
    """
    lines = ["**Reading this run**", "",
             "Perception of the image policies on the dataset's test split (estimate vs truth; episodes that "
             "neither training nor the choice of `best.pt` saw):", "",
             "| policy | corr(d) | RMSE d [m] | corr(mu) | RMSE mu [rad] | corr(kappa) | RMSE kappa [1/m] "
             "| corr(d_hat, delta) | corr(d_hat, d_hat with a frozen image) |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    lines += [_row(name, q) for name, q in perception.items()]
    lines += [_row(f"{name} (linear probe of its features)", q) for name, q in (probes or {}).items()]
    lines.append("")
    if probes:
        lines += ["- A linear probe is a ridge regression from the network's image features (its LSTM output, "
                  "no sensors) to d, mu, kappa, fitted on the training frames and scored on the test-split "
                  "frames: how much of the state the features hold, for a policy without state heads.", ""]
    shortcut = [name for name, q in perception.items() if q["d"].get("corr_frozen", 0.0) > 0.8]
    if shortcut:
        lines += [f"- {', '.join(shortcut)}: replacing every image by one fixed frame barely changes the d "
                  "estimate (last column): the heads read d from the steering sensor delta, not from the "
                  "image (docs/policies.md, 'Known problem').", ""]
    blind = [name for name, q in perception.items() if q["d"]["corr"] < 0.5]
    if blind:
        lines += [f"- {', '.join(blind)} did not learn to see the lane (corr(d) < 0.5): at this scale the "
                  "image-based comparisons rank policies that cannot perceive, and say nothing for or "
                  "against stability attention. The `paper` preset (200k frames, 30 epochs) is the test "
                  "of those claims.", ""]
    lines += ["- The rows \"+ oracle state\" of Table 1 drive the same checkpoint as the row without: its own "
              "attention and u_ref (its network still sees the camera), with the true d, mu, kappa in its QP in "
              "place of its estimates. The gap to the plain row is what the policy's state estimates cost; the "
              "oracle row itself says whether its learned CLF stabilises the car when perception is perfect.",
              "- On a curve the paper's lane-keeping CLF has no zero: steady cornering needs mu = -beta, so "
              "V >= c1 beta^2 and the QP's slack absorbs it (tests/test_clf.py).",
              *([] if teacher is None else [teacher_line(teacher)]),
              machine_line(machine),
              "- The paper's interventions and glare numbers are from its real car; ours from the simulator."]
    return "\n".join(lines) + "\n"

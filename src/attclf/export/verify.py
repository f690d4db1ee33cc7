"""Replay recorded frames through an exported policy; compare and time it against PyTorch.

Every runner takes a batch of frames' inputs ``(B, ...)`` and their memory ``(1, B, L)`` and
returns ``(u (B, 2), memory)``. :func:`replay` feeds one car's frames one at a time, each
runner carrying its own memory exactly as a deployment would (zeros at an episode start);
:func:`replay_batched` feeds the frames ``B`` at a time, each with the memory the PyTorch
policy started it from, so every batch element is an independent check.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from attclf.export.frames import Frames
from attclf.export.step import PolicyStep
from attclf.policies import LearnedPolicy, PolicyInputs
from attclf.state import OBSERVED, SENSORS

_OBSERVED_SENSORS = OBSERVED.take(SENSORS)

Memory = tuple[np.ndarray, np.ndarray] | None
Runner = Callable[[dict[str, np.ndarray], Memory], tuple[np.ndarray, Memory]]


def onnx_runner(path: str | Path, step: PolicyStep) -> Runner:
    """One ``onnxruntime`` session on one CPU thread (a control loop runs one step at a time)."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    opts.inter_op_num_threads = 1
    session = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    names = step.output_names

    def run(inputs: dict[str, np.ndarray], memory: Memory) -> tuple[np.ndarray, Memory]:
        feed = dict(inputs)
        if memory is not None:
            feed["h"], feed["c"] = memory
        out = session.run(list(names), feed)
        return out[0], (out[1], out[2]) if len(out) == 3 else None

    return run


def module_runner(module: Callable[..., object], step: PolicyStep) -> Runner:
    """A torch callable with the step's signature (the step itself, or a loaded ``.pt2``)."""

    def run(inputs: dict[str, np.ndarray], memory: Memory) -> tuple[np.ndarray, Memory]:
        args = [torch.from_numpy(inputs[n]) for n in step.input_names if n in inputs]
        if memory is not None:
            args += [torch.from_numpy(m) for m in memory]
        with torch.inference_mode():
            out = module(*args)
        if isinstance(out, torch.Tensor):
            return out.numpy(), None
        if not (isinstance(out, tuple) and len(out) == 3):
            raise TypeError(f"a step returns u or (u, h_out, c_out), got {type(out).__name__}")
        return out[0].numpy(), (out[1].numpy(), out[2].numpy())

    return run


def policy_runner(step: PolicyStep) -> Runner:
    """The PyTorch policy itself, batched: ``net(inputs, memory)`` (its regular forward, the QP
    on the compiled kernel) under ``inference_mode``, with the step's signature."""
    net = step.net

    def run(inputs: dict[str, np.ndarray], memory: Memory) -> tuple[np.ndarray, Memory]:
        t = {n: torch.from_numpy(a).unsqueeze(1) for n, a in inputs.items()}  # (B, T=1, ...)
        if "state" in t:
            pin = PolicyInputs(sensors=t["state"][..., _OBSERVED_SENSORS], state=t["state"])
        else:
            pin = PolicyInputs(sensors=t["sensors"], image=t["image"])
        hidden = None if memory is None else (torch.from_numpy(memory[0]), torch.from_numpy(memory[1]))
        with torch.inference_mode():
            out = net(pin, hidden)
        u = out.u[:, 0].numpy()
        return u, None if out.hidden is None else (out.hidden[0].numpy(), out.hidden[1].numpy())

    return run


def zero_memory(step: PolicyStep) -> Memory:
    if "h" not in step.input_names:
        return None
    n = step.net.config.backbone.lstm_hidden
    return np.zeros((1, 1, n), np.float32), np.zeros((1, 1, n), np.float32)


def replay(run: Runner, step: PolicyStep, frames: Frames) -> tuple[np.ndarray, np.ndarray]:
    """``u (N, 2)`` of ``run`` over the frames and the wall time of each step ``(N,)`` [ms]."""
    us, ms = [], []
    memory = zero_memory(step)
    for i in range(len(frames)):
        if frames.starts[i]:
            memory = zero_memory(step)
        inputs = {n: a[i:i + 1] for n, a in frames.inputs.items()}
        t0 = time.perf_counter()
        u, memory = run(inputs, memory)
        ms.append((time.perf_counter() - t0) * 1e3)
        us.append(u[0])
    return np.array(us, dtype=np.float64), np.array(ms)


def replay_batched(run: Runner, frames: Frames, batch: int) -> tuple[np.ndarray, float]:
    """``u (N, 2)`` of ``run`` fed the frames ``batch`` at a time (each with its recorded
    memory; the last batch wraps around to the first frames so every call has ``batch``) and
    the median wall time of one call [ms]."""
    if batch < 1:
        raise ValueError(f"batch must be >= 1, got {batch}")
    n = len(frames)
    order = np.arange(-(-n // batch) * batch) % n
    us = np.empty((n, 2))
    ms = []
    for idx in order.reshape(-1, batch):
        inputs = {name: np.ascontiguousarray(a[idx]) for name, a in frames.inputs.items()}
        memory = (frames.memory["h"][idx][None], frames.memory["c"][idx][None]) if frames.memory else None
        t0 = time.perf_counter()
        u, _ = run(inputs, memory)
        ms.append((time.perf_counter() - t0) * 1e3)
        us[idx] = u
    return us, float(np.median(ms))


def time_pytorch(step: PolicyStep, frames: Frames) -> np.ndarray:
    """Wall time of :meth:`LearnedPolicy.act` (the PyTorch controller) per frame ``(N,)`` [ms]."""
    policy = LearnedPolicy(step.net)
    ms = []
    for i, obs in enumerate(frames.observations):
        if frames.starts[i]:
            policy.reset()
        t0 = time.perf_counter()
        policy.act(obs)
        ms.append((time.perf_counter() - t0) * 1e3)
    return np.array(ms)


@dataclass(frozen=True)
class Check:
    """One runtime's agreement with the PyTorch policy and its speed.

    Attributes:
        name: the runtime.
        max_abs_diff: largest ``|u - u_pytorch|`` over the frames and both controls
            [m/s^2 or rad/s]; NaN where either is NaN counts as infinitely different.
        median_ms: median wall time of one step [ms].
    """

    name: str
    max_abs_diff: float
    median_ms: float


def compare(name: str, u: np.ndarray, ms: np.ndarray, frames: Frames) -> Check:
    diff = np.abs(u - frames.u)
    diff = np.where(np.isnan(diff), np.inf, diff)
    return Check(name, float(diff.max()), float(np.median(ms)))


@dataclass(frozen=True)
class BatchCheck:
    """One runtime at one batch size: agreement with the PyTorch policy's controls and throughput.

    Attributes:
        name: the runtime.
        batch: frames per call ``B``.
        max_abs_diff: as :attr:`Check.max_abs_diff`, over every frame.
        median_ms: median wall time of one call of ``B`` frames [ms].
        steps_per_s: control steps per second, ``B / median_ms * 1000``.
    """

    name: str
    batch: int
    max_abs_diff: float
    median_ms: float
    steps_per_s: float


def compare_batched(name: str, run: Runner, frames: Frames, batch: int) -> BatchCheck:
    u, ms = replay_batched(run, frames, batch)
    diff = np.abs(u - frames.u)
    diff = np.where(np.isnan(diff), np.inf, diff)
    return BatchCheck(name, batch, float(diff.max()), ms, batch / ms * 1e3)

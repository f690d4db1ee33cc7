"""Policy checkpoints: one ``torch.save`` dict of plain types, loadable with ``weights_only=True``.

Format (``FORMAT = "attclf-policy"``, ``FORMAT_VERSION = 2``)::

    format, format_version   what this file is
    kind                     policy kind (v_e2e, e2e_clf, e2e_clf_uref, att_clf_image, att_clf_state,
                             att_clf_cbf_state, att_clf_cbf_image)
    policy_config            dataclasses.asdict(PolicyConfig)
    train_config             dataclasses.asdict(TrainConfig), or None
    code_version             {"attclf": __version__, "git_commit": str | None}
    model                    state_dict (CPU tensors)
    weights_sha256           sha256 of the model's names, dtypes, shapes and bytes
    dataset                  identity of the training data (manifest hashes), or None
    optimizer                optimizer state_dict, or None
    epoch                    epochs completed
    global_step              optimizer steps taken
    best_val                 best validation loss so far
    history                  one dict of metrics per completed epoch
    rng                      {"torch": ByteTensor}: the global torch RNG after ``epoch``

Format 1 (attention ``floor + softplus(raw)``, no checksum) loads with
``heads.attention = "floor"``. Loading checks the format, the version, the weights' checksum
and that they are finite, and that the stored config builds a network whose parameters match
the stored ones; anything else is a :class:`CheckpointError` naming the mismatch. Writing
refuses non-finite weights.
"""

from __future__ import annotations

import dataclasses
import hashlib
import pickle
import re
import subprocess
import typing
from pathlib import Path
from typing import Any

import torch

import attclf
from attclf.atomic import atomic_path
from attclf.errors import UserError
from attclf.policies.controller import LearnedPolicy
from attclf.policies.policies import LEARNED_KINDS, PolicyConfig, PolicyNet, build_policy

FORMAT = "attclf-policy"
FORMAT_VERSION = 2
# Format 1 differs in the attention parametrisation, floor + softplus(raw) (its config
# stores attention_floor and H_a itself), and has no checksum. It loads with that
# parametrisation made explicit.
READABLE_VERSIONS = (1, FORMAT_VERSION)


class CheckpointError(UserError, ValueError):
    """The file is not a policy checkpoint this version of attclf can load."""


def code_version() -> dict[str, str | None]:
    """``{"attclf": __version__, "git_commit": ...}``: the commit of attclf's own checkout
    when the imported package is one (:func:`source_commit`), else None."""
    return {"attclf": attclf.__version__, "git_commit": source_commit(Path(attclf.__file__).parent)}


def _git(folder: Path, *args: str) -> str | None:
    try:
        res = subprocess.run(["git", *args], cwd=folder, capture_output=True, text=True, timeout=5)
    except (OSError, subprocess.SubprocessError):
        return None
    return res.stdout.strip() if res.returncode == 0 else None


def source_commit(package_dir: Path) -> str | None:
    """HEAD of the git checkout that ``package_dir`` (the imported ``attclf`` folder) is part of,
    only if that checkout is attclf's own: its top level holds ``src/attclf`` = ``package_dir``
    under git and a ``pyproject.toml`` naming the project ``attclf``. An installed copy inside
    some other repository (a virtualenv in a project folder) gives None, not that project's
    commit."""
    top = _git(package_dir, "rev-parse", "--show-toplevel")
    if not top:
        return None
    root = Path(top)
    try:
        if (root / "src" / "attclf").resolve() != package_dir.resolve():
            return None
        pyproject = (root / "pyproject.toml").read_text()
    except OSError:
        return None
    if not re.search(r'^name\s*=\s*"attclf"\s*$', pyproject, re.MULTILINE):
        return None
    if not _git(root, "ls-files", "src/attclf/__init__.py"):
        return None
    return _git(root, "rev-parse", "HEAD") or None


def config_from_dict(cls: type, data: dict[str, Any], where: str = "") -> Any:
    """Rebuild dataclass ``cls`` from ``dataclasses.asdict`` output (tuples from lists,
    nested dataclasses recursively). Unknown or missing fields raise :class:`CheckpointError`."""
    where = where or cls.__name__
    if not isinstance(data, dict):
        raise CheckpointError(f"{where}: expected a dict of fields, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - names)
    if unknown:
        raise CheckpointError(f"{where}: fields {unknown} are not known to this version of attclf "
                              f"({attclf.__version__})")
    kwargs = {}
    for name in names & set(data):
        tp, value = hints[name], data[name]
        if isinstance(tp, type) and dataclasses.is_dataclass(tp):
            value = config_from_dict(tp, value, f"{where}.{name}")
        elif isinstance(value, list):
            value = tuple(value)
        kwargs[name] = value
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as exc:
        raise CheckpointError(f"{where}: stored config is not valid here: {exc}") from exc


def _on_cpu(obj: Any) -> Any:
    """``obj`` (nested dicts, lists, tuples of tensors) with every tensor copied to the CPU, so
    a checkpoint written on a GPU loads on any machine."""
    if isinstance(obj, torch.Tensor):
        return obj.detach().to("cpu")
    if isinstance(obj, dict):
        return {k: _on_cpu(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(_on_cpu(v) for v in obj)
    return obj


def weights_sha256(state: dict[str, torch.Tensor]) -> str:
    """sha256 over the entries of a state dict in name order: name, dtype, shape, bytes."""
    h = hashlib.sha256()
    for name in sorted(state):
        t = state[name].detach().to("cpu").contiguous()
        h.update(f"{name}|{t.dtype}|{tuple(t.shape)}|".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


def _non_finite(state: dict[str, torch.Tensor]) -> list[str]:
    return [k for k, t in state.items() if t.is_floating_point() and not bool(torch.isfinite(t).all())]


def save_checkpoint(path: str | Path, net: PolicyNet, optimizer: torch.optim.Optimizer | None = None, *,
                    train_config: Any = None, epoch: int = 0, global_step: int = 0,
                    best_val: float = float("inf"), history: list[dict] | None = None,
                    dataset: dict[str, Any] | None = None) -> None:
    """Write a checkpoint atomically (a crash mid-write leaves the previous file intact).
    Non-finite weights raise :class:`CheckpointError` and nothing is written."""
    path = Path(path)
    model = _on_cpu(net.state_dict())
    bad = _non_finite(model)
    if bad:
        raise CheckpointError(f"refusing to write {path}: non-finite weights in {bad[:5]}")
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "format": FORMAT, "format_version": FORMAT_VERSION, "kind": net.kind,
        "policy_config": dataclasses.asdict(net.config),
        "train_config": dataclasses.asdict(train_config) if train_config is not None else None,
        "code_version": code_version(),
        "model": model, "weights_sha256": weights_sha256(model), "dataset": dataset,
        "optimizer": _on_cpu(optimizer.state_dict()) if optimizer is not None else None,
        "epoch": int(epoch), "global_step": int(global_step), "best_val": float(best_val),
        "history": list(history or []),
        "rng": {"torch": torch.get_rng_state()},
    }
    with atomic_path(path) as tmp:
        torch.save(payload, tmp)


def read_torch_file(path: Path, what: str) -> Any:
    """``torch.load(path, weights_only=True)`` of an existing file on the CPU, with a one-line
    :class:`CheckpointError` naming ``what`` the file should have been when it is unreadable
    (torch's own message is several lines of advice)."""
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        if isinstance(exc, pickle.UnpicklingError) and "Unsupported global" in str(exc):
            raise CheckpointError(f"{path} is not an {what}: it holds objects other than tensors "
                                  f"and plain types, which torch.load(weights_only=True) refuses to run") from exc
        # torch's weights_only advice around the cause: keep the cause alone
        lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
        causes = [ln for ln in lines if "Weights only load failed" not in ln and "torch.load" not in ln
                  and "weights_only" not in ln]
        first = (causes or lines or [type(exc).__name__])[0][:200]
        raise CheckpointError(f"{path} is not a readable {what} ({type(exc).__name__}: {first})") from exc


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """Read and validate a checkpoint; adds ``"config"`` (the rebuilt :class:`PolicyConfig`)."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"no checkpoint at {path}")
    ckpt = read_torch_file(path, "attclf policy checkpoint")
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not an attclf policy checkpoint (format {ckpt.get('format') if isinstance(ckpt, dict) else type(ckpt).__name__!r})")
    if ckpt.get("format_version") not in READABLE_VERSIONS:
        raise CheckpointError(f"{path} has checkpoint format version {ckpt.get('format_version')!r}; this attclf "
                              f"({attclf.__version__}) reads versions {READABLE_VERSIONS}")
    if ckpt["format_version"] == 1:
        ckpt["policy_config"] = _from_format_1(ckpt["policy_config"], path)
    for key in ("kind", "policy_config", "model", "epoch", "rng") + (("weights_sha256",) if ckpt["format_version"] >= 2 else ()):
        if key not in ckpt:
            raise CheckpointError(f"{path} lacks the entry {key!r}")
    if not isinstance(ckpt["model"], dict) or not all(isinstance(t, torch.Tensor) for t in ckpt["model"].values()):
        raise CheckpointError(f"{path}: the entry 'model' is not a state dict of tensors")
    if "weights_sha256" in ckpt and weights_sha256(ckpt["model"]) != ckpt["weights_sha256"]:
        raise CheckpointError(f"{path}: the weights do not match their sha256 checksum (the file is corrupted); "
                              f"use another checkpoint or retrain")
    bad = _non_finite(ckpt["model"])
    if bad:
        raise CheckpointError(f"{path}: non-finite weights in {bad[:5]}")
    if ckpt["kind"] not in LEARNED_KINDS:
        raise CheckpointError(f"{path} holds an unknown policy kind {ckpt['kind']!r}; known: {LEARNED_KINDS}")
    config = config_from_dict(PolicyConfig, ckpt["policy_config"], "policy_config")
    if config.kind != ckpt["kind"]:
        raise CheckpointError(f"{path}: kind {ckpt['kind']!r} disagrees with its config's kind {config.kind!r}")
    ckpt["config"] = config
    return ckpt


def _from_format_1(policy_config: Any, path: Path) -> Any:
    """A format-1 ``policy_config`` with its attention parametrisation named:
    ``heads.attention = "floor"`` (format 1 had no other)."""
    heads = policy_config.get("heads") if isinstance(policy_config, dict) else None
    if not isinstance(heads, dict) or "attention_floor" not in heads or "attention" in heads:
        raise CheckpointError(f"{path}: format 1 policy_config must hold heads.attention_floor and no heads.attention")
    return {**policy_config, "heads": {**heads, "attention": "floor"}}


def load_state(net: PolicyNet, state: dict[str, torch.Tensor], source: str = "checkpoint") -> None:
    """``net.load_state_dict`` with a message that names missing, extra and mis-shaped entries."""
    own = net.state_dict()
    missing = sorted(set(own) - set(state))
    extra = sorted(set(state) - set(own))
    shapes = sorted(k for k in set(own) & set(state) if own[k].shape != state[k].shape)
    if missing or extra or shapes:
        raise CheckpointError(
            f"{source} does not fit a {net.kind!r} network built from its config: missing {missing[:5]}, "
            f"unexpected {extra[:5]}, shape mismatch {[(k, tuple(state[k].shape), tuple(own[k].shape)) for k in shapes[:5]]}")
    net.load_state_dict(state)


def load_net(path: str | Path, kind: str | None = None, device: str | torch.device = "cpu") -> PolicyNet:
    """The trained network of a checkpoint (eval mode) on ``device``. ``kind`` asserts the
    expected policy."""
    ckpt = load_checkpoint(path)
    if kind is not None and ckpt["kind"] != kind:
        raise CheckpointError(f"{path} holds a {ckpt['kind']!r} policy, expected {kind!r}")
    net = build_policy(ckpt["config"])
    load_state(net, ckpt["model"], str(path))
    return net.to(device).eval()


def load_controller(path: str | Path, kind: str | None = None, device: str | torch.device = "cpu") -> LearnedPolicy:
    """A :class:`LearnedPolicy` (the ``Controller`` interface) from a checkpoint, its network on ``device``."""
    return LearnedPolicy(load_net(path, kind, device), device=device)

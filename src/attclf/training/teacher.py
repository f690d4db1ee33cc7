"""A privileged teacher for the image att-CLF (Learning by Cheating, Chen et al. 2019).

A trained att-CLF (state) policy reads the true state ``(d, mu, v, delta, kappa)`` and drives
better than the classical CLF-QP; the image att-CLF has to infer the same CLF parameters of
Sec. 4.1 from the camera. With ``TrainConfig.teacher`` the frozen state policy is run on every
frame's true state row (its own training inputs, :func:`attclf.policies.policy_inputs` of
``att_clf_state``), and its attention ``(k1, k2, c1)`` and reference control ``u_ref``
supervise the student's, next to the imitation loss of :mod:`attclf.training.losses`:

    L = L_imitation + w * (L_att + L_uref)
    L_att  = mean over valid frames of 1/3 sum_{a in k1, k2, c1} (ln a_student - ln a_teacher)^2
    L_uref = mean over valid frames of 1/2 sum_{i in a, omega} ((u_ref,i student - u_ref,i teacher) / u_i,max)^2

with ``w = TrainConfig.teacher_weight``. The attention is compared on the log scale: the band
parametrisation (:func:`attclf.policies.heads.band`) is multiplicative around the nominal
gains, ``ln a = ln a_nom + ln(r) tanh(raw)``, so the log difference weighs k1 [s], k2 [s] and
c1 [-] alike whatever their size (teacher and student share the nominal gains, checked on
loading). ``u_ref`` [m/s^2, rad/s] is compared in the units of the control L2, each component
over its actuator bound. The teacher only sees the state: the student's QP, estimates and
control loss are untouched. Both terms go into the training history (``teacher_attention``,
``teacher_u_ref``), the validation's too.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch
from torch import Tensor

from attclf.dynamics import VehicleParams
from attclf.policies.checkpoint import CheckpointError, load_checkpoint, load_state
from attclf.policies.heads import HeadOutputs
from attclf.policies.policies import PolicyNet, build_policy, policy_inputs
from attclf.state import ATTENTION
from attclf.training.config import TrainConfig, TrainingError

TEACHER_KIND = "att_clf_state"


@dataclass(frozen=True)
class Teacher:
    """A frozen att-CLF (state) network (eval mode, no gradient) and where it came from.

    Attributes:
        net: the state policy.
        path: its checkpoint.
        weights_sha256: the checkpoint's weights checksum (recorded in the run's metrics).
        epoch: the epoch the checkpoint holds.
    """

    net: PolicyNet
    path: str
    weights_sha256: str
    epoch: int

    @torch.no_grad()
    def targets(self, state6: Tensor) -> HeadOutputs:
        """The teacher's heads at the true state ``state6 (B, T, 6)`` (dataset order): attention
        ``k1, k2, c1 (B, T)`` and ``u_ref (B, T, 2)``, frame by frame (the state policy has no
        memory)."""
        heads, _ = self.net.heads(policy_inputs(TEACHER_KIND, state6, None))
        return heads


def load_teacher(cfg: TrainConfig) -> Teacher | None:
    """The teacher of ``cfg`` on ``cfg.device`` (None without ``cfg.teacher``).

    Raises :class:`TrainingError` (one line) when the file is missing or not a checkpoint, holds
    another policy than att-CLF (state), or a CLF or vehicle other than the student's (the
    attention and u_ref would then mean something else). Building the network does not draw
    from torch's global RNG, so the student's initialisation is the same as without a teacher.
    """
    if not cfg.teacher:
        return None
    path = Path(cfg.teacher)
    if not path.is_file():
        raise TrainingError(f"--teacher {cfg.teacher!r}: no such checkpoint (train the att_clf_state policy first)")
    try:
        ckpt = load_checkpoint(path)
    except CheckpointError as exc:
        raise TrainingError(f"--teacher: {exc}") from None
    if ckpt["kind"] != TEACHER_KIND:
        raise TrainingError(f"--teacher {cfg.teacher!r} holds the policy {ckpt['kind']!r}; the teacher must be "
                            f"{TEACHER_KIND!r}")
    config = ckpt["config"]
    for name in ("clf", "vehicle"):
        if getattr(config, name) != getattr(cfg.policy, name):
            raise TrainingError(f"--teacher {cfg.teacher!r} was trained with policy.{name} {getattr(config, name)} "
                                f"but the student has {getattr(cfg.policy, name)}; they must agree")
    with torch.random.fork_rng(devices=[]):
        net = build_policy(config)
    try:
        load_state(net, ckpt["model"], str(path))
    except CheckpointError as exc:
        raise TrainingError(f"--teacher: {exc}") from None
    net = net.to(cfg.device).eval().requires_grad_(False)
    return Teacher(net=net, path=str(path), weights_sha256=str(ckpt.get("weights_sha256", "")),
                   epoch=int(ckpt["epoch"]))


def _masked_mean(per_frame: Tensor, mask: Tensor) -> Tensor:
    return torch.where(mask, per_frame, 0.0).sum() / mask.sum().clamp(min=1)


def teacher_loss(student: HeadOutputs, teacher: HeadOutputs, valid: Tensor,
                 params: VehicleParams = VehicleParams()) -> dict[str, Tensor]:
    """``teacher_attention`` (L_att) and ``teacher_u_ref`` (L_uref) of the module docstring,
    scalars averaged over the ``valid (B, T)`` frames.

    Args:
        student: the image att-CLF's heads, ``k1, k2, c1 (B, T)`` and ``u_ref (B, T, 2)``.
        teacher: the teacher's heads at the true state (:meth:`Teacher.targets`), same shapes.
    """
    mask = valid.to(torch.bool)
    att: Tensor | float = 0.0
    for name in ATTENTION.names:
        s, t = getattr(student, name), getattr(teacher, name)
        if s is None or t is None:
            raise ValueError(f"the teacher loss needs head output {name} of both networks")
        att = att + (torch.log(s) - torch.log(t.to(s.dtype))) ** 2
    s_ref, t_ref = student.u_ref, teacher.u_ref
    if s_ref is None or t_ref is None:
        raise ValueError("the teacher loss needs head output u_ref of both networks")
    u_max = torch.tensor([params.u_a_max, params.u_omega_max], dtype=s_ref.dtype, device=s_ref.device)
    uref = (((s_ref - t_ref.to(s_ref.dtype)) / u_max) ** 2).mean(-1)
    assert isinstance(att, Tensor)
    return {"teacher_attention": _masked_mean(att / len(ATTENTION.names), mask),
            "teacher_u_ref": _masked_mean(uref, mask)}

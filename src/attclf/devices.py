"""The one rule for ``--device cpu|cuda|auto``, shared by training and evaluation."""

from __future__ import annotations

from typing import Literal

import torch

from attclf.errors import UserError

#: the values of ``--device``
Device = Literal["auto", "cpu", "cuda"]


def resolve_device(device: Device, error: type[Exception] = UserError) -> Literal["cpu", "cuda"]:
    """``"cpu"`` or ``"cuda"`` for ``device`` (``"auto"``: CUDA when torch sees a GPU).

    Raises:
        error: for ``"cuda"`` on a machine where torch sees no GPU (a one-line message).
    """
    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device == "cuda" and not torch.cuda.is_available():
        raise error("--device cuda: torch sees no CUDA GPU on this machine; use --device cpu or auto")
    return device

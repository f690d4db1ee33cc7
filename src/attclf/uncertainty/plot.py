"""The paper's Fig. 4b from a :class:`~attclf.uncertainty.PropagationResult`.

State samples in ``(d, mu)`` coloured by their steering rate, next to the 1-D Scott-rule KDE
and histogram of the samples' ``u_omega`` and the chosen ``u_omega`` (matplotlib, Agg,
imported when called).
"""

from __future__ import annotations

import os

import torch

from attclf import atomic
from attclf.dynamics import U_OMEGA
from attclf.uncertainty.config import SD, SMU, PropagationResult
from attclf.uncertainty.kde import kde_log_density


def plot_propagation(result: PropagationResult, path: str | os.PathLike[str] | None = None, title: str | None = None,
                     num_points: int = 400):
    """The paper's Fig. 4b: state samples in ``(d, mu)`` (coloured by their ``u_omega``) and
    the density over the steering rate ``u_omega``.

    The right panel shows the 1-D Scott-rule KDE of the samples' ``u_omega`` (the marginal
    view, whatever ``dims`` the propagation used), a histogram of the samples, and the chosen
    ``u_omega``. Takes an unbatched result. Returns the matplotlib Figure; saves it if
    ``path`` is given.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if result.control_samples.ndim != 2:
        raise ValueError("plot_propagation takes an unbatched result; index a batch first")
    states = result.state_samples.detach().cpu().double()
    uw = result.control_samples[:, U_OMEGA].detach().cpu().double()
    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(9, 3.6))
    sc = ax0.scatter(states[:, SD], states[:, SMU], c=uw, cmap="coolwarm", s=14,
                     vmin=-float(uw.abs().max().clamp(min=1e-6)), vmax=float(uw.abs().max().clamp(min=1e-6)))
    fig.colorbar(sc, ax=ax0, label=r"$u_\omega$ [rad/s]")
    ax0.set_xlabel("d [m]")
    ax0.set_ylabel(r"$\mu$ [rad]")
    ax0.set_title("state samples")
    lo, hi = float(uw.min()), float(uw.max())
    ax1.hist(uw.numpy(), bins=min(30, max(5, uw.numel() // 3)), density=True, alpha=0.3, color="gray", label="samples")
    if uw.numel() >= 2 and hi - lo > 1e-12:
        pad = 0.25 * (hi - lo)
        grid = torch.linspace(lo - pad, hi + pad, num_points, dtype=torch.float64)
        dens = kde_log_density(uw.unsqueeze(-1), grid.unsqueeze(-1)).exp()
        ax1.plot(grid, dens, color="C0", label="KDE (Scott)")
    ax1.axvline(float(result.u[U_OMEGA]), color="C3", ls="--", label=r"most likely $u_\omega$")
    ax1.set_xlabel(r"steering rate $u_\omega$ [rad/s]")
    ax1.set_ylabel("density")
    ax1.set_title("control density")
    ax1.legend(fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    if path is not None:
        atomic.write_with(path, lambda tmp: fig.savefig(tmp, dpi=120))
    return fig

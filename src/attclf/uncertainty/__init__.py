"""Uncertainty propagation from sampled state estimates to the most likely control (Sec. 4.2).

The image policies predict a Gaussian (mean and log-variance, Kendall & Gal 2017) for each of
``d`` [m], ``mu`` [rad] and ``kappa`` [1/m]. A single QP at the mean lets the CLF row switch
on and off with the estimate's noise; instead we

1. draw ``N`` state samples ``(d, mu, kappa)_i`` from those Gaussians (``N = 1``: the mean),
2. solve the ``N`` att-CLF QPs as one batch (``lane_keeping_clf`` -> ``clf_qp_problem`` ->
   ``attclf.qp.solve_qp``), giving controls ``u*_i = (u_a, u_omega)_i``,
3. turn them into a density with a Gaussian KDE, bandwidth by Scott's rule (eq. 10),
   identical to ``scipy.stats.gaussian_kde`` (kernel covariance = data covariance times
   ``N**(-2/(k+4))``, ``k`` the KDE dimension), jointly over ``(u_a, u_omega)``
   (``dims="joint"``) or on ``u_omega`` alone (``dims="omega"``),
4. return ``argmax_{u in U} prior(u) * p(u | x, z)`` over probing points ``U`` (eq. 11): the
   samples themselves (``probes="samples"``) or a grid over the actuator box
   (``probes="grid"``). The prior is uniform unless a callable is given.

Degenerate KDEs are handled explicitly rather than with jitter (scipy raises on them):

* all samples equal (e.g. every QP saturates the same bounds, or ``N = 1``): the density is
  a point mass; the control is that common value and every probe is moved onto it.
* a singular covariance in one direction (e.g. all ``u_omega`` at the bound while ``u_a``
  varies, or ``N = 2``, whose two points always lie on a line): the density is supported on
  a line; the KDE is the 1-D KDE of the samples' coordinate along that line and probes are
  projected onto it (grid probes that land outside the actuator box are excluded).

A direction counts as degenerate when the samples' standard deviation along it, in units of
the actuator bounds, is below ``UncertaintyConfig.degenerate_tol``.

Samples with ``1 - d*kappa`` below the singularity margin lie where the curvilinear frame
(and with it the CLF) does not exist. They are redrawn, i.e. the state distribution is the
Gaussian truncated to the admissible set (``singularity="resample"``, the count is reported
as ``num_resampled``), or the call raises (``singularity="raise"``). Nothing is clipped.
"""

from attclf.uncertainty.config import Prior, PropagationResult, UncertaintyConfig
from attclf.uncertainty.kde import kde_log_density, scott_kernel_covariance
from attclf.uncertainty.plot import plot_propagation
from attclf.uncertainty.probes import control_grid, most_likely_control
from attclf.uncertainty.propagation import UncertaintyPropagation, propagate
from attclf.uncertainty.sampling import sample_states

__all__ = [
    "Prior",
    "PropagationResult",
    "UncertaintyConfig",
    "UncertaintyPropagation",
    "control_grid",
    "kde_log_density",
    "most_likely_control",
    "plot_propagation",
    "propagate",
    "sample_states",
    "scott_kernel_covariance",
]

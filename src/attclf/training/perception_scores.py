"""Scores of a perception estimator: RMSE of d, mu, kappa on held-out frames, single-frame
and through the LSTM, over all frames, per |d| bin and by road marking, and per road
(:func:`road_errors`, whose RMSE :func:`attclf.report.perception_stats.rmse_interval` puts an
interval on; :mod:`attclf.training.perception` trains the estimator)."""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np
import torch

from attclf.data.perception import FrameSet
from attclf.policies.policies import PolicyNet
from attclf.state import ESTIMATE
from attclf.training.perception import estimates
from attclf.training.perception_batches import TARGETS, window_starts

#: Edges of the |d| bins of :func:`score` [m].
D_BINS = (0.0, 0.25, 0.5, 1.0, math.inf)


def _rmse(err: np.ndarray) -> float:
    return float(np.sqrt(np.mean(err**2))) if len(err) else math.nan


def score_arrays(est: np.ndarray, truth: np.ndarray, lane_visible: np.ndarray,
                 edge_line: np.ndarray | None = None) -> dict:
    """RMSE of ``d, mu, kappa`` estimates ``(N, 3)`` against the truth ``(N, 3)``: over all
    frames, per |d| bin (:data:`D_BINS`), for roads with and without a visible lane line and,
    given ``edge_line`` ``(N,)``, for roads with and without edge lines. Every group records
    its frame count ``n``."""
    err = est - truth

    def group(mask: np.ndarray) -> dict:
        return {"n": int(mask.sum()), **{k: _rmse(err[mask, j]) for j, k in enumerate(ESTIMATE.names)}}

    absd = np.abs(truth[:, 0])
    bins = {f"{lo:g}-{hi:g}" if math.isfinite(hi) else f">{lo:g}": group((absd >= lo) & (absd < hi))
            for lo, hi in itertools.pairwise(D_BINS)}
    out = {"all": group(np.ones(len(err), dtype=bool)), "d_bins": bins,
           "lane_visible": group(lane_visible), "lane_not_visible": group(~lane_visible)}
    if edge_line is not None:
        out |= {"edge_line": group(edge_line), "no_edge_line": group(~edge_line)}
    return out


@torch.inference_mode()
def frame_estimates(net: PolicyNet, fs: FrameSet, batch: int = 256) -> torch.Tensor:
    """``net``'s single-frame mean estimates ``(N, 3)`` of ``d, mu, kappa`` [m, rad, 1/m] on
    the frames of ``fs`` (each frame from the LSTM's zero state), ``batch`` frames at a time."""
    net.eval()
    return torch.cat([estimates(net, fs.image[i:i + batch, None])[0][:, 0] for i in range(0, len(fs), batch)])


def score(net: PolicyNet, fs: FrameSet, batch: int = 256) -> dict:
    """:func:`score_arrays` of ``net``'s single-frame estimates on the frames of ``fs``."""
    est = frame_estimates(net, fs, batch)
    return score_arrays(est.double().numpy(), fs.state[:, TARGETS].double().numpy(), fs.lane_visible.numpy(),
                        fs.edge_line.numpy())


@torch.inference_mode()
def window_estimates(net: PolicyNet, fs: FrameSet, seq_len: int, batch: int = 32) -> tuple[torch.Tensor, torch.Tensor]:
    """An image policy's estimates as it runs them: through the LSTM over non-overlapping
    windows of ``seq_len`` consecutive frames of one episode (from the zero state, as in
    training and validation). Returns the estimates ``(M, 3)`` of ``d, mu, kappa`` and the
    frame index ``(M,)`` into ``fs`` of each (every frame of every window)."""
    net.eval()
    starts = window_starts(fs, seq_len)
    keep, last = [], -seq_len
    for s in starts.tolist():  # non-overlapping
        if s >= last + seq_len:
            keep.append(s)
            last = s
    rows = torch.tensor(keep, dtype=torch.int64)[:, None] + torch.arange(seq_len)
    est = torch.cat([estimates(net, fs.image[rows[i:i + batch]])[0] for i in range(0, len(rows), batch)])
    return est.reshape(-1, 3), rows.reshape(-1)


def score_windows(net: PolicyNet, fs: FrameSet, seq_len: int, batch: int = 32) -> dict:
    """:func:`score_arrays` of :func:`window_estimates` (every frame of every window scored)."""
    est, flat = window_estimates(net, fs, seq_len, batch)
    return score_arrays(est.double().numpy(), fs.state[flat][:, TARGETS].double().numpy(),
                        fs.lane_visible[flat].numpy(), fs.edge_line[flat].numpy())


@dataclass(frozen=True)
class RoadErrors:
    """Per-road mean squared errors of an estimator on the frames of a split.

    Attributes:
        road: ``(R,)`` episode (road) ids, ascending.
        mse: ``(R, 3)`` mean squared error of ``d, mu, kappa`` on each road [m^2, rad^2, 1/m^2].
        n: ``(R,)`` frames scored per road.
        lane_visible: ``(R,)`` the road's scene draws a lane line.
        edge_line: ``(R,)`` the road's scene draws edge lines.
        bias: ``(R, 3)`` mean error (estimate - truth) of ``d, mu, kappa`` on each road
            [m, rad, 1/m]; ``mse - bias**2`` is the variance around it.
    """

    road: np.ndarray
    mse: np.ndarray
    n: np.ndarray
    lane_visible: np.ndarray
    edge_line: np.ndarray
    bias: np.ndarray

    def subset(self, keep: np.ndarray) -> RoadErrors:
        """The roads where the ``(R,)`` bool ``keep`` holds."""
        return RoadErrors(self.road[keep], self.mse[keep], self.n[keep], self.lane_visible[keep], self.edge_line[keep],
                          self.bias[keep])


def road_errors(net: PolicyNet, fs: FrameSet, seq_len: int = 0) -> RoadErrors:
    """``net``'s :class:`RoadErrors` on ``fs``: through the LSTM over :func:`window_estimates`
    windows of ``seq_len`` frames, or single frames with ``seq_len`` 0."""
    if seq_len:
        est, flat = window_estimates(net, fs, seq_len)
    else:
        est, flat = frame_estimates(net, fs), torch.arange(len(fs))
    err = (est.double() - fs.state[flat][:, TARGETS].double()).numpy()
    ids, inv = np.unique(fs.road[flat].numpy(), return_inverse=True)
    n = np.bincount(inv, minlength=len(ids))

    def per_road(x: np.ndarray) -> np.ndarray:
        return np.stack([np.bincount(inv, weights=x[:, j], minlength=len(ids)) for j in range(3)], axis=1) / n[:, None]

    visible, edge = np.zeros(len(ids), dtype=bool), np.zeros(len(ids), dtype=bool)
    visible[inv], edge[inv] = fs.lane_visible[flat].numpy(), fs.edge_line[flat].numpy()
    return RoadErrors(ids, per_road(err**2), n, visible, edge, per_road(err))


def format_scores(rows: dict[str, dict], title: str) -> str:
    """A markdown section: RMSE of d, mu, kappa per row (name -> :func:`score_arrays` result)
    over all frames, by road marking (a lane line, edge lines) and by |d| bin."""
    first = next(iter(rows.values()))
    edges = "edge_line" in first
    lines = [f"## {title}", "",
             "| estimator | frames | RMSE d [m] | mu [rad] | kappa [1/m] | d, lane visible | d, no line | "
             + ("d, edge lines | d, no edge line | " if edges else "")
             + " | ".join(f"d, abs(d) {b} m" for b in first["d_bins"]) + " |",
             "|---|---:|---:|---:|---:|---:|---:|" + "---:|" * (len(first["d_bins"]) + 2 * edges)]
    fmt = lambda x: "—" if not math.isfinite(x) else f"{x:.3f}"  # noqa: E731
    for name, sc in rows.items():
        a = sc["all"]
        groups = ("lane_visible", "lane_not_visible") + (("edge_line", "no_edge_line") if edges else ())
        marks = " | ".join(f"{fmt(sc[g]['d'])} ({sc[g]['n']})" for g in groups)
        bins = " | ".join(f"{fmt(b['d'])} ({b['n']})" for b in sc["d_bins"].values())
        lines.append(f"| {name} | {a['n']} | {fmt(a['d'])} | {fmt(a['mu'])} | {fmt(a['kappa'])} | {marks} | {bins} |")
    return "\n".join(lines) + "\n"

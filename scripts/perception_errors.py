"""Where a perception stage's errors sit in time: per-road bias against frame-to-frame noise.

Prints the stage's test-split scores first (RMSE d, mu, kappa through the LSTM over 8-frame
windows, as ``notes.md`` and ``scripts/perception_variants.py`` score it, with and without a
lane line), then runs the estimator over every test episode of a run's expert data as one sequence (the
LSTM carried through the episode, as in closed loop) and prints, per episode, the mean error in
d (its bias), the RMSE, the heads' predicted standard deviation and the lag-1 autocorrelation of
the error; then the RMSE split into the per-episode bias and the residual, and single-frame
estimates smoothed by an exponential filter ``f_t = a x_t + (1 - a) f_{t-1}`` at a few ``a``.
Errors that are a road's bias (autocorrelation near 1) are what a filter over time cannot remove.
Last, single-frame RMSE d (and its mean error) on the expert data's training split and on the
perception frames' validation split (poses across and beyond the lane), by |d| bin: what the
stage reads off the expert's poses.

usage: python scripts/perception_errors.py RUN [--stage RUN/train/perception/perception.pt] [--split test]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from attclf.data.perception import load_frames
from attclf.policies.modular import load_perception_net
from attclf.training.perception import TARGETS, estimates
from attclf.training.perception_scores import frame_estimates, score_arrays, score_windows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run")
    ap.add_argument("--stage", default="")
    ap.add_argument("--split", default="test")
    args = ap.parse_args()
    torch.set_num_threads(1)
    net = load_perception_net(args.stage or Path(args.run, "train", "perception", "perception.pt"))
    fs = load_frames(Path(args.run, "data"), args.split)
    w = score_windows(net, fs, 8)
    print(f"8-frame windows: RMSE d {w['all']['d']:.3f} m (lane line {w['lane_visible']['d']:.3f}, none "
          f"{w['lane_not_visible']['d']:.3f}), mu {w['all']['mu']:.3f} rad, kappa {w['all']['kappa']:.4f} 1/m")
    seq, single = [], []
    print("episode | lane line | bias d [m] | RMSE d [m] | predicted sd d [m] | lag-1 autocorrelation")
    with torch.no_grad():
        for road in torch.unique(fs.road).tolist():
            idx = torch.nonzero(fs.road == road).flatten()
            truth = fs.state[idx][:, TARGETS].numpy()
            mean, logvar = estimates(net, fs.image[idx][None])  # one sequence: (1, T, 3)
            err = mean[0].numpy() - truth
            sd = np.exp(0.5 * logvar[0, :, 0].numpy())
            one, _ = estimates(net, fs.image[idx][:, None])  # single frames: (T, 1, 3)
            seq.append(err)
            single.append((one[:, 0].numpy(), truth))
            e = err[:, 0]
            print(f"{road} | {'yes' if bool(fs.lane_visible[idx][0]) else 'no'} | {e.mean():+.3f} | "
                  f"{np.sqrt((e ** 2).mean()):.3f} | {np.sqrt((sd ** 2).mean()):.3f} | {np.corrcoef(e[1:], e[:-1])[0, 1]:.2f}")
    err = np.concatenate(seq)
    bias = np.concatenate([np.repeat(e.mean(0, keepdims=True), len(e), 0) for e in seq])
    rmse = lambda x: np.sqrt((x ** 2).mean(0)).round(4)  # noqa: E731
    print(f"through the LSTM, whole episodes: RMSE d, mu, kappa {rmse(err)}; per-episode bias {rmse(bias)}, "
          f"residual {rmse(err - bias)}")
    for a in (1.0, 0.5, 0.3, 0.2):
        out = []
        for est, truth in single:
            f = est.copy()
            for t in range(1, len(f)):
                f[t] = a * est[t] + (1 - a) * f[t - 1]
            out.append(f - truth)
        print(f"single frames, exponential filter a = {a}: RMSE d, mu, kappa {rmse(np.concatenate(out))}")
    for name, other in (("expert data, train split", load_frames(Path(args.run, "data"), "train")),
                        ("perception frames, val split", load_frames(Path(args.run, "perception-frames"), "val"))):
        est = frame_estimates(net, other).double().numpy()
        truth = other.state[:, TARGETS].double().numpy()
        sc = score_arrays(est, truth, other.lane_visible.numpy())
        bins = ", ".join(f"|d| {k}: {b['d']:.3f} ({b['n']})" for k, b in sc["d_bins"].items() if b["n"])
        print(f"{name}, single frames: RMSE d {sc['all']['d']:.3f} m, mean error {(est - truth)[:, 0].mean():+.3f} m "
              f"({len(est)} frames); {bins}")


if __name__ == "__main__":
    main()

"""What the image policies perceive: estimate quality on held-out frames, a linear probe of a
network's image features, and the paper's Fig. 4b (uncertainty propagation) on the frame with
the widest estimate. ``attclf reproduce`` passes the dataset's test split: the validation split
chose ``best.pt``, so scores on it would flatter the checkpoint."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from attclf.state import DATASET, ESTIMATE


def _score(estimate: np.ndarray, truth: np.ndarray) -> dict[str, float]:
    """``corr``, ``rmse`` of an estimate ``(N,)`` against the truth ``(N,)``, and the truth's
    ``std`` (sample standard deviation); ``corr`` is 0 where either side is constant."""
    corr = float(np.corrcoef(estimate, truth)[0, 1]) if estimate.std() > 0 and truth.std() > 0 else 0.0
    return {"corr": corr, "rmse": float(np.sqrt(np.mean((estimate - truth) ** 2))), "std": float(truth.std(ddof=1))}


def perception_quality(net, dataset, max_windows: int = 200) -> dict[str, dict[str, float]]:
    """How well an image policy's state heads see the road: correlation and RMSE of the
    estimated ``d, mu, kappa`` against the truth over (up to ``max_windows``) windows.

    Also two shortcut detectors for ``d``: its correlation with the steering sensor
    ``delta`` (which the heads also get), and with the estimate the same windows give when
    every image is replaced by one fixed frame (``frozen``; near 1 means the image does not
    move the estimate at all).
    """
    from attclf.policies import policy_inputs

    keys = ("d", "mu", "kappa", "frozen_d", "delta")
    est, true = {k: [] for k in keys}, {k: [] for k in ("d", "mu", "kappa", "delta")}
    fixed = dataset[0]["image"][:1]
    with torch.inference_mode():
        for i in range(0, len(dataset), max(1, len(dataset) // max_windows)):
            item = dataset[i]
            heads, _ = net.heads(policy_inputs(net.kind, item["state"][None], item["image"][None]), None)
            frozen, _ = net.heads(policy_inputs(net.kind, item["state"][None], fixed.expand_as(item["image"])[None]), None)
            for k in ("d", "mu", "kappa"):
                est[k].append(getattr(heads, f"{k}_mean")[0].double())
            est["frozen_d"].append(frozen.d_mean[0].double())
            for k in true:
                true[k].append(item["state"][:, DATASET.index(k)].double())

    cat = lambda parts: torch.cat(parts).numpy()  # noqa: E731
    out = {k: _score(cat(est[k]), cat(true[k])) for k in ESTIMATE.names}
    d_hat = cat(est["d"])
    out["d"]["corr_delta"] = _score(d_hat, cat(true["delta"]))["corr"]
    out["d"]["corr_frozen"] = _score(d_hat, cat(est["frozen_d"]))["corr"]
    return out




def _features(net, dataset, max_windows: int) -> tuple[np.ndarray, np.ndarray]:
    """``(F (N, hidden), Y (N, 3))``: the image features its heads see (the LSTM output, no
    sensors) and the true ``d, mu, kappa`` of every frame of up to ``max_windows`` windows."""
    feats, targets = [], []
    with torch.inference_mode():
        for i in range(0, len(dataset), max(1, len(dataset) // max_windows)):
            item = dataset[i]
            f, _ = net.backbone(item["image"][None])
            feats.append(f[0].double().numpy())
            targets.append(item["state"][:, DATASET.take(ESTIMATE)].double().numpy())
    return np.concatenate(feats), np.concatenate(targets)


def linear_probe(net, train_set, val_set, max_windows: int = 300, ridge: float = 1e-3) -> dict[str, dict[str, float]]:
    """How much of ``d, mu, kappa`` an image policy's features hold, read out linearly.

    A ridge regression (penalty ``ridge`` on standardised features) from the LSTM output of
    ``net``'s backbone to the true ``d, mu, kappa``, fitted on the frames of ``train_set``
    windows and scored on ``val_set``'s (the test split in ``attclf reproduce``). For V-E2E, which has no state heads, it says whether
    its features would support the estimates a CLF needs.

    Returns:
        ``{"d"|"mu"|"kappa": {"corr", "rmse", "std"}}`` on the ``val_set`` frames, the fields of
        :func:`perception_quality`.
    """
    F, Y = _features(net, train_set, max_windows)
    mean, scale = F.mean(0), F.std(0) + 1e-9
    X = np.column_stack([(F - mean) / scale, np.ones(len(F))])
    penalty = ridge * len(F) * np.diag(np.r_[np.ones(F.shape[1]), 0.0])  # the intercept is not penalised
    W = np.linalg.solve(X.T @ X + penalty, X.T @ Y)
    Fv, Yv = _features(net, val_set, max_windows)
    P = np.column_stack([(Fv - mean) / scale, np.ones(len(Fv))]) @ W
    return {k: _score(P[:, j], Yv[:, j]) for j, k in enumerate(ESTIMATE.names)}


def uncertainty_figure(net, dataset, path: Path, samples: int) -> None:
    """The paper's Fig. 4b on one frame of ``dataset``: the frame with the widest d estimate."""
    from attclf.policies import policy_inputs
    from attclf.uncertainty import UncertaintyConfig, plot_propagation, propagate

    best, best_var = None, -np.inf
    with torch.inference_mode():
        for i in range(0, len(dataset), max(1, len(dataset) // 32)):
            item = dataset[i]
            heads, _ = net.heads(policy_inputs(net.kind, item["state"][None], item["image"][None]), None)
            var = float(heads.d_logvar[0, -1])
            if var > best_var:
                best, best_var = heads, var
    # Head outputs are (1, T, ...): the last frame of the window.
    h = {k: v[0, -1].double() for k, v in vars(best).items() if isinstance(v, torch.Tensor)}
    mean = torch.stack([h["d_mean"], h["mu_mean"], h["kappa_mean"]])
    log_var = torch.stack([h["d_logvar"], h["mu_logvar"], h["kappa_logvar"]])
    c = net.config.clf
    result = propagate(mean, log_var, *(float(h[k]) for k in ("v", "delta", "k1", "k2", "c1")), h["u_ref"],
                       UncertaintyConfig(num_samples=max(samples, 100)), torch.Generator().manual_seed(0),
                       eps=c.eps, H=(c.H_a, c.H_omega), slack_weight=c.slack_weight, params=net.config.vehicle)
    plot_propagation(result, path)

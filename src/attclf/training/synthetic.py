"""A small synthetic lane-keeping dataset in the exact schema of ``docs/dataset_schema.md``.

For tests, benchmarks and development while the real generator (``attclf.data``) is not
there. Each episode is a closed-loop run of the car model (eq. 12, RK4) on a road of constant
curvature under a simple steering law with noise added to the applied control; the labels are
the law's clean control, so the map image -> control is learnable. Frames are drawn with a
pinhole model: grey road, white centre line, yellow edges, whose position and bend encode
``d``, ``mu`` and ``kappa``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch.utils.data import Dataset

from attclf.dynamics import DELTA, MU, D, V, VehicleParams, rk4_step


@dataclass(frozen=True)
class SyntheticConfig:
    """Synthetic dataset.

    Attributes:
        episodes: number of episodes.
        episode_len: frames per episode.
        seq_len: frames per item (window).
        window_stride: frames between the starts of consecutive windows.
        height: image height [px].
        width: image width [px].
        dt: control period [s].
        invalid_fraction: fraction of frames marked ``valid = False`` (their control is NaN,
            so an unmasked loss would show it).
        seed: everything is drawn from this seed.
    """

    episodes: int = 8
    episode_len: int = 40
    seq_len: int = 8
    window_stride: int = 8
    height: int = 64
    width: int = 160
    dt: float = 0.1
    invalid_fraction: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        if self.episodes < 1 or self.seq_len < 1 or self.episode_len < self.seq_len or self.window_stride < 1:
            raise ValueError(f"SyntheticConfig needs episodes >= 1 and episode_len >= seq_len >= 1, "
                             f"window_stride >= 1; got {self}")
        if self.height < 8 or self.width < 8 or not self.dt > 0 or not 0 <= self.invalid_fraction < 1:
            raise ValueError(f"SyntheticConfig has a bad image size, dt or invalid_fraction: {self}")


def expert_control(x: torch.Tensor, kappa: torch.Tensor, params: VehicleParams = VehicleParams()) -> torch.Tensor:
    """The synthetic expert: feed-forward steering for the curve plus feedback on d, mu, and
    speed holding at 8 m/s. ``x (N, 5)``, ``kappa (N,)`` -> ``u (N, 2)`` inside the box."""
    wheelbase = params.l_r + params.l_f
    delta_des = torch.atan(wheelbase * kappa) - 0.12 * x[:, D] - 0.5 * x[:, MU]
    u_omega = torch.clamp(2.0 * (delta_des - x[:, DELTA]), -params.u_omega_max, params.u_omega_max)
    u_a = torch.clamp(1.0 * (8.0 - x[:, V]), -params.u_a_max, params.u_a_max)
    return torch.stack((u_a, u_omega), dim=-1)


def render(d: np.ndarray, mu: np.ndarray, kappa: np.ndarray, height: int, width: int,
           brightness: np.ndarray) -> np.ndarray:
    """Frames ``(N, 3, H, W)`` uint8 for states ``d, mu, kappa (N,)`` [m, rad, 1/m]."""
    horizon = height // 3
    fx = (width / 2) / math.tan(math.radians(60))
    rows = np.arange(horizon + 1, height) + 0.5
    z = 1.5 * fx / (rows - horizon)                          # forward distance of each ground row [m]
    cols = np.arange(width) + 0.5
    y = (width / 2 - cols)[None, :] * z[:, None] / fx        # lateral position, left positive [m]
    yc = (-d[:, None] - mu[:, None] * z[None] + 0.5 * kappa[:, None] * z[None] ** 2)[:, :, None]
    off = np.abs(y[None] - yc)                               # (N, rows, W) distance to the centre line
    img = np.empty((len(d), 3, height, width), dtype=np.float32)
    img[:, :, : horizon + 1] = np.array([0.45, 0.6, 0.85], dtype=np.float32)[None, :, None, None]
    ground = np.where(off < 2.0, 0.35, 0.15)[:, None] * np.ones((1, 3, 1, 1), dtype=np.float32)
    line = (off < 0.12)[:, None]
    edge = (np.abs(off - 2.0) < 0.12)[:, None]
    ground = np.where(line, 0.95, ground)
    ground = np.where(edge, np.array([0.9, 0.8, 0.1], dtype=np.float32)[None, :, None, None], ground)
    img[:, :, horizon + 1:] = ground
    img *= brightness[:, None, None, None]
    return np.clip(img * 255, 0, 255).astype(np.uint8)


class SyntheticLaneDataset(Dataset):
    """Windows of ``seq_len`` frames, items as in ``docs/dataset_schema.md``.

    Items: ``image (T, 3, H, W) uint8``, ``state (T, 6) float32`` = ``(s, d, mu, v, delta,
    kappa)``, ``control (T, 2) float32``, ``valid (T,) bool``, ``episode () int64``,
    ``step (T,) int64``.
    """

    def __init__(self, config: SyntheticConfig = SyntheticConfig(), params: VehicleParams = VehicleParams()) -> None:
        self.config = cfg = config
        gen = torch.Generator().manual_seed(cfg.seed)
        rng = np.random.default_rng(cfg.seed)
        E, L = cfg.episodes, cfg.episode_len
        u = lambda lo, hi: lo + (hi - lo) * torch.rand(E, generator=gen, dtype=torch.float64)  # noqa: E731
        kappa = u(-0.04, 0.04)
        x = torch.stack((torch.zeros(E, dtype=torch.float64), u(-1.5, 1.5), u(-0.3, 0.3), u(6.0, 10.0),
                         torch.zeros(E, dtype=torch.float64)), dim=-1)
        states, controls = [], []
        for _ in range(L):
            uc = expert_control(x, kappa, params)
            states.append(torch.cat((x, kappa.unsqueeze(-1)), dim=-1))
            controls.append(uc)
            noise = torch.randn(E, 2, generator=gen, dtype=torch.float64) * torch.tensor([0.5, 0.15], dtype=torch.float64)
            x = rk4_step(x, uc + noise, cfg.dt, lambda s: kappa, params)
        self.state = torch.stack(states, 1).to(torch.float32)            # (E, L, 6)
        self.control = torch.stack(controls, 1).to(torch.float32)        # (E, L, 2)
        st = self.state.numpy()
        brightness = rng.uniform(0.7, 1.2, size=E).repeat(L)
        self.image = torch.empty(E, L, 3, cfg.height, cfg.width, dtype=torch.uint8)
        for e in range(E):  # one episode at a time: render's float buffers are 4x the frames' size
            self.image[e] = torch.from_numpy(render(st[e, :, 1], st[e, :, 2], st[e, :, 5], cfg.height, cfg.width,
                                                    brightness[e * L:(e + 1) * L]))
        self.valid = torch.from_numpy(rng.uniform(size=(E, L)) >= cfg.invalid_fraction)
        self.control[~self.valid] = float("nan")
        self.windows = [(e, t) for e in range(E) for t in range(0, L - cfg.seq_len + 1, cfg.window_stride)]

    def __len__(self) -> int:
        return len(self.windows)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        e, t = self.windows[i]
        sl = slice(t, t + self.config.seq_len)
        return {"image": self.image[e, sl], "state": self.state[e, sl], "control": self.control[e, sl],
                "valid": self.valid[e, sl], "episode": torch.tensor(e, dtype=torch.int64),
                "step": torch.arange(t, t + self.config.seq_len, dtype=torch.int64)}

    @property
    def num_frames(self) -> int:
        return self.config.episodes * self.config.episode_len


def synthetic_splits(config: SyntheticConfig = SyntheticConfig(), val_episodes: int = 2
                     ) -> tuple[SyntheticLaneDataset, SyntheticLaneDataset]:
    """Train and validation sets with disjoint episodes (different seeds)."""
    from dataclasses import replace

    val = replace(config, episodes=val_episodes, seed=config.seed + 10_000)
    return SyntheticLaneDataset(config), SyntheticLaneDataset(val)

"""The camera's sensor: glare bloom, blur, exposure, vignetting, display curve and noise.

Sensor noise is a window into a fixed noise bank at an offset hashed from (frame, scene), so
frames are reproducible without RNG state.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from attclf.sim.batch import Params
from attclf.sim.camera import Camera

_NOISE_SPAN = 1 << 16  # noise-bank window offsets per frame


class Sensor:
    """The sensor stage of one camera: vignetting map and noise bank precomputed."""

    def __init__(self, cam: Camera) -> None:
        H, W = cam.shape
        v = torch.arange(H, dtype=torch.float32) + 0.5
        u = torch.arange(W, dtype=torch.float32) + 0.5
        yy, xx = torch.meshgrid(v / H - 0.5, u / W - 0.5, indexing="ij")
        self.vig = (xx**2 + yy**2).reshape(-1) * 2.0
        # Sensor noise bank: uniform noise with unit variance (3.46 = sqrt(12)) in 8-bit units;
        # a frame reads H*W consecutive values from an offset hashed from (frame, scene).
        gen = torch.Generator().manual_seed(20230601)
        bank = (torch.rand(H * W + _NOISE_SPAN, generator=gen) - 0.5) * (3.46 * 255.0)
        self._noise = bank.as_strided((_NOISE_SPAN, H * W), (1, 1))
        self._half = torch.tensor(0.5)
        self._zero = torch.tensor(0.0)

    def __call__(self, img: Tensor, p: Params, cos_sun: Tensor, glare: np.ndarray, frame: Tensor,
                        dst: Tensor) -> None:
        """Glare, blur, exposure, vignetting, display curve and noise on ``img (B, 3, H, W)``,
        written to ``dst (B, H, W, 3)`` uint8."""
        B, _, H, W = img.shape
        flat = img.view(B, 3, H * W)
        if glare.size:
            # Glare: bloom and a veil around the sun that also covers the ground and objects.
            g = torch.from_numpy(glare)
            c = cos_sun[g]
            x = (c - 0.9).clamp_(min=0) * 10
            veil = (c - 0.2).clamp_(min=0) * 1.25
            bloom = x.mul_(x).mul_(1.5).addcmul_(veil, veil, value=0.35)
            flat[g] += torch.bmm((p["glare"] * p["sun_rgb"])[g][:, :, None], bloom[:, None])
        blur = p.rows("blur")
        if blur.size:
            # A 3x3 box blur (separable; border rows and columns blur along the border only),
            # mixed in by the scene's blur amount. Slices and in-place sums: far cheaper on
            # CPU than avg_pool2d or a depthwise conv2d at these sizes.
            g = torch.from_numpy(blur)
            x = img[g]
            soft = x.clone()
            soft[:, :, 1:-1].add_(x[:, :, :-2]).add_(x[:, :, 2:]).mul_(1 / 3)
            soft2 = soft.clone()
            soft2[..., 1:-1].add_(soft[..., :-2]).add_(soft[..., 2:]).mul_(1 / 3)
            img[g] = x.lerp_(soft2, p["blur"][g][:, :, None, None])
        # Exposure and vignetting (gain g > 0), then the display transfer: a sqrt curve (about
        # gamma 1/2) keeps dark scenes legible; sensor noise is added after it so its visible
        # strength does not depend on brightness. sqrt(clamp(g x, 0, 1)) is computed as
        # sqrt(g) sqrt(clamp(x, 0, 1/g)), the sqrt(g) folded into the last pass.
        gain = torch.mul(self.vig, -p["vignette"]).add_(1).mul_(p["exposure"])  # (B, H*W)
        flat.clamp_(min=self._zero, max=gain.reciprocal()[:, None]).sqrt_()
        # clamp(x + n, 0, 1) * 255 + 0.5, as one pass: 255 x + (255 n + 0.5) clamped.
        noise = torch.addcmul(self._half, self._noise[noise_offsets(frame, p["noise_seed"][:, 0])], p["noise_std"])
        y = torch.addcmul(noise[:, None], flat, gain.sqrt_().mul_(255.0)[:, None]).clamp_(0.5, 255.5)
        # To uint8 (truncation), channels-last: one strided write per channel is the cheapest
        # transpose torch has on CPU here (permute + copy costs about twice as much).
        for ch in range(3):
            dst[..., ch] = y[:, ch].view(B, H, W)


def noise_offsets(frame: Tensor, seed: Tensor) -> Tensor:
    """Noise-bank window per frame ``(B,)`` int64: an integer hash of (frame, scene seed)."""
    k = frame.long() * 1_000_003 + seed.long() * 7_919 + 12_345
    k = (k ^ (k >> 7)) * 2_654_435_761
    return (k ^ (k >> 13)) % _NOISE_SPAN

"""The paper's vision backbone (Sec. 5.2, "Model & Learning"): 5-layer CNN + 64-unit LSTM.

``image (B, T, 3, H, W) uint8 -> features (B, T, lstm_hidden)``, with the LSTM state carried
across calls so a controller can feed one frame at a time.

The CNN is five 3x3 convolutions with channels (24, 36, 48, 64, 64), each followed by group
norm and a ReLU, then average pooling to a coarse grid. Strides are not given in the paper (they depend
on the input size), so :func:`auto_strides` picks them: stride 2 while the feature map stays at
least ``min_feature`` pixels on its short side, stride 1 after that.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import Literal, cast

import torch
import torch.nn.functional as F
from torch import Tensor, nn

PAPER_CHANNELS = (24, 36, 48, 64, 64)

LSTMState = tuple[Tensor, Tensor]


@dataclass(frozen=True)
class BackboneConfig:
    """CNN + LSTM feature extractor.

    Attributes:
        height: input image height [px] (the camera's; default images are 64 x 160).
        width: input image width [px].
        crop_top: rows removed from the top of every frame before the CNN [px] (sky carries
            no lane information; the paper used a region of interest).
        channels: output channels of the five 3x3 convolutions.
        strides: stride of each convolution; empty means "choose from the input size".
        min_feature: smallest short side of a feature map that auto strides still halve [px].
        groups: group-norm groups (must divide every channel count).
        pool: rows and columns of the average pooling after the last convolution. A global
            average (1, 1) throws away *where* the lane lines are, which is what the lateral
            offset is (the networks then learn nothing about d); a coarse grid keeps it.
        readout: how the last feature map becomes a vector: ``"pool"``, the average pooling
            above (the paper's), ``channels[-1] * pool[0] * pool[1]`` features; ``"keypoints"``,
            a spatial softmax per channel (Levine et al. 2016), the expected image position
            ``(x, y)`` in ``[-1, 1]`` of each channel's activation, ``2 * channels[-1]``
            features, with one learned softmax temperature.
        lstm_hidden: LSTM hidden units.
    """

    height: int = 64
    width: int = 160
    crop_top: int = 0
    channels: tuple[int, ...] = PAPER_CHANNELS
    strides: tuple[int, ...] = ()
    min_feature: int = 4
    groups: int = 4
    pool: tuple[int, int] = (2, 5)
    readout: Literal["pool", "keypoints"] = "pool"
    lstm_hidden: int = 64

    def __post_init__(self) -> None:
        if not (8 <= self.height <= 1024 and 8 <= self.width <= 2048):
            raise ValueError(f"BackboneConfig needs 8 <= height <= 1024 and 8 <= width <= 2048, "
                             f"got {self.height} x {self.width}")
        if not 0 <= self.crop_top <= self.height - 8:
            raise ValueError(f"BackboneConfig.crop_top must be in [0, height - 8], got {self.crop_top}")
        if len(self.channels) < 1 or any(c < 1 for c in self.channels):
            raise ValueError(f"BackboneConfig.channels must be positive, got {self.channels}")
        if self.strides and (len(self.strides) != len(self.channels) or any(s not in (1, 2, 3, 4) for s in self.strides)):
            raise ValueError(f"BackboneConfig.strides needs one stride in 1..4 per layer "
                             f"({len(self.channels)} layers), got {self.strides}")
        if self.min_feature < 1:
            raise ValueError(f"BackboneConfig.min_feature must be >= 1, got {self.min_feature}")
        if self.groups < 1 or any(c % self.groups for c in self.channels):
            raise ValueError(f"BackboneConfig.groups={self.groups} must divide every channel count {self.channels}")
        if len(self.pool) != 2 or min(self.pool) < 1:
            raise ValueError(f"BackboneConfig.pool must be two positive sizes, got {self.pool}")
        if self.readout not in ("pool", "keypoints"):
            raise ValueError(f"BackboneConfig.readout must be 'pool' or 'keypoints', got {self.readout!r}")
        if self.lstm_hidden < 1:
            raise ValueError(f"BackboneConfig.lstm_hidden must be >= 1, got {self.lstm_hidden}")

    @property
    def input_height(self) -> int:
        """Rows the CNN sees after the crop [px]."""
        return self.height - self.crop_top

    def resolved_strides(self) -> tuple[int, ...]:
        return self.strides or auto_strides(self.input_height, self.width, len(self.channels), self.min_feature)


def _conv_out(n: int, stride: int) -> int:
    # kernel 3, padding 1
    return (n - 1) // stride + 1


def auto_strides(height: int, width: int, layers: int = 5, min_feature: int = 4) -> tuple[int, ...]:
    """Stride 2 for each layer whose output keeps ``min(h, w) >= min_feature``, then stride 1.

    64 x 160 -> (2, 2, 2, 2, 1): maps 32x80, 16x40, 8x20, 4x10, 4x10.
    200 x 320 -> (2, 2, 2, 2, 2): 100x160 ... 7x10.
    """
    strides, h, w = [], height, width
    for _ in range(layers):
        s = 2 if min(_conv_out(h, 2), _conv_out(w, 2)) >= min_feature else 1
        h, w = _conv_out(h, s), _conv_out(w, s)
        strides.append(s)
    return tuple(strides)


class ConvEncoder(nn.Module):
    """``image (N, 3, H, W) uint8 -> (N, out_dim)`` float32 (``out_dim`` by ``BackboneConfig.readout``).

    Pixels are scaled to ``[-0.5, 0.5]`` inside the module so training and deployment cannot
    disagree on preprocessing. Runs in channels-last layout: on CPU that is 1.5-3x faster for
    these small convolutions.

    Attributes:
        autocast_dtype: ``None`` (float32), or a lower precision (``torch.bfloat16``) the
            convolutions run in under ``torch.autocast``; the output is float32 either way.
            Set by training (mixed precision on a GPU), not part of the policy's config.
    """

    def __init__(self, config: BackboneConfig) -> None:
        super().__init__()
        self.config = config
        layers: list[nn.Module] = []
        c_in = 3
        for c_out, s in zip(config.channels, config.resolved_strides()):
            layers += [nn.Conv2d(c_in, c_out, 3, s, 1), nn.GroupNorm(config.groups, c_out), nn.ReLU(inplace=True)]
            c_in = c_out
        self.layers = nn.Sequential(*layers)
        self.pool = nn.AdaptiveAvgPool2d(config.pool)
        if config.readout == "keypoints":
            # log of the spatial softmax's inverse temperature (learned; 1 at start)
            self.log_alpha = nn.Parameter(torch.zeros(()))
            self.out_dim = 2 * c_in
        else:
            self.out_dim = c_in * config.pool[0] * config.pool[1]
        self.autocast_dtype: torch.dtype | None = None
        self.to(memory_format=torch.channels_last)  # type: ignore[call-overload]  # Module.to takes memory_format; torch's overloads omit it

    def forward(self, image: Tensor) -> Tensor:
        if self.autocast_dtype is None:
            return self._forward(image)
        with torch.autocast(image.device.type, dtype=self.autocast_dtype):
            return self._forward(image).float()

    def _forward(self, image: Tensor) -> Tensor:
        cfg = self.config
        if image.dtype != torch.uint8 or image.ndim != 4 or tuple(image.shape[1:]) != (3, cfg.height, cfg.width):
            raise ValueError(f"image must be uint8 (N, 3, {cfg.height}, {cfg.width}), got "
                             f"{image.dtype} {tuple(image.shape)}")
        x = image[:, :, cfg.crop_top:] if cfg.crop_top else image
        x = x.contiguous(memory_format=torch.channels_last).to(torch.float32).mul_(1.0 / 255).sub_(0.5)
        # The layers are called functionally, not through nn.Sequential: at batch 1 the
        # module-call overhead of 15 small modules is ~10% of the CNN's time.
        layers = iter(self.layers)  # (Sequential[i] costs a few us per lookup)
        blocks = cast("Iterator[tuple[nn.Conv2d, nn.GroupNorm, nn.ReLU]]", zip(layers, layers, layers))
        for conv, norm, _ in blocks:
            x = F.conv2d(x, conv.weight, conv.bias, conv.stride, conv.padding)
            x = F.group_norm(x, norm.num_groups, norm.weight, norm.bias, norm.eps).relu_()
        if cfg.readout == "keypoints":
            return spatial_softmax(x, self.log_alpha.exp())
        return F.adaptive_avg_pool2d(x, self.config.pool).flatten(1)


def spatial_softmax(x: Tensor, alpha: Tensor) -> Tensor:
    """Keypoints of a feature map ``x (N, C, h, w)``: per channel the softmax of ``alpha * x``
    over the ``h * w`` positions, and the expected position under it, ``(N, 2C)`` as
    ``(x_1..x_C, y_1..y_C)`` in ``[-1, 1]`` (left/top -1; cell centres, so a 1-wide axis reads 0)."""
    N, C, h, w = x.shape
    prob = torch.softmax(alpha * x.reshape(N, C, h * w), dim=-1).view(N, C, h, w)
    xs = torch.linspace(-1.0, 1.0, w, device=x.device, dtype=prob.dtype) if w > 1 else prob.new_zeros(1)
    ys = torch.linspace(-1.0, 1.0, h, device=x.device, dtype=prob.dtype) if h > 1 else prob.new_zeros(1)
    return torch.cat([(prob.sum(2) * xs).sum(-1), (prob.sum(3) * ys).sum(-1)], dim=1)


class CNNLSTM(nn.Module):
    """``image (B, T, 3, H, W) uint8 -> features (B, T, lstm_hidden)`` and the new LSTM state.

    Over a training window the LSTM starts from zeros (truncated back-propagation through
    time over the window); a controller passes the returned state back in at the next frame.
    """

    def __init__(self, config: BackboneConfig) -> None:
        super().__init__()
        self.config = config
        self.encoder = ConvEncoder(config)
        self.lstm = nn.LSTM(self.encoder.out_dim, config.lstm_hidden, batch_first=True)
        self.out_dim = config.lstm_hidden

    def forward(self, image: Tensor, hidden: LSTMState | None = None) -> tuple[Tensor, LSTMState]:
        if image.ndim != 5:
            raise ValueError(f"image must be (B, T, 3, H, W), got {tuple(image.shape)}")
        B, T = image.shape[:2]
        feats = self.encoder(image.reshape(B * T, *image.shape[2:]))
        if T == 1:
            return self.lstm_step(feats, hidden)
        return self.lstm(feats.reshape(B, T, -1), hidden)

    def lstm_step(self, x: Tensor, hidden: LSTMState | None = None) -> tuple[Tensor, LSTMState]:
        """One LSTM step ``x (B, in) -> out (B, 1, hidden)`` and the new state, the same
        arithmetic as ``self.lstm`` on a length-1 sequence (gate order i, f, g, o).

        ``nn.LSTM`` costs ~0.3 ms per call at batch 1 on one CPU thread; the ten tensor ops
        of a single cell cost ~0.04 ms. Differentiable; used whenever ``T == 1``.
        """
        lstm, n = self.lstm, self.config.lstm_hidden
        # nn.LSTM registers its weights by name at run time; to the type checker they are Tensors
        w_ih, w_hh = cast(Tensor, lstm.weight_ih_l0), cast(Tensor, lstm.weight_hh_l0)
        b_ih, b_hh = cast(Tensor, lstm.bias_ih_l0), cast(Tensor, lstm.bias_hh_l0)
        gates = torch.addmm(b_ih, x, w_ih.t())
        if hidden is None:
            gates = gates + b_hh
        else:
            gates = torch.addmm(gates + b_hh, hidden[0][0], w_hh.t())
        ifo = torch.sigmoid(gates)
        g = torch.tanh(gates[:, 2 * n:3 * n])
        c = ifo[:, :n] * g
        if hidden is not None:
            c = torch.addcmul(c, ifo[:, n:2 * n], hidden[1][0])
        h = ifo[:, 3 * n:] * torch.tanh(c)
        return h.unsqueeze(1), (h.unsqueeze(0), c.unsqueeze(0))


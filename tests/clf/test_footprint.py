"""The barrier's footprint: its checks, the scales through the grown rectangle's corners, the
heading-aware growth, and the float inflation equal to the array one."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from attclf.clf.footprint import Footprint, inflate, inflate_one


def test_footprint_checks_and_shape():
    for bad in ({"heading_eps": 0.0}, {"power": 3}, {"power": 0}, {"stretch": 1.0}, {"stretch": float("inf")}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            Footprint(**bad)  # type: ignore[arg-type]
    assert Footprint().shape.eps is None and Footprint().scales == (2 ** (1 / 8), 2 ** (1 / 8))
    fp = Footprint(2.0, 1.0, 0.1, heading_eps=0.2, power=2, stretch=2.0)
    k_s, k_d = fp.scales
    assert k_s == 2.0 and k_s**-2 + k_d**-2 == pytest.approx(1.0)  # through the rectangle's corners
    assert fp.shape.half_length == pytest.approx(2.0 * k_d) and fp.shape.power == 2


@pytest.mark.parametrize("footprint", [Footprint(2.0, 1.0, 0.4), Footprint(2.0, 1.0, 0.4, heading_eps=0.1),
                                       Footprint(2.0, 1.0, 0.4, heading_eps=0.1, power=2, stretch=2.5)])
def test_inflate_grows_and_scales_and_its_float_form_is_the_same(footprint):
    truths = np.array([[12.0, -1.4, 2.2, 0.9], [30.5, 0.8, 0.3, 0.3]])
    grown = inflate(truths, footprint)
    np.testing.assert_array_equal(inflate_one(truths.tolist(), footprint), grown)
    np.testing.assert_array_equal(inflate(torch.from_numpy(truths), footprint).numpy(), grown)
    k_s, k_d = footprint.scales
    reach = math.hypot(2.0, 1.0) if footprint.heading_eps else 2.0  # the turned car's longest reach
    np.testing.assert_allclose(grown[:, 2], (truths[:, 2] + reach + 0.4) * k_s, rtol=1e-15)
    np.testing.assert_allclose(grown[:, 3], (truths[:, 3] + (0 if footprint.heading_eps else 1.0) + 0.4) * k_d,
                               rtol=1e-15)
    np.testing.assert_array_equal(grown[:, :2], truths[:, :2])

"""The contact sheet's grid: chunked rendering gives the frames of one batched call."""

import numpy as np

import attclf.sim.contact_sheet as contact_sheet
from attclf.sim.camera import CameraConfig
from attclf.sim.contact_sheet import ContactSheetConfig, make_sheet


def test_the_sheet_does_not_depend_on_the_render_chunk(monkeypatch):
    cfg = ContactSheetConfig(rows=2, cols=3, glare_rows=1, scale=1, camera=CameraConfig(height=24, width=60))
    whole, factors = make_sheet(cfg)
    monkeypatch.setattr(contact_sheet, "_CHUNK", 4)  # 6 cells in chunks of 4 and 2
    chunked, _ = make_sheet(cfg)
    assert whole.shape == (2 * 24 + 2, 3 * 60 + 4, 3) and np.ptp(whole) > 50
    np.testing.assert_array_equal(whole, chunked)
    assert [f["glare"] for f in factors] == [False] * 3 + [True] * 3

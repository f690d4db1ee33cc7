"""attclf.data.dataset: non-finite data is an error at read time, naming the file, field and rows."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from attclf.control.nmpc import NMPCController
from attclf.data import DatasetError, SequenceDataset, tiny_preset
from attclf.data.generation import rollout_chunk, write_chunk
from attclf.data.schema import chunk_name

CFG = dataclasses.replace(tiny_preset(), episodes=1, steps=6)


@pytest.fixture(scope="module")
def arrays():
    return rollout_chunk(CFG, 0, NMPCController(CFG.nmpc))


def _write(tmp_path, arrays, **changes):
    a = {k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in arrays.items()}
    for key, (row, value) in changes.items():
        a[key][row] = value
    path = tmp_path / chunk_name(0)
    write_chunk(path, a, CFG, 0, 0.0)
    return SequenceDataset(path, split="all", seq_len=6)


def test_clean_chunk_reads(arrays, tmp_path):
    item = _write(tmp_path, arrays)[0]
    assert torch.isfinite(item["state"]).all() and item["valid"].all()


def test_nan_control_marked_valid_is_an_error_naming_file_and_rows(arrays, tmp_path):
    ds = _write(tmp_path, arrays, control=(2, np.nan))
    with pytest.raises(DatasetError, match=rf"{chunk_name(0)}: non-finite control labels marked valid in rows 2 "):
        ds[0]


def test_nan_control_marked_invalid_is_masked_not_an_error(arrays, tmp_path):
    a = {k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in arrays.items()}
    a["control"][3] = np.nan
    a["valid"][3] = False
    path = tmp_path / chunk_name(0)
    write_chunk(path, a, CFG, 0, 0.0)
    item = SequenceDataset(path, split="all", seq_len=6)[0]
    assert torch.isnan(item["control"][3]).all() and torch.isfinite(item["control"][[0, 1, 2, 4, 5]]).all()


@pytest.mark.parametrize("value", [np.nan, np.inf])
def test_non_finite_state_is_an_error(arrays, tmp_path, value):
    ds = _write(tmp_path, arrays, state=(4, value))
    with pytest.raises(DatasetError, match="non-finite state values in rows 4 "):
        ds[0]

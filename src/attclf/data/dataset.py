"""``SequenceDataset``: windows of consecutive frames of one episode, for the CNN+LSTM."""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import h5py
import numpy as np
import torch
from torch.utils.data import Dataset

from attclf.data.schema import (
    CHUNK_GLOB,
    MANIFEST,
    SPLITS,
    DatasetError,
    check_identity,
    check_manifest_identity,
    chunk_name,
    episode_table,
    open_chunk,
    read_manifest,
    split_of,
)

# At most _MAX_OPEN chunk files open per process, each with a _CHUNK_CACHE-byte HDF5 chunk cache
# (a few image chunks): bounded memory however many files a paper-size dataset has.
_MAX_OPEN = 16
_CHUNK_CACHE = 8 << 20


def _resolve(path_or_paths: str | os.PathLike | Sequence[str | os.PathLike]
             ) -> tuple[list[Path], tuple[float, ...], dict[Path, dict]]:
    """Chunk files, split shares and, for the files of a dataset folder, the identity its
    manifest says they carry; of one dataset folder, one chunk file, or a list of them."""
    items = [path_or_paths] if isinstance(path_or_paths, (str, os.PathLike)) else list(path_or_paths)
    if not items:
        raise DatasetError("SequenceDataset needs at least one dataset folder or chunk file")
    files: list[Path] = []
    identities: dict[Path, dict] = {}
    shares: tuple[float, ...] | None = None
    for item in map(Path, items):
        if item.is_dir():
            manifest = read_manifest(item)
            identity = check_manifest_identity(item / MANIFEST, manifest)
            want = [item / chunk_name(c) for c in range(int(manifest["n_chunks"]))]
            missing = [p.name for p in want if not p.exists()]
            if missing:
                raise DatasetError(f"{item}: incomplete dataset, {len(missing)} of {len(want)} chunk files missing "
                                   f"(first: {missing[0]}); rerun `attclf generate` with the same settings to finish")
            files += want
            identities.update({p: identity for p in want})
            s = tuple(manifest["config"]["split"])
        elif item.is_file():
            files.append(item)
            s = None
        else:
            raise DatasetError(f"{item}: no such dataset folder or chunk file (expected a folder with "
                               f"manifest.json and {CHUNK_GLOB})")
        if s is not None:
            if shares is not None and s != shares:
                raise DatasetError(f"{item}: split shares {s} differ from those of the other folders {shares}")
            shares = s
    return files, shares or (0.8, 0.1, 0.1), identities


def _check_chunk_identity(path: Path, f: h5py.File, table: dict[str, np.ndarray], expected: dict | None) -> None:
    """A chunk of a folder carries the folder's identity and its own index; any chunk's
    episodes have the seeds its identity says (``seed + id``)."""
    chunk = int(path.name[len("chunk-"):-len(".h5")]) if expected is not None else None
    if expected is not None:
        check_identity(path, f.attrs, expected, chunk)
    elif "identity/seed" not in f.attrs:
        raise DatasetError(f"{path}: no identity/seed attribute; not a chunk of this format")
    seed0 = int(f.attrs["identity/seed"])
    wrong = [int(i) for i, s in zip(table["id"], table["seed"]) if int(s) != seed0 + int(i)]
    if wrong:
        raise DatasetError(f"{path}: episodes/seed of episodes {wrong[:5]} is not identity/seed + episodes/id "
                           f"= {seed0} + id; the file is malformed")


def _check_finite(path: Path, row: int, **arrays: np.ndarray) -> None:
    """``DatasetError`` naming the file, the field and the rows (``row`` + offset) of any
    non-finite value in ``arrays`` (each ``(T, ...)``): such data never trains."""
    for name, a in arrays.items():
        bad = ~np.isfinite(a).reshape(a.shape[0], -1).all(axis=1)
        if bad.any():
            rows = (row + np.flatnonzero(bad)).tolist()
            shown = ", ".join(map(str, rows[:5])) + (", ..." if len(rows) > 5 else "")
            what = "labels marked valid" if name == "control" else "values"
            raise DatasetError(f"{path}: non-finite {name} {what} in rows {shown} ({len(rows)} of the window's "
                               f"{a.shape[0]}); the file is corrupted or was written by a faulty generator")


class SequenceDataset(Dataset):
    """Windows of ``seq_len`` consecutive frames of one episode (``docs/dataset_schema.md``).

    Args:
        path_or_paths: a dataset folder written by ``attclf generate``, one of its chunk files,
            or a list of these.
        split: ``train``, ``val``, ``test`` or ``all``. An episode's split is a hash of its
            seed (:func:`attclf.data.schema.split_of`), so each episode, i.e. each road and
            scene, is in exactly one split.
        seq_len: frames per window ``T``.
        stride: frames between the starts of consecutive windows of an episode (default
            ``seq_len``: non-overlapping). Windows never cross episode boundaries; an
            episode's last ``< stride`` frames may be left out, episodes shorter than
            ``seq_len`` give no window.
        split_shares: override the train/val/test shares (default: the folder's manifest, or
            (0.8, 0.1, 0.1) for bare chunk files).
        images: read the camera frames; ``False`` leaves out the ``image`` key (a state policy
            trains several times faster without decompressing frames it never sees).

    Items: ``image (T, 3, H, W)`` uint8, ``state (T, 6)`` float32 ``(s, d, mu, v, delta, kappa)``,
    ``control (T, 2)`` float32 (NaN where ``valid`` is false, so an unmasked loss shows it),
    ``valid (T,)`` bool, ``episode ()`` int64, ``step (T,)`` int64. A window with a non-finite
    state, or a non-finite control marked valid, is a :class:`DatasetError` naming file and rows.
    """

    def __init__(self, path_or_paths: str | os.PathLike | Sequence[str | os.PathLike], split: str = "train",
                 seq_len: int = 8, stride: int | None = None,
                 split_shares: tuple[float, float, float] | None = None, images: bool = True) -> None:
        if split not in (*SPLITS, "all"):
            raise ValueError(f"split must be one of {SPLITS + ('all',)}, got {split!r}")
        if not (isinstance(seq_len, int) and seq_len >= 1):
            raise ValueError(f"seq_len must be an integer >= 1, got {seq_len!r}")
        stride = seq_len if stride is None else stride
        if not (isinstance(stride, int) and stride >= 1):
            raise ValueError(f"stride must be an integer >= 1, got {stride!r}")
        self.files, shares, identities = _resolve(path_or_paths)
        self.split_shares = tuple(split_shares) if split_shares is not None else shares
        self.split, self.seq_len, self.stride, self.images = split, seq_len, stride, images
        # (file index, first row, episode id) per window; episodes_by_split for inspection.
        windows: list[tuple[int, int, int]] = []
        self.episodes: dict[int, str] = {}
        seen: dict[int, Path] = {}
        self.image_shape: tuple[int, ...] | None = None
        #: obstacle slots per frame (``K``), or None for a dataset without obstacles
        self.obstacle_slots: int | None = None
        for fi, path in enumerate(self.files):
            with open_chunk(path) as f:
                table = episode_table(f)
                _check_chunk_identity(path, f, table, identities.get(path))
                shape = tuple(f["image"].shape[1:])
                slots = int(f["obstacles"].shape[1]) if "obstacles" in f else None
            if fi == 0:
                self.obstacle_slots = slots
            elif slots != self.obstacle_slots:
                raise DatasetError(f"{path}: {slots or 'no'} obstacle slots per frame, the other files' "
                                   f"{self.obstacle_slots or 'none'}: a dataset is all of obstacle data or none")
            if self.image_shape is None:
                self.image_shape = shape
            elif shape != self.image_shape:
                raise DatasetError(f"{path}: images are {shape}, other files' are {self.image_shape}")
            for eid, seed, start, length in zip(table["id"], table["seed"], table["start"], table["length"]):
                eid = int(eid)
                if eid in seen:
                    raise DatasetError(f"{path}: episode {eid} is also in {seen[eid]} (duplicate episode)")
                seen[eid] = path
                name = split_of(int(seed), self.split_shares)
                self.episodes[eid] = name
                if split != "all" and name != split:
                    continue
                for w in range(0, int(length) - seq_len + 1, stride):
                    windows.append((fi, int(start) + w, eid))
        self._windows = np.array(windows, dtype=np.int64).reshape(-1, 3)
        self._handles: dict[int, h5py.File] = {}
        self._pid = os.getpid()

    def __len__(self) -> int:
        return int(self._windows.shape[0])

    def episode_ids(self, split: str | None = None) -> set[int]:
        """Episode ids of ``split`` (default: this dataset's split) among all files read."""
        split = split or self.split
        return {e for e, s in self.episodes.items() if split == "all" or s == split}

    def _file(self, fi: int) -> h5py.File:
        # h5py handles must not cross a fork (DataLoader workers): reopen in each process.
        if os.getpid() != self._pid:
            self._handles, self._pid = {}, os.getpid()
        f = self._handles.pop(fi, None)
        if f is None:
            f = open_chunk(self.files[fi], rdcc_nbytes=_CHUNK_CACHE)
            if len(self._handles) >= _MAX_OPEN:
                oldest = next(iter(self._handles))
                self._handles.pop(oldest).close()
        self._handles[fi] = f  # re-inserted last: dict order is the LRU order
        return f

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        if not -len(self) <= index < len(self):
            raise IndexError(f"window {index} out of range for {len(self)} windows")
        fi, row, eid = (int(v) for v in self._windows[index])
        f = self._file(fi)
        sl = slice(row, row + self.seq_len)
        try:
            image = f["image"][sl] if self.images else None
            state = f["state"][sl]
            control = f["control"][sl]
            valid = f["valid"][sl]
            step = f["step"][sl]
            episode = f["episode"][sl]
            obstacles = f["obstacles"][sl] if self.obstacle_slots else None
            present = f["obstacle_present"][sl] if self.obstacle_slots else None
        except (OSError, ValueError) as exc:
            raise DatasetError(f"{self.files[fi]}: corrupted data in rows {row}..{row + self.seq_len - 1} "
                               f"({exc})") from exc
        if not np.all(episode == eid):
            raise DatasetError(f"{self.files[fi]}: rows {row}..{row + self.seq_len - 1} are not all episode {eid}")
        _check_finite(self.files[fi], row, state=state, control=np.where(valid[:, None], control, 0.0))
        control = np.where(valid[:, None], control, np.float32(np.nan)).astype(np.float32)
        item = {"state": torch.from_numpy(state), "control": torch.from_numpy(control),
                "valid": torch.from_numpy(valid.astype(bool)), "episode": torch.tensor(eid, dtype=torch.int64),
                "step": torch.from_numpy(step.astype(np.int64))}
        if image is not None:
            item["image"] = torch.from_numpy(np.ascontiguousarray(image))
        if obstacles is not None and present is not None:
            _check_finite(self.files[fi], row, obstacles=obstacles)
            item["obstacles"] = torch.from_numpy(obstacles.astype(np.float32))
            item["obstacle_present"] = torch.from_numpy(present.astype(bool))
        return item

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_handles"] = {}
        return state

    def close(self) -> None:
        for f in self._handles.values():
            f.close()
        self._handles = {}

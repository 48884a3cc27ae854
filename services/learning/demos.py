"""Recorded demonstrations and their on-disk format (see also services/learning/FORMAT.md).

A demonstration set is one ``.npz`` file (numpy's zip of ``.npy`` arrays, opened with
``allow_pickle=False`` so a file cannot execute code):

``meta``
    a 0-d unicode array holding a JSON object::

        {"format": "flexcell.demonstrations", "version": 1,
         "task": "pick_and_insert",            # free text naming the task
         "channels": ["shoulder_pan", ...],    # C channel names, unique
         "units": ["rad", ...],                # C unit strings
         "rate_hz": 125.0,                     # sampling rate, or null for unordered samples (Eq. 18)
         "trials": [{"subject": "subject01", "array": "trial_0000", "rate_hz": 125.0}, ...],
         "meta": {...}}                        # anything else (generator, recording site, ...)

``trial_0000``, ``trial_0001``, ...
    float64 arrays of shape (T_i, C), one row per sample, columns in ``channels`` order. Trials may
    have different lengths. A trial's own ``rate_hz`` overrides the set's.

Readers check the format name and version: a newer version, a truncated zip, a missing array or a
channel-count mismatch raise :class:`shared.errors.DecodeError` naming what was expected.
"""

from __future__ import annotations

import json
import os
import tempfile
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from shared.errors import DecodeError, ValidationFailed

FORMAT_NAME = "flexcell.demonstrations"
FORMAT_VERSION = 1


@dataclass
class DemonstrationSet:
    """Trials of one task: ``trials[i]`` is (T_i, C) with columns ``channels``; ``subjects[i]`` who did it."""

    trials: list[np.ndarray]
    subjects: list[str]
    channels: list[str]
    units: list[str] = field(default_factory=list)
    rate_hz: float | None = None
    task: str = ""
    meta: dict[str, Any] = field(default_factory=dict)
    trial_rates: list[float | None] | None = None

    def __post_init__(self) -> None:
        self.trials = [np.ascontiguousarray(np.asarray(t, dtype=np.float64)) for t in self.trials]
        c = len(self.channels)
        if c == 0:
            raise ValidationFailed("expected at least one channel name")
        if len(set(self.channels)) != c:
            raise ValidationFailed(f"expected unique channel names, got {self.channels}")
        if not self.units:
            self.units = [""] * c
        if len(self.units) != c:
            raise ValidationFailed(f"expected {c} units (one per channel), got {len(self.units)}")
        if len(self.subjects) != len(self.trials):
            raise ValidationFailed(f"expected one subject per trial: {len(self.trials)} trials, "
                                   f"{len(self.subjects)} subjects")
        for i, t in enumerate(self.trials):
            if t.ndim != 2 or t.shape[1] != c:
                raise ValidationFailed(f"expected trial {i} of shape (T, {c}) for channels {self.channels}, "
                                       f"got {t.shape}")
            if t.shape[0] == 0:
                raise ValidationFailed(f"trial {i} is empty")
            if not np.isfinite(t).all():
                row = int(np.argwhere(~np.isfinite(t))[0][0])
                raise ValidationFailed(f"expected finite values, trial {i} has NaN/inf at row {row}")
        if self.rate_hz is not None and not self.rate_hz > 0:
            raise ValidationFailed(f"expected a positive rate_hz or None, got {self.rate_hz}")
        if self.trial_rates is not None and len(self.trial_rates) != len(self.trials):
            raise ValidationFailed("expected one trial rate per trial")

    def __len__(self) -> int:
        return len(self.trials)

    @property
    def n_samples(self) -> int:
        return int(sum(t.shape[0] for t in self.trials))

    def rate_of(self, i: int) -> float | None:
        if self.trial_rates is not None and self.trial_rates[i] is not None:
            return self.trial_rates[i]
        return self.rate_hz

    def unique_subjects(self) -> list[str]:
        return list(dict.fromkeys(self.subjects))

    def select(self, keep: list[int]) -> DemonstrationSet:
        return DemonstrationSet(
            trials=[self.trials[i] for i in keep], subjects=[self.subjects[i] for i in keep],
            channels=list(self.channels), units=list(self.units), rate_hz=self.rate_hz, task=self.task,
            meta=dict(self.meta),
            trial_rates=None if self.trial_rates is None else [self.trial_rates[i] for i in keep],
        )

    def by_subject(self, subject: str, exclude: bool = False) -> DemonstrationSet:
        return self.select([i for i, s in enumerate(self.subjects) if (s == subject) != exclude])

    def channel_index(self, names: list[str]) -> list[int]:
        missing = [n for n in names if n not in self.channels]
        if missing:
            raise ValidationFailed(f"unknown channels {missing}; this set has {self.channels}")
        return [self.channels.index(n) for n in names]

    def extend(self, other: DemonstrationSet) -> DemonstrationSet:
        if other.channels != self.channels:
            raise ValidationFailed(f"expected channels {self.channels}, got {other.channels}")
        rates = [self.rate_of(i) for i in range(len(self))] + [other.rate_of(i) for i in range(len(other))]
        return DemonstrationSet(self.trials + other.trials, self.subjects + other.subjects, list(self.channels),
                                list(self.units), self.rate_hz, self.task, dict(self.meta), rates)


def save_demonstrations(demos: DemonstrationSet, path: str | os.PathLike[str]) -> Path:
    """Write ``demos`` atomically (temp file + rename) and return the path."""
    path = Path(path)
    meta = {
        "format": FORMAT_NAME, "version": FORMAT_VERSION, "task": demos.task, "channels": demos.channels,
        "units": demos.units, "rate_hz": demos.rate_hz, "meta": demos.meta,
        "trials": [{"subject": s, "array": f"trial_{i:04d}", "rate_hz": demos.rate_of(i)}
                   for i, s in enumerate(demos.subjects)],
    }
    arrays = {f"trial_{i:04d}": t for i, t in enumerate(demos.trials)}
    atomic_savez(path, meta, arrays)
    return path


def atomic_savez(path: Path, meta: dict[str, Any], arrays: dict[str, np.ndarray]) -> None:
    """Write an ``.npz`` with a JSON ``meta`` entry; the file appears complete or not at all."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            np.savez(fh, meta=np.array(json.dumps(meta, default=_json_default)), **arrays)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    raise TypeError(f"cannot store {type(obj).__name__} in JSON metadata")


def read_npz(path: str | os.PathLike[str], expected_format: str) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """Open an ``.npz`` written by :func:`atomic_savez`, or raise DecodeError saying what is wrong."""
    path = Path(path)
    if not path.is_file():
        raise DecodeError(f"expected a {expected_format} file at {path}, but there is none")
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {name: z[name] for name in z.files}
    except (zipfile.BadZipFile, EOFError, OSError, ValueError, KeyError) as exc:
        raise DecodeError(f"expected a {expected_format} .npz file at {path}; it is truncated or not an npz "
                          f"archive ({type(exc).__name__}: {exc})") from exc
    if "meta" not in arrays:
        raise DecodeError(f"expected a 'meta' entry in {path} ({expected_format}); not a flexcell file")
    try:
        meta = json.loads(str(arrays.pop("meta")))
    except json.JSONDecodeError as exc:
        raise DecodeError(f"expected JSON metadata in {path}: {exc}") from exc
    if not isinstance(meta, dict) or meta.get("format") != expected_format:
        got = meta.get("format") if isinstance(meta, dict) else type(meta).__name__
        raise DecodeError(f"expected format {expected_format!r} in {path}, got {got!r}")
    return meta, arrays


def load_demonstrations(path: str | os.PathLike[str]) -> DemonstrationSet:
    """Read a demonstration file written by :func:`save_demonstrations` (any version <= FORMAT_VERSION)."""
    meta, arrays = read_npz(path, FORMAT_NAME)
    version = meta.get("version")
    if not isinstance(version, int) or version > FORMAT_VERSION:
        raise DecodeError(f"{path} is demonstration format version {version!r}; this flexcell reads versions "
                          f"<= {FORMAT_VERSION}; upgrade flexcell")
    try:
        channels = list(meta["channels"])
        trials_meta = list(meta["trials"])
        trials = [arrays[t["array"]] for t in trials_meta]
        subjects = [str(t["subject"]) for t in trials_meta]
        rates = [t.get("rate_hz") for t in trials_meta]
    except KeyError as exc:
        raise DecodeError(f"{path}: expected key/array {exc} in a demonstration file; it is incomplete") from exc
    try:
        return DemonstrationSet(trials=trials, subjects=subjects, channels=channels, units=list(meta.get("units", [])),
                                rate_hz=meta.get("rate_hz"), task=str(meta.get("task", "")),
                                meta=dict(meta.get("meta", {})), trial_rates=rates)
    except ValidationFailed as exc:
        raise DecodeError(f"{path}: {exc}") from exc

"""The one module that knows the ``PosteriorSnapshot`` layout: encode, decode, look up.

``samples`` (M×P float32) and ``weights`` (M float64) are raw little-endian bytes;
``state_arrays`` is an ``.npz`` of the SMC's float64 particles, log-weights and
log-likelihoods and (since issue 29) ``log_z``, every population's log evidence; a snapshot
stored before it has none and decodes with ``log_z`` None (the evidence unknown). ``state``
holds the rest of the sampler state (scale, seen, RNG) as JSON. Every reader (learning,
admin, dashboard, exports, analysis) decodes through ``samples_of``, and takes every per-mode
figure from ``named`` (the modes in the one naming the product reports).
"""

from __future__ import annotations

import io
import math
import re
import zipfile
from collections.abc import Mapping
from dataclasses import dataclass, fields

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session

from app.core.model import ModelSpec
from app.core.naming import NamedPosterior, reported_naming
from app.core.samplers import Posterior, SequentialMonteCarlo
from app.study.models import PosteriorSnapshot


@dataclass
class SnapshotRow:
    """The stored columns of a PosteriorSnapshot (held equal to the table by a test)."""

    iteration: int
    n_samples: int
    n_params: int
    samples: bytes
    weights: bytes
    state_arrays: bytes
    state: dict
    diagnostics: dict
    seconds: float

    def columns(self) -> dict:
        """The column values, for ``PosteriorSnapshot(**row.columns())``."""
        return {f.name: getattr(self, f.name) for f in fields(self)}


SNAPSHOT_COLUMNS = tuple(f.name for f in fields(SnapshotRow))


def row_of(snapshot: PosteriorSnapshot | None) -> SnapshotRow | None:
    """The plain row of a stored snapshot (readable without a session), or None."""
    if snapshot is None:
        return None
    return SnapshotRow(**{name: getattr(snapshot, name) for name in SNAPSHOT_COLUMNS})


def get(*, session: Session, participant_id: str, iteration: int) -> PosteriorSnapshot | None:
    """Return the stored posterior snapshot after ``iteration`` queries, or None."""
    stmt = select(PosteriorSnapshot).where(
        PosteriorSnapshot.participant_id == participant_id,
        PosteriorSnapshot.iteration == iteration,
    )
    return session.scalars(stmt).one_or_none()


def _finite(value: object) -> object:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    return value


def encode(smc: SequentialMonteCarlo, posterior: Posterior, iteration: int) -> SnapshotRow:
    """The snapshot row of the sampler after ``iteration`` queries."""
    state = smc.get_state()
    buf = io.BytesIO()
    arrays = {name: state[name] for name in ("particles", "log_w", "loglik")}
    if state.get("log_z") is not None:
        arrays["log_z"] = state["log_z"]
    np.savez(buf, **arrays)
    samples = np.ascontiguousarray(posterior.samples, dtype="<f4")
    return SnapshotRow(
        iteration=iteration,
        n_samples=int(samples.shape[0]),
        n_params=int(samples.shape[1]),
        samples=samples.tobytes(),
        weights=np.ascontiguousarray(posterior.weights, dtype="<f8").tobytes(),
        state_arrays=buf.getvalue(),
        state={"scale": state["scale"], "seen": state["seen"], "rng": state["rng"]},
        diagnostics=_finite(posterior.diagnostics.as_dict()),
        seconds=float(posterior.diagnostics.seconds),
    )


def _field(row: object, name: str) -> object:
    return row[name] if isinstance(row, Mapping) else getattr(row, name)


def decode_state(row: SnapshotRow | PosteriorSnapshot) -> dict:
    """The ``SequentialMonteCarlo.get_state()`` dict stored in a snapshot."""
    arrays = _read_npz(row.state_arrays)
    out = {name: arrays[name] for name in ("particles", "log_w", "loglik")}
    out["log_z"] = arrays.get("log_z")
    return {**out, **row.state}


# The header np.save writes for a C-ordered little-endian float64 array (format 1.0).
_NPY_HEADER = re.compile(
    rb"\{'descr': '<f8', 'fortran_order': False, 'shape': \(((?:\d+, ?)*\d*)\), \} *\n"
)


def _read_npz(blob: bytes) -> dict[str, np.ndarray]:
    """The arrays of an ``np.savez`` archive, as ``np.load`` reads them (copies), without its
    per-array header parsing for the float64 arrays the sampler stores (others: np.load's)."""
    out = {}
    with zipfile.ZipFile(io.BytesIO(blob)) as archive:
        for info in archive.infolist():
            raw = archive.read(info)  # CRC-checked
            name = info.filename.removesuffix(".npy")
            match = None
            if raw[:8] == b"\x93NUMPY\x01\x00":
                size = 10 + int.from_bytes(raw[8:10], "little")
                match = _NPY_HEADER.fullmatch(raw[10:size])
            if match is None:
                out[name] = np.lib.format.read_array(io.BytesIO(raw), allow_pickle=False)
                continue
            shape = tuple(int(n) for n in match.group(1).split(b",") if n.strip())
            out[name] = np.frombuffer(raw, dtype="<f8", offset=size).reshape(shape).copy()
    return out


def samples_of(row: SnapshotRow | PosteriorSnapshot | Mapping) -> tuple[np.ndarray, np.ndarray]:
    """Samples (M, P) float32 and normalised weights (M,) of a snapshot (a row, a stored
    ``PosteriorSnapshot`` or a mapping of its columns)."""
    M, P = _field(row, "n_samples"), _field(row, "n_params")
    samples = np.frombuffer(_field(row, "samples"), dtype="<f4").reshape(M, P)
    return samples, np.frombuffer(_field(row, "weights"), dtype="<f8")


def named(row: SnapshotRow | PosteriorSnapshot | Mapping, spec: ModelSpec) -> NamedPosterior:
    """The posterior of a snapshot in the one naming of its modes the product reports
    (:func:`app.core.naming.reported_naming` of its float64 samples): every per-mode figure a
    reader shows or uses (``.mean()``, ``.sd()``, the samples of a marginal) comes from it,
    with ``.certainty``, the posterior weight of that naming. The stored samples stay as the
    sampler left them."""
    samples, weights = samples_of(row)
    return reported_naming(samples.astype(float), weights, spec)

"""The filterkit on-disk sequence format (HDF5), version 1, and its in-memory records.

Layout of a file::

    /                              root attributes:
                                     filterkit_format  int     format version, 1
                                     rate_hz           float   sampling rate of every sequence, > 0
                                     state_names       [str]   one name per state column (Ds of them)
                                     state_units       [str]   optional, one unit per state column
                                     action_names      [str]   optional, one name per action column
                                     state_position    [str]   optional, the state columns of a position
                                     state_quaternion  [str]   optional, the 4 columns of a unit quaternion
                                     state_quaternion_order str  'xyzw' or 'wxyz': the order of those 4
                                     state_angles      [str]   optional, the state columns that are angles
    /modalities/<m>                one empty group per observation modality, attributes:
                                     kind              str     'vector' or 'image'
                                     names             [str]   optional, vectors only, one per column
                                     units             [str]   optional, vectors only, one per column
    /sequences/seq_00000           one group per sequence, numbered from 0 (the number orders them):
        state                        [T, Ds]             float   ground-truth state per step, finite
        action                       [T, Da]             float or int   optional; in all sequences or none
        obs/<m>                      [T, Dz]             float or int   a vector modality
                                     [T, H, W]           uint8 or float   a single-channel image
                                     [T, H, W, C]        uint8 or float   a multi-channel image
        mask/<m>                     [T]                 bool    optional; false where <m> is missing
    /sequences/seq_00001           ... sequences may differ in length T

Rules a file must follow (``load_dataset`` checks each and names the sequence and key that break
it): every sequence holds ``obs/<m>`` for every modality under ``/modalities``; all arrays of a
sequence share the first axis T; ``Ds``, ``Da``, ``Dz`` and image shapes and dtypes agree across
sequences; ``state`` and ``action`` are finite everywhere and float observations are finite where
their mask is true (a masked step may hold anything, e.g. NaN for a dropped sample); a missing
``mask/<m>`` means the modality is present at every step. ``action[t]`` is the action that drives
the transition into step t, as in :class:`filterkit.sequences.Sequences`. Integer actions and
vector observations (pressures in counts, encoder ticks) are converted to the float dtype asked
for when tensors are built; states are float.

The state layout (``state_position``, ``state_quaternion`` with its order, ``state_angles``)
names state columns; every name must be one of ``state_names`` and no column may be in two of
them. The comparison scores by it (:class:`filterkit.data.StateLayout`).

Files store images channels last, as cameras and image libraries produce them; tensors built from
a file (``Dataset.to_sequences``, ``WindowDataset``) hold them channels first, ``[T, C, H, W]``,
as torch convolutions expect, with C = 1 for ``[T, H, W]`` images.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

FORMAT_VERSION = 1
VERSION_ATTR = "filterkit_format"
MODALITIES_GROUP = "modalities"
SEQUENCES_GROUP = "sequences"
SEQUENCE_PREFIX = "seq_"
KINDS = ("vector", "image")
LAYOUT_ATTRS = ("state_position", "state_quaternion", "state_quaternion_order", "state_angles")
QUATERNION_ORDERS = ("xyzw", "wxyz")


def sequence_name(index: int) -> str:
    """The group name of sequence ``index`` under ``/sequences``."""
    return f"{SEQUENCE_PREFIX}{index:05d}"


def kind_of(array: np.ndarray) -> str | None:
    """The modality kind an observation array [T, ...] has by its rank, or None if it has neither."""
    return {2: "vector", 3: "image", 4: "image"}.get(array.ndim)


@dataclass(frozen=True)
class ModalityInfo:
    """Metadata of one observation modality: ``kind`` and, for vectors, column names and units."""

    kind: str
    names: tuple[str, ...] | None = None
    units: tuple[str, ...] | None = None

    def __post_init__(self) -> None:
        # Lists become tuples so that metadata compares equal after a round trip through a file;
        # anything else (a bare string, say) is left for validation to reject.
        for key in ("names", "units"):
            if isinstance(getattr(self, key), list):
                object.__setattr__(self, key, tuple(getattr(self, key)))

    def to_dict(self) -> dict[str, Any]:
        """A JSON-serialisable dict: kind, names and units (lists or None)."""
        return {
            "kind": self.kind,
            "names": None if self.names is None else list(self.names),
            "units": None if self.units is None else list(self.units),
        }


@dataclass(frozen=True)
class DatasetMetadata:
    """The file-wide attributes: rate, state and action column names, modalities in file order."""

    rate_hz: float
    state_names: tuple[str, ...]
    state_units: tuple[str, ...] | None = None
    action_names: tuple[str, ...] | None = None
    modalities: dict[str, ModalityInfo] = field(default_factory=dict)
    state_position: tuple[str, ...] | None = None
    state_quaternion: tuple[str, ...] | None = None
    state_quaternion_order: str | None = None
    state_angles: tuple[str, ...] | None = None

    def to_dict(self) -> dict[str, Any]:
        """A JSON-serialisable view (also what :func:`~filterkit.data.fingerprint` hashes).

        The state-layout keys appear only when declared, so that files without them keep the
        fingerprint they had before the layout existed.
        """
        out: dict[str, Any] = {
            "format": FORMAT_VERSION,
            "rate_hz": self.rate_hz,
            "state_names": list(self.state_names),
            "state_units": None if self.state_units is None else list(self.state_units),
            "action_names": None if self.action_names is None else list(self.action_names),
            "modalities": {name: info.to_dict() for name, info in self.modalities.items()},
        }
        for key in LAYOUT_ATTRS:
            value = getattr(self, key)
            if value is not None:
                out[key] = value if isinstance(value, str) else list(value)
        return out


@dataclass
class SequenceRecord:
    """One sequence as numpy arrays, in file layout.

    * ``state`` [T, Ds] float
    * ``action`` [T, Da] float or None
    * ``obs`` {modality: [T, Dz] | [T, H, W] | [T, H, W, C]}
    * ``mask`` {modality: [T] bool}; a modality without an entry is present at every step

    Fields are converted with ``np.asarray`` (so tensors and lists work) but not cast: a wrong
    dtype is reported by validation rather than silently fixed.
    """

    state: np.ndarray
    action: np.ndarray | None = None
    obs: dict[str, np.ndarray] = field(default_factory=dict)
    mask: dict[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.state = np.asarray(self.state)
        if self.action is not None:
            self.action = np.asarray(self.action)
        self.obs = {name: np.asarray(value) for name, value in self.obs.items()}
        self.mask = {name: np.asarray(value) for name, value in self.mask.items()}

    @property
    def steps(self) -> int:
        """T, the number of time steps."""
        return int(self.state.shape[0])

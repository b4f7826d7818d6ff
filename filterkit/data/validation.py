"""Checks that metadata and sequence records follow the format (see :mod:`filterkit.data.format`).

The writer and the loader share these checks, so a file that ``save_dataset`` writes always loads,
and a hand-made file is held to the same rules. Messages start with ``where`` (which file and
sequence), then name the key, what was expected and what came.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from .format import (
    KINDS,
    QUATERNION_ORDERS,
    DatasetMetadata,
    ModalityInfo,
    SequenceRecord,
    kind_of,
)


def check_names(
    name: str, value: object, *, where: str = "", length: int | None = None
) -> tuple[str, ...]:
    """A list of strings, unique, of ``length`` entries if given."""
    if (
        isinstance(value, str)
        or not isinstance(value, Sequence)
        or not all(isinstance(v, str) for v in value)
    ):
        raise ValueError(f"{where}{name}: expected a list of str, got {value!r}")
    if length is not None and len(value) != length:
        raise ValueError(
            f"{where}{name}: expected {length} entries, got {len(value)}: {list(value)!r}"
        )
    return tuple(value)


def check_modality_name(name: object, *, where: str = "") -> str:
    """``name`` if it can be an HDF5 group name (a non-empty str without '/', not '.'), else ValueError."""
    # The name becomes an HDF5 path component, so it may not contain '/' or be '.'.
    if not isinstance(name, str) or not name or "/" in name or name == ".":
        raise ValueError(
            f"{where}modality name: expected a non-empty str without '/', got {name!r}"
        )
    return name


def check_metadata(
    *,
    rate_hz: object,
    state_names: object,
    state_units: object = None,
    action_names: object = None,
    modalities: Mapping[str, ModalityInfo],
    state_position: object = None,
    state_quaternion: object = None,
    state_quaternion_order: object = None,
    state_angles: object = None,
    where: str = "",
) -> DatasetMetadata:
    """Validate the file-wide attributes and return them as :class:`DatasetMetadata`."""
    if isinstance(rate_hz, bool) or not isinstance(rate_hz, (int, float, np.floating, np.integer)):
        raise ValueError(f"{where}rate_hz: expected a positive float, got {rate_hz!r}")
    if not (math.isfinite(float(rate_hz)) and float(rate_hz) > 0):
        raise ValueError(f"{where}rate_hz: expected a positive finite float, got {rate_hz!r}")
    names = check_names("state_names", state_names, where=where)
    if not names:
        raise ValueError(f"{where}state_names: expected at least one name, got []")
    if len(set(names)) != len(names):
        raise ValueError(f"{where}state_names: expected unique names, got {list(names)!r}")
    units = (
        None
        if state_units is None
        else check_names("state_units", state_units, where=where, length=len(names))
    )
    actions = (
        None if action_names is None else check_names("action_names", action_names, where=where)
    )
    for modality, info in modalities.items():
        check_modality_name(modality, where=where)
        if info.kind not in KINDS:
            raise ValueError(
                f"{where}modalities[{modality!r}].kind: expected 'vector' or 'image', got {info.kind!r}"
            )
        if info.kind == "image" and (info.names is not None or info.units is not None):
            raise ValueError(
                f"{where}modalities[{modality!r}]: names/units are for vector modalities, not images"
            )
        if info.names is not None:
            check_names(f"modalities[{modality!r}].names", info.names, where=where)
        if info.units is not None:
            length = None if info.names is None else len(info.names)
            check_names(f"modalities[{modality!r}].units", info.units, where=where, length=length)
    layout = _check_layout(
        names, state_position, state_quaternion, state_quaternion_order, state_angles, where
    )
    return DatasetMetadata(float(rate_hz), names, units, actions, dict(modalities), **layout)


def _check_layout(
    names: tuple[str, ...],
    position: object,
    quaternion: object,
    order: object,
    angles: object,
    where: str,
) -> dict:
    """The state-layout attributes, each a list of state column names (see the format)."""
    layout: dict = {}
    seen: dict[str, str] = {}
    for key, value, length in (
        ("state_position", position, None),
        ("state_quaternion", quaternion, 4),
        ("state_angles", angles, None),
    ):
        if value is None:
            layout[key] = None
            continue
        columns = check_names(key, value, where=where, length=length)
        if not columns:
            raise ValueError(f"{where}{key}: expected at least one state column name, got []")
        for column in columns:
            if column not in names:
                raise ValueError(
                    f"{where}{key}: expected names among state_names {list(names)}, got {column!r}"
                )
            if column in seen:
                raise ValueError(
                    f"{where}{key}: column {column!r} is already declared in {seen[column]}"
                )
            seen[column] = key
        layout[key] = columns
    if (quaternion is None) != (order is None):
        raise ValueError(
            f"{where}state_quaternion_order: expected it together with state_quaternion "
            f"(one of {list(QUATERNION_ORDERS)}), got order {order!r} and columns {quaternion!r}"
        )
    if order is not None and order not in QUATERNION_ORDERS:
        raise ValueError(
            f"{where}state_quaternion_order: expected one of {list(QUATERNION_ORDERS)}, got {order!r}"
        )
    layout["state_quaternion_order"] = order
    return layout


@dataclass
class RecordSpec:
    """What every record of one dataset must share.

    Sizes the metadata fixes (Ds from ``state_names``, Da from ``action_names``, Dz from vector
    ``names``) are set up front; the rest (whether there are actions, image shapes, dtypes) is bound
    by the first record checked, like the named sizes of :func:`filterkit._checks.check_tensor`.
    """

    modalities: dict[str, str | None]
    state_dim: int | None = None
    action_dim: int | None = None
    has_action: bool | None = None
    obs_tails: dict[str, tuple[int, ...]] = field(default_factory=dict)
    obs_dtypes: dict[str, np.dtype] = field(default_factory=dict)

    @classmethod
    def from_metadata(cls, metadata: DatasetMetadata) -> RecordSpec:
        """The sizes ``metadata`` fixes: D from the state names, Da from the action names, Dz of named vectors."""
        spec = cls(modalities={m: info.kind for m, info in metadata.modalities.items()})
        spec.state_dim = len(metadata.state_names)
        if metadata.action_names is not None:
            spec.has_action, spec.action_dim = True, len(metadata.action_names)
        for m, info in metadata.modalities.items():
            if info.names is not None:
                spec.obs_tails[m] = (len(info.names),)
        return spec

    @classmethod
    def from_modalities(cls, modalities: Sequence[str]) -> RecordSpec:
        """A spec for records without metadata: kinds come from the arrays' ranks."""
        return cls(modalities={m: None for m in modalities})


def _first_nonfinite(
    array: np.ndarray, steps: np.ndarray | None = None
) -> tuple[tuple[int, ...], float] | None:
    bad = ~np.isfinite(array)
    if steps is not None:
        bad &= steps.reshape(steps.shape + (1,) * (array.ndim - 1))
    if not bad.any():
        return None
    index = tuple(int(i) for i in np.argwhere(bad)[0])
    return index, float(array[index])


def is_numeric(dtype: np.dtype) -> bool:
    """Whether arrays of ``dtype`` may hold actions or vector observations: float or integer (not bool)."""
    return bool(np.issubdtype(dtype, np.floating) or np.issubdtype(dtype, np.integer))


def _check_float_matrix(
    key: str,
    array: np.ndarray,
    columns: int | None,
    steps: int | None,
    where: str,
    *,
    integers: bool = False,
) -> None:
    ok = is_numeric(array.dtype) if integers else np.issubdtype(array.dtype, np.floating)
    if array.ndim != 2 or not ok:
        got = f"dtype {array.dtype} shape {list(array.shape)}"
        want = "a float or integer array" if integers else "a float array"
        raise ValueError(f"{where}{key}: expected {want} [T, D], got {got}")
    if steps is not None and array.shape[0] != steps:
        raise ValueError(
            f"{where}{key}: expected length T={steps} (that of state), got {array.shape[0]}"
        )
    if columns is not None and array.shape[1] != columns:
        raise ValueError(f"{where}{key}: expected {columns} columns, got shape {list(array.shape)}")


def check_record(record: SequenceRecord, spec: RecordSpec, *, where: str = "") -> None:
    """Raise ``ValueError`` unless ``record`` follows the format and agrees with ``spec``.

    Binds in ``spec`` what the record is the first to show, so later records must agree with it.
    """
    if record.state.ndim == 2 and record.state.shape[0] == 0:
        raise ValueError(
            f"{where}state: expected at least one time step, got shape {list(record.state.shape)}"
        )
    _check_float_matrix("state", record.state, spec.state_dim, None, where)
    steps = record.steps
    found = _first_nonfinite(record.state)
    if found is not None:
        raise ValueError(
            f"{where}state: expected finite values, got {found[1]} at index {list(found[0])}"
        )
    spec.state_dim = record.state.shape[1]

    has_action = record.action is not None
    if spec.has_action is not None and has_action != spec.has_action:
        if has_action:
            raise ValueError(f"{where}unexpected key 'action': earlier sequences have no actions")
        raise ValueError(f"{where}missing key 'action'")
    spec.has_action = has_action
    if record.action is not None:
        _check_float_matrix("action", record.action, spec.action_dim, steps, where, integers=True)
        found = _first_nonfinite(record.action)
        if found is not None:
            raise ValueError(
                f"{where}action: expected finite values, got {found[1]} at index {list(found[0])}"
            )
        spec.action_dim = record.action.shape[1]

    for m in spec.modalities:
        if m not in record.obs:
            raise ValueError(f"{where}missing key 'obs/{m}'")
    for m in record.obs:
        if m not in spec.modalities:
            raise ValueError(
                f"{where}unexpected key 'obs/{m}': expected modalities {sorted(spec.modalities)}"
            )
    for m in record.mask:
        if m not in spec.modalities:
            raise ValueError(
                f"{where}unexpected key 'mask/{m}': expected modalities {sorted(spec.modalities)}"
            )

    for m, kind in spec.modalities.items():
        _check_mask(m, record.mask.get(m), steps, where)
        _check_obs(m, record.obs[m], kind, record.mask.get(m), steps, spec, where)


def _check_mask(m: str, mask: np.ndarray | None, steps: int, where: str) -> None:
    if mask is None:
        return
    if mask.dtype != np.bool_:
        raise ValueError(f"{where}mask/{m}: expected dtype bool, got {mask.dtype}")
    if mask.shape != (steps,):
        raise ValueError(
            f"{where}mask/{m}: expected shape [T={steps}] (T of state), got {list(mask.shape)}"
        )


def _check_obs(
    m: str,
    obs: np.ndarray,
    kind: str | None,
    mask: np.ndarray | None,
    steps: int,
    spec: RecordSpec,
    where: str,
) -> None:
    key = f"obs/{m}"
    actual = kind_of(obs)
    if actual is None or (kind is not None and actual != kind):
        want = {"vector": "[T, Dz]", "image": "[T, H, W] or [T, H, W, C]"}
        expected = (
            f"{want[kind]} ({kind} modality)"
            if kind is not None
            else f"{want['vector']}, {want['image']}"
        )
        raise ValueError(f"{where}{key}: expected {expected}, got shape {list(obs.shape)}")
    if actual == "vector" and not is_numeric(obs.dtype):
        raise ValueError(f"{where}{key}: expected a float or integer vector, got dtype {obs.dtype}")
    if actual == "image" and not (obs.dtype == np.uint8 or np.issubdtype(obs.dtype, np.floating)):
        raise ValueError(
            f"{where}{key}: expected an image of dtype uint8 or float, got {obs.dtype}"
        )
    if obs.shape[0] != steps:
        raise ValueError(
            f"{where}{key}: expected length T={steps} (that of state), got {obs.shape[0]}"
        )
    tail = spec.obs_tails.setdefault(m, tuple(obs.shape[1:]))
    if tuple(obs.shape[1:]) != tail:
        raise ValueError(
            f"{where}{key}: expected shape [T, {', '.join(map(str, tail))}], got {list(obs.shape)}"
        )
    dtype = spec.obs_dtypes.setdefault(m, obs.dtype)
    if obs.dtype != dtype:
        raise ValueError(
            f"{where}{key}: expected dtype {dtype} (that of earlier sequences), got {obs.dtype}"
        )
    if np.issubdtype(obs.dtype, np.floating):
        # Masked steps may hold placeholders such as NaN, so only present steps must be finite.
        found = _first_nonfinite(obs, mask)
        if found is not None:
            got = f"{found[1]} at index {list(found[0])}"
            raise ValueError(f"{where}{key}: expected finite values where present, got {got}")
    spec.modalities[m] = actual

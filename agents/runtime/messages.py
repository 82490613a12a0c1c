"""Message schemas of the CANS bus and their msgpack codec.

Every message is a frozen pydantic v2 model with ``extra="forbid"``, a ``schema_version`` (the
version of its kind, ``VERSION``: :data:`SCHEMA_VERSION`, or :data:`QUERY_SCHEMA_VERSION` for
the range query and its columnar reply) and a literal ``kind`` tag that tells the messages
apart on the wire. Units are part of the field names (``stamp_s``, ``position_m``, ``velocity_mps``,
``quat_xyzw``, ``T_world_camera_gt``, ``depth_m``); frames and conventions are those of
``docs/conventions.md``. Array fields hold read-only, C-contiguous numpy arrays of a fixed dtype,
so a message cannot change after it was validated.

:func:`encode` turns a message into msgpack bytes: a map whose first keys are ``kind`` and
``schema_version``, then the fields in declaration order; nested records are maps; numpy arrays
are maps ``{"dtype": str, "shape": [int, ...], "data": bin}`` (little-endian, C order, dtypes of
:data:`WIRE_DTYPES` only). :func:`decode` is the inverse and raises :class:`DecodeError` -- and
nothing else -- for any input it cannot turn into a valid message: not bytes, too large,
malformed or truncated msgpack, too many objects, an unknown kind, another schema version, or a
schema violation. The byte layout of every message is documented in ``docs/wire-format.md``.

Examples
--------
>>> import numpy as np
>>> msg = GoalMsg(position_m=np.array([1.0, 2.0, 0.5]))
>>> decode(encode(msg)) == msg
True
"""

from __future__ import annotations

import gc
import math
import re
import sys
from collections.abc import Iterable, Sequence
from typing import Annotated, Any, ClassVar, Literal

import msgpack
import numpy as np
from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    ValidationError,
    field_validator,
    model_validator,
)
from pydantic_core import core_schema

from cans.config.errors import CansError, InputError
from cans.imaging.features import Feature
from cans.imaging.frames import IMU_COLUMNS, Intrinsics, RGBDFrame

__all__ = [
    "DEFAULT_MAX_BYTES",
    "MAX_CONTAINER_LEN",
    "MAX_FEATURES",
    "MAX_OBJECTS",
    "MAX_QUERY_LIMIT",
    "MESSAGE_TYPES",
    "FEATURE_KINDS",
    "QUERY_SCHEMA_VERSION",
    "SCHEMA_VERSION",
    "TOPIC_MESSAGES",
    "WIRE_DTYPES",
    "Array",
    "BaseMessage",
    "BaseRecord",
    "BufferEntry",
    "BufferEntryMsg",
    "DecodeError",
    "FeatureRecord",
    "FeaturesMsg",
    "GoalMsg",
    "HealthMsg",
    "ImuMsg",
    "IntrinsicsRecord",
    "MatchesMsg",
    "Message",
    "MissionStatusMsg",
    "RGBDFrameMsg",
    "RangeQueryMsg",
    "RangeReplyMsg",
    "SlamCorrectionMsg",
    "SlamStateMsg",
    "TrajectoryMsg",
    "array_from_wire",
    "decode",
    "encode",
]

#: The schema version of every message of this build but the range query and its reply.
SCHEMA_VERSION = 1
#: The schema version of ``range_query`` and ``range_reply`` (2: the columnar reply). A query
#: of another version gets an error reply naming both versions, never a reply it misreads.
QUERY_SCHEMA_VERSION = 2
#: The kind codes of ``range_reply.kinds``: code ``i`` is ``FEATURE_KINDS[i]`` (the store's
#: own codes, :data:`cans.kvdb.store.KINDS`).
FEATURE_KINDS = ("ellipsoid", "prism", "area")
#: Default largest encoded message :func:`decode` accepts, bytes (as ``bus.max_message_bytes``).
DEFAULT_MAX_BYTES = 64 * 1024 * 1024
#: Largest msgpack array or map (entries) :func:`decode` accepts.
MAX_CONTAINER_LEN = 1 << 20
#: Largest number of containers plus contained items in one decoded message (bounds the memory a
#: small hostile message can make the decoder allocate).
MAX_OBJECTS = 1 << 21
#: Largest ``limit`` of a :class:`RangeQueryMsg`.
MAX_QUERY_LIMIT = 100_000
#: Most features (or buffer entries) in one message.
MAX_FEATURES = 10_000
#: Most dimensions of an array on the wire, and the largest length of one dimension.
MAX_NDIM = 8
MAX_DIM = 2**31 - 1

#: The dtypes arrays may have on the wire, by wire name (always little-endian on the wire).
WIRE_DTYPES: dict[str, np.dtype] = {
    "bool": np.dtype(np.bool_),
    "uint8": np.dtype(np.uint8),
    "uint16": np.dtype(np.uint16),
    "int32": np.dtype(np.int32),
    "int64": np.dtype(np.int64),
    "float32": np.dtype(np.float32),
    "float64": np.dtype(np.float64),
}
_WIRE_NAMES: dict[np.dtype, str] = {v: k for k, v in WIRE_DTYPES.items()}
_WIRE_LE: dict[str, np.dtype] = {k: v.newbyteorder("<") for k, v in WIRE_DTYPES.items()}
_LITTLE = sys.byteorder == "little"
_SMALL = 64  # arrays up to this size are checked element by element in Python
_INT64_MIN = -(2**63)
_INT64_MAX = 2**63 - 1


class DecodeError(CansError, ValueError):
    """Bytes that are not a valid message of this build.

    Attributes
    ----------
    kind : str
        Category of the failure, for counting: ``"type"`` (not bytes), ``"oversized"``,
        ``"msgpack"`` (malformed, truncated, too many objects), ``"envelope"`` (no map, no or an
        unknown ``kind``), ``"unexpected"`` (a kind other than :func:`decode` was told to
        expect), ``"version"`` (another ``schema_version``) or ``"schema"`` (the map violates
        the message's schema).
    """

    def __init__(self, message: str, kind: str = "msgpack") -> None:
        super().__init__(message)
        self.kind = kind

    def __reduce__(self) -> tuple[Any, ...]:
        return (type(self), (str(self), self.kind))


# --------------------------------------------------------------------------------------------
# Field types
# --------------------------------------------------------------------------------------------


def _np_int(v: Any) -> Any:
    """Accept numpy integers where a Python int is expected."""
    return int(v) if isinstance(v, np.integer) else v


def _np_float(v: Any) -> Any:
    """Accept numpy numbers where a Python float is expected (never bools)."""
    if isinstance(v, (np.floating, np.integer)):
        return float(v)
    return v


def _tuple_to_list(v: Any) -> Any:
    """Accept tuples where the wire has an array (msgpack decodes arrays as lists)."""
    return list(v) if isinstance(v, tuple) else v


def _bounded(max_len: int) -> BeforeValidator:
    """Accept tuples as lists and refuse over-long lists before their items are validated."""

    def check(v: Any) -> Any:
        if isinstance(v, tuple):
            v = list(v)
        if isinstance(v, (list, dict)) and len(v) > max_len:
            raise ValueError(f"expected at most {max_len} items, got {len(v)}")
        return v

    return BeforeValidator(check)


Int64 = Annotated[int, BeforeValidator(_np_int), Field(ge=_INT64_MIN, le=_INT64_MAX)]
Count = Annotated[int, BeforeValidator(_np_int), Field(ge=0, le=_INT64_MAX)]
Real = Annotated[float, BeforeValidator(_np_float)]
Finite = Annotated[float, BeforeValidator(_np_float), Field(allow_inf_nan=False)]
Stamp = Annotated[float, BeforeValidator(_np_float), Field(allow_inf_nan=False)]
Positive = Annotated[float, BeforeValidator(_np_float), Field(allow_inf_nan=False, gt=0)]
#: Metric and channel names: ``x``, ``qw``, ``L``, ``planimetric_curvature``, ...
MetricName = Annotated[str, Field(pattern=r"^[A-Za-z][A-Za-z0-9_]*$", max_length=64)]
#: Counter names of :class:`HealthMsg` (``received``, ``decode:schema``, ``sensor/rgbd.dropped``).
CounterName = Annotated[str, Field(pattern=r"^[A-Za-z0-9_:./\-]+$", max_length=128)]
FeatureKind = Literal["ellipsoid", "prism", "area"]


def _metric_dict(v: Any) -> Any:
    """Bound the size of a name -> float dict and accept numpy scalar values (one call per dict:
    far cheaper than a validator per value)."""
    if isinstance(v, dict):
        if len(v) > 256:
            raise ValueError(f"expected at most 256 items, got {len(v)}")
        if not all(type(x) is float for x in v.values()):
            return {k: _np_float(x) for k, x in v.items()}
    return v


#: name -> float (NaN allowed), at most 256 entries.
MetricDict = Annotated[
    dict[MetricName, float], Field(max_length=256), BeforeValidator(_metric_dict)
]


class Array:
    """Pydantic annotation of a numpy array field: dtype, shape and value checks.

    Use as ``Annotated[np.ndarray, Array("float64", (3,), finite=True)]``. The validator accepts
    a numpy array, a (nested) list, or the wire form ``{"dtype", "shape", "data"}``; it returns
    a read-only C-contiguous array of ``dtype`` in native byte order: a copy of a writeable input
    (so the caller cannot change the message afterwards), the input itself when it is already
    read-only, contiguous and of ``dtype`` (decoded payloads: no copy). Inputs of another dtype
    are converted when no information is lost (``float32`` to ``float64``, ``int32`` to
    ``int64``, integers to ``float64``); everything else is rejected with the expected and
    actual dtype. An empty list stands for zero rows of an ``(n, k)`` field.

    Parameters
    ----------
    dtype : str
        One of :data:`WIRE_DTYPES`.
    shape : tuple of int or None
        Expected shape; ``None`` matches any length.
    finite : bool
        Reject NaN and infinity.
    nonneg : bool
        Reject negative entries (NaN passes unless ``finite``).
    """

    __slots__ = ("dtype", "finite", "fixed", "name", "nonneg", "shape")

    def __init__(
        self,
        dtype: str,
        shape: tuple[int | None, ...],
        *,
        finite: bool = False,
        nonneg: bool = False,
    ) -> None:
        self.name = dtype
        self.dtype = WIRE_DTYPES[dtype]
        self.shape = tuple(shape)
        self.finite = finite and self.dtype.kind == "f"
        self.nonneg = nonneg and self.dtype.kind in "if"
        self.fixed = all(s is not None for s in self.shape)

    def __repr__(self) -> str:
        return f"Array({self.name!r}, {self.shape!r}, finite={self.finite}, nonneg={self.nonneg})"

    def __get_pydantic_core_schema__(self, source: Any, handler: Any) -> core_schema.CoreSchema:
        return core_schema.no_info_plain_validator_function(
            self.validate,
            serialization=core_schema.plain_serializer_function_ser_schema(
                lambda a: a.tolist(), when_used="json"
            ),
        )

    def __get_pydantic_json_schema__(self, schema: Any, handler: Any) -> dict[str, Any]:
        shape = ", ".join("*" if s is None else str(s) for s in self.shape)
        return {
            "type": "object",
            "description": f"numpy array, dtype {self.name}, shape ({shape})",
            "properties": {
                "dtype": {"const": self.name},
                "shape": {"type": "array", "items": {"type": "integer", "minimum": 0}},
                "data": {"type": "string", "format": "binary"},
            },
            "required": ["dtype", "shape", "data"],
        }

    def _shape_str(self) -> str:
        return "(" + ", ".join("*" if s is None else str(s) for s in self.shape) + ")"

    def _convert(self, value: Any) -> np.ndarray:
        target = self.dtype
        if type(value) is dict:
            arr = array_from_wire(value)
            if arr.dtype == target:
                return arr
        elif isinstance(value, np.ndarray):
            arr = value
        elif isinstance(value, (list, tuple)):
            try:
                arr = np.asarray(value)
            except (TypeError, ValueError, OverflowError) as exc:
                raise ValueError(f"could not convert the sequence to an array ({exc})") from None
            if arr.dtype.kind in "iu" and target.kind in "iu" and arr.size:
                info = np.iinfo(target)
                if arr.min() < info.min or arr.max() > info.max:
                    raise ValueError(
                        f"integers out of the range of {self.name} [{info.min}, {info.max}]"
                    )
                arr = arr.astype(target)
            elif arr.dtype.kind == "f" and target.kind == "f":
                arr = arr.astype(target)
            elif arr.size == 0 and arr.dtype.kind == "f":
                arr = arr.astype(target)
            rest = self.shape[1:]
            if arr.shape == (0,) and rest and all(s is not None for s in rest):
                arr = arr.reshape((0, *rest))  # [] for an (n, k) field: no rows
        else:
            raise ValueError(f"expected an array of {self.name}, got {type(value).__name__}")
        src = arr.dtype
        if src != target:
            if src.kind not in "biuf":
                raise ValueError(f"expected dtype {self.name}, got {src}")
            ints = "iu"
            ok = (src.kind == target.kind or (src.kind in ints and target.kind in ints)) and (
                np.can_cast(src, target, "safe")
            )
            ok = ok or (src.kind in ints and target == np.float64)
            if not ok:
                raise ValueError(f"expected dtype {self.name}, got {src}")
        return arr

    def validate(self, value: Any) -> np.ndarray:
        """Return ``value`` as a checked read-only array, or raise ``ValueError``."""
        arr = self._convert(value)
        shape = self.shape
        if self.fixed:
            bad_shape = arr.shape != shape
        else:
            bad_shape = arr.ndim != len(shape) or any(
                e is not None and e != a for e, a in zip(shape, arr.shape, strict=True)
            )
        if bad_shape:
            raise ValueError(f"expected shape {self._shape_str()}, got {tuple(arr.shape)}")
        if arr.dtype == self.dtype and arr.flags.c_contiguous and not arr.flags.writeable:
            out = arr
        else:
            out = np.array(arr, dtype=self.dtype, order="C", copy=True)
            out.flags.writeable = False
        if not (self.finite or self.nonneg) or out.size == 0:
            return out
        if out.size <= _SMALL:  # plain Python is several times faster than ufuncs here
            flat = out.ravel().tolist()
            bad_finite = self.finite and not all(map(math.isfinite, flat))
            bad_sign = self.nonneg and any(x < 0 for x in flat)
        else:  # min and max propagate NaN and show infinities: two fast passes, no temporaries
            lo = float(out.min()) if self.finite or out.dtype.kind != "f" else math.nan
            hi = float(out.max()) if self.finite else math.nan
            bad_finite = self.finite and not (math.isfinite(lo) and math.isfinite(hi))
            if not self.nonneg or bad_finite:
                bad_sign = False
            elif self.finite or out.dtype.kind != "f":
                bad_sign = lo < 0
            else:  # NaN allowed: only a negative entry is wrong
                bad_sign = bool((out < 0).any())
        if bad_finite:
            idx = tuple(int(i) for i in np.argwhere(~np.isfinite(out))[0])
            raise ValueError(f"expected finite values, got {out[idx]!r} at index {idx}")
        if bad_sign:
            idx = tuple(int(i) for i in np.argwhere(out < 0)[0])
            raise ValueError(f"expected values >= 0, got {out[idx]!r} at index {idx}")
        return out


def _arr(
    dtype: str, *shape: int | None, finite: bool = False, nonneg: bool = False
) -> Any:  # the annotated type of an array field
    return Annotated[np.ndarray, Array(dtype, shape, finite=finite, nonneg=nonneg)]


def array_from_wire(value: dict[str, Any]) -> np.ndarray:
    """Build an array from its wire map ``{"dtype", "shape", "data"}`` (no copy on little-endian).

    Raises ``ValueError`` (inside validation) when the map has other keys, the dtype is not in
    :data:`WIRE_DTYPES`, the shape is not a short list of non-negative ints, or the byte length is
    not exactly ``prod(shape) * itemsize``. Sizes are checked before anything is allocated.
    """
    if len(value) != 3 or "dtype" not in value or "shape" not in value or "data" not in value:
        raise ValueError(
            f"an array is a map with keys dtype, shape, data; got keys {sorted(map(str, value))}"
        )
    name, shape, data = value["dtype"], value["shape"], value["data"]
    dt = _WIRE_LE.get(name) if type(name) is str else None
    if dt is None:
        raise ValueError(f"array dtype {name!r} is not one of {', '.join(WIRE_DTYPES)}")
    if not isinstance(shape, (list, tuple)) or len(shape) > MAX_NDIM:
        raise ValueError(f"array shape must be a list of at most {MAX_NDIM} ints, got {shape!r}")
    for s in shape:
        if type(s) is not int or not 0 <= s <= MAX_DIM:
            raise ValueError(f"array shape entries must be ints in [0, {MAX_DIM}], got {shape!r}")
    if type(data) is bytes:
        nbytes = len(data)
    elif isinstance(data, (bytearray, memoryview)):
        nbytes = memoryview(data).nbytes
    else:
        raise ValueError(f"array data must be bin, got {type(data).__name__}")
    count = math.prod(shape)
    if count * dt.itemsize != nbytes:
        raise ValueError(
            f"array of shape {list(shape)} and dtype {name} needs {count * dt.itemsize} bytes, "
            f"got {nbytes}"
        )
    arr = np.frombuffer(data, dtype=dt, count=count).reshape(shape)
    if not _LITTLE:
        arr = arr.astype(WIRE_DTYPES[name])
    return arr


def _array_to_wire(arr: np.ndarray) -> dict[str, Any]:
    name = _WIRE_NAMES.get(arr.dtype)
    if name is None or not _LITTLE or not arr.flags.c_contiguous:
        name = name or _WIRE_NAMES.get(arr.dtype.newbyteorder("="))
        if name is None:
            raise InputError(
                f"array dtype {arr.dtype} cannot travel; allowed: {', '.join(WIRE_DTYPES)}"
            )
        arr = np.ascontiguousarray(arr, dtype=_WIRE_LE[name])
    # Small arrays: a bytes copy is cheaper than a memoryview; large ones are packed from a view.
    data = arr.tobytes() if arr.nbytes <= 4096 else arr.data.cast("B")
    return {"dtype": name, "shape": list(arr.shape), "data": data}


# --------------------------------------------------------------------------------------------
# Base classes
# --------------------------------------------------------------------------------------------


def _same(a: Any, b: Any) -> bool:
    """Equality that compares arrays bitwise (dtype, shape, bytes) and NaN floats as equal."""
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return (
            isinstance(a, np.ndarray)
            and isinstance(b, np.ndarray)
            and a.dtype == b.dtype
            and a.shape == b.shape
            and a.tobytes() == b.tobytes()
        )
    if isinstance(a, float) and isinstance(b, float):
        return a == b or (math.isnan(a) and math.isnan(b))
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, BaseRecord) and isinstance(b, BaseRecord):
        return a == b
    return type(a) is type(b) and a == b


class BaseRecord(BaseModel):
    """Frozen, strict pydantic model with array-aware equality (nested records and messages)."""

    model_config = ConfigDict(
        frozen=True,
        extra="forbid",
        strict=True,
        arbitrary_types_allowed=True,
        validate_default=True,
    )

    def __eq__(self, other: object) -> bool:
        if type(self) is not type(other):
            return NotImplemented
        return all(_same(getattr(self, n), getattr(other, n)) for n in type(self).model_fields)

    __hash__ = None  # type: ignore[assignment]  # array fields are not hashable


class BaseMessage(BaseRecord):
    """Base of every bus message: a ``schema_version`` and (in subclasses) a literal ``kind``.

    ``VERSION`` is the one version of its kind this build writes and reads
    (:data:`SCHEMA_VERSION`, or :data:`QUERY_SCHEMA_VERSION` for the range query and reply).
    """

    schema_version: int = Field(
        SCHEMA_VERSION, description="Schema version of the message; this build reads only 1"
    )

    KIND: ClassVar[str] = ""
    VERSION: ClassVar[int] = SCHEMA_VERSION

    @field_validator("schema_version")
    @classmethod
    def _version(cls, v: int) -> int:
        if v != cls.VERSION:
            raise ValueError(
                f"schema_version {v} is not supported (this build reads {cls.VERSION})"
            )
        return v


# --------------------------------------------------------------------------------------------
# Sensor messages
# --------------------------------------------------------------------------------------------


def _rigid_problem(T: np.ndarray) -> str:
    """What makes the finite 4×4 ``T`` not a rigid transform ("" if nothing), with the
    tolerances of :func:`cans.imaging.frames.check_pose` (``numpy.allclose`` defaults), in plain
    Python because numpy's overhead dominates for a 4×4 matrix."""
    m = T.tolist()
    r = [row[:3] for row in m[:3]]
    for i in range(3):
        for j in range(3):
            eye = 1.0 if i == j else 0.0
            dot = r[i][0] * r[j][0] + r[i][1] * r[j][1] + r[i][2] * r[j][2]
            if abs(dot - eye) > 1e-6 + 1e-5 * eye:
                return "the rotation block is not a proper rotation matrix"
    (a, b, c), (d, e, f), (g, h, k) = r
    if a * (e * k - f * h) - b * (d * k - f * g) + c * (d * h - e * g) <= 0:
        return "the rotation block is not a proper rotation matrix"
    if any(abs(x - w) > 1e-8 + 1e-5 * w for x, w in zip(m[3], (0.0, 0.0, 0.0, 1.0), strict=True)):
        return f"expected last row [0, 0, 0, 1], got {m[3]}"
    return ""


class IntrinsicsRecord(BaseRecord):
    """Pinhole intrinsics, as :class:`cans.imaging.frames.Intrinsics` (pixels; raw units/m)."""

    fx: Positive
    fy: Positive
    cx: Finite
    cy: Finite
    width: Annotated[int, BeforeValidator(_np_int), Field(ge=1, le=65535)]
    height: Annotated[int, BeforeValidator(_np_int), Field(ge=1, le=65535)]
    depth_scale: Positive = 5000.0
    distortion: Annotated[list[Finite], _bounded(8)] = Field(
        default_factory=list, description="OpenCV coefficients (k1, k2, p1, p2[, k3[, ...]])"
    )

    @field_validator("distortion")
    @classmethod
    def _ncoef(cls, v: list[float]) -> list[float]:
        if len(v) not in (0, 4, 5, 8):
            raise ValueError(f"expected 0, 4, 5 or 8 distortion coefficients, got {len(v)}")
        return v

    @classmethod
    def from_intrinsics(cls, k: Intrinsics) -> IntrinsicsRecord:
        """Record of an :class:`~cans.imaging.frames.Intrinsics`."""
        if not isinstance(k, Intrinsics):
            raise InputError(f"expected an Intrinsics, got {type(k).__name__}")
        return cls(**k.to_dict())

    def to_intrinsics(self) -> Intrinsics:
        """The :class:`~cans.imaging.frames.Intrinsics` of this record."""
        return Intrinsics(
            fx=self.fx,
            fy=self.fy,
            cx=self.cx,
            cy=self.cy,
            width=self.width,
            height=self.height,
            depth_scale=self.depth_scale,
            distortion=tuple(self.distortion),
        )


class RGBDFrameMsg(BaseMessage):
    """One registered RGB-D frame (topic ``sensor/rgbd``).

    Attributes
    ----------
    frame_index : int
        Frame number within its source, from 0.
    stamp_s : float
        Capture time, seconds, the source's clock.
    rgb : numpy.ndarray
        uint8 (H, W, 3), R G B.
    depth_m : numpy.ndarray
        float32 (H, W), metres along the optical axis, 0 = invalid (finite, >= 0).
    intrinsics : IntrinsicsRecord
        Of the images; ``height, width`` equal the image shape.
    T_world_camera_gt : numpy.ndarray or None
        float64 (4, 4) ground-truth pose (camera optical frame to world), when known.
    """

    KIND: ClassVar[str] = "rgbd_frame"
    kind: Literal["rgbd_frame"] = "rgbd_frame"
    frame_index: Count
    stamp_s: Stamp
    rgb: _arr("uint8", None, None, 3)
    depth_m: _arr("float32", None, None, finite=True, nonneg=True)
    intrinsics: IntrinsicsRecord
    T_world_camera_gt: _arr("float64", 4, 4, finite=True) | None = None

    @model_validator(mode="after")
    def _consistent(self) -> RGBDFrameMsg:
        want = (self.intrinsics.height, self.intrinsics.width)
        if self.rgb.shape[:2] != want or self.depth_m.shape != want:
            raise ValueError(
                f"rgb {self.rgb.shape} and depth_m {self.depth_m.shape} must both be "
                f"(height, width) = {want} of the intrinsics"
            )
        if self.T_world_camera_gt is not None:
            problem = _rigid_problem(self.T_world_camera_gt)
            if problem:
                raise ValueError(f"T_world_camera_gt: {problem}")
        return self

    @classmethod
    def from_frame(cls, frame: RGBDFrame) -> RGBDFrameMsg:
        """Message of an :class:`~cans.imaging.frames.RGBDFrame` (its IMU block travels as
        :class:`ImuMsg`, its ``labels_gt`` not at all)."""
        if not isinstance(frame, RGBDFrame):
            raise InputError(f"expected an RGBDFrame, got {type(frame).__name__}")
        return cls(
            frame_index=frame.index,
            stamp_s=frame.stamp_s,
            rgb=frame.rgb,
            depth_m=frame.depth_m,
            intrinsics=IntrinsicsRecord.from_intrinsics(frame.intrinsics),
            T_world_camera_gt=frame.T_world_camera_gt,
        )

    def to_frame(self, imu: ImuMsg | np.ndarray | None = None) -> RGBDFrame:
        """The :class:`~cans.imaging.frames.RGBDFrame` of this message.

        Parameters
        ----------
        imu : ImuMsg or numpy.ndarray or None
            IMU samples since the previous frame, (n, 7) columns
            :data:`~cans.imaging.frames.IMU_COLUMNS`; none by default.

        Returns
        -------
        RGBDFrame
            Sharing the message's read-only ``rgb`` and ``depth_m`` (no copy); copy them to
            modify them in place.
        """
        if isinstance(imu, ImuMsg):
            imu = imu.samples
        return RGBDFrame(
            index=self.frame_index,
            stamp_s=self.stamp_s,
            rgb=self.rgb,
            depth_m=self.depth_m,
            intrinsics=self.intrinsics.to_intrinsics(),
            T_world_camera_gt=self.T_world_camera_gt,
            imu=np.zeros((0, len(IMU_COLUMNS))) if imu is None else imu,
        )


class ImuMsg(BaseMessage):
    """IMU samples (topic ``sensor/imu``): float64 (n, 7), columns ``stamp_s wx wy wz ax ay az``.

    Angular rate in rad/s and specific force in m/s², camera frame; NaN where the source lacks
    the sensor. Stamps are finite and non-decreasing.
    """

    KIND: ClassVar[str] = "imu"
    kind: Literal["imu"] = "imu"
    samples: _arr("float64", None, 7)

    @field_validator("samples")
    @classmethod
    def _stamps(cls, v: np.ndarray) -> np.ndarray:
        t = v[:, 0]
        if not np.isfinite(t).all():
            raise ValueError("samples[:, 0] (stamp_s) must be finite")
        if t.size > 1 and (np.diff(t) < 0).any():
            raise ValueError("samples[:, 0] (stamp_s) must be non-decreasing")
        return v

    @property
    def stamp_s(self) -> float:
        """Time of the last sample, seconds (NaN when there are none)."""
        return float(self.samples[-1, 0]) if len(self.samples) else math.nan


# --------------------------------------------------------------------------------------------
# Features and matching
# --------------------------------------------------------------------------------------------


def _unit_quaternion(q: np.ndarray) -> np.ndarray:
    """``q`` when its norm is within 1 % of 1 (a validator's body)."""
    n = math.hypot(*q.tolist())
    if not 0.99 < n < 1.01:
        raise ValueError(f"expected a unit quaternion, got norm {n:.4f}")
    return q


class FeatureRecord(BaseRecord):
    """One feature, field for field :class:`cans.imaging.features.Feature`.

    ``centroid_m`` and ``axes_m`` (3,) metres, ``quat_xyzw`` (4,) a unit quaternion (norm within
    1 %), all finite, in the frame named by the enclosing message; ``axes_m`` >= 0.
    """

    kind: FeatureKind
    centroid_m: _arr("float64", 3, finite=True)
    axes_m: _arr("float64", 3, finite=True, nonneg=True)
    quat_xyzw: _arr("float64", 4, finite=True)
    means: MetricDict = Field(default_factory=dict)
    spreads: MetricDict = Field(default_factory=dict)
    sigmas: MetricDict = Field(default_factory=dict)
    n_pixels: Count = 0
    n_invalid: Count = 0
    label: Int64 = -1

    @field_validator("quat_xyzw")
    @classmethod
    def _unit(cls, q: np.ndarray) -> np.ndarray:
        return _unit_quaternion(q)

    @classmethod
    def from_feature(cls, f: Feature) -> FeatureRecord:
        """Record of a :class:`~cans.imaging.features.Feature`."""
        if not isinstance(f, Feature):
            raise InputError(f"expected a Feature, got {type(f).__name__}")
        return cls(
            kind=f.kind,
            centroid_m=f.centroid_m,
            axes_m=f.axes_m,
            quat_xyzw=f.quat_xyzw,
            means=dict(f.means),
            spreads=dict(f.spreads),
            sigmas=dict(f.sigmas),
            n_pixels=f.n_pixels,
            n_invalid=f.n_invalid,
            label=f.label,
        )

    def to_feature(self) -> Feature:
        """The :class:`~cans.imaging.features.Feature` of this record (arrays copied)."""
        return Feature(
            kind=self.kind,
            centroid_m=self.centroid_m.copy(),
            axes_m=self.axes_m.copy(),
            quat_xyzw=self.quat_xyzw.copy(),
            means=dict(self.means),
            spreads=dict(self.spreads),
            sigmas=dict(self.sigmas),
            n_pixels=self.n_pixels,
            n_invalid=self.n_invalid,
            label=self.label,
        )


class FeaturesMsg(BaseMessage):
    """The features of one frame (topic ``imaging/features``).

    ``frame`` names the frame the coordinates are in: ``"camera"`` (optical frame of the
    capturing camera, as imaging produces them) or ``"world"`` (globalised).
    """

    KIND: ClassVar[str] = "features"
    kind: Literal["features"] = "features"
    stamp_s: Stamp
    frame_index: Count
    frame: Literal["camera", "world"] = "camera"
    features: Annotated[
        list[FeatureRecord], Field(max_length=MAX_FEATURES), _bounded(MAX_FEATURES)
    ] = Field(default_factory=list)

    @classmethod
    def from_features(
        cls,
        stamp_s: float,
        frame_index: int,
        features: Iterable[Feature],
        frame: Literal["camera", "world"] = "camera",
    ) -> FeaturesMsg:
        """Message of a frame's :class:`~cans.imaging.features.Feature` list."""
        return cls(
            stamp_s=stamp_s,
            frame_index=frame_index,
            frame=frame,
            features=[FeatureRecord.from_feature(f) for f in features],
        )

    def to_features(self) -> list[Feature]:
        """The features as :class:`~cans.imaging.features.Feature` objects."""
        return [r.to_feature() for r in self.features]


class MatchesMsg(BaseMessage):
    """Data association of one frame (topic ``match/matches``).

    Attributes
    ----------
    pairs : numpy.ndarray
        int64 (n, 2): ``[observation index, map feature id]`` per matched observation; the
        observation index is the position in that frame's :class:`FeaturesMsg`.
    unmatched : numpy.ndarray
        int64 (k,): observation indices without a match (candidates for new map features).
        An observation index appears at most once in ``pairs`` and ``unmatched`` together.
    """

    KIND: ClassVar[str] = "matches"
    kind: Literal["matches"] = "matches"
    stamp_s: Stamp
    frame_index: Count
    pairs: _arr("int64", None, 2, nonneg=True) = Field(
        default_factory=lambda: np.zeros((0, 2), np.int64)
    )
    unmatched: _arr("int64", None, nonneg=True) = Field(
        default_factory=lambda: np.zeros(0, np.int64)
    )

    @model_validator(mode="after")
    def _distinct(self) -> MatchesMsg:
        obs = np.concatenate([self.pairs[:, 0], self.unmatched])
        if np.unique(obs).size != obs.size:
            raise ValueError("an observation index appears twice in pairs[:, 0] and unmatched")
        return self


# --------------------------------------------------------------------------------------------
# SLAM state and the buffer
# --------------------------------------------------------------------------------------------


class SlamStateMsg(BaseMessage):
    """The UKF state (topic ``slam/state``), camera optical frame in the world.

    ``covariance`` is float64 (12, 12) over the error state ``[position_m (3), velocity_mps (3),
    attitude rotation vector (3, rad), angular_rate_rps (3)]``; every value is finite.

    The pose is the filter's online estimate (the odometry's world). ``correction_position_m``
    and ``correction_quat_xyzw`` are the loop closer's latest correction ``C`` (a
    :class:`SlamCorrectionMsg` passed on; identity before any closure): the corrected pose is
    ``C · T_world_camera``.
    """

    KIND: ClassVar[str] = "slam_state"
    kind: Literal["slam_state"] = "slam_state"
    stamp_s: Stamp
    position_m: _arr("float64", 3, finite=True)
    velocity_mps: _arr("float64", 3, finite=True)
    quat_xyzw: _arr("float64", 4, finite=True)
    angular_rate_rps: _arr("float64", 3, finite=True)
    covariance: _arr("float64", 12, 12, finite=True)
    correction_position_m: _arr("float64", 3, finite=True) = Field(
        default_factory=lambda: np.zeros(3)
    )
    correction_quat_xyzw: _arr("float64", 4, finite=True) = Field(
        default_factory=lambda: np.array([0.0, 0.0, 0.0, 1.0])
    )

    @field_validator("quat_xyzw", "correction_quat_xyzw")
    @classmethod
    def _unit(cls, q: np.ndarray) -> np.ndarray:
        return _unit_quaternion(q)


class SlamCorrectionMsg(BaseMessage):
    """A loop closure's correction of the online poses (topic ``slam/correction``), world frame.

    ``C = (quat_xyzw, position_m)`` maps the online world onto the corrected one for the
    newest keyframe (``keyframe``, its stamp ``stamp_s``) and the frames after it:
    ``T_corrected = C · T_online``. ``closures`` counts the closures accepted so far.
    """

    KIND: ClassVar[str] = "slam_correction"
    kind: Literal["slam_correction"] = "slam_correction"
    stamp_s: Stamp
    keyframe: Count
    position_m: _arr("float64", 3, finite=True)
    quat_xyzw: _arr("float64", 4, finite=True)
    closures: Count = 0

    @field_validator("quat_xyzw")
    @classmethod
    def _unit(cls, q: np.ndarray) -> np.ndarray:
        return _unit_quaternion(q)


class BufferEntry(BaseRecord):
    """One buffer entry (thesis section IV.E): a new or re-observed feature's metrics.

    Attributes
    ----------
    feature_id : int
        Map id of a re-observed feature, ``-1`` for a new one.
    kind : {"ellipsoid", "prism"}
    metric_names : list of str
        Distinct store metric names (``x y z a b c qx qy qz qw``, colour and GIS means).
    values, sigmas : numpy.ndarray
        float64 (m,) metric values and one-sigma uncertainties in the metrics' units (NaN where
        unknown); ``sigmas`` >= 0.
    n_obs : int
        Observations the values summarise (>= 1).
    """

    feature_id: Annotated[int, BeforeValidator(_np_int), Field(ge=-1, le=_INT64_MAX)]
    kind: FeatureKind
    metric_names: Annotated[list[MetricName], Field(max_length=256), _bounded(256)]
    values: _arr("float64", None)
    sigmas: _arr("float64", None, nonneg=True)
    n_obs: Annotated[int, BeforeValidator(_np_int), Field(ge=1, le=_INT64_MAX)] = 1

    @model_validator(mode="after")
    def _lengths(self) -> BufferEntry:
        m = len(self.metric_names)
        if self.values.shape != (m,) or self.sigmas.shape != (m,):
            raise ValueError(
                f"values {self.values.shape} and sigmas {self.sigmas.shape} must have the "
                f"length of metric_names ({m},)"
            )
        if len(set(self.metric_names)) != m:
            raise ValueError(f"metric_names has duplicates: {self.metric_names}")
        return self


class BufferEntryMsg(BaseMessage):
    """Entries for the database buffer (topic ``kvdb/buffer``)."""

    KIND: ClassVar[str] = "buffer"
    kind: Literal["buffer"] = "buffer"
    stamp_s: Stamp
    entries: Annotated[
        list[BufferEntry], Field(max_length=MAX_FEATURES), _bounded(MAX_FEATURES)
    ] = Field(default_factory=list)


# --------------------------------------------------------------------------------------------
# Range queries
# --------------------------------------------------------------------------------------------

Bound = Annotated[
    list[Real | None], BeforeValidator(_tuple_to_list), Field(min_length=2, max_length=2)
]


class RangeQueryMsg(BaseMessage):
    """A range query on the store (queryable ``kvdb/query``).

    Attributes
    ----------
    bounds : dict of str to [lo, hi]
        Closed interval per metric; ``None`` or NaN (or ∓inf) leaves that side unbounded;
        ``lo > hi`` is rejected. Whether every metric exists is for the answering side to check
        (:meth:`check_metrics`).
    feature_kind : {"ellipsoid", "prism"} or None
        Only features of this kind.
    limit : int
        At most this many features in the reply, 1 .. :data:`MAX_QUERY_LIMIT`.
    """

    KIND: ClassVar[str] = "range_query"
    VERSION: ClassVar[int] = QUERY_SCHEMA_VERSION
    kind: Literal["range_query"] = "range_query"
    schema_version: int = Field(
        QUERY_SCHEMA_VERSION, description="Schema version of the range query; this build reads 2"
    )
    bounds: Annotated[dict[MetricName, Bound], Field(max_length=64), _bounded(64)] = Field(
        default_factory=dict
    )
    feature_kind: FeatureKind | None = None
    limit: Annotated[int, BeforeValidator(_np_int), Field(ge=1, le=MAX_QUERY_LIMIT)] = 1000

    @field_validator("bounds")
    @classmethod
    def _ordered(cls, v: dict[str, list[float | None]]) -> dict[str, list[float | None]]:
        for name, (lo, hi) in v.items():
            if lo is not None and hi is not None and lo > hi:  # NaN compares False: unbounded
                raise ValueError(f"bounds[{name!r}]: lo {lo!r} > hi {hi!r}")
        return v

    def intervals(self) -> dict[str, tuple[float, float]]:
        """The bounds as ``(lo, hi)`` floats, unbounded sides as ``-inf`` / ``+inf``."""
        out = {}
        for name, (lo, hi) in self.bounds.items():
            lo_f = -math.inf if lo is None or math.isnan(lo) else lo
            hi_f = math.inf if hi is None or math.isnan(hi) else hi
            out[name] = (lo_f, hi_f)
        return out

    def check_metrics(self, known: Iterable[str]) -> None:
        """Raise :class:`InputError` naming the bounded metrics not in ``known``."""
        known_set = set(known)
        unknown = sorted(set(self.bounds) - known_set)
        if unknown:
            raise InputError(
                f"unknown metric(s) {', '.join(unknown)}; known: {', '.join(sorted(known_set))}"
            )


class RangeReplyMsg(BaseMessage):
    """The answer to a :class:`RangeQueryMsg`: the matching features column by column, or an
    error (``schema_version`` :data:`QUERY_SCHEMA_VERSION`).

    Attributes
    ----------
    error : str or None
        Why the query was refused (unknown metric, ...); no features then.
    truncated : bool
        More features matched than the query's ``limit``.
    ids : numpy.ndarray
        int64 (n,) map ids, >= 0, ascending in the query agent's replies.
    kinds : numpy.ndarray
        uint8 (n,) kind codes: ``FEATURE_KINDS[code]`` (0 ellipsoid, 1 prism, 2 area).
    n_obs : numpy.ndarray
        int64 (n,) observation counts, >= 0.
    metric_names : list of str
        (m,) distinct metric names, the rows of ``columns`` (the store's order).
    columns : numpy.ndarray
        float64 (m, n): row ``j`` is metric ``metric_names[j]`` of every feature, values as
        stored (NaN where a feature lacks the metric; world frame, the metric's units).
        :meth:`column` gives one by name.

    Notes
    -----
    Nothing here is per feature: decoding a reply makes four numpy views of the bytes msgpack
    unpacked. :attr:`kind_names`, :attr:`values`, :attr:`centroid_m`, :attr:`axes_m`
    and :attr:`quat_xyzw` are computed from the columns when asked; :meth:`as_dicts` builds
    the per-feature records a person reads (``cans query --json``).
    """

    KIND: ClassVar[str] = "range_reply"
    VERSION: ClassVar[int] = QUERY_SCHEMA_VERSION
    kind: Literal["range_reply"] = "range_reply"
    schema_version: int = Field(
        QUERY_SCHEMA_VERSION, description="Schema version of the range reply; this build reads 2"
    )
    error: Annotated[str, Field(max_length=4096)] | None = None
    truncated: bool = False
    ids: _arr("int64", None, nonneg=True) = Field(default_factory=lambda: np.zeros(0, np.int64))
    kinds: _arr("uint8", None) = Field(default_factory=lambda: np.zeros(0, np.uint8))
    n_obs: _arr("int64", None, nonneg=True) = Field(default_factory=lambda: np.zeros(0, np.int64))
    metric_names: Annotated[list[MetricName], Field(max_length=256), _bounded(256)] = Field(
        default_factory=list
    )
    columns: _arr("float64", None, None) = Field(default_factory=lambda: np.zeros((0, 0)))

    @model_validator(mode="after")
    def _same_length(self) -> RangeReplyMsg:
        n, m = self.ids.shape[0], len(self.metric_names)
        if m == 0 and self.columns.size == 0 and self.columns.shape != (0, n):
            empty = np.zeros((0, n))
            empty.flags.writeable = False
            object.__setattr__(self, "columns", empty)  # no metrics: a (0, n) table
        got = {"kinds": self.kinds.shape, "n_obs": self.n_obs.shape, "columns": self.columns.shape}
        want = {"kinds": (n,), "n_obs": (n,), "columns": (m, n)}
        bad = [f"{k} {got[k]} (expected {want[k]})" for k in got if got[k] != want[k]]
        if bad:
            raise ValueError(f"columns disagree with ids ({n},): " + "; ".join(bad))
        if len(set(self.metric_names)) != m:
            raise ValueError(f"metric_names has duplicates: {self.metric_names}")
        if n and int(self.kinds.max()) >= len(FEATURE_KINDS):
            raise ValueError(
                f"kinds: codes are 0 (ellipsoid), 1 (prism) or 2 (area), got {int(self.kinds.max())}"
            )
        if self.error is not None and (n or self.truncated):
            raise ValueError("an error reply carries no features and is not truncated")
        return self

    @classmethod
    def failure(cls, error: str) -> RangeReplyMsg:
        """An error reply (its first 4096 characters; ``"error"`` if empty)."""
        ids, kinds, n_obs, cols = _EMPTY_ARRAYS
        text = str(error)[:4096] or "error"
        return _reply_from_checked(text, False, ids, kinds, n_obs, [], cols)

    @classmethod
    def from_table(
        cls,
        ids: np.ndarray,
        kinds: Any,
        n_obs: np.ndarray,
        metric_names: Sequence[str],
        values: np.ndarray,
        *,
        truncated: bool = False,
    ) -> RangeReplyMsg:
        """A reply of ``n`` features from a row table (what a store search gathers).

        Parameters
        ----------
        ids, n_obs : numpy.ndarray
            int64 (n,), >= 0.
        kinds : numpy.ndarray or sequence of str
            (n,) kind codes (integers 0 or 1) or kind names (``"ellipsoid"``, ``"prism"``).
        metric_names : sequence of str
            (m,) distinct metric names, the columns of ``values``.
        values : numpy.ndarray
            float64 (n, m), one row per feature.
        truncated : bool
            More features matched than were kept.

        Returns
        -------
        RangeReplyMsg
            Its ``columns`` are the rows of one transposed copy of ``values``.

        Notes
        -----
        C-contiguous native ``int64`` ids and counts and ``uint8`` codes are checked by hand as
        the model checks them (>= 0, codes < 2, names distinct and valid, shapes) and **handed
        over**: made read-only in place, not copied, so the caller must not write to them
        again. Anything else goes through the model (converted and copied, or refused with its
        ``ValidationError``).
        """
        names = list(metric_names)
        n = len(ids)
        codes = _kind_codes(kinds, n)
        if (
            type(values) is np.ndarray
            and values.ndim == 2
            and values.shape == (n, len(names))
            and values.dtype == _F64N
            and type(ids) is np.ndarray
            and type(n_obs) is np.ndarray
            and type(codes) is np.ndarray
            and ids.dtype == _I64N
            and n_obs.dtype == _I64N
            and codes.dtype == _U8N
            and ids.shape == n_obs.shape == codes.shape
            and ids.flags.c_contiguous
            and n_obs.flags.c_contiguous
            and codes.flags.c_contiguous
        ):
            cols = values.T.copy()  # (m, n), C order: one copy
            cols.flags.writeable = False
            ids.flags.writeable = False
            n_obs.flags.writeable = False
            codes.flags.writeable = False
            reply = _reply_from_columns(None, truncated, ids, codes, n_obs, names, cols)
            if reply is not None:
                return reply
        table = np.asarray(values)
        cols = table.T if table.ndim == 2 else table  # the model words what is wrong
        return cls(
            ids=ids, kinds=codes, n_obs=n_obs, metric_names=names, columns=cols, truncated=truncated
        )

    def __len__(self) -> int:
        return int(self.ids.shape[0])

    def column(self, name: str) -> np.ndarray:
        """float64 (n,) the values of metric ``name`` (a view of :attr:`columns`).

        Raises
        ------
        InputError
            The reply has no such metric (the text names the ones it has).
        """
        try:
            return self.columns[self.metric_names.index(name)]
        except ValueError:
            raise InputError(
                f"the reply has no metric {name!r}; it has {', '.join(self.metric_names)}"
            ) from None

    @property
    def kind_names(self) -> list[str]:
        """(n,) ``"ellipsoid"``, ``"prism"`` or ``"area"`` per feature."""
        return [FEATURE_KINDS[c] for c in self.kinds.tolist()]

    @property
    def values(self) -> np.ndarray:
        """float64 (n, m) one row per feature (a transposed view of :attr:`columns`)."""
        return self.columns.T

    def _stack(self, names: tuple[str, ...], fill: tuple[float, ...]) -> np.ndarray:
        """float64 (n, len(names)) the named columns side by side (``fill`` where absent)."""
        at = {k: j for j, k in enumerate(self.metric_names)}
        out = np.empty((len(self), len(names)))
        for j, (k, f) in enumerate(zip(names, fill, strict=True)):
            out[:, j] = self.columns[at[k]] if k in at else f
        return out

    @property
    def centroid_m(self) -> np.ndarray:
        """float64 (n, 3) the columns ``x y z`` (NaN where absent): centroids, world, m."""
        return self._stack(("x", "y", "z"), (math.nan,) * 3)

    @property
    def axes_m(self) -> np.ndarray:
        """float64 (n, 3) the columns ``a b c`` (NaN where absent): semi-axes, m."""
        return self._stack(("a", "b", "c"), (math.nan,) * 3)

    @property
    def quat_xyzw(self) -> np.ndarray:
        """float64 (n, 4) the columns ``qx qy qz qw`` scaled to unit length (the identity where
        absent; NaN rows where the norm is 0 or not finite).

        The stored quaternions are running means of the observed ones (dbutil's updates and
        merges average them), so they are not unit length: in a real map 174 of 346 were more
        than 1 % off. A rotation is their direction.
        """
        q = self._stack(("qx", "qy", "qz", "qw"), (0.0, 0.0, 0.0, 1.0))
        norm = np.sqrt(np.einsum("ij,ij->i", q, q))
        with np.errstate(divide="ignore", invalid="ignore"):
            q /= norm[:, None]
        q[~((norm > 1e-12) & (norm < math.inf))] = math.nan  # NaN compares False: bad too
        return q

    def as_dicts(self) -> list[dict[str, Any]]:
        """The features as JSON-ready dicts (``id, kind, centroid, axes, quat_xyzw`` (unit),
        ``n_obs`` and one key per metric, NaN as ``None``), the shape of ``map.json`` entries:
        the records of ``cans query --json``."""
        cols = {
            k: [None if v != v else v for v in a]  # NaN as None
            for k, a in zip(self.metric_names, self.columns.tolist(), strict=True)
        }
        per = zip(
            self.ids.tolist(),
            self.kind_names,
            self.centroid_m.tolist(),
            self.axes_m.tolist(),
            self.quat_xyzw.tolist(),
            self.n_obs.tolist(),
            strict=True,
        )
        out = []
        for i, (fid, kind, cen, axe, qua, nob) in enumerate(per):
            d: dict[str, Any] = {
                "id": fid, "kind": kind, "centroid": cen, "axes": axe, "quat_xyzw": qua,
                "n_obs": nob,
            }  # fmt: skip
            for k, v in cols.items():
                d[k] = v[i]
            out.append(d)
        return out


# --------------------------------------------------------------------------------------------
# Planning and health
# --------------------------------------------------------------------------------------------


class GoalMsg(BaseMessage):
    """A navigation goal (topic ``planning/goal``), world frame."""

    KIND: ClassVar[str] = "goal"
    kind: Literal["goal"] = "goal"
    position_m: _arr("float64", 3, finite=True)
    velocity_mps: _arr("float64", 3, finite=True) | None = None


class TrajectoryMsg(BaseMessage):
    """A planned trajectory (topic ``planning/trajectory``), world frame.

    ``t_s`` (N,) finite, non-decreasing; ``position_m`` and ``velocity_mps`` (N, 3) finite;
    ``cost`` and ``clearance_m`` may be NaN (unknown) or inf (no obstacle in range);
    ``solve_ms`` >= 0.
    """

    KIND: ClassVar[str] = "trajectory"
    kind: Literal["trajectory"] = "trajectory"
    stamp_s: Stamp
    success: bool
    reason: Annotated[str, Field(max_length=4096)] = ""
    t_s: _arr("float64", None, finite=True)
    position_m: _arr("float64", None, 3, finite=True)
    velocity_mps: _arr("float64", None, 3, finite=True)
    cost: Real = math.nan
    clearance_m: Real = math.nan
    iterations: Count = 0
    solve_ms: Annotated[float, BeforeValidator(_np_float), Field(ge=0, allow_inf_nan=False)] = 0.0

    @model_validator(mode="after")
    def _columns(self) -> TrajectoryMsg:
        n = self.t_s.shape[0]
        if self.position_m.shape != (n, 3) or self.velocity_mps.shape != (n, 3):
            raise ValueError(
                f"position_m {self.position_m.shape} and velocity_mps {self.velocity_mps.shape} "
                f"must be ({n}, 3) like t_s"
            )
        if n > 1 and (np.diff(self.t_s) < 0).any():
            raise ValueError("t_s must be non-decreasing")
        return self


class MissionStatusMsg(BaseMessage):
    """Where the mission stands (topic ``mission/status``), run world.

    ``state``: ``running``, ``done`` (every task done), ``finished`` (every task ended, some
    failed) or ``failed``; ``task_index`` the active task (-1: none); ``goal_m`` the goal
    published (None: none); ``reason`` why, in words; ``tasks_json`` the per-task states
    (:meth:`cans.planning.mission.MissionStatus.to_dict`, JSON text).
    """

    KIND: ClassVar[str] = "mission_status"
    kind: Literal["mission_status"] = "mission_status"
    stamp_s: Stamp
    state: Annotated[str, Field(pattern=r"^[a-z_]+$", max_length=32)]
    task_index: Annotated[int, BeforeValidator(_np_int), Field(ge=-1, le=_INT64_MAX)] = -1
    goal_m: _arr("float64", 3, finite=True) | None = None
    reason: Annotated[str, Field(max_length=4096)] = ""
    tasks_json: Annotated[str, Field(max_length=65536)] = ""


class HealthMsg(BaseMessage):
    """An agent's health (topic ``health/<agent>``): state, pid and event counters."""

    KIND: ClassVar[str] = "health"
    kind: Literal["health"] = "health"
    agent: Annotated[str, Field(pattern=r"^[A-Za-z0-9_\-]+$", max_length=64)]
    state: Annotated[str, Field(pattern=r"^[A-Za-z0-9_\-]+$", max_length=64)]
    pid: Count
    counters: Annotated[dict[CounterName, Count], Field(max_length=256), _bounded(256)] = Field(
        default_factory=dict, description="e.g. received, dropped, bad_messages"
    )


# --------------------------------------------------------------------------------------------
# Fast paths of the range query and its reply
# --------------------------------------------------------------------------------------------
#
# A range query and its answer cross the bus on every query round trip, where pydantic's
# validation costs several times the msgpack work. For these two kinds, :func:`decode` first
# tries a hand-written check of the decoded map. It accepts only maps that are plainly valid
# (exact types, the field's own dtype, every field present for a reply) and returns the same
# message the model would build; on anything else it returns None and the model validates,
# so a refusal always gets the model's wording. A test checks on valid, random and mutated
# maps that the fast path never accepts what the model refuses and builds equal messages.

_FEATURE_KINDS = frozenset(FEATURE_KINDS)
_METRIC_RE = re.compile(r"[A-Za-z][A-Za-z0-9_]*")
_good_names: set[str] = set()  # names that passed MetricName (bounded, see _metric_name_ok)


def _metric_name_ok(name: Any) -> bool:
    """``name`` is a valid :data:`MetricName` (a str of at most 64 characters, the pattern)."""
    if type(name) is not str:
        return False
    if name in _good_names:
        return True
    if len(name) > 64 or _METRIC_RE.fullmatch(name) is None:
        return False
    if len(_good_names) < 4096:
        _good_names.add(name)
    return True


def _trusted(cls: type[BaseMessage], fields: dict[str, Any]) -> Any:
    """An instance of ``cls`` holding ``fields`` (every field, in declaration order), which
    already satisfy its schema. What ``model_construct`` does, minus its per-field work."""
    m = cls.__new__(cls)
    object.__setattr__(m, "__dict__", fields)
    object.__setattr__(m, "__pydantic_fields_set__", set(fields))
    object.__setattr__(m, "__pydantic_extra__", None)
    object.__setattr__(m, "__pydantic_private__", None)
    return m


_QUERY_KEYS = frozenset(("kind", "schema_version", "bounds", "feature_kind", "limit"))


def _fast_range_query(obj: dict[str, Any]) -> RangeQueryMsg | None:
    """The :class:`RangeQueryMsg` of a decoded map (``kind`` and ``schema_version`` checked),
    or None when the model must decide."""
    if not _QUERY_KEYS.issuperset(obj):
        return None
    bounds = obj["bounds"] if "bounds" in obj else {}
    if type(bounds) is not dict or len(bounds) > 64:
        return None
    for name, pair in bounds.items():
        if type(pair) is not list or len(pair) != 2 or not _metric_name_ok(name):
            return None
        lo, hi = pair
        tlo, thi = type(lo), type(hi)
        if tlo is float:
            if thi is float:
                if lo > hi:
                    return None
            elif hi is not None:
                return None
        elif lo is not None or (thi is not float and hi is not None):
            return None
    kind = obj.get("feature_kind")
    if kind is not None and (type(kind) is not str or kind not in _FEATURE_KINDS):
        return None
    limit = obj.get("limit", 1000)
    if type(limit) is not int or not 1 <= limit <= MAX_QUERY_LIMIT:
        return None
    return _trusted(
        RangeQueryMsg,
        {
            "schema_version": QUERY_SCHEMA_VERSION,
            "kind": "range_query",
            "bounds": bounds,
            "feature_kind": kind,
            "limit": limit,
        },
    )


_REPLY_KEYS = frozenset(("kind", "schema_version", *RangeReplyMsg.model_fields))
_I64 = np.dtype("<i8")
_F64 = np.dtype("<f8")
_U8 = np.dtype("u1")


def _fast_array(value: Any, name: str, dt: np.dtype, n: int | None) -> Any:
    """The read-only 1-D array of a wire map of dtype ``name`` and shape ``(n,)`` (any length
    when ``n`` is None), else None."""
    if type(value) is not dict or len(value) != 3 or value.get("dtype") != name:
        return None
    s, data = value.get("shape"), value.get("data")
    if type(s) is not list or len(s) != 1 or type(data) is not bytes or type(s[0]) is not int:
        return None
    if (n is not None and s[0] != n) or len(data) != s[0] * dt.itemsize:
        return None
    return np.frombuffer(data, dtype=dt)


_good_name_lists: set[tuple[str, ...]] = set()  # metric_names that passed (bounded)


def _names_ok(names: Any) -> bool:
    """``names`` (an iterable of str) are distinct valid metric names."""
    try:
        key = tuple(names)
        if key in _good_name_lists:
            return True
    except TypeError:  # an unhashable item
        return False
    if not all(map(_metric_name_ok, key)) or len(set(key)) != len(key):
        return False
    if len(_good_name_lists) < 1024:
        _good_name_lists.add(key)
    return True


def _nonneg_i64(a: np.ndarray) -> bool:
    """Every entry of the C-contiguous native int64 array ``a`` is >= 0."""
    if not _LITTLE:
        return not (a < 0).any()
    # The sign bit of a little-endian int64 is the top bit of its last byte: every 8th byte
    # must be below 0x80. A copy of the bytes sliced as bytes is several times cheaper than
    # a numpy reduction or a strided memoryview (0.7 against 2.7 and 6 us for 400 ids).
    return a.tobytes()[7::8].isascii()


_I64N = np.dtype(np.int64)
_F64N = np.dtype(np.float64)
_U8N = np.dtype(np.uint8)
_I8N = np.dtype(np.int8)
_KIND_CODE = {k: i for i, k in enumerate(FEATURE_KINDS)}
_CODE_BYTES = bytes(range(len(FEATURE_KINDS)))  # the valid kind codes, as bytes


def _codes_ok(codes: np.ndarray) -> bool:
    """Every entry of the C-contiguous uint8 array ``codes`` is a kind code."""
    return not memoryview(codes).cast("B").tobytes().translate(None, _CODE_BYTES)


def _kind_codes(kinds: Any, n: int) -> Any:
    """``kinds`` as a uint8 (n,) code array when it is kind names or integer codes that fit,
    else ``kinds`` itself (for the model to refuse)."""
    if isinstance(kinds, np.ndarray) and kinds.dtype.kind in "iu":
        if kinds.dtype == _U8N:
            return kinds
        if kinds.dtype == _I8N and kinds.flags.c_contiguous:  # the store's codes
            return kinds.view(np.uint8)  # a negative code shows as >= 128: refused later
        if kinds.size and not (0 <= int(kinds.min()) and int(kinds.max()) < len(FEATURE_KINDS)):
            return kinds
        return kinds.astype(np.uint8)
    if isinstance(kinds, (list, tuple)) and len(kinds) == n:
        if n and kinds.count(kinds[0]) == n and kinds[0] in _KIND_CODE:  # one kind (usual)
            return np.full(n, _KIND_CODE[kinds[0]], np.uint8)
        try:
            return np.fromiter(map(_KIND_CODE.__getitem__, kinds), np.uint8, n)
        except (KeyError, TypeError):
            return kinds
    return kinds


def _reply_from_columns(
    error: Any,
    truncated: Any,
    ids: np.ndarray,
    kinds: np.ndarray,
    n_obs: np.ndarray,
    names: Any,
    columns: np.ndarray,
    *,
    signs_ok: bool = False,
) -> RangeReplyMsg | None:
    """The reply holding these values when they satisfy :class:`RangeReplyMsg` as they are
    (exact types), else None. The caller has checked that the arrays are read-only,
    C-contiguous, of the field's dtype, ``ids``, ``kinds`` and ``n_obs`` of one shape (n,) and
    ``columns`` of shape (len(names), n); ``signs_ok``: ``ids`` and ``n_obs`` are known to be
    >= 0 as well."""
    if error is not None and (type(error) is not str or len(error) > 4096):
        return None
    if type(truncated) is not bool or type(names) is not list or len(names) > 256:
        return None
    if error is not None and (ids.shape[0] or truncated):
        return None
    if not (signs_ok or (_nonneg_i64(ids) and _nonneg_i64(n_obs))):
        return None
    if not _codes_ok(kinds) or not _names_ok(names):
        return None
    return _reply_from_checked(error, truncated, ids, kinds, n_obs, names, columns)


def _reply_from_checked(
    error: str | None,
    truncated: bool,
    ids: np.ndarray,
    kinds: np.ndarray,
    n_obs: np.ndarray,
    names: list[str],
    columns: np.ndarray,
) -> RangeReplyMsg:
    return _trusted(
        RangeReplyMsg,
        {
            "schema_version": QUERY_SCHEMA_VERSION,
            "kind": "range_reply",
            "error": error,
            "truncated": truncated,
            "ids": ids,
            "kinds": kinds,
            "n_obs": n_obs,
            "metric_names": names,
            "columns": columns,
        },
    )


def _empty(*shape: int, dtype: Any = np.float64) -> np.ndarray:
    a = np.zeros(shape, dtype)
    a.flags.writeable = False
    return a


# The arrays of an error reply (read-only, so they can be shared): ids, kinds, n_obs, columns.
_EMPTY_ARRAYS = (
    _empty(0, dtype=np.int64),
    _empty(0, dtype=np.uint8),
    _empty(0, dtype=np.int64),
    _empty(0, 0),
)


def _fast_range_reply(obj: dict[str, Any]) -> RangeReplyMsg | None:
    """The :class:`RangeReplyMsg` of a decoded map holding every field (``kind`` and
    ``schema_version`` checked), or None when the model must decide."""
    if len(obj) != len(_REPLY_KEYS) or not _REPLY_KEYS.issuperset(obj) or not _LITTLE:
        return None
    names = obj["metric_names"]
    if type(names) is not list:
        return None
    ids = _fast_array(obj["ids"], "int64", _I64, None)
    if ids is None:
        return None
    n = ids.shape[0]
    kinds = _fast_array(obj["kinds"], "uint8", _U8, n)
    n_obs = _fast_array(obj["n_obs"], "int64", _I64, n)
    cols = _fast_table(obj["columns"], len(names), n)
    if kinds is None or n_obs is None or cols is None:
        return None
    # >= 0 (see _nonneg_i64), on the wire bytes the arrays view
    if not (obj["ids"]["data"][7::8].isascii() and obj["n_obs"]["data"][7::8].isascii()):
        return None
    return _reply_from_columns(
        obj["error"], obj["truncated"], ids, kinds, n_obs, names, cols, signs_ok=True
    )


def _fast_table(value: Any, m: int, n: int) -> Any:
    """The read-only float64 (m, n) array of a wire map of exactly that dtype and shape, else
    None."""
    if type(value) is not dict or len(value) != 3 or value.get("dtype") != "float64":
        return None
    s, data = value.get("shape"), value.get("data")
    if type(s) is not list or type(data) is not bytes or s != [m, n] or len(data) != 8 * m * n:
        return None
    if type(s[0]) is not int or type(s[1]) is not int:
        return None
    return np.frombuffer(data, dtype=_F64).reshape(m, n)


#: Fast decoders by kind (see the notes above).
_FAST_DECODE = {"range_query": _fast_range_query, "range_reply": _fast_range_reply}


# --------------------------------------------------------------------------------------------
# The union and the codec
# --------------------------------------------------------------------------------------------

_CLASSES: tuple[type[BaseMessage], ...] = (
    RGBDFrameMsg,
    ImuMsg,
    FeaturesMsg,
    MatchesMsg,
    SlamStateMsg,
    SlamCorrectionMsg,
    BufferEntryMsg,
    RangeQueryMsg,
    RangeReplyMsg,
    GoalMsg,
    TrajectoryMsg,
    MissionStatusMsg,
    HealthMsg,
)

#: Every message, told apart by its ``kind``.
Message = Annotated[
    RGBDFrameMsg
    | ImuMsg
    | FeaturesMsg
    | MatchesMsg
    | SlamStateMsg
    | SlamCorrectionMsg
    | BufferEntryMsg
    | RangeQueryMsg
    | RangeReplyMsg
    | GoalMsg
    | TrajectoryMsg
    | MissionStatusMsg
    | HealthMsg,
    Field(discriminator="kind"),
]

#: Message class by ``kind`` tag.
MESSAGE_TYPES: dict[str, type[BaseMessage]] = {c.KIND: c for c in _CLASSES}

#: The message class each topic (after ``cans/<robot>/``) carries; ``health/<agent>`` carries
#: :class:`HealthMsg`, and replies of ``kvdb/query`` are :class:`RangeReplyMsg`.
TOPIC_MESSAGES: dict[str, type[BaseMessage]] = {
    "sensor/rgbd": RGBDFrameMsg,
    "sensor/imu": ImuMsg,
    "imaging/features": FeaturesMsg,
    "match/matches": MatchesMsg,
    "slam/state": SlamStateMsg,
    "slam/correction": SlamCorrectionMsg,
    "kvdb/buffer": BufferEntryMsg,
    "kvdb/query": RangeQueryMsg,
    "planning/goal": GoalMsg,
    "planning/trajectory": TrajectoryMsg,
    "mission/status": MissionStatusMsg,
}


def _is_array_field(field: Any) -> bool:
    return any(isinstance(x, Array) for x in field.metadata)


#: Per message class, its fields after ``kind`` and ``schema_version`` in declaration order,
#: each with True when it is a (non-optional) array field.
_WIRE_FIELDS: dict[type[BaseMessage], tuple[tuple[str, bool], ...]] = {
    c: tuple(
        (n, _is_array_field(f))
        for n, f in c.model_fields.items()
        if n not in ("kind", "schema_version")
    )
    for c in _CLASSES
}


def _to_wire(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return _array_to_wire(value)
    if isinstance(value, BaseRecord):
        return {n: _to_wire(v) for n, v in value.__dict__.items()}
    if isinstance(value, list) and value and isinstance(value[0], BaseRecord):
        return [_to_wire(v) for v in value]
    return value  # scalars, and dicts and lists of scalars (no schema nests arrays in those)


def encode(msg: BaseMessage) -> bytes:
    """Encode a message as msgpack bytes (layout: ``docs/wire-format.md``).

    Parameters
    ----------
    msg : BaseMessage
        One of the message classes of this module (:data:`MESSAGE_TYPES`).

    Returns
    -------
    bytes
        A msgpack map: ``kind``, ``schema_version``, then the fields in declaration order.

    Raises
    ------
    InputError
        If ``msg`` is not a message of this module.
    """
    cls = type(msg)
    if not isinstance(msg, BaseMessage) or MESSAGE_TYPES.get(cls.KIND) is not cls:
        raise InputError(
            f"encode: expected a message ({', '.join(c.__name__ for c in _CLASSES)}), "
            f"got {cls.__name__}"
        )
    fields = msg.__dict__
    wire: dict[str, Any] = {"kind": cls.KIND, "schema_version": fields["schema_version"]}
    for name, is_array in _WIRE_FIELDS[cls]:
        value = fields[name]
        if is_array and type(value) is np.ndarray:  # the common case, without _to_wire's tests
            wire[name] = _array_to_wire(value)
        else:
            wire[name] = _to_wire(value)
    try:
        # A Packer sized to the message up front is several times slower for large frames
        # (a fresh large allocation per call); the default growing buffer is faster.
        return msgpack.packb(wire, use_bin_type=True)
    except (TypeError, ValueError, OverflowError) as exc:  # only a model_construct()-ed message
        raise InputError(
            f"encode: {cls.__name__} holds a value msgpack cannot carry ({exc})"
        ) from exc


class _Budget:
    """Counts containers and their items while msgpack builds them; raises past the limit."""

    __slots__ = ("left",)

    def __init__(self, limit: int) -> None:
        self.left = limit

    def list_hook(self, value: list[Any]) -> list[Any]:
        self.left -= 1 + len(value)
        if self.left < 0:
            raise DecodeError(f"more than {MAX_OBJECTS} msgpack objects", "msgpack")
        return value

    def object_hook(self, value: dict[Any, Any]) -> dict[Any, Any]:
        self.left -= 1 + len(value)
        if self.left < 0:
            raise DecodeError(f"more than {MAX_OBJECTS} msgpack objects", "msgpack")
        return value


def _summary(exc: ValidationError, limit: int = 3) -> str:
    parts = []
    for err in exc.errors(include_url=False, include_input=False)[:limit]:
        loc = ".".join(str(x) for x in err.get("loc", ())) or "(message)"
        parts.append(f"{loc}: {err.get('msg', '')}")
    more = exc.error_count() - limit
    return "; ".join(parts) + (f"; and {more} more" if more > 0 else "")


def _decode(data: Any, max_bytes: int, expect: tuple[type[BaseMessage], ...]) -> BaseMessage:
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise DecodeError(f"expected bytes, got {type(data).__name__}", "type")
    size = memoryview(data).nbytes
    if size > max_bytes:
        raise DecodeError(f"message of {size} bytes exceeds max_bytes {max_bytes}", "oversized")
    if size == 0:
        raise DecodeError("empty message", "msgpack")
    # Every msgpack object takes at least one byte, and the budget counts each container and
    # each of its items once: a payload of at most MAX_OBJECTS / 2 bytes cannot exceed it, so
    # the (per-container) counting hooks are needed only for larger payloads.
    hooks: dict[str, Any] = {}
    if 2 * size > MAX_OBJECTS:
        budget = _Budget(MAX_OBJECTS)
        hooks = {"list_hook": budget.list_hook, "object_hook": budget.object_hook}
    # The cyclic collector is paused while msgpack builds the containers: they hold no cycles,
    # and collections triggered by many fresh containers otherwise dominate the decode time.
    collect = gc.isenabled()
    if collect:
        gc.disable()
    try:
        obj = msgpack.unpackb(
            data,
            raw=False,
            use_list=True,
            strict_map_key=True,
            max_str_len=size,
            max_bin_len=size,
            max_array_len=min(size, MAX_CONTAINER_LEN),
            max_map_len=min(size, MAX_CONTAINER_LEN),
            max_ext_len=0,
            **hooks,
        )
    except DecodeError:
        raise
    except Exception as exc:
        raise DecodeError(f"malformed msgpack: {type(exc).__name__}: {exc}"[:500]) from exc
    finally:
        if collect:
            gc.enable()
    if not isinstance(obj, dict):
        raise DecodeError(f"expected a msgpack map, got {type(obj).__name__}", "envelope")
    kind = obj.get("kind")
    cls = MESSAGE_TYPES.get(kind) if isinstance(kind, str) else None
    if cls is None:
        raise DecodeError(
            f"unknown message kind {kind!r}"[:200] + f" (known: {', '.join(MESSAGE_TYPES)})",
            "envelope",
        )
    if expect and cls not in expect:
        raise DecodeError(
            f"expected {' or '.join(c.KIND for c in expect)}, got kind {kind!r}", "unexpected"
        )
    version = obj.get("schema_version")
    if type(version) is not int or version != cls.VERSION:
        if "schema_version" not in obj:
            got = "no schema_version"
        else:
            got = f"schema_version {version!r}"[:200] + " is not supported"
        raise DecodeError(
            f"{kind}: {got} (this build reads {kind} version {cls.VERSION}; "
            "docs/wire-format.md, Versioning)",
            "version",
        )
    fast = _FAST_DECODE.get(kind)
    if fast is not None:
        try:
            msg = fast(obj)
        except Exception:  # a fast path never decides a refusal: the model words it
            msg = None
        if msg is not None:
            return msg
    try:
        return cls.model_validate(obj)
    except ValidationError as exc:
        raise DecodeError(f"{kind}: invalid message: {_summary(exc)}"[:1000], "schema") from None


def decode(
    data: bytes,
    *,
    max_bytes: int = DEFAULT_MAX_BYTES,
    expect: type[BaseMessage] | tuple[type[BaseMessage], ...] | None = None,
) -> Message:
    """Decode msgpack bytes made by :func:`encode` (or by any client following
    ``docs/wire-format.md``) into a validated message.

    Parameters
    ----------
    data : bytes
        The payload (``bytes``, ``bytearray`` or ``memoryview``).
    max_bytes : int, optional
        Largest accepted payload, bytes (default :data:`DEFAULT_MAX_BYTES`, 64 MiB). Strings,
        binaries and arrays are bounded by the payload size; containers by
        :data:`MAX_CONTAINER_LEN` entries and :data:`MAX_OBJECTS` objects in all.
    expect : message class or tuple of them, optional
        Accept only these kinds (for example the class :data:`TOPIC_MESSAGES` names for the
        topic the payload came on); another kind raises ``DecodeError`` with kind
        ``"unexpected"`` before its fields are validated.

    Returns
    -------
    Message
        An instance of the class :data:`MESSAGE_TYPES` names for the payload's ``kind``. Array
        fields of the field's own dtype are read-only views of the ``bin`` objects msgpack
        unpacked (the payload's bytes are copied once, by msgpack, and not again).

    Raises
    ------
    DecodeError
        For anything else: never another exception for any input bytes (``exc.kind`` says why).
    InputError
        Only if ``max_bytes`` or ``expect`` themselves are wrong (a programming error).
    """
    if type(max_bytes) is not int or max_bytes < 1:
        raise InputError(f"max_bytes: expected a positive int, got {max_bytes!r}")
    if expect is None:
        expected: tuple[type[BaseMessage], ...] = ()
    else:
        expected = expect if isinstance(expect, tuple) else (expect,)
        bad = [c for c in expected if c not in _CLASSES]
        if bad or not expected:
            raise InputError(f"expect: expected message classes of this module, got {expect!r}")
    try:
        return _decode(data, max_bytes, expected)  # type: ignore[return-value]
    except DecodeError:
        raise
    except Exception as exc:  # the contract: DecodeError only (RecursionError, MemoryError, ...)
        raise DecodeError(f"cannot decode: {type(exc).__name__}: {exc}"[:500]) from exc

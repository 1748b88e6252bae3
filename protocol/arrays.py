"""numpy array field types for the message schemas.

An array field is ``Annotated[np.ndarray, ArraySpec(...)]``. Validation accepts a
``np.ndarray`` of a float64 dtype (either byte order) or, outside the wire, a list/tuple of
real numbers (so ``model_dump(mode="json")`` output validates back). It checks the shape
against the spec's allowed shapes and that every value is finite, and stores a read-only
view without copying, so a message cannot be changed through its fields (the sender's own
array stays writable). On the wire (validation context ``{"wire": True}``, set by the
codec) only ndarrays are accepted. Failures name the field (pydantic adds the location) and
describe the offending value.
"""

from __future__ import annotations

import functools
import math
import reprlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Annotated, Any, NoReturn

import numpy as np
from pydantic import GetCoreSchemaHandler, GetJsonSchemaHandler
from pydantic.json_schema import JsonSchemaValue
from pydantic_core import PydanticCustomError, core_schema

__all__ = [
    "AnyArray",
    "ArraySpec",
    "Int64Vec",
    "Mat3",
    "MatStack",
    "Mat6",
    "Marker",
    "Point",
    "Pose",
    "Pose2",
    "Pose3",
    "PoseStack",
    "PointSigma",
    "PointStack",
    "PoseSigma",
    "SquareMat",
    "Vec",
    "Vec2",
    "Vec3",
    "Vec6",
    "VecStack",
    "describe",
]

Shape = tuple[int | None, ...]
_F8 = np.dtype(np.float64)
#: Arrays up to this size are checked for finiteness in Python (faster than a ufunc call).
_SMALL = 64

#: Tolerances for pose matrices: bottom row exactly [0 .. 0 1] to this, rotation block
#: orthonormal (max |R^T R - I|) to ``ORTHO_TOL`` with det > 0.
POSE_ROW_TOL = 1e-9
ORTHO_TOL = 1e-6


_REPR = reprlib.Repr()  # keyword arguments need Python 3.12
_REPR.maxlevel, _REPR.maxlist, _REPR.maxdict, _REPR.maxstring, _REPR.maxother = 3, 6, 6, 40, 40


def describe(value: Any, limit: int = 80) -> str:
    """A short, bounded description of an offending value for error messages (safe for
    arbitrarily nested or huge input)."""
    if isinstance(value, np.ndarray):
        return f"ndarray(dtype={value.dtype.str}, shape={value.shape})"
    try:
        text = " ".join(_REPR.repr(value).split())
    except Exception:  # a hostile __repr__ must not escape
        text = f"<{type(value).__name__}>"
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _fail(code: str, label: str, message: str, value: Any) -> PydanticCustomError:
    return PydanticCustomError(
        code,
        "{label}: {message}; got {value}",
        {"label": label, "message": message, "value": describe(value)},
    )


def _all_finite(arr: np.ndarray) -> bool:
    if arr.size <= _SMALL:
        return all(map(math.isfinite, arr.ravel().tolist()))
    return bool(np.isfinite(arr).all())


@functools.lru_cache(maxsize=1024)
def _shape_ok(shapes: tuple[Shape, ...] | None, square: bool, shape: tuple[int, ...]) -> bool:
    if square and len(shape) >= 2 and shape[-1] != shape[-2]:
        return False
    return shapes is None or any(
        len(s) == len(shape) and all(d is None or d == n for d, n in zip(s, shape, strict=True))
        for s in shapes
    )


def _shape_text(shape: Shape) -> str:
    dims = ", ".join("n" if d is None else str(d) for d in shape)
    return f"({dims},)" if len(shape) == 1 else f"({dims})"


@dataclass(frozen=True, slots=True)
class ArraySpec:
    """Constraints of one array field.

    ``shapes`` lists the allowed shapes (``None`` in a dimension means any size; ``None``
    instead of the tuple means any shape); ``square`` requires the last two dimensions of a
    2-D-or-more array to be equal; ``positive`` requires every value > 0 (standard
    deviations); ``pose`` requires each trailing (k, k) block to be a homogeneous rigid
    transform (bottom row [0 .. 0 1], orthonormal rotation block with det > 0); ``integer``
    makes it an int64 array (keys, codes) instead of a finite float64 one.
    """

    label: str
    shapes: tuple[Shape, ...] | None = None
    square: bool = False
    positive: bool = False
    pose: bool = False
    integer: bool = False

    def check(self, value: Any, wire: bool = False) -> np.ndarray:
        """Validate ``value`` and return it as a read-only float64 (``integer``: int64)
        ndarray (a view)."""
        if type(value) is np.ndarray:
            arr = value
        elif isinstance(value, np.ndarray):
            arr = value.view(np.ndarray)
        elif not wire and isinstance(value, list | tuple):
            arr = self._from_sequence(value)
        else:
            kind = "an int64" if self.integer else "a float64"
            raise _fail("array_type", self.label, f"expected {kind} numpy array", value)
        dtype = arr.dtype
        if self.integer:
            if dtype.kind != "i" or dtype.itemsize != 8:
                raise _fail("array_dtype", self.label, "expected an int64 array", value)
        elif dtype is not _F8 and (dtype.kind != "f" or dtype.itemsize != 8):
            raise _fail("array_dtype", self.label, "expected a float64 array", value)
        if not _shape_ok(self.shapes, self.square, arr.shape):
            self._shape_error(arr)
        if not self.integer and not _all_finite(arr):
            bad = tuple(int(i) for i in np.argwhere(~np.isfinite(arr))[0])
            raise _fail("array_finite", self.label, f"non-finite value at index {bad}", value)
        if self.positive and not (arr > 0).all():
            raise _fail("array_positive", self.label, "every value must be > 0", value)
        if self.pose:
            self._check_pose(arr, value)
        if arr.flags.writeable:
            arr = arr.view()
            arr.flags.writeable = False
        return arr

    def _from_sequence(self, value: list | tuple) -> np.ndarray:
        try:
            arr = np.asarray(value)
        except (ValueError, TypeError, OverflowError):
            raise _fail(
                "array_type", self.label, "not a rectangular numeric array", value
            ) from None
        if self.integer:
            if arr.dtype.kind not in "iu" and not (arr.size == 0 and arr.dtype.kind == "f"):
                raise _fail("array_type", self.label, "expected integers", value)
            if arr.dtype.kind == "u" and arr.size and arr.max() > np.iinfo(np.int64).max:
                raise _fail("array_type", self.label, "integer does not fit in int64", value)
            return arr.astype(np.int64)
        if arr.dtype.kind not in "iuf":
            raise _fail("array_type", self.label, "expected real numbers", value)
        return arr.astype(np.float64)

    def _shape_error(self, arr: np.ndarray) -> NoReturn:
        if self.shapes is None:
            raise _fail("array_shape", self.label, "expected square matrices", arr)
        allowed = " or ".join(_shape_text(s) for s in self.shapes)
        square = " (square)" if self.square else ""
        raise _fail("array_shape", self.label, f"expected shape {allowed}{square}", arr)

    def _check_pose(self, arr: np.ndarray, value: Any) -> None:
        k = arr.shape[-1]
        bottom = np.zeros(k)
        bottom[-1] = 1.0
        if np.abs(arr[..., -1, :] - bottom).max(initial=0.0) > POSE_ROW_TOL:
            raise _fail("array_pose", self.label, "bottom row of a pose must be [0 .. 0 1]", value)
        rot = arr[..., :-1, :-1]
        with np.errstate(all="ignore"):  # huge garbage overflows to inf, which fails below
            gram = np.swapaxes(rot, -1, -2) @ rot
            ortho_err = np.abs(gram - np.eye(k - 1)).max(initial=0.0)
        if not ortho_err <= ORTHO_TOL or (np.linalg.det(rot) <= 0).any():
            raise _fail("array_pose", self.label, "rotation block is not a rotation", value)

    def __get_pydantic_core_schema__(
        self, source: type[Any], handler: GetCoreSchemaHandler
    ) -> core_schema.CoreSchema:
        def validate(value: Any, info: core_schema.ValidationInfo) -> np.ndarray:
            ctx = info.context
            return self.check(value, wire=bool(ctx and ctx.get("wire")))

        serialize: Callable[[np.ndarray], Any] = lambda a: a.tolist()  # noqa: E731
        return core_schema.with_info_plain_validator_function(
            validate,
            serialization=core_schema.plain_serializer_function_ser_schema(
                serialize, when_used="json"
            ),
        )

    def __get_pydantic_json_schema__(
        self, schema: core_schema.CoreSchema, handler: GetJsonSchemaHandler
    ) -> JsonSchemaValue:
        shapes = "any" if self.shapes is None else " or ".join(_shape_text(s) for s in self.shapes)
        return {"type": "array", "description": f"float64 array ({self.label}), shape {shapes}"}


Vec2 = Annotated[np.ndarray, ArraySpec("Vec2", ((2,),))]
Vec3 = Annotated[np.ndarray, ArraySpec("Vec3", ((3,),))]
Vec6 = Annotated[np.ndarray, ArraySpec("Vec6", ((6,),))]
Mat3 = Annotated[np.ndarray, ArraySpec("Mat3", ((3, 3),))]
Mat6 = Annotated[np.ndarray, ArraySpec("Mat6", ((6, 6),))]
#: SE(3) pose as a 4x4 homogeneous matrix.
Pose3 = Annotated[np.ndarray, ArraySpec("Pose3", ((4, 4),), pose=True)]
#: SE(2) pose as a 3x3 homogeneous matrix.
Pose2 = Annotated[np.ndarray, ArraySpec("Pose2", ((3, 3),), pose=True)]
#: SE(3) (4, 4) or SE(2) (3, 3) pose.
Pose = Annotated[np.ndarray, ArraySpec("Pose", ((4, 4), (3, 3)), pose=True)]
#: A stack of poses, (n, 4, 4) or (n, 3, 3).
PoseStack = Annotated[np.ndarray, ArraySpec("PoseStack", ((None, 4, 4), (None, 3, 3)), pose=True)]
#: Standard deviations of a pose's tangent (6,) or (3,) (planar), all > 0.
PoseSigma = Annotated[np.ndarray, ArraySpec("PoseSigma", ((6,), (3,)), positive=True)]
#: Standard deviations of a point or measurement (3,) or (2,) (planar), all > 0.
PointSigma = Annotated[np.ndarray, ArraySpec("PointSigma", ((3,), (2,)), positive=True)]
#: A point on the body or a measurement: (3,) or (2,) (planar).
Marker = Annotated[np.ndarray, ArraySpec("Marker", ((3,), (2,)))]
#: Any 1-D vector.
Vec = Annotated[np.ndarray, ArraySpec("Vec", ((None,),))]
#: Any square matrix.
SquareMat = Annotated[np.ndarray, ArraySpec("SquareMat", ((None, None),), square=True)]
#: Linearisation point of a GBP message: (d,) for Euclidean, (k, k) for a matrix Lie group.
Point = Annotated[np.ndarray, ArraySpec("Point", ((None,), (None, None)), square=True)]
#: Stacks of GBP messages (row i is message i): linearisation points (n, d) for Euclidean
#: variables or (n, k, k) for a matrix Lie group, information vectors (n, d) and matrices
#: (n, d, d), int64 edge keys and direction codes (n,).
PointStack = Annotated[np.ndarray, ArraySpec("PointStack", ((None, None), (None, None, None)))]
VecStack = Annotated[np.ndarray, ArraySpec("VecStack", ((None, None),))]
MatStack = Annotated[np.ndarray, ArraySpec("MatStack", ((None, None, None),), square=True)]
Int64Vec = Annotated[np.ndarray, ArraySpec("Int64Vec", ((None,),), integer=True)]
#: Any finite float64 array.
AnyArray = Annotated[np.ndarray, ArraySpec("Array")]

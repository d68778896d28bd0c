"""Primitives of the little-endian plain-CDR codecs of ``robot_link`` (``hg_codec``:
LowCmd_/LowState_; ``bms_codec``: BmsState_): the encapsulation header, the codec's
error family, structured wire dtypes, range-checked wire arrays, the payload's body,
validation-free construction for decoders, and counting (non-raising) decoding.

CDR (XCDR1) rules the layouts follow: every primitive is aligned to its own size
*relative to the start of the body* (the byte after the 4-byte header); a struct adds no
padding of its own; an array of structs is the structs back to back.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, TypeVar

import numpy as np

_T = TypeVar("_T")
_M = TypeVar("_M")

#: Encapsulation header of a little-endian plain-CDR sample: representation id 0x0001
#: (CDR_LE) and two option bytes.
ENCAPSULATION_HEADER_CDR_LE = b"\x00\x01\x00\x00"
HEADER_SIZE_BYTES = 4


class CodecError(Exception):
    """Base class of every error this codec raises on bad input."""


class MalformedPayload(CodecError):
    """A payload that cannot be a serialized message of the expected type.

    Attributes:
        reason: what is wrong (short text).
        length: length of the payload in bytes (-1 when it is not bytes-like).
    """

    def __init__(self, reason: str, length: int) -> None:
        self.reason, self.length = reason, length
        super().__init__(f"malformed payload ({length} bytes): {reason}")


class CrcMismatch(CodecError):
    """The ``crc`` field of a LowCmd_ does not match the CRC of its C struct.

    Attributes:
        expected: CRC-32/MPEG-2 computed over the message's C struct.
        got: the value carried in the message's ``crc`` field.
    """

    def __init__(self, expected: int, got: int) -> None:
        self.expected, self.got = expected, got
        super().__init__(f"LowCmd_ CRC mismatch: computed 0x{expected:08X}, message carries 0x{got:08X}")


class FieldShapeError(CodecError, ValueError):
    """A message field has the wrong shape or a value outside its wire type's range.

    Attributes:
        field: name of the field.
        expected: expected shape (or range description).
        got: the shape (or offending value) received.
    """

    def __init__(self, field: str, expected: object, got: object) -> None:
        self.field, self.expected, self.got = field, expected, got
        super().__init__(f"field {field!r}: expected {expected}, got {got}")



def struct_dtype(fields: list[tuple[str, object, int]], itemsize: int) -> np.dtype:
    """Structured dtype from (name, format, byte offset) triples and a total size."""
    names, formats, offsets = zip(*fields)
    return np.dtype(
        {"names": list(names), "formats": list(formats), "offsets": list(offsets), "itemsize": itemsize}
    )


def wire_array(name: str, value: object, dtype: str, shape: tuple[int, ...]) -> np.ndarray:
    """``value`` as a C-contiguous array of the wire ``dtype`` and ``shape``.

    Integer values outside the wire type's range are rejected rather than wrapped.

    Raises:
        FieldShapeError: wrong shape or out-of-range integer.
    """
    arr = np.asarray(value)
    if arr.shape != shape:
        raise FieldShapeError(name, shape, arr.shape)
    target = np.dtype(dtype)
    if target.kind in "ui" and arr.size:
        if arr.dtype.kind not in "uib":
            raise FieldShapeError(name, f"integers ({target})", arr.dtype)
        info = np.iinfo(target)
        lo, hi = int(arr.min()), int(arr.max())
        if lo < info.min or hi > info.max:
            raise FieldShapeError(name, f"values in [{info.min}, {info.max}]", (lo, hi))
    return np.asarray(arr, dtype=target, order="C")


def wire_scalar(name: str, value: object, dtype: str) -> int:
    return int(wire_array(name, value, dtype, ()))




def trusted(cls: type[_M], **values: object) -> _M:
    """Instance of dataclass ``cls`` built without ``__post_init__`` validation.

    Only for decoders: the values come from the wire layout, so shapes, dtypes and
    ranges hold by construction; arrays must already be owned copies.
    """
    obj = object.__new__(cls)
    for name, value in values.items():
        object.__setattr__(obj, name, value)
    return obj


def cdr_body(payload: object, body_size: int, what: str) -> np.ndarray:
    """Validated uint8 view of the CDR body of ``payload``.

    Raises:
        MalformedPayload: not bytes-like, too short for a header, wrong representation
            identifier, or a length other than header + ``body_size``.
    """
    try:
        raw = np.frombuffer(payload, dtype=np.uint8)  # type: ignore[call-overload]
    except (TypeError, ValueError, BufferError):
        raise MalformedPayload(f"{what}: not a bytes-like object ({type(payload).__name__})", -1) from None
    n = raw.shape[0]
    if n < HEADER_SIZE_BYTES:
        raise MalformedPayload(f"{what}: shorter than the {HEADER_SIZE_BYTES}-byte encapsulation header", n)
    # Representation identifier 00 01 = CDR_LE; the two option bytes are ignored on
    # reception (DDS-XTypes 7.6.3.1.2), written as 00 00.
    if raw[0] != 0x00 or raw[1] != 0x01:
        raise MalformedPayload(
            f"{what}: encapsulation header {bytes(raw[:4]).hex(' ')} is not CDR little-endian (00 01 ..)", n
        )
    if n != HEADER_SIZE_BYTES + body_size:
        raise MalformedPayload(f"{what}: expected {HEADER_SIZE_BYTES + body_size} bytes", n)
    return raw[HEADER_SIZE_BYTES:]


# --------------------------------------------------------------------------------------
# Counting (non-raising) decoding
# --------------------------------------------------------------------------------------


@dataclass
class CodecStats:
    """Counters of one receive path (not synchronised: one decoding thread per instance).

    Attributes:
        received: payloads offered to a ``safe_decode_*`` helper.
        malformed: of those, rejected as :class:`MalformedPayload`.
        crc_errors: of those, rejected as :class:`CrcMismatch`.
        last_error: the most recent rejection, or None.
    """

    received: int = 0
    malformed: int = 0
    crc_errors: int = 0
    last_error: CodecError | None = None

    @property
    def ok(self) -> int:
        """Payloads decoded successfully."""
        return self.received - self.malformed - self.crc_errors

    def as_dict(self) -> dict[str, int]:
        return {"received": self.received, "malformed": self.malformed, "crc_errors": self.crc_errors}


def safe_decode(decode: Callable[[bytes], _T], payload: bytes, stats: CodecStats) -> _T | None:
    """``decode(payload)``, or None with the failure counted in ``stats``."""
    stats.received += 1
    try:
        return decode(payload)
    except MalformedPayload as exc:
        stats.malformed += 1
        stats.last_error = exc
    except CrcMismatch as exc:
        stats.crc_errors += 1
        stats.last_error = exc
    return None

"""The wire format of ``recat-rl serve``: msgpack messages, numpy arrays as binary.

Every message is one binary, uncompressed websocket frame holding one msgpack map with a
``"type"`` field. A numpy array travels as the msgpack extension type :data:`ARRAY_EXT` whose
payload is itself msgpack: ``[dtype, shape, data]`` (``dtype`` a numpy dtype string such as
``"|u1"`` or ``"<f4"``, ``shape`` a list of ints, ``data`` the C-ordered bytes). Only the
dtypes of :data:`DTYPES` travel; a payload whose byte count does not match ``dtype`` and
``shape`` is a :class:`ProtocolError`.

Messages (client -> server):

* ``{"type": "reset", "instruction": str | None, "seed": int}``: start a new episode (zero
  memory, empty action queue, step 0; the session's noise generator seeded with ``seed``);
* ``{"type": "step", "observation": {"image": {camera: uint8 [3, H, W]}, "state": float32
  [d_p]}, "instruction": str (optional, replaces the episode's), "chunk": bool}``: one control
  step;
* ``{"type": "close"}``: end the session (the server closes the connection).

Replies (server -> client): ``{"type": "hello", "session": str, "spec": {...}}`` once per
connection (the policy's cameras, image size, state and action dimensions, chunk length);
``{"type": "reset", "episode": int}``; ``{"type": "action", "action": float32 [d_a],
"step": int, "replanned": bool, "batch": int (sessions in its forward), "forward_ms": float (that
forward's wall time), "chunk": float32 [K, d_a] (when asked)}``; ``{"type": "error",
"code": str, "message": str}``.

Examples:
    >>> import numpy as np
    >>> wire = encode({"type": "step", "observation": {"state": np.arange(3, dtype=np.float32)}})
    >>> msg = decode(wire)
    >>> msg["observation"]["state"], msg["observation"]["state"].dtype
    (array([0., 1., 2.], dtype=float32), dtype('float32'))
    >>> decode(encode([1, 2]))
    Traceback (most recent call last):
    ...
    recat_rl.serving.protocol.ProtocolError: expected a msgpack map with a str 'type' field
"""

from __future__ import annotations

import math
from typing import Any

import msgpack
import numpy as np

ARRAY_EXT = 1
"""msgpack extension type code of a numpy array"""
DTYPES = frozenset(
    np.dtype(t).str for t in ("bool", "uint8", "int32", "int64", "float16", "float32", "float64")
)
"""the dtypes an array may have on the wire (little-endian)"""
MESSAGE_TYPES = ("reset", "step", "close")
MAX_MESSAGE_BYTES = 16 * 2**20
"""the largest frame either side accepts"""
COMPRESSION = None
"""websocket compression on both sides: none. A step carries about 25 kB of camera frames,
which barely compress: deflating them on every message takes longer than sending them as they
are over a robot's network"""
TOKEN_ENV = "RECAT_RL_SERVE_TOKEN"
"""environment variable read for the token when none is given (server and client)"""


class ProtocolError(ValueError):
    """A message that cannot be decoded or does not follow the protocol; names what is wrong."""


def _pack_array(obj: Any) -> msgpack.ExtType:
    if not isinstance(obj, np.ndarray):
        raise TypeError(f"cannot encode {type(obj).__name__}; expected msgpack types or ndarray")
    array = np.ascontiguousarray(obj)
    if array.dtype.str not in DTYPES:
        raise TypeError(f"array dtype {array.dtype}: expected one of {sorted(DTYPES)}")
    payload = msgpack.packb([array.dtype.str, list(array.shape), array.tobytes()])
    return msgpack.ExtType(ARRAY_EXT, payload)


def _unpack_array(code: int, payload: bytes) -> np.ndarray:
    if code != ARRAY_EXT:
        raise ProtocolError(f"unknown msgpack extension type {code}; expected {ARRAY_EXT} (array)")
    try:
        dtype, shape, data = msgpack.unpackb(payload)
    except (ValueError, TypeError, msgpack.UnpackException) as err:
        raise ProtocolError(
            f"array: expected [dtype, shape, bytes], got a bad payload ({err})"
        ) from None
    if dtype not in DTYPES:
        raise ProtocolError(f"array dtype {dtype!r}: expected one of {sorted(DTYPES)}")
    if not isinstance(shape, list) or not all(isinstance(d, int) and d >= 0 for d in shape):
        raise ProtocolError(f"array shape {shape!r}: expected a list of non-negative ints")
    if not isinstance(data, bytes) or len(data) != math.prod(shape) * np.dtype(dtype).itemsize:
        size = len(data) if isinstance(data, bytes) else type(data).__name__
        raise ProtocolError(f"array of dtype {dtype} and shape {shape}: got {size} bytes of data")
    return np.frombuffer(data, dtype=dtype).reshape(shape)


def encode(message: dict) -> bytes:
    """One message as msgpack bytes (arrays as :data:`ARRAY_EXT`)."""
    return msgpack.packb(message, default=_pack_array)


def decode(data: bytes | str) -> dict:
    """The message of one frame; :class:`ProtocolError` if it is not a msgpack map with a
    ``"type"`` field. Arrays come back read-only (views of the frame)."""
    if not isinstance(data, bytes):
        raise ProtocolError("text frame: expected a binary frame holding a msgpack map")
    try:
        message = msgpack.unpackb(data, ext_hook=_unpack_array)
    except ProtocolError:
        raise
    except (ValueError, TypeError, msgpack.UnpackException) as err:
        raise ProtocolError(f"not a msgpack message ({err})") from None
    if not isinstance(message, dict) or not isinstance(message.get("type"), str):
        raise ProtocolError("expected a msgpack map with a str 'type' field")
    return message


def error(code: str, message: str) -> dict:
    """An error reply (``code``: a short machine-readable reason)."""
    return {"type": "error", "code": code, "message": message}

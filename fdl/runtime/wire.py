"""Messages between the runtime's processes: a JSON header and raw numpy buffers, never pickle.

    frames = encode("query", {"t": 0.2, "instruction": "..."}, {"tcp_pos": (A, 3) float64, ...})
    socket.send_multipart(frames)
    message = decode(socket.recv_multipart())   # Message(kind, fields, arrays)

A message is one zmq multipart message: frame 0 is a UTF-8 JSON object {"format", "kind", "fields",
"arrays"}, where `fields` holds JSON values and `arrays` lists {"name", "dtype", "shape"} of the
frames that follow, one C-contiguous buffer each. Decoding accepts only the dtypes of DTYPES and
checks every buffer's size against its shape, so a peer (the teacher server may sit across the
network) can send nothing but numbers and text; anything else is a WireError naming the problem.
Decoded arrays are writable copies (the messages are small: a frame of two 64 px cameras is 24 kB).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field

import numpy as np
import torch

from fdl.deploy.reference import Reference
from fdl.models.prefix import Prefix

FORMAT = "fdl-wire-1"
DTYPES = ("float64", "float32", "int64", "uint8", "bool")


class WireError(ValueError):
    """A message that is not one of ours (wrong format, dtype, shape or size)."""


@dataclass(frozen=True)
class Message:
    kind: str
    fields: dict = field(default_factory=dict)
    arrays: dict[str, np.ndarray] = field(default_factory=dict)


def encode(
    kind: str, fields: dict | None = None, arrays: dict[str, np.ndarray] | None = None
) -> list[bytes]:
    """The frames of one message (see the module doc)."""
    arrays = {
        name: np.require(a, requirements="C") for name, a in (arrays or {}).items()
    }  # 0-d arrays stay 0-d
    for name, a in arrays.items():
        if a.dtype.name not in DTYPES:
            raise WireError(f"array {name!r} has dtype {a.dtype.name}; the wire carries {DTYPES}")
    header = {
        "format": FORMAT,
        "kind": kind,
        "fields": fields or {},
        "arrays": [
            {"name": n, "dtype": a.dtype.name, "shape": list(a.shape)} for n, a in arrays.items()
        ],
    }
    return [json.dumps(header, allow_nan=True).encode()] + [a.tobytes() for a in arrays.values()]


def decode(frames: list) -> Message:
    """The message of received frames (bytes or zmq.Frame); a WireError for anything malformed."""
    if not frames:
        raise WireError("an empty message")
    try:
        header = json.loads(bytes(frames[0]).decode())
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise WireError(f"the message header is not JSON ({err})") from None
    if not isinstance(header, dict) or header.get("format") != FORMAT:
        found = header.get("format") if isinstance(header, dict) else None
        raise WireError(f"not an {FORMAT} message (header format {found!r})")
    kind, fields, specs = header.get("kind"), header.get("fields"), header.get("arrays")
    if not isinstance(kind, str) or not isinstance(fields, dict) or not isinstance(specs, list):
        raise WireError(
            "the message header needs a kind (string), fields (object) and arrays (list)"
        )
    if len(specs) != len(frames) - 1:
        raise WireError(
            f"the header lists {len(specs)} arrays, the message carries {len(frames) - 1} buffers"
        )
    arrays = {}
    for spec, frame in zip(specs, frames[1:], strict=True):
        name, dtype, shape = (
            spec.get(k) if isinstance(spec, dict) else None for k in ("name", "dtype", "shape")
        )
        if not isinstance(name, str) or dtype not in DTYPES:
            raise WireError(f"array {name!r}: dtype {dtype!r} is not one of {DTYPES}")
        if not (
            isinstance(shape, list)
            and all(isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in shape)
        ):
            raise WireError(f"array {name!r}: shape {shape!r} is not a list of sizes")
        buffer = memoryview(frame.buffer if hasattr(frame, "buffer") else frame)
        expected = math.prod(shape) * np.dtype(dtype).itemsize
        if buffer.nbytes != expected:
            raise WireError(
                f"array {name!r}: {buffer.nbytes} bytes for {dtype} {tuple(shape)} ({expected} "
                "expected)"
            )
        arrays[name] = np.frombuffer(buffer, dtype=dtype).reshape(shape).copy()
    return Message(kind, fields, arrays)


def reference_arrays(reference: Reference) -> dict[str, np.ndarray]:
    """A Reference's tensors as arrays: chunk (H, 10A), state_pos (A, 3), state_rot (A, 3, 3)
    float64 and, when it has one, its context tokens (1, N, d_E) float32 and mask (1, N) bool."""
    out = {
        "chunk": reference.chunk,
        "state_pos": reference.state_pos,
        "state_rot": reference.state_rot,
    }
    if reference.context is not None:
        out |= {"context_tokens": reference.context.tokens, "context_mask": reference.context.mask}
    return {k: v.detach().cpu().numpy() for k, v in out.items()}


def reference_from(message: Message) -> Reference:
    """The Reference of a `reference` message (field query_time; the arrays of reference_arrays)."""
    a = message.arrays
    missing = [k for k in ("chunk", "state_pos", "state_rot") if k not in a]
    if missing or "query_time" not in message.fields:
        raise WireError(
            f"a reference message needs query_time and the arrays chunk, state_pos, state_rot; "
            f"missing {missing + ([] if 'query_time' in message.fields else ['query_time'])}"
        )
    if ("context_tokens" in a) != ("context_mask" in a):
        raise WireError(
            "a reference message carries both context_tokens and context_mask or neither"
        )
    t = {k: torch.from_numpy(v) for k, v in a.items()}
    context = Prefix(t["context_tokens"], t["context_mask"]) if "context_tokens" in t else None
    return Reference(
        t["chunk"], t["state_pos"], t["state_rot"], float(message.fields["query_time"]), context
    )

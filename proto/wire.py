"""The message format: one signed frame per message, no pickle.

Frame layout (all integers little-endian)::

    offset 0   preamble, 20 bytes: magic b"FCDL", flags u8 (bit 0: signed), mac u8 (0:
               HMAC-SHA256, 1: keyed BLAKE3), 2 zero bytes, header_len u32, payload_len u64
    offset 20  msgpack header (header_len bytes), zero padding to a multiple of 8
    offset P   payload (payload_len bytes): the tensors, each starting at an 8-aligned offset
    end - 32   the tag over everything before it (preamble, header, padding, payload), keyed
               with the run's secret: HMAC-SHA256 (mac 0, the default) or keyed BLAKE3 (mac 1,
               key = BLAKE3 derive_key("fedcdl wire mac v1", secret); needs the ``blake3``
               package). The sender picks (``[bus] mac``, given to its :class:`proto.channel.Channel`); a
               receiver verifies whichever of the two the preamble names, so both are
               strong keyed MACs of the same bytes and a run may mix them. BLAKE3 is offered
               because the MAC dominates the exchange cost: per 1.26 MB message, HMAC-SHA256
               0.9 ms on a CPU with SHA-NI and 7-17 ms on one without, keyed BLAKE3
               0.25-0.5 ms (AVX-512), see docs/PERFORMANCE.md.

The header is a msgpack map::

    {"v": SCHEMA_VERSION, "kind": str, "run": str, "round": int, "sender": str,
     "clock_ns": int, "samples": int, "codec": "raw" | "stc", "meta": {str: scalar...},
     "tensors": [[name, dtype, shape, offset, nbytes, enc], ...]}

``enc`` is ``None`` for a raw tensor (``nbytes == prod(shape) * itemsize``, the payload
slice *is* the little-endian array) or ``[k, mu]`` for a sparse ternary tensor
(see :mod:`proto.codecs`). The table tiles the payload exactly: the first offset is 0,
each next offset is the previous end rounded up to 8, the payload ends at the last end
rounded up to 8, and padding bytes are zero.

Decoding is strict and total: for *any* input it either returns a :class:`Message` or
raises :class:`WireError` whose ``reason`` is one of :data:`REJECT_REASONS`. Size limits
are checked before anything is parsed, the tag before the header is parsed (so the
msgpack parser only ever sees authenticated bytes), and decoded raw arrays are read-only
``np.frombuffer`` views over the received buffer, never copies: they live as long as the
buffer does and see any change made to it (a ``bytes`` frame cannot change; see
:class:`FrameEncoder` for the one buffer that is reused). Finiteness is checked with one
pass per stretch of same-dtype float tensors, not one per tensor.

Costs per 1.26 MB frame (docs/PERFORMANCE.md): :func:`encode` / :class:`FrameEncoder` copy
each tensor once and make one MAC pass; :func:`decode` makes one MAC pass and one
finiteness pass and copies nothing.
"""

from __future__ import annotations

import hashlib
import hmac
import math
import re
import struct
from dataclasses import dataclass, field
from typing import Any

import msgpack
import numpy as np

from fedcdl.proto import codecs

SCHEMA_VERSION = 1
MAGIC = b"FCDL"
FLAG_SIGNED = 0x01
_PREAMBLE = struct.Struct("<4sBB2xIQ")
PREAMBLE_BYTES = _PREAMBLE.size  # 20
TAG_BYTES = hashlib.sha256().digest_size  # 32
MACS = ("hmac-sha256", "blake3")  # index = the preamble's mac byte
_BLAKE3_CONTEXT = "fedcdl wire mac v1"
DEFAULT_MAC = "hmac-sha256"  # what a sender signs with unless told ([bus] mac, through its Channel)


def _blake3():
    try:
        import blake3
    except ImportError:
        raise ValueError("mac 'blake3' needs the blake3 package (pip install blake3)") from None
    return blake3.blake3


_DERIVED: dict[bytes, bytes] = {}


def _blake3_key(secret: bytes) -> bytes:
    key = _DERIVED.get(secret)
    if key is None:
        key = _blake3()(bytes(secret), derive_key_context=_BLAKE3_CONTEXT).digest()
        if len(_DERIVED) < 64:
            _DERIVED[secret] = key
    return key


def _tag(mac_id: int, secret: bytes, data: memoryview) -> bytes:
    if mac_id == 0:
        return hmac.digest(secret, data, "sha256")
    return _blake3()(data, key=_blake3_key(secret)).digest()
ALIGN = 8

KINDS = ("weights", "global", "metrics", "ctl")
CODECS = codecs.CODECS

REJECT_REASONS = (
    "malformed", "oversized", "bad_version", "unsigned", "bad_signature", "wrong_run",
    "wrong_kind", "wrong_shape", "non_finite", "stale_round", "future_round", "wrong_sender",
)

# Allow-list: wire name -> little-endian numpy dtype. Order is irrelevant; names are numpy's.
DTYPES: dict[str, np.dtype] = {
    name: np.dtype(name).newbyteorder("<")
    for name in ("float32", "float16", "float64", "int64", "int32", "int8", "uint8", "uint32")
}
FLOAT_DTYPES = frozenset({"float32", "float16", "float64"})
# dtype -> wire name, both byte orders (``dtype.name`` costs microseconds per call)
_NAME_OF: dict[np.dtype, str] = {}
for _name, _dtype in DTYPES.items():
    _NAME_OF[_dtype] = _NAME_OF[_dtype.newbyteorder(">")] = _name

_ID = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")
_TENSOR_NAME = re.compile(r"^[A-Za-z0-9_.:/-]{1,256}$")
_HEADER_KEYS = frozenset({"v", "kind", "run", "round", "sender", "clock_ns", "samples",
                          "codec", "meta", "tensors"})
_U63 = 2**63 - 1


class WireError(ValueError):
    """A frame was rejected; ``reason`` (one of :data:`REJECT_REASONS`) says why."""

    def __init__(self, reason: str, detail: str = "") -> None:
        assert reason in REJECT_REASONS, reason
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason
        self.detail = detail


@dataclass(frozen=True)
class TensorSpec:
    """What a tensor must look like: the wire dtype name and the shape."""

    name: str
    dtype: str
    shape: tuple[int, ...]

    @classmethod
    def of(cls, name: str, array: np.ndarray) -> "TensorSpec":
        return cls(name, np.dtype(array.dtype).name, tuple(int(d) for d in array.shape))


def expected_shapes_of(tensors: dict[str, np.ndarray]) -> dict[str, tuple[str, tuple[int, ...]]]:
    """The ``expected_shapes`` argument of :func:`decode` for a model's state."""
    return {name: (np.dtype(a.dtype).name, tuple(int(d) for d in a.shape)) for name, a in tensors.items()}


@dataclass
class Message:
    """One typed message: header fields plus named tensors (numpy arrays)."""

    kind: str
    run: str
    round: int
    sender: str
    clock_ns: int
    samples: int
    tensors: dict[str, np.ndarray]
    codec: str = "raw"
    meta: dict[str, Any] = field(default_factory=dict)
    nbytes: int = 0  # frame size; set by decode (0 on messages built locally)


@dataclass(frozen=True)
class Limits:
    """Bounds checked while decoding; anything larger is ``oversized`` or ``malformed``."""

    max_message_bytes: int = 256 * 2**20
    max_tensors: int = 4096
    max_header_bytes: int = 2**20
    max_ndim: int = 8
    max_elements: int = 2**31 - 1
    max_meta_items: int = 256
    max_str_bytes: int = 4096


# --------------------------------------------------------------------------- encoding

def _align(n: int) -> int:
    return (n + ALIGN - 1) & ~(ALIGN - 1)


def _check_id(value: str, what: str) -> None:
    if not isinstance(value, str) or not _ID.match(value):
        raise ValueError(f"invalid {what} {value!r}: use 1-64 characters of [A-Za-z0-9_.-]")


def encode(msg: Message, secret: bytes, mac: str | None = None) -> bytes:
    """Serialise and sign ``msg`` into a new immutable frame: one copy of each tensor, one MAC pass.

    The frame is built by a single ``bytes.join`` over the header, the tensors'
    little-endian bytes (views of the arrays: a C-contiguous little-endian array is not
    copied before the join) and the zero padding; the tag is computed over the same pieces
    before the join (a streamed MAC, small pieces coalesced because keyed BLAKE3 costs ~6 us
    per ``update`` call), so it is appended without copying the frame again. The result is
    safe to keep (re-publishing), to share between subscribers and to decode into views.
    For a stream that is published at once and never kept, :class:`FrameEncoder` writes
    into one reused buffer instead (no 1.26 MB allocation per message; same bytes).

    ``msg.tensors`` must not change while this runs (the tag covers what was read for it).
    With ``codec="stc"`` every float tensor must be sparse ternary (values in {0, -mu,
    +mu}, as produced by :class:`proto.codecs.StcEncoder`) and is sent as positions + signs +
    mu; other dtypes go raw. An empty ``secret`` produces an unsigned frame, which every
    decoder rejects (for tests of that path only). ``mac``: ``"hmac-sha256"`` or
    ``"blake3"`` (default: :data:`DEFAULT_MAC`).
    """
    mac_id = MACS.index(mac or DEFAULT_MAC)
    signed = bool(secret)
    head, payload, _ = _layout(msg, mac_id, signed)
    pieces = [head, *(piece for _, piece in payload)]
    if signed:
        pieces.append(_tag_of_pieces(mac_id, secret, pieces))
    return b"".join(pieces)


class FrameEncoder:
    """Encodes the messages of one stream into one reused buffer: no allocation per message.

    :meth:`encode` returns the buffer itself, a ``bytearray`` of exactly the frame's size
    whose bytes equal :func:`encode`'s result. It is valid only until the next
    :meth:`encode` on this encoder, which overwrites it: hand it at once to a bus whose
    ``publish`` copies the payload before returning (:class:`proto.zenoh_bus.ZenohBus`
    does; the copy into Zenoh happens in any case) and never keep it, nor decode it and
    keep the result. Why: on this project's VMs a fresh 1.26 MB buffer costs up to
    1.8-5 ms of page faults (measured, docs/PERFORMANCE.md), more than the whole raw
    Zenoh round trip. Not thread-safe: one encoder per publishing thread.
    """

    def __init__(self, secret: bytes, mac: str | None = None) -> None:
        if mac is not None and mac not in MACS:
            raise ValueError(f"unknown mac {mac!r}; expected one of {MACS}")
        if mac == "blake3":
            _blake3()
        self.secret = secret
        self.mac = mac  # None: DEFAULT_MAC
        self._buffer = bytearray()

    def encode(self, msg: Message) -> bytearray:
        mac_id = MACS.index(self.mac or DEFAULT_MAC)
        signed = bool(self.secret)
        head, payload, total = _layout(msg, mac_id, signed)
        if len(self._buffer) != total:
            self._buffer = bytearray(total)
        with memoryview(self._buffer) as view:
            view[:len(head)] = head
            for start, piece in payload:  # every byte after the header, padding included
                view[start:start + len(piece)] = piece
            if signed:
                end = total - TAG_BYTES
                view[end:] = _tag(mac_id, self.secret, view[:end])  # one pass over the frame
        return self._buffer


_U4 = np.dtype("<u4")
_U1 = np.dtype(np.uint8)
_ZERO_PADS = tuple(bytes(n) for n in range(ALIGN))
_COALESCE_BYTES = 16384  # MAC pieces smaller than this are joined first (one update, not many)


def _layout(msg: Message, mac_id: int, signed: bool) -> tuple[bytes, list[tuple[int, Any]], int]:
    """Validate ``msg`` and lay its frame out: (preamble + header + padding, [(frame offset,
    byte buffer)] covering the payload with its zero padding, total frame size)."""
    if msg.kind not in KINDS:
        raise ValueError(f"unknown message kind {msg.kind!r}; expected one of {KINDS}")
    if msg.codec not in CODECS:
        raise ValueError(f"unknown codec {msg.codec!r}; expected one of {CODECS}")
    _check_id(msg.run, "run id")
    _check_id(msg.sender, "sender")
    table: list[list[Any]] = []
    payload: list[tuple[int, Any]] = []  # (payload offset, uint8 array or bytes)
    offset = 0
    for name, array in msg.tensors.items():
        if not isinstance(name, str) or not _TENSOR_NAME.match(name):
            raise ValueError(f"invalid tensor name {name!r}")
        if type(array) is not np.ndarray:
            array = np.asarray(array)
        dtype_name = _NAME_OF.get(array.dtype)
        if dtype_name is None:
            raise ValueError(f"tensor {name!r}: dtype {array.dtype} not in {sorted(DTYPES)}")
        shape = list(array.shape)  # Python ints already
        if msg.codec == "stc" and dtype_name in FLOAT_DTYPES:
            k, mu, indices, signs = codecs.pack_ternary(array)
            nbytes = codecs.stc_segment_bytes(k)
            table.append([name, dtype_name, shape, offset, nbytes, [k, mu]])
            payload += [(offset, _bytes_of(indices, _U4)), (offset + 4 * k, _bytes_of(signs, _U1))]
        else:
            nbytes = array.nbytes
            table.append([name, dtype_name, shape, offset, nbytes, None])
            if nbytes:
                payload.append((offset, _bytes_of(array, DTYPES[dtype_name])))
        if nbytes & (ALIGN - 1):
            payload.append((offset + nbytes, _ZERO_PADS[-nbytes & (ALIGN - 1)]))
        offset = (offset + nbytes + ALIGN - 1) & -ALIGN
    header = msgpack.packb({
        "v": SCHEMA_VERSION, "kind": msg.kind, "run": msg.run, "round": int(msg.round),
        "sender": msg.sender, "clock_ns": int(msg.clock_ns), "samples": int(msg.samples),
        "codec": msg.codec, "meta": dict(msg.meta), "tensors": table,
    }, use_bin_type=True)
    head = _PREAMBLE.pack(MAGIC, FLAG_SIGNED if signed else 0, mac_id if signed else 0, len(header), offset) \
        + header + _ZERO_PADS[-(PREAMBLE_BYTES + len(header)) & (ALIGN - 1)]
    payload_start = len(head)
    return head, [(payload_start + at, piece) for at, piece in payload], \
        payload_start + offset + (TAG_BYTES if signed else 0)


def _bytes_of(array: np.ndarray, wire_dtype: np.dtype) -> memoryview | np.ndarray:
    """The array's bytes as a flat byte buffer: a view when the array is C-contiguous in the
    wire dtype (little-endian), else a converted copy."""
    if array.flags.c_contiguous and array.dtype == wire_dtype:
        return memoryview(array).cast("B")  # one call; numpy's reshape + view cost 3x more
    return np.ascontiguousarray(array, dtype=wire_dtype).reshape(-1).view(np.uint8)


def _tag_of_pieces(mac_id: int, secret: bytes, pieces: list[Any]) -> bytes:
    """The frame's tag over the concatenation of ``pieces``, without concatenating them."""
    if mac_id == 0:
        mac = hmac.new(secret, digestmod="sha256")
    else:
        mac = _blake3()(key=_blake3_key(secret))
    small: list[Any] = []
    for piece in pieces:
        if len(piece) < _COALESCE_BYTES:
            small.append(piece)
            continue
        if small:
            mac.update(b"".join(small))
            small = []
        mac.update(piece)
    if small:
        mac.update(b"".join(small))
    return mac.digest()


# --------------------------------------------------------------------------- decoding

def _as_view(data: Any) -> memoryview:
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise WireError("malformed", f"payload of type {type(data).__name__}")
    view = memoryview(data)
    if view.ndim != 1 or not view.c_contiguous:
        raise WireError("malformed", "payload is not a contiguous byte buffer")
    if view.format != "B":
        view = view.cast("B")
    # Decoded arrays are views over this buffer: read-only even over a bytearray, so that no
    # receiver can change what another one (or the sender's kept frame) sees.
    return view.toreadonly()


def _frame(view: memoryview, limits: Limits) -> tuple[int, int, int, int, int]:
    """Check the preamble and lengths; return (flags, mac id, header_len, payload_start, payload_len)."""
    size = view.nbytes
    if size > limits.max_message_bytes:
        raise WireError("oversized", f"{size} bytes > {limits.max_message_bytes}")
    if size < PREAMBLE_BYTES:
        raise WireError("malformed", "shorter than the preamble")
    magic, flags, mac_id, header_len, payload_len = _PREAMBLE.unpack_from(view, 0)
    if magic != MAGIC:
        raise WireError("malformed", "bad magic")
    if header_len > limits.max_header_bytes:
        raise WireError("oversized", f"header of {header_len} bytes")
    if flags & ~FLAG_SIGNED:
        raise WireError("malformed", f"unknown flags {flags:#x}")
    if mac_id >= len(MACS) or (mac_id and not flags & FLAG_SIGNED):
        raise WireError("malformed", f"unknown mac {mac_id}")
    payload_start = _align(PREAMBLE_BYTES + header_len)
    tag_len = TAG_BYTES if flags & FLAG_SIGNED else 0
    if payload_start + payload_len + tag_len != size:
        raise WireError("malformed", "lengths do not add up to the frame size")
    if any(view[PREAMBLE_BYTES + header_len:payload_start]):
        raise WireError("malformed", "non-zero header padding")
    return flags, mac_id, header_len, payload_start, payload_len


def _unpack_header(view: memoryview, header_len: int, limits: Limits) -> Any:
    try:
        return msgpack.unpackb(
            view[PREAMBLE_BYTES:PREAMBLE_BYTES + header_len], raw=False, strict_map_key=True,
            use_list=True, max_str_len=limits.max_str_bytes, max_bin_len=limits.max_str_bytes,
            max_array_len=max(limits.max_tensors, limits.max_ndim, 6),
            max_map_len=max(limits.max_meta_items, len(_HEADER_KEYS)), max_ext_len=0)
    except Exception as exc:  # msgpack raises ValueError, TypeError, its own errors ...
        raise WireError("malformed", f"header: {type(exc).__name__}") from None


def _is_int(x: Any, lo: int = 0, hi: int = _U63) -> bool:
    return type(x) is int and lo <= x <= hi


def _check_meta(meta: Any, limits: Limits) -> None:
    if not isinstance(meta, dict) or len(meta) > limits.max_meta_items:
        raise WireError("malformed", "meta must be a small map")
    for key, value in meta.items():
        if not isinstance(key, str):
            raise WireError("malformed", "meta keys must be strings")
        if not (value is None or type(value) in (bool, int, float, str, bytes)):
            if not (isinstance(value, list) and len(value) <= limits.max_meta_items
                    and all(v is None or type(v) in (bool, int, float, str) for v in value)):
                raise WireError("malformed", f"meta value of {key!r} is not a scalar or flat list")


def peek_header(data: bytes | bytearray | memoryview, limits: Limits = Limits()) -> dict[str, Any]:
    """Read the header without verifying the tag: for routing and buffering decisions only.

    Raises :class:`WireError` for anything that is not a well-formed frame; never trust
    the result for anything but deciding whether to spend a full :func:`decode` on it.
    """
    try:
        view = _as_view(data)
        _, _, header_len, _, _ = _frame(view, limits)
        header = _unpack_header(view, header_len, limits)
        if not isinstance(header, dict):
            raise WireError("malformed", "header is not a map")
        return header
    except WireError:
        raise
    except Exception as exc:
        raise WireError("malformed", f"{type(exc).__name__}") from None


def decode(data: bytes | bytearray | memoryview, secret: bytes, *, limits: Limits = Limits(),
           expected_run: str | None = None,
           expected_shapes: dict[str, tuple[str, tuple[int, ...]]] | None = None,
           allow_non_finite: bool = False) -> Message:
    """Verify and parse one frame; raise :class:`WireError` (and nothing else) on any defect.

    ``expected_shapes`` (name -> (dtype name, shape)) must match the tensor table exactly
    (same names, dtypes and shapes) or the frame is ``wrong_shape``. Raw tensors come back
    as read-only views over ``data`` (no copy), so they are only as stable as ``data``:
    decode ``bytes`` (what the buses deliver), or copy what must outlive a reused buffer.
    """
    try:
        return _decode(data, secret, limits, expected_run, expected_shapes, allow_non_finite)
    except WireError:
        raise
    except Exception as exc:  # the totality guarantee: nothing but WireError escapes
        raise WireError("malformed", f"{type(exc).__name__}: {exc}") from None


def _decode(data: Any, secret: bytes, limits: Limits, expected_run: str | None,
            expected_shapes: dict[str, tuple[str, tuple[int, ...]]] | None,
            allow_non_finite: bool) -> Message:
    view = _as_view(data)
    flags, mac_id, header_len, payload_start, payload_len = _frame(view, limits)
    if not flags & FLAG_SIGNED:
        raise WireError("unsigned")
    end = view.nbytes - TAG_BYTES
    try:
        tag = _tag(mac_id, secret, view[:end])
    except ValueError:  # a BLAKE3 frame on a machine without the blake3 package
        raise WireError("bad_signature", "mac blake3 not available") from None
    if not hmac.compare_digest(tag, view[end:]):
        raise WireError("bad_signature")
    header = _unpack_header(view, header_len, limits)
    if not isinstance(header, dict):
        raise WireError("malformed", "header is not a map")
    version = header.get("v")
    if not _is_int(version, 0, 2**32):
        raise WireError("malformed", "schema version missing")
    if version != SCHEMA_VERSION:
        raise WireError("bad_version", f"schema {version}, expected {SCHEMA_VERSION}")
    if set(header) != _HEADER_KEYS:
        raise WireError("malformed", f"header keys {sorted(map(str, header))}")
    kind, run, sender, codec = header["kind"], header["run"], header["sender"], header["codec"]
    if not isinstance(run, str) or not _ID.match(run):
        raise WireError("malformed", "run id")
    if expected_run is not None and run != expected_run:
        raise WireError("wrong_run", f"run {run!r}")
    if kind not in KINDS:
        raise WireError("wrong_kind", f"kind {kind!r}")
    if not isinstance(sender, str) or not _ID.match(sender):
        raise WireError("malformed", "sender")
    if codec not in CODECS:
        raise WireError("malformed", f"codec {codec!r}")
    round_, clock_ns, samples = header["round"], header["clock_ns"], header["samples"]
    if not (_is_int(round_) and _is_int(clock_ns, -_U63 - 1) and _is_int(samples)):
        raise WireError("malformed", "round, clock_ns and samples must be integers")
    _check_meta(header["meta"], limits)
    table = header["tensors"]
    if not isinstance(table, list) or len(table) > limits.max_tensors:
        raise WireError("malformed", "tensor table")
    tensors, float_runs = _tensors(view, payload_start, payload_len, table, codec, limits)
    if expected_shapes is not None:
        if tensors.keys() != expected_shapes.keys():
            raise WireError("wrong_shape", "tensor names differ from the expected ones")
        for entry in table:
            name, dtype_name, shape = entry[0], entry[1], entry[2]
            want_dtype, want_shape = expected_shapes[name]
            if dtype_name != want_dtype or tuple(shape) != tuple(want_shape):
                raise WireError("wrong_shape", f"{name}: {dtype_name}{tuple(shape)}")
    if not allow_non_finite:
        _check_finite(view, float_runs, tensors)
    return Message(kind=kind, run=run, round=round_, sender=sender, clock_ns=clock_ns,
                   samples=samples, tensors=tensors, codec=codec, meta=header["meta"],
                   nbytes=view.nbytes)


# A stretch of the payload holding only raw tensors of one float dtype and their (zero)
# padding: [dtype, start byte in the frame, end byte, names]. Zero bytes are +0.0 in every
# float format, so one finiteness pass over the stretch checks all its tensors at once.
# start = -1: one decoded sparse tensor (a dense array of its own), checked by itself.
_FloatRun = list[Any]  # [np.dtype, int, int, list[str]]


def _check_finite(view: memoryview, float_runs: list[_FloatRun], tensors: dict[str, np.ndarray]) -> None:
    for dtype, start, end, names in float_runs:
        values = tensors[names[0]] if start < 0 else \
            np.frombuffer(view, dtype=dtype, count=(end - start) // dtype.itemsize, offset=start)
        if not np.isfinite(values).all():
            bad = next((n for n in names if not np.isfinite(tensors[n]).all()), names[0])
            raise WireError("non_finite", bad)


def _tensors(view: memoryview, payload_start: int, payload_len: int, table: list[Any],
             codec: str, limits: Limits) -> tuple[dict[str, np.ndarray], list[_FloatRun]]:
    """The tensors as views (raw) or dense arrays (sparse), and the float stretches to check."""
    tensors: dict[str, np.ndarray] = {}
    float_runs: list[_FloatRun] = []
    run: _FloatRun | None = None
    max_ndim, max_elements = limits.max_ndim, limits.max_elements
    expected_offset = 0
    for entry in table:
        if type(entry) is not list or len(entry) != 6:
            raise WireError("malformed", "tensor entry")
        name, dtype_name, shape, offset, nbytes, enc = entry
        if type(name) is not str or name in tensors or not _TENSOR_NAME.match(name):
            raise WireError("malformed", f"tensor name {name!r}")
        dtype = DTYPES.get(dtype_name) if type(dtype_name) is str else None
        if dtype is None:
            raise WireError("malformed", f"dtype {dtype_name!r}")
        if type(shape) is not list or len(shape) > max_ndim:
            raise WireError("malformed", f"shape of {name}")
        count = 1
        for d in shape:
            if type(d) is not int or not 0 <= d <= max_elements:
                raise WireError("malformed", f"shape of {name}")
            count *= d
        if count > max_elements:
            raise WireError("oversized", f"{name} has {count} elements")
        if type(offset) is not int or type(nbytes) is not int or offset != expected_offset \
                or not 0 <= nbytes <= _U63:
            raise WireError("malformed", f"{name}: offsets do not tile the payload")
        start = payload_start + offset
        end = start + nbytes
        if offset + nbytes > payload_len:
            raise WireError("malformed", f"{name} runs past the payload")
        pad_end = (offset + nbytes + ALIGN - 1) & -ALIGN
        if pad_end > payload_len or (pad_end != offset + nbytes and any(view[end:payload_start + pad_end])):
            raise WireError("malformed", f"{name}: bad padding")
        if enc is None:
            if nbytes != count * dtype.itemsize:
                raise WireError("malformed", f"{name}: nbytes {nbytes} != {count} x {dtype.itemsize}")
            tensors[name] = np.ndarray(shape, dtype, view, start)  # a read-only view, one call
            if dtype_name in FLOAT_DTYPES:
                if run is not None and run[0] is dtype and run[2] == start:  # extends the stretch
                    run[2] = payload_start + pad_end
                    run[3].append(name)
                else:
                    run = [dtype, start, payload_start + pad_end, [name]]
                    float_runs.append(run)
        else:
            if codec != "stc" or dtype_name not in FLOAT_DTYPES or type(enc) is not list \
                    or len(enc) != 2:
                raise WireError("malformed", f"{name}: sparse entry in a {codec} message")
            k, mu = enc
            if not _is_int(k, 0, count) or type(mu) not in (int, float) or not math.isfinite(mu) \
                    or nbytes != codecs.stc_segment_bytes(k):
                raise WireError("malformed", f"{name}: sparse entry")
            try:
                tensors[name] = codecs.unpack_ternary(view[start:end], k, mu, dtype, tuple(shape))
            except ValueError as exc:
                raise WireError("malformed", f"{name}: {exc}") from None
            run = None
            float_runs.append([dtype, -1, -1, [name]])
        expected_offset = pad_end
    if expected_offset != payload_len:
        raise WireError("malformed", "the tensor table does not cover the payload")
    return tensors, float_runs

"""The sim-bridge wire format, version 1 (``sim-bridge/PROTOCOL.md`` is the definition).

Pure functions over ``bytes`` and numpy arrays: no iceoryx2, no gymnasium, so every layout is
unit-tested without a transport. The server precomputes its hot-path offsets with the layout
helpers below (:func:`step_reply_layout`), so the offsets live in one place on this side too.

Conventions (PROTOCOL.md, "Messages"): a 24-byte header, then a body; little-endian; the
arrays marked ``pad8`` in PROTOCOL.md start at an offset (from the start of the message) that
is a multiple of 8, with zero bytes inserted before them. Only the places PROTOCOL.md marks
``pad8`` are padded (``obs_shape``, ``act_shape`` and the strings of SPEC are not).
"""

from __future__ import annotations

import json
import struct
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

# --- constants -------------------------------------------------------------------------------

MAGIC = b"ANSB"
MAGIC_U32 = 0x42534E41  # MAGIC read as a little-endian u32
VERSION = 2
HEADER_LEN = 24

OP_SPEC = 1
OP_RESET = 2
OP_STEP = 3
OP_CLOSE = 4
OP_STEP_SOME = 5
REPLY_BIT = 0x80
OP_ERROR = 0xFF

OP_NAMES = {OP_SPEC: "SPEC", OP_RESET: "RESET", OP_STEP: "STEP", OP_CLOSE: "CLOSE", OP_STEP_SOME: "STEP_SOME"}

OBS_F32 = 1
OBS_U8 = 2

ACT_BOX = 1
ACT_DISCRETE = 2

# ERROR reply codes (PROTOCOL.md, "ERROR reply").
ERR_MALFORMED = 1
ERR_VERSION = 2
ERR_UNKNOWN_OP = 3
ERR_BAD_ACTION = 4
ERR_NONFINITE = 5
ERR_DISCRETE_RANGE = 6
ERR_ENV_EXCEPTION = 7
ERR_BAD_RESET = 8
ERR_NOT_RESET = 9

ERROR_NAMES = {
    ERR_MALFORMED: "malformed message",
    ERR_VERSION: "protocol version mismatch",
    ERR_UNKNOWN_OP: "unknown op",
    ERR_BAD_ACTION: "bad action",
    ERR_NONFINITE: "non-finite action",
    ERR_DISCRETE_RANGE: "discrete action out of range",
    ERR_ENV_EXCEPTION: "env raised an exception",
    ERR_BAD_RESET: "bad reset request",
    ERR_NOT_RESET: "step before reset",
}

HEADER = struct.Struct("<4sHHIIII")
assert HEADER.size == HEADER_LEN

_U32 = struct.Struct("<I")
_I32 = struct.Struct("<i")
_I64 = struct.Struct("<q")
_ERR_HEAD = struct.Struct("<II")


def pad8(n: int) -> int:
    """``n`` rounded up to a multiple of 8."""
    return (n + 7) & ~7


def obs_np_dtype(code: int) -> np.dtype:
    """numpy dtype of an observation dtype code."""
    if code == OBS_F32:
        return np.dtype("<f4")
    if code == OBS_U8:
        return np.dtype("u1")
    raise ProtocolError(ERR_MALFORMED, f"unknown observation dtype code {code}")


class ProtocolError(Exception):
    """A message that does not follow PROTOCOL.md; ``code`` is the ERROR reply code to send."""

    def __init__(self, code: int, message: str):
        super().__init__(message)
        self.code = code
        self.message = message


class BridgeError(Exception):
    """An ERROR reply received from the peer."""

    def __init__(self, code: int, message: str):
        super().__init__(f"{ERROR_NAMES.get(code, 'unknown error code')} (code {code}): {message}")
        self.code = code
        self.message = message


# --- header ----------------------------------------------------------------------------------


class Header(NamedTuple):
    version: int
    op: int
    seq: int
    count: int  # type: ignore[assignment]  # the wire name; shadows tuple.count
    body_len: int


def pack_header(op: int, seq: int, count: int, body_len: int, version: int = VERSION) -> bytes:
    return HEADER.pack(MAGIC, version, op, seq, count, body_len, 0)


def pack_header_into(buf, op: int, seq: int, count: int, body_len: int) -> None:
    HEADER.pack_into(buf, 0, MAGIC, VERSION, op, seq, count, body_len, 0)


def peek_seq(msg) -> int:
    """The seq field of a message, or 0 if it is too short to have one."""
    if len(msg) >= 12:
        return _U32.unpack_from(msg, 8)[0]
    return 0


def unpack_header(msg) -> Header:
    """Parses and checks the header: length, magic, version and body_len.

    Raises :class:`ProtocolError` with the ERROR code PROTOCOL.md assigns.
    """
    n = len(msg)
    if n < HEADER_LEN:
        raise ProtocolError(ERR_MALFORMED, f"message of {n} bytes is shorter than the {HEADER_LEN}-byte header")
    magic, version, op, seq, count, body_len, _ = HEADER.unpack_from(msg, 0)
    if magic != MAGIC:
        raise ProtocolError(ERR_MALFORMED, f"bad magic {bytes(magic)!r}, expected b'ANSB'")
    if version != VERSION:
        raise ProtocolError(
            ERR_VERSION,
            f"protocol version mismatch: the message has version {version}, this side speaks version {VERSION}",
        )
    if body_len != n - HEADER_LEN:
        raise ProtocolError(
            ERR_MALFORMED,
            f"body_len {body_len} does not match the {n - HEADER_LEN} bytes after the header",
        )
    return Header(version, op, seq, count, body_len)


# --- a small writer / reader following the pad8 rule -----------------------------------------


class _Writer:
    def __init__(self, op: int, seq: int, count: int):
        self.op, self.seq, self.count = op, seq, count
        self.buf = bytearray(HEADER_LEN)

    def align8(self) -> None:
        self.buf.extend(b"\0" * (pad8(len(self.buf)) - len(self.buf)))

    def raw(self, b) -> None:
        self.buf.extend(b)

    def arr(self, a, dtype) -> None:
        self.buf.extend(np.ascontiguousarray(a, dtype=dtype).tobytes())

    def finish(self) -> bytes:
        pack_header_into(self.buf, self.op, self.seq, self.count, len(self.buf) - HEADER_LEN)
        return bytes(self.buf)


class _Reader:
    def __init__(self, msg):
        self.msg = memoryview(msg).cast("B") if not isinstance(msg, bytes) else msg
        self.pos = HEADER_LEN

    def align8(self) -> None:
        self.pos = pad8(self.pos)

    def take(self, n: int):
        end = self.pos + n
        if end > len(self.msg):
            raise ProtocolError(
                ERR_MALFORMED,
                f"message truncated: needed {n} bytes at offset {self.pos}, message has {len(self.msg)}",
            )
        b = self.msg[self.pos : end]
        self.pos = end
        return b

    def unpack(self, st: struct.Struct):
        return st.unpack(self.take(st.size))

    def arr(self, dtype, n: int) -> np.ndarray:
        dt = np.dtype(dtype)
        return np.frombuffer(bytes(self.take(dt.itemsize * n)), dtype=dt).copy()

    def string(self) -> str:
        (n,) = self.unpack(_U32)
        return bytes(self.take(n)).decode("utf-8")

    def finished(self) -> None:
        if self.pos != len(self.msg):
            raise ProtocolError(ERR_MALFORMED, f"{len(self.msg) - self.pos} unexpected trailing bytes after the body")


# --- SPEC ------------------------------------------------------------------------------------


@dataclass
class Spec:
    """Contents of a SPEC reply."""

    num_envs: int
    max_episode_steps: int  # -1: no time limit
    obs_dtype: int  # OBS_F32 or OBS_U8
    obs_shape: tuple
    obs_low: np.ndarray  # f64[obs_len]
    obs_high: np.ndarray
    act_kind: int  # ACT_BOX or ACT_DISCRETE
    act_shape: tuple = ()  # Box only
    act_low: np.ndarray | None = None  # Box only
    act_high: np.ndarray | None = None
    act_n: int = 0  # Discrete only
    act_start: int = 0
    env_id: str = ""
    info: dict = field(default_factory=dict)

    @property
    def obs_len(self) -> int:
        return int(np.prod(self.obs_shape, dtype=np.int64))

    @property
    def act_len(self) -> int:
        return int(np.prod(self.act_shape, dtype=np.int64))

    @property
    def obs_np_dtype(self) -> np.dtype:
        return obs_np_dtype(self.obs_dtype)


def _json_safe(x: Any) -> Any:
    """Replaces non-finite floats (not valid JSON) by the strings "inf", "-inf", "nan"."""
    if isinstance(x, float) and not np.isfinite(x):
        return "nan" if x != x else ("inf" if x > 0 else "-inf")
    if isinstance(x, dict):
        return {str(k): _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    return x


def encode_spec_reply(seq: int, spec: Spec) -> bytes:
    w = _Writer(OP_SPEC | REPLY_BIT, seq, 0)
    w.raw(struct.pack("<Ii", spec.num_envs, spec.max_episode_steps))
    w.raw(struct.pack("<BBH", spec.obs_dtype, len(spec.obs_shape), 0))
    w.arr(spec.obs_shape, "<u4")
    w.align8()
    obs_len = spec.obs_len
    w.arr(np.broadcast_to(np.asarray(spec.obs_low, dtype=np.float64).reshape(-1), (obs_len,)), "<f8")
    w.arr(np.broadcast_to(np.asarray(spec.obs_high, dtype=np.float64).reshape(-1), (obs_len,)), "<f8")
    if spec.act_kind == ACT_BOX:
        w.raw(struct.pack("<BBH", ACT_BOX, len(spec.act_shape), 0))
        w.arr(spec.act_shape, "<u4")
        w.align8()
        act_len = spec.act_len
        w.arr(np.asarray(spec.act_low, dtype=np.float64).reshape(act_len), "<f8")
        w.arr(np.asarray(spec.act_high, dtype=np.float64).reshape(act_len), "<f8")
    elif spec.act_kind == ACT_DISCRETE:
        w.raw(struct.pack("<BBH", ACT_DISCRETE, 0, 0))
        w.align8()
        w.raw(struct.pack("<qq", spec.act_n, spec.act_start))
    else:
        raise ValueError(f"unknown action kind {spec.act_kind}")
    env_id = spec.env_id.encode("utf-8")
    w.raw(_U32.pack(len(env_id)))
    w.raw(env_id)
    info = json.dumps(_json_safe(spec.info), allow_nan=False).encode("utf-8")
    w.raw(_U32.pack(len(info)))
    w.raw(info)
    return w.finish()


def decode_spec_reply(msg) -> Spec:
    h = expect_reply(msg, OP_SPEC)
    del h
    r = _Reader(msg)
    num_envs, max_steps = r.unpack(struct.Struct("<Ii"))
    obs_dtype, obs_ndim, _ = r.unpack(struct.Struct("<BBH"))
    obs_np_dtype(obs_dtype)  # validates the code
    obs_shape = tuple(int(d) for d in r.arr("<u4", obs_ndim))
    obs_len = int(np.prod(obs_shape, dtype=np.int64))
    r.align8()
    obs_low = r.arr("<f8", obs_len)
    obs_high = r.arr("<f8", obs_len)
    act_kind, act_ndim, _ = r.unpack(struct.Struct("<BBH"))
    act_shape = tuple(int(d) for d in r.arr("<u4", act_ndim))
    r.align8()
    spec = Spec(num_envs, max_steps, obs_dtype, obs_shape, obs_low, obs_high, act_kind, act_shape)
    if act_kind == ACT_BOX:
        act_len = int(np.prod(act_shape, dtype=np.int64))
        spec.act_low = r.arr("<f8", act_len)
        spec.act_high = r.arr("<f8", act_len)
    elif act_kind == ACT_DISCRETE:
        spec.act_n, spec.act_start = r.unpack(struct.Struct("<qq"))
    else:
        raise ProtocolError(ERR_MALFORMED, f"unknown action kind code {act_kind}")
    spec.env_id = r.string()
    spec.info = json.loads(r.string())
    r.finished()
    return spec


# --- requests without a body -----------------------------------------------------------------


def encode_spec_request(seq: int) -> bytes:
    return pack_header(OP_SPEC, seq, 0, 0)


def encode_close_request(seq: int) -> bytes:
    return pack_header(OP_CLOSE, seq, 0, 0)


def encode_close_reply(seq: int) -> bytes:
    return pack_header(OP_CLOSE | REPLY_BIT, seq, 0, 0)


# --- RESET -----------------------------------------------------------------------------------


class ResetLayout(NamedTuple):
    idx_off: int
    has_seed_off: int
    seed_off: int
    total: int  # message length


def reset_request_layout(k: int) -> ResetLayout:
    idx_off = HEADER_LEN
    has_seed_off = pad8(idx_off + 4 * k)
    seed_off = pad8(has_seed_off + k)
    return ResetLayout(idx_off, has_seed_off, seed_off, seed_off + 8 * k)


def encode_reset_request(seq: int, indices: Sequence[int], seeds: Sequence[int | None]) -> bytes:
    """``seeds[i]`` is the seed for ``indices[i]``, or None for a reset without a seed."""
    k = len(indices)
    if len(seeds) != k:
        raise ValueError("indices and seeds must have the same length")
    w = _Writer(OP_RESET, seq, k)
    w.arr(indices, "<u4")
    w.align8()
    w.arr([0 if s is None else 1 for s in seeds], "u1")
    w.align8()
    w.arr([0 if s is None else s for s in seeds], "<u8")
    return w.finish()


def decode_reset_request(msg, num_envs: int):
    """Returns ``(indices, has_seed, seeds)`` (numpy arrays); raises ProtocolError (code 8
    for a bad count, length, index or flag)."""
    h = unpack_header(msg)
    k = h.count
    if k == 0:
        raise ProtocolError(ERR_BAD_RESET, "RESET with count 0: name at least one env")
    if k > num_envs:
        raise ProtocolError(ERR_BAD_RESET, f"RESET with count {k}, but this sidecar serves only {num_envs} envs")
    lay = reset_request_layout(k)
    if len(msg) != lay.total:
        raise ProtocolError(
            ERR_BAD_RESET,
            f"RESET with count {k} needs body_len {lay.total - HEADER_LEN}, got {h.body_len}",
        )
    buf = bytes(msg) if not isinstance(msg, bytes) else msg
    indices = np.frombuffer(buf, dtype="<u4", count=k, offset=lay.idx_off)
    has_seed = np.frombuffer(buf, dtype="u1", count=k, offset=lay.has_seed_off)
    seeds = np.frombuffer(buf, dtype="<u8", count=k, offset=lay.seed_off)
    if (indices >= num_envs).any():
        bad = int(indices[indices >= num_envs][0])
        raise ProtocolError(ERR_BAD_RESET, f"RESET env index {bad} is out of range (this sidecar has {num_envs} envs)")
    if len(np.unique(indices)) != k:
        raise ProtocolError(ERR_BAD_RESET, f"RESET names an env twice: {indices.tolist()}")
    if (has_seed > 1).any():
        raise ProtocolError(ERR_BAD_RESET, f"RESET has_seed must be 0 or 1, got {has_seed.tolist()}")
    return indices.copy(), has_seed.astype(bool), seeds.copy()


def reset_reply_obs_offset(k: int) -> int:
    return pad8(HEADER_LEN + 4 * k)


def encode_reset_reply(seq: int, indices: Sequence[int], obs: np.ndarray, obs_dtype: int) -> bytes:
    k = len(indices)
    w = _Writer(OP_RESET | REPLY_BIT, seq, k)
    w.arr(indices, "<u4")
    w.align8()
    w.arr(obs, obs_np_dtype(obs_dtype))
    return w.finish()


def decode_reset_reply(msg, spec: Spec):
    """Returns ``(indices, obs[k, *obs_shape])``."""
    h = expect_reply(msg, OP_RESET)
    k = h.count
    r = _Reader(msg)
    indices = r.arr("<u4", k)
    r.align8()
    obs = r.arr(spec.obs_np_dtype, k * spec.obs_len).reshape((k,) + tuple(spec.obs_shape))
    r.finished()
    return indices, obs


# --- STEP ------------------------------------------------------------------------------------


def step_request_body_len(spec: Spec, num_envs: int) -> int:
    if spec.act_kind == ACT_BOX:
        return 4 * num_envs * spec.act_len
    return 8 * num_envs


def encode_step_request(seq: int, actions, spec: Spec) -> bytes:
    """``actions``: Box: ``[N, *act_shape]`` (any float dtype, sent as f32); Discrete: ``[N]``."""
    a = np.asarray(actions)
    n = a.shape[0] if a.ndim else 1
    w = _Writer(OP_STEP, seq, n)
    w.arr(a, "<f4" if spec.act_kind == ACT_BOX else "<i8")
    return w.finish()


def step_some_active_offset(step_body_len: int) -> int:
    """Offset (from the start of the message) of a STEP_SOME request's ``active`` mask."""
    return pad8(HEADER_LEN + step_body_len)


def step_some_request_len(step_body_len: int, num_envs: int) -> int:
    """Length of a whole STEP_SOME request for ``num_envs`` envs."""
    return step_some_active_offset(step_body_len) + num_envs


def encode_step_some_request(seq: int, actions, active, spec: Spec) -> bytes:
    """STEP_SOME: ``actions`` as :func:`encode_step_request`'s, ``active`` one bool per env."""
    a = np.asarray(actions)
    n = a.shape[0] if a.ndim else 1
    w = _Writer(OP_STEP_SOME, seq, n)
    w.arr(a, "<f4" if spec.act_kind == ACT_BOX else "<i8")
    w.align8()
    w.arr(np.asarray(active, dtype=bool), "u1")
    return w.finish()


def decode_step_some_mask(msg, step_body_len: int, num_envs: int) -> np.ndarray:
    """The indices of the active envs of a STEP_SOME request whose header was checked;
    raises ProtocolError (code 4) for a bad length, a mask byte other than 0 or 1, or no env
    active."""
    want = step_some_request_len(step_body_len, num_envs)
    if len(msg) != want:
        raise ProtocolError(
            ERR_BAD_ACTION,
            f"STEP_SOME for {num_envs} envs must be {want} bytes (actions, then a pad8 u8 mask), got {len(msg)}",
        )
    off = step_some_active_offset(step_body_len)
    mask = np.frombuffer(msg, dtype="u1", count=num_envs, offset=off)
    if (mask > 1).any():
        raise ProtocolError(ERR_BAD_ACTION, f"STEP_SOME mask byte is neither 0 nor 1: {mask.tolist()}")
    active = np.flatnonzero(mask)
    if active.size == 0:
        raise ProtocolError(ERR_BAD_ACTION, "STEP_SOME with no env active (send no request instead)")
    return active


class StepLayout(NamedTuple):
    """Offsets of a STEP reply for ``n`` envs (from the start of the message)."""

    n: int
    obs_off: int
    rew_off: int
    term_off: int
    trunc_off: int
    nend_off: int
    ended_off: int
    obs_nbytes: int  # per env

    def reset_obs_off(self, n_ended: int) -> int:
        return pad8(self.ended_off + 4 * n_ended)

    def total(self, n_ended: int) -> int:
        return self.reset_obs_off(n_ended) + n_ended * self.obs_nbytes


def step_reply_layout(n: int, obs_len: int, obs_itemsize: int) -> StepLayout:
    obs_off = HEADER_LEN
    obs_nbytes = obs_len * obs_itemsize
    rew_off = pad8(obs_off + n * obs_nbytes)
    term_off = pad8(rew_off + 8 * n)
    trunc_off = pad8(term_off + n)
    nend_off = pad8(trunc_off + n)
    ended_off = nend_off + 8
    return StepLayout(n, obs_off, rew_off, term_off, trunc_off, nend_off, ended_off, obs_nbytes)


@dataclass
class StepReply:
    obs: np.ndarray  # [N, *obs_shape]; for an ended env the true final observation
    reward: np.ndarray  # f64[N]
    terminated: np.ndarray  # bool[N]
    truncated: np.ndarray  # bool[N]
    ended: np.ndarray  # u32[n_ended], increasing
    reset_obs: np.ndarray  # [n_ended, *obs_shape]


def encode_step_reply(seq: int, obs, reward, terminated, truncated, ended, reset_obs, obs_dtype: int) -> bytes:
    """Reference encoder (the server writes the same layout into a preallocated buffer)."""
    n = len(reward)
    w = _Writer(OP_STEP | REPLY_BIT, seq, n)
    dt = obs_np_dtype(obs_dtype)
    w.arr(obs, dt)
    w.align8()
    w.arr(reward, "<f8")
    w.align8()
    w.arr(terminated, "u1")
    w.align8()
    w.arr(truncated, "u1")
    w.align8()
    w.raw(struct.pack("<II", len(ended), 0))
    w.arr(ended, "<u4")
    w.align8()
    w.arr(reset_obs, dt)
    return w.finish()


def decode_step_reply(msg, spec: Spec, op: int = OP_STEP) -> StepReply:
    """A STEP reply (or, with ``op=OP_STEP_SOME``, a STEP_SOME reply, the same layout)."""
    h = expect_reply(msg, op)
    n = h.count
    r = _Reader(msg)
    shape = tuple(spec.obs_shape)
    dt = spec.obs_np_dtype
    obs = r.arr(dt, n * spec.obs_len).reshape((n,) + shape)
    r.align8()
    reward = r.arr("<f8", n)
    r.align8()
    term = r.arr("u1", n)
    r.align8()
    trunc = r.arr("u1", n)
    for name, flags in (("terminated", term), ("truncated", trunc)):
        if (flags > 1).any():
            raise ProtocolError(ERR_MALFORMED, f"{name} flag byte is neither 0 nor 1: {flags.tolist()}")
    r.align8()
    n_ended, _ = r.unpack(struct.Struct("<II"))
    ended = r.arr("<u4", n_ended)
    r.align8()
    reset_obs = r.arr(dt, n_ended * spec.obs_len).reshape((n_ended,) + shape)
    r.finished()
    return StepReply(obs, reward, term.astype(bool), trunc.astype(bool), ended, reset_obs)


# --- ERROR -----------------------------------------------------------------------------------


def encode_error(seq: int, code: int, message: str) -> bytes:
    text = message.encode("utf-8")
    w = _Writer(OP_ERROR, seq, 0)
    w.raw(_ERR_HEAD.pack(code, len(text)))
    w.raw(text)
    return w.finish()


def decode_error(msg):
    """Returns ``(code, message)`` of an ERROR reply body."""
    r = _Reader(msg)
    code, n = r.unpack(_ERR_HEAD)
    text = bytes(r.take(n)).decode("utf-8", errors="replace")
    return code, text


def expect_reply(msg, op: int) -> Header:
    """Checks that ``msg`` is the reply to ``op``; raises BridgeError for an ERROR reply."""
    h = unpack_header(msg)
    if h.op == OP_ERROR:
        code, text = decode_error(msg)
        raise BridgeError(code, text)
    if h.op != (op | REPLY_BIT):
        raise ProtocolError(
            ERR_UNKNOWN_OP, f"expected the reply op {op | REPLY_BIT:#x} to {OP_NAMES.get(op, op)}, got {h.op:#x}"
        )
    return h

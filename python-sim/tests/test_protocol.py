"""Byte layouts of PROTOCOL.md, without a transport."""

import struct

import numpy as np
import pytest

from anneal_sim import protocol as P


def test_pad8():
    assert [P.pad8(n) for n in (0, 1, 7, 8, 9, 24, 36, 41)] == [0, 8, 8, 8, 16, 24, 40, 48]


def test_header_round_trip_and_layout():
    b = P.pack_header(P.OP_STEP, 7, 2, 8) + bytes(8)
    assert len(b) == 32
    assert b[:4] == b"ANSB"
    assert struct.unpack_from("<I", b, 0)[0] == P.MAGIC_U32 == 0x42534E41
    assert struct.unpack_from("<HHIIII", b, 4) == (2, 3, 7, 2, 8, 0)
    assert P.unpack_header(b) == P.Header(2, P.OP_STEP, 7, 2, 8)
    assert P.peek_seq(b) == 7
    assert P.peek_seq(b[:11]) == 0


@pytest.mark.parametrize(
    "mutate, code, text",
    [
        (lambda b: b[:10], P.ERR_MALFORMED, "shorter"),
        (lambda b: b"XNSB" + b[4:], P.ERR_MALFORMED, "magic"),
        (lambda b: b[:-1], P.ERR_MALFORMED, "body_len"),
        (lambda b: b + b"\0", P.ERR_MALFORMED, "body_len"),
        (lambda b: b[:4] + struct.pack("<H", 9) + b[6:], P.ERR_VERSION, "version 9"),
    ],
)
def test_header_errors(mutate, code, text):
    b = P.pack_header(P.OP_STEP, 7, 2, 8) + bytes(8)
    with pytest.raises(P.ProtocolError) as e:
        P.unpack_header(mutate(b))
    assert e.value.code == code
    assert text in e.value.message
    if code == P.ERR_VERSION:
        assert "version 2" in e.value.message  # names both versions


def test_reset_request_layout_matches_the_rust_test():
    b = P.encode_reset_request(1, [0, 3, 1], [5, None, 2**64 - 1])
    # header 24, idx 12 -> 36, pad to 40, flags 3 -> 43, pad to 48, seeds 24 -> 72
    assert len(b) == 72
    assert P.reset_request_layout(3) == P.ResetLayout(24, 40, 48, 72)
    assert struct.unpack_from("<III", b, 24) == (0, 3, 1)
    assert b[36:40] == bytes(4)
    assert b[40:43] == bytes([1, 0, 1]) and b[43:48] == bytes(5)
    assert struct.unpack_from("<QQQ", b, 48) == (5, 0, 2**64 - 1)
    assert P.unpack_header(b).body_len == 48
    idx, has, seeds = P.decode_reset_request(b, num_envs=4)
    assert idx.tolist() == [0, 3, 1]
    assert has.tolist() == [True, False, True]
    assert seeds.tolist() == [5, 0, 2**64 - 1]


@pytest.mark.parametrize(
    "indices, n, text",
    [
        ([], 4, "count 0"),
        ([0, 0], 4, "twice"),
        ([4], 4, "out of range"),
        ([0, 1, 2], 2, "only 2"),
    ],
)
def test_reset_request_errors(indices, n, text):
    b = P.encode_reset_request(1, indices, [None] * len(indices))
    with pytest.raises(P.ProtocolError) as e:
        P.decode_reset_request(b, n)
    assert e.value.code == P.ERR_BAD_RESET and text in e.value.message


def test_reset_request_length_and_flag_errors():
    b = P.encode_reset_request(1, [0], [None])
    short = b[:-8]
    short = short[:16] + struct.pack("<I", len(short) - 24) + short[20:]
    with pytest.raises(P.ProtocolError) as e:
        P.decode_reset_request(short, 2)
    assert e.value.code == P.ERR_BAD_RESET and "body_len" in e.value.message
    bad_flag = bytearray(b)
    bad_flag[32] = 2
    with pytest.raises(P.ProtocolError) as e:
        P.decode_reset_request(bytes(bad_flag), 2)
    assert e.value.code == P.ERR_BAD_RESET


def _box_spec():
    return P.Spec(
        num_envs=2,
        max_episode_steps=1000,
        obs_dtype=P.OBS_F32,
        obs_shape=(3,),
        obs_low=np.array([-np.inf, -1.0, 0.0]),
        obs_high=np.array([np.inf, 1.0, 2.0]),
        act_kind=P.ACT_BOX,
        act_shape=(2, 1),
        act_low=np.array([-1.0, -2.0]),
        act_high=np.array([1.0, 2.0]),
        env_id="Foo-v0",
        info={"a": 1, "r": [float("-inf"), float("inf")]},
    )


def test_spec_box_layout_and_round_trip():
    s = _box_spec()
    b = P.encode_spec_reply(5, s)
    h = P.unpack_header(b)
    assert (h.op, h.seq, h.body_len) == (P.OP_SPEC | P.REPLY_BIT, 5, len(b) - 24)
    assert struct.unpack_from("<Ii", b, 24) == (2, 1000)
    assert b[32:36] == bytes([1, 1, 0, 0])
    assert struct.unpack_from("<I", b, 36) == (3,)
    # obs_shape ends at 40 (already aligned): low at 40, high at 64
    assert struct.unpack_from("<3d", b, 40) == (-np.inf, -1.0, 0.0)
    assert struct.unpack_from("<3d", b, 64) == (np.inf, 1.0, 2.0)
    assert b[88:92] == bytes([1, 2, 0, 0])  # act kind Box, ndim 2
    assert struct.unpack_from("<II", b, 92) == (2, 1)  # shape ends at 100 -> pad to 104
    assert b[100:104] == bytes(4)
    assert struct.unpack_from("<4d", b, 104) == (-1.0, -2.0, 1.0, 2.0)
    assert struct.unpack_from("<I", b, 136) == (6,) and b[140:146] == b"Foo-v0"
    d = P.decode_spec_reply(b)
    assert d.num_envs == 2 and d.max_episode_steps == 1000
    assert d.obs_shape == (3,) and d.act_shape == (2, 1) and d.act_len == 2
    assert d.obs_low.tolist() == s.obs_low.tolist() and d.act_high.tolist() == [1.0, 2.0]
    assert d.env_id == "Foo-v0"
    assert d.info == {"a": 1, "r": ["-inf", "inf"]}  # JSON has no infinities


def test_spec_discrete_layout_and_round_trip():
    s = P.Spec(
        1,
        -1,
        P.OBS_U8,
        (2, 3),
        np.zeros(6),
        np.full(6, 255.0),
        P.ACT_DISCRETE,
        act_n=6,
        act_start=-1,
        env_id="ALE/X",
        info={},
    )
    b = P.encode_spec_reply(1, s)
    assert struct.unpack_from("<Ii", b, 24) == (1, -1)
    assert b[32:34] == bytes([2, 2])
    assert struct.unpack_from("<II", b, 36) == (2, 3)  # ends at 44 -> pad to 48
    assert b[44:48] == bytes(4)
    end_high = 48 + 2 * 6 * 8
    assert b[end_high : end_high + 4] == bytes([2, 0, 0, 0])
    assert struct.unpack_from("<qq", b, P.pad8(end_high + 4)) == (6, -1)
    d = P.decode_spec_reply(b)
    assert (d.act_kind, d.act_n, d.act_start, d.obs_dtype) == (P.ACT_DISCRETE, 6, -1, P.OBS_U8)
    assert d.obs_np_dtype == np.uint8 and d.obs_len == 6


def test_reset_reply_round_trip():
    s = _box_spec()
    obs = np.arange(9, dtype=np.float32).reshape(3, 3)
    b = P.encode_reset_reply(4, [2, 0, 1], obs, P.OBS_F32)
    assert P.reset_reply_obs_offset(3) == 40 and b[36:40] == bytes(4)
    assert np.frombuffer(b, "<f4", 9, 40).tolist() == obs.reshape(-1).tolist()
    idx, o = P.decode_reset_reply(b, s)
    assert idx.tolist() == [2, 0, 1] and o.shape == (3, 3) and (o == obs).all()


def test_step_request_encoding():
    s = _box_spec()
    b = P.encode_step_request(3, np.array([[[1.0], [2.0]], [[3.0], [4.0]]]), s)
    assert P.unpack_header(b) == P.Header(P.VERSION, P.OP_STEP, 3, 2, 16)
    assert np.frombuffer(b, "<f4", 4, 24).tolist() == [1, 2, 3, 4]
    assert P.step_request_body_len(s, 2) == 16
    d = P.Spec(3, -1, P.OBS_U8, (1,), np.zeros(1), np.ones(1), P.ACT_DISCRETE, act_n=4)
    b = P.encode_step_request(3, np.array([0, 3, -1]), d)
    assert P.unpack_header(b).body_len == 24 and np.frombuffer(b, "<i8", 3, 24).tolist() == [0, 3, -1]


def test_step_some_request_layout_matches_the_rust_test():
    s = P.Spec(3, -1, P.OBS_F32, (1,), np.zeros(1), np.ones(1), P.ACT_BOX, (1,), np.zeros(1), np.ones(1))
    b = P.encode_step_some_request(3, np.array([[1.0], [2.0], [3.0]]), [True, False, True], s)
    # header 24, actions 12 -> 36, pad to 40, mask 3 -> 43
    assert len(b) == 43 == P.step_some_request_len(12, 3) and P.step_some_active_offset(12) == 40
    assert P.unpack_header(b) == P.Header(P.VERSION, P.OP_STEP_SOME, 3, 3, 19)
    assert b[36:40] == bytes(4) and b[40:43] == bytes([1, 0, 1])
    assert P.decode_step_some_mask(b, 12, 3).tolist() == [0, 2]


def test_step_reply_layout():
    # 3 envs, obs 3 f32: obs 24..60, reward at 64, term at 88, trunc at 96, n_ended at 104
    lay = P.step_reply_layout(3, 3, 4)
    assert (lay.obs_off, lay.rew_off, lay.term_off, lay.trunc_off, lay.nend_off, lay.ended_off) == (
        24,
        64,
        88,
        96,
        104,
        112,
    )
    assert lay.reset_obs_off(0) == 112 and lay.total(0) == 112
    assert lay.reset_obs_off(1) == 120 and lay.total(1) == 132
    assert lay.reset_obs_off(2) == 120 and lay.total(3) == 128 + 36
    # u8 observations of 5 bytes, 2 envs: obs 24..34, reward at 40
    lay = P.step_reply_layout(2, 5, 1)
    assert (lay.rew_off, lay.term_off, lay.trunc_off, lay.nend_off) == (40, 56, 64, 72)


def test_step_reply_round_trip():
    s = _box_spec()
    s.num_envs = 3
    obs = np.arange(9, dtype=np.float32).reshape(3, 3)
    b = P.encode_step_reply(
        9, obs, [1.0, -2.5, 3.0], [0, 1, 0], [0, 0, 1], [1, 2], np.full((2, 3), 7, np.float32), P.OBS_F32
    )
    lay = P.step_reply_layout(3, 3, 4)
    assert len(b) == lay.total(2)
    assert struct.unpack_from("<II", b, lay.nend_off) == (2, 0)
    r = P.decode_step_reply(b, s)
    assert (r.obs == obs).all()
    assert r.reward.tolist() == [1.0, -2.5, 3.0]
    assert r.terminated.tolist() == [False, True, False]
    assert r.truncated.tolist() == [False, False, True]
    assert r.ended.tolist() == [1, 2]
    assert r.reset_obs.shape == (2, 3) and (r.reset_obs == 7).all()
    bad = bytearray(b)
    bad[lay.term_off] = 2
    with pytest.raises(P.ProtocolError):
        P.decode_step_reply(bytes(bad), s)


def test_error_round_trip_and_expect_reply():
    b = P.encode_error(11, P.ERR_NONFINITE, "nan for env 0 ✓")
    h = P.unpack_header(b)
    assert (h.op, h.seq, h.count) == (0xFF, 11, 0)
    assert struct.unpack_from("<II", b, 24) == (5, len("nan for env 0 ✓".encode()))
    assert P.decode_error(b) == (5, "nan for env 0 ✓")
    with pytest.raises(P.BridgeError) as e:
        P.expect_reply(b, P.OP_STEP)
    assert e.value.code == 5 and "env 0" in str(e.value)
    with pytest.raises(P.ProtocolError):
        P.expect_reply(P.encode_close_reply(1), P.OP_STEP)
    assert P.expect_reply(P.encode_close_reply(1), P.OP_CLOSE).seq == 1

"""End to end: a real `python -m anneal_sim serve` child process and the reference client."""

import os
import struct
import subprocess
import sys
import time

import numpy as np
import pytest

from anneal_sim import protocol as P
from anneal_sim.client import Client, spawn, unique_service

HERE = os.path.dirname(os.path.abspath(__file__))


def _env_with_tests_on_path():
    env = dict(os.environ)
    env["PYTHONPATH"] = HERE + os.pathsep + env.get("PYTHONPATH", "")
    return env


@pytest.fixture
def counting():
    """2 Counting envs, seed 10, term_len 3, trunc_len 4."""
    svc = unique_service()
    car = spawn(svc, "anneal/Counting-v0", num_envs=2, seed=10, env_kwargs={"term_len": 3, "trunc_len": 4})
    client = Client(svc, proc=car)
    yield car, client
    client.delete()
    car.kill()


class CountingModel:
    """What PROTOCOL.md says Counting-v0 does, for one env."""

    def __init__(self, term_len, trunc_len):
        self.term_len, self.trunc_len = term_len, trunc_len
        self.seed, self.e, self.t, self.a = 0, -1, 0, 0.0

    def reset(self, seed=None):
        if seed is not None:
            self.seed = seed
        self.e, self.t, self.a = self.e + 1, 0, 0.0
        return [self.seed, self.e, 0, 0]

    def step(self, a):
        self.t += 1
        self.a = a
        term = self.e % 2 == 0 and self.t == self.term_len
        trunc = self.t >= self.trunc_len
        return [self.seed, self.e, self.t, a], 100 * self.e + self.t + a, term, trunc


def step_checked(client, actions):
    """STEP through the client, also checking that every pad8 gap of the reply is zero."""
    spec = client._spec
    raw = client.request(P.encode_step_request(client.next_seq(), actions, spec))
    n = P.unpack_header(raw).count
    lay = P.step_reply_layout(n, spec.obs_len, spec.obs_np_dtype.itemsize)
    obs_end = lay.obs_off + n * lay.obs_nbytes
    n_ended = struct.unpack_from("<II", raw, lay.nend_off)
    gaps = [
        (obs_end, lay.rew_off),
        (lay.term_off + n, lay.trunc_off),
        (lay.trunc_off + n, lay.nend_off),
        (lay.ended_off + 4 * n_ended[0], lay.reset_obs_off(n_ended[0])),
    ]
    for a, b in gaps:
        assert raw[a:b] == bytes(b - a), (a, b, raw[a:b])
    assert n_ended[1] == 0  # reserved
    assert len(raw) == lay.total(n_ended[0])
    return P.decode_step_reply(raw, spec)


def expect_error(client, msg, code, *texts):
    reply = client.request(msg)
    h = P.unpack_header(reply)
    assert h.op == P.OP_ERROR, f"expected ERROR {code}, got op {h.op:#x}"
    assert h.seq == P.peek_seq(msg) or len(msg) < 12
    got_code, text = P.decode_error(reply)
    assert got_code == code, text
    for t in texts:
        assert t in text, text
    return text


def test_counting_end_to_end(counting):
    car, c = counting
    spec = c.spec()
    assert spec.num_envs == 2 and spec.max_episode_steps == 4
    assert spec.obs_dtype == P.OBS_F32 and spec.obs_shape == (4,)
    assert np.isneginf(spec.obs_low).all() and np.isposinf(spec.obs_high).all()
    assert spec.act_kind == P.ACT_BOX and spec.act_shape == (1,)
    assert spec.act_low.tolist() == [-1e6] and spec.act_high.tolist() == [1e6]
    assert spec.env_id == "anneal/Counting-v0"
    assert spec.info["versions"]["protocol"] == 2 and spec.info["env_kwargs"] == {"term_len": 3, "trunc_len": 4}

    models = [CountingModel(3, 4), CountingModel(3, 4)]
    # Request order is kept; env 1's first unseeded reset uses 10 + 1; env 0 gets seed 42.
    idx, obs = c.reset([1, 0], [None, 42])
    assert idx.tolist() == [1, 0]
    assert obs.tolist() == [models[1].reset(11), models[0].reset(42)]
    assert obs.dtype == np.float32

    saw_term = saw_trunc = saw_single = False
    for k in range(14):
        if k == 2:  # desynchronise: env 1 starts a new (odd) episode, unseeded
            idx, obs = c.reset([1])
            assert obs.tolist() == [models[1].reset()]
        acts = np.array([[0.25 * (k + 1)], [-1.0 * k]], dtype=np.float32)
        rep = step_checked(c, acts)
        exp_ended, exp_reset = [], []
        for i, m in enumerate(models):
            o, r, term, trunc = m.step(float(acts[i, 0]))
            assert rep.obs[i].tolist() == o, (k, i)  # the TRUE final observation if it ended
            assert rep.reward[i] == r, (k, i)
            assert bool(rep.terminated[i]) == term and bool(rep.truncated[i]) == trunc, (k, i)
            if term or trunc:
                exp_ended.append(i)
                exp_reset.append(m.reset())
            saw_term |= term
            saw_trunc |= trunc and not term
        assert rep.ended.tolist() == exp_ended, k
        assert rep.reset_obs.reshape(-1, 4).tolist() == exp_reset, k
        saw_single |= len(exp_ended) == 1
    assert saw_term and saw_trunc and saw_single

    # Explicit seeds again reproduce the seed field.
    idx, obs = c.reset([0], [7])
    assert obs[0, 0] == 7

    # CLOSE: empty reply, then the sidecar exits with status 0.
    c.close()
    assert car.wait(timeout=5) == 0


def test_step_some_holds_envs(counting):
    """STEP_SOME: the held env is not stepped (reward 0, no end) and goes on where it was."""
    _, c = counting
    spec = c.spec()
    c.reset([0, 1], [3, 4])
    rep = c.step_some(np.array([[1.0], [5.0]], np.float32), [1, 0])
    assert P.unpack_header(P.encode_step_some_request(0, np.zeros((2, 1)), [1, 0], spec)).op == P.OP_STEP_SOME
    assert rep.obs[0].tolist() == [3, 0, 1, 1] and rep.reward.tolist() == [2.0, 0.0]
    assert not rep.terminated.any() and not rep.truncated.any() and rep.ended.size == 0
    rep = c.step_some(np.array([[0.0], [2.0]], np.float32), [0, 1])
    assert rep.obs[1].tolist() == [4, 0, 1, 2] and rep.reward.tolist() == [0.0, 3.0]
    # bad masks: a byte other than 0 or 1, none active, the wrong length.
    for mask, text in (([1, 2], "neither 0 nor 1"), ([0, 0], "no env active")):
        raw = bytearray(P.encode_step_some_request(c.next_seq(), np.zeros((2, 1)), [1, 1], spec))
        raw[-2:] = bytes(mask)
        expect_error(c, bytes(raw), P.ERR_BAD_ACTION, text)
    raw = P.encode_step_some_request(c.next_seq(), np.zeros((2, 1)), [1, 1], spec)
    short = raw[:-1]
    short = short[:16] + struct.pack("<I", len(short) - P.HEADER_LEN) + short[20:]
    expect_error(c, short, P.ERR_BAD_ACTION, "pad8 u8 mask")


def test_error_codes(counting):
    car, c = counting
    step_ok = P.encode_step_request(0, np.zeros((2, 1), np.float32), c.spec())

    def with_seq(msg, seq=None):
        b = bytearray(msg)
        struct.pack_into("<I", b, 8, c.next_seq() if seq is None else seq)
        return bytes(b)

    # 9: step before every env was reset (env 1 never was).
    c.reset([0])
    expect_error(c, with_seq(step_ok), P.ERR_NOT_RESET, "[1]")
    c.reset([1])
    # 1: malformed (bad magic, truncated header, body_len mismatch).
    expect_error(c, b"XNSB" + with_seq(step_ok)[4:], P.ERR_MALFORMED, "magic")
    expect_error(c, with_seq(step_ok)[:20], P.ERR_MALFORMED, "shorter")
    expect_error(c, with_seq(step_ok) + b"\0" * 8, P.ERR_MALFORMED, "body_len")
    expect_error(c, with_seq(P.encode_spec_request(0)) + b"\0" * 8, P.ERR_MALFORMED, "body_len")
    expect_error(c, with_seq(P.pack_header(P.OP_SPEC, 0, 0, 8) + bytes(8)), P.ERR_MALFORMED, "empty body")
    # 2: version mismatch names both versions.
    bad = bytearray(with_seq(step_ok))
    struct.pack_into("<H", bad, 4, 3)
    expect_error(c, bytes(bad), P.ERR_VERSION, "version 3", "version 2")
    # 3: unknown op (a reply op is not a request op either).
    for op in (9, P.OP_STEP | P.REPLY_BIT):
        expect_error(c, with_seq(P.pack_header(op, 0, 0, 0)), P.ERR_UNKNOWN_OP, "unknown op")
    # 4: wrong count, wrong length.
    one = P.encode_step_request(0, np.zeros((1, 1), np.float32), c._spec)
    expect_error(c, with_seq(one), P.ERR_BAD_ACTION, "count 1")
    three = P.pack_header(P.OP_STEP, 0, 2, 12) + bytes(12)
    expect_error(c, with_seq(three), P.ERR_BAD_ACTION, "body_len 12")
    # 5: non-finite.
    for v in (np.nan, np.inf, -np.inf):
        nan = P.encode_step_request(0, np.array([[0.0], [v]], np.float32), c._spec)
        expect_error(c, with_seq(nan), P.ERR_NONFINITE, "[1]")
    # 8: bad reset: k = 0, duplicate, out of range.
    expect_error(c, P.encode_reset_request(c.next_seq(), [], []), P.ERR_BAD_RESET, "count 0")
    expect_error(c, P.encode_reset_request(c.next_seq(), [1, 1], [None, None]), P.ERR_BAD_RESET, "twice")
    expect_error(c, P.encode_reset_request(c.next_seq(), [2], [None]), P.ERR_BAD_RESET, "out of range")
    # After all that the sidecar still serves.
    rep = c.step(np.zeros((2, 1), np.float32))
    assert rep.obs[:, 2].tolist() == [1, 1]
    c.close()
    assert car.wait(timeout=5) == 0


def test_discrete_u8_import_and_env_exception():
    """--import, Discrete with a start offset, uint8 2-D observations, codes 6, 7 and 9."""
    svc = unique_service()
    car = spawn(
        svc,
        "annealtest/DiscreteStart-v0",
        num_envs=3,
        seed=0,
        extra_args=["--import", "anneal_test_envs"],
        env=_env_with_tests_on_path(),
    )
    with car, Client(svc, proc=car) as c:
        spec = c.spec()
        assert (spec.act_kind, spec.act_n, spec.act_start) == (P.ACT_DISCRETE, 3, -1)
        assert spec.obs_dtype == P.OBS_U8 and spec.obs_shape == (2, 3)
        assert spec.obs_high.tolist() == [255.0] * 6 and spec.max_episode_steps == -1
        idx, obs = c.reset([0, 1, 2])
        assert obs.dtype == np.uint8 and obs.shape == (3, 2, 3) and not obs.any()
        rep = step_checked(c, np.array([-1, 0, -1]))
        assert rep.obs.dtype == np.uint8 and rep.obs[:, 0, 0].tolist() == [0, 1, 0]
        assert rep.reward.tolist() == [-1.0, 0.0, -1.0] and rep.ended.size == 0
        for bad in ([2, 0, 0], [0, -2, 0]):
            expect_error(c, P.encode_step_request(c.next_seq(), np.array(bad), spec), P.ERR_DISCRETE_RANGE, "-1..1")
        text = expect_error(
            c, P.encode_step_request(c.next_seq(), np.array([0, 1, 0]), spec), P.ERR_ENV_EXCEPTION, "env 1", "boom"
        )
        assert "ValueError" in text
        # The env that raised must be reset before the next STEP; then it serves on.
        expect_error(c, P.encode_step_request(c.next_seq(), np.array([0, 0, 0]), spec), P.ERR_NOT_RESET, "[1]")
        c.reset([1])
        rep = step_checked(c, np.array([0, 0, 0]))
        assert rep.obs[:, 1, 2].tolist() == [1, 1, 1]
        c.close()
        assert car.wait(timeout=5) == 0


def test_exits_when_stdin_closes():
    svc = unique_service()
    car = spawn(svc, "anneal/Noop-v0")
    with car:
        t0 = time.monotonic()
        car.proc.stdin.close()  # what the parent's death looks like to the sidecar
        assert car.wait(timeout=3) == 0
        assert time.monotonic() - t0 < 2.0


def _serve(*args):
    cmd = [
        sys.executable,
        "-m",
        "anneal_sim",
        "serve",
        "--service",
        unique_service(),
        "--num-envs",
        "1",
        "--seed",
        "0",
        *args,
    ]
    return subprocess.run(cmd, stdin=subprocess.PIPE, capture_output=True, text=True, timeout=60)


@pytest.mark.parametrize(
    "args, text",
    [
        (["--env", "NoSuchEnv-v0"], "unknown env id 'NoSuchEnv-v0'"),
        (["--env", "anneal/Noop-v0", "--env-kwargs", "{not json"], "not valid JSON"),
        (["--env", "anneal/Noop-v0", "--import", "no_such_module_xyz"], "no_such_module_xyz"),
        (["--env", "anneal/Noop-v0", "--env-kwargs", '{"obs_dtype": "float64"}'], "obs_dtype"),
    ],
)
def test_startup_errors(args, text):
    r = _serve(*args)
    assert r.returncode != 0
    assert "ANNEAL-SIM READY" not in r.stdout
    lines = [ln for ln in r.stderr.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1, r.stderr
    assert text in lines[0], lines[0]

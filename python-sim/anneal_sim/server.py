"""The sidecar: serves N gymnasium envs over iceoryx2 (``sim-bridge/PROTOCOL.md``).

``--engine envpool`` serves them from one EnvPool instance instead (``envpool_engine.py``).

Start-up (:func:`serve`): create the envs, check their spaces, create the four iceoryx2 services
and the ports, print ``ANNEAL-SIM READY``. Then one request at a time: receive, handle, publish
the reply, notify. Waiting is adaptive: poll ``receive()`` for ``--spin-us`` (yielding the core
between polls), then block on the request event with a 100 ms timeout, checking on each timeout
that the parent is still alive.

The STEP path is the hot one: the request is copied into a preallocated buffer, the reply is
written into a preallocated buffer through numpy views computed once at start-up, and only the
bytes of that reply are copied into the loaned sample.
"""

from __future__ import annotations

import ctypes
import json
import os
import signal
import stat
import sys
import threading
import time
import warnings
from math import isfinite
from typing import Any

import numpy as np

from . import protocol as P

READY_LINE = "ANNEAL-SIM READY"


class StartupError(Exception):
    """A problem that keeps the sidecar from starting; printed as one ``error:`` line."""


def _one_line(text: object) -> str:
    return " ".join(str(text).split())


# --- env creation and space checks -----------------------------------------------------------


class EnvInfo:
    """What the server needs to know about the (identical) spaces of its envs."""

    def __init__(self, env_id: str, env, num_envs: int, env_kwargs: dict):
        from gymnasium import spaces

        obs_space = env.observation_space
        act_space = env.action_space
        if not isinstance(obs_space, spaces.Box) or obs_space.dtype not in (
            np.float32,
            np.float64,
            np.uint8,
        ):
            raise StartupError(
                f"env '{env_id}' has observation space {obs_space}; the bridge supports only a Box "
                f"of float32/float64 (sent as f32) or uint8. Wrap the env (e.g. with "
                f"gymnasium.wrappers.FlattenObservation) in a module that registers it and pass "
                f"that module with --import"
            )
        self.obs_shape = tuple(int(d) for d in obs_space.shape)
        if len(self.obs_shape) > 255:
            raise StartupError(
                f"env '{env_id}': observation has {len(self.obs_shape)} dimensions, at most 255 are supported"
            )
        self.obs_len = int(np.prod(self.obs_shape, dtype=np.int64))
        self.obs_code = P.OBS_U8 if obs_space.dtype == np.uint8 else P.OBS_F32
        self.obs_dtype = P.obs_np_dtype(self.obs_code)
        self.obs_low = np.broadcast_to(np.asarray(obs_space.low, dtype=np.float64), self.obs_shape).reshape(-1)
        self.obs_high = np.broadcast_to(np.asarray(obs_space.high, dtype=np.float64), self.obs_shape).reshape(-1)

        if isinstance(act_space, spaces.Box):
            self.act_kind = P.ACT_BOX
            self.act_shape = tuple(int(d) for d in act_space.shape)
            if len(self.act_shape) > 255:
                raise StartupError(
                    f"env '{env_id}': action has {len(self.act_shape)} dimensions, at most 255 are supported"
                )
            self.act_len = int(np.prod(self.act_shape, dtype=np.int64))
            self.act_dtype = act_space.dtype
            self.act_low: np.ndarray | None = np.broadcast_to(
                np.asarray(act_space.low, dtype=np.float64), self.act_shape
            ).reshape(-1)
            self.act_high: np.ndarray | None = np.broadcast_to(
                np.asarray(act_space.high, dtype=np.float64), self.act_shape
            ).reshape(-1)
            self.act_n = 0
            self.act_start = 0
        elif isinstance(act_space, spaces.Discrete):
            self.act_kind = P.ACT_DISCRETE
            self.act_shape = ()
            self.act_len = 1
            self.act_dtype = np.dtype(np.int64)
            self.act_low = self.act_high = None
            self.act_n = int(act_space.n)
            self.act_start = int(act_space.start)
        else:
            raise StartupError(
                f"env '{env_id}' has action space {act_space}; the bridge supports only Box "
                f"(sent as f32) or Discrete. Wrap the env in a module that registers it and pass "
                f"that module with --import"
            )
        spec = getattr(env, "spec", None)
        mes = getattr(spec, "max_episode_steps", None)
        self.max_episode_steps = -1 if mes is None else int(min(int(mes), 2**31 - 1))

        import gymnasium

        versions: dict[str, Any] = {
            "protocol": P.VERSION,
            "anneal_sim": _package_version(),
            "python": sys.version.split()[0],
            "gymnasium": gymnasium.__version__,
            "numpy": np.__version__,
            "iceoryx2": _dist_version("iceoryx2"),
        }
        for mod in ("mujoco", "ale_py"):
            m = sys.modules.get(mod)
            if m is not None:
                versions[mod] = getattr(m, "__version__", None)
        info: dict[str, Any] = {
            "versions": versions,
            "numpy_cpu": _numpy_cpu(),
            "env_kwargs": env_kwargs,
            "obs_dtype": str(obs_space.dtype),
            "act_dtype": str(act_space.dtype),
        }
        rr = getattr(env.unwrapped, "reward_range", None)
        if rr is not None:
            info["reward_range"] = [float(rr[0]), float(rr[1])]
        self.info = info
        self.env_id = env_id
        self.num_envs = num_envs

    def spec(self) -> P.Spec:
        return P.Spec(
            num_envs=self.num_envs,
            max_episode_steps=self.max_episode_steps,
            obs_dtype=self.obs_code,
            obs_shape=self.obs_shape,
            obs_low=self.obs_low,
            obs_high=self.obs_high,
            act_kind=self.act_kind,
            act_shape=self.act_shape,
            act_low=self.act_low,
            act_high=self.act_high,
            act_n=self.act_n,
            act_start=self.act_start,
            env_id=self.env_id,
            info=self.info,
        )


def _numpy_cpu() -> str:
    """numpy's SIMD targets on this CPU: its baseline and the dispatched ones the CPU has
    (what its math picks at run time, and so what can make results differ across CPUs)."""
    try:
        import importlib

        mu = importlib.import_module("numpy._core._multiarray_umath")
        base = list(getattr(mu, "__cpu_baseline__", []))
        feats = getattr(mu, "__cpu_features__", {})
        chosen = [f for f in getattr(mu, "__cpu_dispatch__", []) if feats.get(f)]
        return f"baseline {' '.join(base) or '-'}; dispatched {' '.join(chosen) or '-'}"
    except (ImportError, AttributeError):
        return "unknown"


def _dist_version(name: str) -> str | None:
    try:
        from importlib.metadata import version

        return version(name)
    except Exception:
        return None


def _package_version() -> str:
    from . import __version__

    return __version__


def make_envs(env_id: str, num_envs: int, env_kwargs: dict) -> list:
    import gymnasium

    from . import envs as builtin_envs

    if env_id.startswith("ALE/"):
        try:
            import ale_py
        except ImportError:
            raise StartupError(
                f"Python package 'ale-py' is missing (needed for '{env_id}'); install with: pip install -e python-sim"
            ) from None
        gymnasium.register_envs(ale_py)
    # "preprocess": "dqn" wraps an ALE env in gymnasium's AtariPreprocessing (atari.py).
    from . import atari

    try:
        preprocess, env_kwargs_rest = atari.split_kwargs(env_id, env_kwargs)
    except atari.PreprocessError as e:
        raise StartupError(str(e)) from None
    kw = builtin_envs.make_kwargs(env_id, env_kwargs_rest)
    out = []
    for _ in range(num_envs):
        try:
            if preprocess is None:
                env = gymnasium.make(env_id, disable_env_checker=True, **kw)
            else:
                env = atari.make(env_id, preprocess, disable_env_checker=True, **kw)
        except gymnasium.error.DependencyNotInstalled as e:
            raise StartupError(f"env '{env_id}' needs a package that is missing: {_one_line(e)}") from None
        except (gymnasium.error.UnregisteredEnv, gymnasium.error.NamespaceNotFound) as e:
            raise StartupError(
                f"unknown env id '{env_id}' ({_one_line(e)}). Check the spelling, or pass "
                f"--import MODULE naming a module that registers it"
            ) from None
        except ImportError as e:
            name = getattr(e, "name", None) or "?"
            raise StartupError(
                f"env '{env_id}' needs Python package '{name}', which is missing: {_one_line(e)}; install it with pip"
            ) from None
        except Exception as e:
            raise StartupError(
                f"cannot create env '{env_id}' with kwargs {json.dumps(env_kwargs)}: {type(e).__name__}: {_one_line(e)}"
            ) from None
        out.append(env)
    first = out[0]
    for i, env in enumerate(out[1:], start=1):
        if env.observation_space != first.observation_space or env.action_space != first.action_space:
            raise StartupError(f"env '{env_id}': env {i} has different spaces than env 0")
    return out


# --- parent liveness -------------------------------------------------------------------------


class ParentWatch:
    """The parent holds our stdin; EOF on it means the parent is gone. Also watches the ppid."""

    GRACE_S = 1.0  # the main loop gets this long to exit cleanly before a hard exit

    def __init__(self):
        self.ppid = os.getppid()
        self.gone = False
        try:
            mode = os.fstat(0).st_mode
            watch = stat.S_ISFIFO(mode) or stat.S_ISSOCK(mode)
        except OSError:
            watch = False
        if watch:
            threading.Thread(target=self._watch_stdin, name="anneal-sim-stdin", daemon=True).start()

    def _watch_stdin(self) -> None:
        try:
            while os.read(0, 65536):
                pass
        except OSError:
            pass
        self.gone = True
        time.sleep(self.GRACE_S)
        os._exit(0)

    def parent_alive(self) -> bool:
        return not self.gone and os.getppid() == self.ppid


# --- the server ------------------------------------------------------------------------------


class _Exit(Exception):
    def __init__(self, status: int):
        self.status = status


class Server:
    def __init__(self, service: str, envs: list, info: EnvInfo, seed: int, spin_us: float, allow_nonfinite: bool):
        self.service = service
        self.envs = envs
        self.info = info
        self.N = info.num_envs
        self.seed = seed
        self.spin_ns = int(spin_us * 1000)
        self.allow_nonfinite = allow_nonfinite
        self.ever_reset = [False] * self.N
        self.needs_reset = set(range(self.N))  # envs that may not be stepped

        N, inf = self.N, info
        # Request buffer: large enough for every valid request.
        self.step_body_len = 4 * N * inf.act_len if inf.act_kind == P.ACT_BOX else 8 * N
        cap = max(P.step_some_request_len(self.step_body_len, N), P.reset_request_layout(N).total, 4096)
        self.req = bytearray(cap)
        self.req_addr = ctypes.addressof((ctypes.c_char * cap).from_buffer(self.req))
        if inf.act_kind == P.ACT_BOX:
            self.actions = np.frombuffer(self.req, dtype="<f4", count=N * inf.act_len, offset=P.HEADER_LEN).reshape(
                (N,) + inf.act_shape
            )
        else:
            self.actions = np.frombuffer(self.req, dtype="<i8", count=N, offset=P.HEADER_LEN)

        # STEP reply buffer, large enough for the largest STEP reply. Only STEP replies are
        # written here, so the zero padding written at allocation stays zero.
        lay = P.step_reply_layout(N, inf.obs_len, inf.obs_dtype.itemsize)
        self.layout = lay
        self.max_step_reply = lay.total(N)
        rcap = self.max_step_reply
        self.rsp = bytearray(rcap)
        self.rsp_addr = ctypes.addressof((ctypes.c_char * rcap).from_buffer(self.rsp))
        od = inf.obs_dtype
        self.obs_views = [
            np.frombuffer(self.rsp, dtype=od, count=inf.obs_len, offset=lay.obs_off + i * lay.obs_nbytes).reshape(
                inf.obs_shape
            )
            for i in range(N)
        ]
        self.rew_view = np.frombuffer(self.rsp, dtype="<f8", count=N, offset=lay.rew_off)
        self.term_view = np.frombuffer(self.rsp, dtype="u1", count=N, offset=lay.term_off)
        self.trunc_view = np.frombuffer(self.rsp, dtype="u1", count=N, offset=lay.trunc_off)
        self.nend_view = np.frombuffer(self.rsp, dtype="<u4", count=2, offset=lay.nend_off)
        self.step_total0 = lay.total(0)
        self.pack_header = P.HEADER.pack_into
        self.is_box = inf.act_kind == P.ACT_BOX
        self.check_finite = not allow_nonfinite
        self.act_is_f32 = self.is_box and inf.act_dtype == np.float32
        self.act_lo = inf.act_start
        self.act_hi = inf.act_start + inf.act_n
        if self.is_box:
            self.actions_flat = self.actions.reshape(-1)
            self.zeros_f32 = np.zeros(N * inf.act_len, dtype=np.float32)
            # The finiteness check computes inf·0 for a bad action; that is the point, not news.
            warnings.filterwarnings("ignore", message="invalid value encountered in dot", category=RuntimeWarning)
        self.ended_view = np.frombuffer(self.rsp, dtype="<u4", count=N, offset=lay.ended_off)

    def _reset_obs_view(self, off: int):
        inf = self.info
        return np.frombuffer(self.rsp, dtype=inf.obs_dtype, count=inf.obs_len, offset=off).reshape(inf.obs_shape)

    # -- iceoryx2 -----------------------------------------------------------------------------

    def open_ports(self) -> None:
        import iceoryx2 as iox

        self.iox = iox
        iox.set_log_level_from_env_or(iox.LogLevel.Warn)
        try:
            node = (
                iox.NodeBuilder.new().signal_handling_mode(iox.SignalHandlingMode.Disabled).create(iox.ServiceType.Ipc)
            )
        except Exception as e:
            raise StartupError(f"cannot create the iceoryx2 node: {type(e).__name__}: {_one_line(e)}") from None
        self.node = node
        try:
            node.try_cleanup_dead_nodes()
        except Exception:
            pass

        def svc_name(suffix: str):
            return iox.ServiceName.new(f"{self.service}/{suffix}")

        def pubsub(suffix: str):
            return (
                node.service_builder(svc_name(suffix))
                .publish_subscribe(iox.Slice[ctypes.c_uint8])
                .max_publishers(1)
                .max_subscribers(1)
                .history_size(0)
                .subscriber_max_buffer_size(4)
                .max_nodes(4)
                .open_or_create()
            )

        def event(suffix: str):
            return node.service_builder(svc_name(suffix)).event().max_nodes(4).open_or_create()

        step = "service"
        try:
            step = f"service '{self.service}/req'"
            self.req_svc = pubsub("req")
            step = f"service '{self.service}/rsp'"
            self.rsp_svc = pubsub("rsp")
            step = f"service '{self.service}/req-evt'"
            self.req_evt = event("req-evt")
            step = f"service '{self.service}/rsp-evt'"
            self.rsp_evt = event("rsp-evt")
            step = "the ports"
            self.sub = self.req_svc.subscriber_builder().create()
            self.pub = (
                self.rsp_svc.publisher_builder()
                .initial_max_slice_len(self.max_step_reply)
                .allocation_strategy(iox.AllocationStrategy.PowerOfTwo)
                .create()
            )
            self.listener = self.req_evt.listener_builder().create()
            self.notifier = self.rsp_evt.notifier_builder().create()
            self._bind_fast_publish()
        except Exception as e:
            raise StartupError(
                f"cannot create iceoryx2 {step}: {type(e).__name__}: {_one_line(e)} "
                f"(is another sidecar using the service name '{self.service}'? use a unique --service)"
            ) from None

    def close_ports(self) -> None:
        for name in ("sub", "pub", "listener", "notifier", "req_svc", "rsp_svc", "req_evt", "rsp_evt", "node"):
            obj = self.__dict__.pop(name, None)
            if obj is not None and hasattr(obj, "delete"):
                try:
                    obj.delete()
                except Exception:
                    pass
            del obj

    # -- replies ------------------------------------------------------------------------------

    def _bind_fast_publish(self) -> None:
        """Binds the native loan / assume-init methods of iceoryx2 0.10.0 directly.

        The public ``loan_slice_uninit`` and ``assume_init`` are Python wrappers that re-check
        the payload type on every call (``typing.get_origin``), about 0.45 µs of a 5 µs round
        trip. Our payload is always ``Slice[c_uint8]``, checked once when the service was made,
        so the hot path calls the native methods the wrappers delegate to. If a future
        iceoryx2 renames them, the public API is used instead.
        """
        iox = self.iox
        loan = getattr(self.pub, "__loan_slice_uninit", None)
        assume = getattr(iox.SampleMutUninit, "__assume_init", None)
        if loan is None or assume is None:
            public_loan = self.pub.loan_slice_uninit
            self._loan = public_loan
            self._assume = lambda s: s.assume_init()
        else:
            self._loan = loan
            self._assume = assume

    def publish_rsp(self, nbytes: int) -> None:
        """Publishes the first ``nbytes`` of the reply buffer."""
        s = self._loan(nbytes)
        ctypes.memmove(s.payload_ptr, self.rsp_addr, nbytes)
        self._assume(s).send()
        self.notifier.notify()

    def publish_bytes(self, msg: bytes) -> None:
        s = self.pub.loan_slice_uninit(len(msg))
        ctypes.memmove(s.payload_ptr, msg, len(msg))
        s.assume_init().send()
        self.notifier.notify()

    def error(self, seq: int, code: int, message: str) -> None:
        self.publish_bytes(P.encode_error(seq, code, message))

    # -- request handlers (not the hot path) --------------------------------------------------

    def handle_other(self, msg, n: int) -> None:
        """Everything except a well-formed STEP: header errors, SPEC, RESET, CLOSE."""
        msg = memoryview(msg)[:n]
        seq = P.peek_seq(msg)
        try:
            h = P.unpack_header(msg)
        except P.ProtocolError as e:
            self.error(seq, e.code, e.message)
            return
        op = h.op
        if op == P.OP_SPEC:
            if h.body_len != 0:
                self.error(seq, P.ERR_MALFORMED, f"SPEC request must have an empty body, got body_len {h.body_len}")
                return
            self.publish_bytes(P.encode_spec_reply(seq, self.info.spec()))
        elif op == P.OP_RESET:
            self.handle_reset(bytes(msg), seq)
        elif op == P.OP_CLOSE:
            if h.body_len != 0:
                self.error(seq, P.ERR_MALFORMED, f"CLOSE request must have an empty body, got body_len {h.body_len}")
                return
            self.publish_bytes(P.encode_close_reply(seq))
            raise _Exit(0)
        elif op == P.OP_STEP:
            self.handle_step(seq, h.count, h.body_len)
        elif op == P.OP_STEP_SOME:
            self.handle_step_some(msg, seq, h.count, h.body_len)
        else:
            self.error(
                seq, P.ERR_UNKNOWN_OP, f"unknown op {op:#x} (known: 1 SPEC, 2 RESET, 3 STEP, 4 CLOSE, 5 STEP_SOME)"
            )

    def handle_step_some(self, msg, seq: int, count: int, body_len: int) -> None:
        """STEP_SOME: the STEP path over the active envs only. Held envs are not touched; their
        reply rows get reward 0 and both flags 0 (their observation rows are left as they are)."""
        if count != self.N:
            return self._step_error(seq, count, body_len)
        try:
            active = P.decode_step_some_mask(msg, self.step_body_len, self.N)
        except P.ProtocolError as e:
            return self.error(seq, e.code, e.message)
        self.rew_view[:] = 0.0
        self.term_view[:] = 0
        self.trunc_view[:] = 0
        # The actions sit where a STEP's do, so the STEP handler reads them from the same view.
        self.handle_step(seq, count, self.step_body_len, active.tolist(), P.OP_STEP_SOME | P.REPLY_BIT)

    def handle_reset(self, msg: bytes, seq: int) -> None:
        try:
            indices, has_seed, seeds = P.decode_reset_request(msg, self.N)
        except P.ProtocolError as e:
            self.error(seq, e.code, e.message)
            return
        k = len(indices)
        inf = self.info
        # Built apart from the STEP reply buffer, whose padding must stay zero.
        obs_out = np.empty((k,) + inf.obs_shape, dtype=inf.obs_dtype)
        for j in range(k):
            i = int(indices[j])
            if has_seed[j]:
                seed: int | None = int(seeds[j])
            elif not self.ever_reset[i]:
                seed = self.seed + i
            else:
                seed = None
            try:
                obs, _info = self.envs[i].reset(seed=seed)
                np.copyto(obs_out[j], obs)
            except Exception as e:
                self.needs_reset.add(i)
                self.error(seq, P.ERR_ENV_EXCEPTION, f"env {i}: reset raised {type(e).__name__}: {e}")
                return
            self.ever_reset[i] = True
            self.needs_reset.discard(i)
        self.publish_bytes(P.encode_reset_reply(seq, indices, obs_out, inf.obs_code))

    # -- STEP: the hot path -------------------------------------------------------------------

    def _step_error(self, seq: int, count: int, body_len: int) -> None:
        """Sends the ERROR reply for a STEP that :meth:`handle_step` refused."""
        N, inf = self.N, self.info
        if count != N or body_len != self.step_body_len:
            what = f"{inf.act_len} f32 each" if self.is_box else "one i64 each"
            self.error(
                seq,
                P.ERR_BAD_ACTION,
                f"STEP must carry actions for all {N} envs ({what}: count {N}, body_len "
                f"{self.step_body_len}), got count {count}, body_len {body_len}",
            )
        elif self.needs_reset:
            self.error(
                seq,
                P.ERR_NOT_RESET,
                f"STEP before every env was reset: envs {sorted(self.needs_reset)} need a RESET first",
            )
        elif self.is_box:
            bad = sorted(set(np.nonzero(~np.isfinite(self.actions.reshape(N, -1)))[0].tolist()))
            self.error(seq, P.ERR_NONFINITE, f"non-finite action (NaN or inf) for envs {bad}")
        else:
            lo, hi = inf.act_start, inf.act_start + inf.act_n
            pairs = [(i, a) for i, a in enumerate(self.actions.tolist()) if not lo <= a < hi]
            self.error(seq, P.ERR_DISCRETE_RANGE, f"discrete action out of range {lo}..{hi - 1} (env, action): {pairs}")

    def make_step_handler(self):
        """Returns the STEP handler with everything it touches bound to locals.

        This is the hot path: attribute lookups on ``self`` cost about 30 ns each, and a
        no-op round trip is about 6 µs, so the handler is a closure over prepared locals.
        """
        N = self.N
        step_body_len = self.step_body_len
        needs_reset = self.needs_reset  # mutated in place elsewhere, never rebound
        step_error = self._step_error
        actions = self.actions
        is_box = self.is_box
        check_finite = self.check_finite
        # Only read for Box actions.
        actions_flat: np.ndarray = self.actions_flat if is_box else np.empty(0, np.float32)
        zeros_f32: np.ndarray = self.zeros_f32 if is_box else np.empty(0, np.float32)
        act_is_f32 = self.act_is_f32
        act_dtype = self.info.act_dtype if is_box else None
        act_lo, act_hi = self.act_lo, self.act_hi
        envs = self.envs
        obs_views = self.obs_views
        rew = self.rew_view
        term = self.term_view
        trunc = self.trunc_view
        nend_view = self.nend_view
        step_total0 = self.step_total0
        reset_ended = self._reset_ended
        pack_header = self.pack_header
        rsp = self.rsp
        publish_rsp = self.publish_rsp
        error = self.error
        copyto = np.copyto
        MAGIC, VERSION, OP_REPLY, HEADER_LEN = P.MAGIC, P.VERSION, P.OP_STEP | P.REPLY_BIT, P.HEADER_LEN
        ERR_ENV_EXCEPTION = P.ERR_ENV_EXCEPTION
        rng = range(N)

        def handle_step(seq: int, count: int, body_len: int, idx: Any = rng, op_reply: int = OP_REPLY) -> None:
            """STEP over all envs, or (``idx``: the active envs, in increasing order) STEP_SOME."""
            if count != N or body_len != step_body_len or needs_reset:
                return step_error(seq, count, body_len)
            if is_box:
                # All finite iff x·0 == 0: inf·0 and NaN·0 are NaN; the products cannot overflow.
                if check_finite and not isfinite(actions_flat.dot(zeros_f32)):
                    return step_error(seq, count, body_len)
                acts: Any
                if act_is_f32:
                    acts = actions.copy()  # one copy per step: the env may keep its action
                else:
                    acts = [actions[i, ...].astype(act_dtype) for i in rng]
            else:
                acts = actions.tolist()
                if min(acts) < act_lo or max(acts) >= act_hi:
                    return step_error(seq, count, body_len)
            ended = None
            for i in idx:
                try:
                    obs, r, te, tr, _ = envs[i].step(acts[i])
                    copyto(obs_views[i], obs)
                except Exception as e:
                    needs_reset.add(i)
                    return error(seq, ERR_ENV_EXCEPTION, f"env {i}: step raised {type(e).__name__}: {e}")
                rew[i] = r
                term[i] = te
                trunc[i] = tr
                if te or tr:
                    if ended is None:
                        ended = [i]
                    else:
                        ended.append(i)
            if ended is None:
                nend_view[0] = 0
                total = step_total0
            else:
                t = reset_ended(seq, ended)
                if t is None:
                    return
                total = t
            pack_header(rsp, 0, MAGIC, VERSION, op_reply, seq, N, total - HEADER_LEN, 0)
            publish_rsp(total)

        return handle_step

    def _reset_ended(self, seq: int, ended: list) -> int | None:
        """Resets the envs whose episode ended, writes ``n_ended``, ``ended_index`` and
        ``reset_obs``; returns the reply length (None after sending an ERROR)."""
        lay = self.layout
        m = len(ended)
        self.nend_view[0] = m
        self.ended_view[:m] = ended
        off = lay.ended_off + 4 * m
        roff = lay.reset_obs_off(m)
        self.rsp[off:roff] = bytes(roff - off)
        nbytes = lay.obs_nbytes
        for j, i in enumerate(ended):
            try:
                obs, _info = self.envs[i].reset()
                np.copyto(self._reset_obs_view(roff + j * nbytes), obs)
            except Exception as e:
                self.needs_reset.add(i)
                self.error(
                    seq, P.ERR_ENV_EXCEPTION, f"env {i}: reset after the episode end raised {type(e).__name__}: {e}"
                )
                return None
        return lay.total(m)

    # -- the loop -----------------------------------------------------------------------------

    def run(self, watch: ParentWatch) -> int:
        iox = self.iox
        receive = self.sub.receive
        timed_wait = self.listener.timed_wait
        timeout = iox.Duration.from_millis(100)
        sched_yield = os.sched_yield
        now = time.perf_counter_ns
        spin_ns = self.spin_ns
        memmove = ctypes.memmove
        req = self.req
        req_addr = self.req_addr
        cap = len(req)
        unpack_from = P.HEADER.unpack_from
        MAGIC = P.MAGIC
        VERSION = P.VERSION
        OP_STEP = P.OP_STEP
        HEADER_LEN = P.HEADER_LEN
        handle_step = self.handle_step = self.make_step_handler()
        handle_other = self.handle_other
        parent_alive = watch.parent_alive
        wait_error = iox.ListenerWaitError
        try:
            while True:
                sample = receive()
                if sample is None:
                    deadline = now() + spin_ns
                    while sample is None and now() < deadline:
                        sched_yield()
                        sample = receive()
                    while sample is None:
                        try:
                            timed_wait(timeout)
                        except wait_error:
                            time.sleep(0.001)
                        sample = receive()
                        if sample is None and not parent_alive():
                            return 0
                n = sample.header.number_of_elements
                if n <= cap:
                    memmove(req_addr, sample.payload_ptr, n)
                    del sample
                    msg: bytes | bytearray = req
                else:
                    msg = bytes((ctypes.c_uint8 * n).from_address(sample.payload_ptr))
                    del sample
                if n >= HEADER_LEN and msg is req:
                    magic, ver, op, seq, count, body_len, _ = unpack_from(req)
                    if op == OP_STEP and magic == MAGIC and ver == VERSION and body_len == n - HEADER_LEN:
                        handle_step(seq, count, body_len)
                        continue
                handle_other(msg, n)
        except _Exit as e:
            return e.status


# --- entry point -----------------------------------------------------------------------------


def serve(args) -> int:
    """Runs the sidecar for parsed CLI ``args``; raises StartupError before READY."""
    import gymnasium  # noqa: F401  (missing-package errors surface here, caught by the CLI)
    import iceoryx2  # noqa: F401

    try:
        env_kwargs = json.loads(args.env_kwargs) if args.env_kwargs else {}
    except json.JSONDecodeError as e:
        raise StartupError(f"--env-kwargs is not valid JSON ({e}): {args.env_kwargs!r}") from None
    if not isinstance(env_kwargs, dict):
        raise StartupError(f"--env-kwargs must be a JSON object like '{{\"key\": 1}}', got {args.env_kwargs!r}")
    if args.num_envs < 1:
        raise StartupError(f"--num-envs must be at least 1, got {args.num_envs}")
    if args.seed < 0:
        raise StartupError(f"--seed must be >= 0, got {args.seed}")
    if args.spin_us < 0:
        raise StartupError(f"--spin-us must be >= 0, got {args.spin_us}")
    threads = getattr(args, "engine_threads", 0)
    if threads < 0:
        raise StartupError(f"--engine-threads must be >= 0 (0: the default), got {threads}")
    if threads and args.engine != "envpool":
        raise StartupError("--engine-threads is for --engine envpool; gymnasium steps its envs in turn")

    import importlib

    for mod in args.imports or []:
        try:
            importlib.import_module(mod)
        except Exception as e:
            raise StartupError(
                f"cannot import module '{mod}' given with --import: {type(e).__name__}: {_one_line(e)}"
            ) from None

    server: Server
    if args.engine == "envpool":
        from . import envpool_engine

        pool = envpool_engine.make_pool(args.env, args.num_envs, args.seed, env_kwargs, threads)
        envs: list = [pool]  # closed below like gymnasium's envs
        info = envpool_engine.env_info(args.env, pool, args.num_envs)
        server = envpool_engine.EnvPoolServer(
            args.service, pool, info, args.seed, args.spin_us, args.allow_nonfinite, args.ignore_reset_seeds
        )
    else:
        if args.ignore_reset_seeds:
            raise StartupError("--ignore-reset-seeds is for --engine envpool; gymnasium's resets take their seeds")
        envs = make_envs(args.env, args.num_envs, env_kwargs)
        info = EnvInfo(args.env, envs[0], args.num_envs, env_kwargs)
        server = Server(args.service, envs, info, args.seed, args.spin_us, args.allow_nonfinite)
    watch = ParentWatch()

    def on_term(signum, frame):
        raise _Exit(0)

    signal.signal(signal.SIGTERM, on_term)
    server.open_ports()
    try:
        print(READY_LINE, flush=True)
        try:
            status = server.run(watch)
        except KeyboardInterrupt:
            status = 0
    finally:
        server.close_ports()
    for env in envs:
        try:
            env.close()
        except Exception:
            pass
    return status

"""``--engine envpool``: one ``envpool.make_gymnasium`` instance serves all N envs of a sidecar.

EnvPool (python-sim's ``envpool`` extra, pinned to 1.2.5) steps the N envs of one batch in its
own C++ threads; the sidecar copies the batch into the reply with whole-array numpy copies, no
Python loop per env. gymnasium stays the default engine and the reference
(``tests/test_envpool.py`` compares the two; docs/sim-bridge.md, "Engines").

What it cannot do is refused by name, never mapped:

- env ids: only :data:`ENV_IDS` (EnvPool registers these MuJoCo tasks under gymnasium's names
  and versions, and their parity with gymnasium is tested). Other EnvPool ids (its Atari
  ``Pong-v5`` has its own preprocessing, not gymnasium's ``ALE/Pong-v5``) and ``anneal/`` envs
  are refused, and so is ``--env-kwargs`` (EnvPool's config keys are not gymnasium's kwargs).
- seeded resets: EnvPool seeds env ``i`` once, at creation, with ``seed + i`` and its resets
  take no seed, so a RESET that carries a seed is an ERROR reply unless the sidecar was started
  with ``--ignore-reset-seeds`` (then it is served unseeded: episodes do not replay).
- the MuJoCo it simulates with is the one EnvPool bundles (:func:`bundled_mujoco_version`),
  not python-sim's ``mujoco`` package; the spec's ``info.versions.mujoco`` says which.

Episode ends keep the protocol's meaning: the STEP reply carries the true final observation,
and the sidecar resets ended envs at once (``reset(env_id=ended)``) for the next episode's
first observation, instead of EnvPool's own reset on the next step.
"""

from __future__ import annotations

import ctypes
import os
from math import isfinite
from typing import Any

import numpy as np

from . import protocol as P
from .server import EnvInfo, Server, StartupError, _one_line

# gymnasium ids EnvPool 1.2.5 serves under the same name and version, with parity tested.
ENV_IDS = ("Hopper-v5", "Walker2d-v5", "HalfCheetah-v5")
PIN = "1.2.5"


def bundled_mujoco_version() -> str | None:
    """The MuJoCo version EnvPool's gym-MuJoCo extension was built with (``mj_versionString``,
    which it exports), or None if it cannot be read."""
    try:
        import envpool

        so = os.path.join(os.path.dirname(envpool.__file__), "mujoco", "mujoco_gym_envpool.so")
        fn = ctypes.CDLL(so).mj_versionString
        fn.restype = ctypes.c_char_p
        v = fn()
        return v.decode() if v else None
    except (ImportError, OSError, AttributeError):
        return None


def check_env_id(env_id: str) -> None:
    if env_id in ENV_IDS:
        return
    hint = ""
    if env_id.startswith("ALE/"):
        hint = " (EnvPool's Atari ids have their own preprocessing, not gymnasium's AtariPreprocessing)"
    elif env_id.endswith(("-v4", "-v3", "-v2")):
        hint = " (EnvPool has older versions of some MuJoCo tasks, but anneal's experts and datasets are v5)"
    raise StartupError(
        f"--engine envpool serves only {', '.join(ENV_IDS)}, not '{env_id}'{hint}; use --engine gymnasium"
    )


def default_threads(num_envs: int) -> int:
    """min(N, the cores this process may use): EnvPool's threads when none are asked for."""
    try:
        cores = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cores = os.cpu_count() or 1
    return max(1, min(num_envs, cores))


def make_pool(env_id: str, num_envs: int, seed: int, env_kwargs: dict, threads: int = 0) -> Any:
    """One EnvPool instance of ``num_envs`` envs stepped by ``threads`` C++ threads (0:
    :func:`default_threads`); env ``i`` is seeded with ``seed + i``."""
    check_env_id(env_id)
    if env_kwargs:
        raise StartupError(
            f"--engine envpool takes no --env-kwargs (got {sorted(env_kwargs)}): EnvPool's config keys "
            f"are not gymnasium's kwargs and nothing is mapped; use --engine gymnasium"
        )
    try:
        import envpool
    except ImportError:
        raise StartupError(
            f"--engine envpool needs Python package 'envpool'; install with: pip install -e 'python-sim[envpool]' "
            f"(envpool=={PIN})"
        ) from None
    if envpool.__version__ != PIN:
        raise StartupError(f"--engine envpool is tested with envpool=={PIN}, found {envpool.__version__}")
    threads = threads or default_threads(num_envs)
    try:
        return envpool.make_gymnasium(env_id, num_envs=num_envs, batch_size=num_envs, num_threads=threads, seed=seed)
    except Exception as e:
        raise StartupError(f"envpool cannot create '{env_id}': {type(e).__name__}: {_one_line(e)}") from None


def env_info(env_id: str, pool: Any, num_envs: int) -> EnvInfo:
    info = EnvInfo(env_id, pool, num_envs, {})
    info.max_episode_steps = int(pool.config["max_episode_steps"])
    import envpool

    versions = info.info["versions"]
    versions["envpool"] = envpool.__version__
    # The MuJoCo that simulates these envs (EnvPool's own, linked into its extension).
    versions["mujoco"] = bundled_mujoco_version()
    info.info["engine"] = "envpool"
    info.info["envpool_num_threads"] = int(pool.config["num_threads"])
    return info


class EnvPoolServer(Server):
    """The sidecar's server with its N envs in one EnvPool instance."""

    def __init__(
        self,
        service: str,
        pool: Any,
        info: EnvInfo,
        seed: int,
        spin_us: float,
        allow_nonfinite: bool,
        ignore_reset_seeds: bool,
    ):
        super().__init__(service, [], info, seed, spin_us, allow_nonfinite)
        self.pool = pool
        self.ignore_reset_seeds = ignore_reset_seeds
        self.all_ids = np.arange(self.N, dtype=np.int32)
        lay = self.layout
        od = info.obs_dtype
        # The obs rows of a STEP reply are contiguous: one view, one copy per batch.
        self.obs_block = np.frombuffer(self.rsp, dtype=od, count=self.N * info.obs_len, offset=lay.obs_off).reshape(
            (self.N, *info.obs_shape)
        )

    @staticmethod
    def _in_order(ids: np.ndarray, want: np.ndarray, *arrays: np.ndarray) -> tuple[np.ndarray, ...]:
        """EnvPool's results in the order of ``want`` (it answers with ``info["env_id"]``)."""
        if np.array_equal(ids, want):
            return arrays
        if np.array_equal(np.sort(ids), np.sort(want)):
            pos = np.argsort(ids)[np.searchsorted(np.sort(ids), want)]
            return tuple(a[pos] for a in arrays)
        raise RuntimeError(f"EnvPool answered for envs {ids.tolist()}, asked {want.tolist()}")

    def handle_reset(self, msg: bytes, seq: int) -> None:
        try:
            indices, has_seed, seeds = P.decode_reset_request(msg, self.N)
        except P.ProtocolError as e:
            self.error(seq, e.code, e.message)
            return
        if has_seed.any() and not self.ignore_reset_seeds:
            j = int(np.flatnonzero(has_seed)[0])
            self.error(
                seq,
                P.ERR_BAD_RESET,
                f"env {int(indices[j])}: a seeded reset (seed {int(seeds[j])}) cannot be served by --engine envpool: "
                f"EnvPool seeds each env once, at creation (seed + i), and its resets take no seed. Per-episode "
                f"seeds (anneal collect and anneal eval record them so that episodes replay) need --engine "
                f"gymnasium; start the sidecar with --ignore-reset-seeds (PoolConfig::ignore_reset_seeds) to "
                f"reset unseeded instead",
            )
            return
        want = np.asarray(indices, dtype=np.int32)
        try:
            obs, info = self.pool.reset(want)
            (obs,) = self._in_order(np.asarray(info["env_id"]), want, obs)
        except Exception as e:
            self.needs_reset.update(want.tolist())
            self.error(seq, P.ERR_ENV_EXCEPTION, f"envs {want.tolist()}: reset raised {type(e).__name__}: {e}")
            return
        for i in want.tolist():
            self.ever_reset[i] = True
            self.needs_reset.discard(i)
        obs_out = np.empty((len(want), *self.info.obs_shape), dtype=self.info.obs_dtype)
        np.copyto(obs_out, obs)
        self.publish_bytes(P.encode_reset_reply(seq, indices, obs_out, self.info.obs_code))

    def make_step_handler(self):
        N = self.N
        step_body_len = self.step_body_len
        needs_reset = self.needs_reset
        step_error = self._step_error
        actions = self.actions
        check_finite = self.check_finite
        actions_flat = self.actions_flat
        zeros_f32 = self.zeros_f32
        pool_step = self.pool.step
        all_ids = self.all_ids
        in_order = self._in_order
        obs_block = self.obs_block
        rew, term, trunc = self.rew_view, self.term_view, self.trunc_view
        nend_view = self.nend_view
        step_total0 = self.step_total0
        reset_ended = self._reset_ended
        pack_header = self.pack_header
        rsp = self.rsp
        publish_rsp = self.publish_rsp
        error = self.error
        copyto = np.copyto
        flatnonzero = np.flatnonzero
        MAGIC, VERSION, OP_REPLY, HEADER_LEN = P.MAGIC, P.VERSION, P.OP_STEP | P.REPLY_BIT, P.HEADER_LEN
        ERR_ENV_EXCEPTION = P.ERR_ENV_EXCEPTION

        def handle_step(seq: int, count: int, body_len: int, idx: Any = None, op_reply: int = OP_REPLY) -> None:
            """STEP over all envs, or (``idx``: the active envs, increasing) STEP_SOME, which
            steps only those (EnvPool's ``step(actions, env_id)`` of a subset)."""
            if count != N or body_len != step_body_len or needs_reset:
                return step_error(seq, count, body_len)
            if check_finite and not isfinite(actions_flat.dot(zeros_f32)):
                return step_error(seq, count, body_len)
            ids = all_ids if idx is None else np.asarray(idx, dtype=np.int32)
            try:
                # EnvPool converts the f32 actions to its f64 action array (a copy).
                obs, r, te, tr, info = pool_step(actions if idx is None else actions[ids], ids)
                obs, r, te, tr = in_order(info["env_id"], ids, obs, r, te, tr)
            except Exception as e:
                needs_reset.update(range(N))
                return error(seq, ERR_ENV_EXCEPTION, f"envpool step raised {type(e).__name__}: {e}")
            ended: np.ndarray
            if idx is None:
                copyto(obs_block, obs)
                copyto(rew, r)
                copyto(term, te)
                copyto(trunc, tr)
                ended = flatnonzero(te | tr)
            else:
                obs_block[ids] = obs
                rew[ids] = r
                term[ids] = te
                trunc[ids] = tr
                ended = ids[flatnonzero(te | tr)]
            if ended.size == 0:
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

    def _reset_ended(self, seq: int, ended) -> int | None:
        lay = self.layout
        m = len(ended)
        self.nend_view[0] = m
        self.ended_view[:m] = ended
        off = lay.ended_off + 4 * m
        roff = lay.reset_obs_off(m)
        self.rsp[off:roff] = bytes(roff - off)
        want = np.asarray(ended, dtype=np.int32)
        try:
            obs, info = self.pool.reset(want)
            (obs,) = self._in_order(np.asarray(info["env_id"]), want, obs)
        except Exception as e:
            self.needs_reset.update(want.tolist())
            self.error(
                seq,
                P.ERR_ENV_EXCEPTION,
                f"envs {want.tolist()}: reset after the episode end raised {type(e).__name__}: {e}",
            )
            return None
        block = np.frombuffer(self.rsp, dtype=self.info.obs_dtype, count=m * self.info.obs_len, offset=roff)
        np.copyto(block.reshape((m, *self.info.obs_shape)), obs)
        return lay.total(m)

"""Per-operation costs of the sidecar's STEP path, measured one by one in this process:
``python -m anneal_sim.profile_hotpath [--env Hopper-v5] [--reps 200000]``.

A no-op round trip through the bridge is the sum of the Rust side's send and receive, the
hand-over between the two cores (shared-memory cache lines, or a wake-up when one side
sleeps), and the sidecar's Python: receiving the request, the STEP handler and publishing the
reply. This prints the Python part's pieces (median ns over ``--reps`` calls, on an iceoryx2
publish-subscribe pair inside this process, so no second core is involved), and the cost of
one env step with and without gymnasium's wrappers. docs/sim-bridge.md ("Where a round trip
goes") reads them beside the Rust side's round trip.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import sys
import time
from collections.abc import Callable

import numpy as np

from . import protocol as P


def _median_ns(fn: Callable[[], object], reps: int, batch: int = 100) -> float:
    """Median over ``reps // batch`` timings of ``batch`` calls each, per call."""
    now = time.perf_counter_ns
    out = []
    for _ in range(max(reps // batch, 5)):
        t0 = now()
        for _ in range(batch):
            fn()
        out.append((now() - t0) / batch)
    out.sort()
    return out[len(out) // 2]


def _iceoryx_ops(reps: int) -> dict[str, float]:
    import iceoryx2 as iox

    iox.set_log_level_from_env_or(iox.LogLevel.Error)
    node = iox.NodeBuilder.new().signal_handling_mode(iox.SignalHandlingMode.Disabled).create(iox.ServiceType.Ipc)
    name = f"anneal/profile-{os.getpid()}"
    svc = (
        node.service_builder(iox.ServiceName.new(f"{name}/rsp"))
        .publish_subscribe(iox.Slice[ctypes.c_uint8])
        .max_publishers(1)
        .max_subscribers(1)
        .history_size(0)
        .subscriber_max_buffer_size(4)
        .open_or_create()
    )
    evt = node.service_builder(iox.ServiceName.new(f"{name}/evt")).event().open_or_create()
    pub = (
        svc.publisher_builder()
        .initial_max_slice_len(4096)
        .allocation_strategy(iox.AllocationStrategy.PowerOfTwo)
        .create()
    )
    sub = svc.subscriber_builder().create()
    notifier = evt.notifier_builder().create()
    listener = evt.listener_builder().create()
    loan = getattr(pub, "__loan_slice_uninit", pub.loan_slice_uninit)
    assume = getattr(iox.SampleMutUninit, "__assume_init", lambda s: s.assume_init())
    buf = bytearray(96)
    addr = ctypes.addressof((ctypes.c_char * 96).from_buffer(buf))
    memmove = ctypes.memmove
    receive = sub.receive

    def publish() -> None:
        s = loan(96)
        memmove(s.payload_ptr, addr, 96)
        assume(s).send()

    def publish_receive() -> None:
        publish()
        s = receive()
        memmove(addr, s.payload_ptr, s.header.number_of_elements)
        del s

    out = {
        "receive() with nothing there (one spin-loop poll)": _median_ns(receive, reps),
        "os.sched_yield() (the spin loop's yield)": _median_ns(os.sched_yield, reps),
        "time.perf_counter_ns() (the spin loop's clock)": _median_ns(time.perf_counter_ns, reps),
        "publish 96 B (loan, memmove, send), then receive it and copy it out": _median_ns(publish_receive, reps),
    }
    notify = notifier.notify
    out["notify() while the listener's state is already 'notified' (no syscall)"] = _median_ns(notify, reps)

    def notify_and_drain() -> None:
        notify()
        listener.try_wait()

    out["notify() + the listener draining it (a datagram sent and read: two syscalls)"] = _median_ns(
        notify_and_drain, reps // 10
    )
    for o in (listener, notifier, sub, pub, evt, svc):
        try:
            o.delete()
        except Exception:
            pass
    return out


def _handler_ops(reps: int) -> dict[str, float]:
    """The STEP handler's fixed pieces for one env with a [4] f32 observation, 1-d action."""
    req = bytearray(P.HEADER_LEN + 4)
    rsp = bytearray(256)
    actions = np.frombuffer(req, dtype="<f4", count=1, offset=P.HEADER_LEN).reshape((1, 1))
    flat = actions.reshape(-1)
    zeros = np.zeros(1, np.float32)
    obs_view = np.frombuffer(rsp, dtype="<f4", count=4, offset=64)
    obs = np.zeros(4, np.float32)
    rew = np.frombuffer(rsp, dtype="<f8", count=1, offset=32)
    from math import isfinite

    P.HEADER.pack_into(req, 0, P.MAGIC, P.VERSION, P.OP_STEP, 1, 1, 4, 0)
    return {
        "HEADER.unpack_from (the request's header)": _median_ns(lambda: P.HEADER.unpack_from(req), reps),
        "finiteness check (dot with zeros, isfinite)": _median_ns(lambda: isfinite(flat.dot(zeros)), reps),
        "actions.copy()": _median_ns(actions.copy, reps),
        "np.copyto(obs view, obs)": _median_ns(lambda: np.copyto(obs_view, obs), reps),
        "reward, flags into the reply (3 numpy item writes)": _median_ns(
            lambda: (rew.__setitem__(0, 0.0), rew.__setitem__(0, 0.0), rew.__setitem__(0, 0.0)), reps
        ),
        "HEADER.pack_into (the reply's header)": _median_ns(
            lambda: P.HEADER.pack_into(rsp, 0, P.MAGIC, P.VERSION, P.OP_STEP | P.REPLY_BIT, 1, 1, 100, 0), reps
        ),
    }


def _env_ops(env_id: str, reps: int) -> dict[str, float]:
    import gymnasium

    from . import envs  # noqa: F401  (registers anneal/Noop-v0)

    out = {}
    makers = (
        ("as the sidecar makes it (env checker off)", lambda: gymnasium.make(env_id, disable_env_checker=True)),
        ("as the in-process peer makes it (env checker on)", lambda: gymnasium.make(env_id)),
    )
    for label, make in makers:
        env = make()
        env.reset(seed=0)
        a = env.action_space.sample()

        def step(env=env, a=a) -> None:
            _, _, te, tr, _ = env.step(a)
            if te or tr:
                env.reset()

        wrappers = []
        e = env
        while hasattr(e, "env"):
            wrappers.append(type(e).__name__)
            e = e.env
        out[f"{env_id} step, {label}: {' > '.join(wrappers) or 'no wrappers'}"] = _median_ns(step, reps, batch=20)
        raw = env.unwrapped
        raw.reset(seed=0)

        def raw_step(raw=raw, a=a) -> None:
            _, _, te, _, _ = raw.step(a)
            if te:
                raw.reset()

        out[f"{env_id} step, the unwrapped env"] = _median_ns(raw_step, reps, batch=20)
        sample = env.action_space.sample
        out[f"{env_id} action_space.sample() (the in-process peer's action)"] = _median_ns(sample, reps)
        env.close()
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m anneal_sim.profile_hotpath", description=__doc__.split("\n\n")[0])
    p.add_argument("--env", default="Hopper-v5", help="the env whose step is timed (default Hopper-v5)")
    p.add_argument("--reps", type=int, default=200_000, help="calls per figure (env steps: a tenth)")
    p.add_argument("--json", default=None, help="also write the figures here")
    a = p.parse_args(argv)
    if a.reps < 1000:
        p.error(f"--reps must be at least 1000, got {a.reps}")
    figures: dict[str, dict[str, float]] = {
        "iceoryx2 (Python binding)": _iceoryx_ops(a.reps),
        "STEP handler pieces": _handler_ops(a.reps),
        "env step": _env_ops(a.env, max(a.reps // 10, 1000)),
    }
    for group, rows in figures.items():
        print(f"\n{group}")
        for what, ns in rows.items():
            print(f"  {ns / 1000:8.2f} µs  {what}")
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"env": a.env, "reps": a.reps, "median_ns": figures}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())

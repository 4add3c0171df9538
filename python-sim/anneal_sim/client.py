"""A small reference client of the sidecar (PROTOCOL.md), used by the tests and for manual checks.

The real client is the Rust crate ``sim-bridge``; this one exists to test the server end to end
and to measure it from Python::

    proc = spawn("my-unique-name", "anneal/Counting-v0", num_envs=2, seed=10)
    with Client("my-unique-name", proc=proc) as c:
        spec = c.spec()
        idx, obs = c.reset([0, 1])
        rep = c.step(np.zeros((2, 1), np.float32))
        c.close()

``python -m anneal_sim.client bench --env anneal/Noop-v0 --iters 20000`` prints the round-trip
time of a STEP as JSON.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Sequence

import numpy as np

from . import protocol as P
from .server import READY_LINE


class SidecarError(RuntimeError):
    """The sidecar failed to start, died, or did not answer in time."""


class Sidecar:
    """A running ``python -m anneal_sim serve`` child process; its stderr is collected."""

    def __init__(self, proc: subprocess.Popen):
        self.proc = proc
        self._stderr: list[str] = []
        self._t = threading.Thread(target=self._drain, daemon=True)
        self._t.start()

    def _drain(self) -> None:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            self._stderr.append(line)

    @property
    def stderr(self) -> str:
        if self.proc.poll() is not None:
            self._t.join(timeout=0.5)
        return "".join(self._stderr)

    def poll(self) -> int | None:
        return self.proc.poll()

    def wait(self, timeout: float) -> int:
        return self.proc.wait(timeout=timeout)

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.kill()


def unique_service(prefix: str = "anneal-test") -> str:
    return f"{prefix}-{os.getpid()}-{uuid.uuid4().hex[:12]}"


def spawn(
    service: str,
    env_id: str,
    num_envs: int = 1,
    seed: int = 0,
    env_kwargs: dict | None = None,
    extra_args: Sequence[str] = (),
    python: str = sys.executable,
    ready_timeout: float = 60.0,
    env: dict | None = None,
) -> Sidecar:
    """Starts a sidecar and waits for its READY line; raises SidecarError if it exits first.

    ``env`` is the child's environment (default: this process's)."""
    cmd = [
        python,
        "-m",
        "anneal_sim",
        "serve",
        "--service",
        service,
        "--env",
        env_id,
        "--num-envs",
        str(num_envs),
        "--seed",
        str(seed),
    ]
    if env_kwargs:
        cmd += ["--env-kwargs", json.dumps(env_kwargs)]
    cmd += list(extra_args)
    proc = subprocess.Popen(
        cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env
    )
    car = Sidecar(proc)
    ready = threading.Event()

    def read_stdout():
        assert proc.stdout is not None
        for line in proc.stdout:
            if line.strip() == READY_LINE:
                ready.set()
        ready.set()  # EOF

    threading.Thread(target=read_stdout, daemon=True).start()
    if not ready.wait(ready_timeout) or proc.poll() is not None:
        status = proc.poll()
        car.kill()
        raise SidecarError(f"sidecar did not become ready (exit status {status}): {car.stderr.strip()}")
    return car


class Client:
    """Opens the four services of a ready sidecar and sends one request at a time."""

    def __init__(self, service: str, proc: Sidecar | None = None, timeout_s: float = 10.0, spin_us: float = 200.0):
        import iceoryx2 as iox

        iox.set_log_level_from_env_or(iox.LogLevel.Warn)
        self.iox = iox
        self.proc = proc
        self.timeout_s = timeout_s
        self.spin_ns = int(spin_us * 1000)
        self.seq = 0
        self._spec: P.Spec | None = None
        node = iox.NodeBuilder.new().signal_handling_mode(iox.SignalHandlingMode.Disabled).create(iox.ServiceType.Ipc)
        self.node = node

        def pubsub(suffix):
            return (
                node.service_builder(iox.ServiceName.new(f"{service}/{suffix}"))
                .publish_subscribe(iox.Slice[ctypes.c_uint8])
                .max_publishers(1)
                .max_subscribers(1)
                .history_size(0)
                .subscriber_max_buffer_size(4)
                .max_nodes(4)
                .open()
            )

        def event(suffix):
            return node.service_builder(iox.ServiceName.new(f"{service}/{suffix}")).event().open()

        self.req_svc = pubsub("req")
        self.rsp_svc = pubsub("rsp")
        self.req_evt = event("req-evt")
        self.rsp_evt = event("rsp-evt")
        self.pub = (
            self.req_svc.publisher_builder()
            .initial_max_slice_len(4096)
            .allocation_strategy(iox.AllocationStrategy.PowerOfTwo)
            .create()
        )
        self.sub = self.rsp_svc.subscriber_builder().create()
        self.notifier = self.req_evt.notifier_builder().create()
        self.listener = self.rsp_evt.listener_builder().create()
        self._timeout = iox.Duration.from_millis(100)

    # -- transport ----------------------------------------------------------------------------

    def next_seq(self) -> int:
        self.seq = (self.seq + 1) & 0xFFFFFFFF
        return self.seq

    def send(self, msg: bytes) -> None:
        s = self.pub.loan_slice_uninit(len(msg))
        ctypes.memmove(s.payload_ptr, msg, len(msg))
        s.assume_init().send()
        self.notifier.notify()

    def receive(self, seq: int | None) -> bytes:
        """Waits for the reply with ``seq`` (any reply if None) and returns its bytes."""
        receive = self.sub.receive
        deadline = time.monotonic() + self.timeout_s
        spin_end = time.perf_counter_ns() + self.spin_ns
        while True:
            sample = receive()
            if sample is None:
                if time.perf_counter_ns() < spin_end:
                    os.sched_yield()
                    continue
                self.listener.timed_wait(self._timeout)
                sample = receive()
                if sample is None:
                    if self.proc is not None and self.proc.poll() is not None:
                        raise SidecarError(f"sidecar exited with status {self.proc.poll()}: {self.proc.stderr.strip()}")
                    if time.monotonic() > deadline:
                        raise SidecarError(f"no reply within {self.timeout_s} s")
                    continue
            n = sample.header.number_of_elements
            data = bytes((ctypes.c_uint8 * n).from_address(sample.payload_ptr))
            del sample
            if seq is None or P.peek_seq(data) == seq:
                return data

    def request(self, msg: bytes) -> bytes:
        self.send(msg)
        return self.receive(P.peek_seq(msg))

    # -- ops ----------------------------------------------------------------------------------

    def spec(self) -> P.Spec:
        self._spec = P.decode_spec_reply(self.request(P.encode_spec_request(self.next_seq())))
        return self._spec

    def reset(self, indices: Sequence[int], seeds: Sequence[int | None] | None = None):
        spec = self._spec or self.spec()
        if seeds is None:
            seeds = [None] * len(indices)
        msg = P.encode_reset_request(self.next_seq(), indices, seeds)
        return P.decode_reset_reply(self.request(msg), spec)

    def step(self, actions) -> P.StepReply:
        spec = self._spec or self.spec()
        msg = P.encode_step_request(self.next_seq(), actions, spec)
        return P.decode_step_reply(self.request(msg), spec)

    def step_some(self, actions, active) -> P.StepReply:
        """STEP_SOME: only the envs with ``active[i]`` true step; the others are held."""
        spec = self._spec or self.spec()
        msg = P.encode_step_some_request(self.next_seq(), actions, active, spec)
        return P.decode_step_reply(self.request(msg), spec, P.OP_STEP_SOME)

    def close(self) -> None:
        P.expect_reply(self.request(P.encode_close_request(self.next_seq())), P.OP_CLOSE)

    def delete(self) -> None:
        for name in ("pub", "sub", "notifier", "listener", "req_svc", "rsp_svc", "req_evt", "rsp_evt", "node"):
            obj = self.__dict__.pop(name, None)
            if obj is not None and hasattr(obj, "delete"):
                obj.delete()
            del obj

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.delete()


# --- manual measurement ----------------------------------------------------------------------


def _bench(args) -> dict:
    service = unique_service("anneal-bench")
    extra = ["--spin-us", str(args.spin_us)]
    car = spawn(service, args.env, args.num_envs, 0, json.loads(args.env_kwargs) if args.env_kwargs else None, extra)
    try:
        with Client(service, proc=car, spin_us=args.spin_us) as c:
            spec = c.spec()
            c.reset(list(range(args.num_envs)))
            rng = np.random.default_rng(0)
            if spec.act_kind == P.ACT_BOX:
                lo = np.clip(spec.act_low, -1, 1).reshape(spec.act_shape)
                hi = np.clip(spec.act_high, -1, 1).reshape(spec.act_shape)
                make = lambda: rng.uniform(lo, hi, (args.num_envs,) + spec.act_shape).astype(np.float32)  # noqa: E731
            else:
                make = lambda: rng.integers(spec.act_start, spec.act_start + spec.act_n, args.num_envs)  # noqa: E731
            acts = [make() for _ in range(64)]
            msgs = [P.encode_step_request(0, a, spec) for a in acts]
            times = np.empty(args.iters, dtype=np.float64)
            seq_pack = P._U32.pack_into
            for it in range(args.warmup + args.iters):
                m = bytearray(msgs[it % 64])
                seq = c.next_seq()
                seq_pack(m, 8, seq)
                t0 = time.perf_counter_ns()
                c.send(bytes(m))
                rep = c.receive(seq)
                t1 = time.perf_counter_ns()
                if it >= args.warmup:
                    times[it - args.warmup] = (t1 - t0) / 1000.0
            P.expect_reply(rep, P.OP_STEP)
            c.close()
        car.wait(10)
    finally:
        car.kill()
    total_s = times.sum() / 1e6
    return {
        "env": args.env,
        "num_envs": args.num_envs,
        "iters": args.iters,
        "p50_us": float(np.percentile(times, 50)),
        "p99_us": float(np.percentile(times, 99)),
        "mean_us": float(times.mean()),
        "env_steps_per_s": args.iters * args.num_envs / total_s,
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m anneal_sim.client")
    sub = p.add_subparsers(dest="command", required=True)
    b = sub.add_parser("bench", help="round-trip time of STEP through a fresh sidecar")
    b.add_argument("--env", default="anneal/Noop-v0")
    b.add_argument("--num-envs", type=int, default=1)
    b.add_argument("--env-kwargs", default=None)
    b.add_argument("--iters", type=int, default=20000)
    b.add_argument("--warmup", type=int, default=1000)
    b.add_argument("--spin-us", type=float, default=200.0)
    args = p.parse_args(argv)
    print(json.dumps(_bench(args)))
    return 0


if __name__ == "__main__":
    sys.exit(main())

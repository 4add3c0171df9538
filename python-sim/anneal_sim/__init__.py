"""anneal_sim: the Python sidecar of anneal's sim-bridge.

Serves gymnasium envs to the Rust side over iceoryx2 shared memory, following
``sim-bridge/PROTOCOL.md``. Run it as ``python -m anneal_sim serve ...``.

- :mod:`anneal_sim.protocol`: the wire format (pure functions, no transport).
- :mod:`anneal_sim.server`: the iceoryx2 server loop.
- :mod:`anneal_sim.envs`: the built-in envs ``anneal/Noop-v0`` and ``anneal/Counting-v0``.
- :mod:`anneal_sim.client`: a small reference client (used by the tests).
- :mod:`anneal_sim.bench_peers`: the plain-Python peers the Rust benchmarks compare against.
"""

__version__ = "0.1.0"

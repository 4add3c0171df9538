"""``python -m anneal_sim serve ...``: the sidecar's command line (PROTOCOL.md, "Transport")."""

from __future__ import annotations

import argparse
import sys

# Module name -> the distribution that provides it (all are dependencies of python-sim).
_PACKAGES = {"iceoryx2": "iceoryx2", "gymnasium": "gymnasium", "numpy": "numpy", "mujoco": "mujoco", "ale_py": "ale-py"}


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one `error:` line, no usage block (PROTOCOL.md)
        sys.stderr.write(f"error: {message} (see: python -m anneal_sim serve --help)\n")
        sys.exit(2)


def _parser() -> argparse.ArgumentParser:
    p = _Parser(prog="python -m anneal_sim", description="anneal sim-bridge sidecar")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)
    s = sub.add_parser("serve", help="serve N gymnasium envs over iceoryx2")
    s.add_argument("--service", required=True, help="service name prefix (NAME/req, NAME/rsp, ...)")
    s.add_argument("--env", required=True, help="gymnasium env id, e.g. Hopper-v5 or ALE/Pong-v5")
    s.add_argument("--num-envs", type=int, required=True, help="number of envs served")
    s.add_argument("--seed", type=int, required=True, help="env i's first unseeded reset uses seed + i")
    s.add_argument("--env-kwargs", default=None, help="JSON object of kwargs for gymnasium.make")
    s.add_argument(
        "--import",
        dest="imports",
        action="append",
        default=[],
        metavar="MODULE",
        help="import MODULE first (it registers envs); repeatable",
    )
    s.add_argument(
        "--spin-us",
        type=float,
        default=200.0,
        help="poll for a request this long before blocking on the event (default 200)",
    )
    s.add_argument("--allow-nonfinite", action="store_true", help="accept NaN/inf Box actions")
    s.add_argument(
        "--engine",
        choices=("gymnasium", "envpool"),
        default="gymnasium",
        help="gymnasium (default, the reference) or envpool: one EnvPool instance steps all N envs "
        "(Hopper-v5, Walker2d-v5, HalfCheetah-v5 only; its resets take no seed)",
    )
    s.add_argument(
        "--engine-threads",
        type=int,
        default=0,
        help="with --engine envpool: its C++ threads (default 0: min(N, the cores this process may use))",
    )
    s.add_argument(
        "--ignore-reset-seeds",
        action="store_true",
        help="with --engine envpool: serve seeded RESETs unseeded instead of refusing them (episodes do not replay)",
    )
    return p


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    try:
        from . import server
    except ImportError as e:
        return _missing(e)
    try:
        return server.serve(args)
    except server.StartupError as e:
        sys.stderr.write(f"error: {e}\n")
        sys.stderr.flush()
        return 2
    except ImportError as e:
        return _missing(e)


def _missing(e: ImportError) -> int:
    mod = (getattr(e, "name", None) or "").split(".")[0]
    if mod in _PACKAGES:
        sys.stderr.write(
            f"error: Python package '{_PACKAGES[mod]}' is missing; install with: pip install -e python-sim\n"
        )
    else:
        sys.stderr.write(
            f"error: cannot import a required module ({' '.join(str(e).split())}); "
            f"install with: pip install -e python-sim\n"
        )
    return 2


if __name__ == "__main__":
    sys.exit(main())

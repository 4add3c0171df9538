"""The report's rule, seed by seed, from the committed runs' eval.json and selection.json:
``python3 docs/results/mujoco-paper-schedule/rule.py [OURS_METHOD ...]`` (default ``ours``).

For each seed: the stopping rule's pick of Ours (selection.json's ``selected_update``, scored
from its eval.json), BC's final policy, the final policy of every Constant τ present, and the
best checkpoint of Ours' own run: the cloning run's checkpoints followed by the fork's (and,
apart, the best after J). Prints a markdown table and each part of the rule, then each τ0's
picks and "Ours as the paper reports it": the τ0 with the best mean pick (a hindsight choice). Standard library
only; every score is a mean over the same 100 evaluation episodes.
"""

from __future__ import annotations

import json
import pathlib
import statistics
import sys

RUNS = pathlib.Path(__file__).resolve().parent / "runs" / "Hopper-v5-a0.6"
SEEDS = (0, 1, 2)
CONSTANTS = {"constant10": "10", "constant1": "1", "constant0.1": "0.1"}
TAU0 = {"ours": "100", "ours-tau1000": "1000", "ours-tau10000": "10000"}


def scores(method: str, seed: int) -> dict[int, float] | None:
    p = RUNS / f"{method}-s{seed}" / "eval.json"
    if not p.exists():
        return None
    return {c["update"]: c["mean"] for c in json.loads(p.read_text())["checkpoints"]}


def final(method: str, seed: int) -> float | None:
    s = scores(method, seed)
    return None if s is None else s[max(s)]


def main(ours_methods: list[str]) -> int:
    consts = {m: [final(m, k) for k in SEEDS] for m in CONSTANTS}
    consts = {m: v for m, v in consts.items() if all(x is not None for x in v)}
    best_const = (
        max(consts, key=lambda m: statistics.mean(consts[m])) if consts else None
    )
    for m, v in consts.items():
        print(
            f"Constant τ = {CONSTANTS[m]}: finals {[round(x) for x in v]}, mean {statistics.mean(v):.0f}"
        )
    bc = [final("bc", k) for k in SEEDS]
    print(f"BC finals: {[None if x is None else round(x) for x in bc]}")
    for ours in ours_methods:
        print(f"\n### {ours}\n")
        bc_col = "BC final"
        c_col = (
            f"Constant τ = {CONSTANTS[best_const]} final"
            if best_const
            else "best Constant τ final"
        )
        print(
            f"| seed | pick (update) | {bc_col} | {c_col} | best of its run (update) | best after J (update) "
            "| 1. > BC | 2. > Constant | 3. within 10 % |"
        )
        print("|---:|---|---:|---:|---|---|---|---|---|")
        for k in SEEDS:
            s = scores(ours, k)
            if s is None:
                print(f"| {k} | not run yet | | | | | | | |")
                continue
            sel = json.loads((RUNS / f"{ours}-s{k}" / "selection.json").read_text())[
                "selected_update"
            ]
            pick = s[sel]
            clone = scores("clone", k) or {}
            whole = {**clone, **s}
            bu = max(whole, key=whole.get)
            au = max(s, key=s.get)
            b, c = bc[k], (consts[best_const][k] if best_const else None)

            def part(x: float | None, pick: float = pick) -> str:
                return "?" if x is None else ("holds" if pick > x else "**fails**")

            gap = 1 - pick / whole[bu]
            p3 = "holds" if gap <= 0.10 else "**fails**"
            fmt = lambda x: "?" if x is None else f"{x:.0f}"
            print(
                f"| {k} | {pick:.0f} (u{sel}) | {fmt(b)} | {fmt(c)} | {whole[bu]:.0f} (u{bu}) | {s[au]:.0f} (u{au}) "
                f"| {part(b)} | {part(c)} | {p3} ({gap:.1%}) |"
            )
    hindsight()
    return 0


def pick_of(method: str, seed: int) -> float | None:
    s = scores(method, seed)
    if s is None:
        return None
    sel = json.loads((RUNS / f"{method}-s{seed}" / "selection.json").read_text())[
        "selected_update"
    ]
    return s[sel]


def hindsight() -> None:
    """ "Ours as the paper reports it": the τ0 with the best mean pick over seeds."""
    picks = {m: [pick_of(m, k) for k in SEEDS] for m in TAU0}
    done = {m: v for m, v in picks.items() if all(x is not None for x in v)}
    print()
    for m, v in picks.items():
        got = [round(x) for x in v if x is not None]
        mean = f", mean {statistics.mean(v):.1f}" if m in done else ""
        print(f"τ0 = {TAU0[m]}: picks {got} ({len(got)} of {len(SEEDS)} seeds){mean}")
    if len(done) < len(TAU0):
        missing = ", ".join(TAU0[m] for m in TAU0 if m not in done)
        print(
            f"Ours as the paper reports it: not yet (τ0 = {missing} has seeds to run)"
        )
        return
    best = max(done, key=lambda m: statistics.mean(done[m]))
    print(
        f"Ours as the paper reports it (a hindsight choice): τ0 = {TAU0[best]}, `rule.py {best}`"
    )


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:] or ["ours"]))

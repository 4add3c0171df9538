"""The policy-class report's rule and per-seed table, from the committed runs' eval.json and
selection.json and the d3rlpy reference's JSON: ``python3 docs/results/policy-class/rule.py``.

For each seed: Ours-MLP's stopping-rule pick (selection.json's ``selected_update``, scored from
its eval.json), the final policy of every BC row and of Constant τ = 10 (MLP), d3rlpy's own BC
(``d3rlpy-bc/sSEED.json``, ``scripts/peers/d3rlpy_bc.py``) and each run's best checkpoint in
hindsight. The rule (written before the runs, issue 42): Ours-MLP's pick beats BC-MLP with the
better of the two objectives (the one with the higher mean final over seeds), in every seed.
Standard library only; every score is a mean over the same 100 evaluation episodes.
"""

from __future__ import annotations

import json
import pathlib
import statistics
import sys

HERE = pathlib.Path(__file__).resolve().parent
RUNS = HERE / "runs" / "Hopper-v5-a0.6"
SEEDS = (0, 1, 2)
ROWS = {
    "bc-mle": "BC (MLE), linear π",
    "bc-mse": "BC (MSE, tanh), linear π",
    "bc-mle-mlp": "BC (MLE), MLP π",
    "bc-mse-mlp": "BC (MSE, tanh), MLP π",
    "constant10-mlp": "Constant τ = 10, MLP π",
    "ours-mlp": "Ours, MLP π (its pick)",
}


def scores(method: str, seed: int) -> dict[int, float] | None:
    p = RUNS / f"{method}-s{seed}" / "eval.json"
    if not p.exists():
        return None
    return {c["update"]: c["mean"] for c in json.loads(p.read_text())["checkpoints"]}


def answer(method: str, seed: int) -> float | None:
    """Ours' pick; every other method's final policy."""
    s = scores(method, seed)
    if s is None:
        return None
    if method.startswith("ours"):
        sel = json.loads((RUNS / f"{method}-s{seed}" / "selection.json").read_text())[
            "selected_update"
        ]
        return s[sel]
    return s[max(s)]


def d3rlpy_final(seed: int) -> float | None:
    p = HERE / "d3rlpy-bc" / f"s{seed}.json"
    if not p.exists():
        return None
    return json.loads(p.read_text())["final"]["mean"]


def fmt(x: float | None) -> str:
    return "not run yet" if x is None else f"{x:.1f}"


def main() -> int:
    print(
        "| method | seed 0 | seed 1 | seed 2 | mean | best checkpoint of each run (seeds 0, 1, 2) |"
    )
    print("|---|---:|---:|---:|---:|---|")
    answers: dict[str, list[float | None]] = {}
    for m, label in ROWS.items():
        v = [answer(m, k) for k in SEEDS]
        answers[m] = v
        best = []
        for k in SEEDS:
            s = scores(m, k)
            best.append(
                "-" if s is None else f"{max(s.values()):.0f} (u{max(s, key=s.get)})"
            )
        mean = statistics.mean(v) if all(x is not None for x in v) else None
        print(
            f"| {label} | {' | '.join(fmt(x) for x in v)} | {fmt(mean)} | {', '.join(best)} |"
        )
    d3 = [d3rlpy_final(k) for k in SEEDS]
    d3m = statistics.mean(d3) if all(x is not None for x in d3) else None
    print(
        f"| d3rlpy 2.8.1 BC (its defaults; final) | {' | '.join(fmt(x) for x in d3)} | {fmt(d3m)} | - |"
    )

    bcs = {m: answers[m] for m in ("bc-mle-mlp", "bc-mse-mlp")}
    ours = answers["ours-mlp"]
    if any(x is None for v in [ours, *bcs.values()] for x in v):
        print(
            "\nThe rule needs both BC-MLP rows and Ours-MLP on every seed: not all have run."
        )
        return 0
    better = max(bcs, key=lambda m: statistics.mean(bcs[m]))
    print(f"\nThe better BC-MLP objective (higher mean final): {ROWS[better]}\n")
    print(f"| seed | Ours-MLP's pick | {ROWS[better]} final | the rule |")
    print("|---:|---:|---:|---|")
    holds = True
    for k in SEEDS:
        ok = ours[k] > bcs[better][k]
        holds &= ok
        print(
            f"| {k} | {ours[k]:.1f} | {bcs[better][k]:.1f} | {'holds' if ok else '**fails**'} |"
        )
    print(f"\nThe rule {'holds in every seed' if holds else 'fails'}.")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Dataset interchange between anneal and the HDF5 layouts of D4RL and Minari (h5py, minari).

The Rust side never links HDF5: it hands a plain *interchange directory* to this module and
reads one back. The directory holds numpy ``.npy`` files, row ``i`` being one transition:

- ``observations.npy`` (n, obs_dim) float32, ``next_observations.npy`` (n, obs_dim) float32
- ``actions.npy`` (n, act_dim) float32, ``rewards.npy`` (n,) float64
- ``terminals.npy`` (n,) uint8, ``timeouts.npy`` (n,) uint8
- ``episodes.json``: ``{"env_id", "source", "anneal_meta", "episodes": [{"start", "len",
  "complete", "id", "seed"}]}`` (``anneal_meta``: anneal's own metadata, or null)
- optional ``behavior_mean.npy`` / ``behavior_log_std.npy`` (n, act_dim) float32: β at each
  state, when known. In a Minari dataset they travel as the episodes' ``infos``, the episode
  seeds as the episodes' ``seed``, and anneal's metadata and episode ids as JSON in the
  dataset ``description``, so ours → Minari → ours loses nothing.

Commands (``python -m anneal_sim.interchange CMD ...``):

- ``d4rl-to-npy FILE.hdf5 OUTDIR [--env ID]``: D4RL layout (``observations``, ``actions``,
  ``rewards``, ``terminals``, ``timeouts``, optional ``next_observations``). Episodes end at a
  terminal or a timeout. Without ``next_observations``, ``s'`` is the next row within an
  episode; a timeout's ``s'`` is then unknown (the next row is the next episode's start), so
  that transition is dropped, as D4RL's own ``qlearning_dataset`` does; a terminal's ``s'``
  is never bootstrapped from and is set to ``s``.
- ``minari-to-npy DIR OUTDIR``: a local Minari dataset directory (``data/main_data.hdf5``
  with ``episode_*`` groups, and ``data/metadata.json``), read with h5py.
- ``npy-to-minari INDIR DATASET_ID [--root DIR]``: writes a Minari dataset with
  ``minari.create_dataset_from_buffers`` (so ``minari.load_dataset(DATASET_ID)`` opens it,
  with ``MINARI_DATASETS_PATH=DIR`` when ``--root`` is given).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np


def _fail(msg: str) -> int:
    print(f"error: {msg}", file=sys.stderr)
    return 2


def _write_dir(
    out: Path, obs, nxt, act, rew, term, tout, episodes, env_id, source, anneal_meta=None, extra=None
) -> None:
    out.mkdir(parents=True, exist_ok=True)
    np.save(out / "observations.npy", np.ascontiguousarray(obs, dtype=np.float32))
    np.save(out / "next_observations.npy", np.ascontiguousarray(nxt, dtype=np.float32))
    np.save(out / "actions.npy", np.ascontiguousarray(act, dtype=np.float32))
    np.save(out / "rewards.npy", np.ascontiguousarray(rew, dtype=np.float64))
    np.save(out / "terminals.npy", np.ascontiguousarray(term, dtype=np.uint8))
    np.save(out / "timeouts.npy", np.ascontiguousarray(tout, dtype=np.uint8))
    for name, arr in (extra or {}).items():
        np.save(out / f"{name}.npy", np.ascontiguousarray(arr, dtype=np.float32))
    with open(out / "episodes.json", "w") as f:
        json.dump({"env_id": env_id, "source": source, "anneal_meta": anneal_meta, "episodes": episodes}, f)


def _2d(a):
    a = np.asarray(a)
    return a.reshape(a.shape[0], -1)


def d4rl_to_npy(path: str, out: str, env_id: str | None) -> int:
    import h5py

    with h5py.File(path, "r") as f:
        missing = [k for k in ("observations", "actions", "rewards", "terminals", "timeouts") if k not in f]
        if missing:
            return _fail(f"{path} is not a D4RL-layout file: missing dataset(s) {missing}")
        obs = _2d(f["observations"][()]).astype(np.float32)
        act = _2d(f["actions"][()]).astype(np.float32)
        rew = np.asarray(f["rewards"][()], dtype=np.float64).reshape(-1)
        term = np.asarray(f["terminals"][()]).reshape(-1).astype(bool)
        tout = np.asarray(f["timeouts"][()]).reshape(-1).astype(bool)
        nxt = _2d(f["next_observations"][()]).astype(np.float32) if "next_observations" in f else None
        if env_id is None:
            env_id = f.attrs.get("env_id", f.attrs.get("env_name", "unknown"))
            env_id = env_id.decode() if isinstance(env_id, bytes) else str(env_id)
    n = len(rew)
    for name, a in (("observations", obs), ("actions", act), ("terminals", term), ("timeouts", tout)):
        if len(a) != n:
            return _fail(f"{path}: {name} has {len(a)} rows, rewards has {n}")
    # Episodes: rows up to and including each terminal or timeout.
    ends = np.nonzero(term | tout)[0].tolist()
    spans = []
    s = 0
    for e in ends:
        spans.append((s, e, True))
        s = e + 1
    if s < n:
        spans.append((s, n - 1, False))
    rows: list[np.ndarray] = []
    nxt_rows: list[np.ndarray] = []
    flags_term: list[np.ndarray] = []
    flags_tout: list[np.ndarray] = []
    episodes: list[dict] = []
    dropped = 0
    for s, e, ended in spans:
        idx = np.arange(s, e + 1)
        if nxt is not None:
            nx = nxt[idx]
            te, to = term[idx], tout[idx]
        else:
            # s' is the next row inside the episode; at the end it is unknown unless terminal
            nx = np.empty((len(idx), obs.shape[1]), dtype=np.float32)
            nx[:-1] = obs[idx[1:]]
            te, to = term[idx].copy(), tout[idx].copy()
            if ended and term[e]:
                nx[-1] = obs[e]  # never bootstrapped from
            else:
                # a timeout (or the file's last row): its s' is the next episode's start (or
                # absent); drop it, and the row before it ends the episode by truncation
                idx, nx, te, to = idx[:-1], nx[:-1], te[:-1], to[:-1]
                dropped += 1
                if ended and len(idx):
                    to[-1] = True
        if len(idx) == 0:
            continue
        episodes.append(
            {
                "start": sum(len(r) for r in rows),
                "len": len(idx),
                "complete": bool(ended),
                "id": len(episodes),
                "seed": None,
            }
        )
        rows.append(idx)
        nxt_rows.append(nx)
        flags_term.append(te)
        flags_tout.append(to)
    idx = np.concatenate(rows)
    obs, act, rew = obs[idx], act[idx], rew[idx]
    nxt = np.concatenate(nxt_rows)
    term, tout = np.concatenate(flags_term), np.concatenate(flags_tout)
    how = "with next_observations" if dropped == 0 else f"no next_observations: {dropped} rows dropped"
    source = f"d4rl import {path} ({how})"
    _write_dir(Path(out), obs, nxt, act, rew, term, tout, episodes, env_id, source)
    return 0


def minari_to_npy(path: str, out: str) -> int:
    import h5py

    root = Path(path)
    data = root / "data" if (root / "data" / "main_data.hdf5").exists() else root
    h5 = data / "main_data.hdf5"
    if not h5.exists():
        return _fail(f"{path}: no main_data.hdf5 (expected a local Minari dataset directory)")
    env_id = "unknown"
    anneal_meta, episode_ids, cut = None, None, set()
    meta_path = data / "metadata.json"
    if meta_path.exists():
        meta = json.loads(meta_path.read_text())
        try:
            desc = json.loads(meta.get("description") or "")
            if isinstance(desc, dict):
                anneal_meta = desc.get("anneal_meta")
                episode_ids = desc.get("episode_ids")
                cut = set(desc.get("cut_episodes") or [])
        except (json.JSONDecodeError, TypeError):
            pass
        spec = meta.get("env_spec")
        if isinstance(spec, str):
            try:
                spec = json.loads(spec)
            except json.JSONDecodeError:
                spec = None
        if isinstance(spec, dict):
            env_id = spec.get("id", env_id)
    cols: dict[str, list[np.ndarray]] = {k: [] for k in ("obs", "nxt", "act", "rew", "term", "tout")}
    extra: dict[str, list[np.ndarray] | None] = {"behavior_mean": [], "behavior_log_std": []}
    episodes, start = [], 0
    with h5py.File(h5, "r") as f:
        names = sorted((k for k in f.keys() if k.startswith("episode_")), key=lambda k: int(k.split("_")[1]))
        if not names:
            return _fail(f"{h5} has no episode_* groups")
        for k in names:
            g = f[k]
            o = _2d(g["observations"][()]).astype(np.float32)
            a = _2d(g["actions"][()]).astype(np.float32)
            t = len(a)
            if len(o) != t + 1:
                return _fail(f"{h5}/{k}: {len(o)} observations for {t} actions (expected {t + 1})")
            te = np.asarray(g["terminations"][()]).astype(bool)
            tr = np.asarray(g["truncations"][()]).astype(bool)
            cols["obs"].append(o[:-1])
            cols["nxt"].append(o[1:])
            cols["act"].append(a)
            cols["rew"].append(np.asarray(g["rewards"][()], dtype=np.float64))
            cols["term"].append(te)
            cols["tout"].append(tr)
            seed = g.attrs.get("seed")
            index = int(k.split("_")[1])
            ep_id = index
            if episode_ids is not None and ep_id < len(episode_ids):
                ep_id = int(episode_ids[ep_id])
            episodes.append(
                {
                    "start": start,
                    "len": t,
                    # cut by the end of collection: ends truncated, but is not complete
                    "complete": bool(t and (te[-1] or tr[-1])) and index not in cut,
                    "id": ep_id,
                    "seed": None if seed is None else int(seed),
                }
            )
            for name in extra:
                ex = extra[name]
                if ex is not None and "infos" in g and name in g["infos"]:
                    ex.append(np.asarray(g["infos"][name][()], dtype=np.float32).reshape(t, -1))
                else:
                    extra[name] = None
            start += t
    cat = {k: np.concatenate(v) for k, v in cols.items()}
    extra_cat = {k: np.concatenate(v) for k, v in extra.items() if v}
    source = (anneal_meta or {}).get("source") or f"minari import {path}"
    _write_dir(
        Path(out),
        cat["obs"],
        cat["nxt"],
        cat["act"],
        cat["rew"],
        cat["term"],
        cat["tout"],
        episodes,
        env_id,
        source,
        anneal_meta,
        extra_cat,
    )
    return 0


def npy_to_minari(indir: str, dataset_id: str, root: str | None) -> int:
    if root:
        os.environ["MINARI_DATASETS_PATH"] = root
    import gymnasium as gym
    import minari

    d = Path(indir)
    obs = np.load(d / "observations.npy")
    nxt = np.load(d / "next_observations.npy")
    act = np.load(d / "actions.npy")
    rew = np.load(d / "rewards.npy")
    term = np.load(d / "terminals.npy").astype(bool)
    tout = np.load(d / "timeouts.npy").astype(bool)
    meta = json.loads((d / "episodes.json").read_text())
    extra = {k: np.load(d / f"{k}.npy") for k in ("behavior_mean", "behavior_log_std") if (d / f"{k}.npy").exists()}
    buffers = []
    for ep in meta["episodes"]:
        s, n = ep["start"], ep["len"]
        buffers.append(
            {
                "seed": ep.get("seed"),
                "observations": np.concatenate([obs[s : s + n], nxt[s + n - 1 : s + n]]),
                "actions": act[s : s + n],
                "rewards": rew[s : s + n],
                "terminations": term[s : s + n],
                "truncations": tout[s : s + n],
                "infos": {k: v[s : s + n] for k, v in extra.items()},
            }
        )
    env_id = meta.get("env_id")
    obs_space: gym.Space = gym.spaces.Box(-np.inf, np.inf, obs.shape[1:], np.float32)
    act_space: gym.Space = gym.spaces.Box(-np.inf, np.inf, act.shape[1:], np.float32)
    if "error" in str(env_id) or not env_id:
        env_id = None
    try:
        from gymnasium.envs.registration import spec as gym_spec

        import anneal_sim.envs  # noqa: F401  (registers anneal's envs)

        env = gym_spec(env_id) if env_id else None
        if env is not None:
            made = gym.make(env_id)
            obs_space, act_space = made.observation_space, made.action_space
            made.close()
    except Exception:
        env = None
    from minari.data_collector import EpisodeBuffer
    from minari.dataset.episode_data import EpisodeData  # noqa: F401  (import check)

    episode_buffers = [
        EpisodeBuffer(
            id=k,
            seed=b["seed"],
            observations=b["observations"],
            actions=b["actions"],
            rewards=b["rewards"],
            terminations=b["terminations"],
            truncations=b["truncations"],
            infos=b["infos"],
        )
        for k, b in enumerate(buffers)
    ]
    minari.create_dataset_from_buffers(
        dataset_id=dataset_id,
        buffer=episode_buffers,
        env=env,
        algorithm_name="anneal collect",
        observation_space=obs_space,
        action_space=act_space,
        description=json.dumps(
            {
                "exported_by": "anneal",
                "source": meta.get("source"),
                "anneal_meta": meta.get("anneal_meta"),
                "episode_ids": [ep.get("id", k) for k, ep in enumerate(meta["episodes"])],
                # indices of the episodes cut off by the end of collection (they end truncated)
                "cut_episodes": [k for k, ep in enumerate(meta["episodes"]) if not ep.get("complete", True)],
            }
        ),
        data_format="hdf5",
    )
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m anneal_sim.interchange")
    sub = p.add_subparsers(dest="cmd", required=True)
    a = sub.add_parser("d4rl-to-npy")
    a.add_argument("file")
    a.add_argument("out")
    a.add_argument("--env", default=None)
    b = sub.add_parser("minari-to-npy")
    b.add_argument("path")
    b.add_argument("out")
    c = sub.add_parser("npy-to-minari")
    c.add_argument("indir")
    c.add_argument("dataset_id")
    c.add_argument("--root", default=None)
    args = p.parse_args(argv)
    try:
        if args.cmd == "d4rl-to-npy":
            return d4rl_to_npy(args.file, args.out, args.env)
        if args.cmd == "minari-to-npy":
            return minari_to_npy(args.path, args.out)
        return npy_to_minari(args.indir, args.dataset_id, args.root)
    except ImportError as e:
        return _fail(f"Python package missing for interchange ({e.name}); install with: pip install -e python-sim")
    except (OSError, KeyError, ValueError) as e:
        return _fail(f"{type(e).__name__}: {e}")


if __name__ == "__main__":
    sys.exit(main())

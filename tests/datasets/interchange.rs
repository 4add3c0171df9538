//! Interchange with the real h5py and minari packages: ours → Minari → ours is lossless, and
//! D4RL-layout files import with the right counts, terminals and timeouts.

use crate::util::datasets as common;

use anneal_datasets::interchange::{export_minari, import_d4rl, import_minari};
use std::process::Command;

fn python(script: &str, env: &[(&str, &std::path::Path)]) -> String {
    let mut c = Command::new(sim_bridge::default_python());
    c.args(["-c", script]);
    for (k, v) in env {
        c.env(k, v);
    }
    let out = c.output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

#[test]
fn ours_to_minari_to_ours_is_lossless() {
    let root = crate::util::tempdir().unwrap();
    let mut ds = common::synthetic(5);
    // An episode cut off by the end of collection: it ends truncated but is not complete.
    ds.episodes[3].complete = false;
    // ids and seeds that are not just 0..k, as collection makes them
    for (k, e) in ds.episodes.iter_mut().enumerate() {
        e.id = 10 + 3 * k as u32;
        e.seed = Some(1_000_003 * k as u64 + 7);
        for i in e.start as usize..(e.start + e.len as u64) as usize {
            ds.episode[i] = e.id;
        }
    }
    export_minari(&ds, "anneal/roundtrip-v0", Some(root.path())).unwrap();
    // Minari itself opens it.
    let seen = python(
        "import minari; d = minari.load_dataset('anneal/roundtrip-v0'); \
         print(d.total_episodes, d.total_steps)",
        &[("MINARI_DATASETS_PATH", root.path())],
    );
    assert_eq!(seen.trim(), format!("5 {}", ds.len()));
    let back = import_minari(&root.path().join("anneal/roundtrip-v0"), "test").unwrap();
    assert_eq!(back, ds);
}

#[test]
fn d4rl_layout_imports_with_counts_terminals_and_timeouts() {
    let dir = crate::util::tempdir().unwrap();
    // Episodes of 4 (terminal), 5 (timeout) and 3 rows (cut off by the end of the file).
    let make = |name: &str, with_next: bool| {
        let path = dir.path().join(name);
        python(
            &format!(
                "import h5py, numpy as np\n\
                 n = 12\n\
                 obs = np.arange(n * 3, dtype=np.float32).reshape(n, 3)\n\
                 term = np.zeros(n, bool); term[3] = True\n\
                 tout = np.zeros(n, bool); tout[8] = True\n\
                 with h5py.File({path:?}, 'w') as f:\n\
                 \x20   f['observations'] = obs\n\
                 \x20   f['actions'] = np.ones((n, 2), np.float32) * np.arange(n)[:, None]\n\
                 \x20   f['rewards'] = np.arange(n, dtype=np.float32)\n\
                 \x20   f['terminals'] = term\n\
                 \x20   f['timeouts'] = tout\n\
                 \x20   if {with_next}:\n\
                 \x20       f['next_observations'] = obs + 1000\n\
                 \x20   f.attrs['env_id'] = 'Hopper-v5'\n",
                path = path.display().to_string(),
                with_next = if with_next { "True" } else { "False" },
            ),
            &[],
        );
        path
    };
    let with = import_d4rl(&make("with.hdf5", true), None, "test").unwrap();
    assert_eq!(with.len(), 12);
    assert_eq!(with.meta.env_id, "Hopper-v5");
    assert_eq!(with.terminated.iter().filter(|&&t| t).count(), 1);
    assert!(with.terminated[3] && with.truncated[8]);
    assert_eq!(with.truncated.iter().filter(|&&t| t).count(), 1);
    let lens: Vec<(u32, bool)> = with.episodes.iter().map(|e| (e.len, e.complete)).collect();
    assert_eq!(lens, vec![(4, true), (5, true), (3, false)]);
    assert_eq!(with.next_obs[0], 1000.0);
    assert_eq!(with.rewards[11], 11.0);

    // Without next_observations: s' is the next row; a timeout's s' is unknown, so that row
    // is dropped and the row before it ends the episode by truncation; so is the last row.
    let without = import_d4rl(&make("without.hdf5", false), Some("Hopper-v5"), "test").unwrap();
    assert_eq!(without.len(), 4 + 4 + 2);
    let lens: Vec<(u32, bool)> = without
        .episodes
        .iter()
        .map(|e| (e.len, e.complete))
        .collect();
    assert_eq!(lens, vec![(4, true), (4, true), (2, false)]);
    assert!(without.terminated[3] && without.truncated[7]);
    assert_eq!(without.terminated.iter().filter(|&&t| t).count(), 1);
    assert_eq!(without.truncated.iter().filter(|&&t| t).count(), 1);
    // row 4 is the file's row 4: its s' is the file's row 5
    assert_eq!(&without.obs[4 * 3..5 * 3], &[12.0, 13.0, 14.0]);
    assert_eq!(&without.next_obs[4 * 3..5 * 3], &[15.0, 16.0, 17.0]);
    // the third episode starts at the file's row 9
    assert_eq!(without.obs[8 * 3], 27.0);

    // Not a D4RL file: a clear error naming what is missing.
    let bad = dir.path().join("bad.hdf5");
    python(
        &format!(
            "import h5py\nwith h5py.File({:?}, 'w') as f: f['x'] = [1]",
            bad.display().to_string()
        ),
        &[],
    );
    let err = import_d4rl(&bad, None, "test").unwrap_err();
    assert!(err.to_string().contains("missing dataset"), "{err}");
}

fn sha(bytes: &[u8]) -> String {
    use sha2::{Digest, Sha256};
    Sha256::digest(bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

fn le<T: Copy, const N: usize>(v: &[T], f: fn(T) -> [u8; N]) -> Vec<u8> {
    v.iter().flat_map(|&x| f(x)).collect()
}

fn bools(v: &[bool]) -> Vec<u8> {
    v.iter().map(|&b| b as u8).collect()
}

/// Equal JSON values, numbers within 1e-12 (relative): JSON text round-trips f64 exactly in
/// Python, but serde_json's default float parser may differ in the last bit.
fn json_close(a: &serde_json::Value, b: &serde_json::Value) -> bool {
    use serde_json::Value::*;
    match (a, b) {
        (Number(x), Number(y)) => {
            let (x, y) = (x.as_f64().unwrap(), y.as_f64().unwrap());
            x == y || (x - y).abs() <= 1e-12 * x.abs().max(y.abs())
        }
        (Array(x), Array(y)) => {
            x.len() == y.len() && x.iter().zip(y).all(|(p, q)| json_close(p, q))
        }
        (Object(x), Object(y)) => {
            x.len() == y.len()
                && x.iter()
                    .all(|(k, v)| y.get(k).is_some_and(|w| json_close(v, w)))
        }
        _ => a == b,
    }
}

/// `anneal_sim.io.load_dataset` on `path`: every array's dtype, shape and sha256 of its
/// bytes, the metadata and the episode table, as JSON; or `{"error": message}`.
fn python_reads(path: &std::path::Path) -> serde_json::Value {
    let out = python(
        &format!(
            "import hashlib, json, numpy as np\n\
             from anneal_sim.io import load_dataset, FormatError, Dataset\n\
             try:\n\
             \x20   d = load_dataset({path:?})\n\
             except FormatError as e:\n\
             \x20   print(json.dumps({{'error': str(e)}})); raise SystemExit\n\
             cols = {{}}\n\
             for k, v in vars(d).items():\n\
             \x20   if isinstance(v, np.ndarray):\n\
             \x20       cols[k] = [str(v.dtype), list(v.shape), hashlib.sha256(np.ascontiguousarray(v).tobytes()).hexdigest()]\n\
             extra = {{}}\n\
             if not isinstance(d, Dataset):\n\
             \x20   rows = np.arange(len(d))\n\
             \x20   extra = {{'obs': hashlib.sha256(d.observations(rows).tobytes()).hexdigest(),\n\
             \x20            'next_obs': hashlib.sha256(d.next_observations(rows).tobytes()).hexdigest(),\n\
             \x20            'n_actions': d.n_actions}}\n\
             print(json.dumps({{'len': len(d), 'cols': cols, 'meta': d.meta, 'episodes': d.episodes, 'extra': extra}}))\n",
            path = path.display().to_string()
        ),
        &[],
    );
    serde_json::from_str(out.trim()).unwrap()
}

#[test]
fn python_reader_reads_what_rust_writes_and_refuses_what_rust_refuses() {
    use anneal_datasets::format::Dataset;
    use anneal_datasets::frames::{FrameBuilder, FrameDataset, FRAME_LEN, OBS_LEN};
    use serde_json::json;
    let dir = crate::util::tempdir().unwrap();

    // A vector dataset whose last episode was cut off by the end of collection.
    let mut ds = common::synthetic(4);
    ds.episodes.last_mut().unwrap().complete = false;
    ds.meta.extra.push(("note".into(), "ünïcode".into()));
    ds.meta.alpha = None;
    let path = dir.path().join("v.anneal");
    ds.save(&path).unwrap();
    let ds = Dataset::load(&path).unwrap();
    let got = python_reads(&path);
    let (n, od, ad) = (ds.len(), ds.obs_dim, ds.act_dim);
    let f32s = |v: &[f32]| le(v, f32::to_le_bytes);
    let want = json!({
        "observations": ["float32", [n, od], sha(&f32s(&ds.obs))],
        "actions": ["float32", [n, ad], sha(&f32s(&ds.actions))],
        "rewards": ["float64", [n], sha(&le(&ds.rewards, f64::to_le_bytes))],
        "next_observations": ["float32", [n, od], sha(&f32s(&ds.next_obs))],
        "terminated": ["bool", [n], sha(&bools(&ds.terminated))],
        "truncated": ["bool", [n], sha(&bools(&ds.truncated))],
        "episode": ["uint32", [n], sha(&le(&ds.episode, u32::to_le_bytes))],
        "step": ["uint32", [n], sha(&le(&ds.step, u32::to_le_bytes))],
        "behavior_mean": ["float32", [n, ad], sha(&f32s(ds.behavior_mean.as_ref().unwrap()))],
        "behavior_log_std": ["float32", [n, ad], sha(&f32s(ds.behavior_log_std.as_ref().unwrap()))],
    });
    assert_eq!(got["len"], n);
    assert_eq!(got["cols"], want);
    assert!(
        json_close(&got["meta"], &serde_json::to_value(&ds.meta).unwrap()),
        "{}",
        got["meta"]
    );
    assert!(json_close(
        &got["episodes"],
        &serde_json::to_value(&ds.episodes).unwrap()
    ));

    // An Atari frame dataset, its stacks rebuilt in Python as in Rust.
    let mut b = FrameBuilder::new(
        anneal_datasets::format::Metadata {
            env_id: "ALE/Test-v5".into(),
            ..ds.meta.clone()
        },
        4,
    );
    let frame = |k: usize| -> Vec<u8> {
        (0..FRAME_LEN)
            .map(|p| ((p * 7 + k * 13) % 251) as u8)
            .collect()
    };
    let mut k = 0;
    for (len, term) in [(5, true), (2, false), (3, false)] {
        b.begin_episode(&frame(k), Some(k as u64), Some(0.2));
        for t in 0..len {
            k += 1;
            b.push(
                (t % 4) as u32,
                t as f32 * 0.5,
                &frame(k),
                term && t + 1 == len,
                false,
            );
        }
        k += 1;
    }
    let fpath = dir.path().join("f.anneal");
    b.finish().save(&fpath).unwrap();
    let fd = FrameDataset::load(&fpath).unwrap();
    let got = python_reads(&fpath);
    let (n, nf) = (fd.len(), fd.n_frames());
    let (mut obs, mut next) = (vec![0u8; n * OBS_LEN], vec![0u8; n * OBS_LEN]);
    for i in 0..n {
        fd.obs_into(i, &mut obs[i * OBS_LEN..(i + 1) * OBS_LEN]);
        fd.next_obs_into(i, &mut next[i * OBS_LEN..(i + 1) * OBS_LEN]);
    }
    assert_eq!(got["len"], n);
    assert_eq!(
        got["cols"],
        json!({
            "frames": ["uint8", [nf, 84, 84], sha(&fd.frames)],
            "frame_of": ["uint64", [n], sha(&le(&fd.frame_of, u64::to_le_bytes))],
            "actions": ["uint32", [n], sha(&le(&fd.actions, u32::to_le_bytes))],
            "rewards": ["float32", [n], sha(&le(&fd.rewards, f32::to_le_bytes))],
            "terminated": ["bool", [n], sha(&bools(&fd.terminated))],
            "truncated": ["bool", [n], sha(&bools(&fd.truncated))],
            "episode": ["uint32", [n], sha(&le(&fd.episode, u32::to_le_bytes))],
            "step": ["uint32", [n], sha(&le(&fd.step, u32::to_le_bytes))],
        })
    );
    assert_eq!(
        got["extra"],
        json!({"obs": sha(&obs), "next_obs": sha(&next), "n_actions": 4})
    );
    assert!(json_close(
        &got["episodes"],
        &serde_json::to_value(&fd.episodes).unwrap()
    ));

    // What the Rust reader refuses, the Python reader refuses, for the same reason.
    let bytes = std::fs::read(&path).unwrap();
    let hlen = u64::from_le_bytes(bytes[16..24].try_into().unwrap()) as usize;
    let mut cases: Vec<(&str, Vec<u8>)> = vec![
        (
            "not an anneal",
            b"PK\x03\x04 something else entirely, not a dataset".to_vec(),
        ),
        ("truncated", bytes[..20].to_vec()),
        ("truncated", bytes[..32 + hlen / 2].to_vec()),
        ("truncated", bytes[..bytes.len() - 3].to_vec()),
    ];
    let flip = |at: usize| {
        let mut b = bytes.clone();
        b[at] ^= 0x10;
        b
    };
    cases.push(("corrupted: checksum of the header", flip(40)));
    cases.push(("corrupted: checksum of column", flip(bytes.len() - 5)));
    let mut v = bytes.clone();
    v[8] = 9;
    cases.push(("version 9", v));
    let mut v = bytes.clone();
    v.extend_from_slice(b"garbage");
    cases.push(("7 bytes after the last column", v));
    for (k, (what, b)) in cases.into_iter().enumerate() {
        let p = dir.path().join(format!("bad{k}.anneal"));
        std::fs::write(&p, &b).unwrap();
        let rust = Dataset::load(&p).unwrap_err().to_string();
        let py = python_reads(&p)["error"]
            .as_str()
            .unwrap_or_default()
            .to_string();
        assert!(
            rust.contains(what) && py.contains(what),
            "case {k} ({what}): rust {rust:?}, python {py:?}"
        );
    }
    // Non-finite values: the Rust side refuses them before training or importing
    // (`Dataset::check_finite`), and the Python reader refuses them on load, in the same words.
    for (what, damage) in [
        ("non-finite reward", 0usize),
        ("non-finite observation value", 1),
        ("non-finite action value", 2),
    ] {
        let mut d = Dataset::load(&path).unwrap();
        match damage {
            0 => d.rewards[2] = f64::NAN,
            1 => d.obs[d.obs_dim + 1] = f32::INFINITY,
            _ => d.actions[1] = f32::NAN,
        }
        let p = dir.path().join(format!("nonfinite{damage}.anneal"));
        d.save(&p).unwrap();
        let rust = Dataset::load(&p)
            .unwrap()
            .check_finite()
            .unwrap_err()
            .to_string();
        let py = python_reads(&p)["error"]
            .as_str()
            .unwrap_or_default()
            .to_string();
        let at = [
            "at transition 2",
            "at transition 1 (element 1)",
            "at transition 0 (element 1)",
        ][damage];
        assert!(
            rust.contains(what) && py.contains(what) && rust.contains(at) && py.contains(at),
            "{what}: rust {rust:?}, python {py:?}"
        );
    }
}

//! Interchange with the real h5py and minari packages: ours → Minari → ours is lossless, and
//! D4RL-layout files import with the right counts, terminals and timeouts.

mod common;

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
    let root = tempfile::tempdir().unwrap();
    let mut ds = common::synthetic(5);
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
    let dir = tempfile::tempdir().unwrap();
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

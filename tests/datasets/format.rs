//! The on-disk format: lossless round trip, and a clear refusal of truncated, corrupted,
//! wrong-version and foreign files. Sampling and splits on a real file.

use crate::util::datasets as common;

use anneal_datasets::format::{Dataset, FORMAT_VERSION};
use anneal_datasets::sample::{return_stats, split_by_episode, Batch, Sampler};
use anneal_datasets::{DatasetError, FormatError};
use common::synthetic;

#[test]
fn round_trip_is_lossless() {
    let dir = crate::util::tempdir().unwrap();
    let path = dir.path().join("d.anneal");
    let ds = synthetic(6);
    ds.save(&path).unwrap();
    let back = Dataset::load(&path).unwrap();
    assert_eq!(back, ds);
    // no temporary file is left behind by the atomic write
    let names: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(names.len(), 1, "{names:?}");
}

#[test]
fn truncated_corrupted_wrong_version_and_foreign_files_are_refused() {
    let dir = crate::util::tempdir().unwrap();
    let path = dir.path().join("d.anneal");
    synthetic(4).save(&path).unwrap();
    let good = std::fs::read(&path).unwrap();

    let cut = dir.path().join("cut.anneal");
    std::fs::write(&cut, &good[..good.len() - 10]).unwrap();
    match Dataset::load(&cut) {
        Err(DatasetError::Format(FormatError::Truncated { what, .. })) => {
            assert!(what.contains("column"), "{what}")
        }
        other => panic!("expected Truncated, got {other:?}"),
    }
    std::fs::write(&cut, &good[..40]).unwrap();
    assert!(matches!(
        Dataset::load(&cut),
        Err(DatasetError::Format(FormatError::Truncated { .. }))
    ));

    let bad = dir.path().join("bad.anneal");
    let mut b = good.clone();
    let last = b.len() - 30; // inside the last column's data
    b[last] ^= 0x40;
    std::fs::write(&bad, &b).unwrap();
    let err = Dataset::load(&bad).unwrap_err();
    assert!(
        matches!(err, DatasetError::Format(FormatError::Corrupted { .. })),
        "{err}"
    );
    assert!(err.to_string().contains("corrupted"), "{err}");
    let mut b = good.clone();
    b[40] ^= 0x01; // inside the header
    std::fs::write(&bad, &b).unwrap();
    let err = Dataset::load(&bad).unwrap_err();
    assert!(err.to_string().contains("checksum of the header"), "{err}");

    let mut b = good.clone();
    b[8..12].copy_from_slice(&(FORMAT_VERSION + 1).to_le_bytes());
    std::fs::write(&bad, &b).unwrap();
    let err = Dataset::load(&bad).unwrap_err();
    assert!(
        matches!(err, DatasetError::Format(FormatError::Version { found, .. }) if found == FORMAT_VERSION + 1),
        "{err}"
    );

    std::fs::write(&bad, b"PK\x03\x04 this is a zip file, not a dataset").unwrap();
    let err = Dataset::load(&bad).unwrap_err();
    assert!(err.to_string().contains("not an anneal dataset"), "{err}");
    assert!(Dataset::load(&dir.path().join("missing.anneal")).is_err());
}

#[test]
fn a_failed_write_leaves_no_file() {
    let dir = crate::util::tempdir().unwrap();
    let path = dir.path().join("d.anneal");
    let r = anneal_datasets::atomic_write_with(&path, |w| {
        use std::io::Write;
        w.write_all(b"ANNEALDS half a file")?;
        Err(std::io::Error::other("killed midway"))
    });
    assert!(r.is_err());
    assert_eq!(
        std::fs::read_dir(dir.path()).unwrap().count(),
        0,
        "neither the file nor a temp file remains"
    );
}

#[test]
fn sampling_and_episode_splits() {
    let ds = synthetic(10);
    let mut batch = Batch::new(64, ds.obs_dim, ds.act_dim);
    let mut s = Sampler::new(&ds, 1);
    let cap = (batch.obs.capacity(), batch.index.capacity());
    for _ in 0..20 {
        s.sample_into(&ds, &mut batch);
        for k in 0..batch.size {
            let i = batch.index[k] as usize;
            assert_eq!(&batch.obs[k * 3..k * 3 + 3], &ds.obs[i * 3..i * 3 + 3]);
            assert_eq!(
                &batch.next_obs[k * 3..k * 3 + 3],
                &ds.next_obs[i * 3..i * 3 + 3]
            );
            assert_eq!(batch.rewards[k], ds.rewards[i] as f32);
            assert_eq!(
                batch.terminal[k] == 1.0,
                ds.terminated[i],
                "truncation is not terminal"
            );
        }
    }
    assert_eq!(
        cap,
        (batch.obs.capacity(), batch.index.capacity()),
        "no reallocation"
    );
    let (train, val) = split_by_episode(&ds, 0.3, 7);
    assert_eq!(train.len() + val.len(), ds.len());
    let val_eps: std::collections::BTreeSet<u32> =
        val.iter().map(|&i| ds.episode[i as usize]).collect();
    assert_eq!(val_eps.len(), 3);
    assert!(
        train
            .iter()
            .all(|&i| !val_eps.contains(&ds.episode[i as usize])),
        "no episode in both"
    );
    let st = return_stats(&ds);
    assert_eq!(st.episodes, 10);
    assert_eq!(st.terminations, 5);
    assert_eq!(st.truncations, 5);
    assert!(st.frac_above_1sigma > 0.0 && st.frac_above_1sigma < 0.5);
}

#[test]
fn non_finite_data_is_found() {
    let mut ds = synthetic(2);
    ds.actions[5] = f32::NAN;
    let err = ds.check_finite().unwrap_err();
    assert!(err.to_string().contains("transition 2"), "{err}");
}

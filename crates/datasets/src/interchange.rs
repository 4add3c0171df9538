//! D4RL / Minari interchange. HDF5 stays on the Python side (h5py and minari in the sidecar's
//! venv, `python -m anneal_sim.interchange`); this module only writes and reads the plain
//! interchange directory that module defines (`.npy` columns and `episodes.json`), so the
//! Rust workspace needs no HDF5 library.

use crate::format::{Dataset, EpisodeInfo, Metadata};
use crate::DatasetError;
use std::path::{Path, PathBuf};
use std::process::Command;

/// A numpy array read from an `.npy` file (version 1 or 2 header, little-endian, C order).
struct Npy {
    descr: String,
    shape: Vec<usize>,
    data: Vec<u8>,
}

fn npy_read(path: &Path) -> Result<Npy, DatasetError> {
    let b = std::fs::read(path).map_err(|e| DatasetError::io(path, e))?;
    let bad = |m: &str| DatasetError::Data(format!("{}: {m}", path.display()));
    if b.len() < 10 || &b[..6] != b"\x93NUMPY" {
        return Err(bad("not an .npy file"));
    }
    let (hlen, hstart) = match b[6] {
        1 => (u16::from_le_bytes([b[8], b[9]]) as usize, 10),
        2 | 3 => (
            u32::from_le_bytes(b[8..12].try_into().unwrap()) as usize,
            12,
        ),
        v => return Err(bad(&format!("unsupported .npy version {v}"))),
    };
    let header = std::str::from_utf8(
        b.get(hstart..hstart + hlen)
            .ok_or_else(|| bad("truncated header"))?,
    )
    .map_err(|_| bad("header is not text"))?;
    let field = |key: &str| -> Option<&str> {
        let at = header.find(&format!("'{key}'"))? + key.len() + 2;
        Some(
            header[at..]
                .trim_start()
                .trim_start_matches(':')
                .trim_start(),
        )
    };
    let descr = field("descr")
        .and_then(|s| s.strip_prefix('\''))
        .and_then(|s| s.split('\'').next())
        .ok_or_else(|| bad("no descr"))?
        .to_string();
    if field("fortran_order").is_some_and(|s| s.starts_with("True")) {
        return Err(bad("Fortran-order arrays are not supported"));
    }
    let shape_text = field("shape")
        .and_then(|s| s.strip_prefix('('))
        .and_then(|s| s.split(')').next())
        .ok_or_else(|| bad("no shape"))?;
    let shape: Vec<usize> = shape_text
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| s.parse().map_err(|_| bad("bad shape")))
        .collect::<Result<_, _>>()?;
    let data = b[hstart + hlen..].to_vec();
    Ok(Npy { descr, shape, data })
}

fn npy_write(path: &Path, descr: &str, shape: &[usize], data: &[u8]) -> Result<(), DatasetError> {
    let shape_text = match shape {
        [n] => format!("({n},)"),
        s => format!(
            "({})",
            s.iter()
                .map(|d| d.to_string())
                .collect::<Vec<_>>()
                .join(", ")
        ),
    };
    let mut header =
        format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': {shape_text}, }}");
    let total = 10 + header.len() + 1;
    header.push_str(&" ".repeat(total.div_ceil(64) * 64 - total));
    header.push('\n');
    let mut out = Vec::with_capacity(10 + header.len() + data.len());
    out.extend_from_slice(b"\x93NUMPY\x01\x00");
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    out.extend_from_slice(data);
    std::fs::write(path, out).map_err(|e| DatasetError::io(path, e))
}

impl Npy {
    fn f32s(&self, path: &Path) -> Result<Vec<f32>, DatasetError> {
        if self.descr != "<f4" {
            return Err(DatasetError::Data(format!(
                "{}: dtype {}, expected <f4",
                path.display(),
                self.descr
            )));
        }
        Ok(self
            .data
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
            .collect())
    }
    fn rows(&self) -> usize {
        self.shape.first().copied().unwrap_or(0)
    }
    fn width(&self) -> usize {
        self.shape[1..].iter().product()
    }
}

/// Writes `ds` as an interchange directory.
pub fn write_dir(ds: &Dataset, dir: &Path) -> Result<(), DatasetError> {
    std::fs::create_dir_all(dir).map_err(|e| DatasetError::io(dir, e))?;
    let n = ds.len();
    let f32b = |v: &[f32]| -> Vec<u8> { v.iter().flat_map(|x| x.to_le_bytes()).collect() };
    npy_write(
        &dir.join("observations.npy"),
        "<f4",
        &[n, ds.obs_dim],
        &f32b(&ds.obs),
    )?;
    npy_write(
        &dir.join("next_observations.npy"),
        "<f4",
        &[n, ds.obs_dim],
        &f32b(&ds.next_obs),
    )?;
    npy_write(
        &dir.join("actions.npy"),
        "<f4",
        &[n, ds.act_dim],
        &f32b(&ds.actions),
    )?;
    let rew: Vec<u8> = ds.rewards.iter().flat_map(|x| x.to_le_bytes()).collect();
    npy_write(&dir.join("rewards.npy"), "<f8", &[n], &rew)?;
    let u8s = |v: &[bool]| -> Vec<u8> { v.iter().map(|&b| b as u8).collect() };
    npy_write(
        &dir.join("terminals.npy"),
        "|u1",
        &[n],
        &u8s(&ds.terminated),
    )?;
    npy_write(
        &dir.join("timeouts.npy"),
        "|u1",
        &[n],
        &u8s(&ds.end_flagged_truncated()),
    )?;
    if let Some(m) = &ds.behavior_mean {
        npy_write(
            &dir.join("behavior_mean.npy"),
            "<f4",
            &[n, ds.act_dim],
            &f32b(m),
        )?;
    }
    if let Some(m) = &ds.behavior_log_std {
        npy_write(
            &dir.join("behavior_log_std.npy"),
            "<f4",
            &[n, ds.act_dim],
            &f32b(m),
        )?;
    }
    let eps: Vec<serde_json::Value> = ds
        .episodes
        .iter()
        .map(|e| serde_json::json!({"start": e.start, "len": e.len, "complete": e.complete, "id": e.id, "seed": e.seed}))
        .collect();
    let doc = serde_json::json!({
        "env_id": ds.meta.env_id,
        "source": ds.meta.source,
        "anneal_meta": serde_json::to_value(&ds.meta).expect("metadata serialises"),
        "episodes": eps,
    });
    let p = dir.join("episodes.json");
    std::fs::write(&p, doc.to_string()).map_err(|e| DatasetError::io(&p, e))
}

/// Reads an interchange directory into a dataset (metadata from `meta_base`, with the env
/// id, shapes, source and episode table from the directory).
pub fn read_dir(dir: &Path, mut meta: Metadata) -> Result<Dataset, DatasetError> {
    let load = |name: &str| -> Result<(PathBuf, Npy), DatasetError> {
        let p = dir.join(name);
        let a = npy_read(&p)?;
        Ok((p, a))
    };
    let (po, obs) = load("observations.npy")?;
    let (pn, nxt) = load("next_observations.npy")?;
    let (pa, act) = load("actions.npy")?;
    let (pr, rew) = load("rewards.npy")?;
    let (_, term) = load("terminals.npy")?;
    let (_, tout) = load("timeouts.npy")?;
    if rew.descr != "<f8" {
        return Err(DatasetError::Data(format!(
            "{}: dtype {}, expected <f8",
            pr.display(),
            rew.descr
        )));
    }
    let p = dir.join("episodes.json");
    let doc: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&p).map_err(|e| DatasetError::io(&p, e))?)
            .map_err(|e| DatasetError::Data(format!("{}: {e}", p.display())))?;
    let n = obs.rows();
    let mut episodes = Vec::new();
    let (mut episode, mut step) = (vec![0u32; n], vec![0u32; n]);
    let rewards: Vec<f64> = rew
        .data
        .chunks_exact(8)
        .map(|c| f64::from_le_bytes(c.try_into().unwrap()))
        .collect();
    for (k, e) in doc["episodes"]
        .as_array()
        .cloned()
        .unwrap_or_default()
        .iter()
        .enumerate()
    {
        let start = e["start"].as_u64().unwrap_or(0);
        let len = e["len"].as_u64().unwrap_or(0) as u32;
        let (s, t) = (start as usize, start as usize + len as usize);
        if t > n {
            return Err(DatasetError::Data(format!(
                "{}: episode {k} goes past row {n}",
                p.display()
            )));
        }
        let id = e["id"].as_u64().unwrap_or(k as u64) as u32;
        for (j, i) in (s..t).enumerate() {
            episode[i] = id;
            step[i] = j as u32;
        }
        episodes.push(EpisodeInfo {
            id,
            start,
            len,
            ret: rewards[s..t].iter().sum(),
            seed: e["seed"].as_u64(),
            complete: e["complete"].as_bool().unwrap_or(false),
        });
    }
    // anneal's own metadata survives a round trip through Minari; use it when present.
    if let Ok(m) = serde_json::from_value::<Metadata>(doc["anneal_meta"].clone()) {
        meta = m;
    } else {
        if let Some(id) = doc["env_id"].as_str() {
            meta.env_id = id.to_string();
        }
        if let Some(src) = doc["source"].as_str() {
            meta.source = src.to_string();
        }
    }
    let optional = |name: &str| -> Result<Option<Vec<f32>>, DatasetError> {
        let p = dir.join(name);
        if p.exists() {
            Ok(Some(npy_read(&p)?.f32s(&p)?))
        } else {
            Ok(None)
        }
    };
    if meta.obs_shape.iter().product::<usize>() != obs.width() {
        meta.obs_shape = obs.shape[1..].to_vec();
    }
    if meta.act_shape.iter().product::<usize>() != act.width() {
        meta.act_shape = act.shape[1..].to_vec();
    }
    if meta.act_low.len() != act.width() {
        meta.act_low = vec![f64::NEG_INFINITY; act.width()];
        meta.act_high = vec![f64::INFINITY; act.width()];
    }
    let ds = Dataset {
        obs_dim: obs.width(),
        act_dim: act.width(),
        obs: obs.f32s(&po)?,
        next_obs: nxt.f32s(&pn)?,
        actions: act.f32s(&pa)?,
        rewards,
        terminated: term.data.iter().map(|&x| x != 0).collect(),
        truncated: tout.data.iter().map(|&x| x != 0).collect(),
        episode,
        step,
        behavior_mean: optional("behavior_mean.npy")?,
        behavior_log_std: optional("behavior_log_std.npy")?,
        episodes,
        meta,
    };
    ds.check_consistent()
        .map_err(|m| DatasetError::Data(format!("{}: {m}", dir.display())))?;
    Ok(ds)
}

/// Runs `python -m anneal_sim.interchange ARGS`, with a clear error if it fails.
pub fn run_python(args: &[&std::ffi::OsStr]) -> Result<(), DatasetError> {
    let python = sim_bridge::default_python();
    let out = Command::new(&python)
        .args(["-m", "anneal_sim.interchange"])
        .args(args)
        .output()
        .map_err(|e| DatasetError::io(&python, e))?;
    if !out.status.success() {
        let err = String::from_utf8_lossy(&out.stderr);
        let line = err
            .lines()
            .rev()
            .find(|l| l.starts_with("error:"))
            .unwrap_or(err.trim());
        return Err(DatasetError::Data(format!(
            "interchange ({}) failed: {line}",
            python.display()
        )));
    }
    Ok(())
}

/// Metadata for an imported dataset.
pub fn imported_meta(source: &str, command: &str) -> Metadata {
    Metadata {
        env_id: String::new(),
        obs_shape: vec![],
        act_shape: vec![],
        act_low: vec![],
        act_high: vec![],
        max_episode_steps: None,
        source: source.into(),
        command: command.into(),
        alpha: None,
        seed: None,
        policy_hashes: vec![],
        behavior_std: None,
        anneal_version: env!("CARGO_PKG_VERSION").into(),
        created_unix: std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_secs())
            .unwrap_or(0),
        extra: vec![],
    }
}

/// A scratch directory removed on drop.
struct Scratch(PathBuf);

impl Scratch {
    fn new(tag: &str) -> Result<Scratch, DatasetError> {
        static N: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
        let k = N.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let p = std::env::temp_dir().join(format!("anneal-{tag}-{}-{k}", std::process::id()));
        std::fs::create_dir_all(&p).map_err(|e| DatasetError::io(&p, e))?;
        Ok(Scratch(p))
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// Imports a D4RL-layout HDF5 file (`env_id` overrides the file's own attribute).
pub fn import_d4rl(
    file: &Path,
    env_id: Option<&str>,
    command: &str,
) -> Result<Dataset, DatasetError> {
    let dir = Scratch::new("d4rl")?;
    let mut args: Vec<&std::ffi::OsStr> =
        vec!["d4rl-to-npy".as_ref(), file.as_os_str(), dir.0.as_os_str()];
    if let Some(e) = env_id {
        args.push("--env".as_ref());
        args.push(e.as_ref());
    }
    run_python(&args)?;
    read_dir(&dir.0, imported_meta("d4rl import", command))
}

/// Imports a local Minari dataset directory (holding `data/main_data.hdf5`).
pub fn import_minari(path: &Path, command: &str) -> Result<Dataset, DatasetError> {
    let dir = Scratch::new("minari-in")?;
    run_python(&[
        "minari-to-npy".as_ref(),
        path.as_os_str(),
        dir.0.as_os_str(),
    ])?;
    read_dir(&dir.0, imported_meta("minari import", command))
}

/// Exports `ds` as the Minari dataset `dataset_id` (under `root`, or Minari's default root).
pub fn export_minari(
    ds: &Dataset,
    dataset_id: &str,
    root: Option<&Path>,
) -> Result<(), DatasetError> {
    let dir = Scratch::new("minari-out")?;
    write_dir(ds, &dir.0)?;
    let mut args: Vec<&std::ffi::OsStr> = vec![
        "npy-to-minari".as_ref(),
        dir.0.as_os_str(),
        dataset_id.as_ref(),
    ];
    if let Some(r) = root {
        args.push("--root".as_ref());
        args.push(r.as_os_str());
    }
    run_python(&args)
}

//! The in-memory dataset (structure of arrays) and its versioned on-disk format.
//!
//! The format is specified in `FORMAT.md` beside this file (which Python's
//! `anneal_sim.io` also follows); in short, all little-endian:
//!
//! ```text
//! offset  size  field
//! 0       8     magic "ANNEALDS"
//! 8       4     u32 format version (FORMAT_VERSION)
//! 12      4     u32 reserved (0)
//! 16      8     u64 header length H
//! 24      4     u32 CRC-32 of the header bytes
//! 28      4     u32 reserved (0)
//! 32      H     header: bincode 1.x of `FileHeader` (metadata, row count, column table)
//! ...           columns, each starting at a multiple of 64, at the offsets the column table
//!               gives, each with its own CRC-32
//! ```
//!
//! A reader refuses a file whose magic, version, header checksum, column bounds (truncated
//! file) or column checksums (corruption) are wrong, each with its own error.

use crate::{atomic_write_with, DatasetError};
use serde::{Deserialize, Serialize};
use std::borrow::Cow;
use std::io::Write;
use std::path::Path;

pub const MAGIC: &[u8; 8] = b"ANNEALDS";
pub const FORMAT_VERSION: u32 = 1;
const PREAMBLE: usize = 32;
const ALIGN: usize = 64;

/// One episode's place in the dataset (its transitions are contiguous).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeInfo {
    pub id: u32,
    /// First transition index.
    pub start: u64,
    pub len: u32,
    /// Sum of rewards.
    pub ret: f64,
    /// The seed the episode was reset with, when known (collected data).
    pub seed: Option<u64>,
    /// The episode ended (terminated, or truncated by the env's time limit) inside the
    /// dataset; false for the episodes cut off when collection reached its sample count.
    /// Either way its last transition carries an end flag: a cut episode's is `truncated`
    /// (files written before anneal 0.1's FORMAT.md may lack it; exports add it).
    pub complete: bool,
}

/// What the data is and where it came from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Metadata {
    pub env_id: String,
    pub obs_shape: Vec<usize>,
    pub act_shape: Vec<usize>,
    pub act_low: Vec<f64>,
    pub act_high: Vec<f64>,
    pub max_episode_steps: Option<u32>,
    /// `anneal collect`, `d4rl import`, `minari import`, ...
    pub source: String,
    /// The exact command that made the file.
    pub command: String,
    /// Mixture weight of the behavior policy (section 4.1), when collected by anneal.
    pub alpha: Option<f64>,
    pub seed: Option<u64>,
    /// Name → SHA-256 of the policies involved (θ_opt, θ_0, β).
    pub policy_hashes: Vec<(String, String)>,
    /// Std of β's Gaussian noise, when known.
    pub behavior_std: Option<f64>,
    pub anneal_version: String,
    /// Seconds since the Unix epoch.
    pub created_unix: u64,
    /// Free-form extra facts (name, value).
    pub extra: Vec<(String, String)>,
}

/// Logged transitions, structure of arrays. Row `i` is one transition `(s, a, r, s')`.
#[derive(Debug, Clone, PartialEq)]
pub struct Dataset {
    pub meta: Metadata,
    pub obs_dim: usize,
    pub act_dim: usize,
    /// `[n × obs_dim]`
    pub obs: Vec<f32>,
    /// `[n × act_dim]`, the action as taken (as sampled, before any clipping by the env).
    pub actions: Vec<f32>,
    pub rewards: Vec<f64>,
    /// `[n × obs_dim]`; at an episode end, the true final observation.
    pub next_obs: Vec<f32>,
    pub terminated: Vec<bool>,
    pub truncated: Vec<bool>,
    pub episode: Vec<u32>,
    /// Step of the transition within its episode (0-based).
    pub step: Vec<u32>,
    /// β's mean at `s`, `[n × act_dim]`, when the behavior policy is known.
    pub behavior_mean: Option<Vec<f32>>,
    /// β's log-std at `s`, `[n × act_dim]`, when known.
    pub behavior_log_std: Option<Vec<f32>>,
    pub episodes: Vec<EpisodeInfo>,
}

/// An entry of a file's column table (both file formats: this one and `frames.rs`).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub(crate) struct Column {
    pub(crate) name: String,
    /// "f32", "f64", "u32", "u64", "u8"
    pub(crate) dtype: String,
    pub(crate) count: u64,
    pub(crate) offset: u64,
    pub(crate) nbytes: u64,
    pub(crate) crc32: u32,
}

/// A column to write: name, dtype, value count, its bytes.
pub(crate) type ColumnData<'a> = (&'a str, &'a str, u64, std::borrow::Cow<'a, [u8]>);

/// The column table of `cols` (offsets still 0), each column's CRC-32 by `crc`.
pub(crate) fn column_table(cols: &[ColumnData<'_>], crc: fn(&[u8]) -> u32) -> Vec<Column> {
    cols.iter()
        .map(|(name, dtype, count, bytes)| Column {
            name: name.to_string(),
            dtype: dtype.to_string(),
            count: *count,
            offset: 0,
            nbytes: bytes.len() as u64,
            crc32: crc(bytes),
        })
        .collect()
}

/// Writes a file of the layout in this module's doc, atomically: `magic`, `version`, the
/// header (whose column table, reached through `table`, gets its 64-byte aligned offsets
/// here), then the columns' bytes in table order.
pub(crate) fn write_file<H: Serialize>(
    path: &Path,
    magic: &[u8; 8],
    version: u32,
    header: &mut H,
    table: fn(&mut H) -> &mut Vec<Column>,
    cols: &[ColumnData<'_>],
) -> Result<(), DatasetError> {
    // The header's size depends on the offsets it holds; offsets are fixed-width in bincode,
    // so lay out with placeholder offsets, measure, then fill in.
    let hlen = bincode::serialize(&*header)
        .expect("header serialises")
        .len();
    let mut at = align(PREAMBLE + hlen);
    for c in table(header).iter_mut() {
        c.offset = at as u64;
        at = align(at + c.nbytes as usize);
    }
    let hbytes = bincode::serialize(&*header).expect("header serialises");
    debug_assert_eq!(hbytes.len(), hlen);
    let offsets: Vec<usize> = table(header).iter().map(|c| c.offset as usize).collect();
    atomic_write_with(path, |w| {
        w.write_all(magic)?;
        w.write_all(&version.to_le_bytes())?;
        w.write_all(&0u32.to_le_bytes())?;
        w.write_all(&(hbytes.len() as u64).to_le_bytes())?;
        w.write_all(&crc32fast::hash(&hbytes).to_le_bytes())?;
        w.write_all(&0u32.to_le_bytes())?;
        w.write_all(&hbytes)?;
        let mut pos = PREAMBLE + hbytes.len();
        for (off, (_, _, _, bytes)) in offsets.iter().zip(cols) {
            w.write_all(&[0u8; ALIGN][..off - pos])?;
            w.write_all(bytes)?;
            pos = off + bytes.len();
        }
        Ok(())
    })
}

/// Checks the preamble `pre` (the file's first bytes, up to `PREAMBLE`) of a file of `len`
/// bytes: magic, version, header bounds. Returns the header's length and stored CRC-32.
pub(crate) fn check_preamble(
    pre: &[u8],
    len: u64,
    magic: &[u8; 8],
    version: u32,
    path: &str,
) -> Result<(u64, u32), FormatError> {
    let p = || path.to_string();
    if pre.len() < 8 || &pre[..8] != magic {
        return Err(FormatError::NotADataset {
            path: p(),
            found: pre[..pre.len().min(8)].to_vec(),
        });
    }
    if pre.len() < PREAMBLE {
        return Err(FormatError::Truncated {
            path: p(),
            what: "the preamble".into(),
            needed: PREAMBLE as u64,
            len,
        });
    }
    let found = u32::from_le_bytes(pre[8..12].try_into().unwrap());
    if found != version {
        return Err(FormatError::Version {
            path: p(),
            found,
            expected: version,
        });
    }
    let hlen = u64::from_le_bytes(pre[16..24].try_into().unwrap());
    let hcrc = u32::from_le_bytes(pre[24..28].try_into().unwrap());
    let hend = (PREAMBLE as u64).saturating_add(hlen);
    if hend > len {
        return Err(FormatError::Truncated {
            path: p(),
            what: "the header".into(),
            needed: hend,
            len,
        });
    }
    Ok((hlen, hcrc))
}

/// Checks the header bytes against their stored CRC-32 and decodes them.
pub(crate) fn decode_header<H: serde::de::DeserializeOwned>(
    hbytes: &[u8],
    hcrc: u32,
    path: &str,
) -> Result<H, FormatError> {
    let computed = crc32fast::hash(hbytes);
    if computed != hcrc {
        return Err(FormatError::Corrupted {
            path: path.to_string(),
            what: "the header".into(),
            stored: hcrc,
            computed,
        });
    }
    bincode::deserialize(hbytes).map_err(|e| FormatError::Inconsistent {
        path: path.to_string(),
        msg: format!("header does not decode: {e}"),
    })
}

/// Every column of the table lies inside a file of `len` bytes (else: truncated), and the
/// file ends where its last column does (else: bytes were appended).
pub(crate) fn check_bounds(columns: &[Column], len: u64, path: &str) -> Result<(), FormatError> {
    let mut last = 0u64;
    for c in columns {
        let end = c.offset.saturating_add(c.nbytes);
        if end > len {
            return Err(FormatError::Truncated {
                path: path.to_string(),
                what: format!("column {}", c.name),
                needed: end,
                len,
            });
        }
        last = last.max(end);
    }
    if !columns.is_empty() && len > last {
        return Err(FormatError::Inconsistent {
            path: path.to_string(),
            msg: format!(
                "{} bytes after the last column, which ends at byte {last} (appended to?)",
                len - last
            ),
        });
    }
    Ok(())
}

#[derive(Debug, Clone, Serialize, Deserialize)]
struct FileHeader {
    meta: Metadata,
    rows: u64,
    obs_dim: u64,
    act_dim: u64,
    episodes: Vec<EpisodeInfo>,
    columns: Vec<Column>,
}

/// Errors specific to reading a dataset file.
#[derive(Debug, thiserror::Error)]
pub enum FormatError {
    #[error("{path}: not an anneal dataset (bad magic {found:?})")]
    NotADataset { path: String, found: Vec<u8> },
    #[error(
        "{path}: dataset format version {found}, this anneal reads version {expected}; \
         re-create it with this version (anneal collect) or convert it"
    )]
    Version {
        path: String,
        found: u32,
        expected: u32,
    },
    #[error("{path}: truncated: {what} needs bytes up to {needed}, the file has {len}")]
    Truncated {
        path: String,
        what: String,
        needed: u64,
        len: u64,
    },
    #[error("{path}: corrupted: checksum of {what} does not match (stored {stored:08x}, computed {computed:08x})")]
    Corrupted {
        path: String,
        what: String,
        stored: u32,
        computed: u32,
    },
    #[error("{path}: inconsistent: {msg}")]
    Inconsistent { path: String, msg: String },
}

impl Dataset {
    pub fn len(&self) -> usize {
        self.rewards.len()
    }
    pub fn is_empty(&self) -> bool {
        self.rewards.is_empty()
    }

    /// Checks that every column has the length the row count implies and that the episode
    /// table covers the rows.
    pub fn check_consistent(&self) -> Result<(), String> {
        let n = self.len();
        let checks = [
            ("obs", self.obs.len(), n * self.obs_dim),
            ("actions", self.actions.len(), n * self.act_dim),
            ("next_obs", self.next_obs.len(), n * self.obs_dim),
            ("terminated", self.terminated.len(), n),
            ("truncated", self.truncated.len(), n),
            ("episode", self.episode.len(), n),
            ("step", self.step.len(), n),
        ];
        for (name, got, want) in checks {
            if got != want {
                return Err(format!("column {name} has {got} values, expected {want}"));
            }
        }
        for (name, col) in [
            ("behavior_mean", &self.behavior_mean),
            ("behavior_log_std", &self.behavior_log_std),
        ] {
            if let Some(c) = col {
                if c.len() != n * self.act_dim {
                    return Err(format!(
                        "column {name} has {} values, expected {}",
                        c.len(),
                        n * self.act_dim
                    ));
                }
            }
        }
        let covered: u64 = self.episodes.iter().map(|e| e.len as u64).sum();
        if covered != n as u64 {
            return Err(format!("episodes cover {covered} rows of {n}"));
        }
        Ok(())
    }

    /// SHA-256 (hex) of the transitions: every column in a fixed order, little-endian, with
    /// the sizes; not the metadata (a copy or an import of the same data hashes the same).
    pub fn content_sha256(&self) -> String {
        use sha2::{Digest, Sha256};
        let mut h = Sha256::new();
        for n in [self.len(), self.obs_dim, self.act_dim] {
            h.update((n as u64).to_le_bytes());
        }
        feed_le(&mut h, &self.obs, f32::to_le_bytes);
        feed_le(&mut h, &self.actions, f32::to_le_bytes);
        feed_le(&mut h, &self.rewards, f64::to_le_bytes);
        feed_le(&mut h, &self.next_obs, f32::to_le_bytes);
        feed_le(&mut h, &self.terminated, |b| [b as u8]);
        feed_le(&mut h, &self.truncated, |b| [b as u8]);
        feed_le(&mut h, &self.episode, u32::to_le_bytes);
        feed_le(&mut h, &self.step, u32::to_le_bytes);
        crate::hex(&h.finalize())
    }

    /// `truncated` with every episode's last transition flagged when it has no end flag: the
    /// episodes cut off by the end of collection in files written before anneal marked them
    /// (FORMAT.md). What an export writes as timeouts / truncations, so that a reader that
    /// splits episodes at the flags (Minari, d3rlpy) loses no transition.
    pub fn end_flagged_truncated(&self) -> Vec<bool> {
        let mut t = self.truncated.clone();
        for e in &self.episodes {
            let last = (e.start + e.len as u64) as usize - 1;
            if e.len > 0 && !self.terminated[last] {
                t[last] = true;
            }
        }
        t
    }

    /// The first non-finite value in the float columns, as an error naming row and column.
    pub fn check_finite(&self) -> Result<(), DatasetError> {
        let find = |name: &str, v: &[f32], width: usize| -> Result<(), DatasetError> {
            match v.iter().position(|x| !x.is_finite()) {
                Some(i) => Err(DatasetError::Data(format!(
                    "non-finite {name} value {} at transition {} (element {})",
                    v[i],
                    i / width.max(1),
                    i % width.max(1)
                ))),
                None => Ok(()),
            }
        };
        find("observation", &self.obs, self.obs_dim)?;
        find("next observation", &self.next_obs, self.obs_dim)?;
        find("action", &self.actions, self.act_dim)?;
        if let Some(i) = self.rewards.iter().position(|x| !x.is_finite()) {
            return Err(DatasetError::Data(format!(
                "non-finite reward {} at transition {i}",
                self.rewards[i]
            )));
        }
        Ok(())
    }

    /// Writes the dataset atomically (temporary file, fsync, rename).
    pub fn save(&self, path: &Path) -> Result<(), DatasetError> {
        self.check_consistent().map_err(DatasetError::Data)?;
        let bools = |v: &[bool]| -> Cow<'_, [u8]> { v.iter().map(|&b| b as u8).collect() };
        let f32b =
            |v: &[f32]| -> Cow<'_, [u8]> { v.iter().flat_map(|x| x.to_le_bytes()).collect() };
        let le = |v: Vec<u8>| -> Cow<'_, [u8]> { Cow::Owned(v) };
        let mut cols: Vec<ColumnData<'_>> = vec![
            ("obs", "f32", self.obs.len() as u64, f32b(&self.obs)),
            (
                "actions",
                "f32",
                self.actions.len() as u64,
                f32b(&self.actions),
            ),
            (
                "rewards",
                "f64",
                self.rewards.len() as u64,
                le(self.rewards.iter().flat_map(|x| x.to_le_bytes()).collect()),
            ),
            (
                "next_obs",
                "f32",
                self.next_obs.len() as u64,
                f32b(&self.next_obs),
            ),
            (
                "terminated",
                "u8",
                self.len() as u64,
                bools(&self.terminated),
            ),
            ("truncated", "u8", self.len() as u64, bools(&self.truncated)),
            (
                "episode",
                "u32",
                self.len() as u64,
                le(self.episode.iter().flat_map(|x| x.to_le_bytes()).collect()),
            ),
            (
                "step",
                "u32",
                self.len() as u64,
                le(self.step.iter().flat_map(|x| x.to_le_bytes()).collect()),
            ),
        ];
        if let Some(m) = &self.behavior_mean {
            cols.push(("behavior_mean", "f32", m.len() as u64, f32b(m)));
        }
        if let Some(s) = &self.behavior_log_std {
            cols.push(("behavior_log_std", "f32", s.len() as u64, f32b(s)));
        }
        let mut header = FileHeader {
            meta: self.meta.clone(),
            rows: self.len() as u64,
            obs_dim: self.obs_dim as u64,
            act_dim: self.act_dim as u64,
            episodes: self.episodes.clone(),
            columns: column_table(&cols, crc32fast::hash),
        };
        write_file(
            path,
            MAGIC,
            FORMAT_VERSION,
            &mut header,
            |h| &mut h.columns,
            &cols,
        )
    }

    /// Reads and checks a dataset file.
    pub fn load(path: &Path) -> Result<Dataset, DatasetError> {
        let bytes = std::fs::read(path).map_err(|e| DatasetError::io(path, e))?;
        Self::from_bytes(&bytes, &path.display().to_string()).map_err(DatasetError::Format)
    }

    fn from_bytes(b: &[u8], path: &str) -> Result<Dataset, FormatError> {
        let p = || path.to_string();
        let len = b.len() as u64;
        let (hlen, hcrc) = check_preamble(
            &b[..b.len().min(PREAMBLE)],
            len,
            MAGIC,
            FORMAT_VERSION,
            path,
        )?;
        let header: FileHeader = decode_header(&b[PREAMBLE..PREAMBLE + hlen as usize], hcrc, path)?;
        check_bounds(&header.columns, len, path)?;
        let mut cols = std::collections::HashMap::new();
        for c in &header.columns {
            let data = &b[c.offset as usize..(c.offset + c.nbytes) as usize];
            let computed = crc32fast::hash(data);
            if computed != c.crc32 {
                return Err(FormatError::Corrupted {
                    path: p(),
                    what: format!("column {}", c.name),
                    stored: c.crc32,
                    computed,
                });
            }
            cols.insert(c.name.as_str(), (c, data));
        }
        let bad = |msg: String| FormatError::Inconsistent { path: p(), msg };
        let get = |name: &str, dtype: &str| -> Result<Option<&[u8]>, FormatError> {
            match cols.get(name) {
                None => Ok(None),
                Some((c, d)) if c.dtype == dtype => Ok(Some(d)),
                Some((c, _)) => Err(bad(format!(
                    "column {name} has dtype {}, expected {dtype}",
                    c.dtype
                ))),
            }
        };
        let need = |name: &str, dtype: &str| -> Result<&[u8], FormatError> {
            get(name, dtype)?.ok_or_else(|| bad(format!("column {name} is missing")))
        };
        let f32s = |d: &[u8]| -> Vec<f32> {
            d.chunks_exact(4)
                .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
                .collect()
        };
        let u32s = |d: &[u8]| -> Vec<u32> {
            d.chunks_exact(4)
                .map(|c| u32::from_le_bytes(c.try_into().unwrap()))
                .collect()
        };
        let ds = Dataset {
            obs_dim: header.obs_dim as usize,
            act_dim: header.act_dim as usize,
            obs: f32s(need("obs", "f32")?),
            actions: f32s(need("actions", "f32")?),
            rewards: need("rewards", "f64")?
                .chunks_exact(8)
                .map(|c| f64::from_le_bytes(c.try_into().unwrap()))
                .collect(),
            next_obs: f32s(need("next_obs", "f32")?),
            terminated: need("terminated", "u8")?.iter().map(|&x| x != 0).collect(),
            truncated: need("truncated", "u8")?.iter().map(|&x| x != 0).collect(),
            episode: u32s(need("episode", "u32")?),
            step: u32s(need("step", "u32")?),
            behavior_mean: get("behavior_mean", "f32")?.map(f32s),
            behavior_log_std: get("behavior_log_std", "f32")?.map(f32s),
            episodes: header.episodes,
            meta: header.meta,
        };
        if ds.len() as u64 != header.rows {
            return Err(bad(format!(
                "{} rewards for {} rows",
                ds.len(),
                header.rows
            )));
        }
        ds.check_consistent().map_err(bad)?;
        Ok(ds)
    }
}

fn align(n: usize) -> usize {
    n.div_ceil(ALIGN) * ALIGN
}

/// Feeds the values `v` to `h` as the bytes `le` makes of each (little-endian), a block at a
/// time: hashing them one by one costs more than the hash. The content hashes of both
/// dataset kinds are made with it.
pub(crate) fn feed_le<T: Copy, const N: usize>(
    h: &mut sha2::Sha256,
    v: &[T],
    le: fn(T) -> [u8; N],
) {
    use sha2::Digest;
    let mut buf = Vec::with_capacity(N * 8192);
    for block in v.chunks(8192) {
        buf.clear();
        for &x in block {
            buf.extend_from_slice(&le(x));
        }
        h.update(&buf);
    }
}

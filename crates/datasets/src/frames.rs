//! Atari datasets: preprocessed single frames stored once, stacks rebuilt on sampling.
//!
//! The public types below are the interface other crates build against (agreed between
//! sessions): keep their names and fields.
//!
//! # Layout in memory
//!
//! Every episode stores its `T + 1` frames contiguously in [`FrameDataset::frames`] (the reset
//! frame, then the frame after each of its `T` steps, the last being the true final frame), at
//! `FrameEpisode::first_frame`. Its transitions are contiguous too, at `FrameEpisode::start`.
//! Transition `t` of an episode is `(s_t, a_t, r_t, s_{t+1})` where the stack of `s_t` is
//! frames `t−3, t−2, t−1, t` of that episode, oldest first, and frames before the episode's
//! first are the first frame repeated; `s_{t+1}` is the stack ending at frame `t + 1`. A stack
//! never reads another episode's frames. `frame_of[i]` is the newest frame of `s_i`, i.e.
//! `first_frame + step[i]`.
//!
//! The padding is gymnasium's `FrameStackObservation(env, 4, padding_type="reset")`, checked
//! against gymnasium 1.4's source (`wrappers/stateful_observation.py`): on `reset` it appends
//! the reset observation `stack_size − 1` times as padding and then once more, so the stack is
//! the reset frame four times (nothing of the previous episode survives); each `step` appends
//! the new observation to a deque of length 4, oldest first. `tests/frames.rs` compares both
//! [`FrameStacker`] and [`FrameDataset`] with the real wrapper.
//!
//! # File layout
//!
//! Specified in `FORMAT.md` beside this file; in short, all little-endian, the same
//! conventions as `format.rs` with its own magic and version:
//!
//! ```text
//! offset  size  field
//! 0       8     magic "ANNEALFR"
//! 8       4     u32 format version (FRAMES_VERSION)
//! 12      4     u32 reserved (0)
//! 16      8     u64 header length H
//! 24      4     u32 CRC-32 of the header bytes
//! 28      4     u32 reserved (0)
//! 32      H     header: bincode 1.x of `FrameFileHeader` (metadata, n_actions, row and frame
//!               counts, frame side and stack size, the episode table, the column table)
//! ...           columns, each starting at a multiple of 64, at the offsets the column table
//!               gives, each with its own CRC-32, in this order:
//!               actions u32[n], rewards f32[n], terminated u8[n], truncated u8[n],
//!               episode u32[n], step u32[n], frame_of u64[n], frames u8[n_frames × 84 × 84]
//! ```
//!
//! The frames column is read straight into [`FrameDataset::frames`] (no per-element decoding)
//! and its CRC-32 is computed on several threads when it is large, so loading is bound by the
//! disk and the checksum. A reader refuses a file whose magic ([`FormatError::NotADataset`];
//! an anneal vector dataset, magic `ANNEALDS`, gets [`DatasetError::Unsupported`] saying so),
//! version ([`FormatError::Version`]), bounds ([`FormatError::Truncated`]), header or column
//! checksums ([`FormatError::Corrupted`]) or structure ([`FormatError::Inconsistent`]) is
//! wrong.

use crate::format::{
    check_bounds, check_preamble, column_table, decode_header, write_file, Column, ColumnData,
    Metadata,
};
use crate::{DatasetError, FormatError};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};
use std::borrow::Cow;
use std::io::{Read, Seek, SeekFrom};
use std::path::Path;

/// Side of a preprocessed frame (84 × 84 grayscale).
pub const SIDE: usize = 84;
/// Bytes of one frame.
pub const FRAME_LEN: usize = SIDE * SIDE;
/// Frames per stacked observation.
pub const STACK: usize = 4;
/// Bytes of one stacked observation `[4, 84, 84]`.
pub const OBS_LEN: usize = STACK * FRAME_LEN;

/// Magic of a frame dataset file.
pub const FRAMES_MAGIC: &[u8; 8] = b"ANNEALFR";
/// Version of the frame dataset file format this code reads and writes.
pub const FRAMES_VERSION: u32 = 1;
const PREAMBLE: usize = 32;

/// A mini-batch of stacked frames, allocated once and refilled by the sampler.
#[derive(Debug, Clone)]
pub struct FrameBatch {
    pub size: usize,
    /// `[size × 4 × 84 × 84]` u8, row-major, oldest frame first in each stack.
    pub obs: Vec<u8>,
    /// `[size × 4 × 84 × 84]`: the stacks of s′.
    pub next_obs: Vec<u8>,
    /// Discrete actions in `0..n_actions`.
    pub actions: Vec<u32>,
    pub rewards: Vec<f32>,
    /// 1.0 where the episode terminated (no bootstrap), else 0.0 (truncation bootstraps).
    pub terminal: Vec<f32>,
    /// Transition indices of the sampled rows.
    pub index: Vec<u32>,
}

impl FrameBatch {
    pub fn new(size: usize) -> Self {
        FrameBatch {
            size,
            obs: vec![0; size * OBS_LEN],
            next_obs: vec![0; size * OBS_LEN],
            actions: vec![0; size],
            rewards: vec![0.0; size],
            terminal: vec![0.0; size],
            index: vec![0; size],
        }
    }
}

/// One episode of a [`FrameDataset`].
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct FrameEpisode {
    pub id: u32,
    /// Index of the episode's first (reset) frame in `FrameDataset::frames`.
    pub first_frame: u64,
    /// Index of its first transition.
    pub start: u64,
    /// Number of transitions `T` (the episode has `T + 1` frames).
    pub len: u32,
    /// Sum of rewards.
    pub ret: f64,
    /// Seed of the reset, when known.
    pub seed: Option<u64>,
    /// The ε of the ε-greedy behavior for the whole episode (C.3: 0.2 or 0.001), when known.
    pub epsilon: Option<f64>,
    /// Ended (terminated or truncated) inside the dataset; false when collection stopped it.
    pub complete: bool,
}

/// Atari transitions with each frame stored once (see the module doc for the layout).
#[derive(Debug, Clone, PartialEq)]
pub struct FrameDataset {
    /// `obs_shape` is `[4, 84, 84]`, `act_shape` is `[]`.
    pub meta: Metadata,
    pub n_actions: u32,
    /// `[n_frames × 84 × 84]`.
    pub frames: Vec<u8>,
    /// Per transition: the index in `frames` of the newest frame of `s_t`.
    pub frame_of: Vec<u64>,
    pub actions: Vec<u32>,
    pub rewards: Vec<f32>,
    pub terminated: Vec<bool>,
    pub truncated: Vec<bool>,
    pub episode: Vec<u32>,
    pub step: Vec<u32>,
    pub episodes: Vec<FrameEpisode>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
struct FrameFileHeader {
    meta: Metadata,
    n_actions: u32,
    rows: u64,
    n_frames: u64,
    side: u32,
    stack: u32,
    episodes: Vec<FrameEpisode>,
    columns: Vec<Column>,
}

impl FrameDataset {
    /// SHA-256 (hex) of the data themselves (sizes, frames, frame indices, actions, rewards,
    /// flags, episode and step columns), not of the file: what a run records so that
    /// `--resume` refuses other data, wherever the file lies.
    pub fn content_sha256(&self) -> String {
        use sha2::{Digest, Sha256};
        let mut h = Sha256::new();
        for n in [
            self.len() as u64,
            self.frames.len() as u64,
            self.n_actions as u64,
        ] {
            h.update(n.to_le_bytes());
        }
        h.update(&self.frames);
        crate::format::feed_le(&mut h, &self.frame_of, u64::to_le_bytes);
        crate::format::feed_le(&mut h, &self.actions, u32::to_le_bytes);
        crate::format::feed_le(&mut h, &self.rewards, f32::to_le_bytes);
        crate::format::feed_le(&mut h, &self.terminated, |b| [b as u8]);
        crate::format::feed_le(&mut h, &self.truncated, |b| [b as u8]);
        crate::format::feed_le(&mut h, &self.episode, u32::to_le_bytes);
        crate::format::feed_le(&mut h, &self.step, u32::to_le_bytes);
        crate::hex(&h.finalize())
    }

    /// Number of transitions.
    pub fn len(&self) -> usize {
        self.actions.len()
    }
    pub fn is_empty(&self) -> bool {
        self.actions.is_empty()
    }
    /// Number of stored frames.
    pub fn n_frames(&self) -> usize {
        self.frames.len() / FRAME_LEN
    }
    /// Stored frame `j` (`FRAME_LEN` bytes).
    pub fn frame(&self, j: usize) -> &[u8] {
        &self.frames[j * FRAME_LEN..(j + 1) * FRAME_LEN]
    }

    /// The stack ending at frame `newest`, which has `back` earlier frames in its episode.
    fn stack_into(&self, newest: usize, back: usize, out: &mut [u8]) {
        assert_eq!(
            out.len(),
            OBS_LEN,
            "a stacked observation is {OBS_LEN} bytes ([4, 84, 84])"
        );
        for (k, dst) in out.chunks_exact_mut(FRAME_LEN).enumerate() {
            let j = newest - (STACK - 1 - k).min(back);
            dst.copy_from_slice(&self.frames[j * FRAME_LEN..(j + 1) * FRAME_LEN]);
        }
    }
    /// Writes the stack of `s_i` (transition `i`) into `out` (`OBS_LEN` bytes).
    pub fn obs_into(&self, i: usize, out: &mut [u8]) {
        self.stack_into(self.frame_of[i] as usize, self.step[i] as usize, out);
    }
    /// Writes the stack of `s′_i` into `out` (`OBS_LEN` bytes).
    pub fn next_obs_into(&self, i: usize, out: &mut [u8]) {
        self.stack_into(
            self.frame_of[i] as usize + 1,
            self.step[i] as usize + 1,
            out,
        );
    }

    /// Checks the invariants the stacks rely on: column lengths, the episode table (episodes
    /// in order, transitions contiguous and covering all rows, frames inside `frames` and not
    /// shared between episodes), `episode` / `step` / `frame_of` per transition, actions in
    /// range, and episode-end flags only on an episode's last transition (and there exactly
    /// when it is complete).
    pub fn check_consistent(&self) -> Result<(), String> {
        let n = self.len();
        if self.meta.obs_shape != [STACK, SIDE, SIDE] {
            return Err(format!(
                "metadata obs_shape is {:?}, expected [{STACK}, {SIDE}, {SIDE}]",
                self.meta.obs_shape
            ));
        }
        if !self.meta.act_shape.is_empty() {
            return Err(format!(
                "metadata act_shape is {:?}, expected [] (discrete actions)",
                self.meta.act_shape
            ));
        }
        if !self.frames.len().is_multiple_of(FRAME_LEN) {
            return Err(format!(
                "frames has {} bytes, not a multiple of {FRAME_LEN}",
                self.frames.len()
            ));
        }
        let checks = [
            ("frame_of", self.frame_of.len()),
            ("rewards", self.rewards.len()),
            ("terminated", self.terminated.len()),
            ("truncated", self.truncated.len()),
            ("episode", self.episode.len()),
            ("step", self.step.len()),
        ];
        for (name, got) in checks {
            if got != n {
                return Err(format!("column {name} has {got} values, expected {n}"));
            }
        }
        let n_frames = self.n_frames() as u64;
        let (mut next_row, mut free_frame) = (0u64, 0u64);
        for (e, ep) in self.episodes.iter().enumerate() {
            if ep.start != next_row {
                return Err(format!(
                    "episode {e} (id {}) starts at row {}, expected {next_row}",
                    ep.id, ep.start
                ));
            }
            if ep.len == 0 {
                return Err(format!("episode {e} (id {}) has no transitions", ep.id));
            }
            if ep.first_frame < free_frame {
                return Err(format!(
                    "episode {e} (id {}) starts at frame {}, inside the previous episode's \
                     frames (which end before {free_frame})",
                    ep.id, ep.first_frame
                ));
            }
            let end_frame = ep.first_frame + ep.len as u64 + 1;
            if end_frame > n_frames {
                return Err(format!(
                    "episode {e} (id {}) needs frames up to {end_frame}, there are {n_frames}",
                    ep.id
                ));
            }
            let end_row = ep.start + ep.len as u64;
            if end_row > n as u64 {
                return Err(format!(
                    "episode {e} (id {}) needs rows up to {end_row}, there are {n}",
                    ep.id
                ));
            }
            for i in ep.start as usize..end_row as usize {
                let t = (i as u64 - ep.start) as u32;
                if self.episode[i] != ep.id || self.step[i] != t {
                    return Err(format!(
                        "row {i} says episode {} step {}, the episode table says episode {} \
                         step {t}",
                        self.episode[i], self.step[i], ep.id
                    ));
                }
                if self.frame_of[i] != ep.first_frame + t as u64 {
                    return Err(format!(
                        "row {i} has frame {}, expected {}",
                        self.frame_of[i],
                        ep.first_frame + t as u64
                    ));
                }
                if self.actions[i] >= self.n_actions {
                    return Err(format!(
                        "row {i} has action {}, the env has {} actions",
                        self.actions[i], self.n_actions
                    ));
                }
                let ended = self.terminated[i] || self.truncated[i];
                let last = i as u64 + 1 == end_row;
                if ended && !last {
                    return Err(format!(
                        "row {i} ends episode {} before its last transition",
                        ep.id
                    ));
                }
                // A complete episode ends with a flag; a cut one ends truncated (or, in
                // files written before cuts were marked, with no flag), never terminated.
                if last && (ep.complete && !ended || !ep.complete && self.terminated[i]) {
                    return Err(format!(
                        "episode {} is marked complete={} but its last transition has \
                         terminated={} truncated={}",
                        ep.id, ep.complete, self.terminated[i], self.truncated[i]
                    ));
                }
            }
            next_row = end_row;
            free_frame = end_frame;
        }
        if next_row != n as u64 {
            return Err(format!("episodes cover {next_row} rows of {n}"));
        }
        Ok(())
    }

    /// Atomic, checksummed, versioned write (own magic, same conventions as `format.rs`).
    pub fn save(&self, path: &Path) -> Result<(), DatasetError> {
        self.check_consistent().map_err(DatasetError::Data)?;
        let n = self.len() as u64;
        let le32 = |v: &[u32]| -> Vec<u8> { v.iter().flat_map(|x| x.to_le_bytes()).collect() };
        let bools = |v: &[bool]| -> Vec<u8> { v.iter().map(|&b| b as u8).collect() };
        let cols: Vec<ColumnData<'_>> = vec![
            ("actions", "u32", n, Cow::Owned(le32(&self.actions))),
            (
                "rewards",
                "f32",
                n,
                Cow::Owned(self.rewards.iter().flat_map(|x| x.to_le_bytes()).collect()),
            ),
            ("terminated", "u8", n, Cow::Owned(bools(&self.terminated))),
            ("truncated", "u8", n, Cow::Owned(bools(&self.truncated))),
            ("episode", "u32", n, Cow::Owned(le32(&self.episode))),
            ("step", "u32", n, Cow::Owned(le32(&self.step))),
            (
                "frame_of",
                "u64",
                n,
                Cow::Owned(self.frame_of.iter().flat_map(|x| x.to_le_bytes()).collect()),
            ),
            (
                "frames",
                "u8",
                self.frames.len() as u64,
                Cow::Borrowed(&self.frames[..]),
            ),
        ];
        // Offsets are fixed-width in bincode: lay out with placeholders, measure, fill in.
        let mut header = FrameFileHeader {
            meta: self.meta.clone(),
            n_actions: self.n_actions,
            rows: n,
            n_frames: self.n_frames() as u64,
            side: SIDE as u32,
            stack: STACK as u32,
            episodes: self.episodes.clone(),
            columns: column_table(&cols, crc32),
        };
        write_file(
            path,
            FRAMES_MAGIC,
            FRAMES_VERSION,
            &mut header,
            |h| &mut h.columns,
            &cols,
        )
    }

    /// Refuses truncated, corrupted and version-mismatched files, each with its own error.
    pub fn load(path: &Path) -> Result<FrameDataset, DatasetError> {
        let io = |e| DatasetError::io(path, e);
        let p = || path.display().to_string();
        let (mut f, len, header) = open_header(path)?;
        let bad =
            |msg: String| -> DatasetError { FormatError::Inconsistent { path: p(), msg }.into() };
        if header.side as usize != SIDE || header.stack as usize != STACK {
            return Err(bad(format!(
                "frames are {0}×{0} in stacks of {1}, this anneal uses {SIDE}×{SIDE} in \
                 stacks of {STACK}",
                header.side, header.stack
            )));
        }
        // Every bound first (cheap), then read and check each column.
        check_bounds(&header.columns, len, &p())?;
        let mut take = |name: &str, dtype: &str, count: u64| -> Result<Vec<u8>, DatasetError> {
            let c = header
                .columns
                .iter()
                .find(|c| c.name == name)
                .ok_or_else(|| bad(format!("column {name} is missing")))?;
            let width = match dtype {
                "u8" => 1,
                "u32" | "f32" => 4,
                _ => 8,
            };
            if c.dtype != dtype || c.count != count || c.nbytes != count * width {
                return Err(bad(format!(
                    "column {name} is {} {} values in {} bytes, expected {count} {dtype} values",
                    c.count, c.dtype, c.nbytes
                )));
            }
            f.seek(SeekFrom::Start(c.offset)).map_err(io)?;
            let mut data = Vec::with_capacity(c.nbytes as usize);
            (&mut f).take(c.nbytes).read_to_end(&mut data).map_err(io)?;
            if (data.len() as u64) < c.nbytes {
                return Err(FormatError::Truncated {
                    path: p(),
                    what: format!("column {name} (the file shrank while being read)"),
                    needed: c.offset + c.nbytes,
                    len: c.offset + data.len() as u64,
                }
                .into());
            }
            let computed = crc32(&data);
            if computed != c.crc32 {
                return Err(FormatError::Corrupted {
                    path: p(),
                    what: format!("column {name}"),
                    stored: c.crc32,
                    computed,
                }
                .into());
            }
            Ok(data)
        };
        let n = header.rows;
        let u32s = |d: Vec<u8>| -> Vec<u32> {
            d.chunks_exact(4)
                .map(|c| u32::from_le_bytes(c.try_into().unwrap()))
                .collect()
        };
        let actions = u32s(take("actions", "u32", n)?);
        let rewards = take("rewards", "f32", n)?
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
            .collect();
        let terminated = take("terminated", "u8", n)?
            .iter()
            .map(|&x| x != 0)
            .collect();
        let truncated = take("truncated", "u8", n)?
            .iter()
            .map(|&x| x != 0)
            .collect();
        let episode = u32s(take("episode", "u32", n)?);
        let step = u32s(take("step", "u32", n)?);
        let frame_of = take("frame_of", "u64", n)?
            .chunks_exact(8)
            .map(|c| u64::from_le_bytes(c.try_into().unwrap()))
            .collect();
        let frames = take(
            "frames",
            "u8",
            header.n_frames.saturating_mul(FRAME_LEN as u64),
        )?;
        let ds = FrameDataset {
            meta: header.meta,
            n_actions: header.n_actions,
            frames,
            frame_of,
            actions,
            rewards,
            terminated,
            truncated,
            episode,
            step,
            episodes: header.episodes,
        };
        ds.check_consistent().map_err(bad)?;
        Ok(ds)
    }
}

/// Opens a frame dataset file and reads its checked header (magic, version, header CRC),
/// leaving the file positioned after it; also returns the file's length.
fn open_header(path: &Path) -> Result<(std::fs::File, u64, FrameFileHeader), DatasetError> {
    let io = |e| DatasetError::io(path, e);
    let p = || path.display().to_string();
    let mut f = std::fs::File::open(path).map_err(io)?;
    let len = f.metadata().map_err(io)?.len();
    let mut pre = [0u8; PREAMBLE];
    let got = read_up_to(&mut f, &mut pre).map_err(io)?;
    let pre = &pre[..got];
    if pre.len() >= 8 && &pre[..8] == crate::format::MAGIC {
        return Err(DatasetError::Unsupported(format!(
            "{}: an anneal vector dataset (magic ANNEALDS), not an Atari frame \
             dataset (ANNEALFR); read it with Dataset::load",
            p()
        )));
    }
    let (hlen, hcrc) = check_preamble(pre, len, FRAMES_MAGIC, FRAMES_VERSION, &p())?;
    let mut hbytes = vec![0u8; hlen as usize];
    f.read_exact(&mut hbytes).map_err(io)?;
    let header: FrameFileHeader = decode_header(&hbytes, hcrc, &p())?;
    Ok((f, len, header))
}

/// The metadata and the episode table of a frame dataset file, from its checked header alone
/// (no frames read: what a summary of many large files needs).
pub fn read_episodes(path: &Path) -> Result<(Metadata, Vec<FrameEpisode>), DatasetError> {
    let (_, _, header) = open_header(path)?;
    Ok((header.meta, header.episodes))
}

/// Reads until `buf` is full or the file ends; returns the number of bytes read.
fn read_up_to(f: &mut impl Read, buf: &mut [u8]) -> std::io::Result<usize> {
    let mut got = 0;
    while got < buf.len() {
        match f.read(&mut buf[got..]) {
            Ok(0) => break,
            Ok(k) => got += k,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(got)
}

/// CRC-32 (the same as `crc32fast::hash`), on several threads for large inputs.
fn crc32(bytes: &[u8]) -> u32 {
    const PAR_MIN: usize = 64 << 20;
    let threads = std::thread::available_parallelism()
        .map_or(1, |t| t.get())
        .min(8);
    if bytes.len() < PAR_MIN || threads < 2 {
        return crc32fast::hash(bytes);
    }
    let chunk = bytes.len().div_ceil(threads);
    let parts: Vec<crc32fast::Hasher> = std::thread::scope(|s| {
        let handles: Vec<_> = bytes
            .chunks(chunk)
            .map(|c| {
                s.spawn(move || {
                    let mut h = crc32fast::Hasher::new();
                    h.update(c);
                    h
                })
            })
            .collect();
        handles.into_iter().map(|h| h.join().unwrap()).collect()
    });
    let mut it = parts.into_iter();
    let mut total = it.next().unwrap_or_default();
    for h in it {
        total.combine(&h);
    }
    total.finalize()
}

/// The episode being built.
struct Open {
    first_frame: u64,
    start: u64,
    ret: f64,
    seed: Option<u64>,
    epsilon: Option<f64>,
}

/// Builds a [`FrameDataset`] episode by episode (collection, tests).
///
/// `begin_episode` opens an episode; `push` appends its steps; the step that terminates or
/// truncates it closes it (complete). Starting an episode while one is open closes the open
/// one as incomplete (its last transition marked truncated), as `finish` does; an open episode without any step is dropped. Wrong
/// frame lengths, actions out of range and steps outside an episode are programming errors and
/// panic.
pub struct FrameBuilder {
    ds: FrameDataset,
    open: Option<Open>,
}

fn check_frame(frame: &[u8], what: &str) {
    assert_eq!(
        frame.len(),
        FRAME_LEN,
        "FrameBuilder: {what} has {} bytes, a preprocessed frame is {SIDE}×{SIDE} = {FRAME_LEN}",
        frame.len()
    );
}

impl FrameBuilder {
    /// `meta.obs_shape` is set to `[4, 84, 84]` and `meta.act_shape` to `[]`.
    pub fn new(mut meta: Metadata, n_actions: u32) -> Self {
        meta.obs_shape = vec![STACK, SIDE, SIDE];
        meta.act_shape = vec![];
        FrameBuilder {
            ds: FrameDataset {
                meta,
                n_actions,
                frames: Vec::new(),
                frame_of: Vec::new(),
                actions: Vec::new(),
                rewards: Vec::new(),
                terminated: Vec::new(),
                truncated: Vec::new(),
                episode: Vec::new(),
                step: Vec::new(),
                episodes: Vec::new(),
            },
            open: None,
        }
    }
    /// Reserves room for `transitions` more transitions (and as many frames).
    pub fn reserve(&mut self, transitions: usize) {
        let d = &mut self.ds;
        d.frames.reserve(transitions * FRAME_LEN);
        d.frame_of.reserve(transitions);
        d.actions.reserve(transitions);
        d.rewards.reserve(transitions);
        d.terminated.reserve(transitions);
        d.truncated.reserve(transitions);
        d.episode.reserve(transitions);
        d.step.reserve(transitions);
    }
    /// Starts an episode with its reset frame (`FRAME_LEN` bytes).
    pub fn begin_episode(&mut self, first_frame: &[u8], seed: Option<u64>, epsilon: Option<f64>) {
        check_frame(first_frame, "the reset frame");
        self.close(false);
        self.open = Some(Open {
            first_frame: self.ds.n_frames() as u64,
            start: self.ds.len() as u64,
            ret: 0.0,
            seed,
            epsilon,
        });
        self.ds.frames.extend_from_slice(first_frame);
    }
    /// Appends one step of the current episode: the action taken, the reward, and the frame
    /// after the step (the true final frame when the episode ended).
    pub fn push(
        &mut self,
        action: u32,
        reward: f32,
        next_frame: &[u8],
        terminated: bool,
        truncated: bool,
    ) {
        check_frame(next_frame, "the frame after the step");
        assert!(
            action < self.ds.n_actions,
            "FrameBuilder: action {action} out of range (the env has {} actions)",
            self.ds.n_actions
        );
        let open = self
            .open
            .as_mut()
            .expect("FrameBuilder::push outside an episode: call begin_episode first");
        let d = &mut self.ds;
        let t = d.len() as u64 - open.start;
        d.frame_of.push(open.first_frame + t);
        d.actions.push(action);
        d.rewards.push(reward);
        d.terminated.push(terminated);
        d.truncated.push(truncated);
        d.episode.push(d.episodes.len() as u32);
        d.step.push(t as u32);
        d.frames.extend_from_slice(next_frame);
        open.ret += reward as f64;
        if terminated || truncated {
            self.close(true);
        }
    }
    /// Closes the open episode, if any (dropped when it has no step).
    fn close(&mut self, complete: bool) {
        let Some(open) = self.open.take() else {
            return;
        };
        let d = &mut self.ds;
        let len = d.len() as u64 - open.start;
        if len == 0 {
            d.frames.truncate(open.first_frame as usize * FRAME_LEN);
            return;
        }
        // Cut before it ended: truncated, as a time limit would end it (see FORMAT.md).
        if !complete {
            let last = d.len() - 1;
            d.truncated[last] = true;
        }
        d.episodes.push(FrameEpisode {
            id: d.episodes.len() as u32,
            first_frame: open.first_frame,
            start: open.start,
            len: len as u32,
            ret: open.ret,
            seed: open.seed,
            epsilon: open.epsilon,
            complete,
        });
    }
    /// Transitions so far.
    pub fn len(&self) -> usize {
        self.ds.len()
    }
    pub fn is_empty(&self) -> bool {
        self.ds.is_empty()
    }
    /// Closes the open episode (marked incomplete, its last transition truncated, if it has
    /// not ended) and returns the data.
    pub fn finish(mut self) -> FrameDataset {
        self.close(false);
        debug_assert_eq!(self.ds.check_consistent(), Ok(()));
        self.ds
    }
}

/// Uniform mini-batches (with replacement) of stacked transitions; allocates nothing per batch.
pub struct FrameSampler {
    rng: rand::rngs::StdRng,
    rows: Vec<u32>,
}

impl FrameSampler {
    /// Samples from all transitions of `ds`.
    pub fn new(ds: &FrameDataset, seed: u64) -> Self {
        Self::over(0..ds.len() as u32, seed)
    }
    /// Samples from the given transitions (e.g. a training split).
    pub fn over(rows: impl IntoIterator<Item = u32>, seed: u64) -> Self {
        FrameSampler {
            rng: rand::rngs::StdRng::seed_from_u64(seed),
            rows: rows.into_iter().collect(),
        }
    }
    /// The transitions it samples from.
    pub fn rows(&self) -> &[u32] {
        &self.rows
    }
    /// Fills `batch` with `batch.size` transitions; allocates nothing.
    pub fn sample_into(&mut self, ds: &FrameDataset, batch: &mut FrameBatch) {
        assert!(!self.rows.is_empty(), "sampling from an empty set of rows");
        let b = batch.size;
        assert!(
            batch.obs.len() == b * OBS_LEN
                && batch.next_obs.len() == b * OBS_LEN
                && batch.actions.len() == b
                && batch.rewards.len() == b
                && batch.terminal.len() == b
                && batch.index.len() == b,
            "FrameBatch buffers do not match its size {b} (make it with FrameBatch::new)"
        );
        for k in 0..b {
            let i = self.rows[self.rng.random_range(0..self.rows.len())] as usize;
            batch.index[k] = i as u32;
            ds.obs_into(i, &mut batch.obs[k * OBS_LEN..(k + 1) * OBS_LEN]);
            ds.next_obs_into(i, &mut batch.next_obs[k * OBS_LEN..(k + 1) * OBS_LEN]);
            batch.actions[k] = ds.actions[i];
            batch.rewards[k] = ds.rewards[i];
            batch.terminal[k] = if ds.terminated[i] { 1.0 } else { 0.0 };
        }
    }
}

/// The last 4 frames of each of `n` envs, for acting online (DQN, collection, evaluation).
/// Same padding as the dataset: after `reset`, the stack is the reset frame four times.
/// One contiguous buffer `[n × 4 × 84 × 84]`; `push` shifts the env's stack by one frame.
/// Before its first `reset` an env's stack is all zeros.
pub struct FrameStacker {
    n: usize,
    buf: Vec<u8>,
}

impl FrameStacker {
    pub fn new(n_envs: usize) -> Self {
        FrameStacker {
            n: n_envs,
            buf: vec![0; n_envs * OBS_LEN],
        }
    }
    /// Number of envs.
    pub fn n_envs(&self) -> usize {
        self.n
    }
    fn slot(&mut self, g: usize, frame: &[u8]) -> &mut [u8] {
        assert!(g < self.n, "FrameStacker: env {g} of {}", self.n);
        assert_eq!(
            frame.len(),
            FRAME_LEN,
            "FrameStacker: a frame is {SIDE}×{SIDE} = {FRAME_LEN} bytes"
        );
        &mut self.buf[g * OBS_LEN..(g + 1) * OBS_LEN]
    }
    /// Env `g` starts an episode with `frame`.
    pub fn reset(&mut self, g: usize, frame: &[u8]) {
        for dst in self.slot(g, frame).chunks_exact_mut(FRAME_LEN) {
            dst.copy_from_slice(frame);
        }
    }
    /// Env `g` stepped and shows `frame`.
    pub fn push(&mut self, g: usize, frame: &[u8]) {
        let s = self.slot(g, frame);
        s.copy_within(FRAME_LEN.., 0);
        s[OBS_LEN - FRAME_LEN..].copy_from_slice(frame);
    }
    /// Env `g`'s stack `[4, 84, 84]`, oldest first.
    pub fn stack(&self, g: usize) -> &[u8] {
        assert!(g < self.n, "FrameStacker: env {g} of {}", self.n);
        &self.buf[g * OBS_LEN..(g + 1) * OBS_LEN]
    }
    /// All envs' stacks `[n × 4 × 84 × 84]`, contiguous (a batch for a network).
    pub fn all(&self) -> &[u8] {
        &self.buf
    }
}

/// Episode-wise split of transition indices (train, validation): a `val_fraction` of the
/// episodes (chosen with `seed`) go to validation, so no episode is split across the two.
/// Both lists are sorted.
pub fn split_by_episode(ds: &FrameDataset, val_fraction: f64, seed: u64) -> (Vec<u32>, Vec<u32>) {
    let mut eps: Vec<usize> = (0..ds.episodes.len()).collect();
    eps.shuffle(&mut rand::rngs::StdRng::seed_from_u64(seed));
    let n_val = ((ds.episodes.len() as f64) * val_fraction).round() as usize;
    let (mut train, mut val) = (Vec::new(), Vec::new());
    for (k, &e) in eps.iter().enumerate() {
        let ep = &ds.episodes[e];
        let rows = ep.start as u32..(ep.start + ep.len as u64) as u32;
        if k < n_val {
            val.extend(rows);
        } else {
            train.extend(rows);
        }
    }
    train.sort_unstable();
    val.sort_unstable();
    (train, val)
}

/// Return statistics over the complete episodes, as `sample::return_stats` gives them for a
/// vector dataset.
pub fn frame_return_stats(ds: &FrameDataset) -> crate::sample::ReturnStats {
    crate::sample::episode_return_stats(
        ds.episodes
            .iter()
            .map(|e| (e.ret, e.start, e.len, e.complete)),
        &ds.terminated,
        &ds.truncated,
    )
}

//! TensorBoard event files, written without TensorFlow: the record format (length, masked
//! CRC-32C, a serialised `tensorflow.Event` protobuf, masked CRC-32C) and the three messages
//! a scalar needs, encoded by hand (crates/datasets/src/FORMAT.md, "TensorBoard event files").
//!
//! anneal's runs log to CSV files first (`metrics.csv`, `eval-during.csv`, an expert's
//! learning curve). A [`CsvMirror`] turns each row of such a file into one event whose step
//! is the row's step column and whose scalars are its other numeric cells, so TensorBoard
//! shows exactly what the CSV holds, at the same steps. Opening a mirror replaces the event
//! file an earlier process wrote for the same CSV and replays the CSV's rows into a new one,
//! so a resumed run (whose CSV was cut back to its checkpoint) has no stale or duplicate
//! points.

use std::fs::File;
use std::io::{self, BufWriter, Write};
use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

/// CRC-32C (Castagnoli), reflected polynomial 0x82F63B78, as TFRecord uses.
pub fn crc32c(data: &[u8]) -> u32 {
    const TABLE: [u32; 256] = {
        let mut t = [0u32; 256];
        let mut i = 0;
        while i < 256 {
            let mut c = i as u32;
            let mut k = 0;
            while k < 8 {
                c = if c & 1 != 0 {
                    0x82F6_3B78 ^ (c >> 1)
                } else {
                    c >> 1
                };
                k += 1;
            }
            t[i] = c;
            i += 1;
        }
        t
    };
    let mut c = !0u32;
    for &b in data {
        c = TABLE[((c ^ b as u32) & 0xff) as usize] ^ (c >> 8);
    }
    !c
}

/// TFRecord's masked CRC: `((c >> 15) | (c << 17)) + 0xa282ead8`.
pub fn masked_crc(data: &[u8]) -> u32 {
    let c = crc32c(data);
    (c.rotate_right(15)).wrapping_add(0xa282_ead8)
}

fn varint(out: &mut Vec<u8>, mut v: u64) {
    while v >= 0x80 {
        out.push((v as u8) | 0x80);
        v >>= 7;
    }
    out.push(v as u8);
}

fn field_bytes(out: &mut Vec<u8>, tag: u8, bytes: &[u8]) {
    out.push(tag);
    varint(out, bytes.len() as u64);
    out.extend_from_slice(bytes);
}

/// `Event { wall_time = 1 (double), step = 2 (int64), file_version = 3 (string) | summary = 5 }`
/// with `Summary { repeated Value value = 1 }`, `Value { tag = 1 (string), simple_value = 2
/// (float) }`.
fn event(
    wall_time: f64,
    step: i64,
    file_version: Option<&str>,
    scalars: &[(&str, f32)],
) -> Vec<u8> {
    let mut e = Vec::new();
    e.push(0x09);
    e.extend_from_slice(&wall_time.to_le_bytes());
    if step != 0 {
        e.push(0x10);
        varint(&mut e, step as u64);
    }
    if let Some(v) = file_version {
        field_bytes(&mut e, 0x1a, v.as_bytes());
    }
    if !scalars.is_empty() {
        let mut summary = Vec::new();
        for (tag, value) in scalars {
            let mut val = Vec::new();
            field_bytes(&mut val, 0x0a, tag.as_bytes());
            val.push(0x15);
            val.extend_from_slice(&value.to_le_bytes());
            field_bytes(&mut summary, 0x0a, &val);
        }
        field_bytes(&mut e, 0x2a, &summary);
    }
    e
}

fn now() -> f64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

/// One event file being written.
pub struct EventWriter {
    w: BufWriter<File>,
    path: PathBuf,
}

impl EventWriter {
    /// Creates `dir/events.out.tfevents.<unix seconds>.<host>.<source>` after removing the
    /// files an earlier writer of the same `source` left in `dir`, and writes the file-version
    /// event.
    pub fn create(dir: &Path, source: &str) -> io::Result<Self> {
        let suffix = format!(".{source}");
        for entry in std::fs::read_dir(dir)? {
            let name = entry?.file_name();
            let name = name.to_string_lossy();
            if name.starts_with("events.out.tfevents.") && name.ends_with(&suffix) {
                std::fs::remove_file(dir.join(&*name))?;
            }
        }
        let host = std::fs::read_to_string("/proc/sys/kernel/hostname")
            .map(|h| h.trim().replace(['.', '/'], "-"))
            .ok()
            .filter(|h| !h.is_empty())
            .unwrap_or_else(|| "localhost".into());
        let secs = now() as u64;
        let path = dir.join(format!("events.out.tfevents.{secs}.{host}{suffix}"));
        let mut w = EventWriter {
            w: BufWriter::new(File::create(&path)?),
            path,
        };
        w.record(&event(now(), 0, Some("brain.Event:2"), &[]))?;
        w.w.flush()?;
        Ok(w)
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    fn record(&mut self, data: &[u8]) -> io::Result<()> {
        let len = (data.len() as u64).to_le_bytes();
        self.w.write_all(&len)?;
        self.w.write_all(&masked_crc(&len).to_le_bytes())?;
        self.w.write_all(data)?;
        self.w.write_all(&masked_crc(data).to_le_bytes())
    }

    /// One event at `step` with the finite ones of `values` as scalars (TensorBoard stores
    /// them as f32); flushed, so TensorBoard sees it at once. Nothing is written when no
    /// value is finite.
    pub fn scalars(&mut self, step: i64, values: &[(&str, f64)]) -> io::Result<()> {
        let finite: Vec<(&str, f32)> = values
            .iter()
            .filter(|(_, v)| v.is_finite())
            .map(|&(t, v)| (t, v as f32))
            .collect();
        if finite.is_empty() {
            return Ok(());
        }
        self.record(&event(now(), step, None, &finite))?;
        self.w.flush()
    }
}

/// Mirrors the rows of one CSV file into an event file (see the crate doc).
pub struct CsvMirror {
    w: EventWriter,
    tags: Vec<String>,
    step_col: usize,
}

impl CsvMirror {
    /// Opens the mirror of the CSV at `csv` (whose header line is `header`, with the step in
    /// column `step_column`) as event file `source` in `dir`, each column's scalar tagged
    /// `prefix/column`; replays the rows `csv` already holds (none when it does not exist).
    pub fn open(
        dir: &Path,
        source: &str,
        csv: &Path,
        header: &str,
        step_column: &str,
        prefix: &str,
    ) -> io::Result<Self> {
        let cols: Vec<&str> = header.trim().split(',').collect();
        let step_col = cols.iter().position(|c| *c == step_column).ok_or_else(|| {
            io::Error::new(
                io::ErrorKind::InvalidInput,
                format!("CSV header {header:?} has no column {step_column:?}"),
            )
        })?;
        let mut m = CsvMirror {
            w: EventWriter::create(dir, source)?,
            tags: cols.iter().map(|c| format!("{prefix}/{c}")).collect(),
            step_col,
        };
        if let Ok(text) = std::fs::read_to_string(csv) {
            for line in text.lines().skip(1) {
                m.line(line)?;
            }
        }
        Ok(m)
    }

    /// Writes the event of one CSV row (as written to the CSV, without its newline): its
    /// numeric, finite cells except the step. A row without a numeric step is skipped.
    pub fn line(&mut self, line: &str) -> io::Result<()> {
        let cells: Vec<&str> = line.trim_end().split(',').collect();
        let Some(step) = cells
            .get(self.step_col)
            .and_then(|s| s.parse::<f64>().ok())
            .filter(|s| s.is_finite())
        else {
            return Ok(());
        };
        let values: Vec<(&str, f64)> = cells
            .iter()
            .enumerate()
            .filter(|(i, _)| *i != self.step_col && *i < self.tags.len())
            .filter_map(|(i, c)| c.parse::<f64>().ok().map(|v| (self.tags[i].as_str(), v)))
            .collect();
        self.w.scalars(step as i64, &values)
    }

    /// Extra scalars at `step` that the CSV does not hold (the stopping rule's event).
    pub fn scalars(&mut self, step: i64, values: &[(&str, f64)]) -> io::Result<()> {
        self.w.scalars(step, values)
    }

    pub fn path(&self) -> &Path {
        self.w.path()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc32c_check_value() {
        // The standard check value of CRC-32C.
        assert_eq!(crc32c(b"123456789"), 0xE306_9283);
        assert_eq!(crc32c(b""), 0);
    }

    #[test]
    fn varint_encoding() {
        let mut v = Vec::new();
        varint(&mut v, 300);
        assert_eq!(v, [0xac, 0x02]);
    }

    #[test]
    fn mirror_replays_existing_rows_and_replaces_the_old_file() {
        let dir = std::env::temp_dir().join(format!("anneal-tblog-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let csv = dir.join("m.csv");
        std::fs::write(&csv, "update,phase,loss\n50,bc,1.5\n100,bc,\n").unwrap();
        drop(CsvMirror::open(&dir, "m", &csv, "update,phase,loss", "update", "train").unwrap());
        let mut b =
            CsvMirror::open(&dir, "m", &csv, "update,phase,loss", "update", "train").unwrap();
        b.line("150,bc,0.5").unwrap();
        let files: Vec<_> = std::fs::read_dir(&dir)
            .unwrap()
            .filter_map(|e| e.ok())
            .filter(|e| e.file_name().to_string_lossy().contains("tfevents"))
            .collect();
        assert_eq!(files.len(), 1, "the earlier file is replaced");
        let bytes = std::fs::read(b.path()).unwrap();
        // file version + the rows with a finite scalar (50 and 150; 100 has none)
        let mut at = 0;
        let mut records = 0;
        while at < bytes.len() {
            let len = u64::from_le_bytes(bytes[at..at + 8].try_into().unwrap()) as usize;
            let lcrc = u32::from_le_bytes(bytes[at + 8..at + 12].try_into().unwrap());
            assert_eq!(lcrc, masked_crc(&bytes[at..at + 8]));
            let data = &bytes[at + 12..at + 12 + len];
            let dcrc = u32::from_le_bytes(bytes[at + 12 + len..at + 16 + len].try_into().unwrap());
            assert_eq!(dcrc, masked_crc(data));
            at += 16 + len;
            records += 1;
        }
        assert_eq!(records, 3);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}

//! `SHA256SUMS`: the checksums of a directory's files, in `sha256sum`'s own format
//! (`<64 hex>  <name>` per line, sorted by name), so `sha256sum -c SHA256SUMS` checks them by
//! hand too. Every checkpoint directory has one (written last, inside its atomic write: see
//! `anneal_learners::checkpoint::write_dir_atomically`), and so has every run directory for
//! its small files (`run.json`, `config.toml`, then `selection.json`, `policy.json`,
//! `metrics.csv` once the run ends, and `eval.json`, `eval.csv` once it is evaluated).
//! Readers check what they read against it, so a flipped bit or an edited file is refused
//! with its name instead of being resumed or evaluated.

use sha2::{Digest, Sha256};
use std::collections::BTreeMap;
use std::io::Read;
use std::path::Path;

/// The name of the checksum file.
pub const FILE: &str = "SHA256SUMS";

/// The SHA-256 of a file's contents, as lowercase hex (read in 1 MiB pieces).
pub fn hash_file(path: &Path) -> std::io::Result<String> {
    let mut f = std::fs::File::open(path)?;
    let mut h = Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    loop {
        let n = f.read(&mut buf)?;
        if n == 0 {
            break;
        }
        h.update(&buf[..n]);
    }
    Ok(crate::hex(&h.finalize()))
}

/// The checksums of `dir/SHA256SUMS`, by file name; `None` when the directory has none.
pub fn read(dir: &Path) -> Result<Option<BTreeMap<String, String>>, String> {
    let p = dir.join(FILE);
    let text = match std::fs::read_to_string(&p) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(format!("{FILE}: {e}")),
    };
    let mut out = BTreeMap::new();
    for (i, line) in text.lines().enumerate() {
        let bad = || format!("{FILE}:{}: not a `<sha256>  <name>` line", i + 1);
        let (h, name) = line.split_once("  ").ok_or_else(bad)?;
        if h.len() != 64 || !h.bytes().all(|b| b.is_ascii_hexdigit()) || name.is_empty() {
            return Err(bad());
        }
        out.insert(name.to_string(), h.to_ascii_lowercase());
    }
    Ok(Some(out))
}

/// The regular files of `dir` a checksum file covers: all but itself and hidden names
/// (temporary files and locks start with '.').
pub fn covered_files(dir: &Path) -> std::io::Result<Vec<String>> {
    let mut names = Vec::new();
    for e in std::fs::read_dir(dir)? {
        let e = e?;
        let name = e.file_name().to_string_lossy().into_owned();
        if name != FILE && !name.starts_with('.') && e.file_type()?.is_file() {
            names.push(name);
        }
    }
    names.sort();
    Ok(names)
}

/// Writes `dir/SHA256SUMS` for the files `names` of `dir` that exist, replacing the file
/// atomically.
pub fn write(dir: &Path, names: &[String]) -> Result<(), String> {
    let mut sums = BTreeMap::new();
    hash_into(dir, &mut sums, names.iter().map(String::as_str))?;
    rewrite(dir, &sums)
}

/// Lists the files `names` of `dir` in its `SHA256SUMS` with their hashes now, keeping every
/// other entry as it was: not hashed again, so a file that changed since it was listed stays a
/// mismatch. A name whose file is missing is dropped from the list. A directory without a
/// list is left without one (it was written before anneal kept checksums, and a partial list
/// would read as a damaged one).
pub fn relist(dir: &Path, names: &[&str]) -> Result<(), String> {
    let Some(mut sums) = read(dir)? else {
        return Ok(());
    };
    hash_into(dir, &mut sums, names.iter().copied())?;
    rewrite(dir, &sums)
}

/// Puts the hash of each file `names` of `dir` into `sums`, and drops a name whose file is
/// missing from it.
fn hash_into<'a>(
    dir: &Path,
    sums: &mut BTreeMap<String, String>,
    names: impl IntoIterator<Item = &'a str>,
) -> Result<(), String> {
    for name in names {
        match hash_file(&dir.join(name)) {
            Ok(h) => {
                sums.insert(name.to_string(), h);
            }
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                sums.remove(name);
            }
            Err(e) => return Err(format!("{name}: {e}")),
        }
    }
    Ok(())
}

/// Drops `names` from `dir`'s `SHA256SUMS`, keeping every other entry as it was (no list: left
/// without one).
pub fn unlist(dir: &Path, names: &[&str]) -> Result<(), String> {
    let Some(mut sums) = read(dir)? else {
        return Ok(());
    };
    for name in names {
        sums.remove(*name);
    }
    rewrite(dir, &sums)
}

/// Replaces `dir/SHA256SUMS` atomically with `sums`, in `sha256sum`'s format, sorted by name.
fn rewrite(dir: &Path, sums: &BTreeMap<String, String>) -> Result<(), String> {
    let text: String = sums.iter().map(|(n, h)| format!("{h}  {n}\n")).collect();
    crate::atomic_write(&dir.join(FILE), text.as_bytes()).map_err(|e| e.to_string())
}

/// Writes `dir/SHA256SUMS` for every file of `dir` ([`covered_files`]).
pub fn write_all(dir: &Path) -> Result<(), String> {
    let names = covered_files(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    write(dir, &names)
}

/// What [`verify`] found.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verified {
    /// Every file asked for is listed and matches.
    Ok,
    /// The directory has no `SHA256SUMS` (written before anneal kept checksums).
    NoSums,
}

/// Checks the files `names` of `dir` (all listed ones with `None`) against its
/// `SHA256SUMS`. A listed file that is missing or differs is an error naming it (by its name
/// in `dir`: the caller says which directory); with `strict`, so is a file of `names` (or,
/// with `None`, any file of the directory) that the list does not cover.
pub fn verify(dir: &Path, names: Option<&[&str]>, strict: bool) -> Result<Verified, String> {
    let Some(sums) = read(dir)? else {
        return Ok(Verified::NoSums);
    };
    let wanted: Vec<String> = match names {
        Some(n) => n.iter().map(|s| s.to_string()).collect(),
        None => {
            let mut all: Vec<String> = sums.keys().cloned().collect();
            if strict {
                for f in covered_files(dir).map_err(|e| format!("{}: {e}", dir.display()))? {
                    if !sums.contains_key(&f) {
                        all.push(f);
                    }
                }
            }
            all
        }
    };
    for name in &wanted {
        let Some(want) = sums.get(name) else {
            if strict {
                return Err(format!(
                    "{name} is not in {FILE}: the file was added after the directory was written"
                ));
            }
            continue;
        };
        let got = match hash_file(&dir.join(name)) {
            Ok(h) => h,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                return Err(format!("{name} is missing (it is listed in {FILE})"))
            }
            Err(e) => return Err(format!("{name}: {e}")),
        };
        if &got != want {
            return Err(format!(
                "{name} does not match its checksum in {FILE}: the file changed after it was \
                 written (a damaged disk or copy, or an edit); restore it from a backup or rerun"
            ));
        }
    }
    Ok(Verified::Ok)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn written_sums_check_out_and_every_change_is_named() {
        let d = std::env::temp_dir().join(format!("anneal-sums-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        std::fs::write(d.join("a.bin"), [1u8, 2, 3]).unwrap();
        std::fs::write(d.join("b.json"), "{}").unwrap();
        std::fs::write(d.join(".lock"), "").unwrap();
        assert_eq!(verify(&d, None, true), Ok(Verified::NoSums));
        write_all(&d).unwrap();
        let text = std::fs::read_to_string(d.join(FILE)).unwrap();
        // sha256sum's format, sorted, hidden files left out.
        assert_eq!(
            text,
            "039058c6f2c0cb492c533b0a4d14ef77cc0f78abccced5287d84a1a2011cfb81  a.bin\n\
             44136fa355b3678a1146ad16f7e8649e94fb4fc21fe77e8310c060f61caaff8a  b.json\n"
        );
        assert_eq!(verify(&d, None, true), Ok(Verified::Ok));
        std::fs::write(d.join("a.bin"), [1u8, 2, 4]).unwrap();
        let e = verify(&d, None, true).unwrap_err();
        assert!(e.starts_with("a.bin does not match its checksum"), "{e}");
        // Only what is asked for is read.
        assert_eq!(verify(&d, Some(&["b.json"]), false), Ok(Verified::Ok));
        std::fs::write(d.join("a.bin"), [1u8, 2, 3]).unwrap();
        std::fs::write(d.join("c.txt"), "new").unwrap();
        let e = verify(&d, None, true).unwrap_err();
        assert!(e.starts_with("c.txt is not in SHA256SUMS"), "{e}");
        assert_eq!(verify(&d, None, false), Ok(Verified::Ok));
        std::fs::remove_file(d.join("c.txt")).unwrap();
        std::fs::remove_file(d.join("b.json")).unwrap();
        let e = verify(&d, None, true).unwrap_err();
        assert_eq!(e, "b.json is missing (it is listed in SHA256SUMS)");
        std::fs::write(d.join(FILE), "zz  a.bin\n").unwrap();
        let e = verify(&d, None, true).unwrap_err();
        assert_eq!(e, "SHA256SUMS:1: not a `<sha256>  <name>` line");
        std::fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn relisting_adds_what_is_asked_and_keeps_the_rest_as_it_was() {
        let d = std::env::temp_dir().join(format!("anneal-relist-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        std::fs::write(d.join("a.bin"), [1u8, 2, 3]).unwrap();
        // No list: none is made, since a partial one would read as damaged.
        relist(&d, &["a.bin"]).unwrap();
        assert!(!d.join(FILE).exists());
        write(&d, &["a.bin".to_string()]).unwrap();
        std::fs::write(d.join("e.json"), "{}").unwrap();
        relist(&d, &["e.json", "gone.csv"]).unwrap();
        assert_eq!(
            read(&d).unwrap().unwrap().keys().collect::<Vec<_>>(),
            ["a.bin", "e.json"]
        );
        assert_eq!(verify(&d, None, true), Ok(Verified::Ok));
        // A file changed since it was listed is not blessed by relisting another.
        std::fs::write(d.join("a.bin"), [9u8]).unwrap();
        std::fs::write(d.join("e.json"), "[]").unwrap();
        relist(&d, &["e.json"]).unwrap();
        let e = verify(&d, None, false).unwrap_err();
        assert!(e.starts_with("a.bin does not match its checksum"), "{e}");
        assert_eq!(verify(&d, Some(&["e.json"]), false), Ok(Verified::Ok));
        // Unlisting drops the name and keeps the rest.
        unlist(&d, &["e.json"]).unwrap();
        assert_eq!(
            read(&d).unwrap().unwrap().keys().collect::<Vec<_>>(),
            ["a.bin"]
        );
        std::fs::remove_dir_all(&d).unwrap();
    }
}

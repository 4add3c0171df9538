//! The benchmark harness of `anneal bench`: each benchmark measures anneal against its peers
//! in the same run, in interleaved rounds on the same machine, and writes its figures as JSON
//! (and, for [`all`] and [`scaling`], a markdown report).
//!
//! One module per benchmark, each an `Options` and a `run` that returns the JSON it wrote:
//! [`env`] (the bridge against gymnasium loops, AsyncVectorEnv and a multiprocessing Pipe),
//! [`eval`] (batch evaluation against a gymnasium loop), [`train`] (the learners' updates/s
//! against PyTorch, JAX and d3rlpy), [`scaling`] (the continuation update over batch × width)
//! [`ppo`] (`expert train --algo ppo`'s learner against a PyTorch PPO) and [`all`] (the others
//! one after another, plus collection, into one report). [`peers`]
//! runs the peers of `scripts/peers/`, [`flops`] counts the matmul work of each update.
//!
//! The `anneal` binary (`crates/cli/src/bench.rs`) turns its arguments into the `Options` and
//! hands each `run` an [`Output`]: the text a benchmark prints as it goes (its rows, its
//! tables) and what it is measuring now.

/// `outln!(out, "…", args)`: one line of report text to an [`Output`], as `println!` writes it.
macro_rules! outln {
    ($out:expr) => {
        $out.report("\n")
    };
    ($out:expr, $($arg:tt)*) => {
        $out.report(&format!("{}\n", format_args!($($arg)*)))
    };
}

/// `progress!(out, "…", args)`: one line of progress to an [`Output`].
macro_rules! progress {
    ($out:expr, $($arg:tt)*) => {
        $out.progress(&format!($($arg)*))
    };
}

mod actions;
pub mod all;
pub mod env;
pub mod eval;
pub mod flops;
mod machine;
pub mod peers;
pub mod ppo;
pub mod scaling;
pub mod train;

pub use actions::RandomActions;
pub use peers::Peer;

/// `doc` with the machine's fingerprint (`anneal_datasets::machine`: CPU, ISA features, the
/// gemm kernel, commit) under `fingerprint`, as every dataset header and run.json has it: a
/// speed figure is this CPU's.
pub(crate) fn with_fingerprint(mut doc: serde_json::Value) -> serde_json::Value {
    if let Some(o) = doc.as_object_mut() {
        o.insert(
            "fingerprint".into(),
            serde_json::to_value(anneal_datasets::machine::Machine::this())
                .expect("a fingerprint serialises"),
        );
    }
    doc
}

/// The last line of a peer's stdout that is a JSON object, parsed (peers may print other lines
/// before it); `what` names the peer in the errors.
pub(crate) fn last_json_line(stdout: &[u8], what: &str) -> anyhow::Result<serde_json::Value> {
    use anyhow::Context;
    let text = String::from_utf8_lossy(stdout);
    let line = text
        .lines()
        .rev()
        .find(|l| l.trim_start().starts_with('{'))
        .with_context(|| format!("{what} printed no JSON: {text}"))?;
    serde_json::from_str(line).with_context(|| format!("{what} output: {line}"))
}

/// Writes a report's JSON whole or not at all.
pub(crate) fn write_json(path: &std::path::Path, doc: &serde_json::Value) -> anyhow::Result<()> {
    let text = serde_json::to_string_pretty(doc)? + "\n";
    anneal_datasets::atomic_write(path, text.as_bytes())
        .map_err(|e| anyhow::anyhow!("writing {}: {e}", path.display()))
}

/// Where a benchmark's text goes while it runs (the CLI: `report` to stdout, `progress` to
/// stderr).
pub trait Output {
    /// Report text (rows, tables, the files written), every line ending in `\n`.
    fn report(&mut self, text: &str);
    /// One line (no `\n`) saying what is being measured now.
    fn progress(&mut self, line: &str);
}

/// The median of `v` (the upper one for an even count); NaN when empty.
pub fn median(v: &[f64]) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    let mut v = v.to_vec();
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

#[cfg(test)]
mod tests {
    use super::median;

    #[test]
    fn the_median_is_the_upper_one_and_nan_when_empty() {
        assert_eq!(median(&[3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(&[4.0, 1.0, 3.0, 2.0]), 3.0);
        assert!(median(&[]).is_nan());
    }
}

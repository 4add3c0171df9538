//! The machine a result was made on (issue 43): the CPU model, the ISA features that change
//! floating-point results (AVX2, FMA, AVX-512), the gemm kernel path those select, and
//! anneal's commit. Recorded in every dataset header (`Metadata::extra`, key `machine`, beside
//! the sidecar's MuJoCo, gymnasium and numpy versions) and every `run.json`, printed by
//! `anneal dataset info`, and named by `anneal compare` when one cell mixes machines: results
//! hold in distribution across CPUs, but not always to the digit.

use serde::{Deserialize, Serialize};
use std::path::Path;

/// A machine's fingerprint.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Machine {
    /// `/proc/cpuinfo`'s model name, with its family and model numbers (a model name alone
    /// can be as vague as "AMD EPYC").
    pub cpu: String,
    /// Of the features that change results: those this CPU has (`avx2`, `fma`, `avx512f`).
    pub features: Vec<String>,
    /// The matmul kernel gemm picks here at run time: `avx512f` (x86-v4), `avx2+fma` (x86-v3)
    /// or `generic`.
    pub gemm: String,
    /// anneal's git commit (12 hex digits, `-dirty` with uncommitted changes), where the
    /// binary's repository is at hand.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub commit: Option<String>,
}

impl Machine {
    /// This machine.
    pub fn this() -> Machine {
        let mut features = Vec::new();
        #[cfg(target_arch = "x86_64")]
        {
            for (name, has) in [
                ("avx2", std::arch::is_x86_feature_detected!("avx2")),
                ("fma", std::arch::is_x86_feature_detected!("fma")),
                ("avx512f", std::arch::is_x86_feature_detected!("avx512f")),
            ] {
                if has {
                    features.push(name.to_string());
                }
            }
        }
        let has = |f: &str| features.iter().any(|x| x == f);
        let gemm = if has("avx512f") {
            "avx512f"
        } else if has("avx2") && has("fma") {
            "avx2+fma"
        } else {
            "generic"
        }
        .to_string();
        Machine {
            cpu: cpu_model(),
            features,
            gemm,
            commit: commit(),
        }
    }

    /// The features, space-separated (`no AVX2/FMA/AVX-512` when it has none).
    pub fn features_text(&self) -> String {
        if self.features.is_empty() {
            "no AVX2/FMA/AVX-512".to_string()
        } else {
            self.features.join(" ")
        }
    }

    /// One line: `CPU; features; gemm KERNEL; commit C`.
    pub fn summary(&self) -> String {
        format!(
            "{}; {}; gemm {}; commit {}",
            self.cpu,
            self.features_text(),
            self.gemm,
            self.commit.as_deref().unwrap_or("unknown")
        )
    }

    /// What decides floating-point results (the commit aside): the CPU and its kernels.
    pub fn numerics(&self) -> String {
        format!(
            "{}; {}; gemm {}",
            self.cpu,
            self.features.join(" "),
            self.gemm
        )
    }

    /// The fingerprint in a dataset header's `extra` facts (key `machine`), if it has one.
    pub fn from_extra(extra: &[(String, String)]) -> Option<Machine> {
        let (_, v) = extra.iter().find(|(k, _)| k == "machine")?;
        serde_json::from_str(v).ok()
    }

    /// The `extra` fact that records it in a dataset header.
    pub fn to_extra(&self) -> (String, String) {
        (
            "machine".into(),
            serde_json::to_string(self).expect("a fingerprint serialises"),
        )
    }
}

fn cpu_model() -> String {
    let text = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let field = |name: &str| {
        text.lines()
            .find(|l| l.split(':').next().map(str::trim) == Some(name))
            .and_then(|l| l.split_once(':'))
            .map(|(_, v)| v.trim().to_string())
    };
    let name = field("model name").unwrap_or_else(|| std::env::consts::ARCH.to_string());
    match (field("cpu family"), field("model")) {
        (Some(f), Some(m)) => format!("{name} (family {f}, model {m})"),
        _ => name,
    }
}

/// anneal's commit, from the repository this binary was built from, where it is at hand.
fn commit() -> Option<String> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).parent()?.parent()?;
    if !root.join(".git").exists() {
        return None;
    }
    let git = |args: &[&str]| {
        std::process::Command::new("git")
            .arg("-C")
            .arg(root)
            .args(args)
            .stderr(std::process::Stdio::null())
            .output()
            .ok()
            .filter(|o| o.status.success())
            .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
    };
    let head = git(&["rev-parse", "--short=12", "HEAD"])?;
    let dirty =
        git(&["status", "--porcelain", "--untracked-files=no"]).is_some_and(|s| !s.is_empty());
    Some(if dirty { format!("{head}-dirty") } else { head })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn this_machine_is_described_and_round_trips_through_a_header() {
        let m = Machine::this();
        assert!(!m.cpu.is_empty());
        assert!(["avx512f", "avx2+fma", "generic"].contains(&m.gemm.as_str()));
        if m.gemm == "avx512f" {
            assert!(m.features.contains(&"avx512f".to_string()));
        }
        let extra = vec![("sidecar".to_string(), "{}".to_string()), m.to_extra()];
        assert_eq!(Machine::from_extra(&extra), Some(m.clone()));
        assert!(m.summary().contains(&m.gemm));
    }
}

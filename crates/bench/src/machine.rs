//! What a report says about where and when it ran: the machine, the commit, the time, the
//! Python side's versions.

use serde_json::{json, Value};
use std::path::Path;

/// The CPU (its model name with family and model numbers, and the ISA features that change
/// speed and results: a model name alone can be as vague as "AMD EPYC"), its cores and the
/// memory in GiB (from /proc; "unknown" elsewhere).
pub(crate) fn machine() -> Value {
    let m = anneal_datasets::machine::Machine::this();
    let cpu = format!("{}, {}", m.cpu, m.features_text());
    let mem_gib = std::fs::read_to_string("/proc/meminfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("MemTotal"))
                .and_then(|l| l.split_whitespace().nth(1))
                .and_then(|k| k.parse::<f64>().ok())
        })
        .map(|kb| kb / 1024.0 / 1024.0);
    json!({
        "cpu": cpu,
        "cores": std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1),
        "memory_gib": mem_gib,
    })
}

/// The short commit of the working tree the report was run on ("unknown" outside git).
pub(crate) fn commit() -> String {
    std::process::Command::new("git")
        .args(["rev-parse", "--short", "HEAD"])
        .output()
        .ok()
        .filter(|o| o.status.success())
        .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
        .unwrap_or_else(|| "unknown".into())
}

/// The time now, `YYYY-MM-DD HH:MM UTC`.
pub(crate) fn utc_now() -> String {
    std::process::Command::new("date")
        .args(["-u", "+%Y-%m-%d %H:%M UTC"])
        .output()
        .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
        .unwrap_or_default()
}

/// Versions of the Python side (and of torch in the peer's venv, when there).
pub(crate) fn python_versions(python: &Path, modules: &[&str]) -> String {
    let code = format!(
        "import importlib, json, sys\nout = {{'python': sys.version.split()[0]}}\nfor m in {modules:?}:\n    try:\n        out[m] = importlib.import_module(m).__version__\n    except Exception:\n        pass\nprint(json.dumps(out))"
    );
    std::process::Command::new(python)
        .args(["-c", &code])
        .output()
        .ok()
        .filter(|o| o.status.success())
        .and_then(|o| serde_json::from_slice::<Value>(&o.stdout).ok())
        .and_then(|v| {
            v.as_object().map(|m| {
                m.iter()
                    .map(|(k, v)| format!("{k} {}", v.as_str().unwrap_or("?")))
                    .collect::<Vec<_>>()
                    .join(", ")
            })
        })
        .unwrap_or_else(|| format!("({} could not be asked)", python.display()))
}

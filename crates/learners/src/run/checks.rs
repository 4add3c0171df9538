//! What a run refuses before it writes anything: a config or dataset that does not fit, a
//! size this machine's memory or disk cannot hold, a resume or a fork that would not continue
//! the same run ([`check_resume`], [`check_fork`], [`FORK_KEYS`]); and the checks of a run's
//! files against its `SHA256SUMS` before a result is read from them ([`verify_finished`]).

use super::{run_dir_err, RunInfo, RunOptions, EVAL_FILES, RUN_FILES};
use crate::checkpoint;
use crate::config::{Algo, TrainConfig};
use crate::LearnerError;
use anneal_datasets::Dataset;
use std::path::Path;

/// The checks before anything is read or written: the config (as the algorithm that runs),
/// the dataset, the memory a run needs and, for a new run, the disk.
pub(super) fn check_inputs(
    cfg: &TrainConfig,
    ds: &Dataset,
    opts: &RunOptions,
) -> Result<(), LearnerError> {
    // Checked as the algorithm that runs (`--algo` may differ from the file's `algo`).
    TrainConfig {
        algo: opts.algo,
        ..cfg.clone()
    }
    .validate()?;
    check_dataset(cfg, ds)?;
    check_memory(cfg, opts.algo, ds.obs_dim, ds.act_dim)?;
    if !opts.resume {
        check_disk(cfg, ds.obs_dim, ds.act_dim, &opts.out)?;
    }
    Ok(())
}

/// Refuses `--resume` with `--from`, and a fork its source does not allow (`info`: this
/// run's `run.json`). Run before the run directory is made: a refused fork leaves nothing
/// behind.
pub(super) fn check_start(
    cfg: &TrainConfig,
    opts: &RunOptions,
    info: &RunInfo,
) -> Result<(), LearnerError> {
    let run_dir_err = run_dir_err(&opts.out);
    if opts.from.is_some() && opts.resume {
        return Err(run_dir_err(
            "--resume continues a run and --from starts a new one: pass one of them".into(),
        ));
    }
    if let Some(from) = &opts.from {
        check_fork(from, cfg, info)
            .map_err(|m| run_dir_err(format!("cannot fork --from {}: {m}", from.display())))?;
    }
    Ok(())
}

/// Checks that the dataset fits the config and is usable.
pub fn check_dataset(cfg: &TrainConfig, ds: &Dataset) -> Result<(), LearnerError> {
    if let Some(o) = cfg.obs_dim {
        if o != ds.obs_dim {
            return Err(LearnerError::Mismatch(format!(
                "the config expects {o} observation dimensions, the dataset ({}) has {}",
                ds.meta.env_id, ds.obs_dim
            )));
        }
    }
    if let Some(a) = cfg.act_dim {
        if a != ds.act_dim {
            return Err(LearnerError::Mismatch(format!(
                "the config expects {a} action dimensions, the dataset ({}) has {}",
                ds.meta.env_id, ds.act_dim
            )));
        }
    }
    if let Some(env) = &cfg.env {
        if env != &ds.meta.env_id {
            return Err(LearnerError::Mismatch(format!(
                "the config is for {env}, the dataset is from {}",
                ds.meta.env_id
            )));
        }
    }
    if ds.is_empty() {
        return Err(LearnerError::Data("the dataset has no transitions".into()));
    }
    ds.check_finite().map_err(|e| match e {
        // Already says "data: ...".
        anneal_datasets::DatasetError::Data(m) => LearnerError::Data(m),
        e => LearnerError::Data(e.to_string()),
    })?;
    Ok(())
}

/// About how many bytes one update's activations take, per the config: for each sample of
/// the batch, the critic ensemble (online and target, each layer's values, gradients and a
/// working copy) and the policy, times the action samples a baseline draws per state. An
/// order of magnitude, to refuse a size no machine here can hold before anything is built.
pub fn update_bytes(cfg: &TrainConfig, algo: Algo, obs_dim: usize, act_dim: usize) -> u128 {
    let critic: u128 = cfg.critic_hidden.iter().map(|&h| h as u128).sum::<u128>() + 1;
    let policy: u128 =
        cfg.policy_hidden.iter().map(|&h| h as u128).sum::<u128>() + 2 * act_dim as u128;
    let per_state =
        cfg.num_critics as u128 * 2 * critic * 3 + policy * 3 + (2 * obs_dim + act_dim) as u128;
    let samples = crate::registry::samples_per_state(cfg, algo);
    cfg.batch_size as u128 * per_state * samples * 4
}

/// `MemAvailable` of `/proc/meminfo`, in bytes (None where it cannot be read).
pub fn available_memory() -> Option<u128> {
    let text = std::fs::read_to_string("/proc/meminfo").ok()?;
    let line = text.lines().find(|l| l.starts_with("MemAvailable:"))?;
    let kb: u128 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

/// About how many bytes the networks' parameters take, per the config: the critic ensemble's
/// weights (online, target, gradients and Adam's two moments) and π's and β's (online,
/// gradients, two moments). Returned as (critics, policies).
pub fn parameter_bytes(cfg: &TrainConfig, obs_dim: usize, act_dim: usize) -> (u128, u128) {
    let dense = |sizes: &[usize]| -> u128 {
        sizes
            .windows(2)
            .map(|w| (w[0] as u128 + 1) * w[1] as u128)
            .sum()
    };
    let mut c = vec![obs_dim + act_dim];
    c.extend(&cfg.critic_hidden);
    c.push(1);
    let mut p = vec![obs_dim];
    if cfg.policy == crate::config::PolicyKind::Mlp {
        p.extend(&cfg.policy_hidden);
    }
    p.push(2 * act_dim);
    let critics = cfg.num_critics as u128 * dense(&c) * 5 * 4;
    let policies = 2 * dense(&p) * 4 * 4;
    (critics, policies)
}

/// Refuses a run whose networks and batch would not fit in this machine's memory, before
/// anything is built or written, naming what to lower.
fn check_memory(cfg: &TrainConfig, algo: Algo, od: usize, ad: usize) -> Result<(), LearnerError> {
    let batch = update_bytes(cfg, algo, od, ad);
    let (critics, policies) = parameter_bytes(cfg, od, ad);
    let need = batch + critics + policies;
    let gib = |b: u128| b as f64 / (1u64 << 30) as f64;
    match available_memory() {
        Some(avail) if need > avail => {
            let lower = if critics >= batch && critics >= policies {
                format!(
                    "critic_hidden = {:?} with num_critics = {} (the paper's: [400, 300], 4)",
                    cfg.critic_hidden, cfg.num_critics
                )
            } else if policies >= batch {
                format!(
                    "policy_hidden = {:?} (or policy = \"linear\", the paper's)",
                    cfg.policy_hidden
                )
            } else {
                format!("batch_size = {} (the paper's is 100)", cfg.batch_size)
            };
            Err(LearnerError::Config(format!(
                "{algo} with this config needs about {:.1} GiB (the critics' weights {:.1}, the \
                 policies' {:.1}, one update's batch {:.1}); this machine has {:.1} GiB \
                 available: lower {lower}",
                gib(need),
                gib(critics),
                gib(policies),
                gib(batch),
                gib(avail)
            )))
        }
        _ => Ok(()),
    }
}

/// Refuses a run whose checkpoints and metrics would not fit on the disk of `out`, before
/// anything is written: two whole checkpoints (the newest and the one replacing it), the
/// policies every checkpoint keeps, and `metrics.csv`.
fn check_disk(cfg: &TrainConfig, od: usize, ad: usize, out: &Path) -> Result<(), LearnerError> {
    let (critics, policies) = parameter_bytes(cfg, od, ad);
    // A whole checkpoint holds four of the five copies parameter_bytes counts.
    let whole = (critics + policies) * 4 / 5;
    let acting = policies / 8 + 4096;
    let checkpoints = (cfg.total_updates / cfg.checkpoint_every.max(1)
        + cfg.total_updates / cfg.tau_every.max(1)
        + 2) as u128;
    let metrics = (cfg.total_updates / cfg.log_every.max(1) + 1) as u128 * 256;
    let need = 2 * whole + checkpoints * acting + metrics;
    let Some(free) = anneal_datasets::available_disk(out) else {
        return Ok(());
    };
    if need > free as u128 {
        let mib = |b: u128| b as f64 / (1u64 << 20) as f64;
        return Err(LearnerError::RunDir {
            path: out.to_path_buf(),
            msg: format!(
                "its checkpoints and metrics need about {:.1} MiB and the disk has {:.1} MiB \
                 free; free some space, choose another --out, or raise checkpoint_every",
                mib(need),
                mib(free as u128)
            ),
        });
    }
    Ok(())
}

/// What a resumed run must share with the run it continues (`old`, from its `run.json`):
/// everything that determines the result. The message names each difference in the user's
/// terms.
pub fn check_resume(old: &RunInfo, now: &RunInfo) -> Result<(), String> {
    let mut diff = Vec::new();
    if old.algo != now.algo {
        diff.push(format!("--algo was {}, now {}", old.algo, now.algo));
    }
    if old.seed != now.seed {
        diff.push(format!("--seed was {}, now {}", old.seed, now.seed));
    }
    if (old.obs_dim, old.act_dim) != (now.obs_dim, now.act_dim) {
        diff.push(format!(
            "the dataset's observation × action sizes were {}×{}, now {}×{}",
            old.obs_dim, old.act_dim, now.obs_dim, now.act_dim
        ));
    }
    if let (Some(a), Some(b)) = (&old.dataset_sha256, &now.dataset_sha256) {
        if a != b {
            diff.push(format!(
                "the dataset's content differs (the run trained on {} with content sha256 {}, \
                 --dataset {} has {})",
                old.dataset.as_deref().unwrap_or("?"),
                &a[..16.min(a.len())],
                now.dataset.as_deref().unwrap_or("?"),
                &b[..16.min(b.len())]
            ));
        }
    }
    if let (Some(a), Some(b)) = (&old.backend, &now.backend) {
        if a != b {
            diff.push(format!(
                "--backend was {a}, now {b} (the result would not be the same run's)"
            ));
        }
    }
    if diff.is_empty() {
        Ok(())
    } else {
        Err(diff.join("; "))
    }
}

/// The config keys a fork may change: what only matters after behavior cloning.
pub const FORK_KEYS: [&str; 13] = [
    "algo",
    "label",
    "target_kl",
    "actor_log_std",
    "total_updates",
    "tau0",
    "tau_decay",
    "tau_every",
    "constant_tau",
    "var_threshold",
    "stop_at_trigger",
    "checkpoint_every",
    "log_every",
];

/// Checks that a run with config `cfg` on the data of `now` may start from the checkpoint
/// `from` of another run: the end of its behavior cloning, with its training state; the same
/// data, seed, sizes and backend; a config that differs only in [`FORK_KEYS`]; an algorithm of
/// the continuation family on both sides.
pub fn check_fork(from: &Path, cfg: &TrainConfig, now: &RunInfo) -> Result<(), String> {
    let m = checkpoint::list(from.parent().unwrap_or(Path::new(".")))
        .map_err(|e| e.to_string())?
        .into_iter()
        .find(|(d, _)| d.file_name() == from.file_name())
        .map(|(_, m)| m)
        .ok_or("not a checkpoint (RUN/checkpoints/uNNNNNNNNNN with a manifest.json)")?;
    if !checkpoint::is_end_of_cloning(&m) {
        return Err(format!(
            "u{} is not the end of its run's behavior cloning (a τ-change checkpoint of the \
             cloned policy): fork from that one",
            m.update
        ));
    }
    if !m.resumable {
        return Err("it holds no training state".into());
    }
    if cfg.bc_gate_tol == 0.0 && cfg.total_updates <= m.update {
        return Err(format!(
            "total_updates = {} leaves nothing to train after u{}",
            cfg.total_updates, m.update
        ));
    }
    let run = from
        .parent()
        .and_then(Path::parent)
        .ok_or("not inside a run directory")?;
    let old = RunInfo::load(run).map_err(|e| e.to_string())?;
    if !old.algo.uses_tau() || !now.algo.uses_tau() {
        return Err(format!(
            "forks are for the continuation family (continuation, constant): the run is {}, \
             --algo {}",
            old.algo, now.algo
        ));
    }
    check_resume(
        &old,
        &RunInfo {
            algo: old.algo,
            ..now.clone()
        },
    )?;
    verify_run_file(run, "config.toml").map_err(|e| e.to_string())?;
    let src = TrainConfig::load(&run.join("config.toml")).map_err(|e| e.to_string())?;
    let bad: Vec<String> = src
        .differing_keys(cfg)
        .into_iter()
        .filter(|d| !FORK_KEYS.contains(&d.split(' ').next().unwrap_or("")))
        .collect();
    if !bad.is_empty() {
        return Err(format!(
            "the config differs in what shaped the cloning ({}); a fork may change only {}",
            bad.join(", "),
            FORK_KEYS.join(", ")
        ));
    }
    Ok(())
}

/// Checks the run file `name` against the run's `SHA256SUMS` (where the list has it; runs
/// from before checksums have none).
pub fn verify_run_file(run: &Path, name: &str) -> Result<(), LearnerError> {
    anneal_datasets::sums::verify(run, Some(&[name]), false)
        .map(|_| ())
        .map_err(|e| LearnerError::RunDir {
            path: run.to_path_buf(),
            msg: e,
        })
}

/// Checks a finished run's files before a result is read from them (`eval --run`, `compare`,
/// a sweep's restore) or before a resume rewrites its list: its `SHA256SUMS` must exist, list
/// every run file ([`RUN_FILES`]) the run has, and match each file it lists. A damaged,
/// missing, unlisted or edited file is refused by name, and so is a missing or malformed list.
pub fn verify_finished(run: &Path) -> Result<(), LearnerError> {
    verify_finished_but(run, &[])
}

/// What `anneal eval --run` checks before it evaluates: [`verify_finished`] on every listed
/// file but the evaluation's own ([`EVAL_FILES`]), which it is about to replace, so that a
/// damaged `eval.json` is mended by evaluating again.
pub fn verify_trained(run: &Path) -> Result<(), LearnerError> {
    verify_finished_but(run, &EVAL_FILES)
}

fn verify_finished_but(run: &Path, skip: &[&str]) -> Result<(), LearnerError> {
    let err = |msg: String| LearnerError::RunDir {
        path: run.to_path_buf(),
        msg,
    };
    let Some(sums) = anneal_datasets::sums::read(run).map_err(err)? else {
        return Err(err(format!(
            "no {}: its files cannot be checked, so no result is read from them (restore the \
             run's {0} from where it came, or train it again)",
            anneal_datasets::sums::FILE
        )));
    };
    for f in RUN_FILES {
        if run.join(f).is_file() && !sums.contains_key(f) {
            return Err(err(format!(
                "{f} is not listed in {}: the list was damaged or edited, so {f} cannot be \
                 checked",
                anneal_datasets::sums::FILE
            )));
        }
    }
    let names: Vec<&str> = sums
        .keys()
        .map(String::as_str)
        .filter(|f| !skip.contains(f))
        .collect();
    anneal_datasets::sums::verify(run, Some(&names), false)
        .map(|_| ())
        .map_err(err)
}

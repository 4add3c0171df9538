//! `anneal reproduce RUN`: does a finished run reproduce on this machine? It compares the
//! machine's fingerprint with the run's, checks the run's dataset against the content hash the
//! run trained on (and, with `--collect`, collects it again from its header and compares the
//! two transition by transition), then trains the run's first N updates again with its
//! config and seed (or takes `--against`, the same run made elsewhere) and compares the
//! metrics row by row and the policies of the checkpoints both have, byte for byte. It
//! reports the first difference, and fails when there is one.

use anneal_datasets::machine::Machine;
use anneal_datasets::Dataset;
use anneal_learners::run::{self, RunInfo};
use anneal_learners::TrainConfig;
use anyhow::{bail, Context, Result};
use clap::Args;
use std::path::{Path, PathBuf};
use std::process::Command;

#[derive(Args, Debug)]
pub struct ReproduceArgs {
    /// A finished run directory of `anneal train`.
    pub run: PathBuf,
    /// Updates to train again from the run's start (or, for a fork, from its source
    /// checkpoint), with its config and seed; at most the run's own length.
    #[arg(long, default_value_t = 10_000)]
    pub updates: u64,
    /// Also collect the run's dataset again from its header (env, α, seed, transitions, the
    /// expert) and compare it with the file, transition by transition.
    #[arg(long)]
    pub collect: bool,
    /// The expert for --collect (default: the shipped one, checked against the header's
    /// θ_opt hash).
    #[arg(long)]
    pub expert: Option<PathBuf>,
    /// Where the retrained run and a re-collected dataset go (replaced): default
    /// RUN-reproduce beside RUN.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Compare with this run instead of training again: the same config, seed and data
    /// trained elsewhere (on another machine, or with another --backend), copied here. Its
    /// fingerprint is printed beside RUN's; --updates and --collect do not apply.
    #[arg(long, value_name = "OTHER_RUN", conflicts_with = "collect")]
    pub against: Option<PathBuf>,
}

pub fn run(a: ReproduceArgs) -> Result<()> {
    if a.updates == 0 {
        bail!("--updates must be at least 1");
    }
    run::verify_finished(&a.run).with_context(|| format!("--run {}", a.run.display()))?;
    let info = RunInfo::load(&a.run)?;
    let cfg = TrainConfig::load(&a.run.join("config.toml"))?;
    let out = a.out.clone().unwrap_or_else(|| {
        let name = a.run.file_name().unwrap_or_default().to_string_lossy();
        a.run.with_file_name(format!("{name}-reproduce"))
    });
    if out.exists() {
        std::fs::remove_dir_all(&out).with_context(|| format!("replacing {}", out.display()))?;
    }
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    let mut differences: Vec<String> = Vec::new();

    // 1. The machine.
    let here = Machine::this();
    let recorded = info.machines();
    println!("machine here:    {}", here.summary());
    match recorded.as_slice() {
        [] => println!("machine of run:  not recorded (a run from before fingerprints)"),
        ms => {
            for m in ms {
                println!("machine of run:  {}", m.summary());
            }
        }
    }
    let same_numerics = recorded.iter().any(|m| m.numerics() == here.numerics());
    println!(
        "numerics:        {}",
        if same_numerics {
            "the same CPU, features and kernel: expect identical bytes"
        } else if recorded.is_empty() {
            "unknown"
        } else {
            "another CPU, features or kernel: expect agreement in distribution, not to the digit"
        }
    );

    // 2. The data.
    let ds_path = PathBuf::from(
        info.dataset
            .as_deref()
            .context("run.json names no dataset file")?,
    );
    if !ds_path.is_file() {
        bail!(
            "the run's dataset {} is not found from here (run reproduce where the run was \
             trained)",
            ds_path.display()
        );
    }
    let ds = Dataset::load(&ds_path).with_context(|| format!("{}", ds_path.display()))?;
    let sha = ds.content_sha256();
    match &info.dataset_sha256 {
        Some(want) if *want == sha => {
            println!(
                "dataset:         {}: the data the run trained on",
                ds_path.display()
            )
        }
        Some(want) => {
            let d = format!(
                "dataset {}: its content (sha256 {}) is not what the run trained on ({})",
                ds_path.display(),
                &sha[..12],
                &want[..12.min(want.len())]
            );
            println!("dataset:         {d}");
            differences.push(d);
        }
        None => println!("dataset:         the run recorded no content hash"),
    }
    if a.collect {
        let again = out.join("data.anneal");
        collect_again(&ds, a.expert.as_deref(), &again)?;
        let other = Dataset::load(&again)?;
        match first_difference(&ds, &other) {
            None => println!(
                "collected again: {} identical transitions ({})",
                other.len(),
                again.display()
            ),
            Some(d) => {
                let d = format!("collected again: {d}");
                println!("{d}");
                differences.push(d);
            }
        }
    }

    // 3. Training: again here, or the other run's.
    let (n, mine) = match &a.against {
        None => (retrain(&a, &info, &cfg, &ds_path, &out)?, out.join("run")),
        Some(other) => {
            run::verify_finished(other)
                .with_context(|| format!("--against {}", other.display()))?;
            let theirs = RunInfo::load(other)?;
            let their_cfg = TrainConfig::load(&other.join("config.toml"))?;
            for m in theirs.machines() {
                println!("machine against: {}", m.summary());
            }
            if (theirs.algo, theirs.seed) != (info.algo, info.seed)
                || theirs.dataset_sha256 != info.dataset_sha256
            {
                bail!(
                    "--against {}: another algorithm, seed or dataset ({} seed {} against {} \
                     seed {}): not the same run made elsewhere",
                    other.display(),
                    theirs.algo,
                    theirs.seed,
                    info.algo,
                    info.seed
                );
            }
            let alike = theirs
                .machines()
                .iter()
                .any(|t| recorded.iter().any(|m| m.numerics() == t.numerics()));
            println!(
                "numerics against: {}",
                if alike {
                    "the run's CPU, features and kernel"
                } else {
                    "another CPU, features or kernel than the run's"
                }
            );
            if theirs.backend != info.backend {
                println!(
                    "backend:         {} in --against, {} in the run",
                    theirs.backend.as_deref().unwrap_or("unrecorded"),
                    info.backend.as_deref().unwrap_or("unrecorded")
                );
            }
            (
                their_cfg.total_updates.min(cfg.total_updates),
                other.clone(),
            )
        }
    };
    let theirs = if a.against.is_some() {
        "in --against"
    } else {
        "here"
    };
    let metrics = first_metrics_difference(
        &a.run.join("metrics.csv"),
        &mine.join("metrics.csv"),
        n,
        theirs,
    )?;
    match metrics {
        None => println!("training:        metrics identical through update {n}"),
        Some(d) => {
            let d = format!("training: {d}");
            println!("{d}");
            differences.push(d);
        }
    }
    let (same, diff) = compare_checkpoints(&a.run, &mine)?;
    match diff {
        None => println!("checkpoints:     the policies of {same} shared checkpoints identical"),
        Some(d) => {
            let d = format!("checkpoints: {d}");
            println!("{d}");
            differences.push(d);
        }
    }
    let whereto = match &a.against {
        None => "here".to_string(),
        Some(o) => format!("in {}", o.display()),
    };
    if differences.is_empty() {
        println!("{} reproduces {whereto}", a.run.display());
        Ok(())
    } else {
        bail!(
            "{} does not reproduce {whereto}: {}",
            a.run.display(),
            differences[0]
        )
    }
}

/// Collects `ds` again from its header into `out` (the `anneal collect` of this binary).
fn collect_again(ds: &Dataset, expert: Option<&Path>, out: &Path) -> Result<()> {
    let m = &ds.meta;
    if m.source != "anneal collect" {
        bail!(
            "--collect: the dataset was made by {:?}, not `anneal collect`: it cannot be \
             collected again",
            m.source
        );
    }
    let (Some(alpha), Some(seed)) = (m.alpha, m.seed) else {
        bail!("--collect: the dataset's header has no α or seed");
    };
    let expert = expert
        .map(Path::to_path_buf)
        .unwrap_or_else(|| crate::data::shipped_expert(&m.env_id));
    let file = anneal_datasets::policy::ExpertFile::load(&expert)
        .with_context(|| format!("--collect: the expert {}", expert.display()))?;
    let want = m.policy_hashes.iter().find(|(k, _)| k == "theta_opt");
    if let Some((_, h)) = want {
        if *h != file.theta_opt.hash() {
            bail!(
                "--collect: {} is not the expert that made the data (θ_opt hash {}, the \
                 header's {h}); pass the right one with --expert",
                expert.display(),
                file.theta_opt.hash()
            );
        }
    }
    // The collection's own options, as the header's command gave them.
    let words: Vec<&str> = m.command.split_whitespace().collect();
    let option = |name: &str| {
        words
            .windows(2)
            .find(|w| w[0] == name)
            .map(|w| w[1].to_string())
    };
    let variance = option("--action-variance");
    let mut c = Command::new(std::env::current_exe()?);
    c.args(["collect", "--env", &m.env_id])
        .args(["--alpha", &alpha.to_string()])
        .args(["--samples", &ds.len().to_string()])
        .args(["--seed", &seed.to_string()])
        .arg("--expert")
        .arg(&expert)
        .arg("--out")
        .arg(out);
    if let Some(v) = variance {
        c.args(["--action-variance", &v]);
    }
    // The layout decides the order of the episodes in the file (each is written as it
    // ends), so the same episodes under another layout are another file.
    for name in ["--workers", "--envs-per-worker"] {
        if let Some(v) = option(name) {
            c.args([name, &v]);
        }
    }
    let o = c.output().context("running anneal collect")?;
    if !o.status.success() {
        bail!(
            "--collect: anneal collect failed: {}",
            String::from_utf8_lossy(&o.stderr).trim()
        );
    }
    Ok(())
}

/// The first transition where two datasets differ: its index, episode, step and field.
fn first_difference(a: &Dataset, b: &Dataset) -> Option<String> {
    if (a.len(), a.obs_dim, a.act_dim) != (b.len(), b.obs_dim, b.act_dim) {
        return Some(format!(
            "{} transitions of {}×{} against {} of {}×{}",
            b.len(),
            b.obs_dim,
            b.act_dim,
            a.len(),
            a.obs_dim,
            a.act_dim
        ));
    }
    let f32s: [(&str, &[f32], &[f32], usize); 3] = [
        ("observation", &a.obs, &b.obs, a.obs_dim),
        ("action", &a.actions, &b.actions, a.act_dim),
        ("next observation", &a.next_obs, &b.next_obs, a.obs_dim),
    ];
    let mut first: Option<(usize, String)> = None;
    let mut keep = |i: usize, what: String| {
        if first.as_ref().is_none_or(|(j, _)| i < *j) {
            first = Some((i, what));
        }
    };
    for (name, x, y, w) in f32s {
        if let Some(k) = x
            .iter()
            .zip(y)
            .position(|(p, q)| p.to_bits() != q.to_bits())
        {
            keep(
                k / w,
                format!(
                    "{name}[{}] {} here against {} in the file",
                    k % w,
                    y[k],
                    x[k]
                ),
            );
        }
    }
    if let Some(i) = a
        .rewards
        .iter()
        .zip(&b.rewards)
        .position(|(p, q)| p.to_bits() != q.to_bits())
    {
        keep(
            i,
            format!(
                "reward {} here against {} in the file",
                b.rewards[i], a.rewards[i]
            ),
        );
    }
    for (name, x, y) in [
        ("terminated", &a.terminated, &b.terminated),
        ("truncated", &a.truncated, &b.truncated),
    ] {
        if let Some(i) = x.iter().zip(y).position(|(p, q)| p != q) {
            keep(
                i,
                format!("{name} {} here against {} in the file", y[i], x[i]),
            );
        }
    }
    first.map(|(i, what)| {
        format!(
            "first difference at transition {i} (episode {}, step {}): {what}",
            a.episode[i], a.step[i]
        )
    })
}

/// Trains the run's first updates again into `out/run`; returns the update it stops at.
fn retrain(
    a: &ReproduceArgs,
    info: &RunInfo,
    cfg: &TrainConfig,
    ds: &Path,
    out: &Path,
) -> Result<u64> {
    let from = info.forked_from.as_ref().map(PathBuf::from);
    let start = match &from {
        Some(f) => {
            if !f.join("manifest.json").is_file() {
                bail!(
                    "the run is a fork of {}, which is not here: it cannot be trained again",
                    f.display()
                );
            }
            cfg.bc_updates
        }
        None => 0,
    };
    let mut end = (start + a.updates).min(cfg.total_updates);
    if end < cfg.bc_updates {
        // A config whose run ends inside behavior cloning is refused (J ≥ the variance
        // window): train through J, the shortest run the config allows.
        println!(
            "training:        through J = {} (the shortest run its config allows; --updates {} \
             ends inside cloning)",
            cfg.bc_updates, a.updates
        );
        end = cfg.bc_updates.min(cfg.total_updates);
    }
    let short = TrainConfig {
        total_updates: end,
        // A gated run decides its J as it clones; kept, it may end cloning later than `end`.
        ..cfg.clone()
    };
    let cfg_path = out.join("config.toml");
    anneal_datasets::atomic_write(&cfg_path, short.to_toml().as_bytes())?;
    let mut c = Command::new(std::env::current_exe()?);
    c.args(["train", "--quiet", "--config"])
        .arg(&cfg_path)
        .arg("--dataset")
        .arg(ds)
        .arg("--out")
        .arg(out.join("run"))
        .args(["--algo", &info.algo.to_string()])
        .args(["--seed", &info.seed.to_string()]);
    if let Some(b) = &info.backend {
        c.args(["--backend", b]);
    }
    if let Some(f) = &from {
        c.arg("--from").arg(f);
    }
    let o = c.output().context("running anneal train")?;
    if !o.status.success() {
        bail!(
            "training again failed: {}",
            String::from_utf8_lossy(&o.stderr).trim()
        );
    }
    Ok(end)
}

/// The first row (through update `upto`) and column where two metrics.csv differ, wall time
/// (`updates_per_s`) aside.
fn first_metrics_difference(a: &Path, b: &Path, upto: u64, theirs: &str) -> Result<Option<String>> {
    let read = |p: &Path| -> Result<Vec<Vec<String>>> {
        let text = std::fs::read_to_string(p).with_context(|| format!("{}", p.display()))?;
        Ok(text
            .lines()
            .map(|l| l.split(',').map(str::to_string).collect())
            .collect())
    };
    let (x, y) = (read(a)?, read(b)?);
    let header = x.first().cloned().unwrap_or_default();
    let wall = header.iter().position(|h| h == "updates_per_s");
    let rows = |t: &[Vec<String>]| -> Vec<Vec<String>> {
        t.iter()
            .skip(1)
            .filter(|r| r.first().and_then(|u| u.parse::<u64>().ok()) <= Some(upto))
            .cloned()
            .collect()
    };
    let (x, y) = (rows(&x), rows(&y));
    for (r, (p, q)) in x.iter().zip(&y).enumerate() {
        for (c, (u, v)) in p.iter().zip(q).enumerate() {
            if Some(c) != wall && u != v {
                return Ok(Some(format!(
                    "first difference at update {} in {}: {v} {theirs} against {u} in the run",
                    p[0],
                    header.get(c).map_or("?", String::as_str)
                )));
            }
        }
        if p.len() != q.len() {
            return Ok(Some(format!("row {r}: a different number of columns")));
        }
    }
    if x.len() != y.len() {
        return Ok(Some(format!(
            "{} metrics rows through update {upto} {theirs} against {} in the run",
            y.len(),
            x.len()
        )));
    }
    Ok(None)
}

/// Compares the files both runs' checkpoints of the same update hold (the policies every
/// checkpoint keeps), byte for byte; manifests and sums name the config, which differs in
/// its length. Returns how many checkpoints matched and the first difference.
fn compare_checkpoints(a: &Path, b: &Path) -> Result<(usize, Option<String>)> {
    let list = |r: &Path| -> Result<Vec<(u64, PathBuf)>> {
        Ok(anneal_learners::checkpoint::list(&r.join("checkpoints"))?
            .into_iter()
            .map(|(d, m)| (m.update, d))
            .collect())
    };
    let (x, y) = (list(a)?, list(b)?);
    let mut same = 0;
    for (u, dx) in &x {
        let Some((_, dy)) = y.iter().find(|(v, _)| v == u) else {
            continue;
        };
        for e in std::fs::read_dir(dx)? {
            let name = e?.file_name();
            let n = name.to_string_lossy();
            if ["manifest.json", "SHA256SUMS", "state.json"].contains(&n.as_ref()) {
                continue;
            }
            let Ok(mine) = std::fs::read(dy.join(&name)) else {
                continue;
            };
            if std::fs::read(dx.join(&name))? != mine {
                return Ok((same, Some(format!("u{u}: {n} differs"))));
            }
        }
        same += 1;
    }
    Ok((same, None))
}

//! Evaluation of runs: every (or the selected) checkpoint of a run directory batch-evaluated
//! through one pool of sidecars ([`evaluate_run`], what `anneal eval --run` does), and π
//! evaluated in the background while a run trains ([`Background`], `anneal train
//! --eval-every`). Every checkpoint plays the same episodes (same reset seeds, same noise
//! streams), so their differences are the policies', not the luck of the draw. A run's
//! evaluation is `eval.json` ([`RunEval`]), `eval.csv` and `eval.png` in the run.

use crate::{evaluate, EvalConfig, EvalReport, GaussianPolicy};
use anneal_learners::checkpoint::{self, Kind};
use anneal_learners::models::PolicyExport;
use anneal_learners::registry::{self, ActingPolicy};
use anneal_learners::run::{RunInfo, Selection};
use anneal_learners::TrainConfig;
use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use sim_bridge::{PoolConfig, VecEnv};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// A policy of a checkpoint, run batched in Rust (the bridge is the only Python).
pub struct Exported(pub PolicyExport);

impl GaussianPolicy for Exported {
    fn mean_log_std(&mut self, obs: &[f32], rows: usize, mean: &mut [f32], log_std: &mut [f32]) {
        let ad = self.0.log_std.len();
        let od = obs.len() / rows.max(1);
        for r in 0..rows {
            let m = self.0.mean(&obs[r * od..(r + 1) * od]);
            mean[r * ad..(r + 1) * ad].copy_from_slice(&m);
            log_std[r * ad..(r + 1) * ad].copy_from_slice(&self.0.log_std);
        }
    }
}

/// What a checkpoint acts with (`anneal_learners::registry::acting_policy`): π (every
/// algorithm with a policy network), or BCQ's VAE + perturbation + first critic (BCQ has no
/// policy network; its action is a function of the state, so "mean action" and "sampled" are
/// the same for it).
pub enum CheckpointPolicy {
    Gaussian(Exported),
    Bcq(Box<anneal_learners::bcq::BcqPolicy>),
}

impl CheckpointPolicy {
    pub fn load(
        dir: &Path,
        info: &RunInfo,
        cfg: &TrainConfig,
    ) -> Result<CheckpointPolicy, anneal_learners::LearnerError> {
        Ok(
            match registry::acting_policy(info.algo, dir, cfg, info.obs_dim, info.act_dim)? {
                ActingPolicy::Gaussian(p) => CheckpointPolicy::Gaussian(Exported(p)),
                ActingPolicy::Bcq(p) => CheckpointPolicy::Bcq(p),
            },
        )
    }
}

impl GaussianPolicy for CheckpointPolicy {
    fn mean_log_std(&mut self, obs: &[f32], rows: usize, mean: &mut [f32], log_std: &mut [f32]) {
        match self {
            CheckpointPolicy::Gaussian(p) => p.mean_log_std(obs, rows, mean, log_std),
            CheckpointPolicy::Bcq(p) => {
                p.act(obs, rows, mean);
                // No Gaussian noise around BCQ's action (refused for --sampled anyway).
                log_std.fill(f32::NEG_INFINITY);
            }
        }
    }
}

/// One evaluated checkpoint.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CheckpointEval {
    pub update: u64,
    pub kind: String,
    /// The τ the policy was trained with (None: behavior cloning, τ = ∞, or BC).
    pub tau_trained: Option<f64>,
    pub selected: bool,
    pub mean: f64,
    pub std: f64,
    pub min: f64,
    pub max: f64,
    pub mean_length: f64,
    pub normalized: Option<(f64, f64)>,
    pub returns: Vec<f64>,
}

/// `eval.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RunEval {
    pub run: String,
    pub env_id: String,
    pub algo: String,
    pub seed: u64,
    pub episodes: usize,
    pub eval_seed: u64,
    pub deterministic: bool,
    pub selected_update: u64,
    pub checkpoints: Vec<CheckpointEval>,
}

impl RunEval {
    pub fn load(run: &Path) -> Result<Self> {
        let p = run.join("eval.json");
        let text = std::fs::read_to_string(&p).with_context(|| {
            format!(
                "{}: evaluate the run first with `anneal eval --run`",
                p.display()
            )
        })?;
        serde_json::from_str(&text).with_context(|| format!("reading {}", p.display()))
    }

    /// The evaluation of the checkpoint the run's rule selected.
    pub fn selected(&self) -> Option<&CheckpointEval> {
        self.checkpoints.iter().find(|c| c.selected)
    }
}

/// What to evaluate, and how.
pub struct RunArgs<'a> {
    pub run: &'a Path,
    pub checkpoints: &'a str,
    pub episodes: usize,
    pub workers: usize,
    pub envs_per_worker: usize,
    pub deterministic: bool,
    pub seed: u64,
    pub json: Option<&'a Path>,
}

fn kind_name(k: Kind) -> &'static str {
    match k {
        Kind::TauChange => "tau-change",
        Kind::Periodic => "periodic",
        Kind::Final => "final",
    }
}

/// Evaluates the chosen checkpoints of a run (`checkpoints`: `all`, `selected` or a list of
/// updates) and writes `eval.json`, `eval.csv` and `eval.png` into it; `say` gets the lines a
/// person follows it by (one per checkpoint).
pub fn evaluate_run(a: &RunArgs, say: &mut dyn FnMut(&str)) -> Result<RunEval> {
    // An unfinished run is told so first, with advice that fits its state; a finished one's
    // files are checked before any is read.
    if !a.run.join("selection.json").exists() {
        match anneal_datasets::lock::lock_run_dir(a.run) {
            Err(anneal_datasets::lock::LockError::Held { holder, .. }) => bail!(
                "{}: the run is still training ({holder}); evaluate it once it has ended",
                a.run.display()
            ),
            _ => bail!(
                "{}: the run has not finished (no selection.json): it was stopped before its \
                 end; continue it with `anneal train --resume` (the same --config, --dataset and \
                 --out), then evaluate it",
                a.run.display()
            ),
        }
    }
    let sel = Selection::load(a.run)?;
    // The training's files; the evaluation's own are about to be replaced.
    anneal_learners::run::verify_trained(a.run)?;
    let info = RunInfo::load(a.run)?;
    let cfg = TrainConfig::load(&a.run.join("config.toml"))?;
    let all = checkpoint::list(&a.run.join("checkpoints"))?;
    let chosen: Vec<(PathBuf, checkpoint::Manifest)> = match a.checkpoints {
        "all" => all,
        "selected" => all
            .into_iter()
            .filter(|(_, m)| m.update == sel.selected_update)
            .collect(),
        list => {
            let want: Vec<u64> = list
                .split(',')
                .map(|s| {
                    s.trim().trim_start_matches('u').parse::<u64>().with_context(|| {
                        format!("--checkpoints: {s:?} is not an update number (all, selected or e.g. 400,600)")
                    })
                })
                .collect::<Result<_>>()?;
            let have: Vec<u64> = all.iter().map(|(_, m)| m.update).collect();
            for w in &want {
                if !have.contains(w) {
                    bail!(
                        "{} has no checkpoint at update {w}; it has {:?}",
                        a.run.display(),
                        have
                    );
                }
            }
            all.into_iter()
                .filter(|(_, m)| want.contains(&m.update))
                .collect()
        }
    };
    if chosen.is_empty() {
        bail!("{}: no checkpoint to evaluate", a.run.display());
    }
    if !registry::has_policy_network(info.algo) && !a.deterministic {
        bail!(
            "{}: BCQ has no Gaussian policy to sample from (it acts with the best of its \
             perturbed VAE samples); evaluate it without --sampled",
            a.run.display()
        );
    }
    let mut pool = VecEnv::start(
        PoolConfig::new(&info.env_id)
            .workers(a.workers)
            .envs_per_worker(a.envs_per_worker),
    )
    .with_context(|| format!("starting sidecars for {}", info.env_id))?;
    let spec = pool.spec();
    if spec.obs.len() != info.obs_dim || spec.action.len() != info.act_dim {
        bail!(
            "{} has {}×{} observations × actions, the run was trained on {}×{}",
            info.env_id,
            spec.obs.len(),
            spec.action.len(),
            info.obs_dim,
            info.act_dim
        );
    }
    let ecfg = EvalConfig {
        episodes: a.episodes,
        seed: a.seed,
        deterministic: a.deterministic,
    };
    say(&format!(
        "{}: {} {} checkpoints × {} episodes ({}), {} × {} envs",
        a.run.display(),
        info.algo,
        chosen.len(),
        a.episodes,
        if a.deterministic {
            "mean action"
        } else {
            "sampled actions"
        },
        a.workers,
        a.envs_per_worker
    ));
    let t0 = Instant::now();
    let mut rows = Vec::new();
    for (dir, m) in &chosen {
        let mut pol = CheckpointPolicy::load(dir, &info, &cfg)?;
        let r: EvalReport = evaluate(&mut pool, &mut pol, &ecfg)
            .with_context(|| format!("evaluating {}", dir.display()))?;
        let selected = m.update == sel.selected_update;
        let tau = m
            .tau_trained
            .map(|t| format!("{t:.4}"))
            .unwrap_or_else(|| if info.algo.is_baseline() { "-" } else { "∞" }.into());
        say(&format!(
            "  u{:>8}  τ {tau:>9}  return {:>8.1} ± {:>6.1}  (min {:>7.1}, max {:>7.1})  length {:>6.1}{}{}",
            m.update,
            r.mean,
            r.std,
            r.min,
            r.max,
            r.mean_length,
            r.normalized
                .map(|(n, _)| format!("  D4RL {n:.1}"))
                .unwrap_or_default(),
            if selected { "  ← selected" } else { "" }
        ));
        rows.push(CheckpointEval {
            update: m.update,
            kind: kind_name(m.kind).into(),
            tau_trained: m.tau_trained,
            selected,
            mean: r.mean,
            std: r.std,
            min: r.min,
            max: r.max,
            mean_length: r.mean_length,
            normalized: r.normalized,
            returns: r.returns,
        });
    }
    pool.close()?;
    say(&format!("  {:.1} s", t0.elapsed().as_secs_f64()));
    let doc = RunEval {
        run: a.run.display().to_string(),
        env_id: info.env_id.clone(),
        algo: info.algo.to_string(),
        seed: info.seed,
        episodes: a.episodes,
        eval_seed: a.seed,
        deterministic: a.deterministic,
        selected_update: sel.selected_update,
        checkpoints: rows,
    };
    let text = serde_json::to_string_pretty(&doc)? + "\n";
    anneal_learners::run::record_eval_sums(a.run, false)?;
    anneal_datasets::atomic_write(&a.run.join("eval.json"), text.as_bytes())?;
    if let Some(p) = a.json {
        anneal_datasets::atomic_write(p, text.as_bytes())
            .with_context(|| format!("writing {}", p.display()))?;
    }
    let mut csv = String::from(
        "update,kind,tau_trained,selected,episodes,mean,std,min,max,mean_length,normalized_mean,normalized_std\n",
    );
    for c in &doc.checkpoints {
        csv.push_str(&format!(
            "{},{},{},{},{},{},{},{},{},{},{},{}\n",
            c.update,
            c.kind,
            c.tau_trained
                .map(|t| t.to_string())
                .unwrap_or_else(|| "inf".into()),
            c.selected,
            a.episodes,
            c.mean,
            c.std,
            c.min,
            c.max,
            c.mean_length,
            c.normalized.map(|n| n.0.to_string()).unwrap_or_default(),
            c.normalized.map(|n| n.1.to_string()).unwrap_or_default(),
        ));
    }
    anneal_datasets::atomic_write(&a.run.join("eval.csv"), csv.as_bytes())?;
    anneal_learners::run::record_eval_sums(a.run, true)?;
    let png = a.run.join("eval.png");
    plot(&doc, &png).context("drawing the figure")?;
    say(&format!(
        "wrote {}, {} and {}",
        a.run.join("eval.csv").display(),
        a.run.join("eval.json").display(),
        png.display()
    ));
    Ok(doc)
}

/// Return against update, τ on the second axis, the selected checkpoint marked.
fn plot(e: &RunEval, png: &Path) -> Result<()> {
    use anneal_plot::{Axis, Figure, Legend, LineChart, Series, PALETTE};
    let pts: Vec<(f64, f64)> = e
        .checkpoints
        .iter()
        .map(|c| (c.update as f64, c.mean))
        .collect();
    let lo: Vec<(f64, f64)> = e
        .checkpoints
        .iter()
        .map(|c| (c.update as f64, c.mean - c.std))
        .collect();
    let hi: Vec<(f64, f64)> = e
        .checkpoints
        .iter()
        .map(|c| (c.update as f64, c.mean + c.std))
        .collect();
    // The spread as a band in the mean's colour under it, τ on a log axis (the stages below
    // 1 are where the policy moves), the legend beside the plot.
    let mut ch = LineChart::new(format!("{} {} (seed {})", e.env_id, e.algo, e.seed))
        .x_label("update")
        .y_label(format!("return ({} episodes)", e.episodes))
        .y2_label("τ (log)")
        .y2_log(true)
        .legend(Legend::Outside);
    ch.push(Series::band("± std over episodes", &lo, &hi).colour(PALETTE[0]));
    ch.push(Series::line("mean return", pts.clone()).colour(PALETTE[0]));
    ch.push(Series::points("checkpoints", pts).colour(PALETTE[0]));
    let taus: Vec<(f64, f64)> = e
        .checkpoints
        .iter()
        .filter_map(|c| Some((c.update as f64, c.tau_trained?)))
        .collect();
    if !taus.is_empty() {
        ch.push(
            Series::line("τ trained with", taus)
                .axis(Axis::Right)
                .colour(PALETTE[1]),
        );
    }
    if let Some(s) = e.selected() {
        ch.push(
            Series::points(
                format!("selected (u{})", s.update),
                vec![(s.update as f64, s.mean)],
            )
            .colour(PALETTE[3])
            .width(8),
        );
    }
    Figure::new(1, 1).panel(ch).save_png(png, (1200, 600))?;
    Ok(())
}

/// Evaluation in a background thread while training goes on (`anneal train --eval-every`):
/// the trainer hands over π snapshots; the thread owns a pool and appends one row per
/// snapshot to a CSV. A failed evaluation stops the thread and is reported by `finish`.
pub struct Background {
    tx: Option<std::sync::mpsc::Sender<(u64, PolicyExport)>>,
    handle: Option<std::thread::JoinHandle<Result<usize>>>,
    /// `RUN/eval-pending/`: each queued snapshot until its row is written, so that a killed
    /// run's resume evaluates what was queued and not yet written.
    pending: PathBuf,
}

/// The header of `eval-during.csv`.
const DURING_HEADER: &str = "update,episodes,mean,std,min,max,mean_length,normalized_mean,seconds";

fn pending_file(dir: &Path, update: u64) -> PathBuf {
    dir.join(format!("u{update:010}.json"))
}

/// The queued snapshots in `dir`, by update.
fn pending_snapshots(dir: &Path) -> Result<Vec<(u64, PathBuf)>> {
    let mut v = Vec::new();
    let Ok(rd) = std::fs::read_dir(dir) else {
        return Ok(v);
    };
    for e in rd {
        let p = e
            .with_context(|| format!("reading {}", dir.display()))?
            .path();
        let update = p.file_name().and_then(|n| n.to_str()).and_then(|n| {
            n.strip_prefix('u')?
                .strip_suffix(".json")?
                .parse::<u64>()
                .ok()
        });
        match update {
            Some(u) => v.push((u, p)),
            // A half-written temporary file of a killed write.
            None => {
                let _ = std::fs::remove_file(&p);
            }
        }
    }
    v.sort();
    Ok(v)
}

impl Background {
    /// `dims`: the dataset's (observation, action) sizes, which the env's must equal (a
    /// dataset whose header names another env is refused here, as `eval --run` refuses it).
    ///
    /// `resume_from`: the update a resumed run continues from. `csv` is cut back to it, as
    /// metrics.csv is, and the snapshots queued before the kill and not yet written (up to that
    /// update) are evaluated first; those after it are dropped, since training submits them
    /// again. The file then equals an uninterrupted run's, row for row (but wall time).
    pub fn start(
        env_id: &str,
        dims: (usize, usize),
        episodes: usize,
        envs: usize,
        csv: &Path,
        resume_from: Option<u64>,
    ) -> Result<Self> {
        let pool = VecEnv::start(
            PoolConfig::new(env_id)
                .workers(1)
                .envs_per_worker(envs.max(1)),
        )
        .with_context(|| format!("starting a sidecar for {env_id}"))?;
        let spec = pool.spec();
        if (spec.obs.len(), spec.action.len()) != dims {
            bail!(
                "--eval-every: {env_id} (the dataset's env) has {}×{} observations × actions, \
                 the dataset {}×{}; the dataset's header names the wrong env",
                spec.obs.len(),
                spec.action.len(),
                dims.0,
                dims.1
            );
        }
        let (tx, rx) = std::sync::mpsc::channel::<(u64, PolicyExport)>();
        let pending = csv.parent().unwrap_or(Path::new(".")).join("eval-pending");
        match resume_from {
            Some(start) => {
                anneal_learners::run::truncate_csv(csv, start, DURING_HEADER)
                    .map_err(|e| anyhow::anyhow!("cutting back {}: {e}", csv.display()))?;
                let written: Vec<u64> = std::fs::read_to_string(csv)
                    .unwrap_or_default()
                    .lines()
                    .skip(1)
                    .filter_map(|l| l.split(',').next()?.parse().ok())
                    .collect();
                for (u, p) in pending_snapshots(&pending)? {
                    if u <= start && !written.contains(&u) {
                        let text = std::fs::read_to_string(&p)
                            .with_context(|| format!("reading {}", p.display()))?;
                        let pol: PolicyExport = serde_json::from_str(&text)
                            .with_context(|| format!("{}: not a policy snapshot", p.display()))?;
                        let _ = tx.send((u, pol));
                    } else {
                        std::fs::remove_file(&p)
                            .with_context(|| format!("removing {}", p.display()))?;
                    }
                }
            }
            None => {
                // A new run: nothing queued is left from another one.
                if pending.exists() {
                    std::fs::remove_dir_all(&pending)
                        .with_context(|| format!("removing {}", pending.display()))?;
                }
            }
        }
        std::fs::create_dir_all(&pending)
            .with_context(|| format!("creating {}", pending.display()))?;
        let csv = csv.to_path_buf();
        let resumed = csv.exists();
        let pending_dir = pending.clone();
        let handle = std::thread::spawn(move || -> Result<usize> {
            let mut pool = pool;
            use std::io::Write;
            let cfg = EvalConfig {
                episodes,
                seed: 0,
                deterministic: true,
            };
            let mut n = 0;
            const HEADER: &str = DURING_HEADER;
            // Opened at the first snapshot: by then the trainer has made the run directory.
            let mut file: Option<(std::fs::File, anneal_tblog::CsvMirror)> = None;
            for (update, pol) in rx {
                if file.is_none() {
                    let mut f = std::fs::OpenOptions::new()
                        .create(true)
                        .append(true)
                        .open(&csv)
                        .with_context(|| format!("opening {}", csv.display()))?;
                    if !resumed {
                        writeln!(f, "{HEADER}")?;
                    }
                    // TensorBoard's view of eval-during.csv (FORMAT.md): eval/<column>.
                    let dir = csv.parent().unwrap_or(Path::new("."));
                    let tb = anneal_tblog::CsvMirror::open(
                        dir,
                        "eval-during",
                        &csv,
                        HEADER,
                        "update",
                        "eval",
                    )
                    .with_context(|| format!("{}: TensorBoard events", dir.display()))?;
                    file = Some((f, tb));
                }
                let (f, tb) = file.as_mut().expect("opened above");
                let t = Instant::now();
                let r = evaluate(&mut pool, &mut Exported(pol), &cfg)?;
                let line = format!(
                    "{update},{episodes},{},{},{},{},{},{},{:.3}",
                    r.mean,
                    r.std,
                    r.min,
                    r.max,
                    r.mean_length,
                    r.normalized.map(|n| n.0.to_string()).unwrap_or_default(),
                    t.elapsed().as_secs_f64()
                );
                writeln!(f, "{line}")?;
                f.flush()?;
                f.sync_data()?;
                tb.line(&line)?;
                // Written: no longer pending.
                let p = pending_file(&pending_dir, update);
                if p.exists() {
                    std::fs::remove_file(&p)
                        .with_context(|| format!("removing {}", p.display()))?;
                }
                n += 1;
            }
            pool.close()?;
            let _ = std::fs::remove_dir(&pending_dir);
            Ok(n)
        });
        Ok(Background {
            tx: Some(tx),
            handle: Some(handle),
            pending,
        })
    }

    /// Queues π after `update` updates (never blocks the trainer on the evaluation; the
    /// snapshot is written to `eval-pending/` first, so a kill loses none).
    pub fn submit(&self, update: u64, policy: PolicyExport) -> Result<()> {
        let p = pending_file(&self.pending, update);
        let text = serde_json::to_string(&policy).expect("a policy serialises");
        anneal_datasets::atomic_write(&p, text.as_bytes())
            .map_err(|e| anyhow::anyhow!("{}: {e}", p.display()))?;
        if let Some(tx) = &self.tx {
            // A closed channel means the thread stopped on an error; `finish` reports it.
            let _ = tx.send((update, policy));
        }
        Ok(())
    }

    /// Waits for the queued evaluations; returns how many were written.
    pub fn finish(mut self) -> Result<usize> {
        drop(self.tx.take());
        match self.handle.take().expect("joined once").join() {
            Ok(r) => r,
            Err(_) => bail!("the background evaluator panicked"),
        }
    }
}

//! Atari evaluation (section 4.2, C.3.1): a discrete policy ε-greedy on the preprocessed env
//! ([`evaluate`]: 10 episodes, ε = 0.001 on top of the greedy action), every (or the selected)
//! checkpoint of an Atari run ([`evaluate_run`], `anneal atari eval`: `eval.csv`, `eval.json`,
//! `eval.png`), and Table 2 with Figure 4's curves over a reproduce-atari output
//! ([`table`], `anneal atari table`).
//!
//! Episode `i` is reset with a seed from (evaluation seed, i) and draws its ε-greedy coin
//! flips from its own stream, and episodes are handed to envs as they free up, so the result
//! does not depend on how many envs run it. The spread of one evaluation is the population
//! std over its episodes (`anneal_datasets::rollout::summarize`); Table 2's is the sample std
//! (n − 1) over seeds, as Table 1's.

use anneal_atari::dqn;
use anneal_atari::run::{self as arun, RunInfo};
use anneal_datasets::collect::episode_seed;
use anneal_datasets::frames::{FrameStacker, FRAME_LEN};
use anneal_datasets::rollout::mean_sample_std as mean_std;
use anneal_datasets::rollout::summarize;
use anneal_learners::discrete::config::DiscreteConfig;
use anneal_learners::discrete::learner::DiscreteLearner;
use anyhow::{Context, Result};
use rand::{Rng, SeedableRng};
use serde::Serialize;
use sim_bridge::{ActionSpace, Actions, VecEnv};
use std::path::{Path, PathBuf};

/// How to evaluate.
#[derive(Debug, Clone, Serialize)]
pub struct EvalConfig {
    pub episodes: usize,
    pub seed: u64,
    /// Probability of a uniformly random action at each step (0.001 in C.3).
    pub epsilon: f64,
}

/// Results of one evaluation.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct EvalReport {
    pub env_id: String,
    pub episodes: usize,
    pub seed: u64,
    pub epsilon: f64,
    pub returns: Vec<f64>,
    pub lengths: Vec<usize>,
    pub mean: f64,
    pub std: f64,
    pub min: f64,
    pub max: f64,
}

/// Seeds of episode `i`'s reset and of its ε-greedy stream.
fn seeds(seed: u64, i: u64) -> (u64, u64) {
    (
        episode_seed(seed, i),
        episode_seed(seed ^ 0x0A7A_121E_5EED, i),
    )
}

/// Runs `cfg.episodes` episodes through `pool`. `greedy(stacks)` gets the `[n_envs × 4 × 84 ×
/// 84]` stacks of all envs and returns one greedy action per env.
// Env `g` indexes the step's columns and the per-env state alike.
#[allow(clippy::needless_range_loop)]
pub fn evaluate(
    pool: &mut VecEnv,
    greedy: &mut dyn FnMut(&[u8]) -> Vec<u32>,
    cfg: &EvalConfig,
) -> anyhow::Result<EvalReport> {
    anyhow::ensure!(cfg.episodes > 0, "episodes must be at least 1");
    anyhow::ensure!(
        (0.0..=1.0).contains(&cfg.epsilon),
        "epsilon must be in [0, 1], got {}",
        cfg.epsilon
    );
    let spec = pool.spec().clone();
    let (n_actions, a0) = match spec.action {
        ActionSpace::Discrete { n, start } => (n as u32, start),
        _ => anyhow::bail!("{}: not a discrete action space", spec.env_id),
    };
    anyhow::ensure!(
        spec.obs.len() == FRAME_LEN,
        "{}: observations of {} values, not one 84×84 frame: start the pool with the DQN \
         preprocessing (anneal_atari::env::pool_config)",
        spec.env_id,
        spec.obs.len()
    );
    let n_envs = pool.num_envs();
    let mut stacker = FrameStacker::new(n_envs);
    // (episode, return, length, ε stream) running on each env
    let mut running: Vec<Option<(usize, f64, usize, rand::rngs::StdRng)>> =
        (0..n_envs).map(|_| None).collect();
    let mut results: Vec<Option<(f64, usize)>> = vec![None; cfg.episodes];
    let mut next = 0usize;
    let start: Vec<Option<u64>> = (0..n_envs)
        .map(|g| (g < cfg.episodes).then(|| seeds(cfg.seed, g as u64).0))
        .collect();
    let obs = pool.reset(&start)?.u8().to_vec();
    for g in 0..n_envs {
        stacker.reset(g, &obs[g * FRAME_LEN..(g + 1) * FRAME_LEN]);
        if next < cfg.episodes {
            let rng = rand::rngs::StdRng::seed_from_u64(seeds(cfg.seed, next as u64).1);
            running[g] = Some((next, 0.0, 0, rng));
            next += 1;
        }
    }
    let mut done = 0usize;
    let mut actions = vec![0i64; n_envs];
    while done < cfg.episodes {
        let g_act = greedy(stacker.all());
        anyhow::ensure!(
            g_act.len() == n_envs,
            "the policy gave {} actions for {} envs",
            g_act.len(),
            n_envs
        );
        for (g, (a, run)) in actions.iter_mut().zip(running.iter_mut()).enumerate() {
            *a = match run.as_mut() {
                Some((_, _, _, rng)) => {
                    if rng.random::<f64>() < cfg.epsilon {
                        a0 + rng.random_range(0..n_actions) as i64
                    } else {
                        a0 + g_act[g] as i64
                    }
                }
                None => 0,
            };
        }
        // Envs with no episode left are held, not stepped (the tail of the last wave).
        let out = if running.iter().all(Option::is_some) {
            pool.step(Actions::Discrete(&actions))?
        } else {
            let active: Vec<bool> = running.iter().map(Option::is_some).collect();
            pool.step_some(Actions::Discrete(&actions), &active)?
        };
        let mut reseed: Vec<(usize, u64)> = Vec::new();
        for g in 0..n_envs {
            let frame = &out.obs.u8()[g * FRAME_LEN..(g + 1) * FRAME_LEN];
            let ended = out.terminated[g] || out.truncated[g];
            if !ended {
                stacker.push(g, frame);
            } else {
                stacker.reset(g, frame);
            }
            let Some((ep, ret, len, _)) = running[g].as_mut() else {
                continue;
            };
            *ret += out.reward[g];
            *len += 1;
            if ended {
                results[*ep] = Some((*ret, *len));
                done += 1;
                running[g] = None;
                if next < cfg.episodes {
                    let rng = rand::rngs::StdRng::seed_from_u64(seeds(cfg.seed, next as u64).1);
                    running[g] = Some((next, 0.0, 0, rng));
                    reseed.push((g, seeds(cfg.seed, next as u64).0));
                    next += 1;
                }
            }
        }
        if !reseed.is_empty() {
            let envs: Vec<usize> = reseed.iter().map(|r| r.0).collect();
            let s: Vec<Option<u64>> = reseed.iter().map(|r| Some(r.1)).collect();
            let obs = pool.reset_envs(&envs, &s)?;
            for &g in &envs {
                stacker.reset(g, &obs.u8()[g * FRAME_LEN..(g + 1) * FRAME_LEN]);
            }
        }
    }
    let (returns, lengths): (Vec<f64>, Vec<usize>) = results
        .into_iter()
        .map(|r| r.expect("every episode ran"))
        .unzip();
    let (mean, std, min, max) = anneal_datasets::rollout::summarize(&returns);
    Ok(EvalReport {
        env_id: spec.env_id.clone(),
        episodes: cfg.episodes,
        seed: cfg.seed,
        epsilon: cfg.epsilon,
        min,
        max,
        returns,
        lengths,
        mean,
        std,
    })
}

/// One row of a run's `eval.csv`.
#[derive(serde::Serialize)]
struct EvalRow {
    update: u64,
    mean: f64,
    std: f64,
    min: f64,
    max: f64,
    mean_length: f64,
}

/// What [`evaluate_run`] evaluates and how.
pub struct RunEvalArgs {
    /// The run directory of `anneal atari train`.
    pub run: PathBuf,
    pub episodes: usize,
    pub epsilon: f64,
    pub seed: u64,
    pub workers: usize,
    pub envs_per_worker: usize,
    /// Extra `gymnasium.make` kwargs of the evaluation env.
    pub env_kwargs: Option<serde_json::Value>,
    /// Only the selected and the final checkpoint (not the whole learning curve).
    pub selected_only: bool,
}

/// What [`evaluate_run`] found: the selected checkpoint's evaluation (the final one's when
/// the selected is not among those evaluated).
pub struct RunEval {
    pub selected_update: u64,
    pub report: EvalReport,
}

/// Evaluates the checkpoints of an Atari run through one pool (the same episodes for each)
/// and writes `eval.csv`, `eval.json` and `eval.png` into it. `on_checkpoint(done, total,
/// update, report)` is called after each.
pub fn evaluate_run(
    a: &RunEvalArgs,
    on_checkpoint: &mut dyn FnMut(usize, usize, u64, &EvalReport),
) -> Result<RunEval> {
    let info = arun::RunInfo::load(&a.run)?;
    let cfg = DiscreteConfig::load(&a.run.join("config.toml"))
        .with_context(|| format!("{}: config.toml", a.run.display()))?;
    let sel = anneal_learners::run::Selection::load(&a.run)?;
    let mut cks = arun::checkpoints(&a.run)?;
    anyhow::ensure!(!cks.is_empty(), "{}: no checkpoints", a.run.display());
    if a.selected_only {
        cks.retain(|(_, s)| s.update == sel.selected_update || s.update == sel.final_update);
    }
    let mut pool = VecEnv::start(anneal_atari::env::pool_config(
        &info.env_id,
        a.workers,
        a.envs_per_worker,
        a.seed,
        a.env_kwargs.as_ref(),
    ))
    .with_context(|| {
        format!(
            "starting {} × {} envs of {}",
            a.workers, a.envs_per_worker, info.env_id
        )
    })?;
    let ecfg = EvalConfig {
        episodes: a.episodes,
        seed: a.seed,
        epsilon: a.epsilon,
    };
    let device = burn::prelude::Device::flex();
    let mut rows = Vec::new();
    let mut selected = None;
    let mut last = None;
    for (i, (dir, st)) in cks.iter().enumerate() {
        let learner = DiscreteLearner::open(&cfg, dir, &device)
            .map_err(|e| anyhow::anyhow!("{}: {e}", dir.display()))?;
        let r = evaluate(&mut pool, &mut |obs| learner.act_greedy(obs), &ecfg)
            .with_context(|| format!("evaluating {}", dir.display()))?;
        on_checkpoint(i + 1, cks.len(), st.update, &r);
        let mean_length = r.lengths.iter().sum::<usize>() as f64 / r.lengths.len() as f64;
        rows.push(EvalRow {
            update: st.update,
            mean: r.mean,
            std: r.std,
            min: r.min,
            max: r.max,
            mean_length,
        });
        if st.update == sel.selected_update {
            selected = Some(r.clone());
        }
        last = Some(r);
    }
    let mut csv = String::from("update,mean,std,min,max,mean_length\n");
    for r in &rows {
        csv.push_str(&format!(
            "{},{},{},{},{},{}\n",
            r.update, r.mean, r.std, r.min, r.max, r.mean_length
        ));
    }
    anneal_learners::run::record_eval_sums(&a.run, false)?;
    anneal_datasets::atomic_write(&a.run.join("eval.csv"), csv.as_bytes())?;
    let out = serde_json::json!({
        "algo": info.algo,
        "env_id": info.env_id,
        "seed": info.seed,
        "selected_update": sel.selected_update,
        "selected": selected,
        "final_update": sel.final_update,
        "final": last,
        "episodes": a.episodes,
        "epsilon": a.epsilon,
    });
    anneal_datasets::atomic_write(
        &a.run.join("eval.json"),
        serde_json::to_string_pretty(&out)?.as_bytes(),
    )?;
    anneal_learners::run::record_eval_sums(&a.run, true)?;
    plot_curve(&a.run, &rows, sel.selected_update, &info)?;
    let report = selected.or(last).expect("one checkpoint");
    Ok(RunEval {
        selected_update: sel.selected_update,
        report,
    })
}

/// Return against update for one run (`eval.png`), the selected checkpoint marked, τ on the
/// second axis.
fn plot_curve(run: &Path, rows: &[EvalRow], selected: u64, info: &RunInfo) -> Result<()> {
    use anneal_plot::{Axis, Figure, LineChart, Series};
    let pts: Vec<(f64, f64)> = rows.iter().map(|r| (r.update as f64, r.mean)).collect();
    let lo: Vec<(f64, f64)> = rows
        .iter()
        .map(|r| (r.update as f64, r.mean - r.std))
        .collect();
    let hi: Vec<(f64, f64)> = rows
        .iter()
        .map(|r| (r.update as f64, r.mean + r.std))
        .collect();
    let mut ch = LineChart::new(format!(
        "{} {} (seed {})",
        info.env_id, info.algo, info.seed
    ))
    .x_label("update")
    .y_label("return")
    .y2_label("τ");
    ch.push(Series::line("mean return", pts.clone()));
    ch.push(Series::points("checkpoints", pts));
    ch.push(Series::dashed("mean − std", lo));
    ch.push(Series::dashed("mean + std", hi));
    let taus: Vec<(f64, f64)> = arun::checkpoints(run)?
        .iter()
        .filter_map(|(_, s)| Some((s.update as f64, s.tau_trained?)))
        .collect();
    if !taus.is_empty() {
        ch.push(Series::line("τ trained with", taus).axis(Axis::Right));
    }
    if let Some(r) = rows.iter().find(|r| r.update == selected) {
        ch.push(
            Series::points(
                format!("selected (u{selected})"),
                vec![(r.update as f64, r.mean)],
            )
            .width(8),
        );
    }
    let png = run.join("eval.png");
    Figure::new(1, 1)
        .panel(ch)
        .save_png(&png, (1000, 600))
        .context("drawing the figure")?;
    Ok(())
}

/// One method on one game: the seeds' selected-checkpoint scores and their curves.
struct Cell {
    scores: Vec<f64>,
    curves: Vec<Vec<(f64, f64)>>,
}

fn read_eval_csv(p: &Path) -> Result<Vec<(f64, f64)>> {
    let text = std::fs::read_to_string(p).with_context(|| p.display().to_string())?;
    let mut out = Vec::new();
    for line in text.lines().skip(1) {
        let f: Vec<&str> = line.split(',').collect();
        anyhow::ensure!(f.len() >= 2, "{}: bad row {line:?}", p.display());
        out.push((f[0].parse()?, f[1].parse()?));
    }
    Ok(out)
}

fn family(method: &str) -> &str {
    match method.split_once('-') {
        Some((f, _)) if f == "bcq" || f == "cql" => f,
        _ => method,
    }
}

/// Table 2 over the output of `scripts/reproduce-atari` (`root/GAME/{dqn, data.frames,
/// runs/METHOD-sSEED}`): `table.md` (online DQN, the behavior data, each method's selected
/// scores, mean ± sample std over seeds; with `best`, each baseline family's best grid value
/// per game) and `curves.png` (Figure 4) in `out`. Returns the table and the two paths.
pub fn table(root: &Path, out: &Path, best: bool) -> Result<(String, PathBuf, PathBuf)> {
    use std::collections::BTreeMap;
    std::fs::create_dir_all(out)?;
    let mut games: Vec<String> = Vec::new();
    // game → method → cell
    let mut cells: BTreeMap<String, BTreeMap<String, Cell>> = BTreeMap::new();
    let mut behavior: BTreeMap<String, (f64, f64)> = BTreeMap::new();
    let mut online: BTreeMap<String, f64> = BTreeMap::new();
    let mut rd: Vec<_> = std::fs::read_dir(root)
        .with_context(|| format!("reading {}", root.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.join("runs").is_dir())
        .collect();
    rd.sort();
    for gdir in rd {
        let game = gdir.file_name().unwrap().to_string_lossy().into_owned();
        games.push(game.clone());
        let data = gdir.join("data.frames");
        if data.exists() {
            // The episode table is in the header: no frames are read.
            let (_, eps) = anneal_datasets::frames::read_episodes(&data)?;
            let rets: Vec<f64> = eps.iter().filter(|e| e.complete).map(|e| e.ret).collect();
            let (m, sd, _, _) = summarize(&rets);
            behavior.insert(game.clone(), (m, sd));
        }
        if let Ok(f) = dqn::DqnFile::read(&gdir.join("dqn")) {
            if let Some(r) = f.summary.mean_return_last_100 {
                online.insert(game.clone(), r);
            }
        }
        let mut runs: Vec<_> = std::fs::read_dir(gdir.join("runs"))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.join("eval.json").exists())
            .collect();
        runs.sort();
        for r in runs {
            let name = r.file_name().unwrap().to_string_lossy().into_owned();
            let method = match name.rsplit_once("-s") {
                Some((m, s)) if s.parse::<u64>().is_ok() => m.to_string(),
                _ => name.clone(),
            };
            for f in anneal_learners::run::EVAL_FILES {
                anneal_learners::run::verify_run_file(&r, f)?;
            }
            let ev: serde_json::Value =
                serde_json::from_str(&std::fs::read_to_string(r.join("eval.json"))?)?;
            let score = ev["selected"]["mean"]
                .as_f64()
                .or_else(|| ev["final"]["mean"].as_f64())
                .with_context(|| format!("{}: eval.json has no score", r.display()))?;
            let cell = cells
                .entry(game.clone())
                .or_default()
                .entry(method)
                .or_insert(Cell {
                    scores: vec![],
                    curves: vec![],
                });
            cell.scores.push(score);
            cell.curves.push(read_eval_csv(&r.join("eval.csv"))?);
        }
    }
    anyhow::ensure!(
        !games.is_empty(),
        "{}: no GAME/runs directories",
        root.display()
    );
    // Methods in Table 2's order, then any others.
    let order = ["bcq", "rem", "cql", "ours", "constant", "bc"];
    let mut methods: Vec<String> = cells.values().flat_map(|m| m.keys().cloned()).collect();
    methods.sort_by_key(|m| {
        (
            order
                .iter()
                .position(|o| family(m) == *o || m == o)
                .unwrap_or(99),
            m.clone(),
        )
    });
    methods.dedup();
    // --best: per game, the family member with the best mean.
    let mut best_of: BTreeMap<(String, String), String> = BTreeMap::new();
    if best {
        for (g, ms) in &cells {
            for (m, c) in ms {
                let f = family(m).to_string();
                let sc = mean_std(&c.scores).0;
                let e = best_of.entry((g.clone(), f)).or_insert_with(|| m.clone());
                if mean_std(&ms[e.as_str()].scores).0 < sc {
                    *e = m.clone();
                }
            }
        }
    }
    let rows: Vec<String> = if best {
        let mut r: Vec<String> = methods.iter().map(|m| family(m).to_string()).collect();
        r.dedup();
        r
    } else {
        methods.clone()
    };
    let mut md = String::new();
    md.push_str(&format!(
        "| Method | {} |\n|---|{}\n",
        games.join(" | "),
        "---|".repeat(games.len())
    ));
    md.push_str("| Online DQN (last 100 episodes) |");
    for g in &games {
        md.push_str(
            &online
                .get(g)
                .map(|r| format!(" {r:.1} |"))
                .unwrap_or_else(|| " – |".into()),
        );
    }
    md.push_str("\n| Behavior (dataset episodes) |");
    for g in &games {
        md.push_str(
            &behavior
                .get(g)
                .map(|(m, s)| format!(" {m:.1} ± {s:.1} |"))
                .unwrap_or_else(|| " – |".into()),
        );
    }
    md.push('\n');
    for r in &rows {
        md.push_str(&format!("| {r} |"));
        for g in &games {
            let m = if best {
                best_of.get(&(g.clone(), r.clone())).cloned()
            } else {
                Some(r.clone())
            };
            let c = m
                .as_ref()
                .and_then(|m| cells.get(g).and_then(|ms| ms.get(m)));
            match (m, c) {
                (Some(m), Some(c)) => {
                    let (mu, sd) = mean_std(&c.scores);
                    let tag = if best && m != *r {
                        format!(" ({m})")
                    } else {
                        String::new()
                    };
                    md.push_str(&format!(" {mu:.1} ± {sd:.1}{tag} |"));
                }
                _ => md.push_str(" – |"),
            }
        }
        md.push('\n');
    }
    md.push_str("\nScores: the mean return (ε = 0.001 evaluation episodes) of each run's selected checkpoint (ours: the stopping rule's; baselines: the final one), mean ± sample std (n − 1) over seeds.\n");
    anneal_datasets::atomic_write(&out.join("table.md"), md.as_bytes())?;

    // Figure 4: one panel per game, each method's mean curve over seeds.
    use anneal_plot::{Figure, LineChart, Series};
    let mut fig = Figure::new(1, games.len());
    for g in &games {
        let mut ch = LineChart::new(g.clone())
            .x_label("update")
            .y_label("return");
        let empty = BTreeMap::new();
        let ms = cells.get(g).unwrap_or(&empty);
        for (m, c) in ms {
            if best && best_of.get(&(g.clone(), family(m).to_string())) != Some(m) {
                continue;
            }
            let n = c.curves.iter().map(|v| v.len()).min().unwrap_or(0);
            let pts: Vec<(f64, f64)> = (0..n)
                .map(|i| {
                    let ys: Vec<f64> = c.curves.iter().map(|v| v[i].1).collect();
                    (c.curves[0][i].0, mean_std(&ys).0)
                })
                .collect();
            let s = Series::line(m.clone(), pts);
            ch.push(if m == "ours" { s.width(3) } else { s });
        }
        // The reference lines are drawn even for a game with no evaluated run yet.
        let xmax = ms
            .values()
            .flat_map(|c| c.curves.iter().flatten().map(|p| p.0))
            .fold(1.0, f64::max);
        if let Some((b, _)) = behavior.get(g) {
            ch.push(Series::dashed("behavior", vec![(0.0, *b), (xmax, *b)]));
        }
        if let Some(o) = online.get(g) {
            ch.push(Series::dashed("online DQN", vec![(0.0, *o), (xmax, *o)]));
        }
        fig = fig.panel(ch);
    }
    let png = out.join("curves.png");
    fig.save_png(&png, (700 * games.len() as u32, 500))
        .context("drawing the figure")?;
    Ok((md, out.join("table.md"), png))
}

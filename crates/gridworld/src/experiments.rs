//! The two experiments end to end: run, draw every figure into a folder, and write the summary
//! as markdown (the `anneal gridworld exact|batch` commands are thin wrappers around these).

use crate::batch::{self, ActorStates, BatchConfig, BatchResult, Schedule};
use crate::exact::{self, ExactConfig, ExactResult, Method, Sweep};
use crate::figures::{self, action_heatmap, log_range, policy_plot, state_heatmap};
use crate::model::{softmax, GridWorld, A};
use crate::GridError;
use anneal_plot::{Axis, Figure, Legend, LineChart, Panel, Series, PALETTE};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// What an experiment leaves behind.
#[derive(Debug, Clone)]
pub struct Report {
    /// The summary table and the target checks, as markdown.
    pub markdown: String,
    /// The figures written.
    pub files: Vec<PathBuf>,
    pub seconds: f64,
}

fn ensure_dir(out: &Path) -> Result<(), GridError> {
    std::fs::create_dir_all(out).map_err(|source| GridError::Io {
        path: out.to_path_buf(),
        source,
    })
}

fn met(ok: bool) -> &'static str {
    if ok {
        "**met**"
    } else {
        "**not met**"
    }
}

fn hit_text(h: Option<usize>, of: usize) -> String {
    match h {
        Some(i) => i.to_string(),
        None => format!("not within {of}"),
    }
}

fn schedule_text(m: &Method) -> String {
    match *m {
        Method::Vanilla => "τ = 0".into(),
        Method::Continuation { tau0, decay, every } => {
            format!("τ0 = {tau0}, ×{decay} every {every}")
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Exact gradients (Figure 1)
// ---------------------------------------------------------------------------------------------

/// Runs the exact-gradient experiment and writes `fig1a_layout.png`, `fig1b_exact_curves.png`
/// and `fig1c_exact_sweep.png` into `out`.
pub fn exact(cfg: &ExactConfig, out: &Path) -> Result<(Report, ExactResult), GridError> {
    let t0 = Instant::now();
    ensure_dir(out)?;
    let res = exact::exact_experiment(cfg)?;
    let world = GridWorld::paper(cfg.gamma)?;
    let mut files = Vec::new();

    // Figure 1a: the layout and the bad initial policy.
    let pi0 = softmax(&exact::bad_init(world.n_states(), cfg.init_right_logit));
    let p = out.join("fig1a_layout.png");
    policy_plot(
        &world,
        &pi0,
        "Grid world and the bad initial policy (Fig. 1a)",
    )
    .save_png(&p, (640, 640))?;
    files.push(p);

    // Figure 1b: the best run of each method, τ of the continuation on the right axis.
    let curve = |r: &exact::Run| -> Vec<(f64, f64)> {
        r.values
            .iter()
            .enumerate()
            .map(|(j, &v)| ((j + 1) as f64, v))
            .collect()
    };
    let (v, c) = (res.vanilla.best(), res.continuation.best());
    let n = cfg.iterations as f64 + 1.0;
    let chart = LineChart::new("Exact gradients from the bad initialisation (Fig. 1b)")
        .x_label("iteration + 1 (log scale)")
        .y_label("V^π(ρ)")
        .y2_label("τ of the continuation")
        .x_log(true)
        .y2_log(true)
        .y2_range(1e-6, 2.0)
        .y_range(-0.02, res.optimal_value * 1.08)
        .legend(Legend::MiddleRight)
        .series(Series::line(format!("vanilla PG (lr {})", v.lr), curve(v)).colour(PALETTE[0]))
        .series(Series::line(format!("continuation (lr {})", c.lr), curve(c)).colour(PALETTE[1]))
        .series(
            Series::dashed(
                "optimal V*(ρ)",
                vec![(1.0, res.optimal_value), (n, res.optimal_value)],
            )
            .colour((60, 60, 60))
            .width(1),
        )
        .series(
            Series::dashed("95 % of V*", vec![(1.0, res.target), (n, res.target)])
                .colour((150, 150, 150))
                .width(1),
        )
        .series(
            Series::line(
                "τ ≥ 1e-6 (right axis)",
                c.taus
                    .iter()
                    .enumerate()
                    .filter(|&(_, &t)| t >= 1e-6)
                    .map(|(j, &t)| ((j + 1) as f64, t))
                    .collect(),
            )
            .colour(PALETTE[1])
            .style(anneal_plot::LineStyle::Dashed)
            .width(1)
            .axis(Axis::Right),
        );
    let p = out.join("fig1b_exact_curves.png");
    chart.save_png(&p, (900, 600))?;
    files.push(p);

    // Every learning rate of both sweeps.
    let sweep_chart = |sw: &Sweep, title: &str| {
        let mut ch = LineChart::new(title)
            .x_label("iteration + 1 (log scale)")
            .y_label("V^π(ρ)")
            .x_log(true)
            .y_range(-0.02, res.optimal_value * 1.08)
            .legend(Legend::UpperLeft);
        for (i, r) in sw.runs.iter().enumerate() {
            ch.push(
                Series::line(format!("lr {}", r.lr), curve(r))
                    .colour(PALETTE[i % PALETTE.len()])
                    .width(1),
            );
        }
        ch
    };
    let p = out.join("fig1c_exact_sweep.png");
    Figure::new(1, 2)
        .panel(sweep_chart(&res.vanilla, "vanilla PG, every learning rate"))
        .panel(sweep_chart(
            &res.continuation,
            "continuation, every learning rate",
        ))
        .save_png(&p, (1200, 500))?;
    files.push(p);

    let markdown = exact_markdown(cfg, &res, t0.elapsed().as_secs_f64());
    Ok((
        Report {
            markdown,
            files,
            seconds: t0.elapsed().as_secs_f64(),
        },
        res,
    ))
}

fn exact_markdown(cfg: &ExactConfig, res: &ExactResult, seconds: f64) -> String {
    let mut m = String::new();
    let (v, c) = (res.vanilla.best(), res.continuation.best());
    let _ = writeln!(m, "### Exact gradients (Figure 1)\n");
    let _ = writeln!(
        m,
        "γ = {}, bad initialisation θ(s, right) = {} (π(right|s) = {:.2}), V^π0(ρ) = {:.2e}, \
         V*(ρ) = {:.4}, target 95 % = {:.4}; {} iterations per run, learning rates {:?}; \
         β: normalised U[0, 1] draws per state, seed {}. Took {:.1} s.\n",
        cfg.gamma,
        cfg.init_right_logit,
        cfg.init_right_logit.exp() / (cfg.init_right_logit.exp() + 3.0),
        res.initial_value,
        res.optimal_value,
        res.target,
        cfg.iterations,
        cfg.learning_rates,
        cfg.behavior_seed,
        seconds
    );
    let _ = writeln!(
        m,
        "| method | schedule | best lr | iterations to 95 % of V* | final V^π(ρ) |"
    );
    let _ = writeln!(m, "|---|---|---|---|---|");
    for (sw, r) in [(&res.vanilla, v), (&res.continuation, c)] {
        let _ = writeln!(
            m,
            "| {} | {} | {} | {} | {:.4} |",
            sw.method.name(),
            schedule_text(&sw.method),
            r.lr,
            hit_text(r.hit, cfg.iterations),
            r.final_value()
        );
    }
    let speed = res.speedup();
    let _ = writeln!(
        m,
        "\nTarget: continuation reaches 95 % in at least 5× fewer iterations than the best vanilla PG: \
         ratio {} → {}.\n",
        speed.map(|s| format!("{s:.1}×")).unwrap_or_else(|| "undefined (a method never reached 95 %)".into()),
        met(speed.is_some_and(|s| s >= 5.0))
    );
    let _ = writeln!(m, "Iterations to 95 % per learning rate:\n");
    let _ = write!(m, "| lr |");
    for r in &res.vanilla.runs {
        let _ = write!(m, " {} |", r.lr);
    }
    let _ = writeln!(m, "\n|---|{}", "---|".repeat(res.vanilla.runs.len()));
    for sw in [&res.vanilla, &res.continuation] {
        let _ = write!(m, "| {} |", sw.method.name());
        for r in &sw.runs {
            let _ = write!(
                m,
                " {} |",
                r.hit.map(|h| h.to_string()).unwrap_or_else(|| "–".into())
            );
        }
        let _ = writeln!(m);
    }
    let short = cfg.robustness_iterations.min(cfg.iterations);
    let _ = writeln!(
        m,
        "\nRobustness of the continuation (best lr of the sweep, {short} iterations each; vanilla PG \
         does not depend on β):\n"
    );
    let _ = writeln!(
        m,
        "| variant | best lr | iterations to 95 % | final V^π(ρ) |"
    );
    let _ = writeln!(m, "|---|---|---|---|");
    for (seed, sw) in &res.by_seed {
        let r = sw.best();
        let _ = writeln!(
            m,
            "| β seed {seed} | {} | {} | {:.4} |",
            r.lr,
            hit_text(r.hit, short),
            r.final_value()
        );
    }
    for sw in &res.by_schedule {
        let r = sw.best();
        let _ = writeln!(
            m,
            "| schedule {} | {} | {} | {:.4} |",
            schedule_text(&sw.method),
            r.lr,
            hit_text(r.hit, short),
            r.final_value()
        );
    }
    m
}

// ---------------------------------------------------------------------------------------------
// Batch soft policy iteration (Figures 2, 5, 6)
// ---------------------------------------------------------------------------------------------

/// The batch experiment: what [`batch::run_batch`] needs, plus robustness checks.
#[derive(Debug, Clone)]
pub struct BatchPlan {
    pub config: BatchConfig,
    /// Further datasets (collection seeds) on which every setting is rerun, for robustness.
    pub extra_dataset_seeds: Vec<u64>,
    /// Also run the variant whose actor is updated in every state (see [`ActorStates`]).
    pub ablate_actor_states: bool,
}

impl Default for BatchPlan {
    fn default() -> Self {
        BatchPlan {
            config: BatchConfig::default(),
            extra_dataset_seeds: vec![1, 2],
            ablate_actor_states: true,
        }
    }
}

/// Results of [`batch_experiment`].
pub struct BatchOutcome {
    pub main: BatchResult,
    pub other_datasets: Vec<(u64, BatchResult)>,
    pub ablation: Option<BatchResult>,
    pub collect_seconds: f64,
}

/// Collects the data through the bridge, learns under every τ setting, draws Figures 2, 5, 6
/// and writes the summary.
pub fn batch_experiment(plan: &BatchPlan, out: &Path) -> Result<(Report, BatchOutcome), GridError> {
    let t0 = Instant::now();
    let cfg = &plan.config;
    cfg.validate()?;
    ensure_dir(out)?;
    let world = GridWorld::paper(cfg.gamma)?;
    let behavior = batch::behavior_policy(world.n_states(), cfg.behavior);
    let data = batch::collect(&world, &behavior, &cfg.collect)?;
    let mut extra_data = Vec::new();
    for &seed in &plan.extra_dataset_seeds {
        let c = batch::CollectConfig {
            seed,
            ..cfg.collect.clone()
        };
        extra_data.push((seed, batch::collect(&world, &behavior, &c)?));
    }
    let collect_seconds = t0.elapsed().as_secs_f64();
    let main = batch::run_batch(&world, data.clone(), cfg)?;
    let ablation = if plan.ablate_actor_states {
        let other = match cfg.actor_states {
            ActorStates::Batch => ActorStates::All,
            ActorStates::All => ActorStates::Batch,
        };
        let c = BatchConfig {
            actor_states: other,
            ..cfg.clone()
        };
        Some(batch::run_batch(&world, data, &c)?)
    } else {
        None
    };
    let mut other_datasets = Vec::new();
    for (seed, d) in extra_data {
        other_datasets.push((seed, batch::run_batch(&world, d, cfg)?));
    }
    let files = batch_figures(&world, &main, out)?;
    let outcome = BatchOutcome {
        main,
        other_datasets,
        ablation,
        collect_seconds,
    };
    let markdown = batch_markdown(&outcome, t0.elapsed().as_secs_f64());
    Ok((
        Report {
            markdown,
            files,
            seconds: t0.elapsed().as_secs_f64(),
        },
        outcome,
    ))
}

fn batch_figures(
    world: &GridWorld,
    res: &BatchResult,
    out: &Path,
) -> Result<Vec<PathBuf>, GridError> {
    let cfg = &res.config;
    let mut files = Vec::new();
    let counts: Vec<f64> = res.data.state_counts().iter().map(|&c| c as f64).collect();

    // Figure 5 (left): the behavior policy and the data's state visitation.
    let p = out.join("fig5_behavior.png");
    Figure::new(1, 2)
        .panel(policy_plot(world, &res.behavior, "behavior policy β"))
        .panel(state_heatmap(
            world,
            &counts,
            &format!("visits in the {} transitions", res.data.transitions.len()),
            "count",
            log_range(&counts, 1.0),
        ))
        .save_png(&p, (1100, 520))?;
    files.push(p);

    // Figure 5 (right): learning curves, mean over seeds at each setting's best lr.
    let mut chart =
        LineChart::new("Batch soft policy iteration: V^π(ρ) of the learned policy (Fig. 5)")
            .x_label("iteration")
            .y_label("V^π(ρ)")
            .y_range(-0.02, res.optimal_value * 1.08)
            .legend(Legend::MiddleRight);
    for (i, s) in res.settings.iter().enumerate() {
        let first = &s.runs[0].curve;
        let pts: Vec<(f64, f64)> = (0..first.len())
            .map(|k| {
                let v = s.runs.iter().map(|r| r.curve[k].1).sum::<f64>() / s.runs.len() as f64;
                (first[k].0 as f64, v)
            })
            .collect();
        let width = if s.schedule.is_continuation() { 3 } else { 2 };
        chart.push(
            Series::line(format!("{} (lr {})", s.schedule.label(), s.best_lr), pts)
                .colour(PALETTE[i % PALETTE.len()])
                .width(width),
        );
    }
    let it = cfg.iterations as f64;
    chart.push(
        Series::dashed(
            "behavior V^β(ρ)",
            vec![(0.0, res.behavior_value), (it, res.behavior_value)],
        )
        .colour((90, 90, 90))
        .width(1),
    );
    chart.push(
        Series::dashed(
            "optimal V*(ρ)",
            vec![(0.0, res.optimal_value), (it, res.optimal_value)],
        )
        .colour((30, 30, 30))
        .width(1),
    );
    let p = out.join("fig5_curves.png");
    chart.save_png(&p, (900, 600))?;
    files.push(p);

    // Figure 2: Q error at the snapshots, the learned policy and its visitation, for τ = 0.001,
    // τ = 1 and the continuation (first seed).
    let rows: Vec<&batch::SettingSummary> = [Schedule::Constant(0.001), Schedule::Constant(1.0)]
        .iter()
        .filter_map(|sc| res.settings.iter().find(|s| s.schedule == *sc))
        .chain(res.continuation())
        .collect();
    let all_err: Vec<f64> = rows
        .iter()
        .flat_map(|s| s.runs[0].snapshots.iter())
        .flat_map(|sn| sn.error.iter().flatten().copied())
        .collect();
    let err_range = log_range(&all_err, 1e-3);
    let visits: Vec<Vec<f64>> = rows
        .iter()
        .map(|s| world.visits(&s.runs[0].last().policy, cfg.visit_horizon))
        .collect();
    let all_visits: Vec<f64> = visits.iter().flatten().copied().collect();
    let visit_range = log_range(&all_visits, 1e-3);
    let n_snap = rows.first().map(|s| s.runs[0].snapshots.len()).unwrap_or(0);
    let mut fig = Figure::new(rows.len(), n_snap + 2)
        .title("Error of the learned Q against the exact soft Q of the same policy, the learned policy, its visitation (Fig. 2)");
    for (s, vis) in rows.iter().zip(&visits) {
        let run = &s.runs[0];
        for sn in &run.snapshots {
            fig.push(action_heatmap(
                world,
                &sn.error,
                &format!("{}: error, iteration {}", s.schedule.label(), sn.iteration),
                "error",
                err_range,
            ));
        }
        let last = run.last();
        fig.push(policy_plot(
            world,
            &last.policy,
            &format!("{}: π, V = {:.3}", s.schedule.label(), last.value),
        ));
        fig.push(state_heatmap(
            world,
            vis,
            &format!(
                "{}: visits in {} steps",
                s.schedule.label(),
                cfg.visit_horizon
            ),
            "visits",
            visit_range,
        ));
    }
    let p = out.join("fig2_batch.png");
    fig.save_png(
        &p,
        (300 * (n_snap as u32 + 2), 290 * rows.len() as u32 + 40),
    )?;
    files.push(p);

    // Every setting: the learned policy over its visitation.
    let cols = res.settings.len().div_ceil(2).max(1);
    let mut fig = Figure::new(2, cols)
        .title("Learned policies (arrows) over their visitation, every τ setting");
    let vis_all: Vec<Vec<f64>> = res
        .settings
        .iter()
        .map(|s| world.visits(&s.runs[0].last().policy, cfg.visit_horizon))
        .collect();
    let range_all = log_range(vis_all.iter().flatten(), 1e-3);
    for (s, vis) in res.settings.iter().zip(&vis_all) {
        let last = s.runs[0].last();
        fig.push(
            state_heatmap(
                world,
                vis,
                &format!("{}: V = {:.3}", s.schedule.label(), last.value),
                "visits",
                range_all,
            )
            .arrows(figures::arrows(world, &last.policy)),
        );
    }
    let p = out.join("fig2_all_policies.png");
    fig.save_png(&p, (380 * cols as u32, 760))?;
    files.push(p);

    // Figure 6: error and ensemble variance of the continuation run, and variance against error.
    if let Some(s) = res.continuation() {
        let run = &s.runs[0];
        let errs: Vec<f64> = run
            .snapshots
            .iter()
            .flat_map(|sn| sn.error.iter().flatten().copied())
            .collect();
        let vars: Vec<f64> = run
            .snapshots
            .iter()
            .flat_map(|sn| sn.q_var.iter().flatten().copied())
            .collect();
        let (er, vr) = (log_range(&errs, 1e-4), log_range(&vars, 1e-6));
        let n = run.snapshots.len();
        let mut fig = Figure::new(2, n + 1)
            .title(format!("Continuation: error of the mean of K = {} critics (top) and their variance (bottom) (Fig. 6)", cfg.ensemble));
        for sn in &run.snapshots {
            fig.push(action_heatmap(
                world,
                &sn.error,
                &format!("error, iteration {}", sn.iteration),
                "error",
                er,
            ));
        }
        let mut scatter = LineChart::new("variance against error")
            .x_label("error of the ensemble mean (log)")
            .y_label("ensemble variance (log)")
            .x_log(true)
            .y_log(true)
            .legend(Legend::LowerRight);
        for (i, sn) in run.snapshots.iter().enumerate() {
            let pts: Vec<(f64, f64)> = (0..world.n_states())
                .filter(|&st| !world.is_terminal(st))
                .flat_map(|st| (0..A).map(move |a| (st, a)))
                .map(|(st, a)| (sn.error[st][a].max(1e-6), sn.q_var[st][a].max(1e-10)))
                .collect();
            scatter.push(
                Series::points(format!("iteration {}", sn.iteration), pts)
                    .colour(PALETTE[i % PALETTE.len()])
                    .width(1),
            );
        }
        fig.push(Panel::Lines(scatter));
        for sn in &run.snapshots {
            fig.push(action_heatmap(
                world,
                &sn.q_var,
                &format!("variance, iteration {}", sn.iteration),
                "var",
                vr,
            ));
        }
        let p = out.join("fig6_ensemble.png");
        fig.save_png(&p, (330 * (n as u32 + 1), 700))?;
        files.push(p);
    }
    Ok(files)
}

fn batch_markdown(o: &BatchOutcome, seconds: f64) -> String {
    let res = &o.main;
    let cfg = &res.config;
    let mut m = String::new();
    let pct = |v: f64| 100.0 * v / res.optimal_value;
    let _ = writeln!(m, "### Batch soft policy iteration (Figures 2, 5, 6)\n");
    let _ = writeln!(
        m,
        "Data: {} transitions ({} episodes) collected through the sim bridge from `{}` ({} envs \
         in one Python sidecar, seed {}), behavior β = {:?} over [up, down, left, right] in every \
         state. V^β(ρ) = {:.4}, V^β̂(ρ) = {:.4} (β̂ fitted, pseudo-count {}), V*(ρ) = {:.4}. \
         Algorithm 1 with tabular parts: {} iterations, mini-batch {}, critic step {}, K = {} \
         critics from U[{}, {}], actor from θ(s, right) = {}, actor updated on {}. Numbers are \
         means over {} seeds at each setting's best actor lr from {:?}. Rarely visited: the {} \
         non-terminal states seen at most {} times. Collection took {:.1} s, everything {:.1} s.\n",
        res.data.transitions.len(),
        res.data.episodes(),
        batch::ENV_ID,
        cfg.collect.envs,
        cfg.collect.seed,
        cfg.behavior,
        res.behavior_value,
        res.beta_hat_value,
        cfg.behavior_pseudo_count,
        res.optimal_value,
        cfg.iterations,
        cfg.batch_size,
        cfg.critic_lr,
        cfg.ensemble,
        cfg.critic_init.0,
        cfg.critic_init.1,
        cfg.init_right_logit,
        match cfg.actor_states {
            ActorStates::Batch => "the mini-batch states (Algorithm 1, line 11)",
            ActorStates::All => "every state",
        },
        cfg.seeds.len(),
        cfg.actor_lrs,
        res.rare_states.len(),
        res.rare_visits,
        o.collect_seconds,
        seconds
    );
    let _ = writeln!(
        m,
        "| setting | best lr | final V^π(ρ) [min, max] | % of V* | Q error, all | rarely visited | others | V of exact π*_τ |"
    );
    let _ = writeln!(m, "|---|---|---|---|---|---|---|---|");
    for s in &res.settings {
        let exact_opt = match s.schedule {
            Schedule::Constant(t) => res
                .exact_optimum_by_tau
                .iter()
                .find(|(tau, _)| *tau == t)
                .map(|(_, v)| format!("{v:.4}"))
                .unwrap_or_default(),
            _ => "–".into(),
        };
        let _ = writeln!(
            m,
            "| {} | {} | {:.4} [{:.4}, {:.4}] | {:.1} % | {:.4} | {:.4} | {:.4} | {} |",
            s.schedule.label(),
            s.best_lr,
            s.value,
            s.value_min,
            s.value_max,
            pct(s.value),
            s.error_all,
            s.error_rare,
            s.error_frequent,
            exact_opt
        );
    }
    let _ = writeln!(m, "\nTargets (from the numbers above):\n");
    if let Some(s) = res.constant(0.001) {
        let _ = writeln!(
            m,
            "- constant τ = 0.001 ends below the behavior policy's value: {:.4} vs {:.4} → {}",
            s.value,
            res.behavior_value,
            met(s.value < res.behavior_value)
        );
    }
    if let Some(s) = res.constant(1.0) {
        let frac = (s.value - res.behavior_value) / (res.optimal_value - res.behavior_value);
        let _ = writeln!(
            m,
            "- constant τ = 1 stays near it: {:.4} vs {:.4}, {:.0} % of the way from V^β to V* \
             (counted as near when at most 25 %) → {}",
            s.value,
            res.behavior_value,
            100.0 * frac,
            met(frac.abs() <= 0.25)
        );
    }
    if let Some(c) = res.continuation() {
        let _ = writeln!(
            m,
            "- continuation ends within 5 % of optimal: {:.4} = {:.1} % of V* → {}",
            c.value,
            pct(c.value),
            met(c.value >= 0.95 * res.optimal_value)
        );
        if let Some(s) = res.constant(0.001) {
            let _ = writeln!(
                m,
                "- with lower Q error than τ = 0.001 on rarely visited states: {:.4} vs {:.4} → {}",
                c.error_rare,
                s.error_rare,
                met(c.error_rare < s.error_rare)
            );
        }
    }
    let _ = writeln!(
        m,
        "\nEnsemble of K = {} critics, continuation run (appendix D.1, Figure 6): correlation of the \
         error |Q̄ − Q̃| with the ensemble's spread over all non-terminal (s, a).\n",
        cfg.ensemble
    );
    let _ = writeln!(m, "| iteration | Pearson(error, std) | Spearman(error, var) | mean var, rarely visited | mean var, others |");
    let _ = writeln!(m, "|---|---|---|---|---|");
    for e in &res.ensemble {
        let _ = writeln!(
            m,
            "| {} | {:.3} | {:.3} | {:.2e} | {:.2e} |",
            e.iteration, e.pearson, e.spearman, e.mean_var_rare, e.mean_var_frequent
        );
    }
    if !o.other_datasets.is_empty() || o.ablation.is_some() {
        let _ = writeln!(m, "\nRobustness: final V^π(ρ) (mean over seeds, best lr) on other datasets and with the actor updated elsewhere:\n");
        let _ = write!(m, "| run |");
        for s in &res.settings {
            let _ = write!(m, " {} |", s.schedule.label());
        }
        let _ = writeln!(
            m,
            " V^β(ρ) |\n|---|{}---|",
            "---|".repeat(res.settings.len())
        );
        let row = |m: &mut String, name: String, r: &BatchResult| {
            let _ = write!(m, "| {name} |");
            for s in &r.settings {
                let _ = write!(m, " {:.4} |", s.value);
            }
            let _ = writeln!(m, " {:.4} |", r.behavior_value);
        };
        row(
            &mut m,
            format!("main (data seed {})", cfg.collect.seed),
            res,
        );
        for (seed, r) in &o.other_datasets {
            row(&mut m, format!("data seed {seed}"), r);
        }
        if let Some(r) = &o.ablation {
            let name = match r.config.actor_states {
                ActorStates::All => "actor on every state",
                ActorStates::Batch => "actor on mini-batch states",
            };
            row(
                &mut m,
                format!("{name} (data seed {})", cfg.collect.seed),
                r,
            );
        }
    }
    let _ = writeln!(
        m,
        "\nFinal V^π(ρ) per actor learning rate (main run, mean over seeds):\n"
    );
    let _ = write!(m, "| setting |");
    for lr in &cfg.actor_lrs {
        let _ = write!(m, " {lr} |");
    }
    let _ = writeln!(m, "\n|---|{}", "---|".repeat(cfg.actor_lrs.len()));
    for s in &res.settings {
        let _ = write!(m, "| {} |", s.schedule.label());
        for v in &s.value_by_lr {
            let _ = write!(m, " {v:.3} |");
        }
        let _ = writeln!(m);
    }
    m
}

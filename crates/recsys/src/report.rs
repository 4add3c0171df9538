//! The Table 3 report of a [`TableReport`]: `report.md` (the machine, the command, the
//! simulator, the behavior policies and datasets, the table with its reference rows, the
//! target check and, when the run was an ablation, the ablation table),
//! `results.json` (everything, every run), `curves.csv` (validation precision per epoch per
//! run) and `curves.png` (mean validation curves, one panel per dataset). Every file is
//! written atomically (a temporary file in the same folder, then a rename).

use crate::experiment::{AblationEntry, Row, TableReport, Users};
use crate::features::Feedback;
use crate::{atomic_write, temp_sibling};
use anneal_plot::{Figure, Legend, LineChart, Series};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// "CPU model, N cores" from `/proc/cpuinfo` (Linux), or the core count alone.
pub fn machine() -> String {
    let cores = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1);
    let model = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split(':').nth(1))
                .map(|m| m.trim().to_string())
        })
        .unwrap_or_else(|| std::env::consts::ARCH.to_string());
    format!("{model}, {cores} cores")
}

fn pct(x: f64) -> String {
    format!("{:.1}", 100.0 * x)
}

fn thousands(n: usize) -> String {
    let s = n.to_string();
    let first = match s.len() % 3 {
        0 => 3.min(s.len()),
        r => r,
    };
    let mut out = s[..first].to_string();
    for c in s.as_bytes()[first..].chunks(3) {
        out.push(',');
        out.push_str(std::str::from_utf8(c).expect("digits"));
    }
    out
}

fn data_name(r: &TableReport) -> &'static str {
    match r.layout {
        crate::Layout::Ml100k => "MovieLens-100K",
        crate::Layout::Ml1m => "MovieLens-1M",
    }
}

/// How Ours compares with the baselines over the columns of a table (means over seeds).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Verdict {
    pub columns: usize,
    /// Columns where Ours' mean is above IPS's / Cross-Entropy's.
    pub beats_ips: usize,
    pub beats_ce: usize,
    /// ... by more than the larger of the two cells' seed std.
    pub clearly_beats_ips: usize,
    pub clearly_beats_ce: usize,
    /// Columns ordered Ours > IPS > Cross-Entropy.
    pub paper_order: usize,
}

impl Verdict {
    /// The target of issue 24, as in the paper's Table 3: Ours above IPS in every column and
    /// above Cross-Entropy in at least 4 of 6 (two thirds of the columns).
    pub fn target_holds(&self) -> bool {
        self.columns > 0 && self.beats_ips == self.columns && 3 * self.beats_ce >= 2 * self.columns
    }
}

/// The [`Verdict`] of a table that has all three rows.
pub fn verdict(r: &TableReport) -> Option<Verdict> {
    let mut v = Verdict {
        columns: r.datasets.len(),
        beats_ips: 0,
        beats_ce: 0,
        clearly_beats_ips: 0,
        clearly_beats_ce: 0,
        paper_order: 0,
    };
    for di in 0..r.datasets.len() {
        let o = r.cell(di, Row::Ours)?;
        let i = r.cell(di, Row::Ips)?;
        let c = r.cell(di, Row::CrossEntropy)?;
        let above = |x: &crate::experiment::CellReport| o.test_mean > x.test_mean;
        let clear = |x: &crate::experiment::CellReport| {
            o.test_mean - x.test_mean > o.test_std.max(x.test_std)
        };
        v.beats_ips += above(i) as usize;
        v.beats_ce += above(c) as usize;
        v.clearly_beats_ips += clear(i) as usize;
        v.clearly_beats_ce += clear(c) as usize;
        v.paper_order += (above(i) && i.test_mean > c.test_mean) as usize;
    }
    Some(v)
}

/// The protocol in one line.
fn protocol_line(r: &TableReport) -> String {
    let p = &r.config.protocol;
    let users = match p.users {
        Users::AllLogged => "every user logged (the split only chooses who picks the epoch and \
                             who is scored)"
            .to_string(),
        Users::HeldOut => format!(
            "validation and test users held out of the logged data and of the behavior \
             policies' ratings ({} % of the users logged)",
            (100.0 * r.config.logged_fraction).round()
        ),
    };
    let feedback = match p.feedback {
        Feedback::Threshold => "feedback `1[p ≥ 0.5]`",
        Feedback::Bernoulli => "feedback drawn from the simulator, `r ~ Bernoulli(p)`",
    };
    let tau = match p.tau_decay {
        crate::experiment::TauDecay::PerEpoch => "τ decays by λ per epoch",
        crate::experiment::TauDecay::PerMl1mEpoch => {
            "τ decays by λ per ML-1M epoch's worth of data (6,040 users × the movies logged \
             per user)"
        }
    };
    format!("{} — {users}; {feedback}; {tau}", p.label())
}

fn dataset_label(r: &TableReport, di: usize) -> String {
    let d = &r.datasets[di];
    format!(
        "β {} ratings, {}/user",
        thousands(r.behaviors[d.behavior].ratings),
        d.per_user
    )
}

fn logged_users(r: &TableReport) -> usize {
    // Results from before held-out users existed: everyone was logged.
    if r.logged_users == 0 {
        r.users
    } else {
        r.logged_users
    }
}

/// `Ours > IPS in a of n columns (b clearly) ...` and whether the target holds.
fn verdict_line(v: &Verdict) -> String {
    format!(
        "Ours > IPS in {} of {n} columns ({} by more than a seed std); Ours > Cross-Entropy in \
         {} of {n} ({}); Ours > IPS > Cross-Entropy in {} of {n}. Target (Ours above IPS in \
         every column and above Cross-Entropy in at least two thirds of them, as in the paper's \
         Table 3): **{}**.",
        v.beats_ips,
        v.clearly_beats_ips,
        v.beats_ce,
        v.clearly_beats_ce,
        v.paper_order,
        if v.target_holds() { "holds" } else { "fails" },
        n = v.columns
    )
}

/// The rows of Table 3 (`| label | cell | ... |`), methods then the two references; with
/// `mark_reused`, a method whose cells were reused from another protocol is marked †.
fn table_rows(r: &TableReport, mark_reused: bool) -> Vec<String> {
    let rows = &r.config.rows;
    let best: Vec<f64> = (0..r.datasets.len())
        .map(|di| {
            rows.iter()
                .filter_map(|&row| r.cell(di, row).map(|x| x.test_mean))
                .fold(f64::NEG_INFINITY, f64::max)
        })
        .collect();
    let mut out = Vec::new();
    for &row in rows {
        let reused = mark_reused
            && (0..r.datasets.len()).any(|di| r.cell(di, row).is_some_and(|c| c.reused));
        let mut line = format!("| {}{} |", row.label(), if reused { " †" } else { "" });
        for (di, &b) in best.iter().enumerate() {
            match r.cell(di, row) {
                Some(x) => {
                    let v = format!("{} ± {}", pct(x.test_mean), pct(x.test_std));
                    if x.test_mean == b {
                        let _ = write!(line, " **{v}** |");
                    } else {
                        let _ = write!(line, " {v} |");
                    }
                }
                None => line.push_str(" |"),
            }
        }
        out.push(line);
    }
    let k = r.config.train.top_k;
    let refs: [(String, Vec<f64>); 2] = [
        (
            format!("*β's top-{k}*"),
            r.datasets
                .iter()
                .map(|d| r.behaviors[d.behavior].test_precision)
                .collect(),
        ),
        (
            format!("*most positive in D (everyone the same {k})*"),
            r.datasets
                .iter()
                .map(|d| d.popular_test_precision)
                .collect(),
        ),
    ];
    for (label, values) in refs {
        let mut line = format!("| {label} |");
        for v in values {
            let _ = write!(line, " *{}* |", pct(v));
        }
        out.push(line);
    }
    out
}

/// The ablation section: every protocol's Table 3 and a summary of the verdicts.
pub fn ablation_markdown(entries: &[AblationEntry]) -> String {
    let mut s = String::new();
    let Some(first) = entries.first() else {
        return s;
    };
    let r0 = &first.report;
    let _ = writeln!(s, "## Ablation: which change moves the ordering\n");
    let _ = writeln!(
        s,
        "The same grid under anneal's first protocol, each of the three changes on its own, and \
         all three. Rows marked † were not trained again: the τ schedule changes only Ours, so \
         Cross-Entropy and IPS are the runs of the protocol with the same data, to the last \
         digit. Test precision@{} (%), mean ± std over {} seeds.\n",
        r0.config.train.top_k, r0.config.seeds
    );
    let _ = writeln!(
        s,
        "| protocol | | {} |",
        (0..r0.datasets.len())
            .map(|di| dataset_label(r0, di))
            .collect::<Vec<_>>()
            .join(" | ")
    );
    let _ = writeln!(s, "|---|---|{}", "---:|".repeat(r0.datasets.len()));
    for e in entries {
        let r = &e.report;
        let mut avg = format!("| **{}** | data avg. reward |", e.protocol.label());
        for d in &r.datasets {
            let _ = write!(avg, " {:.2} |", d.average_reward);
        }
        let _ = writeln!(s, "{avg}");
        for line in table_rows(r, true) {
            let _ = writeln!(s, "| {line}");
        }
    }
    let _ = writeln!(s);
    let _ = writeln!(
        s,
        "| protocol | Ours > IPS | Ours > Cross-Entropy | Ours > IPS > Cross-Entropy | best \
         method per column | target |"
    );
    let _ = writeln!(s, "|---|---:|---:|---:|---|---|");
    for e in entries {
        let r = &e.report;
        let Some(v) = verdict(r) else { continue };
        let best: Vec<&str> = (0..r.datasets.len())
            .map(|di| {
                r.config
                    .rows
                    .iter()
                    .filter_map(|&row| r.cell(di, row).map(|c| (row, c.test_mean)))
                    .max_by(|a, b| a.1.total_cmp(&b.1))
                    .map(|(row, _)| row.label())
                    .unwrap_or("")
            })
            .collect();
        let _ = writeln!(
            s,
            "| {} | {} of {n} ({} clear) | {} of {n} ({} clear) | {} of {n} | {} | {} |",
            e.protocol.label(),
            v.beats_ips,
            v.clearly_beats_ips,
            v.beats_ce,
            v.clearly_beats_ce,
            v.paper_order,
            best.join(", "),
            if v.target_holds() { "holds" } else { "fails" },
            n = v.columns
        );
    }
    let _ = writeln!(
        s,
        "\n\"Clear\": Ours' mean is above the other's by more than the larger of the two seed \
         stds. Wall time of each protocol: {}.\n",
        entries
            .iter()
            .map(|e| format!("{} {:.0} s", e.protocol.label(), e.report.wall_s))
            .collect::<Vec<_>>()
            .join("; ")
    );
    s
}

/// The report as markdown, with the ablation section when `ablation` is not empty.
pub fn markdown(
    r: &TableReport,
    ablation: &[AblationEntry],
    command: &str,
    machine: &str,
) -> String {
    let c = &r.config;
    let t = &c.train;
    let mut s = String::new();
    let _ = writeln!(s, "# Table 3 on {} (`anneal recsys table`)\n", data_name(r));
    let _ = writeln!(s, "- Command: `{command}`");
    let _ = writeln!(
        s,
        "- Machine: {machine}; {} worker threads; wall time {:.0} s ({:.1} min)",
        r.threads,
        r.wall_s,
        r.wall_s / 60.0
    );
    let _ = writeln!(
        s,
        "- Data: {} at `{}`: {} users, {} movies, {} ratings ({} % positive, rating ≥ 4)",
        r.layout,
        r.data_dir,
        thousands(r.users),
        thousands(r.movies),
        thousands(r.ratings),
        pct(r.simulator.rating_positive_rate)
    );
    let _ = writeln!(s, "- Protocol: {}", protocol_line(r));
    let _ = writeln!(
        s,
        "- Users: {} logged, {} validation (choose each run's epoch), {} test (scored)",
        logged_users(r),
        r.val_users,
        r.test_users
    );
    let _ = writeln!(
        s,
        "- Target policies: {} epochs, batch {}, Adagrad lr {} (accumulators from {}), \
         embedding dim {}, τ0 = {}, λ = {}; {} seeds (mean ± sample std over seeds); \
         base seed {}",
        t.epochs, t.batch, t.lr, t.adagrad_init_acc, t.dim, t.tau0, t.decay, c.seeds, c.seed
    );
    let _ = writeln!(
        s,
        "- Behavior policies: cross-entropy on the positive pairs among the first N of a \
         random order of the ratings, {} epochs; simulator: dim {}, {} epochs, L2 {}\n",
        c.behavior.epochs, c.sim.dim, c.sim.epochs, c.sim.l2
    );

    let sim = &r.simulator;
    let _ = writeln!(s, "## Simulator\n");
    let _ = writeln!(
        s,
        "| fit on → scored on | ratings scored | accuracy | AUC |"
    );
    let _ = writeln!(s, "|---|---:|---:|---:|");
    let _ = writeln!(
        s,
        "| 90 % → held-out 10 % | {} | {:.3} | {:.3} |",
        thousands(sim.test_ratings),
        sim.test_accuracy,
        sim.test_auc
    );
    let _ = writeln!(
        s,
        "| all → all (the simulator used) | {} | {:.3} | {:.3} |\n",
        thousands(sim.train_ratings + sim.test_ratings),
        sim.refit_accuracy,
        sim.refit_auc
    );
    match c.protocol.feedback {
        Feedback::Threshold => {
            let _ = writeln!(
                s,
                "Feedback is deterministic, `1[p ≥ 0.5]`. It is positive for {} % of all (user, \
                 movie) pairs: the reward of a uniformly random recommender.\n",
                pct(sim.pair_positive_rate)
            );
        }
        Feedback::Bernoulli => {
            let _ = writeln!(
                s,
                "Feedback is drawn, `r ~ Bernoulli(p)`, seeded; scores use its expectation (a \
                 recommended movie counts `p`). The mean `p` over all (user, movie) pairs, the \
                 reward of a uniformly random recommender, is {} %.\n",
                pct(sim.pair_positive_rate)
            );
        }
    }

    let _ = writeln!(s, "## Behavior policies and logged datasets\n");
    let _ = writeln!(
        s,
        "| β trained on | positive pairs | β's expected reward | β's test precision@{} | \
         logged per user | samples | average reward |",
        t.top_k
    );
    let _ = writeln!(s, "|---:|---:|---:|---:|---:|---:|---:|");
    for d in &r.datasets {
        let b = &r.behaviors[d.behavior];
        let _ = writeln!(
            s,
            "| {} ratings | {} | {:.3} | {} % | {} | {} | {:.3} |",
            thousands(b.ratings),
            thousands(b.positives),
            b.expected_reward,
            pct(b.test_precision),
            d.per_user,
            thousands(d.samples),
            d.average_reward
        );
    }
    let _ = writeln!(s);

    let _ = writeln!(
        s,
        "## Table 3: test precision@{} (%), mean ± std over {} seeds\n",
        t.top_k, c.seeds
    );
    let mut head = String::from("| |");
    let mut sep = String::from("|---|");
    let mut avg = String::from("| data avg. reward |");
    let mut size = String::from("| sample size |");
    for (di, d) in r.datasets.iter().enumerate() {
        let _ = write!(
            head,
            " β: {} ratings |",
            thousands(r.behaviors[d.behavior].ratings)
        );
        let _ = di;
        sep.push_str("---:|");
        let _ = write!(avg, " {:.2} |", d.average_reward);
        let _ = write!(size, " {} |", thousands(d.samples));
    }
    for line in [head, sep, avg, size] {
        let _ = writeln!(s, "{line}");
    }
    for line in table_rows(r, false) {
        let _ = writeln!(s, "{line}");
    }
    let _ = writeln!(
        s,
        "\nBold: the best method of its column. The last two rows are references, not \
         trained on D: β's own top-{k} for each test user, and the {k} movies with the most \
         positive feedback in D recommended to every test user (no personalisation).\n",
        k = t.top_k
    );

    let _ = writeln!(
        s,
        "Epoch chosen by validation precision (mean over seeds):\n"
    );
    let _ = writeln!(
        s,
        "| | {} |",
        (0..r.datasets.len())
            .map(|di| dataset_label(r, di))
            .collect::<Vec<_>>()
            .join(" | ")
    );
    let _ = writeln!(s, "|---|{}", "---:|".repeat(r.datasets.len()));
    for &row in &c.rows {
        let mut line = format!("| {} |", row.label());
        for di in 0..r.datasets.len() {
            match r.cell(di, row) {
                Some(x) => {
                    let m = x.runs.iter().map(|r| r.best_epoch as f64).sum::<f64>()
                        / x.runs.len().max(1) as f64;
                    let v =
                        x.runs.iter().map(|r| r.best_val).sum::<f64>() / x.runs.len().max(1) as f64;
                    let _ = write!(line, " {m:.0} (val {}) |", pct(v));
                }
                None => line.push_str(" |"),
            }
        }
        let _ = writeln!(s, "{line}");
    }
    let _ = writeln!(s);

    if let Some(v) = verdict(r) {
        let _ = writeln!(s, "{}\n", verdict_line(&v));
    }
    s.push_str(&ablation_markdown(ablation));
    let _ = writeln!(s, "## Learning curves\n");
    let _ = writeln!(
        s,
        "![validation precision@{} per epoch, mean over seeds](curves.png)\n",
        t.top_k
    );
    let _ = writeln!(
        s,
        "`results.json` holds every run (validation curve, loss curve, chosen epoch, test \
         precision); `curves.csv` the same curves as a table."
    );
    s
}

/// Every run's curves: `dataset,behavior_ratings,per_user,row,seed,epoch,tau,val_precision,loss`.
pub fn curves_csv(r: &TableReport) -> String {
    let mut s =
        String::from("dataset,behavior_ratings,per_user,row,seed,epoch,tau,val_precision,loss\n");
    for c in &r.cells {
        let d = &r.datasets[c.dataset];
        let ratings = r.behaviors[d.behavior].ratings;
        for (seed, run) in c.runs.iter().enumerate() {
            for (e, (v, l)) in run.val_curve.iter().zip(&run.loss_curve).enumerate() {
                let tau = if c.row.method() == crate::Method::Ours {
                    r.config.train.tau0 * c.decay.powi(e as i32)
                } else {
                    0.0
                };
                let _ = writeln!(
                    s,
                    "{},{},{},{},{},{},{:.6},{:.6},{:.6}",
                    c.dataset,
                    ratings,
                    d.per_user,
                    c.row.key(),
                    seed,
                    e + 1,
                    tau,
                    v,
                    l
                );
            }
        }
    }
    s
}

/// Mean validation curves, one panel per dataset (rows: logged per user; columns: β).
pub fn plot_curves(r: &TableReport, png: &Path) -> Result<(), anneal_plot::PlotError> {
    let n_b = r.behaviors.len().max(1);
    let n_k = r.config.per_user.len().max(1);
    let mut fig = Figure::new(n_k, n_b).title(format!(
        "{}: validation precision@{} per epoch (mean over {} seeds)",
        data_name(r),
        r.config.train.top_k,
        r.config.seeds
    ));
    for &k in &r.config.per_user {
        for bi in 0..r.behaviors.len() {
            let Some(di) = r
                .datasets
                .iter()
                .position(|d| d.behavior == bi && d.per_user == k)
            else {
                fig.push(anneal_plot::Panel::Empty);
                continue;
            };
            let d = &r.datasets[di];
            let mut ch = LineChart::new(format!(
                "{} (avg. reward {:.2})",
                dataset_label(r, di),
                d.average_reward
            ))
            .x_label("epoch")
            .y_label("validation precision@10 (%)")
            .legend(Legend::LowerRight);
            for &row in &r.config.rows {
                let Some(c) = r.cell(di, row) else { continue };
                let len = c.runs.iter().map(|x| x.val_curve.len()).min().unwrap_or(0);
                let pts: Vec<(f64, f64)> = (0..len)
                    .map(|e| {
                        let m = c.runs.iter().map(|x| x.val_curve[e]).sum::<f64>()
                            / c.runs.len() as f64;
                        ((e + 1) as f64, 100.0 * m)
                    })
                    .collect();
                ch.push(Series::line(row.label(), pts));
            }
            fig.push(ch);
        }
    }
    let tmp = temp_sibling(png, ".png");
    let res = fig.save_png(&tmp, (600 * n_b as u32, 450 * n_k as u32 + 40));
    match res {
        Ok(()) => std::fs::rename(&tmp, png).map_err(|e| anneal_plot::PlotError::Draw {
            path: png.to_path_buf(),
            msg: e.to_string(),
        }),
        Err(e) => {
            let _ = std::fs::remove_file(&tmp);
            Err(e)
        }
    }
}

/// `results.json` as [`write_all`] writes it: the report, the command and the machine.
#[derive(Debug, Clone, serde::Deserialize)]
pub struct Results {
    pub command: String,
    pub machine: String,
    pub report: TableReport,
    /// Every protocol's table when the run was an ablation (`--ablation`).
    #[serde(default)]
    pub ablation: Vec<AblationEntry>,
}

/// Reads a `results.json` back (to render the report again without training).
pub fn read_results(path: &Path) -> Result<Results, String> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| format!("cannot read {}: {e}", path.display()))?;
    serde_json::from_str(&text).map_err(|e| {
        format!(
            "{} is not a results.json of `anneal recsys table`: {e}",
            path.display()
        )
    })
}

/// What [`write_all`] can fail with.
#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    #[error("cannot write {}: {source}", path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error(transparent)]
    Plot(#[from] anneal_plot::PlotError),
}

/// Writes `report.md`, `results.json`, `curves.csv` and `curves.png` (the main table's) into
/// `out` (created if missing); returns their paths.
pub fn write_all(
    r: &TableReport,
    ablation: &[AblationEntry],
    out: &Path,
    command: &str,
    machine: &str,
) -> Result<Vec<PathBuf>, ReportError> {
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |source| ReportError::Io { path, source }
    };
    std::fs::create_dir_all(out).map_err(io(out))?;
    let md = out.join("report.md");
    atomic_write(&md, markdown(r, ablation, command, machine).as_bytes()).map_err(io(&md))?;
    let json = out.join("results.json");
    let value = if ablation.is_empty() {
        serde_json::json!({ "command": command, "machine": machine, "report": r })
    } else {
        serde_json::json!({
            "command": command, "machine": machine, "report": r, "ablation": ablation
        })
    };
    let text = serde_json::to_string(&value).expect("a report serialises") + "\n";
    atomic_write(&json, text.as_bytes()).map_err(io(&json))?;
    let csv = out.join("curves.csv");
    atomic_write(&csv, curves_csv(r).as_bytes()).map_err(io(&csv))?;
    let png = out.join("curves.png");
    plot_curves(r, &png)?;
    Ok(vec![md, json, csv, png])
}

#[cfg(test)]
mod tests {
    #[test]
    fn thousands_separators() {
        let f = super::thousands;
        assert_eq!(
            [f(0), f(999), f(1000), f(4715), f(100_000), f(1_000_209)],
            ["0", "999", "1,000", "4,715", "100,000", "1,000,209"]
        );
    }
}

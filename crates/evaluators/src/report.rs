//! The comparison of evaluated runs: the Table 1 style table (mean ± sample std over seeds of
//! each run's selected checkpoint, the behavior data's own return beside them), the statistics
//! over seeds (IQM with stratified bootstrap intervals, probability of improvement, the
//! stopping rule's gap to hindsight), the Figure 3 style curves and the intervals' plot. What
//! `anneal compare` prints and writes.
//!
//! One convention for spread everywhere: the sample std over seeds (n − 1 in the denominator,
//! `anneal_datasets::rollout::mean_sample_std`), stated under every table.

use crate::runs::RunEval;
use crate::table::Table;
use anneal_datasets::rollout::mean_sample_std as mean_std;
use anneal_learners::run::{RunInfo, Selection};
use anneal_learners::TrainConfig;
use anyhow::{bail, Context, Result};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// What to compare and where the outputs go.
pub struct CompareArgs<'a> {
    /// Run directories, each evaluated (`eval.json`).
    pub runs: &'a [PathBuf],
    /// The table as markdown, with the statistics.
    pub markdown: Option<&'a Path>,
    /// A directory for the curves: `DATASET.png`, `DATASET-iqm.png` and (when a method has
    /// several τ stages) `DATASET-tau.png` per dataset.
    pub curves: Option<&'a Path>,
    /// Each baseline family's best hyper-parameter per dataset.
    pub best: bool,
}

/// The family of a method column (what `--best` groups): the label's first word, e.g.
/// "BCQ" of "BCQ Φ=0.2"; none for Ours and BC, which have no grid.
fn family(m: &str) -> Option<&str> {
    if m.starts_with("Ours") || m == "BC" {
        return None;
    }
    m.split_once(' ').map(|(f, _)| f)
}

/// One evaluated run, as the table and the curves need it.
struct Evaluated {
    dataset: String,
    method: String,
    eval: RunEval,
    /// The run's directory (its metrics.csv) and its stopping rule's threshold on y/x.
    dir: PathBuf,
    var_threshold: f64,
}

/// The method's column name (`anneal_learners::registry::column_name`). A continuation run
/// with τ stages whose label does not say so is still Ours (its pick is the stopping rule's):
/// a sweep's `label = "τ0 = 100"` becomes "Ours τ0 = 100", so the table's P(Ours > m), the
/// rule's gap to hindsight and the curves' pick lines find it. A cloning-only run (no τ
/// stage) keeps its label.
fn method(info: &RunInfo, cfg: &TrainConfig) -> String {
    let m = anneal_learners::registry::column_name(cfg, info.algo);
    let has_stages = cfg.total_updates > cfg.bc_updates;
    if info.algo == anneal_learners::Algo::Continuation && has_stages && !m.starts_with("Ours") {
        format!("Ours {m}")
    } else {
        m
    }
}

/// The dataset's name: its file's stem (the env id when the run names no file).
fn dataset_stem(info: &RunInfo) -> String {
    info.dataset
        .as_deref()
        .and_then(|d| {
            Path::new(d)
                .file_stem()
                .map(|s| s.to_string_lossy().into_owned())
        })
        .unwrap_or_else(|| info.env_id.clone())
}

/// Each run's row label: runs are grouped by their data's content (`dataset_sha256` in
/// run.json), not by the file's name. A dataset is named by its file's stem; where runs on
/// different data share a stem, each is named `STEM (sha256 PREFIX)`, so no row mixes seeds
/// of different data.
fn dataset_labels(infos: &[RunInfo]) -> Vec<String> {
    let mut shas: BTreeMap<String, Vec<Option<&str>>> = BTreeMap::new();
    for i in infos {
        let e = shas.entry(dataset_stem(i)).or_default();
        let sha = i.dataset_sha256.as_deref();
        if !e.contains(&sha) {
            e.push(sha);
        }
    }
    infos
        .iter()
        .map(|i| {
            let stem = dataset_stem(i);
            if shas[&stem].len() < 2 {
                return stem;
            }
            match i.dataset_sha256.as_deref() {
                Some(h) => format!("{stem} (sha256 {})", &h[..12.min(h.len())]),
                None => format!("{stem} (no content hash)"),
            }
        })
        .collect()
}

/// The behavior policy's average return (the mean over the dataset's complete episodes), read
/// from the run's dataset file; or why it cannot be.
fn behavior_return(info: &RunInfo) -> Result<f64, String> {
    let p = info
        .dataset
        .as_deref()
        .ok_or("the run names no dataset file")?;
    let path = Path::new(p);
    if !path.is_file() {
        return Err(format!(
            "its dataset {p} is not found from {} (run compare where the runs were trained, \
             or keep the dataset at that path)",
            std::env::current_dir()
                .map(|d| d.display().to_string())
                .unwrap_or_else(|_| "here".into())
        ));
    }
    let d = anneal_datasets::Dataset::load(path).map_err(|e| format!("{p}: {e}"))?;
    if let Some(want) = &info.dataset_sha256 {
        let have = d.content_sha256();
        if &have != want {
            return Err(format!(
                "{p} now holds other data (content sha256 {}, the runs trained on {})",
                &have[..12],
                &want[..12.min(want.len())]
            ));
        }
    }
    let r: Vec<f64> = d
        .episodes
        .iter()
        .filter(|e| e.complete)
        .map(|e| e.ret)
        .collect();
    if r.is_empty() {
        return Err(format!("{p} has no complete episode"));
    }
    Ok(r.iter().sum::<f64>() / r.len() as f64)
}

/// Compares the runs: `say` gets the terminal's table, notes and statistics; the markdown and
/// the curves go where `a` says.
pub fn compare(a: &CompareArgs, say: &mut dyn FnMut(&str)) -> Result<()> {
    // dataset → method → returns over seeds
    let mut cells: BTreeMap<String, BTreeMap<String, Vec<f64>>> = BTreeMap::new();
    let mut behavior: BTreeMap<String, Option<f64>> = BTreeMap::new();
    let mut methods: Vec<String> = Vec::new();
    let mut evaluated: Vec<Evaluated> = Vec::new();
    // dataset → method → the updates at which runs diverged
    let mut diverged: BTreeMap<String, BTreeMap<String, Vec<u64>>> = BTreeMap::new();
    // Why a dataset's Behavior cell is empty, said under the table.
    let mut no_behavior: BTreeMap<String, String> = BTreeMap::new();
    // dataset → method → the machines (their numerics) its seeds trained on.
    let mut machines: BTreeMap<(String, String), Vec<String>> = BTreeMap::new();
    let infos: Vec<RunInfo> = a
        .runs
        .iter()
        .map(|r| {
            anneal_learners::run::verify_finished(r)?;
            RunInfo::load(r)
        })
        .collect::<Result<_, _>>()?;
    let labels = dataset_labels(&infos);
    for ((run, info), ds) in a.runs.iter().zip(infos).zip(labels) {
        let cfg = TrainConfig::load(&run.join("config.toml"))?;
        let ev = RunEval::load(run)?;
        let Some(sel) = ev.selected() else {
            bail!(
                "{}: eval.json has no evaluation of the selected checkpoint u{}; run `anneal eval --run {} --checkpoints all` (or selected)",
                run.display(),
                ev.selected_update,
                run.display()
            );
        };
        let m = method(&info, &cfg);
        let e = machines.entry((ds.clone(), m.clone())).or_default();
        let ran_on: Vec<String> = match info.machines().as_slice() {
            [] => vec!["(not recorded)".to_string()],
            ms => ms.iter().map(|x| x.numerics()).collect(),
        };
        for r in ran_on {
            if !e.contains(&r) {
                e.push(r);
            }
        }
        if let Some(u) = Selection::load(run).ok().and_then(|s| s.diverged_at) {
            diverged
                .entry(ds.clone())
                .or_default()
                .entry(m.clone())
                .or_default()
                .push(u);
        }
        if !methods.contains(&m) {
            methods.push(m.clone());
        }
        cells
            .entry(ds.clone())
            .or_default()
            .entry(m.clone())
            .or_default()
            .push(sel.mean);
        if !behavior.contains_key(&ds) {
            let b = behavior_return(&info);
            if let Err(why) = &b {
                no_behavior.insert(ds.clone(), why.clone());
            }
            behavior.insert(ds.clone(), b.ok());
        }
        evaluated.push(Evaluated {
            dataset: ds,
            method: m,
            eval: ev,
            dir: run.clone(),
            var_threshold: cfg.var_threshold,
        });
    }
    // --best: each family's best member per dataset becomes the family's cell.
    let mut chosen_label: BTreeMap<(String, String), String> = BTreeMap::new();
    if a.best {
        let mut best_cells: BTreeMap<String, BTreeMap<String, Vec<f64>>> = BTreeMap::new();
        let mut best_div: BTreeMap<String, BTreeMap<String, Vec<u64>>> = BTreeMap::new();
        let mut keep: Vec<(String, String)> = Vec::new();
        for (ds, row) in &cells {
            let mut fam_best: BTreeMap<String, (&String, f64)> = BTreeMap::new();
            for (m, v) in row {
                let col = family(m).unwrap_or(m).to_string();
                let mu = mean_std(v).0;
                let e = fam_best.entry(col).or_insert((m, mu));
                if mu > e.1 {
                    *e = (m, mu);
                }
            }
            for (col, (m, _)) in fam_best {
                best_cells
                    .entry(ds.clone())
                    .or_default()
                    .insert(col.clone(), row[m].clone());
                if let Some(d) = diverged.get(ds).and_then(|r| r.get(m)) {
                    best_div
                        .entry(ds.clone())
                        .or_default()
                        .insert(col.clone(), d.clone());
                }
                if family(m).is_some() {
                    let n = row.keys().filter(|o| family(o) == family(m)).count();
                    let value = m.split_once(' ').map_or("", |(_, v)| v);
                    chosen_label.insert((ds.clone(), col.clone()), format!("{value}, best of {n}"));
                }
                keep.push((ds.clone(), m.clone()));
            }
        }
        evaluated.retain(|e| keep.contains(&(e.dataset.clone(), e.method.clone())));
        for e in evaluated.iter_mut() {
            e.method = family(&e.method).unwrap_or(&e.method).to_string();
        }
        let mut fams: Vec<String> = Vec::new();
        for m in &methods {
            let f = family(m).unwrap_or(m).to_string();
            if !fams.contains(&f) {
                fams.push(f);
            }
        }
        methods = fams;
        cells = best_cells;
        diverged = best_div;
    }
    // Ours, its own baselines, then Table 1's order: BCQ, BEAR, ABM, CRR, CQL, BRAC.
    let order = |m: &String| {
        let f = family(m).unwrap_or(m);
        match f {
            s if s.starts_with("Ours") => 0,
            "Constant" => 1,
            "BC" => 2,
            "BCQ" => 3,
            "BEAR" => 4,
            "ABM" => 5,
            "CRR" => 6,
            s if s.starts_with("CQL") => 7,
            "BRAC" => 8,
            _ => 9,
        }
    };
    methods.sort_by_key(|m| (order(m), m.clone()));
    let mut header = vec!["dataset".to_string(), "Behavior".to_string()];
    header.extend(methods.iter().cloned());
    let mut term = Table::new(&header.iter().map(|s| s.as_str()).collect::<Vec<_>>());
    let mut md = format!(
        "| {} |\n|{}|\n",
        header.join(" | "),
        vec!["---"; header.len()].join("|")
    );
    for (ds, row) in &cells {
        let best = methods
            .iter()
            .filter_map(|m| row.get(m).map(|v| mean_std(v).0))
            .fold(f64::NEG_INFINITY, f64::max);
        let b = behavior
            .get(ds)
            .copied()
            .flatten()
            .map(|x| format!("{x:.1}"))
            .unwrap_or_else(|| "-".into());
        let mut t = vec![ds.clone(), b.clone()];
        let mut m_cells = vec![ds.clone(), b];
        for m in &methods {
            match row.get(m) {
                Some(v) => {
                    let (mu, sd) = mean_std(v);
                    let dv = diverged.get(ds).and_then(|r| r.get(m));
                    let mark = if dv.is_some() { " †" } else { "" };
                    let chosen = chosen_label
                        .get(&(ds.clone(), m.clone()))
                        .map(|c| format!(" [{c}]"))
                        .unwrap_or_default();
                    let s = format!("{mu:.1} ± {sd:.1} (n={}){chosen}{mark}", v.len());
                    if mu == best {
                        t.push(format!("*{s}"));
                        m_cells.push(format!("**{s}**"));
                    } else {
                        t.push(s.clone());
                        m_cells.push(s);
                    }
                }
                None => {
                    t.push("-".into());
                    m_cells.push("-".into());
                }
            }
        }
        term.row(t);
        md.push_str(&format!("| {} |\n", m_cells.join(" | ")));
    }
    say(&term.render());
    say("return of the selected checkpoint, mean ± sample std over seeds (n = seeds); * best per row; Behavior = mean return of the dataset's complete episodes");
    let mut notes = String::new();
    for (ds, why) in &no_behavior {
        notes.push_str(&format!("Behavior of {ds}: -, because {why}.\n"));
    }
    for ((ds, m), ms) in &machines {
        if ms.len() > 1 {
            notes.push_str(&format!(
                "{ds}, {m}: its seeds were trained on {} machines of different numerics ({}); \
                 results agree across CPUs in distribution, not always to the digit.\n",
                ms.len(),
                ms.join(" | ")
            ));
        }
    }
    for (ds, row) in &diverged {
        for (m, ups) in row {
            let n = cells.get(ds).and_then(|r| r.get(m)).map_or(0, |v| v.len());
            notes.push_str(&format!(
                "† {ds}, {m}: training diverged in {} of {n} seed(s) (at update {}); those seeds count with their answer (the stopping rule's pick if it had fired before, else the last good checkpoint).\n",
                ups.len(),
                ups.iter().map(|u| u.to_string()).collect::<Vec<_>>().join(", ")
            ));
        }
    }
    if !notes.is_empty() {
        say(notes.trim_end());
    }
    let iqms = iqm_cells(&cells);
    let (stats_term, stats_md) = statistics(&cells, &iqms, &methods, &evaluated);
    if !stats_term.is_empty() {
        say(stats_term.trim_end());
    }
    if let Some(p) = a.markdown {
        md.push_str("\nReturn of the checkpoint each run's rule selected, mean ± sample std over seeds (n = seeds); bold: best per row. Behavior: mean return of the dataset's complete episodes.\n");
        if !notes.is_empty() {
            md.push('\n');
            md.push_str(&notes.replace('\n', "\n\n"));
        }
        md.push_str(&stats_md);
        anneal_datasets::atomic_write(p, md.as_bytes())
            .with_context(|| format!("writing {}", p.display()))?;
        say(&format!("wrote {}", p.display()));
    }
    if let Some(dir) = a.curves {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        for ds in cells.keys() {
            let png = dir.join(format!("{ds}.png"));
            let runs: Vec<&Evaluated> = evaluated.iter().filter(|e| &e.dataset == ds).collect();
            curves(
                ds,
                &runs,
                &methods,
                behavior.get(ds).copied().flatten(),
                &png,
            )?;
            say(&format!("wrote {}", png.display()));
            let png = dir.join(format!("{ds}-iqm.png"));
            intervals(ds, &iqms[ds], &methods, &png)?;
            say(&format!("wrote {}", png.display()));
            let png = dir.join(format!("{ds}-tau.png"));
            if tau_diagnostics(ds, &runs, &methods, &png)? {
                say(&format!("wrote {}", png.display()));
            }
        }
    }
    Ok(())
}

/// Per τ stage of one run's metrics.csv (its regularised rows, grouped by τ): the stage's
/// mean KL(π‖β), mean Q and y/x (the stopping rule's variance ratio), in training order.
fn stage_diagnostics(dir: &Path) -> Result<Vec<(f64, [f64; 3])>> {
    let p = dir.join("metrics.csv");
    let text = std::fs::read_to_string(&p).with_context(|| format!("reading {}", p.display()))?;
    let mut lines = text.lines();
    let head: Vec<&str> = lines.next().unwrap_or("").split(',').collect();
    let col = |name: &str| {
        head.iter()
            .position(|h| *h == name)
            .with_context(|| format!("{}: no column {name}", p.display()))
    };
    let (phase, tau) = (col("phase")?, col("tau")?);
    let cols = [col("kl")?, col("q_mean")?, col("var_ratio")?];
    let mut out: Vec<(f64, [f64; 3], usize)> = Vec::new();
    for l in lines {
        let f: Vec<&str> = l.split(',').collect();
        if f.get(phase) != Some(&"regularised") {
            continue;
        }
        let num = |i: usize| f.get(i).and_then(|x| x.parse::<f64>().ok());
        let (Some(t), Some(v)) = (
            num(tau),
            cols.map(num).into_iter().collect::<Option<Vec<_>>>(),
        ) else {
            continue;
        };
        match out.last_mut() {
            Some((lt, sum, n)) if *lt == t => {
                for k in 0..3 {
                    sum[k] += v[k];
                }
                *n += 1;
            }
            _ => out.push((t, [v[0], v[1], v[2]], 1)),
        }
    }
    Ok(out
        .into_iter()
        .map(|(t, sum, n)| (t, sum.map(|x| x / n as f64)))
        .collect())
}

/// KL(π‖β), mean Q and y/x against τ for each method whose runs have several τ stages (the
/// continuation method's), one panel each: the stage means, mean ± std over seeds at the τ
/// every seed reached, and the stopping rule's threshold on y/x. False when no run has
/// several stages (nothing drawn).
fn tau_diagnostics(ds: &str, runs: &[&Evaluated], methods: &[String], png: &Path) -> Result<bool> {
    use anneal_plot::{Figure, Legend, LineChart, Series, PALETTE};
    let names = [
        "KL(π‖β), stage mean",
        "mean Q, stage mean",
        "y/x (var of Q / mean var), stage mean",
    ];
    let mut panels: Vec<LineChart> = names
        .iter()
        .map(|n| {
            LineChart::new(format!("{ds}: {n}"))
                .x_label("τ (log; training runs from right to left)")
                .x_log(true)
                .legend(Legend::Outside)
        })
        .collect();
    // KL and y/x on log axes (both positive; both blow up when a run diverges); mean Q too when
    // every value drawn is positive.
    let mut q_min = f64::INFINITY;
    // Set by the first method drawn: None means nothing was.
    let mut threshold: Option<f64> = None;
    let (mut t_lo, mut t_hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for (i, m) in methods.iter().enumerate() {
        let rs: Vec<&Evaluated> = runs.iter().copied().filter(|r| &r.method == m).collect();
        let stages: Vec<Vec<(f64, [f64; 3])>> = rs
            .iter()
            .map(|r| stage_diagnostics(&r.dir))
            .collect::<Result<_>>()?;
        if stages.is_empty() || stages.iter().any(|s| s.len() < 2) {
            continue;
        }
        threshold = threshold.or(Some(rs[0].var_threshold));
        let c = PALETTE[i % PALETTE.len()];
        // The τ values every seed reached (their schedules are the same; their lengths differ).
        let taus: Vec<f64> = stages[0]
            .iter()
            .map(|s| s.0)
            .filter(|t| stages.iter().all(|st| st.iter().any(|s| s.0 == *t)))
            .collect();
        for (k, panel) in panels.iter_mut().enumerate() {
            let (mut mean, mut dn, mut up) = (Vec::new(), Vec::new(), Vec::new());
            for &t in &taus {
                let v: Vec<f64> = stages
                    .iter()
                    .map(|st| {
                        st.iter()
                            .find(|s| s.0 == t)
                            .expect("kept taus are in every run")
                            .1[k]
                    })
                    .collect();
                let (mu, sd) = mean_std(&v);
                if k == 1 {
                    q_min = q_min.min(mu - sd);
                }
                mean.push((t, mu));
                let floor = if k == 1 { f64::NEG_INFINITY } else { mu * 1e-3 };
                dn.push((t, (mu - sd).max(floor)));
                up.push((t, mu + sd));
                t_lo = t_lo.min(t);
                t_hi = t_hi.max(t);
            }
            if rs.len() > 1 {
                panel.push(Series::band("", &dn, &up).colour(c));
            }
            panel.push(Series::line(format!("{m} (n={})", rs.len()), mean).colour(c));
        }
    }
    let Some(th) = threshold else {
        return Ok(false);
    };
    panels[2].push(
        Series::dashed(
            format!("stopping rule's threshold {th}"),
            vec![(t_lo, th), (t_hi, th)],
        )
        .colour((128, 128, 128))
        .width(1),
    );
    let mut fig = Figure::new(3, 1);
    for (k, p) in panels.into_iter().enumerate() {
        fig.push(p.y_log(k != 1 || q_min > 0.0));
    }
    fig.save_png(png, (1350, 1500))?;
    Ok(true)
}

/// Mean and std over seeds of each method's return at each update evaluated in every seed.
fn method_curve(runs: &[&Evaluated]) -> Vec<(f64, f64, f64)> {
    let mut updates: Vec<u64> = runs[0].eval.checkpoints.iter().map(|c| c.update).collect();
    updates.retain(|u| {
        runs.iter()
            .all(|r| r.eval.checkpoints.iter().any(|c| c.update == *u))
    });
    updates
        .iter()
        .map(|u| {
            let v: Vec<f64> = runs
                .iter()
                .map(|r| {
                    r.eval
                        .checkpoints
                        .iter()
                        .find(|c| c.update == *u)
                        .map(|c| c.mean)
                        .expect("retained updates are in every run")
                })
                .collect();
            let (m, s) = mean_std(&v);
            (*u as f64, m, s)
        })
        .collect()
}

/// Figure 3 of the paper for one dataset.
fn curves(
    ds: &str,
    runs: &[&Evaluated],
    methods: &[String],
    behavior: Option<f64>,
    png: &Path,
) -> Result<()> {
    use anneal_plot::{Figure, Legend, LineChart, Series, PALETTE};
    let mut bands = Vec::new();
    let mut lines = Vec::new();
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    let (mut x0, mut x1) = (f64::INFINITY, f64::NEG_INFINITY);
    for (i, m) in methods.iter().enumerate() {
        let rs: Vec<&Evaluated> = runs.iter().copied().filter(|r| &r.method == m).collect();
        if rs.is_empty() {
            continue;
        }
        let c = PALETTE[i % PALETTE.len()];
        let curve = method_curve(&rs);
        let mean: Vec<(f64, f64)> = curve.iter().map(|&(u, m, _)| (u, m)).collect();
        let dn: Vec<(f64, f64)> = curve.iter().map(|&(u, m, s)| (u, m - s)).collect();
        let up: Vec<(f64, f64)> = curve.iter().map(|&(u, m, s)| (u, m + s)).collect();
        for &(u, m, s) in &curve {
            lo = lo.min(m - s);
            hi = hi.max(m + s);
            x0 = x0.min(u);
            x1 = x1.max(u);
        }
        if rs.len() > 1 {
            bands.push(Series::band("", &dn, &up).colour(c));
        }
        // Past the palette's ten colours the lines are dashed; Ours is drawn thicker.
        let name = format!("{m} (n={})", rs.len());
        let line = if i >= PALETTE.len() {
            Series::dashed(name, mean)
        } else {
            Series::line(name, mean)
        }
        .colour(c);
        lines.push(if m.starts_with("Ours") {
            line.width(3)
        } else {
            line
        });
    }
    if !lo.is_finite() {
        bail!("{ds}: no evaluated checkpoints to draw");
    }
    if let Some(b) = behavior {
        lo = lo.min(b);
        hi = hi.max(b);
    }
    let mut ch = LineChart::new(format!("{ds}: return of π at each checkpoint"))
        .x_label("update")
        .y_label(format!(
            "return (mean over {} episodes; mean ± std over seeds)",
            runs[0].eval.episodes
        ))
        .legend(Legend::Outside);
    for b in bands {
        ch.push(b);
    }
    // The stopping rule's checkpoint of each continuation run: a gray vertical line.
    let mut first = true;
    for r in runs.iter().filter(|r| r.method.starts_with("Ours")) {
        let u = r.eval.selected_update as f64;
        let name = if first {
            "stopping rule's checkpoint"
        } else {
            ""
        };
        first = false;
        ch.push(
            Series::dashed(name, vec![(u, lo), (u, hi)])
                .colour((128, 128, 128))
                .width(1),
        );
    }
    for l in lines {
        ch.push(l);
    }
    if let Some(b) = behavior {
        ch.push(
            Series::dashed("Behavior (dataset mean)", vec![(x0, b), (x1, b)])
                .colour((0, 0, 0))
                .width(1),
        );
    }
    Figure::new(1, 1).panel(ch).save_png(png, (1350, 650))?;
    Ok(())
}

/// The statistics of Agarwal et al. 2021 per dataset (`crate::stats`): each
/// method's IQM over seeds with its 95 % stratified bootstrap interval, the probability that
/// Ours improves on each other method, and how far the stopping rule's pick is from the best
/// checkpoint of its run in hindsight. Terminal text and markdown.
fn statistics(
    cells: &BTreeMap<String, BTreeMap<String, Vec<f64>>>,
    iqms: &BTreeMap<String, IqmRow>,
    methods: &[String],
    evaluated: &[Evaluated],
) -> (String, String) {
    use crate::stats::Bootstrap;
    let boot = Bootstrap::default();
    let fmt = |i: crate::stats::Interval| format!("{:.1} [{:.1}, {:.1}]", i.point, i.lo, i.hi);
    let mut header = vec!["dataset".to_string()];
    header.extend(methods.iter().cloned());
    let mut t = Table::new(&header.iter().map(|s| s.as_str()).collect::<Vec<_>>());
    let mut md = format!(
        "\nIQM over seeds [95 % stratified bootstrap interval, {} resamples] (Agarwal et al. 2021):\n\n| {} |\n|{}|\n",
        boot.reps,
        header.join(" | "),
        vec!["---"; header.len()].join("|")
    );
    let mut poi = String::new();
    let mut gaps = String::new();
    for (ds, row) in cells {
        let mut r = vec![ds.clone()];
        for m in methods {
            r.push(
                iqms[ds]
                    .get(m)
                    .map(|(i, _)| fmt(*i))
                    .unwrap_or_else(|| "-".into()),
            );
        }
        md.push_str(&format!("| {} |\n", r.join(" | ")));
        t.row(r);
        if let Some((ours, xs)) = row.iter().find(|(m, _)| m.starts_with("Ours")) {
            for (m, ys) in row.iter().filter(|(m, _)| *m != ours) {
                let p = boot.prob_improvement(xs, ys);
                poi.push_str(&format!(
                    "{ds}: P(Ours > {m}) = {:.2} [{:.2}, {:.2}]\n",
                    p.point, p.lo, p.hi
                ));
            }
        }
        // The stopping rule against hindsight: (best − selected) / |best| per Ours run.
        let per_run: Vec<f64> = evaluated
            .iter()
            .filter(|e| &e.dataset == ds && e.method.starts_with("Ours"))
            .filter_map(|e| {
                let sel = e.eval.selected()?.mean;
                let best = e
                    .eval
                    .checkpoints
                    .iter()
                    .map(|c| c.mean)
                    .fold(f64::NEG_INFINITY, f64::max);
                Some((best - sel) / best.abs().max(f64::MIN_POSITIVE))
            })
            .collect();
        if !per_run.is_empty() {
            let pct: Vec<String> = per_run
                .iter()
                .map(|g| format!("{:.1} %", 100.0 * g))
                .collect();
            let worst = 100.0 * per_run.iter().cloned().fold(0.0, f64::max);
            gaps.push_str(&format!(
                "{ds}: Ours' stopping rule picked within {worst:.1} % of each run's best evaluated checkpoint (per seed: {})\n",
                pct.join(", ")
            ));
        }
    }
    let term = format!(
        "\nIQM over seeds [95 % stratified bootstrap interval]\n{}\n{poi}{gaps}",
        t.render()
    );
    if !poi.is_empty() {
        md.push_str("\nProbability of improvement (P(X > Y) + ½ P(X = Y) over pairs of seeds), with its 95 % bootstrap interval:\n\n");
        md.push_str(&poi.replace('\n', "\n\n"));
    }
    if !gaps.is_empty() {
        md.push('\n');
        md.push_str(&gaps.replace('\n', "\n\n"));
    }
    (term, md)
}

/// One dataset's methods: the IQM over seeds with its 95 % interval, and the seeds.
type IqmRow = BTreeMap<String, (crate::stats::Interval, usize)>;

/// Every cell's IQM and interval, bootstrapped once for the tables and the plots.
fn iqm_cells(cells: &BTreeMap<String, BTreeMap<String, Vec<f64>>>) -> BTreeMap<String, IqmRow> {
    let boot = crate::stats::Bootstrap::default();
    cells
        .iter()
        .map(|(ds, row)| {
            let r = row
                .iter()
                .map(|(m, v)| (m.clone(), (boot.iqm(v), v.len())))
                .collect();
            (ds.clone(), r)
        })
        .collect()
}

/// Each method's IQM with its 95 % interval on one dataset, as horizontal bars (PNG).
fn intervals(ds: &str, row: &IqmRow, methods: &[String], png: &Path) -> Result<()> {
    use anneal_plot::{Figure, Legend, LineChart, Series, PALETTE};
    let present: Vec<&String> = methods.iter().filter(|m| row.contains_key(*m)).collect();
    let n = present.len() as f64;
    let mut ch = LineChart::new(format!(
        "{ds}: IQM of the selected checkpoints' returns, 95 % interval"
    ))
    .x_label("return (IQM over seeds)")
    .y_label("method (top: first in the table)")
    .y_range(-0.5, n - 0.5)
    .legend(Legend::Outside);
    for (k, m) in present.iter().enumerate() {
        let (i, seeds) = row[*m];
        let y = n - 1.0 - k as f64;
        let c = PALETTE[methods.iter().position(|x| x == *m).unwrap_or(k) % PALETTE.len()];
        ch.push(
            Series::line(format!("{m} (n={seeds})"), vec![(i.lo, y), (i.hi, y)])
                .colour(c)
                .width(6),
        );
        ch.push(Series::points("", vec![(i.point, y)]).colour((0, 0, 0)));
    }
    Figure::new(1, 1)
        .panel(ch)
        .save_png(png, (1100, 120 + 60 * present.len() as u32))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stage_diagnostics_average_each_tau_stage_of_the_regularised_rows() {
        let dir = std::env::temp_dir().join(format!("anneal-stage-diag-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(
            dir.join("metrics.csv"),
            "update,phase,tau,kl,q_mean,var_ratio,updates_per_s\n\
             100,behavior_cloning,,9,9,9,1\n\
             200,regularised,100,1,10,1.0,1\n\
             300,regularised,100,3,20,2.0,1\n\
             400,regularised,50,5,30,4.0,1\n\
             500,regularised,25,nan,40,8.0,1\n",
        )
        .unwrap();
        let st = stage_diagnostics(&dir).unwrap();
        std::fs::remove_dir_all(&dir).ok();
        // Cloning rows are left out; a row that does not parse (NaN parses as f64) still counts.
        assert_eq!(st.len(), 3, "{st:?}");
        assert_eq!(st[0], (100.0, [2.0, 15.0, 1.5]));
        assert_eq!(st[1], (50.0, [5.0, 30.0, 4.0]));
        assert_eq!(st[2].0, 25.0);
        assert!(st[2].1[0].is_nan() && st[2].1[2] == 8.0);
        let missing = std::env::temp_dir().join("anneal-stage-diag-none");
        assert!(stage_diagnostics(&missing).is_err());
    }
}

//! A sweep expanded into stages: collect each dataset, train (or fork) each run, evaluate
//! each run's checkpoints, write each table. A stage names the stages it depends on, its CPU
//! need and, for training, the updates it will run; its inputs and outputs are paths under
//! the sweep's `out`, so any executor on any node that sees that folder can run it.
//!
//! Layout under `out`: `data/ENV-aALPHA.anneal`, `configs/METHOD-ENV.toml`,
//! `runs/ENV-aALPHA/METHOD-sSEED/`, `logs/STAGE.log`, `timings.csv`, `TABLE.md` and
//! `curves[-TABLE]/` (the layout `scripts/reproduce-mujoco` has always written).

use crate::spec::{Method, Order, Sweep, MAIN_TABLE};
use anneal_learners::TrainConfig;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// The plan of a sweep: its stages in an order that respects every dependency.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Plan {
    pub name: String,
    pub out: PathBuf,
    /// The sweep's `results` folder, if it has one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub results: Option<PathBuf>,
    /// Evaluation episodes per checkpoint (a run in `results` is restored only if it was
    /// evaluated on as many).
    pub episodes: usize,
    /// For each forked-from run (relative to `out/runs`), the runs that fork from it (this
    /// sweep's and its method's `keep_for`): its end of cloning stays in `results` until
    /// each of them has its evaluation there.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub forked_by: BTreeMap<String, Vec<String>>,
    pub stages: Vec<Stage>,
    /// The generated config files (path → text), written before any stage runs.
    pub configs: BTreeMap<PathBuf, String>,
}

/// One unit of work, run as one `anneal` process.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Stage {
    /// `collect/ENV-aALPHA`, `train/ENV-aALPHA/RUN`, `fork/…`, `eval/…`, `table/NAME`.
    pub id: String,
    /// Stages whose outputs this one reads.
    pub deps: Vec<String>,
    /// CPUs it keeps busy (what a Ray task asks for).
    pub cpus: u32,
    /// The updates it trains, at most (0 for stages that do not train).
    pub updates: u64,
    pub action: Action,
}

/// What a stage does.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum Action {
    /// `anneal collect`: one dataset from the behavior mixture.
    Collect {
        env: String,
        alpha: f64,
        samples: u64,
        seed: u64,
        workers: usize,
        envs_per_worker: usize,
        dataset: PathBuf,
    },
    /// `anneal train`: one run from scratch (resumed if it was killed).
    Train {
        config: PathBuf,
        dataset: PathBuf,
        run: PathBuf,
        algo: String,
        seed: u64,
    },
    /// `anneal train --from`: one run from another run's end of behavior cloning (the J that
    /// run's gate chose, read from its `selection.json` when the stage runs).
    Fork {
        config: PathBuf,
        dataset: PathBuf,
        run: PathBuf,
        algo: String,
        seed: u64,
        source: PathBuf,
    },
    /// `anneal eval --run`: every (or the selected) checkpoint of a run.
    Eval {
        run: PathBuf,
        episodes: usize,
        checkpoints: String,
        workers: usize,
        envs_per_worker: usize,
    },
    /// `anneal compare`: a table and its curves over runs.
    Table {
        runs: Vec<PathBuf>,
        markdown: PathBuf,
        curves: PathBuf,
        /// Each family's best hyper-parameter per dataset (`anneal compare --best`).
        #[serde(default)]
        best: bool,
    },
    /// `anneal atari dqn`: the online DQN behavior agent of a game (section 4.2).
    AtariDqn {
        env: String,
        config: PathBuf,
        steps: Option<u64>,
        env_kwargs: Option<String>,
        dir: PathBuf,
    },
    /// `anneal atari collect`: the game's dataset from its DQN (C.3).
    AtariCollect {
        dqn: PathBuf,
        samples: u64,
        workers: usize,
        envs_per_worker: usize,
        env_kwargs: Option<String>,
        dataset: PathBuf,
    },
    /// `anneal atari train`: one discrete learner's run.
    AtariTrain {
        config: PathBuf,
        dataset: PathBuf,
        run: PathBuf,
        seed: u64,
    },
    /// `anneal atari eval`: every checkpoint of a run (ε = 0.001).
    AtariEval {
        run: PathBuf,
        episodes: usize,
        workers: usize,
        envs_per_worker: usize,
        env_kwargs: Option<String>,
    },
    /// `anneal atari table`: Table 2 over the sweep's games.
    AtariTable { root: PathBuf, best: bool },
}

impl Action {
    pub fn kind(&self) -> &'static str {
        match self {
            Action::AtariDqn { .. } => "dqn",
            Action::AtariCollect { .. } => "collect",
            Action::AtariTrain { .. } => "train",
            Action::AtariEval { .. } => "eval",
            Action::AtariTable { .. } => "table",
            Action::Collect { .. } => "collect",
            Action::Train { .. } => "train",
            Action::Fork { .. } => "fork",
            Action::Eval { .. } => "eval",
            Action::Table { .. } => "table",
        }
    }
}

/// `ENV-aALPHA`, the dataset's name (α as written, 0.6 → a0.6).
pub fn dataset_name(env: &str, alpha: f64) -> String {
    format!("{env}-a{alpha}")
}

/// The updates a run of `cfg` trains, at most: the gate's cap on J when the gate is on (the
/// continuation family's; BC and the baselines have no gate).
fn max_updates(cfg: &TrainConfig) -> u64 {
    if cfg.bc_gate_tol > 0.0 && cfg.algo.uses_tau() {
        cfg.bc_gate_max + (cfg.total_updates - cfg.bc_updates)
    } else {
        cfg.total_updates
    }
}

impl Plan {
    /// Expands a checked sweep. Reads the base configs (to write each method's) and refuses a
    /// method whose config is invalid, naming it.
    pub fn expand(s: &Sweep) -> Result<Plan, String> {
        let d = match (&s.data, &s.atari) {
            (Some(d), _) => d,
            (None, Some(a)) => return Plan::expand_atari(s, a),
            (None, None) => {
                return Err("missing [data] (MuJoCo datasets) or [atari] (games)".into())
            }
        };
        let out = s.out.clone();
        let mut stages = Vec::new();
        let mut configs = BTreeMap::new();
        let mut tables: BTreeMap<String, (Vec<PathBuf>, Vec<String>)> = BTreeMap::new();
        // The configs, one per method and env (per env only when the base differs by env).
        let mut method_cfg: BTreeMap<(String, String), (PathBuf, TrainConfig)> = BTreeMap::new();
        for env in &d.envs {
            for m in &s.methods {
                let (text, cfg) = s.method_config(env, m)?;
                let stem = if s.train.env_config.is_empty() {
                    m.name.clone()
                } else {
                    format!("{}-{env}", m.name)
                };
                let path = out.join("configs").join(format!("{stem}.toml"));
                configs.insert(path.clone(), text);
                method_cfg.insert((env.clone(), m.name.clone()), (path, cfg));
            }
        }
        // A fork's config may differ from its source's only where a fork may (what matters
        // after cloning): refused here, before anything runs, not at the fork.
        for env in &d.envs {
            for m in &s.methods {
                let Some(src) = &m.fork else { continue };
                let (_, fc) = &method_cfg[&(env.clone(), m.name.clone())];
                let (_, sc) = &method_cfg[&(env.clone(), src.clone())];
                let bad: Vec<String> = sc
                    .differing_keys(fc)
                    .into_iter()
                    .filter(|k| {
                        !anneal_learners::run::FORK_KEYS
                            .contains(&k.split(' ').next().unwrap_or(""))
                    })
                    .collect();
                if !bad.is_empty() {
                    return Err(format!(
                        "method {} forks from {src} but its config differs in what shaped the \
                         cloning ({}); a fork may change only {}",
                        m.name,
                        bad.join(", "),
                        anneal_learners::run::FORK_KEYS.join(", ")
                    ));
                }
            }
        }
        let cpus = |workers: usize, epw: usize| (workers * epw).clamp(1, 2) as u32;
        let mut forked_by: BTreeMap<String, Vec<String>> = BTreeMap::new();
        for env in &d.envs {
            for &alpha in &d.alphas {
                let ds_name = dataset_name(env, alpha);
                let dataset = out.join("data").join(format!("{ds_name}.anneal"));
                let collect_id = format!("collect/{ds_name}");
                stages.push(Stage {
                    id: collect_id.clone(),
                    deps: vec![],
                    cpus: cpus(d.workers, d.envs_per_worker),
                    updates: 0,
                    action: Action::Collect {
                        env: env.clone(),
                        alpha,
                        samples: d.samples,
                        seed: d.seed,
                        workers: d.workers,
                        envs_per_worker: d.envs_per_worker,
                        dataset: dataset.clone(),
                    },
                });
                // Seed-major, as the script ran them: every method of seed 0 first; or
                // method-major (`[train] order = "method"`).
                let pairs: Vec<(u64, &Method)> = match s.train.order {
                    Order::Seed => (0..s.train.seeds)
                        .flat_map(|seed| s.methods.iter().map(move |m| (seed, m)))
                        .collect(),
                    Order::Method => s
                        .methods
                        .iter()
                        .flat_map(|m| (0..s.train.seeds).map(move |seed| (seed, m)))
                        .collect(),
                };
                {
                    for (seed, m) in pairs {
                        let (config, cfg) = &method_cfg[&(env.clone(), m.name.clone())];
                        let rel = format!("{ds_name}/{}-s{seed}", m.name);
                        let run = out.join("runs").join(&rel);
                        let (train_id, action, deps, updates) = match &m.fork {
                            None => (
                                format!("train/{rel}"),
                                Action::Train {
                                    config: config.clone(),
                                    dataset: dataset.clone(),
                                    run: run.clone(),
                                    algo: m.algo.clone(),
                                    seed,
                                },
                                vec![collect_id.clone()],
                                max_updates(cfg),
                            ),
                            Some(src) => {
                                let src_rel = format!("{ds_name}/{src}-s{seed}");
                                forked_by
                                    .entry(src_rel.clone())
                                    .or_default()
                                    .push(rel.clone());
                                (
                                    format!("fork/{rel}"),
                                    Action::Fork {
                                        config: config.clone(),
                                        dataset: dataset.clone(),
                                        run: run.clone(),
                                        algo: m.algo.clone(),
                                        seed,
                                        source: out.join("runs").join(&src_rel),
                                    },
                                    vec![collect_id.clone(), format!("train/{src_rel}")],
                                    cfg.total_updates - cfg.bc_updates,
                                )
                            }
                        };
                        for k in &m.keep_for {
                            let r = format!("{ds_name}/{k}-s{seed}");
                            let e = forked_by.entry(rel.clone()).or_default();
                            if !e.contains(&r) {
                                e.push(r);
                            }
                        }
                        stages.push(Stage {
                            id: train_id.clone(),
                            deps,
                            cpus: 2,
                            updates,
                            action,
                        });
                        let eval_id = format!("eval/{rel}");
                        stages.push(Stage {
                            id: eval_id.clone(),
                            deps: vec![train_id],
                            cpus: cpus(s.eval.workers, s.eval.envs_per_worker),
                            updates: 0,
                            action: Action::Eval {
                                run: run.clone(),
                                episodes: s.eval.episodes,
                                checkpoints: s.eval.checkpoints.clone(),
                                workers: s.eval.workers,
                                envs_per_worker: s.eval.envs_per_worker,
                            },
                        });
                        for t in &m.tables {
                            let e = tables.entry(t.clone()).or_default();
                            e.0.push(run.clone());
                            e.1.push(eval_id.clone());
                        }
                    }
                }
            }
        }
        // The main table first, then the others by name.
        let mut names: Vec<String> = tables.keys().cloned().collect();
        names.sort_by_key(|n| (n != MAIN_TABLE, n.clone()));
        for name in names {
            let (runs, deps) = tables.remove(&name).unwrap_or_default();
            let (markdown, curves) = if name == MAIN_TABLE {
                (out.join("table.md"), out.join("curves"))
            } else {
                (
                    out.join(format!("{name}.md")),
                    out.join(format!("curves-{name}")),
                )
            };
            stages.push(Stage {
                id: format!("table/{name}"),
                deps,
                cpus: 1,
                updates: 0,
                action: Action::Table {
                    runs,
                    markdown,
                    curves,
                    best: s.table.best,
                },
            });
        }
        for v in forked_by.values_mut() {
            v.sort();
            v.dedup();
        }
        Ok(Plan {
            name: s.name.clone(),
            out,
            results: s.results.clone(),
            episodes: s.eval.episodes,
            forked_by,
            stages,
            configs,
        })
    }

    /// The plan of an Atari sweep, in the layout `anneal atari table` reads:
    /// `out/GAME/{dqn, data.frames, runs/METHOD-sSEED}`, the table in `out/table.md`.
    fn expand_atari(s: &Sweep, a: &crate::spec::Atari) -> Result<Plan, String> {
        let out = s.out.clone();
        let mut stages = Vec::new();
        let mut configs = BTreeMap::new();
        let mut method_cfg = BTreeMap::new();
        for m in &s.methods {
            let (text, updates) = s.atari_method_config(m)?;
            let path = out.join("configs").join(format!("{}.toml", m.name));
            configs.insert(path.clone(), text);
            method_cfg.insert(m.name.clone(), (path, updates));
        }
        let kw = a.env_kwargs();
        let mut evals = Vec::new();
        for game in &a.games {
            let name = crate::spec::game_name(game);
            let gdir = out.join(&name);
            let (dqn_id, collect_id) = (format!("dqn/{name}"), format!("collect/{name}"));
            stages.push(Stage {
                id: dqn_id.clone(),
                deps: vec![],
                cpus: 2,
                updates: 0,
                action: Action::AtariDqn {
                    env: game.clone(),
                    config: a.dqn_config.clone(),
                    steps: a.dqn_steps,
                    env_kwargs: kw.clone(),
                    dir: gdir.join("dqn"),
                },
            });
            let dataset = gdir.join("data.frames");
            stages.push(Stage {
                id: collect_id.clone(),
                deps: vec![dqn_id],
                cpus: 2,
                updates: 0,
                action: Action::AtariCollect {
                    dqn: gdir.join("dqn"),
                    samples: a.samples,
                    workers: a.workers,
                    envs_per_worker: a.envs_per_worker,
                    env_kwargs: kw.clone(),
                    dataset: dataset.clone(),
                },
            });
            for m in &s.methods {
                let (config, updates) = &method_cfg[&m.name];
                for seed in 0..s.train.seeds {
                    let rel = format!("{name}/{}-s{seed}", m.name);
                    let run = gdir.join("runs").join(format!("{}-s{seed}", m.name));
                    stages.push(Stage {
                        id: format!("train/{rel}"),
                        deps: vec![collect_id.clone()],
                        cpus: 2,
                        updates: *updates,
                        action: Action::AtariTrain {
                            config: config.clone(),
                            dataset: dataset.clone(),
                            run: run.clone(),
                            seed,
                        },
                    });
                    stages.push(Stage {
                        id: format!("eval/{rel}"),
                        deps: vec![format!("train/{rel}")],
                        cpus: 2,
                        updates: 0,
                        action: Action::AtariEval {
                            run,
                            episodes: s.eval.episodes,
                            workers: s.eval.workers,
                            envs_per_worker: s.eval.envs_per_worker,
                            env_kwargs: kw.clone(),
                        },
                    });
                    evals.push(format!("eval/{rel}"));
                }
            }
        }
        stages.push(Stage {
            id: "table/table".into(),
            deps: evals,
            cpus: 1,
            updates: 0,
            action: Action::AtariTable {
                root: out.clone(),
                best: s.table.best,
            },
        });
        Ok(Plan {
            name: s.name.clone(),
            out,
            results: None,
            episodes: s.eval.episodes,
            forked_by: BTreeMap::new(),
            stages,
            configs,
        })
    }

    pub fn stage(&self, id: &str) -> Result<&Stage, String> {
        self.stages.iter().find(|s| s.id == id).ok_or_else(|| {
            format!(
                "no stage {id:?} in the plan of {} ({} stages; `anneal sweep plan` lists them)",
                self.name,
                self.stages.len()
            )
        })
    }

    /// Writes the generated configs (the same text every time, so a rerun or another node
    /// changes nothing).
    pub fn write_configs(&self) -> Result<(), String> {
        for (path, text) in &self.configs {
            if std::fs::read_to_string(path).ok().as_deref() == Some(text.as_str()) {
                continue;
            }
            if let Some(d) = path.parent() {
                std::fs::create_dir_all(d).map_err(|e| format!("{}: {e}", d.display()))?;
            }
            let tmp = path.with_extension("toml.tmp");
            std::fs::write(&tmp, text).map_err(|e| format!("{}: {e}", tmp.display()))?;
            std::fs::rename(&tmp, path).map_err(|e| format!("{}: {e}", path.display()))?;
        }
        Ok(())
    }

    /// Stage counts by kind, in plan order of first appearance.
    pub fn counts(&self) -> Vec<(&'static str, usize)> {
        let mut out: Vec<(&'static str, usize)> = Vec::new();
        for st in &self.stages {
            let k = st.action.kind();
            match out.iter_mut().find(|(n, _)| *n == k) {
                Some(e) => e.1 += 1,
                None => out.push((k, 1)),
            }
        }
        out
    }

    /// Updates over every training stage, at most.
    pub fn total_updates(&self) -> u64 {
        self.stages.iter().map(|s| s.updates).sum()
    }

    /// What `anneal sweep plan` prints: counts, totals, then every stage with its needs.
    pub fn render(&self) -> String {
        let mut s = format!(
            "plan of sweep {} (out: {})\n",
            self.name,
            self.out.display()
        );
        let counts: Vec<String> = self
            .counts()
            .iter()
            .map(|(k, n)| format!("{n} {k}"))
            .collect();
        s += &format!(
            "{} stages: {}; {} training updates at most ({} configs, written to {} when it runs)\n\n",
            self.stages.len(),
            counts.join(", "),
            group_thousands(self.total_updates()),
            self.configs.len(),
            self.out.join("configs").display()
        );
        for st in &self.stages {
            let upd = if st.updates > 0 {
                format!("  {} updates", group_thousands(st.updates))
            } else {
                String::new()
            };
            let deps = if st.deps.is_empty() {
                String::new()
            } else if st.deps.len() <= 2 {
                format!("  after {}", st.deps.join(", "))
            } else {
                format!("  after {} stages", st.deps.len())
            };
            s += &format!("{}  cpus {}{upd}{deps}\n", st.id, st.cpus);
        }
        s
    }
}

fn group_thousands(n: u64) -> String {
    let d = n.to_string();
    let mut out = String::new();
    for (i, c) in d.chars().enumerate() {
        if i > 0 && (d.len() - i).is_multiple_of(3) {
            out.push(',');
        }
        out.push(c);
    }
    out
}

/// The path a stage's output log goes to (`out/logs/ID.log`, `/` in the id as `_`).
pub fn log_path(out: &Path, id: &str) -> PathBuf {
    out.join("logs")
        .join(format!("{}.log", id.replace('/', "_")))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A fresh directory for one test, removed when dropped (the crate avoids the `tempfile`
    /// dev-dependency: its features would make `cargo test --release` rebuild shared crates).
    struct Scratch(std::path::PathBuf);
    impl Scratch {
        fn new(name: &str) -> Self {
            let d = std::env::temp_dir().join(format!("anneal-unit-{name}-{}", std::process::id()));
            let _ = std::fs::remove_dir_all(&d);
            std::fs::create_dir_all(&d).unwrap();
            Scratch(d)
        }
        fn path(&self) -> &std::path::Path {
            &self.0
        }
    }
    impl Drop for Scratch {
        fn drop(&mut self) {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }

    #[test]
    fn the_claim_shape_expands_to_seed_major_stages_with_fork_dependencies() {
        let dir = Scratch::new("sweep-1");
        let base = dir.path().join("base.toml");
        std::fs::write(
            &base,
            "total_updates = 1400\nbc_updates = 400\ntau_every = 200\nvar_window = 200\n\
             bc_gate_tol = 0.01\nbc_gate_window = 200\nbc_gate_max = 600\n",
        )
        .unwrap();
        let text = format!(
            "name = \"t\"\nout = \"o\"\n[data]\nenvs = [\"Hopper-v5\"]\nalphas = [0.6, 0.2]\n\
             samples = 10\n[train]\nconfig = {base:?}\nseeds = 2\n\
             [[method]]\nname = \"ours\"\nalgo = \"continuation\"\ntables = [\"table\", \"abl\"]\n\
             [[method]]\nname = \"c1\"\nalgo = \"constant\"\nfork = \"ours\"\nset = {{ constant_tau = 1.0 }}\n\
             [[method]]\nname = \"nokl\"\nalgo = \"continuation\"\nfork = \"ours\"\ntables = [\"abl\"]\n\
             set = {{ target_kl = false }}\n"
        );
        let s: Sweep = toml::from_str(&text).unwrap();
        s.check().unwrap();
        let p = Plan::expand(&s).unwrap();
        // Per dataset: 1 collect + 2 seeds × 3 methods × (train + eval); then 2 tables.
        assert_eq!(p.stages.len(), 2 * (1 + 2 * 3 * 2) + 2);
        assert_eq!(
            p.counts(),
            [
                ("collect", 2),
                ("train", 4),
                ("eval", 12),
                ("fork", 8),
                ("table", 2)
            ]
        );
        let ids: Vec<&str> = p.stages.iter().map(|s| s.id.as_str()).collect();
        assert_eq!(
            &ids[..7],
            [
                "collect/Hopper-v5-a0.6",
                "train/Hopper-v5-a0.6/ours-s0",
                "eval/Hopper-v5-a0.6/ours-s0",
                "fork/Hopper-v5-a0.6/c1-s0",
                "eval/Hopper-v5-a0.6/c1-s0",
                "fork/Hopper-v5-a0.6/nokl-s0",
                "eval/Hopper-v5-a0.6/nokl-s0",
            ]
        );
        let fork = p.stage("fork/Hopper-v5-a0.6/c1-s0").unwrap();
        assert_eq!(
            fork.deps,
            ["collect/Hopper-v5-a0.6", "train/Hopper-v5-a0.6/ours-s0"]
        );
        // Ours: the gate's cap on J plus the 1000 updates after it; a fork only those 1000.
        assert_eq!(
            p.stage("train/Hopper-v5-a0.6/ours-s1").unwrap().updates,
            1600
        );
        assert_eq!(fork.updates, 1000);
        assert_eq!(p.total_updates(), 4 * 1600 + 8 * 1000);
        // Every dependency comes earlier in the plan.
        for (i, st) in p.stages.iter().enumerate() {
            for d in &st.deps {
                assert!(ids[..i].contains(&d.as_str()), "{} needs {d}", st.id);
            }
        }
        let Action::Table { runs, markdown, .. } = &p.stages.last().unwrap().action else {
            panic!("the last stage is a table");
        };
        assert_eq!(markdown, &PathBuf::from("o/abl.md"));
        assert_eq!(runs.len(), 2 * 2 * 2, "ours and nokl, 2 datasets, 2 seeds");
        assert!(p.configs[&PathBuf::from("o/configs/nokl.toml")].contains("target_kl = false"));
        assert!(p.render().contains(
            "28 stages: 2 collect, 4 train, 12 eval, 8 fork, 2 table; 14,400 training updates"
        ));
    }

    #[test]
    fn a_method_whose_config_is_invalid_is_refused_by_name() {
        let dir = Scratch::new("sweep-2");
        let base = dir.path().join("base.toml");
        std::fs::write(
            &base,
            "total_updates = 1400\nbc_updates = 400\nvar_window = 200\n",
        )
        .unwrap();
        let text = format!(
            "name = \"t\"\nout = \"o\"\n[data]\nenvs = [\"Hopper-v5\"]\nalphas = [0.6]\n\
             samples = 10\n[train]\nconfig = {base:?}\nseeds = 1\n\
             [[method]]\nname = \"bad\"\nalgo = \"continuation\"\nset = {{ tau_decay = 2.0 }}\n"
        );
        let s: Sweep = toml::from_str(&text).unwrap();
        let e = Plan::expand(&s).unwrap_err();
        assert!(e.contains("method bad") && e.contains("tau_decay"), "{e}");
    }
}

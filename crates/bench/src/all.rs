//! `anneal bench all`: every benchmark in one run (the bridge, collection, training updates/s,
//! evaluation, PPO for the experts), each against its peer measured in the same run, and one
//! markdown report with the machine, every figure, every ratio and the target it answers to.
//!
//! The benchmarks are the other modules' (`env`, `eval`, `train`, `ppo`), run one after another so
//! that no two share the machine; their raw JSON is kept beside the report. Collection is
//! measured here: `anneal collect`'s path (the behavior mixture through the bridge into a
//! dataset file, saved and loaded back) against a plain gymnasium loop that fills numpy
//! arrays and saves them with `np.savez`.

use crate::{env, eval, machine, ppo, train, Output, Peer};
use anneal_datasets::collect::{collect, CollectConfig};
use anneal_datasets::policy::ExpertFile;
use anneal_datasets::Dataset;
use anneal_learners::discrete::DiscreteAlgo;
use anneal_learners::{Algo, Backend};
use anyhow::{bail, Context, Result};
use serde_json::{json, Value};
use sim_bridge::{PoolConfig, VecEnv};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// What `bench all` runs (the CLI's `--…` of the same names).
#[derive(Debug, Clone)]
pub struct Options {
    /// The markdown report; the raw JSON of each benchmark goes beside it
    /// (`STEM-env.json`, `STEM-collect.json`, `STEM-train.json`, `STEM-eval.json`,
    /// `STEM-ppo.json`).
    pub out: PathBuf,
    /// A short run (one round, small sizes) to check that everything runs.
    pub quick: bool,
    /// Interleaved rounds of each throughput figure (medians are reported).
    pub rounds: usize,
    /// Transitions collected by each side in the collection benchmark.
    pub collect_samples: usize,
    /// Timed learner updates per configuration in the training benchmark.
    pub train_updates: u64,
    /// Env steps per PPO run (each side, each round) in the PPO benchmark.
    pub ppo_env_steps: u64,
    /// The training return whose first crossing the PPO benchmark times.
    pub ppo_target_return: f64,
    /// The expert whose behavior mixture (α = 0.6) is collected and whose θ_opt is evaluated.
    pub expert: PathBuf,
    /// The command line the report names as its command.
    pub command: String,
}

fn f(v: &Value, path: &[&str]) -> Option<f64> {
    let mut v = v;
    for k in path {
        v = v.get(*k)?;
    }
    v.as_f64()
}

fn fmt(x: Option<f64>, digits: usize) -> String {
    match x {
        Some(x) if x.is_finite() => format!("{x:.digits$}"),
        _ => "-".into(),
    }
}

fn ratio(x: Option<f64>) -> String {
    match x {
        Some(x) if x.is_finite() => format!("{x:.2}×"),
        _ => "-".into(),
    }
}

/// "met" / "not met" against a target ratio.
fn verdict(x: Option<f64>, target: f64) -> &'static str {
    match x {
        Some(x) if x >= target => "met",
        Some(_) => "not met",
        None => "not measured",
    }
}

/// `anneal bench collect`: [`bench_collect`] alone, its figures to `out` and, with `json`,
/// the JSON (with the machine's fingerprint) to that file. Returns the JSON.
pub fn run_collect(
    expert: &Path,
    samples: usize,
    json: Option<&Path>,
    out: &mut dyn Output,
) -> Result<Value> {
    let dir = std::env::temp_dir().join(format!("anneal-bench-collect-{}", std::process::id()));
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let col = bench_collect(expert, samples, &dir, out);
    let _ = std::fs::remove_dir_all(&dir);
    let col = crate::with_fingerprint(col?);
    outln!(
        out,
        "{} transitions of {} (β, α = {}), anneal {}×{} envs into a dataset file, the peer one env into np.savez; both include the save, neither the env start-up (ours: sidecars up in {} s)\n\ntransitions/s: anneal {}, plain gymnasium loop {}, ratio {}",
        col["samples"],
        col["env"].as_str().unwrap_or("?"),
        col["alpha"],
        col["workers"],
        col["envs_per_worker"],
        fmt(f(&col, &["anneal", "sidecar_start_seconds"]), 2),
        fmt(f(&col, &["anneal", "transitions_per_s"]), 0),
        fmt(f(&col, &["peer", "transitions_per_s"]), 0),
        ratio(f(&col, &["ratios", "transitions_per_s"])),
    );
    if let Some(p) = json {
        crate::write_json(p, &col)?;
        outln!(out, "\nwrote {}", p.display());
    }
    Ok(col)
}

/// Collection through the bridge (as `anneal collect` does it) and the plain-loop peer.
fn bench_collect(
    expert_path: &Path,
    samples: usize,
    dir: &Path,
    out: &mut dyn Output,
) -> Result<Value> {
    let expert = ExpertFile::load(expert_path)?;
    let alpha = 0.6;
    let (w, n) = (2, 4);
    let file = dir.join("bench-collect.anneal");
    let cfg = CollectConfig {
        alpha,
        samples,
        seed: 0,
        action_variance: 0.5,
        command: "anneal bench all".into(),
    };
    progress!(
        out,
        "bench all: collecting {samples} transitions of {} through the bridge ({w}×{n}) ...",
        expert.env_id
    );
    // The sidecars' start-up (a Python process each: imports, gymnasium.make) is timed apart,
    // as the peer's is (its clock starts after its env is made) and as `bench eval` does.
    let t_start = Instant::now();
    let mut pool = VecEnv::start(
        PoolConfig::new(&expert.env_id)
            .workers(w)
            .envs_per_worker(n)
            .seed(0),
    )?;
    let start_s = t_start.elapsed().as_secs_f64();
    let t0 = Instant::now();
    let ds = collect(&cfg, &expert, &mut pool, |_| {})?;
    let collect_s = t0.elapsed().as_secs_f64();
    ds.save(&file)?;
    let secs = t0.elapsed().as_secs_f64();
    pool.close()?;
    drop(ds);
    let t1 = Instant::now();
    let back = Dataset::load(&file)?;
    let load_s = t1.elapsed().as_secs_f64();
    let bytes = std::fs::metadata(&file).map(|m| m.len()).unwrap_or(0);
    let n_loaded = back.len();
    drop(back);
    let _ = std::fs::remove_file(&file);
    progress!(
        out,
        "bench all: the same collection in a plain gymnasium loop ..."
    );
    let python = sim_bridge::default_python();
    let npz = dir.join("bench-collect-peer.npz");
    let peer_out = std::process::Command::new(&python)
        .args(["-m", "anneal_sim.bench_peers", "collectloop", "--policy"])
        .arg(expert_path)
        .args([
            "--alpha",
            &alpha.to_string(),
            "--samples",
            &samples.to_string(),
            "--out",
        ])
        .arg(&npz)
        .output()
        .with_context(|| format!("running {}", python.display()))?;
    let _ = std::fs::remove_file(&npz);
    if !peer_out.status.success() {
        bail!(
            "collection peer failed: {}",
            String::from_utf8_lossy(&peer_out.stderr)
        );
    }
    let peer: Value = serde_json::from_slice(&peer_out.stdout).context("collection peer output")?;
    let ours = samples as f64 / secs;
    let p = f(&peer, &["transitions_per_s"]);
    Ok(json!({
        "benchmark": "collect", "env": expert.env_id, "alpha": alpha, "samples": samples,
        "workers": w, "envs_per_worker": n,
        "anneal": {"seconds": secs, "collect_seconds": collect_s, "transitions_per_s": ours,
                   "sidecar_start_seconds": start_s,
                   "load_seconds": load_s, "file_bytes": bytes, "loaded": n_loaded},
        "peer": peer,
        "ratios": {"transitions_per_s": p.map(|p| ours / p)},
    }))
}

/// Runs every benchmark, each one's text to `out`, then writes the report to `a.out` (and
/// prints it). Returns the report.
pub fn run(a: &Options, out: &mut dyn Output) -> Result<String> {
    let t_all = Instant::now();
    let dir = a
        .out
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .map(Path::to_path_buf)
        .unwrap_or_else(|| PathBuf::from("."));
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let stem = a
        .out
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| "report".into());
    let json_path = |what: &str| dir.join(format!("{stem}-{what}.json"));
    let rounds = if a.quick { 1 } else { a.rounds.max(1) };

    progress!(out, "bench all: 1/5 the bridge (bench env)");
    let env = env::run(
        &env::Options {
            env: "Hopper-v5".into(),
            workers: 2,
            envs_per_worker: 4,
            steps: 40_000,
            iters: 20_000,
            rounds,
            quick: a.quick,
            spin_us: None,
            sidecar_spin_us: None,
            json: Some(json_path("env")),
            env_kwargs: None,
            preprocess: None,
        },
        out,
    )
    .context("bench env")?;

    progress!(out, "bench all: 2/5 collection");
    let samples = if a.quick {
        a.collect_samples.min(10_000)
    } else {
        a.collect_samples
    };
    let col = bench_collect(&a.expert, samples, &dir, out).context("the collection benchmark")?;
    let col = crate::with_fingerprint(col);
    crate::write_json(&json_path("collect"), &col)?;

    progress!(out, "bench all: 3/5 training updates/s (bench train)");
    let train = train::run(
        &train::Options {
            json: Some(json_path("train")),
            updates: if a.quick { 50 } else { a.train_updates },
            warmup: if a.quick { 5 } else { 20 },
            rounds,
            backends: if a.quick {
                vec![Backend::Fused]
            } else {
                vec![Backend::Fused, Backend::Flex]
            },
            python: None,
            threads: None,
            algos: vec![
                Algo::Continuation,
                Algo::Cql,
                Algo::Bc,
                Algo::Bcq,
                Algo::Bear,
                Algo::Crr,
                Algo::Abm,
                Algo::Brac,
            ],
            peers: Peer::ALL.to_vec(),
            cql_updates: if a.quick { 3 } else { 30 },
            policy: anneal_learners::PolicyKind::Linear,
            atari_updates: if a.quick { 2 } else { 20 },
            atari_algos: vec![
                DiscreteAlgo::Continuation,
                DiscreteAlgo::Bc,
                DiscreteAlgo::Bcq,
                DiscreteAlgo::Rem,
                DiscreteAlgo::Cql,
            ],
        },
        out,
    )
    .context("bench train")?;

    progress!(out, "bench all: 4/5 evaluation (bench eval)");
    let eval = eval::run(
        &eval::Options {
            policy: a.expert.clone(),
            episodes: if a.quick { 10 } else { 100 },
            workers: 2,
            envs_per_worker: 4,
            json: Some(json_path("eval")),
        },
        out,
    )
    .context("bench eval")?;

    progress!(out, "bench all: 5/5 PPO for the experts (bench ppo)");
    let ppo = ppo::run(
        &ppo::Options {
            env: "Hopper-v5".into(),
            workers: 2,
            envs_per_worker: 2,
            rollout_steps: if a.quick { 256 } else { 1024 },
            env_steps: if a.quick {
                a.ppo_env_steps.min(4096)
            } else {
                a.ppo_env_steps
            },
            rounds,
            target_return: a.ppo_target_return,
            python: None,
            peer_optional: true,
            json: Some(json_path("ppo")),
        },
        out,
    )
    .context("bench ppo")?;

    let md = report(
        a,
        rounds,
        &[&env, &col, &train, &eval, &ppo],
        t_all.elapsed().as_secs_f64(),
    );
    std::fs::write(&a.out, &md).with_context(|| format!("writing {}", a.out.display()))?;
    outln!(
        out,
        "\n{md}\nwrote {} (raw figures in {}/{stem}-*.json)",
        a.out.display(),
        dir.display()
    );
    Ok(md)
}

/// One benchmark row's peer cells.
struct PeerCells {
    /// Each peer's rate (`label rate`, or `label: missing`).
    rates: Vec<String>,
    /// anneal's ratio to each peer that ran.
    ratios: Vec<String>,
    /// (peer name, anneal's ratio) for the verdicts.
    by_peer: Vec<(String, Option<f64>)>,
}

/// The peer cells of `row` (bench train's JSON), each rate written by `fmt_rate`; the first
/// error line of a missing peer goes into `missing`.
fn peer_cells(
    row: &serde_json::Value,
    fmt_rate: impl Fn(f64) -> String,
    missing: &mut std::collections::BTreeSet<String>,
) -> PeerCells {
    let mut cells = PeerCells {
        rates: Vec::new(),
        ratios: Vec::new(),
        by_peer: Vec::new(),
    };
    for p in row["peers"].as_array().into_iter().flatten() {
        let label = p["label"].as_str().unwrap_or("?");
        let r = p["ratio"].as_f64();
        match p["updates_per_s"].as_f64() {
            Some(u) => {
                cells.rates.push(format!("{label} {}", fmt_rate(u)));
                cells.ratios.push(format!("{} vs {label}", ratio(r)));
            }
            None => {
                cells.rates.push(format!("{label}: missing"));
                if let Some(e) = p["error"].as_str() {
                    missing.insert(e.lines().next().unwrap_or("").to_string());
                }
            }
        }
        cells
            .by_peer
            .push((p["peer"].as_str().unwrap_or("?").to_string(), r));
    }
    cells
}

/// The report from the five benchmarks' JSON (bridge, collection, training, evaluation, PPO).
fn report(a: &Options, rounds: usize, figures: &[&Value; 5], secs: f64) -> String {
    let [env, col, train, eval, ppo] = *figures;
    let mut s = String::new();
    let machine = &env["machine"];
    let git = machine::commit();
    let when = machine::utc_now();
    let sidecar = machine::python_versions(
        &sim_bridge::default_python(),
        &["gymnasium", "mujoco", "numpy"],
    );
    let _ = writeln!(s, "# anneal benchmark report\n");
    let _ = writeln!(
        s,
        "Command: `{}`  \nanneal {} (commit {git}), {when}; the whole run took {:.0} s.{}\n",
        a.command,
        env!("CARGO_PKG_VERSION"),
        secs,
        if a.quick {
            "  \n**Quick run: one round at small sizes, to check that everything runs. These figures are not representative.**"
        } else {
            ""
        }
    );
    let _ = writeln!(
        s,
        "Machine: {}, {} cores, {} GiB memory. Sidecar Python: {sidecar}. Throughput figures are medians of {rounds} interleaved round(s) (ours, then the peer, in turn), so a change in the machine's load hits both sides.\n",
        machine["cpu"].as_str().unwrap_or("unknown"),
        machine["cores"],
        fmt(machine["memory_gib"].as_f64(), 1),
    );

    // The bridge.
    let fig = &env["figures"];
    let r = &env["ratios"];
    let _ = writeln!(s, "## The bridge (`anneal bench env`)\n");
    let _ = writeln!(
        s,
        "Hopper-v5 with uniformly random actions; {} × {} envs for the vectorised rows.\n",
        env["workers"], env["envs_per_worker"]
    );
    let _ = writeln!(s, "| measurement | anneal | peer | ratio | target |");
    let _ = writeln!(s, "|---|---|---|---|---|");
    let rr = r["bridge_1env_vs_inprocess"].as_f64();
    let _ = writeln!(
        s,
        "| 1 env, steps/s | {} | {} (in-process gymnasium loop) | {} | ≥ 0.95×: {} |",
        fmt(fig["bridge_1env_steps_per_s"].as_f64(), 0),
        fmt(fig["inprocess_1env_steps_per_s"].as_f64(), 0),
        ratio(rr),
        verdict(rr, 0.95)
    );
    let rr = r["bridge_vec_vs_async_vector_env"].as_f64();
    let _ = writeln!(
        s,
        "| {}×{} envs, steps/s | {} | {} (AsyncVectorEnv, same env count) | {} | ≥ 2.5×: {} |",
        env["workers"],
        env["envs_per_worker"],
        fmt(fig["bridge_vec_steps_per_s"].as_f64(), 0),
        fmt(fig["async_vector_env_steps_per_s"].as_f64(), 0),
        ratio(rr),
        verdict(rr, 2.5)
    );
    let rr = r["bridge_vec_vs_inprocess"].as_f64();
    let _ = writeln!(
        s,
        "| {}×{} envs, steps/s | {} | {} (in-process gymnasium loop) | {} | ≥ 1.5×: {} |",
        env["workers"],
        env["envs_per_worker"],
        fmt(fig["bridge_vec_steps_per_s"].as_f64(), 0),
        fmt(fig["inprocess_1env_steps_per_s"].as_f64(), 0),
        ratio(rr),
        verdict(rr, 1.5)
    );
    if let Some(why) = env["envpool_skipped"].as_str() {
        let _ = writeln!(
            s,
            "| EnvPool engine and EnvPool's own loop | - | - | - | not measured: {why} |"
        );
    } else {
        let threads = &fig["envpool_threads"];
        let rr = r["bridge_envpool_vec_vs_inprocess"].as_f64();
        let _ = writeln!(
            s,
            "| {}×{} envs, EnvPool engine, steps/s | {} | {} (in-process gymnasium loop) | {} | ≥ 2.0×: {} |",
            env["workers"],
            env["envs_per_worker"],
            fmt(fig["bridge_envpool_vec_steps_per_s"].as_f64(), 0),
            fmt(fig["inprocess_1env_steps_per_s"].as_f64(), 0),
            ratio(rr),
            verdict(rr, 2.0)
        );
        let rr = r["bridge_envpool_vec_vs_envpool_own_loop"].as_f64();
        let _ = writeln!(
            s,
            "| {}×{} envs, EnvPool engine, steps/s | {} | {} (EnvPool's own loop, same envs, {threads} threads) | {} | ≥ 0.9×: {} |",
            env["workers"],
            env["envs_per_worker"],
            fmt(fig["bridge_envpool_vec_steps_per_s"].as_f64(), 0),
            fmt(fig["envpool_own_loop_steps_per_s"].as_f64(), 0),
            ratio(rr),
            verdict(rr, 0.9)
        );
    }
    let rr = r["pipe_p50_over_bridge_p50_small"].as_f64();
    let _ = writeln!(
        s,
        "| no-op round trip, small payload, p50 µs (p99) | {} ({}) | {} ({}) (multiprocessing Pipe) | {} faster | ≥ 10×: {} |",
        fmt(f(fig, &["bridge_noop_small", "p50_us"]), 1),
        fmt(f(fig, &["bridge_noop_small", "p99_us"]), 1),
        fmt(f(fig, &["pipe_small", "p50_us"]), 1),
        fmt(f(fig, &["pipe_small", "p99_us"]), 1),
        ratio(rr),
        verdict(rr, 10.0)
    );
    let rr = r["pipe_p50_over_bridge_p50_100kb"].as_f64();
    let _ = writeln!(
        s,
        "| no-op round trip, 100 KB u8 observation, p50 µs (p99) | {} ({}) | {} ({}) (multiprocessing Pipe) | {} faster | - |",
        fmt(f(fig, &["bridge_noop_100kb_u8", "p50_us"]), 1),
        fmt(f(fig, &["bridge_noop_100kb_u8", "p99_us"]), 1),
        fmt(f(fig, &["pipe_100kb", "p50_us"]), 1),
        fmt(f(fig, &["pipe_100kb", "p99_us"]), 1),
        ratio(rr),
    );

    // Collection.
    let _ = writeln!(s, "\n## Collection (`anneal collect`'s path)\n");
    let _ = writeln!(
        s,
        "{} transitions of {} from β with α = {} (θ_opt mixed with θ_0, σ² = 0.5): anneal through the bridge ({}×{} envs) into a checksummed dataset file, saved; the peer is a plain gymnasium loop with one env filling numpy arrays, saved with `np.savez`. Both times include the save; neither includes making the envs (the peer's clock starts after `gymnasium.make`, ours after the sidecars are up: {} s here).\n",
        col["samples"], col["env"].as_str().unwrap_or("?"), col["alpha"], col["workers"], col["envs_per_worker"],
        fmt(f(col, &["anneal", "sidecar_start_seconds"]), 2)
    );
    let _ = writeln!(s, "| measurement | anneal | peer | ratio |");
    let _ = writeln!(s, "|---|---|---|---|");
    let _ = writeln!(
        s,
        "| transitions/s | {} | {} | {} |",
        fmt(f(col, &["anneal", "transitions_per_s"]), 0),
        fmt(f(col, &["peer", "transitions_per_s"]), 0),
        ratio(f(col, &["ratios", "transitions_per_s"])),
    );
    let samples = col["samples"].as_f64().unwrap_or(f64::NAN);
    let per_m = |x: Option<f64>| x.map(|x| x * 1e6 / samples);
    let _ = writeln!(
        s,
        "| load the file back, s (scaled to 1M transitions) | {} ({}) | {} ({}) (`np.load`) | - |",
        fmt(f(col, &["anneal", "load_seconds"]), 3),
        fmt(per_m(f(col, &["anneal", "load_seconds"])), 3),
        fmt(f(col, &["peer", "load_seconds"]), 3),
        fmt(per_m(f(col, &["peer", "load_seconds"])), 3),
    );

    // Training.
    let _ = writeln!(s, "\n## Training updates/s (`anneal bench train`)\n");
    let _ = writeln!(
        s,
        "One full update of the continuation learner (β by MLE, K = 4 critics 400-300 with their targets, the linear actor), batch 100, {} threads on both sides, {} timed updates per configuration, against the same update written in PyTorch eager (`scripts/peers/bench_train_torch.py`) and in JAX under one `jit` (`scripts/peers/bench_train_jax.py`). The CQL(H) rows time the baseline's update (N = 10 proposals of each kind per state, SAC actor; on the fused engine the data's and the proposals' rows go through the critics in one pass) against the same update in PyTorch and against d3rlpy's CQL; the CRR, BCQ and BEAR rows (critics on the fused engine, or on burn-flex; their VAEs and other networks on burn-flex) and the BC rows (burn-flex) time theirs against d3rlpy's learners configured to the same critics, batch and sample counts (`scripts/peers/bench_train_d3rlpy.py`, whose docstring and JSON name what d3rlpy cannot match and which way each difference cuts); the ABM and BRAC rows (critics on the fused engine, or on burn-flex) time theirs against the same updates in PyTorch eager; {} timed updates per baseline. GFLOP/s counts the least matmul work each update needs (`anneal_bench::flops::flops_per_update`: the critics' passes, and BCQ's and BEAR's VAEs and BCQ's perturbation model; a backward pass as 2× its forward; not the linear policies, so BC has none); 'of the limit' divides it by the machine's sgemm rate on the critics' largest product on all threads (below). The targets are issue 21's: the continuation update ≥ 2× PyTorch eager and ≥ 1.5× JAX-jit, every baseline ≥ 1.5× its peers.\n",
        train["threads"], train["updates"], train["cql_updates"]
    );
    let _ = writeln!(
        s,
        "| sizes | learner | updates/s | GFLOP/s | of the limit | peers, updates/s | anneal's ratio | target |"
    );
    let _ = writeln!(s, "|---|---|---|---|---|---|---|---|");
    let limit = train["sgemm_gflops_peak"].as_f64();
    let mut missing = std::collections::BTreeSet::new();
    for row in train["rows"].as_array().into_iter().flatten() {
        let PeerCells {
            rates,
            ratios,
            by_peer,
        } = peer_cells(row, |u| format!("{u:.1}"), &mut missing);
        let algo = row["algo"].as_str().unwrap_or("?");
        let b = row["backend"].as_str().unwrap_or("?");
        let backend = match algo {
            "cql" => format!("CQL(H), {b}"),
            "continuation" => b.to_string(),
            a => format!("{}, {b}", a.to_uppercase()),
        };
        // The engine each algorithm runs on by default carries its target.
        let default_engine = if algo == "bc" { "flex" } else { "fused" };
        let target = if b != default_engine || by_peer.is_empty() {
            "-".to_string()
        } else {
            by_peer
                .iter()
                .map(|(p, r)| {
                    let want = match (algo, p.as_str()) {
                        ("continuation", "pytorch") => 2.0,
                        _ => 1.5,
                    };
                    format!("≥ {want}× {p}: {}", verdict(*r, want))
                })
                .collect::<Vec<_>>()
                .join("; ")
        };
        let _ = writeln!(
            s,
            "| {} ({}+{}) | {} | {} | {} | {} | {} | {} | {} |",
            row["env"].as_str().unwrap_or("?"),
            row["obs_dim"],
            row["act_dim"],
            backend,
            fmt(row["updates_per_s"].as_f64(), 1),
            fmt(row["gflops"].as_f64(), 1),
            match (row["gflops"].as_f64(), limit) {
                (Some(g), Some(l)) if l > 0.0 => format!("{:.0} %", 100.0 * g / l),
                _ => "-".into(),
            },
            if rates.is_empty() {
                "no peer".to_string()
            } else {
                rates.join("; ")
            },
            if ratios.is_empty() {
                "-".to_string()
            } else {
                ratios.join("; ")
            },
            target
        );
    }
    if let (Some(one), Some(peak)) = (
        train["sgemm_gflops_one_core"].as_f64(),
        train["sgemm_gflops_peak"].as_f64(),
    ) {
        let _ = writeln!(
            s,
            "\nThe machine's sgemm rate for the critics' largest product ([100×400]·[400×300], the kernel the fused engine calls): {one:.1} GFLOP/s on one core, about {peak:.0} GFLOP/s on {} threads.",
            train["threads"]
        );
    }
    let atari = train["atari"].as_array().cloned().unwrap_or_default();
    if let Some(first) = atari.first() {
        let _ = writeln!(
            s,
            "\nThe Atari updates (batch {}, {} actions, random frames; {} timed updates; every network the Nature-DQN CNN), anneal on burn-flex against the same updates in PyTorch eager (`scripts/peers/bench_train_atari_torch.py`) and d3rlpy's DiscreteBC, DiscreteBCQ and DiscreteCQL set to the same networks and optimiser (`bench_train_atari_d3rlpy.py`, whose `differences` say what it cannot match). The continuation update trains β, π and K = {} CNNs and runs the K targets, π and β forward at s′; each baseline trains one network (BCQ's with two heads, REM's with 200 heads) and runs its target at s′. GFLOP/s counts the networks' matmuls (`anneal_bench::flops::atari_flops`: a trained network 3× its forward less the first convolution's input gradient), against the same sgemm limit as above, which these shapes need not reach. The target is issue 21's ≥ 1.5×:\n",
            first["batch"], first["actions"], first["updates"], first["num_critics"]
        );
        let _ = writeln!(
            s,
            "| update | anneal updates/s (s each) | GFLOP/s (of the limit) | peers updates/s (s each) | ratio | target |"
        );
        let _ = writeln!(s, "|---|---|---|---|---|---|");
        let each = |x: Option<f64>| {
            x.map(|x| format!("{x:.2} ({:.3} s)", 1.0 / x))
                .unwrap_or_else(|| "-".into())
        };
        for row in &atari {
            let PeerCells {
                rates,
                ratios,
                by_peer,
            } = peer_cells(row, |u| each(Some(u)), &mut missing);
            let targets: Vec<String> = by_peer
                .iter()
                .map(|(p, r)| format!("≥ 1.5× {p}: {}", verdict(*r, 1.5)))
                .collect();
            let none = |v: Vec<String>, empty: &str| {
                if v.is_empty() {
                    empty.to_string()
                } else {
                    v.join("; ")
                }
            };
            let algo = row["algo"].as_str().unwrap_or("?");
            let _ = writeln!(
                s,
                "| Atari {}, flex | {} | {} | {} | {} | {} |",
                if algo == "continuation" {
                    algo.to_string()
                } else {
                    algo.to_uppercase()
                },
                each(row["updates_per_s"].as_f64()),
                match (row["gflops"].as_f64(), limit) {
                    (Some(g), Some(l)) if l > 0.0 => format!("{g:.1} ({:.0} %)", 100.0 * g / l),
                    (Some(g), _) => format!("{g:.1}"),
                    _ => "-".into(),
                },
                none(rates, "no peer"),
                none(ratios, "-"),
                none(targets, "-")
            );
        }
    }
    for m in &missing {
        let _ = writeln!(s, "\n{m}.");
    }
    if !missing.is_empty() {
        let _ = writeln!(
            s,
            "\nThe peers live in `.venv-peers`, out of the test path: `scripts/peers/install-torch` (PyPI serves only the CUDA build of torch for Linux, about 5 GB; it runs on the CPU), then `scripts/peers/install-jax` and `scripts/peers/install-d3rlpy`."
        );
    }

    // Evaluation.
    let _ = writeln!(s, "\n## Evaluation (`anneal bench eval`)\n");
    let _ = writeln!(
        s,
        "{} episodes of {} with θ_opt's mean action: anneal's batched evaluator through the bridge ({}×{} envs) against a plain gymnasium loop with the policy in numpy (one env).\n",
        eval["episodes"], eval["env"].as_str().unwrap_or("?"), eval["workers"], eval["envs_per_worker"]
    );
    let _ = writeln!(s, "| measurement | anneal | peer | ratio |");
    let _ = writeln!(s, "|---|---|---|---|");
    let _ = writeln!(
        s,
        "| episodes/s | {} | {} | {} |",
        fmt(f(eval, &["anneal", "episodes_per_s"]), 2),
        fmt(f(eval, &["peer", "episodes_per_s"]), 2),
        ratio(f(eval, &["ratios", "episodes_per_s"]))
    );
    let _ = writeln!(
        s,
        "| env steps/s | {} | {} | {} |",
        fmt(f(eval, &["anneal", "steps_per_s"]), 0),
        fmt(f(eval, &["peer", "steps_per_s"]), 0),
        ratio(f(eval, &["ratios", "steps_per_s"]))
    );
    let _ = writeln!(
        s,
        "| mean return (same episodes: a check, not a speed) | {} | {} | - |",
        fmt(f(eval, &["anneal", "mean_return"]), 1),
        fmt(f(eval, &["peer", "mean_return"]), 1)
    );

    // PPO.
    let _ = writeln!(s, "\n## PPO for the experts (`anneal bench ppo`)\n");
    let _ = writeln!(
        s,
        "`anneal expert train --algo ppo`'s learner (`anneal_datasets::ppo`) on {} through the bridge ({}×{} envs) against the same PPO configuration in PyTorch (`scripts/peers/bench_ppo_torch.py`: CleanRL's `ppo_continuous_action` with gymnasium's AsyncVectorEnv over {} envs): {} steps per env per iteration, {} env steps per run, the same seeds on both sides. Env steps/s counts rollouts and updates together; the return figures are the mean return of each iteration's training episodes, so that return per env step is compared as well as speed. The targets are issue 38's: ≥ 2× the peer's env steps/s, and no worse in return per env step.\n",
        ppo["env"].as_str().unwrap_or("?"),
        ppo["workers"],
        ppo["envs_per_worker"],
        ppo["workers"].as_u64().unwrap_or(0) * ppo["envs_per_worker"].as_u64().unwrap_or(0),
        ppo["rollout_steps"],
        ppo["env_steps"],
    );
    let targets = [
        format!(
            "≥ 2×: {}",
            verdict(f(ppo, &["ratios", "env_steps_per_s"]), 2.0)
        ),
        "-".to_string(),
        "-".to_string(),
        format!(
            "no worse (≥ 0.9×, within the rounds' noise): {}",
            verdict(f(ppo, &["ratios", "final_return"]), 0.9)
        ),
    ];
    let _ = writeln!(s, "| measurement | anneal | peer | ratio | target |");
    let _ = writeln!(s, "|---|---|---|---|---|");
    for ([what, ours, peer, r], target) in ppo::rows(ppo).into_iter().zip(targets) {
        let _ = writeln!(s, "| {what} | {ours} | {peer} | {r} | {target} |");
    }
    if let Some(e) = ppo["peer_error"].as_str() {
        let _ = writeln!(
            s,
            "\nThe PyTorch peer did not run: {}.",
            e.lines().next().unwrap_or("")
        );
    }
    s
}

//! `anneal bench env`: the bridge against its peers, measured in the same run.
//!
//! - throughput: env steps/s with uniformly random actions, one env through the bridge vs. a
//!   plain in-process gymnasium loop, and W × N envs through the bridge vs. gymnasium's
//!   AsyncVectorEnv with the same number of envs (and vs. the single in-process loop);
//! - latency: round-trip percentiles of a no-op step (small payload, and a 100 KB u8
//!   observation) vs. a multiprocessing Pipe round trip of the same payload.
//!
//! `env_kwargs` goes to both sides. `preprocess: Some("dqn")` measures Atari the way it is
//! used: the sidecars apply gymnasium's `AtariPreprocessing` (one 84 × 84 u8 frame per env and
//! step crosses the bridge) and the Rust side stacks 4 frames per env with
//! `anneal_datasets::frames::FrameStacker`, inside the timed loop; the peers build the same
//! `AtariPreprocessing` plus gymnasium's `FrameStackObservation(4, padding_type="reset")` in
//! every env (for AsyncVectorEnv: in its workers, the stacks travel through its shared memory).
//!
//! With an env the EnvPool engine serves (Hopper, Walker2d, HalfCheetah v5) and `envpool`
//! installed, two more figures: W × N envs through the bridge with `--engine envpool` (one
//! EnvPool instance per sidecar, cores / W threads each), and EnvPool's own Python loop with
//! the same env count and the same threads in all.
//!
//! The peers are `python -m anneal_sim.bench_peers` processes, run one at a time between
//! our own measurements so that no two measurements share the machine.

use crate::{machine, median, Output, RandomActions};
use anneal_datasets::frames::{FrameStacker, FRAME_LEN, SIDE, STACK};
use anneal_evaluators::table::Table;
use anyhow::{bail, ensure, Context, Result};
use serde_json::{json, Value};
use sim_bridge::{Engine, PoolConfig, SpinPolicy, VecEnv};
use std::path::PathBuf;
use std::process::Command;
use std::time::Instant;

/// What `bench env` measures (the CLI's `--…` of the same names).
#[derive(Debug, Clone)]
pub struct Options {
    /// The env for the throughput figures.
    pub env: String,
    /// Sidecars (W) for the vectorised figures.
    pub workers: usize,
    /// Envs per sidecar (N).
    pub envs_per_worker: usize,
    /// Env steps per throughput measurement.
    pub steps: usize,
    /// Round trips per latency measurement.
    pub iters: usize,
    /// Throughput figures are measured this many times, interleaved with their peers, and
    /// the median of each is reported.
    pub rounds: usize,
    /// A short run (a few seconds per figure, one round).
    pub quick: bool,
    /// The Rust side's spin budget in µs, 0 to block at once (None: the pool's).
    pub spin_us: Option<u64>,
    /// The sidecars' spin budget in µs (None: the pool's).
    pub sidecar_spin_us: Option<u32>,
    /// Where the raw figures and ratios go as JSON.
    pub json: Option<PathBuf>,
    /// Env kwargs (a JSON object) for the throughput figures, for both sides.
    pub env_kwargs: Option<String>,
    /// Atari preprocessing on both sides (`dqn`), with 4-frame stacks.
    pub preprocess: Option<String>,
}

/// The throughput figures' env: kwargs for both sides, and frame stacking.
struct EnvSetup {
    /// The env kwargs JSON object (None: the env's defaults).
    kwargs: Option<String>,
    /// Frames per stack (0: no stacking).
    stack: usize,
}

impl EnvSetup {
    fn new(env_kwargs: Option<&str>, preprocess: Option<&str>) -> Result<Self> {
        let mut kw = match env_kwargs {
            None => serde_json::Map::new(),
            Some(text) => match serde_json::from_str::<Value>(text)
                .with_context(|| format!("--env-kwargs is not valid JSON: {text}"))?
            {
                Value::Object(m) => m,
                other => {
                    bail!("--env-kwargs must be a JSON object like '{{\"key\": 1}}', got {other}")
                }
            },
        };
        if let Some(p) = preprocess {
            if let Some(old) = kw.get("preprocess").filter(|v| v.as_str() != Some(p)) {
                bail!("--preprocess {p} contradicts \"preprocess\": {old} in --env-kwargs");
            }
            kw.insert("preprocess".into(), Value::String(p.into()));
        }
        let stack = if preprocess.is_some() { STACK } else { 0 };
        let kwargs = (!kw.is_empty()).then(|| Value::Object(kw).to_string());
        Ok(EnvSetup { kwargs, stack })
    }

    /// The peers' arguments for the same env.
    fn peer_args(&self) -> Vec<String> {
        let mut v = vec![];
        if let Some(kw) = &self.kwargs {
            v.extend(["--env-kwargs".to_string(), kw.clone()]);
        }
        if self.stack > 0 {
            v.extend(["--stack".to_string(), self.stack.to_string()]);
        }
        v
    }
}

/// The Rust side's frame stacks over a pool's single frames (see the module doc).
struct Stacks(FrameStacker);

impl Stacks {
    fn new(pool: &VecEnv) -> Result<Self> {
        let obs = &pool.spec().obs;
        ensure!(
            obs.dtype == sim_bridge::ObsDtype::U8 && obs.shape == [SIDE, SIDE],
            "frame stacking needs {SIDE}×{SIDE} u8 frames, the env has {:?} {:?}",
            obs.dtype,
            obs.shape
        );
        Ok(Stacks(FrameStacker::new(pool.num_envs())))
    }

    fn reset(&mut self, obs: &sim_bridge::ObsBuf) {
        for (g, f) in obs.u8().chunks_exact(FRAME_LEN).enumerate() {
            self.0.reset(g, f);
        }
    }

    /// After a step: every env's transition frame, then the ended envs' next episodes.
    fn step(&mut self, out: &sim_bridge::StepOutput) {
        for (g, f) in out.next_obs.u8().chunks_exact(FRAME_LEN).enumerate() {
            self.0.push(g, f);
        }
        for &g in &out.ended {
            self.0
                .reset(g, &out.obs.u8()[g * FRAME_LEN..(g + 1) * FRAME_LEN]);
        }
        std::hint::black_box(self.0.all());
    }
}

/// One peer measurement from `python -m anneal_sim.bench_peers`.
fn peer(args: &[&str]) -> Result<Value> {
    let python = sim_bridge::default_python();
    let out = Command::new(&python)
        .args(["-m", "anneal_sim.bench_peers"])
        .args(args)
        .output()
        .with_context(|| format!("running {} -m anneal_sim.bench_peers", python.display()))?;
    if !out.status.success() {
        bail!(
            "peer benchmark {args:?} failed ({}):\n{}",
            out.status,
            String::from_utf8_lossy(&out.stderr)
        );
    }
    crate::last_json_line(&out.stdout, &format!("peer benchmark {args:?}"))
}

fn num(v: &Value, key: &str) -> Result<f64> {
    v.get(key)
        .and_then(Value::as_f64)
        .with_context(|| format!("peer result has no number `{key}`: {v}"))
}

/// The env ids `--engine envpool` serves (python-sim's `envpool_engine.ENV_IDS`).
const ENVPOOL_IDS: [&str; 3] = ["Hopper-v5", "Walker2d-v5", "HalfCheetah-v5"];

/// Why the EnvPool rows are left out for this env and setup, or None if they can be measured.
fn envpool_skip(env: &str, setup: &EnvSetup) -> Option<String> {
    if !ENVPOOL_IDS.contains(&env) {
        return Some(format!("the EnvPool engine does not serve {env}"));
    }
    if setup.kwargs.is_some() {
        return Some("the EnvPool engine takes no env kwargs".into());
    }
    let python = sim_bridge::default_python();
    let ok = Command::new(&python)
        .args(["-c", "import envpool"])
        .output()
        .is_ok_and(|o| o.status.success());
    (!ok).then(|| {
        format!(
            "envpool is not installed in {} (pip install -e 'python-sim[envpool]')",
            python.display()
        )
    })
}

/// Env steps/s through the bridge with W × N envs and random actions (and the Rust side's
/// frame stacks when `setup` asks for them), simulated by `engine`.
#[allow(clippy::too_many_arguments)]
fn bridge_steps_per_s(
    env: &str,
    setup: &EnvSetup,
    engine: Engine,
    w: usize,
    n: usize,
    steps: usize,
    spin_us: Option<u64>,
    sidecar_spin_us: Option<u32>,
) -> Result<f64> {
    let mut cfg = PoolConfig::new(env)
        .workers(w)
        .envs_per_worker(n)
        .engine(engine);
    cfg.env_kwargs = setup.kwargs.clone();
    if let Some(us) = spin_us {
        cfg.spin = match us {
            0 => SpinPolicy::Block,
            us => SpinPolicy::Fixed(std::time::Duration::from_micros(us)),
        };
    }
    if let Some(us) = sidecar_spin_us {
        cfg.sidecar_spin_us = us;
    }
    let mut pool =
        VecEnv::start(cfg).with_context(|| format!("starting {w}×{n} sidecars of {env}"))?;
    let total = pool.num_envs();
    let mut stacks = if setup.stack > 0 {
        Some(Stacks::new(&pool)?)
    } else {
        None
    };
    let first = pool.reset(&vec![None; total])?;
    if let Some(s) = stacks.as_mut() {
        s.reset(first);
    }
    let mut actions = RandomActions::new(&pool.spec().action, total, 1);
    let batches = (steps / total).max(1);
    let mut step = |pool: &mut VecEnv| -> Result<()> {
        let out = pool.step(actions.sample())?;
        if let Some(s) = stacks.as_mut() {
            s.step(out);
        }
        Ok(())
    };
    for _ in 0..(batches / 10).clamp(10, 200) {
        step(&mut pool)?;
    }
    let t0 = Instant::now();
    for _ in 0..batches {
        step(&mut pool)?;
    }
    let secs = t0.elapsed().as_secs_f64();
    pool.close()?;
    Ok((batches * total) as f64 / secs)
}

/// Round-trip percentiles (µs) of one no-op step through the bridge.
fn bridge_latency(kwargs: &str, iters: usize) -> Result<Value> {
    let mut pool = VecEnv::start(PoolConfig::new("anneal/Noop-v0").env_kwargs(kwargs))?;
    pool.reset(&[None])?;
    let act = [0.0f32];
    for _ in 0..iters / 10 {
        pool.step(sim_bridge::Actions::Box(&act))?;
    }
    let mut t = Vec::with_capacity(iters);
    for _ in 0..iters {
        let t0 = Instant::now();
        pool.step(sim_bridge::Actions::Box(&act))?;
        t.push(t0.elapsed().as_secs_f64() * 1e6);
    }
    pool.close()?;
    Ok(percentiles(t))
}

fn percentiles(mut t: Vec<f64>) -> Value {
    t.sort_by(f64::total_cmp);
    let at = |q: f64| t[((t.len() - 1) as f64 * q).round() as usize];
    json!({"p50_us": at(0.5), "p99_us": at(0.99), "mean_us": t.iter().sum::<f64>() / t.len() as f64})
}

/// Runs the benchmark: the table to `out`, then the JSON to `a.json`. Returns the JSON.
pub fn run(a: &Options, out: &mut dyn Output) -> Result<Value> {
    let (steps, iters) = if a.quick {
        (a.steps.min(4_000), a.iters.min(3_000))
    } else {
        (a.steps, a.iters)
    };
    let (w, n) = (a.workers, a.envs_per_worker);
    let env = a.env.as_str();
    let setup = EnvSetup::new(a.env_kwargs.as_deref(), a.preprocess.as_deref())?;
    let peer_extra = setup.peer_args();
    let peer_with = |base: &[&str]| -> Result<Value> {
        let mut v: Vec<&str> = base.to_vec();
        v.extend(peer_extra.iter().map(String::as_str));
        peer(&v)
    };
    // What the throughput rows measure, e.g. `ALE/Pong-v5 (dqn, 4-frame stacks)`.
    let label = match (&a.preprocess, setup.stack) {
        (Some(p), k) if k > 0 => format!("{env} ({p}, {k}-frame stacks)"),
        _ => env.to_string(),
    };
    let steps_s = steps.to_string();
    let total_s = (w * n).to_string();
    let mut say = |what: &str| progress!(out, "bench env: {what} ...");

    let rounds = if a.quick { 1 } else { a.rounds.max(1) };
    let (mut b1, mut ip, mut bwn, mut av) = (vec![], vec![], vec![], vec![]);
    // The EnvPool figures: through the bridge, and its own loop with the same threads in all.
    let envpool_skipped = envpool_skip(env, &setup);
    let ep_cfg = PoolConfig::new(env)
        .workers(w)
        .envs_per_worker(n)
        .engine(Engine::Envpool);
    let ep_threads = w * ep_cfg.sidecar_engine_threads().unwrap_or(1);
    let ep_threads_s = ep_threads.to_string();
    let (mut bep, mut ep) = (vec![], vec![]);
    for r in 1..=rounds {
        let round = format!("round {r}/{rounds}");
        say(&format!("{round}: {env}, 1 env through the bridge"));
        b1.push(bridge_steps_per_s(
            env,
            &setup,
            Engine::Gymnasium,
            1,
            1,
            steps / 2,
            a.spin_us,
            a.sidecar_spin_us,
        )?);
        say(&format!("{round}: {env}, 1 env in-process gymnasium loop"));
        let half = (steps / 2).to_string();
        ip.push(num(
            &peer_with(&["inproc", "--env", env, "--steps", &half])?,
            "steps_per_s",
        )?);
        say(&format!("{round}: {env}, {w}×{n} envs through the bridge"));
        bwn.push(bridge_steps_per_s(
            env,
            &setup,
            Engine::Gymnasium,
            w,
            n,
            steps,
            a.spin_us,
            a.sidecar_spin_us,
        )?);
        say(&format!("{round}: {env}, AsyncVectorEnv({})", w * n));
        let args = [
            "async",
            "--env",
            env,
            "--num-envs",
            &total_s,
            "--steps",
            &steps_s,
        ];
        av.push(num(&peer_with(&args)?, "steps_per_s")?);
        if envpool_skipped.is_none() {
            say(&format!(
                "{round}: {env}, {w}×{n} envs through the bridge, EnvPool engine"
            ));
            bep.push(bridge_steps_per_s(
                env,
                &setup,
                Engine::Envpool,
                w,
                n,
                steps,
                a.spin_us,
                a.sidecar_spin_us,
            )?);
            say(&format!(
                "{round}: {env}, EnvPool's own loop ({} envs, {ep_threads} threads)",
                w * n
            ));
            let args = [
                "envpool",
                "--env",
                env,
                "--num-envs",
                &total_s,
                "--threads",
                &ep_threads_s,
                "--steps",
                &steps_s,
            ];
            ep.push(num(&peer(&args)?, "steps_per_s")?);
        }
    }
    let (bridge1, inproc, bridge_wn, asyncv) =
        (median(&b1), median(&ip), median(&bwn), median(&av));
    let envpool = envpool_skipped
        .is_none()
        .then(|| (median(&bep), median(&ep)));

    // A no-op STEP reply with a [4] f32 observation is 96 bytes on the wire.
    let small_bytes = 96usize;
    let big_bytes = 100 * 1024usize;
    say("no-op round trip, small payload, bridge");
    let lat_small = bridge_latency(r#"{"obs_shape": [4]}"#, iters)?;
    say("no-op round trip, small payload, Pipe");
    let iters_s = iters.to_string();
    let pipe_small = peer(&[
        "pipe",
        "--bytes",
        &small_bytes.to_string(),
        "--iters",
        &iters_s,
    ])?;
    say("no-op round trip, 100 KB u8 observation, bridge");
    let lat_big = bridge_latency(
        &format!(r#"{{"obs_shape": [{big_bytes}], "obs_dtype": "uint8"}}"#),
        iters,
    )?;
    say("no-op round trip, 100 KB payload, Pipe");
    let pipe_big = peer(&[
        "pipe",
        "--bytes",
        &big_bytes.to_string(),
        "--iters",
        &iters_s,
    ])?;

    let r1 = bridge1 / inproc;
    let r_async = bridge_wn / asyncv;
    let r_inproc = bridge_wn / inproc;
    let lat_ratio_small = num(&pipe_small, "p50_us")? / num(&lat_small, "p50_us")?;
    let lat_ratio_big = num(&pipe_big, "p50_us")? / num(&lat_big, "p50_us")?;

    let mut t = Table::new(&[
        "measurement",
        "anneal bridge",
        "peer",
        "peer value",
        "ratio",
        "target",
    ]);
    let f0 = |x: f64| format!("{x:.0}");
    let mark =
        |r: f64, target: f64| format!("≥ {target}× {}", if r >= target { "met" } else { "MISSED" });
    t.row(vec![
        format!("{label} steps/s, 1 env"),
        f0(bridge1),
        "in-process gymnasium loop".into(),
        f0(inproc),
        format!("{r1:.2}×"),
        mark(r1, 0.95),
    ]);
    t.row(vec![
        format!("{label} steps/s, {w}×{n} envs"),
        f0(bridge_wn),
        format!("AsyncVectorEnv({})", w * n),
        f0(asyncv),
        format!("{r_async:.2}×"),
        mark(r_async, 2.5),
    ]);
    t.row(vec![
        format!("{label} steps/s, {w}×{n} envs"),
        f0(bridge_wn),
        "in-process gymnasium loop".into(),
        f0(inproc),
        format!("{r_inproc:.2}×"),
        mark(r_inproc, 1.5),
    ]);
    if let Some((bridge_ep, own)) = envpool {
        let (r_in, r_own, r_own_in) = (bridge_ep / inproc, bridge_ep / own, own / inproc);
        let what = format!("{label} steps/s, {w}×{n} envs, EnvPool engine");
        t.row(vec![
            what.clone(),
            f0(bridge_ep),
            "in-process gymnasium loop".into(),
            f0(inproc),
            format!("{r_in:.2}×"),
            mark(r_in, 2.0),
        ]);
        t.row(vec![
            what,
            f0(bridge_ep),
            format!("EnvPool's own loop ({} envs, {ep_threads} threads)", w * n),
            f0(own),
            format!("{r_own:.2}×"),
            mark(r_own, 0.9),
        ]);
        t.row(vec![
            format!(
                "EnvPool's own loop steps/s ({} envs, {ep_threads} threads)",
                w * n
            ),
            f0(own),
            "in-process gymnasium loop".into(),
            f0(inproc),
            format!("{r_own_in:.2}×"),
            "-".into(),
        ]);
    }
    let us = |v: &Value| {
        format!(
            "{:.1} / {:.1}",
            num(v, "p50_us").unwrap_or(f64::NAN),
            num(v, "p99_us").unwrap_or(f64::NAN)
        )
    };
    t.row(vec![
        "no-op round trip p50 / p99 µs, small".into(),
        us(&lat_small),
        format!("multiprocessing Pipe, {small_bytes} B"),
        us(&pipe_small),
        format!("{lat_ratio_small:.1}× faster"),
        mark(lat_ratio_small, 10.0),
    ]);
    t.row(vec![
        "no-op round trip p50 / p99 µs, 100 KB u8 obs".into(),
        us(&lat_big),
        format!("multiprocessing Pipe, {big_bytes} B"),
        us(&pipe_big),
        format!("{lat_ratio_big:.1}× faster"),
        "-".into(),
    ]);
    let m = machine::machine();
    outln!(
        out,
        "machine: {} ({} cores, {:.1} GiB)\n",
        m["cpu"].as_str().unwrap_or("?"),
        m["cores"],
        m["memory_gib"].as_f64().unwrap_or(0.0)
    );
    if let Some(kw) = &setup.kwargs {
        outln!(out, "env kwargs (both sides): {kw}");
    }
    if setup.stack > 0 {
        outln!(
            out,
            "frame stacks of {}: Rust-side FrameStacker over the bridge's 84×84 u8 frames (in the timed loop); FrameStackObservation({}) in the peers",
            setup.stack, setup.stack
        );
    }
    outln!(out, "{}", t.render());
    if let Some(why) = &envpool_skipped {
        outln!(out, "(no EnvPool rows: {why})");
    }
    outln!(
        out,
        "(throughput: median of {rounds} interleaved round(s); latency: {iters} round trips)"
    );

    let doc = json!({
        "benchmark": "env",
        "machine": m,
        "env": env,
        "env_kwargs": setup.kwargs.as_deref().map(serde_json::from_str::<Value>).transpose()?,
        "preprocess": a.preprocess,
        "frame_stack": setup.stack,
        "workers": w,
        "envs_per_worker": n,
        "steps": steps,
        "iters": iters,
        "quick": a.quick,
        "rounds": rounds,
        "per_round": {
            "bridge_1env_steps_per_s": b1,
            "inprocess_1env_steps_per_s": ip,
            "bridge_vec_steps_per_s": bwn,
            "async_vector_env_steps_per_s": av,
            "bridge_envpool_vec_steps_per_s": bep,
            "envpool_own_loop_steps_per_s": ep,
        },
        "figures": {
            "bridge_1env_steps_per_s": bridge1,
            "inprocess_1env_steps_per_s": inproc,
            "bridge_vec_steps_per_s": bridge_wn,
            "async_vector_env_steps_per_s": asyncv,
            "bridge_noop_small": lat_small,
            "pipe_small": pipe_small,
            "bridge_noop_100kb_u8": lat_big,
            "pipe_100kb": pipe_big,
            "bridge_envpool_vec_steps_per_s": envpool.map(|e| e.0),
            "envpool_own_loop_steps_per_s": envpool.map(|e| e.1),
            "envpool_threads": ep_threads,
        },
        "envpool_skipped": envpool_skipped,
        "ratios": {
            "bridge_1env_vs_inprocess": r1,
            "bridge_vec_vs_async_vector_env": r_async,
            "bridge_vec_vs_inprocess": r_inproc,
            "pipe_p50_over_bridge_p50_small": lat_ratio_small,
            "pipe_p50_over_bridge_p50_100kb": lat_ratio_big,
            "bridge_envpool_vec_vs_inprocess": envpool.map(|e| e.0 / inproc),
            "bridge_envpool_vec_vs_envpool_own_loop": envpool.map(|e| e.0 / e.1),
        },
    });
    let doc = crate::with_fingerprint(doc);
    if let Some(path) = &a.json {
        crate::write_json(path, &doc)?;
        outln!(out, "\nwrote {}", path.display());
    }
    Ok(doc)
}

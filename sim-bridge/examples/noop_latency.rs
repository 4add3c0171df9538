//! Round-trip latency of a no-op step through the bridge: `cargo run --release --example
//! noop_latency -- [ITERS] [OBS_BYTES]`. A quick probe for tuning the wait policy; the
//! benchmark with its peers is `anneal bench env`.
use sim_bridge::{Actions, PoolConfig, VecEnv};
use std::time::Instant;

fn main() -> Result<(), sim_bridge::BridgeError> {
    let mut args = std::env::args().skip(1);
    let iters: usize = args.next().map_or(20_000, |s| s.parse().expect("ITERS"));
    let bytes: usize = args.next().map_or(0, |s| s.parse().expect("OBS_BYTES"));
    let kwargs = if bytes == 0 {
        r#"{"obs_shape": [4]}"#.to_string()
    } else {
        format!(r#"{{"obs_shape": [{bytes}], "obs_dtype": "uint8"}}"#)
    };
    let mut pool = VecEnv::start(PoolConfig::new("anneal/Noop-v0").env_kwargs(kwargs))?;
    pool.reset(&[None])?;
    let mut t = Vec::with_capacity(iters);
    for i in 0..iters + iters / 10 {
        let t0 = Instant::now();
        pool.step(Actions::Box(&[0.0]))?;
        if i >= iters / 10 {
            t.push(t0.elapsed().as_secs_f64() * 1e6);
        }
    }
    t.sort_by(f64::total_cmp);
    let q = |q: f64| t[((t.len() - 1) as f64 * q) as usize];
    println!(
        "p10 {:.2} p50 {:.2} p90 {:.2} p99 {:.2} µs",
        q(0.1),
        q(0.5),
        q(0.9),
        q(0.99)
    );
    Ok(())
}

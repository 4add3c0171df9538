//! Probe: forward + backward + Adam of the Nature CNN at batch 32 on burn-flex.
use anneal_learners::discrete::cnn::{frames_tensor, NatureCnn, OBS_LEN};
use burn::optim::{AdamConfig, GradientsParams};
use burn::prelude::*;
use std::time::Instant;
fn main() {
    let dev = Device::flex().autodiff();
    let b: usize = std::env::args()
        .nth(1)
        .map(|s| s.parse().unwrap())
        .unwrap_or(32);
    let mut net = NatureCnn::init(6, 0, &dev);
    let mut opt = AdamConfig::new().init();
    let frames: Vec<u8> = (0..b * OBS_LEN).map(|i| (i * 7 % 251) as u8).collect();
    let mut times = Vec::new();
    let mut adam = Vec::new();
    for _ in 0..40 {
        let t = Instant::now();
        let x = frames_tensor(&frames, &dev);
        let q = net.forward(x);
        let loss = q.powi_scalar(2).mean();
        let mut g = loss.backward();
        let gp = GradientsParams::from_module(&mut g, &net);
        let ta = Instant::now();
        net = opt.step(1e-4, net, gp);
        let _ = net.out.b.val().into_data();
        adam.push(ta.elapsed().as_secs_f64() * 1e3);
        times.push(t.elapsed().as_secs_f64() * 1e3);
    }
    let mut tail = times[5..].to_vec();
    tail.sort_by(f64::total_cmp);
    let mut at = adam[5..].to_vec();
    at.sort_by(f64::total_cmp);
    println!(
        "Adam (with its read-back), median: {:.1} ms",
        at[at.len() / 2]
    );
    println!(
        "forward+backward+Adam, median of {}: {:.1} ms",
        tail.len(),
        tail[tail.len() / 2]
    );
    let t = Instant::now();
    let x = frames_tensor(&frames, &Device::flex());
    let _ = net.valid().forward(x).into_data();
    println!("forward only: {:.1} ms", t.elapsed().as_secs_f64() * 1e3);
}

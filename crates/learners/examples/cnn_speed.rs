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
    for it in 0..12 {
        let t = Instant::now();
        let x = frames_tensor(&frames, &dev);
        let q = net.forward(x);
        let loss = q.powi_scalar(2).mean();
        let mut g = loss.backward();
        let gp = GradientsParams::from_module(&mut g, &net);
        net = opt.step(1e-4, net, gp);
        println!("iter {it}: {:.1} ms", t.elapsed().as_secs_f64() * 1e3);
    }
    let t = Instant::now();
    let x = frames_tensor(&frames, &Device::flex());
    let _ = net.valid().forward(x).into_data();
    println!("forward only: {:.1} ms", t.elapsed().as_secs_f64() * 1e3);
}

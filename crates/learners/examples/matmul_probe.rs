//! Times the critic ensemble's matmul shapes on the Flex backend (diagnostics for `anneal bench train`).
use burn::prelude::*;
use std::time::Instant;

fn time(label: &str, f: impl Fn() -> Tensor<3>, flops: f64) {
    for _ in 0..5 {
        let _ = f().into_data();
    }
    let n = 200;
    let t = Instant::now();
    for _ in 0..n {
        let _ = f().into_data();
    }
    let s = t.elapsed().as_secs_f64() / n as f64;
    println!(
        "{label:<40} {:>8.1} µs {:>8.1} GFLOP/s",
        s * 1e6,
        flops / s / 1e9
    );
}

fn main() {
    let d = Device::flex();
    let k = 4;
    for (b, i, o) in [
        (100usize, 14usize, 400usize),
        (100, 400, 300),
        (100, 300, 1),
    ] {
        let x = Tensor::<3>::random([k, b, i], burn::tensor::Distribution::Default, &d);
        let w = Tensor::<3>::random([k, i, o], burn::tensor::Distribution::Default, &d);
        let fl = 2.0 * (k * b * i * o) as f64;
        time(
            &format!("fwd  [{k},{b},{i}]x[{k},{i},{o}]"),
            || x.clone().matmul(w.clone()),
            fl,
        );
        let dy = Tensor::<3>::random([k, b, o], burn::tensor::Distribution::Default, &d);
        time(
            &format!("dW   xT·dy [{k},{i},{b}]x[{k},{b},{o}]"),
            || x.clone().swap_dims(1, 2).matmul(dy.clone()),
            fl,
        );
        time(
            &format!("dX   dy·wT [{k},{b},{o}]x[{k},{o},{i}]"),
            || dy.clone().matmul(w.clone().swap_dims(1, 2)),
            fl,
        );
    }
}

//! The cost of one softmax batch of 256 on MovieLens-100K's shape (943 users, 1,682 movies,
//! dim 32) and of its parts: `cargo run --release -p anneal-recsys --example batch_cost`.
use anneal_recsys::policy::{Adagrad, SoftmaxPolicy, Workspace};
use anneal_recsys::*;
use rand::{Rng, SeedableRng};
fn main() {
    let (nu, ni) = (943usize, 1682usize);
    let cat = Catalog::ids_only(nu, ni);
    let mut rng = rand::rngs::StdRng::seed_from_u64(0);
    let mut pol = SoftmaxPolicy::new(&cat, 32, 0.05, &mut rng);
    let batch: Vec<Sample> = (0..256)
        .map(|_| Sample {
            user: rng.random_range(0..nu as u32),
            action: rng.random_range(0..ni as u32),
            reward: 1.0,
            beta: 0.001,
        })
        .collect();
    let lb = pol.log_probs(&cat, &(0..nu as u32).collect::<Vec<_>>());
    let mut ws = Workspace::default();
    let mut g = pol.zero_grads();
    let mut opt = Adagrad::new(&pol, 0.05, 0.0);
    for m in Method::ALL {
        let t = std::time::Instant::now();
        for _ in 0..100 {
            pol.batch_grad(&cat, &batch, m, 0.5, Some(&lb), &mut ws, &mut g);
        }
        let a = t.elapsed().as_secs_f64() * 10.0;
        let t = std::time::Instant::now();
        for _ in 0..100 {
            opt.step(&mut pol, &g);
        }
        println!(
            "{}: grad {a:.2} ms, adagrad {:.3} ms",
            m.name(),
            t.elapsed().as_secs_f64() * 10.0
        );
    }
    let users: Vec<u32> = batch.iter().map(|s| s.user).collect();
    let t = std::time::Instant::now();
    for _ in 0..100 {
        std::hint::black_box(pol.logits(&cat, &users));
    }
    println!("logits only {:.2} ms", t.elapsed().as_secs_f64() * 10.0);
    let z = pol.logits(&cat, &users);
    let mut out = vec![0.0; ni];
    let t = std::time::Instant::now();
    for _ in 0..100 {
        for r in z.chunks_exact(ni) {
            anneal_recsys::objective::log_softmax(r, &mut out);
        }
    }
    println!(
        "log_softmax rows {:.2} ms",
        t.elapsed().as_secs_f64() * 10.0
    );
    use anneal_recsys::kernels;
    let mut et = Vec::new();
    let t = std::time::Instant::now();
    for _ in 0..100 {
        pol.item_embeddings_t(&cat, &mut et);
    }
    println!(
        "item_embeddings_t {:.3} ms",
        t.elapsed().as_secs_f64() * 10.0
    );
    let mut u = Vec::new();
    pol.user_embeddings(&cat, &users, &mut u);
    let mut z2 = vec![0.0; 256 * ni];
    let t = std::time::Instant::now();
    for _ in 0..100 {
        kernels::logits(&u, &et, &pol.bias, 32, &mut z2);
    }
    println!("kernels::logits {:.3} ms", t.elapsed().as_secs_f64() * 10.0);
    let mut p = vec![0.0; ni];
    let t = std::time::Instant::now();
    for _ in 0..100 {
        for r in z.chunks_exact(ni) {
            kernels::softmax_row(r, &mut out, &mut p);
        }
    }
    println!(
        "softmax_row rows {:.3} ms",
        t.elapsed().as_secs_f64() * 10.0
    );
    let mut du = vec![0.0; 256 * 32];
    let t = std::time::Instant::now();
    for _ in 0..100 {
        kernels::grad_users(&z, &et, ni, 32, &mut du);
    }
    println!("grad_users {:.3} ms", t.elapsed().as_secs_f64() * 10.0);
    let mut det = vec![0.0; 32 * ni];
    let t = std::time::Instant::now();
    for _ in 0..100 {
        kernels::grad_items(&z, &u, ni, 32, &mut det);
    }
    println!("grad_items {:.3} ms", t.elapsed().as_secs_f64() * 10.0);
}

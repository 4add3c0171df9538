//! The Nature-DQN convolutional network (Mnih et al. 2015), the architecture of discrete BCQ
//! (appendix C.3.1) used here for every Atari network: the Q-networks, the policy π, the
//! behavior model β and the online DQN that makes the data.
//!
//! Input `[B, 4, 84, 84]` u8 frames scaled to [0, 1]; conv 8×8/4 → 32, conv 4×4/2 → 64,
//! conv 3×3/1 → 64 (ReLU), flatten 3136, dense 512 (ReLU), dense `outputs`. Initialisation is
//! PyTorch's default for `nn.Conv2d` / `nn.Linear` (`U(−1/√fan_in, 1/√fan_in)`), drawn from our
//! own seeded RNG so that a run is a function of its seed.

use crate::models::Dense;
use burn::module::{Module, Param};
use burn::nn::conv::Conv2d;
use burn::nn::PaddingConfig2d;
use burn::prelude::*;
use rand::{Rng, SeedableRng};

/// Frames per observation (the stack).
pub const STACK: usize = 4;
/// Side of a preprocessed frame.
pub const SIDE: usize = 84;
/// Bytes of one stacked observation.
pub const OBS_LEN: usize = STACK * SIDE * SIDE;
/// Width of the flattened convolution output (64 × 7 × 7).
pub const CONV_OUT: usize = 64 * 7 * 7;

fn conv(
    rng: &mut rand::rngs::StdRng,
    cin: usize,
    cout: usize,
    k: usize,
    stride: usize,
    device: &Device,
) -> Conv2d {
    let fan_in = cin * k * k;
    let bound = 1.0 / (fan_in as f32).sqrt();
    let w: Vec<f32> = (0..cout * fan_in)
        .map(|_| rng.random_range(-bound..bound))
        .collect();
    let b: Vec<f32> = (0..cout).map(|_| rng.random_range(-bound..bound)).collect();
    let mut c = burn::nn::conv::Conv2dConfig::new([cin, cout], [k, k])
        .with_stride([stride, stride])
        .with_padding(PaddingConfig2d::Valid)
        .init(device);
    c.weight = Param::from_tensor(Tensor::from_data(
        TensorData::new(w, [cout, cin, k, k]),
        device,
    ));
    c.bias = Some(Param::from_tensor(Tensor::from_data(
        TensorData::new(b, [cout]),
        device,
    )));
    c
}

/// The convolutional torso: `[B, 4, 84, 84]` → `[B, 3136]`.
#[derive(Module, Debug)]
pub struct Torso {
    pub c1: Conv2d,
    pub c2: Conv2d,
    pub c3: Conv2d,
}

impl Torso {
    pub fn init(rng: &mut rand::rngs::StdRng, device: &Device) -> Self {
        Torso {
            c1: conv(rng, STACK, 32, 8, 4, device),
            c2: conv(rng, 32, 64, 4, 2, device),
            c3: conv(rng, 64, 64, 3, 1, device),
        }
    }
    pub fn forward(&self, x: Tensor<4>) -> Tensor<2> {
        use burn::tensor::activation::relu;
        let h = relu(self.c1.forward(x));
        let h = relu(self.c2.forward(h));
        let h = relu(self.c3.forward(h));
        let b = h.dims()[0];
        h.reshape([b, CONV_OUT])
    }
}

/// Torso + dense 512 + dense `outputs` (Q-values or logits).
#[derive(Module, Debug)]
pub struct NatureCnn {
    pub torso: Torso,
    pub fc: Dense,
    pub out: Dense,
}

impl NatureCnn {
    pub fn init(outputs: usize, seed: u64, device: &Device) -> Self {
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let net = NatureCnn {
            torso: Torso::init(&mut rng, device),
            fc: Dense::init(&mut rng, CONV_OUT, 512, device),
            out: Dense::init(&mut rng, 512, outputs, device),
        };
        crate::models::stable_ids(net, seed)
    }

    /// `[B, outputs]` for stacked frames `[B, 4, 84, 84]` already scaled to [0, 1].
    pub fn forward(&self, x: Tensor<4>) -> Tensor<2> {
        let h = burn::tensor::activation::relu(self.fc.forward(self.torso.forward(x)));
        self.out.forward(h)
    }
}

/// u8 frames `[B × 4 × 84 × 84]` (row-major) → a `[B, 4, 84, 84]` tensor in [0, 1].
pub fn frames_tensor(frames: &[u8], device: &Device) -> Tensor<4> {
    assert_eq!(frames.len() % OBS_LEN, 0, "frames are not whole stacks");
    let b = frames.len() / OBS_LEN;
    let v: Vec<f32> = frames.iter().map(|&x| x as f32 * (1.0 / 255.0)).collect();
    Tensor::from_data(TensorData::new(v, [b, STACK, SIDE, SIDE]), device)
}

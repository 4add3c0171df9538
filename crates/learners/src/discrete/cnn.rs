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
    /// `[B, 3136]` for the network input of [`frames_tensor`] (conv1's im2col of the frame
    /// stacks). The same function as `Conv2d::forward` three times with a ReLU after each
    /// (`Self::forward_conv2d`, the reference the tests compare it to), with every layer as
    /// one matmul on channels-last rows: the first on the im2col matrix that every network of
    /// an update shares, the next two on a row gather of the layer below ([`conv_rows`]).
    /// burn's convolution lays out its input anew in each call and computes its weight
    /// gradient as a convolution of unusual shape, which on the CPU backends cost more than
    /// the matmul. The parameters are the `Conv2d` modules' own, so records and checkpoints
    /// are unchanged.
    pub fn forward(&self, x: Tensor<2>) -> Tensor<2> {
        use burn::tensor::activation::relu;
        let rows = x.dims()[0];
        let b = rows / (C1_SIDE * C1_SIDE);
        let wt = self.c1.weight.val(); // [32, 4, 8, 8]
        let [cout, cin, k, _] = wt.dims();
        let mut z = x.matmul(wt.reshape([cout, cin * k * k]).transpose()); // [B·400, 32]
        if let Some(bias) = &self.c1.bias {
            z = z + bias.val().unsqueeze::<2>();
        }
        // Channels-last rows `(b, y, x)` × channels: each next convolution is a row gather
        // (its im2col, columns `(ky, kx, c)`) and one matmul, and stays channels-last.
        let h = relu(z);
        let h = relu(conv_rows(h, &self.c2, b, C1_SIDE, C2_SIDE, 4, 2));
        let h = relu(conv_rows(h, &self.c3, b, C2_SIDE, C3_SIDE, 3, 1));
        // `[B·49, 64]` channels-last → the flatten order of NCHW `(c, y, x)`.
        h.reshape([b, C3_SIDE * C3_SIDE, 64])
            .swap_dims(1, 2)
            .reshape([b, CONV_OUT])
    }

    /// The reference: burn's `Conv2d::forward` on every layer, for frames `[B, 4, 84, 84]`
    /// scaled to [0, 1] ([`frames_nchw`]).
    pub fn forward_conv2d(&self, x: Tensor<4>) -> Tensor<2> {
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

    /// `[B, outputs]` for the network input of [`frames_tensor`].
    pub fn forward(&self, x: Tensor<2>) -> Tensor<2> {
        let h = burn::tensor::activation::relu(self.fc.forward(self.torso.forward(x)));
        self.out.forward(h)
    }
}

/// Side of the first convolution's output (84 → 20 with kernel 8, stride 4).
pub const C1_SIDE: usize = 20;
/// Sides of the second (20 → 9, kernel 4, stride 2) and third (9 → 7, kernel 3) outputs.
const C2_SIDE: usize = 9;
const C3_SIDE: usize = 7;

/// A valid convolution on channels-last rows: `h` is `[B·side_in², cin]` with row
/// `(b, y, x)`; the result is `[B·side_out², cout]` with row `(b, oy, ox)`, the same function
/// as `conv.forward` on the NCHW layout. The im2col is one row gather, row `(b, oy, ox, ky, kx)`
/// = `h[(b, stride·oy + ky, stride·ox + kx)]`, so its backward is one scatter-add.
fn conv_rows(
    h: Tensor<2>,
    conv: &Conv2d,
    b: usize,
    side_in: usize,
    side_out: usize,
    k: usize,
    stride: usize,
) -> Tensor<2> {
    let cin = h.dims()[1];
    let mut idx = Vec::with_capacity(b * side_out * side_out * k * k);
    for bi in 0..b {
        for oy in 0..side_out {
            for ox in 0..side_out {
                for ky in 0..k {
                    for kx in 0..k {
                        let y = stride * oy + ky;
                        let x = stride * ox + kx;
                        idx.push(((bi * side_in + y) * side_in + x) as i64);
                    }
                }
            }
        }
    }
    let n = idx.len();
    let device = h.device();
    let idx = Tensor::<1, Int>::from_data(TensorData::new(idx, [n]), &device);
    let cols = h
        .select(0, idx)
        .reshape([b * side_out * side_out, k * k * cin]);
    let w = conv.weight.val(); // [cout, cin, k, k]
    let cout = w.dims()[0];
    let w = w
        .permute([0, 2, 3, 1])
        .reshape([cout, k * k * cin])
        .transpose();
    let mut z = cols.matmul(w);
    if let Some(bias) = &conv.bias {
        z = z + bias.val().unsqueeze::<2>();
    }
    z
}
/// Kernel and stride of the first convolution.
const C1_K: usize = 8;
const C1_STRIDE: usize = 4;
/// Columns of the network input: one 8 × 8 patch of each of the 4 frames.
pub const C1_COLS: usize = STACK * C1_K * C1_K;

/// The network input for u8 frames `[B × 4 × 84 × 84]` (row-major): the first convolution's
/// im2col of the frames scaled to [0, 1], `[B·20·20, 256]`, row `(b, oy, ox)`, column
/// `(c, ky, kx)` = `frames[b, c, 4 oy + ky, 4 ox + kx] / 255` (the order of a `Conv2d` weight
/// `[32, 4, 8, 8]` flattened). Built once per batch and shared by every network that reads it.
pub fn frames_tensor(frames: &[u8], device: &Device) -> Tensor<2> {
    assert_eq!(frames.len() % OBS_LEN, 0, "frames are not whole stacks");
    let b = frames.len() / OBS_LEN;
    let rows = b * C1_SIDE * C1_SIDE;
    let mut v = vec![0f32; rows * C1_COLS];
    let scale = 1.0 / 255.0;
    for (bi, stack) in frames.chunks_exact(OBS_LEN).enumerate() {
        for oy in 0..C1_SIDE {
            for ox in 0..C1_SIDE {
                let row = &mut v[((bi * C1_SIDE + oy) * C1_SIDE + ox) * C1_COLS..][..C1_COLS];
                for c in 0..STACK {
                    for ky in 0..C1_K {
                        let src = c * SIDE * SIDE + (C1_STRIDE * oy + ky) * SIDE + C1_STRIDE * ox;
                        let dst = &mut row[(c * C1_K + ky) * C1_K..][..C1_K];
                        for (d, &x) in dst.iter_mut().zip(&stack[src..src + C1_K]) {
                            *d = x as f32 * scale;
                        }
                    }
                }
            }
        }
    }
    Tensor::from_data(TensorData::new(v, [rows, C1_COLS]), device)
}

/// u8 frames `[B × 4 × 84 × 84]` (row-major) → a `[B, 4, 84, 84]` tensor in [0, 1], the input
/// of [`Torso::forward_conv2d`].
pub fn frames_nchw(frames: &[u8], device: &Device) -> Tensor<4> {
    assert_eq!(frames.len() % OBS_LEN, 0, "frames are not whole stacks");
    let b = frames.len() / OBS_LEN;
    let v: Vec<f32> = frames.iter().map(|&x| x as f32 * (1.0 / 255.0)).collect();
    Tensor::from_data(TensorData::new(v, [b, STACK, SIDE, SIDE]), device)
}

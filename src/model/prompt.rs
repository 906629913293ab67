//! LifelongPR's prompt module (Zou et al., T-ITS 2026, their `QFormer.py`; LIFELONGPR.md §4):
//! a small network on the raw cloud whose per-point output is added at the backbone's input
//! seam ([`super::Backbone::forward_with_prompt`]), so that a new environment can shift what a
//! backbone sees without changing the backbone.
//!
//! Per point Linear 3→128 → ReLU → Linear 128→8; 64 learnt query tokens of width 8; two
//! blocks of [self-attention among the queries, then the points attending to the queries],
//! each attention 4 heads on 8 channels followed by an MLP [16→16→8] (InstanceNorm, ReLU) on
//! [x ‖ message] added residually; a shared per-point FFN 8→64→8 (ReLU, dropout 0.5) with a
//! residual; per point Linear 8→64 → ReLU → Linear 64→width. About 6.6 k parameters.

use crate::ops::attention::attention;
use burn::module::{Module, Param};
use burn::nn::attention::{MultiHeadAttention, MultiHeadAttentionConfig};
use burn::nn::{
    Dropout, DropoutConfig, Initializer, InstanceNorm, InstanceNormConfig, Linear, LinearConfig,
};
use burn::tensor::activation::relu;
use burn::tensor::{Device, Tensor};

const WIDTH: usize = 8;
const HIDDEN: usize = 128;
const QUERIES: usize = 64;
const HEADS: usize = 4;
const BLOCKS: usize = 2;
const FFN: usize = 64;
/// Dropout in the shared FFN, LifelongPR's.
pub const DROPOUT: f64 = 0.5;

/// Attention from `x` to `source`, then an MLP on [x ‖ message] added to x.
#[derive(Module, Debug)]
struct Propagation {
    attention: MultiHeadAttention,
    mlp_in: Linear,
    norm: InstanceNorm,
    mlp_out: Linear,
}

impl Propagation {
    fn new(device: &Device) -> Self {
        Propagation {
            attention: MultiHeadAttentionConfig::new(WIDTH, HEADS)
                .with_dropout(0.0)
                .init(device),
            mlp_in: LinearConfig::new(2 * WIDTH, 2 * WIDTH).init(device),
            norm: InstanceNormConfig::new(2 * WIDTH)
                .with_affine(false)
                .init(device),
            mlp_out: LinearConfig::new(2 * WIDTH, WIDTH).init(device),
        }
    }

    /// x [B, L, 8], source [B, S, 8] → [B, L, 8].
    fn forward(&self, x: Tensor<3>, source: Tensor<3>) -> Tensor<3> {
        let message = attend(&self.attention, x.clone(), source);
        let h = self
            .mlp_in
            .forward(Tensor::cat(vec![x.clone(), message], 2));
        // InstanceNorm over each channel along the sequence: [B, C, L].
        let h = relu(self.norm.forward(h.swap_dims(1, 2)).swap_dims(1, 2));
        x + self.mlp_out.forward(h)
    }
}

/// The context of `mha` with queries from `x` [B, L, 8] and keys and values from `source`
/// [B, S, 8]: what `MultiHeadAttention::forward` computes without masks (the prompt's
/// attention has no dropout), its core as one fused operation ([`attention`]).
fn attend(mha: &MultiHeadAttention, x: Tensor<3>, source: Tensor<3>) -> Tensor<3> {
    debug_assert_eq!(mha.dropout.prob, 0.0, "attend applies no attention dropout");
    let [b, l, d_model] = x.dims();
    let heads = |t: Tensor<3>, linear: &Linear| {
        let [b, n, _] = t.dims();
        linear
            .forward(t)
            .reshape([b, n, mha.n_heads, mha.d_k])
            .swap_dims(1, 2)
    };
    let q = heads(x, &mha.query);
    let k = heads(source.clone(), &mha.key);
    let v = heads(source, &mha.value);
    let context = attention(q, k, v).swap_dims(1, 2).reshape([b, l, d_model]);
    mha.output.forward(context)
}

#[derive(Module, Debug)]
struct Block {
    among_queries: Propagation,
    points_to_queries: Propagation,
}

#[derive(Module, Debug)]
pub struct Prompt {
    embed_in: Linear,
    embed_out: Linear,
    queries: Param<Tensor<2>>,
    blocks: Vec<Block>,
    ffn_in: Linear,
    ffn_out: Linear,
    dropout: Dropout,
    out_in: Linear,
    out: Linear,
}

impl Prompt {
    /// A prompt of `width` values per point (the backbone's seam says how many).
    pub fn new(width: usize, device: &Device) -> Prompt {
        Prompt {
            embed_in: LinearConfig::new(3, HIDDEN).init(device),
            embed_out: LinearConfig::new(HIDDEN, WIDTH).init(device),
            queries: Initializer::Normal {
                mean: 0.0,
                std: 1.0,
            }
            .init([QUERIES, WIDTH], device),
            blocks: (0..BLOCKS)
                .map(|_| Block {
                    among_queries: Propagation::new(device),
                    points_to_queries: Propagation::new(device),
                })
                .collect(),
            ffn_in: LinearConfig::new(WIDTH, FFN).init(device),
            ffn_out: LinearConfig::new(FFN, WIDTH).init(device),
            dropout: DropoutConfig::new(DROPOUT).init(),
            out_in: LinearConfig::new(WIDTH, FFN).init(device),
            out: LinearConfig::new(FFN, width).init(device),
        }
    }

    /// The same prompt with dropout `p` in its FFN (LifelongPR's is 0.5). At 0 a training step
    /// is deterministic, so backends can be compared; above it each backend draws its own masks.
    pub fn with_dropout(mut self, p: f64) -> Prompt {
        self.dropout = DropoutConfig::new(p).init();
        self
    }

    /// Values per point this prompt adds.
    pub fn width(&self) -> usize {
        self.out.weight.dims()[1]
    }

    /// Clouds [B, N, 3] → the per-point prompt [B, N, width].
    pub fn forward(&self, clouds: Tensor<3>) -> Tensor<3> {
        let [b, _, _] = clouds.dims();
        let mut points = self.embed_out.forward(relu(self.embed_in.forward(clouds)));
        let mut queries = self.queries.val().unsqueeze_dim::<3>(0).repeat_dim(0, b);
        for block in &self.blocks {
            queries = block.among_queries.forward(queries.clone(), queries);
            points = block.points_to_queries.forward(points, queries.clone());
        }
        let ffn = self.ffn_out.forward(
            self.dropout
                .forward(relu(self.ffn_in.forward(points.clone()))),
        );
        let points = points + ffn;
        self.out.forward(relu(self.out_in.forward(points)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::Network;
    use burn::tensor::Distribution;

    #[test]
    fn has_the_released_size_and_shape() {
        let device = Device::flex();
        // 6,577 parameters at width 1 (MinkLoc3D), 6,707 at width 3: "about 6.6 k".
        assert_eq!(Prompt::new(1, &device).num_params(), 6_577);
        let p = Prompt::new(3, &device);
        assert_eq!(p.num_params(), 6_707);
        let clouds = Tensor::<3>::random([2, 50, 3], Distribution::Uniform(-1.0, 1.0), &device);
        assert_eq!(p.valid().forward(clouds).dims(), [2, 50, 3]);
        assert_eq!(p.width(), 3);
    }

    /// The prompt's attention gives `MultiHeadAttention::forward`'s context and gradients,
    /// through the fused core on flex.
    #[test]
    fn attend_equals_multi_head_attention() {
        use crate::ops::flex_op::test_tensors::{assert_fused_equals_composed, vector};
        use burn::nn::attention::MhaInput;
        let device = Device::flex().autodiff();
        device.seed(3);
        let mha = MultiHeadAttentionConfig::new(WIDTH, HEADS)
            .with_dropout(0.0)
            .init(&device);
        let x = Tensor::<3>::random([3, 40, WIDTH], Distribution::Normal(0.0, 1.0), &device)
            .require_grad();
        let source = Tensor::<3>::random([3, 9, WIDTH], Distribution::Normal(0.0, 1.0), &device)
            .require_grad();
        let r = Tensor::<3>::random([3, 40, WIDTH], Distribution::Normal(0.0, 1.0), &device);
        let fused = attend(&mha, x.clone(), source.clone());
        let plain = mha
            .forward(MhaInput::new(x.clone(), source.clone(), source.clone()))
            .context;
        let grads = [fused.clone(), plain.clone()].map(|t| (t * r.clone()).sum().backward());
        assert_fused_equals_composed(&vector(fused.inner()), &vector(plain.inner()), "context");
        for (name, t) in [("x", &x), ("source", &source)] {
            assert_fused_equals_composed(
                &vector(t.grad(&grads[0]).unwrap()),
                &vector(t.grad(&grads[1]).unwrap()),
                name,
            );
        }
        let weight = |g| vector(mha.query.weight.grad(g).unwrap());
        assert_fused_equals_composed(&weight(&grads[0]), &weight(&grads[1]), "query weights");
    }

    /// Every registered backbone: a zero prompt changes nothing, and a prompt's parameters
    /// receive a gradient through the backbone's seam.
    #[test]
    fn every_backbone_seam_passes_the_prompt_and_its_gradient() {
        let device = Device::flex();
        device.seed(5);
        let train = device.clone().autodiff();
        for name in ["pointnetvlad-small", "minkloc3d-small", "logg3d-small"] {
            let backbone = (crate::model::backbone(name).unwrap().build)(&train);
            let width = backbone
                .prompt_width()
                .expect("every registered backbone has a seam");
            let clouds =
                Tensor::<3>::random([2, 256, 3], Distribution::Uniform(-0.9, 0.9), &device);
            let eval = backbone.valid();
            let plain = eval.forward(clouds.clone());
            let zero = eval.forward_with_prompt(
                clouds.clone(),
                Some(Tensor::zeros([2, 256, width], &device)),
            );
            let diff = (plain.clone() - zero).abs().max().into_scalar::<f32>();
            assert!(
                diff < 1e-6,
                "{name}: a zero prompt moved the descriptor by {diff}"
            );

            let prompt = Prompt::new(width, &train);
            let x = Tensor::<3>::from_inner(clouds);
            let out = backbone.forward_with_prompt(x.clone(), Some(prompt.forward(x)));
            let weights = Tensor::<2>::random(out.dims(), Distribution::Normal(0.0, 1.0), &train);
            let grads = (out * weights).sum().backward();
            let g = prompt
                .out
                .weight
                .grad(&grads)
                .expect("the prompt's output layer has a gradient");
            assert!(
                g.abs().sum().into_scalar::<f32>() > 0.0,
                "{name}: zero gradient"
            );
            let g = prompt
                .queries
                .grad(&grads)
                .expect("the query tokens have a gradient");
            assert!(
                g.abs().sum().into_scalar::<f32>() > 0.0,
                "{name}: zero query gradient"
            );
        }
    }
}

//! The S2S-MVS network's weights (MODEL.md §5-§6): the config, the safetensors loader
//! that validates a file against the exact tensor list the config implies, the model
//! structs that hold the weights (their forward lives in `s2smvs-reference`'s
//! `network` module and in the GPU runtime), deterministic random weights for tests, and
//! the forward's multiply-adds per stage (what the benchmarks' GFLOP/s divide).

mod config;
mod header;
mod init;
mod json;
mod model;
mod names;
mod training;
mod weights;
mod work;

pub use config::{Config, ConfigError, CONFIG_KEYS, MAX_DEPTH, MAX_JSON_BYTES, MAX_WIDTH, PATCH};
pub use header::{MAX_HEADER_BYTES, MAX_RANK};
pub use init::{init_weights, SplitMix64};
pub use model::{
    expected_tensors, Attention, BasicBlock, Block, Conv2d, ConvTranspose2d, DptHead, Encoder,
    FeatureFusionBlock, Init, LayerNorm, LayerScale, Linear, Matcher, Mlp, Model, ResidualConvUnit, Resize,
    Trunk, VarBuilder,
};
pub use names::{canonical_name, is_ignored, DA2_ENCODER_PREFIX, ENCODER_PREFIX};
pub use training::{Training, TRAINING_KEY};
pub use weights::{
    bf16_to_f32, f16_to_f32, save_safetensors, save_safetensors_with_training, Weights, WeightsError,
    WeightsErrorKind,
};
pub use work::stage_multiply_adds;

/// `format` value of a weights file's metadata.
pub const FORMAT: &str = "s2s-mvs";
/// `format_version` value this crate reads and writes (MODEL.md §6).
pub const FORMAT_VERSION: &str = "1";

/// Channels of the matching features (ResNet18 layer1).
pub const MATCHER_CHANNELS: usize = 64;
/// Output channels of the head at full resolution: (x, p1, p2, p3, u) (MODEL.md §5.6).
pub const HEAD_OUT_CHANNELS: usize = 5;
/// Pixel-shuffle factor of the head: its last level is at 1/4 resolution.
pub const HEAD_SHUFFLE: usize = 4;
/// LayerNorm eps in the encoder and the trunk (MODEL.md §0).
pub const LN_EPS: f32 = 1e-6;
/// LayerNorm eps in the head.
pub const HEAD_LN_EPS: f32 = 1e-5;
/// BatchNorm eps of the matcher, folded into its convolutions at load.
pub const BN_EPS: f64 = 1e-5;
/// ImageNet normalisation of RGB in [0, 1] (encoder and matcher).
pub const IMAGE_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
pub const IMAGE_STD: [f32; 3] = [0.229, 0.224, 0.225];
/// Base frequency of the trunk's 2D RoPE (VGGT).
pub const ROPE_BASE: f64 = 100.0;
/// Position offset of the 2D RoPE: patch row/column `r` is rotated by `r + 1` (VGGT keeps
/// position 0 for its special tokens).
pub const ROPE_OFFSET: usize = 1;
/// DINOv2's `interpolate_offset`, added to the patch-grid size before dividing by `P`.
pub const POS_EMBED_OFFSET: f64 = 0.1;

/// A dense row-major f32 tensor with its PyTorch shape, on the host (the runtime's
/// `Tensor` is a GPU buffer).
#[derive(Debug, Clone, PartialEq)]
pub struct HostTensor {
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
}

impl HostTensor {
    /// Panics when `data` does not hold `shape`'s element count.
    pub fn new(shape: impl Into<Vec<usize>>, data: Vec<f32>) -> HostTensor {
        let shape = shape.into();
        assert_eq!(shape.iter().product::<usize>(), data.len(), "data does not fit shape {shape:?}");
        HostTensor { shape, data }
    }

    pub fn zeros(shape: impl Into<Vec<usize>>) -> HostTensor {
        let shape = shape.into();
        let n = shape.iter().product();
        HostTensor { shape, data: vec![0.0; n] }
    }

    pub fn numel(&self) -> usize {
        self.data.len()
    }

    /// The same data under another shape with the same element count.
    pub fn reshape(self, shape: impl Into<Vec<usize>>) -> HostTensor {
        HostTensor::new(shape, self.data)
    }

    /// The shape as a fixed-size array; panics when the rank differs.
    pub fn dims<const N: usize>(&self) -> [usize; N] {
        self.shape
            .as_slice()
            .try_into()
            .unwrap_or_else(|_| panic!("expected a rank-{N} tensor, found shape {:?}", self.shape))
    }

    /// The last dimension (1 for a scalar).
    pub fn last_dim(&self) -> usize {
        self.shape.last().copied().unwrap_or(1)
    }
}

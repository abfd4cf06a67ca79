//! The matching features (MODEL.md §3): ResNet18 stem + layer1, BatchNorm folded at load.

use super::layers::{Context, Conv, ConvFusion, Maps};
use s2smvs_kernels::network::convolution::conv_output_size;
use s2smvs_network as host;
use s2smvs_runtime::GpuError;

/// torchvision BasicBlock: `ReLU(conv2(ReLU(conv1 x)) + x)`.
pub struct BasicBlock {
    pub conv1: Conv,
    pub conv2: Conv,
}

impl BasicBlock {
    fn new(cx: &mut Context<'_, '_>, b: &host::BasicBlock) -> Result<BasicBlock, GpuError> {
        Ok(BasicBlock { conv1: Conv::new(cx, &b.conv1)?, conv2: Conv::new(cx, &b.conv2)? })
    }

    pub fn forward(&self, cx: &mut Context<'_, '_>, x: &Maps) -> Result<Maps, GpuError> {
        let y = self.conv1.forward(cx, x, ConvFusion::RELU)?;
        self.conv2.forward(cx, &y, ConvFusion::RELU.plus(x))
    }
}

pub struct Matcher {
    pub conv1: Conv,
    pub layer1: Vec<BasicBlock>,
}

impl Matcher {
    pub fn new(cx: &mut Context<'_, '_>, m: &host::Matcher) -> Result<Matcher, GpuError> {
        let layer1 = m.layer1.iter().map(|b| BasicBlock::new(cx, b)).collect::<Result<_, GpuError>>()?;
        Ok(Matcher { conv1: Conv::new(cx, &m.conv1)?, layer1 })
    }

    /// Elements of one view's largest activation for `height x width` images (what bounds
    /// the views per chunk): the input or the stem's output at half resolution.
    pub(crate) fn view_elements(&self, height: u32, width: u32) -> u64 {
        let (h, w) = self.conv1.out_size(height, width);
        (3 * height as u64 * width as u64).max(self.conv1.weights.out_channels as u64 * h as u64 * w as u64)
    }

    /// The features' `(height, width)` for `height x width` images: the stem, then the
    /// 3x3 stride-2 max pool (layer1 keeps the size).
    pub fn out_size(&self, height: u32, width: u32) -> (u32, u32) {
        let (h, w) = self.conv1.out_size(height, width);
        (conv_output_size(h, 3, 2, 1), conv_output_size(w, 3, 2, 1))
    }

    /// Normalised images `[V, 3, H, W]` → features `[V, 64, H/4, W/4]` (not yet L2-normalised).
    pub fn forward(&self, cx: &mut Context<'_, '_>, images: &Maps) -> Result<Maps, GpuError> {
        let stem = self.conv1.forward(cx, images, ConvFusion::RELU)?;
        let (h, w) = self.out_size(images.height, images.width);
        let mut x = Maps::output(cx.gpu, "matcher pooled", stem.batch, stem.channels, h, w)?;
        let (input, channels) = (&stem.tensor, stem.channels);
        cx.kernels.pool.max_pool2d(cx.gpu, cx.pass, input, stem.shape(), channels, 3, 2, 1, &x.tensor);
        for b in &self.layer1 {
            x = b.forward(cx, &x)?;
        }
        Ok(x)
    }
}

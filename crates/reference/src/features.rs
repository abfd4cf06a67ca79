/// Per-view feature maps stored pixel-major `[V, h, w, C]`: every consumer (the cost
/// volumes) reads whole feature vectors, which this layout makes contiguous.
#[derive(Debug, Clone, PartialEq)]
pub struct FeatureMaps {
    pub views: usize,
    pub width: u32,
    pub height: u32,
    pub channels: usize,
    pub data: Vec<f32>,
}

impl FeatureMaps {
    pub fn vector(&self, view: usize, x: u32, y: u32) -> &[f32] {
        let i =
            ((view * self.height as usize + y as usize) * self.width as usize + x as usize) * self.channels;
        &self.data[i..i + self.channels]
    }
}

/// Side of the square grey block that forms a classical matching feature.
pub const NCC_BLOCK: u32 = 8;
/// Blocks whose norm after mean removal is below this give the zero vector.
pub const NCC_FLAT_NORM: f64 = 1e-6;

/// Grey value `0.299 R + 0.587 G + 0.114 B` of planar RGB images `[V, 3, H, W]`.
pub fn grey(images: &[f32], view: usize, width: u32, height: u32, x: u32, y: u32) -> f64 {
    let plane = (width * height) as usize;
    let i = view * 3 * plane + (y * width + x) as usize;
    0.299 * images[i] as f64 + 0.587 * images[i + plane] as f64 + 0.114 * images[i + 2 * plane] as f64
}

/// Classical matching features (MODEL.md §3): at each stride-`stride` location the 8x8
/// grey block with the same centre (indices clamped), mean removed, L2-normalised, so
/// that dot products are NCC values. For stride 4 the block of `(x4, y4)` covers
/// columns `4 x4 − 2 … 4 x4 + 5`.
pub fn ncc_features(images: &[f32], views: usize, width: u32, height: u32, stride: u32) -> FeatureMaps {
    let (fw, fh) = (width / stride, height / stride);
    let n = (NCC_BLOCK * NCC_BLOCK) as usize;
    let mut data = Vec::with_capacity(views * (fw * fh) as usize * n);
    let origin = |i: u32| (i * stride + stride / 2) as i64 - (NCC_BLOCK / 2) as i64;
    for v in 0..views {
        for y in 0..fh {
            for x in 0..fw {
                let mut block = Vec::with_capacity(n);
                for dy in 0..NCC_BLOCK as i64 {
                    for dx in 0..NCC_BLOCK as i64 {
                        let sx = (origin(x) + dx).clamp(0, width as i64 - 1) as u32;
                        let sy = (origin(y) + dy).clamp(0, height as i64 - 1) as u32;
                        block.push(grey(images, v, width, height, sx, sy));
                    }
                }
                let mean = block.iter().sum::<f64>() / n as f64;
                let norm = block.iter().map(|g| (g - mean) * (g - mean)).sum::<f64>().sqrt();
                let scale = if norm < NCC_FLAT_NORM { 0.0 } else { 1.0 / norm };
                data.extend(block.iter().map(|g| ((g - mean) * scale) as f32));
            }
        }
    }
    FeatureMaps { views, width: fw, height: fh, channels: n, data }
}

/// Grey images `[V, H, W]` of planar RGB images `[V, 3, H, W]`.
pub fn grey_images(images: &[f32], views: usize, width: u32, height: u32) -> Vec<f32> {
    let mut out = Vec::with_capacity(views * (width * height) as usize);
    for v in 0..views {
        for y in 0..height {
            for x in 0..width {
                out.push(grey(images, v, width, height, x, y) as f32);
            }
        }
    }
    out
}

/// The NCC block feature built at a continuous image point rather than read from the
/// stride grid: the 8x8 grey block centred on `pix` (taps at `pix + k − 3.5`, sampled
/// bilinearly between pixel centres, clamped to the image), mean removed, normalised.
pub fn block_at(grey: &[f32], view: usize, width: u32, height: u32, pix: glam::DVec2) -> Vec<f64> {
    let plane = (width * height) as usize;
    let at = |x: i64, y: i64| {
        let (x, y) = (x.clamp(0, width as i64 - 1) as usize, y.clamp(0, height as i64 - 1) as usize);
        grey[view * plane + y * width as usize + x] as f64
    };
    let n = (NCC_BLOCK * NCC_BLOCK) as usize;
    let mut block = Vec::with_capacity(n);
    for ky in 0..NCC_BLOCK {
        for kx in 0..NCC_BLOCK {
            // Continuous tap position minus the pixel-centre offset 0.5.
            let sx = pix.x + kx as f64 - 3.5 - 0.5;
            let sy = pix.y + ky as f64 - 3.5 - 0.5;
            let (x0, y0) = (sx.floor(), sy.floor());
            let (tx, ty) = (sx - x0, sy - y0);
            let (x0, y0) = (x0 as i64, y0 as i64);
            let top = at(x0, y0) * (1.0 - tx) + at(x0 + 1, y0) * tx;
            let bottom = at(x0, y0 + 1) * (1.0 - tx) + at(x0 + 1, y0 + 1) * tx;
            block.push(top * (1.0 - ty) + bottom * ty);
        }
    }
    let mean = block.iter().sum::<f64>() / n as f64;
    let norm = block.iter().map(|g| (g - mean) * (g - mean)).sum::<f64>().sqrt();
    let scale = if norm < NCC_FLAT_NORM { 0.0 } else { 1.0 / norm };
    block.iter().map(|g| (g - mean) * scale).collect()
}

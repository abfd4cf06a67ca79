//! The arithmetic of one forward by the architecture (MODEL.md §3, §5): the multiply-adds
//! of every Linear layer, convolution, transposed convolution and attention product, per
//! stage, counted densely (a padded tap counts, as in PyTorch's FLOP counters). Softmax,
//! norms, resizes and the cost volume's sampling are not counted. This is the numerator
//! of every GFLOP/s the benchmarks print (2 FLOP per multiply-add), so it is tested
//! against the CPU reference, which counts the same products as it computes them.

use crate::{Config, HEAD_OUT_CHANNELS, HEAD_SHUFFLE, MATCHER_CHANNELS};

/// Multiply-adds per stage of one forward of `views` views at `height x width` (which
/// [`Config`] accepts: multiples of 2·patch and of 4), in the order the stages run and
/// under the GPU schedule's stage names. Stages without products (inputs, cost volume,
/// ray map, outputs) are absent.
pub fn stage_multiply_adds(
    c: &Config,
    views: usize,
    height: usize,
    width: usize,
) -> Vec<(&'static str, u64)> {
    let (v, d, p) = (views as u64, c.dim as u64, c.patch as u64);
    let (gh, gw) = ((height / c.patch) as u64, (width / c.patch) as u64);
    let n = gh * gw;
    // A pre-norm block on `tokens` tokens attending in sequences of `sequence`: qkv,
    // proj and the MLP per token, then q·k and p·v over the sequence.
    let block = |tokens: u64, sequence: u64| {
        tokens * (4 + 2 * c.mlp_ratio as u64) * d * d + 2 * tokens * sequence * d
    };
    // A merge MLP on n tokens per view: Linear 2C→C, Linear C→C.
    let merge = v * n * 3 * d * d;

    let encoder = v * n * d * 3 * p * p + c.encoder_depth as u64 * v * block(n + 1, n + 1);
    // ResNet18 stem (7x7/2, 3→64) at H/2, max pool, layer1 (four 3x3 64→64) at H/4.
    let m = MATCHER_CHANNELS as u64;
    let (h2, w2) = ((height / 2) as u64, (width / 2) as u64);
    let (h4, w4) = ((height / 4) as u64, (width / 4) as u64);
    let matcher = v * (h2 * w2 * m * 3 * 49 + 4 * h4 * w4 * m * m * 9);
    let ray_tokens = v * n * d * 6 * p * p + merge;
    // cost_embed: 2/2 over the [T, 2·gh, 2·gw] volume, one token per 2x2 cells.
    let cost_tokens = v * n * d * c.hypotheses as u64 * 4 + merge;
    let trunk = c.steps as u64 * (block(v * n, n) + block(v * n, v * n));
    let head = v * head_per_view(c, (gh, gw), (h4, w4), d);
    vec![
        ("encoder", encoder),
        ("matcher", matcher),
        ("ray tokens", ray_tokens),
        ("cost tokens", cost_tokens),
        ("trunk", trunk),
        ("head", head),
    ]
}

/// The DPT head's multiply-adds for one view (MODEL.md §5.5) on a `grid` of patches,
/// its last level at `quarter` = (H/4, W/4).
fn head_per_view(c: &Config, grid: (u64, u64), quarter: (u64, u64), d: u64) -> u64 {
    let f = c.head_features as u64;
    let oc = c.head_channels.map(|x| x as u64);
    let area = |(h, w): (u64, u64)| h * w;
    let n = area(grid);
    // Level sizes after the resize layers: ConvT 4/4, ConvT 2/2, identity, 3x3/2 pad 1.
    let down = |s: u64| (s + 2 - 3) / 2 + 1;
    let sizes = [(4 * grid.0, 4 * grid.1), (2 * grid.0, 2 * grid.1), grid, (down(grid.0), down(grid.1))];
    let conv3 = |size: (u64, u64), cin: u64, cout: u64| area(size) * cin * cout * 9;
    let mut total = 0;
    for i in 0..4 {
        total += n * 2 * d * oc[i]; // projects: 1x1 2C→oc
        total += match i {
            0 => n * 16 * oc[0] * oc[0],
            1 => n * 4 * oc[1] * oc[1],
            2 => 0,
            _ => conv3(sizes[3], oc[3], oc[3]),
        };
        total += conv3(sizes[i], oc[i], f); // layer{i+1}_rn
    }
    // refinenet4 runs resConfUnit2 only; the others resConfUnit1 on the skip input too.
    // Each resizes to the next finer level (refinenet1 to a quarter of the image) before
    // its 1x1 out_conv.
    for (i, size) in sizes.iter().enumerate() {
        let units = if i == 3 { 1 } else { 2 };
        total += units * 2 * conv3(*size, f, f);
        let target = if i == 0 { quarter } else { sizes[i - 1] };
        total += area(target) * f * f;
    }
    let proj_channels = (HEAD_OUT_CHANNELS * HEAD_SHUFFLE * HEAD_SHUFFLE) as u64;
    total + area(quarter) * f * proj_channels
}

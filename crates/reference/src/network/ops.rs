//! The network's elementary operations, each PyTorch's semantics in plain f32 with f64
//! accumulation. Image-like tensors are `[B, C, H, W]`; token-like ones `[..., C]`.

use s2smvs_network::HostTensor;
use std::cell::Cell;

thread_local! {
    static MULTIPLY_ADDS: Cell<u64> = const { Cell::new(0) };
}

/// Multiply-adds that the products here (linear, conv2d, conv_transpose2d, attention)
/// have done on this thread so far, counted from their dense shapes: what
/// `s2smvs_network::stage_multiply_adds`, the benchmarks' count, is tested against.
pub fn multiply_adds() -> u64 {
    MULTIPLY_ADDS.with(Cell::get)
}

pub(crate) fn count_multiply_adds(n: usize) {
    MULTIPLY_ADDS.with(|c| c.set(c.get() + n as u64));
}

/// Runs `f(i, chunk_i)` over consecutive `chunk`-sized pieces of `out`, split across
/// threads when the work is large. Each piece is computed by the same sequential code
/// whatever the split, so results do not depend on the thread count.
pub(crate) fn par_chunks(
    out: &mut [f32],
    chunk: usize,
    work_per_chunk: usize,
    f: impl Fn(usize, &mut [f32]) + Sync,
) {
    let n = out.len() / chunk.max(1);
    let threads = std::thread::available_parallelism().map_or(1, |t| t.get()).min(16);
    let small = n.saturating_mul(work_per_chunk.max(1)) < 1 << 22;
    if threads <= 1 || n < 2 || small {
        for (i, c) in out.chunks_mut(chunk).enumerate() {
            f(i, c);
        }
        return;
    }
    let per = n.div_ceil(threads);
    std::thread::scope(|s| {
        for (t, part) in out.chunks_mut(per * chunk).enumerate() {
            let f = &f;
            s.spawn(move || {
                for (i, c) in part.chunks_mut(chunk).enumerate() {
                    f(t * per + i, c);
                }
            });
        }
    });
}

/// `Σ a_i b_i` accumulated in f64 (four interleaved partial sums, which lets the
/// compiler vectorise; the order is fixed, so results are reproducible).
pub fn dot(a: &[f32], b: &[f32]) -> f64 {
    assert_eq!(a.len(), b.len(), "dot: lengths differ");
    let mut s = [0.0f64; 4];
    let (ca, cb) = (a.chunks_exact(4), b.chunks_exact(4));
    let tail: f64 = ca.remainder().iter().zip(cb.remainder()).map(|(x, y)| *x as f64 * *y as f64).sum();
    for (x, y) in ca.zip(cb) {
        for k in 0..4 {
            s[k] += x[k] as f64 * y[k] as f64;
        }
    }
    (s[0] + s[1]) + (s[2] + s[3]) + tail
}

/// `y = x Wᵀ + b` over the last dimension: `x [..., in]`, `weight [out, in]`.
pub fn linear(x: &HostTensor, weight: &HostTensor, bias: Option<&HostTensor>) -> HostTensor {
    let [out_f, in_f] = weight.dims();
    assert_eq!(x.last_dim(), in_f, "linear: input {:?} vs weight {:?}", x.shape, weight.shape);
    let rows = x.numel() / in_f;
    count_multiply_adds(rows * out_f * in_f);
    let mut out = vec![0.0f32; rows * out_f];
    par_chunks(&mut out, out_f, out_f * in_f, |r, row| {
        let xr = &x.data[r * in_f..(r + 1) * in_f];
        for (o, y) in row.iter_mut().enumerate() {
            let b = bias.map_or(0.0, |b| b.data[o] as f64);
            *y = (dot(xr, &weight.data[o * in_f..(o + 1) * in_f]) + b) as f32;
        }
    });
    let mut shape = x.shape.clone();
    *shape.last_mut().unwrap() = out_f;
    HostTensor::new(shape, out)
}

/// LayerNorm over the last dimension: `(x − mean) / √(var + eps) · weight + bias`, the
/// biased variance, statistics in f64.
pub fn layer_norm(x: &HostTensor, weight: &HostTensor, bias: &HostTensor, eps: f32) -> HostTensor {
    let d = x.last_dim();
    assert!(weight.numel() == d && bias.numel() == d, "layer_norm: {:?} vs {:?}", x.shape, weight.shape);
    let mut out = x.data.clone();
    for row in out.chunks_mut(d) {
        let mean = row.iter().map(|v| *v as f64).sum::<f64>() / d as f64;
        let var = row.iter().map(|v| (*v as f64 - mean).powi(2)).sum::<f64>() / d as f64;
        let inv = 1.0 / (var + eps as f64).sqrt();
        for (i, v) in row.iter_mut().enumerate() {
            *v = ((*v as f64 - mean) * inv * weight.data[i] as f64 + bias.data[i] as f64) as f32;
        }
    }
    HostTensor::new(x.shape.clone(), out)
}

/// erfc for `z ≥ 2.5` by its continued fraction
/// `e^{−z²}/√π · 1/(z + (1/2)/(z + 1/(z + (3/2)/(z + …))))`, evaluated bottom-up.
fn erfc_continued_fraction(z: f64) -> f64 {
    let mut t = z;
    for n in (1..=120).rev() {
        t = z + (n as f64 / 2.0) / t;
    }
    (-z * z).exp() / std::f64::consts::PI.sqrt() / t
}

/// erf for `|z| < 2.5` by its Maclaurin series `2/√π Σ (−1)ⁿ z^{2n+1} / (n! (2n+1))`.
fn erf_series(z: f64) -> f64 {
    let z2 = z * z;
    let (mut term, mut sum) = (z, z); // term = (−1)ⁿ z^{2n+1} / n!
    for n in 1..200 {
        term *= -z2 / n as f64;
        let add = term / (2 * n + 1) as f64;
        sum += add;
        if add.abs() < 1e-17 * sum.abs() {
            break;
        }
    }
    sum * 2.0 / std::f64::consts::PI.sqrt()
}

/// The error function to ~1e-15 (std has none).
pub fn erf(z: f64) -> f64 {
    if z.is_nan() {
        return z;
    }
    if z.abs() < 2.5 {
        erf_series(z)
    } else {
        z.signum() * (1.0 - erfc_continued_fraction(z.abs()))
    }
}

/// The complementary error function, accurate in relative terms in both tails.
pub fn erfc(z: f64) -> f64 {
    if z.is_nan() {
        z
    } else if z >= 2.5 {
        erfc_continued_fraction(z)
    } else if z <= -2.5 {
        2.0 - erfc_continued_fraction(-z)
    } else {
        1.0 - erf_series(z)
    }
}

/// Exact GELU `x Φ(x) = x/2 · erfc(−x/√2)` (PyTorch's default `approximate='none'`).
pub fn gelu_erf(x: f32) -> f32 {
    let x = x as f64;
    (0.5 * x * erfc(-x / std::f64::consts::SQRT_2)) as f32
}

pub fn gelu(x: &HostTensor) -> HostTensor {
    HostTensor::new(x.shape.clone(), x.data.iter().map(|v| gelu_erf(*v)).collect())
}

pub fn relu(x: &HostTensor) -> HostTensor {
    HostTensor::new(x.shape.clone(), x.data.iter().map(|v| v.max(0.0)).collect())
}

pub fn add(a: &HostTensor, b: &HostTensor) -> HostTensor {
    assert_eq!(a.shape, b.shape, "add");
    HostTensor::new(a.shape.clone(), a.data.iter().zip(&b.data).map(|(x, y)| x + y).collect())
}

/// Softmax of one row, max-subtracted, sum in f64.
pub fn softmax(row: &mut [f64]) {
    let max = row.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
    let mut sum = 0.0;
    for v in row.iter_mut() {
        *v = (*v - max).exp();
        sum += *v;
    }
    for v in row.iter_mut() {
        *v /= sum;
    }
}

/// Concatenation along the last dimension (`torch.cat(dim=-1)`).
pub fn concat_last(a: &HostTensor, b: &HostTensor) -> HostTensor {
    let (da, db) = (a.last_dim(), b.last_dim());
    assert_eq!(a.numel() / da, b.numel() / db, "concat_last: {:?} vs {:?}", a.shape, b.shape);
    let mut out = Vec::with_capacity(a.numel() + b.numel());
    for (ra, rb) in a.data.chunks(da).zip(b.data.chunks(db)) {
        out.extend_from_slice(ra);
        out.extend_from_slice(rb);
    }
    let mut shape = a.shape.clone();
    *shape.last_mut().unwrap() = da + db;
    HostTensor::new(shape, out)
}

/// `[B, C, H, W]` → `[B, H·W, C]` (`flatten(2).transpose(1, 2)`).
pub fn image_to_tokens(x: &HostTensor) -> HostTensor {
    let [b, c, h, w] = x.dims();
    let hw = h * w;
    let mut out = vec![0.0f32; x.numel()];
    for bi in 0..b {
        for ci in 0..c {
            for p in 0..hw {
                out[(bi * hw + p) * c + ci] = x.data[(bi * c + ci) * hw + p];
            }
        }
    }
    HostTensor::new([b, hw, c], out)
}

/// Non-overlapping `p x p` patches of `[B, C, H, W]` as rows `[B, (H/p)·(W/p), row]`:
/// patch (py, px) holds `x[b, c, py·p + ky, px·p + kx]` at column `(c·p + ky)·p + kx`
/// and zeros from `C·p²` up to `row` (≥ `C·p²`); sides past the last whole patch are
/// dropped, as a stride-p convolution drops them. A stride-p `p x p` convolution is this
/// times its weight `[Cout, C·p²]` (`unfold` in PyTorch's terms).
pub fn patchify(x: &HostTensor, p: usize, row: usize) -> HostTensor {
    let [b, c, h, w] = x.dims();
    let (gh, gw) = (h / p, w / p);
    assert!(row >= c * p * p, "patchify: rows of {row} hold fewer than {c}·{p}² values");
    let mut out = vec![0.0f32; b * gh * gw * row];
    for bi in 0..b {
        for py in 0..gh {
            for px in 0..gw {
                let at = ((bi * gh + py) * gw + px) * row;
                for ci in 0..c {
                    for ky in 0..p {
                        for kx in 0..p {
                            out[at + (ci * p + ky) * p + kx] =
                                x.data[((bi * c + ci) * h + py * p + ky) * w + px * p + kx];
                        }
                    }
                }
            }
        }
    }
    HostTensor::new([b, gh * gw, row], out)
}

/// `[B, H·W, C]` → `[B, C, H, W]` (`permute(0, 2, 1).reshape(B, C, H, W)`).
pub fn tokens_to_image(x: &HostTensor, h: usize, w: usize) -> HostTensor {
    let [b, n, c] = x.dims();
    assert_eq!(n, h * w, "tokens_to_image: {n} tokens is not {h} x {w}");
    let mut out = vec![0.0f32; x.numel()];
    for bi in 0..b {
        for p in 0..n {
            for ci in 0..c {
                out[(bi * c + ci) * n + p] = x.data[(bi * n + p) * c + ci];
            }
        }
    }
    HostTensor::new([b, c, h, w], out)
}

/// 2D convolution, PyTorch semantics: `x [B, Cin, H, W]`, `weight [Cout, Cin, kh, kw]`,
/// zero padding, output `(H + 2p − kh)/s + 1` per side.
pub fn conv2d(
    x: &HostTensor,
    weight: &HostTensor,
    bias: Option<&HostTensor>,
    stride: usize,
    padding: usize,
) -> HostTensor {
    let [b, cin, h, w] = x.dims();
    let [cout, wcin, kh, kw] = weight.dims();
    assert_eq!(cin, wcin, "conv2d: input {:?} vs weight {:?}", x.shape, weight.shape);
    assert!(h + 2 * padding >= kh && w + 2 * padding >= kw, "conv2d: kernel larger than padded input");
    let ho = (h + 2 * padding - kh) / stride + 1;
    let wo = (w + 2 * padding - kw) / stride + 1;
    let taps = cin * kh * kw;
    count_multiply_adds(b * ho * wo * cout * taps);
    let mut out = vec![0.0f32; b * cout * ho * wo];
    for bi in 0..b {
        let img = &x.data[bi * cin * h * w..(bi + 1) * cin * h * w];
        // Pixel-major [Ho·Wo, Cout]: one patch gathered per output pixel.
        let mut pix = vec![0.0f32; ho * wo * cout];
        par_chunks(&mut pix, cout, cout * taps, |p, outs| {
            let (oy, ox) = (p / wo, p % wo);
            let mut patch = vec![0.0f32; taps];
            for ci in 0..cin {
                for ky in 0..kh {
                    let iy = (oy * stride + ky) as isize - padding as isize;
                    if iy < 0 || iy >= h as isize {
                        continue;
                    }
                    for kx in 0..kw {
                        let ix = (ox * stride + kx) as isize - padding as isize;
                        if ix >= 0 && ix < w as isize {
                            patch[(ci * kh + ky) * kw + kx] = img[(ci * h + iy as usize) * w + ix as usize];
                        }
                    }
                }
            }
            for (co, o) in outs.iter_mut().enumerate() {
                let bv = bias.map_or(0.0, |b| b.data[co] as f64);
                *o = (dot(&patch, &weight.data[co * taps..(co + 1) * taps]) + bv) as f32;
            }
        });
        let dst = &mut out[bi * cout * ho * wo..(bi + 1) * cout * ho * wo];
        for p in 0..ho * wo {
            for co in 0..cout {
                dst[co * ho * wo + p] = pix[p * cout + co];
            }
        }
    }
    HostTensor::new([b, cout, ho, wo], out)
}

/// Max pooling, kernel `k`, stride `s`, padding `p` with −∞ (PyTorch `max_pool2d`,
/// `ceil_mode=False`): output `(H + 2p − k)/s + 1` per side.
pub fn max_pool2d(x: &HostTensor, kernel: usize, stride: usize, padding: usize) -> HostTensor {
    let [b, c, h, w] = x.dims();
    let ho = (h + 2 * padding - kernel) / stride + 1;
    let wo = (w + 2 * padding - kernel) / stride + 1;
    let mut out = Vec::with_capacity(b * c * ho * wo);
    for plane in x.data.chunks(h * w) {
        for oy in 0..ho {
            for ox in 0..wo {
                let mut m = f32::NEG_INFINITY;
                for ky in 0..kernel {
                    for kx in 0..kernel {
                        let iy = (oy * stride + ky) as isize - padding as isize;
                        let ix = (ox * stride + kx) as isize - padding as isize;
                        if iy >= 0 && iy < h as isize && ix >= 0 && ix < w as isize {
                            m = m.max(plane[iy as usize * w + ix as usize]);
                        }
                    }
                }
                out.push(m);
            }
        }
    }
    HostTensor::new([b, c, ho, wo], out)
}

/// Transposed convolution with kernel = stride and no padding (the DPT up-samplers):
/// `weight [Cin, Cout, k, k]` (PyTorch layout),
/// `out[co, y·k + i, x·k + j] = b[co] + Σ_ci x[ci, y, x] · w[ci, co, i, j]`.
pub fn conv_transpose2d(
    x: &HostTensor,
    weight: &HostTensor,
    bias: Option<&HostTensor>,
    stride: usize,
) -> HostTensor {
    let [b, cin, h, w] = x.dims();
    let [wcin, cout, kh, kw] = weight.dims();
    assert_eq!(cin, wcin, "conv_transpose2d: input {:?} vs weight {:?}", x.shape, weight.shape);
    assert!(kh == stride && kw == stride, "conv_transpose2d: only kernel = stride is implemented");
    let (ho, wo) = (h * stride, w * stride);
    count_multiply_adds(b * ho * wo * cout * cin);
    let mut out = vec![0.0f32; b * cout * ho * wo];
    let mut column = vec![0.0f32; cin];
    for bi in 0..b {
        for y in 0..h {
            for xx in 0..w {
                for (ci, c) in column.iter_mut().enumerate() {
                    *c = x.data[((bi * cin + ci) * h + y) * w + xx];
                }
                for co in 0..cout {
                    for i in 0..kh {
                        for j in 0..kw {
                            let mut s = bias.map_or(0.0, |b| b.data[co] as f64);
                            for (ci, c) in column.iter().enumerate() {
                                s += *c as f64 * weight.data[((ci * cout + co) * kh + i) * kw + j] as f64;
                            }
                            out[((bi * cout + co) * ho + y * stride + i) * wo + xx * stride + j] = s as f32;
                        }
                    }
                }
            }
        }
    }
    HostTensor::new([b, cout, ho, wo], out)
}

/// Bilinear taps `(i0, i1, λ1)` of output index `dst` (PyTorch `upsample_bilinear2d`
/// given an output size): align_corners → `dst·(in−1)/(out−1)`; otherwise
/// `max(0, (dst + 0.5)·in/out − 0.5)`.
fn bilinear_taps(dst: usize, input: usize, output: usize, align_corners: bool) -> (usize, usize, f64) {
    let src = if align_corners {
        if output > 1 {
            (dst * (input - 1)) as f64 / (output - 1) as f64
        } else {
            0.0
        }
    } else {
        ((dst as f64 + 0.5) * input as f64 / output as f64 - 0.5).max(0.0)
    };
    let i0 = (src.floor() as usize).min(input - 1);
    let i1 = if i0 < input - 1 { i0 + 1 } else { i0 };
    (i0, i1, src - i0 as f64)
}

/// Bilinear resize of `[B, C, H, W]` to `out_h x out_w` (PyTorch `interpolate(size=…,
/// mode='bilinear', align_corners=…)`, no antialias).
pub fn resize_bilinear(x: &HostTensor, out_h: usize, out_w: usize, align_corners: bool) -> HostTensor {
    let [b, c, h, w] = x.dims();
    let ys: Vec<_> = (0..out_h).map(|i| bilinear_taps(i, h, out_h, align_corners)).collect();
    let xs: Vec<_> = (0..out_w).map(|i| bilinear_taps(i, w, out_w, align_corners)).collect();
    let mut out = Vec::with_capacity(b * c * out_h * out_w);
    for plane in x.data.chunks(h * w) {
        for &(y0, y1, ly) in &ys {
            for &(x0, x1, lx) in &xs {
                let at = |y: usize, x: usize| plane[y * w + x] as f64;
                let top = (1.0 - lx) * at(y0, x0) + lx * at(y0, x1);
                let bottom = (1.0 - lx) * at(y1, x0) + lx * at(y1, x1);
                out.push(((1.0 - ly) * top + ly * bottom) as f32);
            }
        }
    }
    HostTensor::new([b, c, out_h, out_w], out)
}

/// Keys' cubic convolution weight with `a = −0.75` (PyTorch's bicubic) for the four taps
/// `floor(src) − 1 … floor(src) + 2` at fraction `t`.
pub fn cubic_weights(t: f64) -> [f64; 4] {
    const A: f64 = -0.75;
    let near = |x: f64| ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0; // |x| ≤ 1
    let far = |x: f64| ((A * x - 5.0 * A) * x + 8.0 * A) * x - 4.0 * A; // 1 < |x| < 2
    [far(t + 1.0), near(t), near(1.0 - t), far(2.0 - t)]
}

/// Bicubic taps of output index `dst` with PyTorch's `scale_factor` semantics and
/// align_corners=false: source `(dst + 0.5)/sf − 0.5` (not clamped), taps clamped to
/// the border.
fn bicubic_taps(dst: usize, input: usize, scale_factor: f64) -> ([usize; 4], [f64; 4]) {
    let src = (dst as f64 + 0.5) / scale_factor - 0.5;
    let base = src.floor();
    let t = src - base;
    let idx = [-1.0, 0.0, 1.0, 2.0].map(|o: f64| (base + o).clamp(0.0, input as f64 - 1.0) as usize);
    (idx, cubic_weights(t))
}

/// Bicubic resize of `[B, C, H, W]` (PyTorch `interpolate(scale_factor=(sf_h, sf_w),
/// mode='bicubic', align_corners=False)`, no antialias): output `floor(H·sf_h) x
/// floor(W·sf_w)`, source `(i + 0.5)/sf − 0.5`, taps clamped to the border.
pub fn resize_bicubic(x: &HostTensor, scale_h: f64, scale_w: f64) -> HostTensor {
    let [b, c, h, w] = x.dims();
    let (oh, ow) = ((h as f64 * scale_h).floor() as usize, (w as f64 * scale_w).floor() as usize);
    let ys: Vec<_> = (0..oh).map(|i| bicubic_taps(i, h, scale_h)).collect();
    let xs: Vec<_> = (0..ow).map(|i| bicubic_taps(i, w, scale_w)).collect();
    let mut out = Vec::with_capacity(b * c * oh * ow);
    for plane in x.data.chunks(h * w) {
        for (yi, yw) in &ys {
            for (xi, xw) in &xs {
                let mut s = 0.0;
                for a in 0..4 {
                    let row: f64 = (0..4).map(|k| xw[k] * plane[yi[a] * w + xi[k]] as f64).sum();
                    s += yw[a] * row;
                }
                out.push(s as f32);
            }
        }
    }
    HostTensor::new([b, c, oh, ow], out)
}

/// DINOv2's `interpolate_pos_encoding` (MODEL.md §5.1): `pos_embed [1, 1 + P², C]` for a
/// `grid_h x grid_w` patch grid. The P x P patch part is resized bicubically with scale
/// factors `((grid_h + 0.1)/P, (grid_w + 0.1)/P)`; the cls part is kept. A P x P grid
/// uses the embedding unchanged.
pub fn resize_bicubic_pos_embed(pos_embed: &HostTensor, grid_h: usize, grid_w: usize) -> HostTensor {
    let [one, n, c] = pos_embed.dims();
    assert_eq!(one, 1);
    let p = ((n - 1) as f64).sqrt().round() as usize;
    assert_eq!(p * p + 1, n, "pos_embed {:?} is not 1 + P² tokens", pos_embed.shape);
    if grid_h == p && grid_w == p {
        return pos_embed.clone();
    }
    let offset = s2smvs_network::POS_EMBED_OFFSET;
    let patch = HostTensor::new([1, p * p, c], pos_embed.data[c..].to_vec());
    let resized = resize_bicubic(
        &tokens_to_image(&patch, p, p),
        (grid_h as f64 + offset) / p as f64,
        (grid_w as f64 + offset) / p as f64,
    );
    let [_, _, oh, ow] = resized.dims();
    assert!(oh == grid_h && ow == grid_w, "bicubic resize gave {oh} x {ow}, expected {grid_h} x {grid_w}");
    let mut data = pos_embed.data[..c].to_vec();
    data.extend(image_to_tokens(&resized).data);
    HostTensor::new([1, 1 + grid_h * grid_w, c], data)
}

/// PyTorch `pixel_shuffle(r)`: `[B, C·r², H, W]` → `[B, C, H·r, W·r]` with
/// `out[c, h·r + i, w·r + j] = in[c·r² + i·r + j, h, w]`.
pub fn pixel_shuffle(x: &HostTensor, r: usize) -> HostTensor {
    let [b, cr, h, w] = x.dims();
    assert_eq!(cr % (r * r), 0, "pixel_shuffle: {cr} channels are not a multiple of {r}²");
    let c = cr / (r * r);
    let (ho, wo) = (h * r, w * r);
    let mut out = vec![0.0f32; x.numel()];
    for bi in 0..b {
        for ci in 0..c {
            for y in 0..ho {
                for xx in 0..wo {
                    let src = ci * r * r + (y % r) * r + xx % r;
                    out[((bi * c + ci) * ho + y) * wo + xx] =
                        x.data[((bi * cr + src) * h + y / r) * w + xx / r];
                }
            }
        }
    }
    HostTensor::new([b, c, ho, wo], out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn t(shape: &[usize], f: impl Fn(usize) -> f32) -> HostTensor {
        let n = shape.iter().product();
        HostTensor::new(shape.to_vec(), (0..n).map(f).collect())
    }

    fn close(a: f64, b: f64, tol: f64) -> bool {
        (a - b).abs() <= tol * (1.0 + b.abs())
    }

    #[test]
    fn erf_matches_known_values_in_both_regimes() {
        let known = [
            (0.0, 0.0),
            (0.1, 0.1124629160182849),
            (0.5, 0.5204998778130465),
            (1.0, 0.8427007929497149),
            (2.0, 0.9953222650189527),
            (3.0, 0.9999779095030014),
            (-1.5, -0.9661051464753108),
        ];
        for (x, want) in known {
            assert!((erf(x) - want).abs() < 1e-14, "erf({x}) = {}", erf(x));
        }
        // erfc keeps relative accuracy in the tail: erfc(3), erfc(4), erfc(6).
        for (x, want) in
            [(3.0, 2.209049699858544e-5), (4.0, 1.541725790028002e-8), (6.0, 2.151973671249892e-17)]
        {
            assert!(((erfc(x) - want) / want).abs() < 1e-12, "erfc({x}) = {:e}", erfc(x));
        }
        // The two methods agree where they meet.
        for z in [2.3, 2.5, 2.7] {
            let a = 1.0 - erf_series(z);
            let b = erfc_continued_fraction(z);
            assert!(((a - b) / b).abs() < 1e-10, "{z}: {a:e} vs {b:e}");
        }
        assert!(close(gelu_erf(1.0) as f64, 0.8413447460685429, 1e-7));
        assert!(close(gelu_erf(-3.0) as f64, -0.004049694, 1e-6));
        assert!(((gelu_erf(-6.0) as f64 + 5.919526e-9) / 5.919526e-9).abs() < 1e-5);
        assert_eq!(gelu_erf(0.0), 0.0);
    }

    #[test]
    fn linear_and_layer_norm_by_hand() {
        let x = HostTensor::new([2, 3], vec![1.0, 2.0, 3.0, -1.0, 0.0, 1.0]);
        let w = HostTensor::new([2, 3], vec![1.0, 0.0, -1.0, 0.5, 0.5, 0.5]);
        let b = HostTensor::new([2], vec![0.25, -1.0]);
        assert_eq!(linear(&x, &w, Some(&b)).data, vec![-1.75, 2.0, -1.75, -1.0]);
        let g = HostTensor::new([3], vec![1.0, 2.0, 1.0]);
        let beta = HostTensor::new([3], vec![0.0, 0.0, 1.0]);
        let y = layer_norm(&x, &g, &beta, 0.0);
        let s = (2.0f64 / 3.0).sqrt();
        for (a, e) in y.data.iter().zip([-1.0 / s, 0.0, 1.0 / s + 1.0, -1.0 / s, 0.0, 1.0 / s + 1.0]) {
            assert!((*a as f64 - e).abs() < 1e-6, "{y:?}");
        }
    }

    #[test]
    fn a_stride_p_convolution_is_a_linear_layer_on_patches() {
        // 3 channels, 5 x 5 patches (K = 75, padded to 76), sides 17 x 11 with remainders
        // the convolution drops.
        let x = t(&[2, 3, 17, 11], |i| ((i * 13) % 17) as f32 * 0.125 - 1.0);
        let w = t(&[4, 3, 5, 5], |i| ((i * 7) % 9) as f32 * 0.25 - 1.0);
        let b = HostTensor::new([4], vec![0.5, -0.25, 0.0, 1.0]);
        let conv = image_to_tokens(&conv2d(&x, &w, Some(&b), 5, 0));
        let rows = patchify(&x, 5, 76);
        assert_eq!(rows.shape, vec![2, 3 * 2, 76]);
        assert!(rows.data.chunks(76).all(|r| r[75] == 0.0), "the padding column is zero");
        let padded = HostTensor::new(
            [4, 76],
            w.data.chunks(75).flat_map(|r| r.iter().copied().chain([9.0])).collect::<Vec<_>>(),
        );
        let y = linear(&rows, &padded, Some(&b));
        assert_eq!(y.shape, conv.shape);
        for (a, e) in y.data.iter().zip(&conv.data) {
            assert!(close(*a as f64, *e as f64, 1e-6), "{a} vs {e}");
        }
    }

    #[test]
    fn conv2d_against_the_formula() {
        let x = t(&[1, 2, 5, 4], |i| ((i * 7) % 11) as f32 - 5.0);
        let w = t(&[3, 2, 3, 3], |i| ((i * 5) % 7) as f32 * 0.25 - 0.75);
        let b = HostTensor::new([3], vec![0.5, -0.5, 1.0]);
        let y = conv2d(&x, &w, Some(&b), 2, 1);
        assert_eq!(y.shape, vec![1, 3, 3, 2]);
        let at = |c: usize, yy: isize, xx: isize| {
            if !(0..5).contains(&yy) || !(0..4).contains(&xx) {
                0.0
            } else {
                x.data[(c * 5 + yy as usize) * 4 + xx as usize]
            }
        };
        for (co, oy, ox) in [(0usize, 0usize, 0usize), (1, 1, 1), (2, 2, 1)] {
            let mut s = b.data[co];
            for ci in 0..2 {
                for ky in 0..3 {
                    for kx in 0..3 {
                        s += w.data[((co * 2 + ci) * 3 + ky) * 3 + kx]
                            * at(ci, (oy * 2 + ky) as isize - 1, (ox * 2 + kx) as isize - 1);
                    }
                }
            }
            assert!((y.data[(co * 3 + oy) * 2 + ox] - s).abs() < 1e-5);
        }
        // A 1x1 identity convolution.
        let id = HostTensor::new([2, 2, 1, 1], vec![1.0, 0.0, 0.0, 1.0]);
        assert_eq!(conv2d(&x, &id, None, 1, 0).data, x.data);
    }

    #[test]
    fn max_pool_pads_with_minus_infinity() {
        let x = t(&[1, 1, 4, 4], |i| -(i as f32) - 1.0); // all negative
        let y = max_pool2d(&x, 3, 2, 1);
        assert_eq!(y.shape, vec![1, 1, 2, 2]);
        // Top-left window covers (0..1, 0..1): max is −1, not the 0 of zero padding.
        assert_eq!(y.data, vec![-1.0, -2.0, -5.0, -6.0]);
        let x = t(&[1, 1, 5, 6], |i| i as f32);
        assert_eq!(max_pool2d(&x, 3, 2, 1).shape, vec![1, 1, 3, 3]);
    }

    #[test]
    fn conv_transpose_places_each_input_pixel_in_its_own_block() {
        let x = HostTensor::new([1, 2, 1, 2], vec![1.0, 2.0, 10.0, 20.0]);
        let w = t(&[2, 1, 2, 2], |i| i as f32); // ci 0: 0 1 2 3, ci 1: 4 5 6 7
        let y = conv_transpose2d(&x, &w, Some(&HostTensor::new([1], vec![0.5])), 2);
        assert_eq!(y.shape, vec![1, 1, 2, 4]);
        // out[i, x·2 + j] = 0.5 + x0·w0[i,j] + x1·w1[i,j]
        let want = |px: usize, i: usize, j: usize| {
            let (a, b) = ([1.0, 2.0][px], [10.0, 20.0][px]);
            0.5 + a * (i * 2 + j) as f32 + b * (4 + i * 2 + j) as f32
        };
        for i in 0..2 {
            for xx in 0..4 {
                assert_eq!(y.data[i * 4 + xx], want(xx / 2, i, xx % 2));
            }
        }
    }

    #[test]
    fn bilinear_follows_pytorch() {
        let x = t(&[1, 1, 3, 4], |i| (i * i) as f32 * 0.5);
        // align_corners=true maps the corners exactly.
        let y = resize_bilinear(&x, 7, 9, true);
        for (oy, ox, iy, ix) in [(0, 0, 0, 0), (0, 8, 0, 3), (6, 0, 2, 0), (6, 8, 2, 3), (3, 0, 1, 0)] {
            assert_eq!(y.data[oy * 9 + ox], x.data[iy * 4 + ix]);
        }
        // A midpoint: out (1, 3) → src (1/3, 9/8) under align_corners=true.
        let v = |yy: usize, xx: usize| x.data[yy * 4 + xx] as f64;
        let (ly, lx) = (1.0 / 3.0, 1.125 - 1.0);
        let want =
            (1.0 - ly) * ((1.0 - lx) * v(0, 1) + lx * v(0, 2)) + ly * ((1.0 - lx) * v(1, 1) + lx * v(1, 2));
        assert!((y.data[9 + 3] as f64 - want).abs() < 1e-5);
        // align_corners=false: 2x upsampling of [a, b] gives [a, .75a+.25b, .25a+.75b, b].
        let x = HostTensor::new([1, 1, 1, 2], vec![0.0, 4.0]);
        assert_eq!(resize_bilinear(&x, 1, 4, false).data, vec![0.0, 1.0, 3.0, 4.0]);
        // and 16 → 14 (refinenet1's down-size) stays within the input's range.
        let x = t(&[1, 1, 16, 16], |i| i as f32);
        let y = resize_bilinear(&x, 14, 14, true);
        assert_eq!((y.data[0], y.data[195]), (0.0, 255.0));
    }

    #[test]
    fn bicubic_is_identity_at_scale_one_and_matches_the_formula() {
        let x = t(&[1, 2, 4, 4], |i| ((i * 13) % 7) as f32 - 3.0);
        assert_eq!(resize_bicubic(&x, 1.0, 1.0).data, x.data);
        // Weights sum to 1 and interpolate at t = 0.
        assert_eq!(cubic_weights(0.0), [0.0, 1.0, 0.0, 0.0]);
        for t in [0.1, 0.37, 0.5, 0.9] {
            assert!((cubic_weights(t).iter().sum::<f64>() - 1.0).abs() < 1e-12);
        }
        // PyTorch's formula by hand for out (0, 1) of a 4 → 6 resize (sf 1.5) in x, 4 → 4 in y.
        let y = resize_bicubic(&x, 1.0, 1.5);
        assert_eq!(y.shape, vec![1, 2, 4, 6]);
        let src: f64 = 1.5 / 1.5 - 0.5; // (1 + 0.5)/1.5 − 0.5 = 0.5
        let w = cubic_weights(src - src.floor());
        let row = |xx: isize| x.data[xx.clamp(0, 3) as usize] as f64;
        let want: f64 = (0..4).map(|k| w[k] * row(k as isize - 1)).sum();
        assert!((y.data[1] as f64 - want).abs() < 1e-6);
        // a = −0.75 at t = 0.5: [−0.09375, 0.59375, 0.59375, −0.09375].
        let w = cubic_weights(0.5);
        assert!((w[0] + 0.09375).abs() < 1e-12 && (w[1] - 0.59375).abs() < 1e-12);
    }

    #[test]
    fn pos_embed_resize_keeps_the_cls_token_and_the_p_by_p_case() {
        let pe = t(&[1, 17, 3], |i| (i as f32 * 0.37).sin());
        assert_eq!(resize_bicubic_pos_embed(&pe, 4, 4), pe);
        let r = resize_bicubic_pos_embed(&pe, 2, 6);
        assert_eq!(r.shape, vec![1, 13, 3]);
        assert_eq!(&r.data[..3], &pe.data[..3]);
        // Token (row 1, col 0), channel 2 by the formula: sf_h = 2.1/4, sf_w = 6.1/4.
        let (sh, sw) = (2.1f64 / 4.0, 6.1f64 / 4.0);
        let (ry, rx): (f64, f64) = (1.5 / sh - 0.5, 0.5 / sw - 0.5);
        let (wy, wx) = (cubic_weights(ry - ry.floor()), cubic_weights(rx - rx.floor()));
        let at = |yy: f64, xx: f64| {
            let (yy, xx) = (yy.clamp(0.0, 3.0) as usize, xx.clamp(0.0, 3.0) as usize);
            pe.data[(1 + yy * 4 + xx) * 3 + 2] as f64
        };
        let mut want = 0.0;
        for (a, wa) in wy.iter().enumerate() {
            for (b, wb) in wx.iter().enumerate() {
                want += wa * wb * at(ry.floor() + a as f64 - 1.0, rx.floor() + b as f64 - 1.0);
            }
        }
        assert!((r.data[(1 + 6) * 3 + 2] as f64 - want).abs() < 1e-6);
    }

    #[test]
    fn pixel_shuffle_index_mapping() {
        let x = t(&[1, 8, 1, 2], |i| i as f32); // C = 2, r = 2
        let y = pixel_shuffle(&x, 2);
        assert_eq!(y.shape, vec![1, 2, 2, 4]);
        // out[c, i, w·2 + j] = in[c·4 + i·2 + j, 0, w] = (c·4 + i·2 + j)·2 + w
        for c in 0..2 {
            for i in 0..2 {
                for xx in 0..4 {
                    let want = ((c * 4 + i * 2 + xx % 2) * 2 + xx / 2) as f32;
                    assert_eq!(y.data[(c * 2 + i) * 4 + xx], want);
                }
            }
        }
    }

    #[test]
    fn token_image_transposes_and_concat() {
        let x = t(&[2, 3, 2, 2], |i| i as f32);
        let tok = image_to_tokens(&x);
        assert_eq!(tok.shape, vec![2, 4, 3]);
        assert_eq!(tok.data[(4 + 1) * 3 + 2], x.data[(3 + 2) * 4 + 1]);
        assert_eq!(tokens_to_image(&tok, 2, 2), x);
        let c = concat_last(
            &HostTensor::new([2, 1], vec![1.0, 2.0]),
            &HostTensor::new([2, 2], vec![3.0, 4.0, 5.0, 6.0]),
        );
        assert_eq!(c.data, vec![1.0, 3.0, 4.0, 2.0, 5.0, 6.0]);
    }

    #[test]
    fn parallel_split_gives_the_sequential_result() {
        let x = t(&[600, 64], |i| ((i * 31) % 17) as f32 * 0.1);
        let w = t(&[128, 64], |i| ((i * 7) % 13) as f32 * 0.05 - 0.3);
        let y = linear(&x, &w, None);
        for r in [0, 301, 599] {
            for o in [0, 77, 127] {
                let s = dot(&x.data[r * 64..(r + 1) * 64], &w.data[o * 64..(o + 1) * 64]) as f32;
                assert_eq!(y.data[r * 128 + o], s);
            }
        }
    }
}

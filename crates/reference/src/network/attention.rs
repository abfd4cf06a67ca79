//! Multi-head attention with per-head q/k LayerNorm and VGGT's 2D RoPE, and the
//! pre-norm LayerScale block (MODEL.md §5.1, §5.4).

use super::ops::{add, count_multiply_adds, dot, gelu, layer_norm, linear, par_chunks, softmax};
use s2smvs_network::{
    Attention, Block, HostTensor, LayerNorm, LayerScale, Linear, Mlp, ROPE_BASE, ROPE_OFFSET,
};

/// The patch grid a frame block's tokens come from: token `n` is at row `n / width`,
/// column `n % width`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PatchGrid {
    pub height: usize,
    pub width: usize,
}

/// VGGT's 2D RoPE of one head vector (`RotaryPositionEmbedding2D`): the head dimension
/// is split in halves, the first rotated by position `y`, the second by `x`. Within a
/// half of size `d_half`, the frequencies are `ROPE_BASE^(−2k/d_half)` for
/// k = 0..d_half/2−1 and pairs are rotate-half style: element k pairs with
/// k + d_half/2 (`out_k = a cos − b sin`, `out_{k+d_half/2} = b cos + a sin`).
/// Positions are as applied: the trunk passes patch row + 1 and column + 1.
pub fn rope_2d(v: &mut [f32], y: usize, x: usize) {
    let half = v.len() / 2;
    let quarter = half / 2;
    assert!(half * 2 == v.len() && quarter * 2 == half, "RoPE needs head_dim divisible by 4");
    for (part, pos) in [(0, y), (1, x)] {
        let o = part * half;
        for k in 0..quarter {
            let theta = pos as f64 * ROPE_BASE.powf(-2.0 * k as f64 / half as f64);
            let (sin, cos) = theta.sin_cos();
            let (a, b) = (v[o + k] as f64, v[o + quarter + k] as f64);
            v[o + k] = (a * cos - b * sin) as f32;
            v[o + quarter + k] = (b * cos + a * sin) as f32;
        }
    }
}

/// Scaled dot-product attention within groups: `q, k, v [G, N, heads·head_dim]`
/// (head-major within a token, as PyTorch's `reshape(B, N, heads, head_dim)`), softmax
/// over the N keys of the same group with scale `head_dim^−0.5`. Output has q's layout.
pub fn scaled_dot_product_attention(
    q: &HostTensor,
    k: &HostTensor,
    v: &HostTensor,
    heads: usize,
) -> HostTensor {
    let [g, n, c] = q.dims();
    assert!(k.shape == q.shape && v.shape == q.shape, "sdpa: q/k/v shapes differ");
    let hd = c / heads;
    let scale = (hd as f64).powf(-0.5);
    // q·k and p·v for every query against the n keys of its group.
    count_multiply_adds(2 * g * n * n * c);
    let mut out = vec![0.0f32; g * n * c];
    par_chunks(&mut out, c, 2 * n * c, |row, o| {
        let group = row / n;
        let keys = group * n..(group + 1) * n;
        let mut p = vec![0.0f64; n];
        for h in 0..heads {
            let qh = &q.data[row * c + h * hd..row * c + (h + 1) * hd];
            for (pj, j) in p.iter_mut().zip(keys.clone()) {
                *pj = dot(qh, &k.data[j * c + h * hd..j * c + (h + 1) * hd]) * scale;
            }
            softmax(&mut p);
            for d in 0..hd {
                let s: f64 = keys.clone().zip(&p).map(|(j, pj)| pj * v.data[j * c + h * hd + d] as f64).sum();
                o[h * hd + d] = s as f32;
            }
        }
    });
    HostTensor::new([g, n, c], out)
}

fn lin(x: &HostTensor, l: &Linear) -> HostTensor {
    linear(x, &l.weight, l.bias.as_ref())
}

fn norm(x: &HostTensor, n: &LayerNorm) -> HostTensor {
    layer_norm(x, &n.weight, &n.bias, n.eps)
}

/// Self-attention over groups of tokens `x [G, N, C]` (G = V views for the frame block,
/// G = 1 over all V·N tokens for the global block): `qkv` (rows q, k, v), per-head q/k
/// LayerNorm when the module has them, 2D RoPE on q and k when `rope` gives the patch
/// grid (position row + 1, column + 1), SDPA, `proj`.
pub fn attention(x: &HostTensor, attn: &Attention, rope: Option<PatchGrid>) -> HostTensor {
    let [g, n, c] = x.dims();
    let heads = attn.heads;
    let hd = c / heads;
    let qkv = lin(x, &attn.qkv);
    let split = |which: usize| {
        let mut data = Vec::with_capacity(g * n * c);
        for row in qkv.data.chunks(3 * c) {
            data.extend_from_slice(&row[which * c..(which + 1) * c]);
        }
        HostTensor::new([g * n * heads, hd], data)
    };
    let (mut q, mut k, v) = (split(0), split(1), split(2));
    if let Some(qn) = &attn.q_norm {
        q = norm(&q, qn);
    }
    if let Some(kn) = &attn.k_norm {
        k = norm(&k, kn);
    }
    if let Some(grid) = rope {
        assert_eq!(grid.height * grid.width, n, "RoPE grid {grid:?} does not hold {n} tokens");
        for t in [&mut q, &mut k] {
            for (i, head) in t.data.chunks_mut(hd).enumerate() {
                let token = (i / heads) % n;
                rope_2d(head, token / grid.width + ROPE_OFFSET, token % grid.width + ROPE_OFFSET);
            }
        }
    }
    let shape = [g, n, c];
    let o = scaled_dot_product_attention(&q.reshape(shape), &k.reshape(shape), &v.reshape(shape), heads);
    lin(&o, &attn.proj)
}

/// `fc2(GELU(fc1 x))`.
pub fn mlp(x: &HostTensor, m: &Mlp) -> HostTensor {
    lin(&gelu(&lin(x, &m.fc1)), &m.fc2)
}

fn scaled(x: &HostTensor, ls: &LayerScale) -> HostTensor {
    let c = ls.gamma.numel();
    HostTensor::new(
        x.shape.clone(),
        x.data.iter().enumerate().map(|(i, v)| v * ls.gamma.data[i % c]).collect(),
    )
}

/// Pre-norm block: `x += ls1·attn(norm1 x)`, then `x += ls2·mlp(norm2 x)`.
pub fn block(x: &HostTensor, b: &Block, rope: Option<PatchGrid>) -> HostTensor {
    let x = add(x, &scaled(&attention(&norm(x, &b.norm1), &b.attn, rope), &b.ls1));
    add(&x, &scaled(&mlp(&norm(&x, &b.norm2), &b.mlp), &b.ls2))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn vecn(n: usize, seed: usize) -> Vec<f32> {
        (0..n).map(|i| (((i + 3 * seed) * 2654435761usize % 1000) as f32 / 500.0) - 1.0).collect()
    }

    fn d(a: &[f32], b: &[f32]) -> f64 {
        dot(a, b)
    }

    #[test]
    fn rope_preserves_norms_and_depends_only_on_relative_position() {
        let q0 = vecn(32, 1);
        let k0 = vecn(32, 2);
        let mut q = q0.clone();
        rope_2d(&mut q, 5, 9);
        assert!((d(&q, &q) - d(&q0, &q0)).abs() < 1e-4);
        // Position 0 is the identity.
        let mut z = q0.clone();
        rope_2d(&mut z, 0, 0);
        assert_eq!(z, q0);
        let score = |(qy, qx): (usize, usize), (ky, kx): (usize, usize)| {
            let (mut q, mut k) = (q0.clone(), k0.clone());
            rope_2d(&mut q, qy, qx);
            rope_2d(&mut k, ky, kx);
            d(&q, &k)
        };
        let a = score((3, 7), (1, 2));
        let b = score((13, 10), (11, 5));
        assert!((a - b).abs() < 1e-4, "{a} vs {b}");
        assert!((score((3, 7), (1, 2)) - score((3, 7), (2, 1))).abs() > 1e-3);
    }

    #[test]
    fn rope_rotates_pairs_half_apart_with_the_vggt_frequencies() {
        // head_dim 16: halves of 8, pairs (k, k + 4), frequencies 100^(−2k/8).
        let mut v = vec![0.0f32; 16];
        v[1] = 1.0; // first half (row), k = 1
        v[8 + 2] = 1.0; // second half (column), k = 2
        rope_2d(&mut v, 3, 2);
        let (t1, t2) = (3.0 * 100f64.powf(-2.0 / 8.0), 2.0 * 100f64.powf(-4.0 / 8.0));
        assert!((v[1] as f64 - t1.cos()).abs() < 1e-6 && (v[5] as f64 - t1.sin()).abs() < 1e-6);
        assert!((v[10] as f64 - t2.cos()).abs() < 1e-6 && (v[14] as f64 - t2.sin()).abs() < 1e-6);
        assert!(v.iter().enumerate().all(|(i, x)| [1, 5, 10, 14].contains(&i) || *x == 0.0));
    }

    #[test]
    fn attention_with_one_key_returns_its_value_and_is_a_convex_mix() {
        let v = HostTensor::new([1, 1, 4], vec![1.0, -2.0, 3.0, 0.5]);
        let q = HostTensor::new([1, 1, 4], vec![10.0, 0.0, -3.0, 1.0]);
        let k = HostTensor::new([1, 1, 4], vec![0.0, 7.0, 1.0, 1.0]);
        assert_eq!(scaled_dot_product_attention(&q, &k, &v, 2).data, v.data);
        // Two keys, one head of dim 2: weights softmax(q·k/√2).
        let q = HostTensor::new([1, 2, 2], vec![1.0, 0.0, 0.0, 1.0]);
        let k = HostTensor::new([1, 2, 2], vec![2.0, 0.0, 0.0, 0.0]);
        let v = HostTensor::new([1, 2, 2], vec![1.0, 0.0, 0.0, 1.0]);
        let o = scaled_dot_product_attention(&q, &k, &v, 1);
        let w = 1.0 / (1.0 + (-(2.0f64).sqrt()).exp());
        assert!((o.data[0] as f64 - w).abs() < 1e-6 && (o.data[1] as f64 - (1.0 - w)).abs() < 1e-6);
        assert!((o.data[2] - 0.5).abs() < 1e-6 && (o.data[3] - 0.5).abs() < 1e-6);
        // Groups do not see each other.
        let q = HostTensor::new([2, 1, 2], vec![1.0, 1.0, 1.0, 1.0]);
        let v = HostTensor::new([2, 1, 2], vec![1.0, 2.0, 3.0, 4.0]);
        assert_eq!(scaled_dot_product_attention(&q, &q, &v, 1).data, v.data);
    }
}

// classical_depth.wgsl — weight-free depth from per-view volumes (MODEL.md §4).
//
// winner_take_all:    per cell of volumes [V, T, h, w]: j* = first argmax over T, refined
//                     by the vertex of the parabola through C[j*-1..j*+1] when strictly
//                     concave; depth = exp(log d_min + log_span * j / (T-1)), confidence
//                     C[j*]; depth 0 where confidence < min_confidence.
//                     One thread per (view, cell).
// upsample_log_depth: [V, h, w] -> [V, H, W] at pixel centres (align_corners = false,
//                     taps clamped): depth bilinear in log depth over the valid taps,
//                     invalid where the nearest tap is; confidence plainly bilinear.
//                     One thread per (view, full-size pixel).
// Bindings: 0 params, 1 volumes, 2 cell depth (rw), 3 cell confidence (rw),
//           4 depth [V,H,W] (rw), 5 confidence [V,H,W] (rw). Each entry uses its own.
// Dispatch: ceil(threads / 64) workgroups, folded.

struct Params {
    views: u32,
    hypotheses: u32,
    width: u32,        // cell grid w, h
    height: u32,
    full_width: u32,   // upsampled W, H
    full_height: u32,
    min_confidence: f32,
    log_min_depth: f32,
    log_span: f32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> volumes: array<f32>;
@group(0) @binding(2) var<storage, read_write> cell_depth: array<f32>;
@group(0) @binding(3) var<storage, read_write> cell_confidence: array<f32>;
@group(0) @binding(4) var<storage, read_write> depth: array<f32>;
@group(0) @binding(5) var<storage, read_write> confidence: array<f32>;

@compute @workgroup_size(WORKGROUP)
fn winner_take_all(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>,
                   @builtin(num_workgroups) groups: vec3<u32>) {
    let i = thread_index(wid, lid, groups);
    let cells = params.width * params.height;
    let view = i / cells;
    if (view >= params.views) {
        return;
    }
    let cell = i - view * cells;
    let column = view * params.hypotheses * cells + cell;
    var best = 0u;
    var best_cost = volumes[column];
    for (var j = 1u; j < params.hypotheses; j++) {
        let c = volumes[column + j * cells];
        if (c > best_cost) {
            best = j;
            best_cost = c;
        }
    }
    var index = f32(best);
    if (best > 0u && best + 1u < params.hypotheses) {
        let a = volumes[column + (best - 1u) * cells];
        let c = volumes[column + (best + 1u) * cells];
        let curvature = a - 2.0 * best_cost + c;
        if (curvature < 0.0) {
            index += 0.5 * (a - c) / curvature;
        }
    }
    let t = index / f32(max(params.hypotheses, 2u) - 1u);
    cell_depth[i] = select(0.0, exp(params.log_min_depth + params.log_span * t), best_cost >= params.min_confidence);
    cell_confidence[i] = best_cost;
}

struct Taps {
    i0: u32,
    i1: u32,
    t: f32,
}

fn taps(i: u32, cells: u32, pixels: u32) -> Taps {
    let f = (f32(i) + 0.5) * f32(cells) / f32(pixels) - 0.5;
    let base = floor(f);
    let last = f32(cells - 1u);
    return Taps(u32(clamp(base, 0.0, last)), u32(clamp(base + 1.0, 0.0, last)), f - base);
}

@compute @workgroup_size(WORKGROUP)
fn upsample_log_depth(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>,
                      @builtin(num_workgroups) groups: vec3<u32>) {
    let i = thread_index(wid, lid, groups);
    let pixels = params.full_width * params.full_height;
    let view = i / pixels;
    if (view >= params.views) {
        return;
    }
    let pixel = i - view * pixels;
    let tx = taps(pixel % params.full_width, params.width, params.full_width);
    let ty = taps(pixel / params.full_width, params.height, params.full_height);
    let base = view * params.width * params.height;
    let index = array<u32, 4>(base + ty.i0 * params.width + tx.i0, base + ty.i0 * params.width + tx.i1,
                              base + ty.i1 * params.width + tx.i0, base + ty.i1 * params.width + tx.i1);
    let weight = array<f32, 4>((1.0 - tx.t) * (1.0 - ty.t), tx.t * (1.0 - ty.t), (1.0 - tx.t) * ty.t, tx.t * ty.t);
    var log_sum = 0.0;
    var valid_weight = 0.0;
    var conf = 0.0;
    for (var k = 0; k < 4; k++) {
        let d = cell_depth[index[k]];
        if (d > 0.0) {
            log_sum += weight[k] * log(d);
            valid_weight += weight[k];
        }
        conf += weight[k] * cell_confidence[index[k]];
    }
    let nearest = index[select(0u, 1u, tx.t >= 0.5) + select(0u, 2u, ty.t >= 0.5)];
    depth[i] = select(0.0, exp(log_sum / valid_weight), cell_depth[nearest] > 0.0);
    confidence[i] = conf;
}

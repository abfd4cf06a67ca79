// classical_depth.wgsl — weight-free depth from per-view volumes (MODEL.md §4).
//
// winner_take_all:    per cell of volumes [V, T, h, w]: j* = first argmax over T, refined
//                     by the vertex of the parabola through C[j*-1..j*+1] when strictly
//                     concave; depth = exp(log d_min + log_span * j / (T-1)), confidence
//                     C[j*]; depth 0 where confidence < min_confidence. For a sweep
//                     around a prior (sweep_step > 0) the range is per cell:
//                     log d_min = log prior - sweep_step (T-1)/2, log_span = sweep_step (T-1),
//                     and depth is 0 where the prior is; with keep_prior, a cell below
//                     min_confidence keeps the prior's depth instead of becoming
//                     invalid (a refinement that finds nothing better). The volumes hold views
//                     first_view .. first_view + V - 1; the cell maps hold all views.
//                     One thread per (view, cell).
// upsample_log_depth: [V, h, w] -> [V, H, W] at pixel centres (align_corners = false,
//                     taps clamped): depth bilinear in log depth over the valid taps,
//                     invalid where the nearest tap is; confidence plainly bilinear.
//                     With edge_log_threshold > 0 only taps within that log-depth
//                     distance of the nearest tap count, so that depth edges are not
//                     blended into depths that lie on neither surface.
//                     One thread per (view, full-size pixel).
// consistency_filter: keeps a pixel of depth [V,H,W] when at least min_views other views
//                     confirm it: its point lands in view j on a pixel whose own point,
//                     brought back, is within max_reprojection px and max_relative_depth
//                     of the original; writes filtered [V,H,W]. One thread per pixel.
// median_filter:      the median of the valid cell depths [V, h, w] in each
//                     (2 radius + 1)^2 window (invalid where none is valid), into
//                     `filtered`: it removes isolated outliers from a sweep's prior.
//                     One thread per (view, cell).
// Bindings: 0 params, 1 volumes, 2 cell depth (rw), 3 cell confidence (rw),
//           4 depth [V,H,W] (rw), 5 confidence [V,H,W] (rw), 6 prior depth [all V, h, w],
//           7 cameras [V], 8 filtered depth [V,H,W] (rw), 9 consistency (uniform).
//           Each entry uses its own.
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
    first_view: u32,
    sweep_step: f32,
    median_radius: u32,
    edge_log_threshold: f32,
    keep_prior: u32,
    _pad0: u32,
    _pad1: u32,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> volumes: array<f32>;
@group(0) @binding(2) var<storage, read_write> cell_depth: array<f32>;
@group(0) @binding(3) var<storage, read_write> cell_confidence: array<f32>;
@group(0) @binding(4) var<storage, read_write> depth: array<f32>;
@group(0) @binding(5) var<storage, read_write> confidence: array<f32>;
@group(0) @binding(6) var<storage, read> prior: array<f32>;
@group(0) @binding(7) var<storage, read> cameras: array<Camera>;
@group(0) @binding(8) var<storage, read_write> filtered: array<f32>;

struct Consistency {
    min_views: u32,
    max_reprojection: f32,
    max_relative_depth: f32,
    _pad: u32,
}

@group(0) @binding(9) var<uniform> consistency: Consistency;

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
    let out = params.first_view * cells + i;
    var log_min_depth = params.log_min_depth;
    var log_span = params.log_span;
    var valid = best_cost >= params.min_confidence;
    var fallback = 0.0;
    if (params.sweep_step > 0.0) {
        let p = prior[out];
        if (params.keep_prior != 0u) {
            fallback = p;
        }
        valid = valid && p > 0.0;
        log_span = params.sweep_step * f32(params.hypotheses - 1u);
        log_min_depth = log(max(p, 1e-30)) - 0.5 * log_span;
    }
    cell_depth[out] = select(fallback, exp(log_min_depth + log_span * t), valid);
    cell_confidence[out] = best_cost;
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
    let nearest = cell_depth[index[select(0u, 1u, tx.t >= 0.5) + select(0u, 2u, ty.t >= 0.5)]];
    let log_nearest = log(max(nearest, 1e-30));
    var log_sum = 0.0;
    var valid_weight = 0.0;
    var conf = 0.0;
    for (var k = 0; k < 4; k++) {
        let d = cell_depth[index[k]];
        let same_surface = params.edge_log_threshold <= 0.0 || abs(log(max(d, 1e-30)) - log_nearest) <= params.edge_log_threshold;
        if (d > 0.0 && same_surface) {
            log_sum += weight[k] * log(d);
            valid_weight += weight[k];
        }
        conf += weight[k] * cell_confidence[index[k]];
    }
    depth[i] = select(0.0, exp(log_sum / valid_weight), nearest > 0.0);
    confidence[i] = conf;
}

@compute @workgroup_size(WORKGROUP)
fn consistency_filter(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>,
                      @builtin(num_workgroups) groups: vec3<u32>) {
    let i = thread_index(wid, lid, groups);
    let w = params.full_width;
    let h = params.full_height;
    let pixels = w * h;
    let view = i / pixels;
    if (view >= params.views) {
        return;
    }
    let d = depth[i];
    if (d <= 0.0) {
        filtered[i] = 0.0;
        return;
    }
    let p = i - view * pixels;
    let cam = cameras[view];
    let pixel = vec2<f32>(f32(p % w) + 0.5, f32(p / w) + 0.5);
    let point = cam.centre.xyz + d * camera_ray(cam, pixel);
    var agreeing = 0u;
    for (var j = 0u; j < params.views; j++) {
        if (j == view) {
            continue;
        }
        let other = cameras[j];
        let x = other.rotation * point + other.translation.xyz;
        if (x.z <= 0.0) {
            continue;
        }
        let q = other.intrinsics.xy * x.xy / x.z + other.intrinsics.zw;
        if (any(q < vec2<f32>(0.0)) || q.x >= f32(w) || q.y >= f32(h)) {
            continue;
        }
        let qi = vec2<u32>(q);
        let dj = depth[j * pixels + qi.y * w + qi.x];
        if (dj <= 0.0) {
            continue;
        }
        let back_world = other.centre.xyz + dj * camera_ray(other, vec2<f32>(qi) + 0.5);
        let back = cam.rotation * back_world + cam.translation.xyz;
        if (back.z <= 0.0) {
            continue;
        }
        let reprojected = cam.intrinsics.xy * back.xy / back.z + cam.intrinsics.zw;
        if (length(reprojected - pixel) <= consistency.max_reprojection
            && abs(back.z - d) / d <= consistency.max_relative_depth) {
            agreeing += 1u;
        }
    }
    filtered[i] = select(0.0, d, agreeing >= consistency.min_views);
}

const MAX_WINDOW: u32 = 25u;

@compute @workgroup_size(WORKGROUP)
fn median_filter(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>,
                 @builtin(num_workgroups) groups: vec3<u32>) {
    let i = thread_index(wid, lid, groups);
    let cells = params.width * params.height;
    let view = i / cells;
    if (view >= params.views) {
        return;
    }
    let cell = i - view * cells;
    let x = i32(cell % params.width);
    let y = i32(cell / params.width);
    let r = i32(min(params.median_radius, 2u));
    var window: array<f32, 25>;
    var n = 0u;
    for (var dy = -r; dy <= r; dy++) {
        for (var dx = -r; dx <= r; dx++) {
            let sx = x + dx;
            let sy = y + dy;
            if (sx < 0 || sy < 0 || sx >= i32(params.width) || sy >= i32(params.height)) {
                continue;
            }
            let d = cell_depth[view * cells + u32(sy) * params.width + u32(sx)];
            if (d > 0.0) {
                // Insertion keeps the window sorted.
                var k = n;
                while (k > 0u && window[k - 1u] > d) {
                    window[k] = window[k - 1u];
                    k--;
                }
                window[k] = d;
                n++;
            }
        }
    }
    filtered[i] = select(0.0, window[n / 2u], n > 0u);
}

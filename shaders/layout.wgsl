// layout.wgsl — the network's data movements and input normalisations (MODEL.md §0, §3, §5).
//
// strided_copy:       out[o(b, i, j)] = in[s(b, i, j)] (+ addend[a(b, i, j)]) over the
//                     extent B x I x J, where each of o, s, a is base + b·sb + i·si + j·sj.
//                     Covers tokens [B, N, C] <-> channel-first [B, C, h, w] (a transpose:
//                     one side's j stride is the other's row length), writing a token tensor
//                     into a channel range of a wider one (concatenation, one call per part),
//                     dropping or prepending the cls token (row offsets), and adding a
//                     broadcast position embedding while doing so (addend b stride 0).
// normalise_images:   ImageNet normalisation (x − mean[c]) / std[c] of RGB in [0, 1],
//                     images [B, 3, H, W]; extent = (B, 3, H·W).
// normalise_features: channel-first features [V, C, h, w] of views first .. first + count
//                     → pixel-major [count, h, w, C], each pixel's vector divided by its L2
//                     norm over channels (a zero vector stays zero); extent = (count, C, h·w,
//                     first). This is the layout the cost-volume kernels read.
// patchify:           non-overlapping p x p patches of channel-first [B, C, H, W] as rows
//                     [B·gh·gw, row]: patch (b, py, px) holds x[b, c, py·p + ky, px·p + kx]
//                     at column (c·p + ky)·p + kx, zeros from C·p² to `row` (a multiple of
//                     4), so that a stride-p convolution (the patch embeds) runs as the
//                     matmul by its weight [Cout, C·p²]. Rows first .. first + R of the
//                     patch grid, written from row 0 (chunks that fit a binding):
//                     extent = (R, C, p, row), in_stride = (H, W, gh, gw), out_stride.x = first.
// Bindings: 0 params, 1 input, 2 addend (strided_copy with has_addend), 3 output (rw).
// Dispatch: one thread per output element (strided_copy: per run of COPY_RUN along j;
//           normalise_features: per pixel; patchify: per patch row of p values, (row,
//           c, ky)), ceil(threads / 64) workgroups, folded.

struct Params {
    extent: vec4<u32>,     // B, I, J, and has_addend (strided_copy) or first view (features)
    out_stride: vec4<u32>, // b, i, j strides and base, in elements
    in_stride: vec4<u32>,
    add_stride: vec4<u32>,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> input: array<f32>;
@group(0) @binding(2) var<storage, read> addend: array<f32>;
@group(0) @binding(3) var<storage, read_write> output: array<f32>;

fn strided(stride: vec4<u32>, index: vec3<u32>) -> u32 {
    return stride.w + dot(stride.xyz, index);
}

// Consecutive j per strided_copy thread: the index's divisions (scalar on a CPU
// rasteriser: there is no SIMD integer division) are paid once per run, not per element.
const COPY_RUN: u32 = 16u;

@compute @workgroup_size(WORKGROUP)
fn strided_copy(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>,
                @builtin(num_workgroups) groups: vec3<u32>) {
    let t = thread_index(wid, lid, groups);
    let e = params.extent;
    let runs = (e.z + COPY_RUN - 1u) / COPY_RUN;
    if (t >= e.x * e.y * runs) {
        return;
    }
    let first = vec3<u32>(t / (e.y * runs), (t / runs) % e.y, (t % runs) * COPY_RUN);
    let source = strided(params.in_stride, first);
    let add = strided(params.add_stride, first);
    let to = strided(params.out_stride, first);
    for (var r = 0u; r < COPY_RUN; r++) {
        if (first.z + r < e.z) {
            var value = input[source + r * params.in_stride.z];
            if (e.w != 0u) {
                value += addend[add + r * params.add_stride.z];
            }
            output[to + r * params.out_stride.z] = value;
        }
    }
}

const IMAGE_MEAN = vec3<f32>(0.485, 0.456, 0.406);
const IMAGE_STD = vec3<f32>(0.229, 0.224, 0.225);

@compute @workgroup_size(WORKGROUP)
fn normalise_images(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>,
                    @builtin(num_workgroups) groups: vec3<u32>) {
    let t = thread_index(wid, lid, groups);
    let e = params.extent;
    if (t >= e.x * 3u * e.z) {
        return;
    }
    let c = (t / e.z) % 3u;
    output[t] = (input[t] - IMAGE_MEAN[c]) / IMAGE_STD[c];
}

@compute @workgroup_size(WORKGROUP)
fn normalise_features(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>,
                      @builtin(num_workgroups) groups: vec3<u32>) {
    let t = thread_index(wid, lid, groups);
    let e = params.extent;
    let channels = e.y;
    let pixels = e.z;
    if (t >= e.x * pixels) {
        return;
    }
    let view = t / pixels;
    let pixel = t % pixels;
    let source = (e.w + view) * channels * pixels + pixel;
    var squares = 0.0;
    for (var c = 0u; c < channels; c++) {
        let v = input[source + c * pixels];
        squares += v * v;
    }
    let norm = sqrt(squares);
    let scale = select(0.0, 1.0 / norm, norm > 0.0);
    for (var c = 0u; c < channels; c++) {
        output[t * channels + c] = input[source + c * pixels] * scale;
    }
}

@compute @workgroup_size(WORKGROUP)
fn patchify(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>,
            @builtin(num_workgroups) groups: vec3<u32>) {
    let t = thread_index(wid, lid, groups);
    let e = params.extent;
    let channels = e.y;
    let p = e.z;
    if (t >= e.x * channels * p) {
        return;
    }
    let row = t / (channels * p);
    let c = (t / p) % channels;
    let ky = t % p;
    let size = params.in_stride;
    let index = params.out_stride.x + row;
    let b = index / (size.z * size.w);
    let py = (index / size.w) % size.z;
    let px = index % size.w;
    let source = ((b * channels + c) * size.x + py * p + ky) * size.y + px * p;
    let start = row * e.w + (c * p + ky) * p;
    for (var kx = 0u; kx < p; kx++) {
        output[start + kx] = input[source + kx];
    }
    // The last run of a row also writes the row's zero padding.
    if (c == channels - 1u && ky == p - 1u) {
        for (var k = channels * p * p; k < e.w; k++) {
            output[row * e.w + k] = 0.0;
        }
    }
}

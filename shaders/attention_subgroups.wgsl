// attention_subgroups.wgsl — attention.wgsl's fused attention with online softmax, for CPU
// rasterisers whose subgroups are SUBGROUP_LANES = 8 lanes (lavapipe at 256 bits).
// attention.wgsl is compiled in front of this file: the same Params, bindings, query
// state and online-softmax step; only the loading of keys and values differs. A module
// of its own because subgroup builtins do not validate on a device without subgroups.
//
// Why subgroups: in attention_registers every lane of a subgroup walks the same keys of
// the same head and loads each key and value itself, and on lavapipe each storage load
// is a scalar loop over the lanes. Here the 8 lanes of a subgroup serve 8 neighbouring
// blocks of 4·LANE_GROUPS queries of one (sequence, head); for every 8 keys each lane
// loads one key and its value, and subgroupBroadcast (a register shuffle) hands them to
// all lanes: a key is loaded once per subgroup instead of once per lane. The online
// softmax takes four keys per step (attention.wgsl's takes two), so each query's
// accumulator is rescaled, loaded and stored once per four keys. Measured on lavapipe at
// ViT-B shapes: four keys per step ~15% faster than two, eight slower; 16 keys per loop
// iteration (two per lane) ~15% slower.
// Queries per lane: each loaded key serves more queries with more of them, and the body
// runs from L2 at any of these sizes (ARCHITECTURE.md), so what else decides is the
// padding of the last 8-lane block. 28 per lane (a 224-query block: 0.3% padding on a
// 1564-token frame and on the 12512-token global sequence, against 2% and 1% for 20)
// ran ~8% faster than 20 on frames and ~4% on the global sequence (medians of five
// alternating runs), ~4% per query-key pair; 32 (12% padding per frame) was no faster
// on the global sequence, and 20 had been ~7% faster than 16 and than 24, 12 slower.
// Where 28's block pads much more (1369 tokens at 518 x 518: 1568 against 1440), 20
// costs less, so both are compiled and the host picks per sequence length.
// Bodies small enough for the L1 instruction cache (8 queries per lane, 1 or 2 keys per
// step, each lane loading an eighth of every key) measured no faster (ARCHITECTURE.md,
// the llvmpipe facts).
// Keys and values come as texels, read-only storage textures that attention_kv_texels
// fills from k and v before each attention. A storage load on lavapipe (Mesa 22.3, AVX2)
// is a loop over the lanes that writes each lane's value into the vector through the
// stack, a store-forwarding stall per component: on a Zen 3 host those loads held ~17%
// of the 28-query kernel's samples, though each lane loads one key per 8 keys and 224
// queries. A texel read is inlined and loads the 8 lanes' vec4 whole. With the copy,
// counted in the same runs, the kernel ran 21–32% faster there (`cargo xtask
// bench-kernels --only attention`, alternating). (Texel K/V had measured no faster on an
// AVX-512 host, read as sampled textures, whose fetch is a 152-instruction call.)
//
// Bindings: those of attention.wgsl, and 5 key_texels, 6 value_texels (read-only
// storage textures of TEXEL_ROW texels a row, K's and V's vec4 in order); the key loop
// reads the texels, k and v stay bound because the query loads share attention.wgsl's
// loader. attention_kv_texels: 0 params, 2 k, 3 v, 7 and 8 the same textures (write).
// Dispatch: attention_kv_texels one thread per vec4 of k, ceil(batches·tokens·heads·
// HEAD_DIM/4 / 64) workgroups of 64, folded; attention_subgroups one subgroup per
// (sequence, head, 8 query blocks), folded 1D over whole workgroups:
// ceil(batches·heads·ceil(ceil(tokens/(4·LANE_GROUPS))/8)·8 / 64) workgroups of 64. The
// host picks this variant only where the device has subgroups of exactly 8 lanes.

const SUBGROUP_LANES: u32 = 8u;

// K and V as texels, vec4 i of k or v (its [B·N, heads·head_dim] layout) at texel
// (i % TEXEL_ROW, i / TEXEL_ROW): attention_kv_texels copies them there before each
// attention. The power-of-two row makes the coordinates a mask and a shift, and a
// texture of 4096 x 16384 texels holds 1 GiB, past any storage binding.
const TEXEL_ROW: u32 = 4096u;

@group(0) @binding(5) var key_texels: texture_storage_2d<rgba32float, read>;
@group(0) @binding(6) var value_texels: texture_storage_2d<rgba32float, read>;
@group(0) @binding(7) var key_texels_out: texture_storage_2d<rgba32float, write>;
@group(0) @binding(8) var value_texels_out: texture_storage_2d<rgba32float, write>;

fn texel_of(i: u32) -> vec2<u32> {
    return vec2(i % TEXEL_ROW, i / TEXEL_ROW);
}

@compute @workgroup_size(WORKGROUP)
fn attention_kv_texels(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>,
                       @builtin(num_workgroups) groups: vec3<u32>) {
    let i = thread_index(wid, lid, groups);
    if (i >= params.batches * params.tokens * params.heads * quads()) {
        return;
    }
    textureStore(key_texels_out, texel_of(i), k[i]);
    textureStore(value_texels_out, texel_of(i), v[i]);
}

// `which` (K or V) is a constant at every call, so the branch folds away.
fn texel_vec(which: u32, at: u32) -> vec4<f32> {
    if (which == K) { return textureLoad(key_texels, texel_of(at)); }
    return textureLoad(value_texels, texel_of(at));
}

fn texel_part(which: u32, at: u32) -> mat4x4<f32> {
    return mat4x4<f32>(texel_vec(which, at), texel_vec(which, at + 1u), texel_vec(which, at + 2u),
                       texel_vec(which, at + 3u));
}

// load_head's head from the texels (parts past HEAD_DIM stay zero).
fn texel_head(which: u32, at: u32) -> Head {
    var h: Head;
    h.part0 = texel_part(which, at);
    if (HEAD_DIM > 16u) { h.part1 = texel_part(which, at + 4u); }
    if (HEAD_DIM > 32u) { h.part2 = texel_part(which, at + 8u); }
    if (HEAD_DIM > 48u) { h.part3 = texel_part(which, at + 12u); }
    return h;
}

// subgroupBroadcast takes a constant lane: `lane` must be a constant at every call, so
// that the switch folds away once the call is inlined.
fn part_from(m: mat4x4<f32>, lane: u32) -> mat4x4<f32> {
    switch lane {
        case 0u: { return mat4x4<f32>(subgroupBroadcast(m[0], 0u), subgroupBroadcast(m[1], 0u), subgroupBroadcast(m[2], 0u), subgroupBroadcast(m[3], 0u)); }
        case 1u: { return mat4x4<f32>(subgroupBroadcast(m[0], 1u), subgroupBroadcast(m[1], 1u), subgroupBroadcast(m[2], 1u), subgroupBroadcast(m[3], 1u)); }
        case 2u: { return mat4x4<f32>(subgroupBroadcast(m[0], 2u), subgroupBroadcast(m[1], 2u), subgroupBroadcast(m[2], 2u), subgroupBroadcast(m[3], 2u)); }
        case 3u: { return mat4x4<f32>(subgroupBroadcast(m[0], 3u), subgroupBroadcast(m[1], 3u), subgroupBroadcast(m[2], 3u), subgroupBroadcast(m[3], 3u)); }
        case 4u: { return mat4x4<f32>(subgroupBroadcast(m[0], 4u), subgroupBroadcast(m[1], 4u), subgroupBroadcast(m[2], 4u), subgroupBroadcast(m[3], 4u)); }
        case 5u: { return mat4x4<f32>(subgroupBroadcast(m[0], 5u), subgroupBroadcast(m[1], 5u), subgroupBroadcast(m[2], 5u), subgroupBroadcast(m[3], 5u)); }
        case 6u: { return mat4x4<f32>(subgroupBroadcast(m[0], 6u), subgroupBroadcast(m[1], 6u), subgroupBroadcast(m[2], 6u), subgroupBroadcast(m[3], 6u)); }
        default: { return mat4x4<f32>(subgroupBroadcast(m[0], 7u), subgroupBroadcast(m[1], 7u), subgroupBroadcast(m[2], 7u), subgroupBroadcast(m[3], 7u)); }
    }
}

// The head `h` of lane `lane` (parts past HEAD_DIM stay zero; the branches fold).
fn head_from(h: Head, lane: u32) -> Head {
    var r: Head;
    r.part0 = part_from(h.part0, lane);
    if (HEAD_DIM > 16u) { r.part1 = part_from(h.part1, lane); }
    if (HEAD_DIM > 32u) { r.part2 = part_from(h.part2, lane); }
    if (HEAD_DIM > 48u) { r.part3 = part_from(h.part3, lane); }
    return r;
}

// A lane's queries: LANE_GROUPS of attention_registers' groups of four, 5 or 7 (20 or 28
// queries; the host picks per sequence length, attention.rs). Groups past LANE_GROUPS are
// neither loaded, updated nor stored (the branches fold at pipeline creation).
override LANE_GROUPS: u32 = 7u;

struct Queries {
    g0: QueryGroup,
    g1: QueryGroup,
    g2: QueryGroup,
    g3: QueryGroup,
    g4: QueryGroup,
    g5: QueryGroup,
    g6: QueryGroup,
}

// acc·c + Σ_i p_i·v_i over four keys, column by column.
fn blend4(acc: mat4x4<f32>, c: f32, p: vec4<f32>, v0: mat4x4<f32>, v1: mat4x4<f32>, v2: mat4x4<f32>,
          v3: mat4x4<f32>) -> mat4x4<f32> {
    var r: mat4x4<f32>;
    for (var j = 0; j < 4; j++) {
        r[j] = fma(vec4(p.w), v3[j], fma(vec4(p.z), v2[j], fma(vec4(p.y), v1[j], fma(vec4(p.x), v0[j], acc[j] * c))));
    }
    return r;
}

// Four keys and values, held by lanes t … t + 3.
struct Keys4 {
    k0: Head, k1: Head, k2: Head, k3: Head,
    v0: Head, v1: Head, v2: Head, v3: Head,
}

// attention.wgsl's online-softmax step over four keys instead of two: one rescale of the
// accumulator, and one load and store of it, per four keys. Keys not `valid` (past the
// sequence) score NONE and weigh exactly 0.
fn attend4(query: Query, keys: Keys4, valid: vec4<bool>) -> Query {
    let scores = vec4(head_dot(query.q, keys.k0), head_dot(query.q, keys.k1), head_dot(query.q, keys.k2),
                      head_dot(query.q, keys.k3));
    let s = select(vec4(NONE), scores, valid);
    let m = query.running.x;
    let top = max(m, max(max(s.x, s.y), max(s.z, s.w)));
    let c = exp(m - top);
    let p = exp(s - vec4(top));
    var next = query;
    next.running = vec2(top, fma(query.running.y, c, (p.x + p.y) + (p.z + p.w)));
    next.acc.part0 = blend4(query.acc.part0, c, p, keys.v0.part0, keys.v1.part0, keys.v2.part0, keys.v3.part0);
    if (HEAD_DIM > 16u) { next.acc.part1 = blend4(query.acc.part1, c, p, keys.v0.part1, keys.v1.part1, keys.v2.part1, keys.v3.part1); }
    if (HEAD_DIM > 32u) { next.acc.part2 = blend4(query.acc.part2, c, p, keys.v0.part2, keys.v1.part2, keys.v2.part2, keys.v3.part2); }
    if (HEAD_DIM > 48u) { next.acc.part3 = blend4(query.acc.part3, c, p, keys.v0.part3, keys.v1.part3, keys.v2.part3, keys.v3.part3); }
    return next;
}

fn attend4_group(g: QueryGroup, keys: Keys4, valid: vec4<bool>) -> QueryGroup {
    return QueryGroup(attend4(g.a, keys, valid), attend4(g.b, keys, valid), attend4(g.c, keys, valid),
                      attend4(g.d, keys, valid));
}

// Keys j0 + t … j0 + t + 3 (held by lanes t … t + 3, `t` a constant) for all the lane's
// queries. Keys past the sequence weigh exactly 0 (attend4), even where all four are:
// key j0 < n came first in this loop iteration, so the running max is a real score by
// then and the state passes through unchanged (c = 1, p = 0). No branch skips such a
// quad: lavapipe runs both sides of every branch under a lane mask, so the skip only
// added a masked write of all the queries' state (measured ~10% slower).
fn attend_quad(qs: Queries, keys: Head, values: Head, t: u32, j0: u32, n: u32) -> Queries {
    let valid = vec4(j0 + t) + vec4(0u, 1u, 2u, 3u) < vec4(n);
    let k = Keys4(head_from(keys, t), head_from(keys, t + 1u), head_from(keys, t + 2u), head_from(keys, t + 3u),
                  head_from(values, t), head_from(values, t + 1u), head_from(values, t + 2u),
                  head_from(values, t + 3u));
    var next = Queries(attend4_group(qs.g0, k, valid), attend4_group(qs.g1, k, valid),
                       attend4_group(qs.g2, k, valid), attend4_group(qs.g3, k, valid),
                       attend4_group(qs.g4, k, valid), qs.g5, qs.g6);
    if (LANE_GROUPS > 5u) { next.g5 = attend4_group(qs.g5, k, valid); }
    if (LANE_GROUPS > 6u) { next.g6 = attend4_group(qs.g6, k, valid); }
    return next;
}

@compute @workgroup_size(WORKGROUP)
fn attention_subgroups(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>,
                       @builtin(num_workgroups) groups: vec3<u32>,
                       @builtin(subgroup_invocation_id) lane: u32) {
    let subgroup = thread_index(wid, lid, groups) / SUBGROUP_LANES;
    let n = params.tokens;
    let lane_queries = 4u * LANE_GROUPS;
    let blocks = (n + lane_queries - 1u) / lane_queries;
    let subgroup_blocks = (blocks + SUBGROUP_LANES - 1u) / SUBGROUP_LANES;
    // Every lane of a subgroup has the same head and sequence. Subgroups past the end redo
    // the last (sequence, head) and store nothing; lanes past the last block redo its
    // last query (start_query clamps) and store nothing (finish_query checks).
    let head = (subgroup / subgroup_blocks) % params.heads;
    let sequence = min(subgroup / (subgroup_blocks * params.heads), params.batches - 1u);
    let stores = subgroup < params.batches * params.heads * subgroup_blocks;
    let first = sequence * n;
    let token = ((subgroup % subgroup_blocks) * SUBGROUP_LANES + lane) * lane_queries;
    var qs: Queries;
    qs.g0 = start_group(first, token, head);
    qs.g1 = start_group(first, token + 4u, head);
    qs.g2 = start_group(first, token + 8u, head);
    qs.g3 = start_group(first, token + 12u, head);
    qs.g4 = start_group(first, token + 16u, head);
    if (LANE_GROUPS > 5u) { qs.g5 = start_group(first, token + 20u, head); }
    if (LANE_GROUPS > 6u) { qs.g6 = start_group(first, token + 24u, head); }
    for (var j0 = 0u; j0 < n; j0 += SUBGROUP_LANES) {
        let key = head_offset(first + min(j0 + lane, n - 1u), head);
        let keys = texel_head(K, key);
        let values = texel_head(V, key);
        qs = attend_quad(qs, keys, values, 0u, j0, n);
        qs = attend_quad(qs, keys, values, 4u, j0, n);
    }
    if (stores) {
        finish_group(first, token, head, qs.g0);
        finish_group(first, token + 4u, head, qs.g1);
        finish_group(first, token + 8u, head, qs.g2);
        finish_group(first, token + 12u, head, qs.g3);
        finish_group(first, token + 16u, head, qs.g4);
        if (LANE_GROUPS > 5u) { finish_group(first, token + 20u, head, qs.g5); }
        if (LANE_GROUPS > 6u) { finish_group(first, token + 24u, head, qs.g6); }
    }
}

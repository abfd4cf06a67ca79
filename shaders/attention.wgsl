// attention.wgsl — fused multi-head scaled dot-product attention with online softmax
// (MODEL.md §5.1, §5.4): out = softmax(q·kᵀ · head_dim^−0.5) · v per head, within each of
// `batches` independent sequences of `tokens` tokens (frame attention: one sequence per
// view; global attention: one sequence of all V·N tokens). The score matrix is never
// stored: each query keeps a running max m, a running sum l of exp(s − m) and the
// exp-weighted sum of values, rescaled by exp(m_old − m_new) when the max grows, and
// divides by l at the end. q and k arrive already normalised and rotated (the frame
// block's q/k LayerNorm and RoPE: normalization.wgsl, head_norm_rope).
//
// Layouts: q, k, v and out [batches·tokens, heads·head_dim] as vec4 (the q, k and v
// Linear outputs as they are; out as PyTorch's transpose(1, 2).reshape(B, N, C)). q, k
// and v are three bindings rather than one fused qkv so that each fits a storage binding
// on its own: at 16 base-size views the fused [V·N, 3C] is 230 MB, above lavapipe's
// 128 MiB, while q, k and v are 77 MB each. head_dim is the pipeline constant
// HEAD_DIM, one of 16, 32, 48, 64: a head is held as four mat4 (16 values each), those
// past HEAD_DIM folded away at pipeline creation.
//
// Bindings: 0 params, 1 q, 2 k, 3 v (read), 4 out (rw).
// Variants, picked per adapter by the host:
// - attention_registers (CPU rasterisers such as lavapipe): every storage load there is
//   a scalar loop over the SIMD lanes, so each invocation serves QUERIES = 16 consecutive
//   queries of one (sequence, head) and reuses every key and value it loads 16 times.
//   State lives in mat4 variables with constant indices only (arrays indexed in loops
//   would spill to scratch memory). No workgroup memory, no barriers.
//   Dispatch: one thread per (sequence, head, block of 16 queries), folded 1D:
//   ceil(batches·heads·ceil(tokens/16) / 64) workgroups of 64.
// - attention_tiled (GPUs): a workgroup of 64 threads serves 64 consecutive queries of
//   one (sequence, head), one query per thread; keys and values pass through workgroup
//   memory TILE_KEYS at a time. Dispatch: (ceil(tokens/64), heads, batches) workgroups.

override HEAD_DIM: u32 = 64u;

struct Params {
    batches: u32,
    tokens: u32, // per sequence
    heads: u32,
    scale: f32,  // head_dim^−0.5
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> q: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> k: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> v: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read_write> out: array<vec4<f32>>;

// One head vector as four mat4: part i holds dimensions 16i … 16i + 15, its column j
// dimensions 16i + 4j … 16i + 4j + 3.
struct Head {
    part0: mat4x4<f32>,
    part1: mat4x4<f32>,
    part2: mat4x4<f32>,
    part3: mat4x4<f32>,
}

// One query's state: its (scaled) q, the running weighted sum of values, and the
// running (max, sum) of its scores.
struct Query {
    q: Head,
    acc: Head,
    running: vec2<f32>,
}

// Below every real score; finite so that exp(NONE − m) is a clean 0, never NaN.
const NONE: f32 = -3.0e38;

fn quads() -> u32 {
    return HEAD_DIM / 4u;
}

const Q: u32 = 0u;
const K: u32 = 1u;
const V: u32 = 2u;

// Offset (in vec4) of head `head` of token `token` in q, k, v or out.
fn head_offset(token: u32, head: u32) -> u32 {
    return (token * params.heads + head) * quads();
}

// WGSL functions cannot take storage pointers, so the tensor is picked by `which` (Q, K
// or V); every call in the registers kernel passes a constant, which folds away.
fn load_vec(which: u32, at: u32) -> vec4<f32> {
    if (which == Q) { return q[at]; }
    if (which == K) { return k[at]; }
    return v[at];
}

fn load_part(which: u32, at: u32) -> mat4x4<f32> {
    return mat4x4<f32>(load_vec(which, at), load_vec(which, at + 1u), load_vec(which, at + 2u),
                       load_vec(which, at + 3u));
}

// Parts past HEAD_DIM stay zero (the branches fold at pipeline creation).
fn load_head(which: u32, at: u32) -> Head {
    var h: Head;
    h.part0 = load_part(which, at);
    if (HEAD_DIM > 16u) { h.part1 = load_part(which, at + 4u); }
    if (HEAD_DIM > 32u) { h.part2 = load_part(which, at + 8u); }
    if (HEAD_DIM > 48u) { h.part3 = load_part(which, at + 12u); }
    return h;
}

fn part_dot(a: mat4x4<f32>, b: mat4x4<f32>) -> vec4<f32> {
    return fma(a[3], b[3], fma(a[2], b[2], fma(a[1], b[1], a[0] * b[0])));
}

fn head_dot(a: Head, b: Head) -> f32 {
    var d = part_dot(a.part0, b.part0);
    if (HEAD_DIM > 16u) { d += part_dot(a.part1, b.part1); }
    if (HEAD_DIM > 32u) { d += part_dot(a.part2, b.part2); }
    if (HEAD_DIM > 48u) { d += part_dot(a.part3, b.part3); }
    return d.x + d.y + d.z + d.w;
}

// acc·c + p0·v0 + p1·v1, column by column.
fn blend(acc: mat4x4<f32>, c: f32, p0: f32, v0: mat4x4<f32>, p1: f32, v1: mat4x4<f32>) -> mat4x4<f32> {
    return mat4x4<f32>(
        fma(vec4(p1), v1[0], fma(vec4(p0), v0[0], acc[0] * c)),
        fma(vec4(p1), v1[1], fma(vec4(p0), v0[1], acc[1] * c)),
        fma(vec4(p1), v1[2], fma(vec4(p0), v0[2], acc[2] * c)),
        fma(vec4(p1), v1[3], fma(vec4(p0), v0[3], acc[3] * c)),
    );
}

// The online-softmax step of one query over two keys (k1 absent unless `second`): one
// rescale of the accumulator per pair rather than per key. Queries pass by value
// throughout: WGSL lets a call take a pointer only to a whole variable, not to a member.
fn attend(query: Query, k0: Head, v0: Head, k1: Head, v1: Head, second: bool) -> Query {
    let s0 = head_dot(query.q, k0);
    let s1 = select(NONE, head_dot(query.q, k1), second);
    let m = query.running.x;
    let top = max(m, max(s0, s1));
    let c = exp(m - top);
    let p0 = exp(s0 - top);
    let p1 = exp(s1 - top);
    var next = query;
    next.running = vec2(top, fma(query.running.y, c, p0 + p1));
    next.acc.part0 = blend(query.acc.part0, c, p0, v0.part0, p1, v1.part0);
    if (HEAD_DIM > 16u) { next.acc.part1 = blend(query.acc.part1, c, p0, v0.part1, p1, v1.part1); }
    if (HEAD_DIM > 32u) { next.acc.part2 = blend(query.acc.part2, c, p0, v0.part2, p1, v1.part2); }
    if (HEAD_DIM > 48u) { next.acc.part3 = blend(query.acc.part3, c, p0, v0.part3, p1, v1.part3); }
    return next;
}

// The query of token `token` (clamped into the sequence: padding queries repeat the
// last one and are never stored), its q scaled.
fn start_query(first: u32, token: u32, head: u32) -> Query {
    var query: Query;
    let h = load_head(Q, head_offset(first + min(token, params.tokens - 1u), head));
    let s = params.scale;
    query.q = Head(h.part0 * s, h.part1 * s, h.part2 * s, h.part3 * s);
    query.running = vec2(NONE, 0.0);
    return query;
}

fn finish_query(first: u32, token: u32, head: u32, query: Query) {
    if (token >= params.tokens) {
        return;
    }
    let at = head_offset(first + token, head);
    let inverse = 1.0 / query.running.y;
    let acc = query.acc;
    for (var j = 0u; j < 4u; j++) {
        out[at + j] = acc.part0[j] * inverse;
        if (HEAD_DIM > 16u) { out[at + 4u + j] = acc.part1[j] * inverse; }
        if (HEAD_DIM > 32u) { out[at + 8u + j] = acc.part2[j] * inverse; }
        if (HEAD_DIM > 48u) { out[at + 12u + j] = acc.part3[j] * inverse; }
    }
}

// ---- attention_registers ---------------------------------------------------------------

const QUERIES: u32 = 16u;

// Four queries, so that the kernel names 4 groups rather than 16 queries.
struct QueryGroup {
    a: Query,
    b: Query,
    c: Query,
    d: Query,
}

fn start_group(first: u32, token: u32, head: u32) -> QueryGroup {
    return QueryGroup(
        start_query(first, token, head),
        start_query(first, token + 1u, head),
        start_query(first, token + 2u, head),
        start_query(first, token + 3u, head),
    );
}

fn attend_group(g: QueryGroup, k0: Head, v0: Head, k1: Head, v1: Head, second: bool) -> QueryGroup {
    return QueryGroup(
        attend(g.a, k0, v0, k1, v1, second),
        attend(g.b, k0, v0, k1, v1, second),
        attend(g.c, k0, v0, k1, v1, second),
        attend(g.d, k0, v0, k1, v1, second),
    );
}

fn finish_group(first: u32, token: u32, head: u32, g: QueryGroup) {
    finish_query(first, token, head, g.a);
    finish_query(first, token + 1u, head, g.b);
    finish_query(first, token + 2u, head, g.c);
    finish_query(first, token + 3u, head, g.d);
}

@compute @workgroup_size(WORKGROUP)
fn attention_registers(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>,
                       @builtin(num_workgroups) groups: vec3<u32>) {
    let i = thread_index(wid, lid, groups);
    let n = params.tokens;
    let blocks = (n + QUERIES - 1u) / QUERIES;
    // Neighbouring lanes take neighbouring query blocks of one head, so the keys and
    // values they all read are the same cache lines. Threads past the end redo the last
    // block and store nothing.
    let block = i % blocks;
    let head = (i / blocks) % params.heads;
    let sequence = min(i / (blocks * params.heads), params.batches - 1u);
    let stores = i < params.batches * params.heads * blocks;
    let first = sequence * n;
    let token = block * QUERIES;
    var g0 = start_group(first, token, head);
    var g1 = start_group(first, token + 4u, head);
    var g2 = start_group(first, token + 8u, head);
    var g3 = start_group(first, token + 12u, head);
    for (var j = 0u; j < n; j += 2u) {
        let second = j + 1u < n;
        let j1 = first + min(j + 1u, n - 1u);
        let k0 = load_head(K, head_offset(first + j, head));
        let v0 = load_head(V, head_offset(first + j, head));
        let k1 = load_head(K, head_offset(j1, head));
        let v1 = load_head(V, head_offset(j1, head));
        g0 = attend_group(g0, k0, v0, k1, v1, second);
        g1 = attend_group(g1, k0, v0, k1, v1, second);
        g2 = attend_group(g2, k0, v0, k1, v1, second);
        g3 = attend_group(g3, k0, v0, k1, v1, second);
    }
    if (stores) {
        finish_group(first, token, head, g0);
        finish_group(first, token + 4u, head, g1);
        finish_group(first, token + 8u, head, g2);
        finish_group(first, token + 12u, head, g3);
    }
}

// ---- attention_tiled -------------------------------------------------------------------

const TILE_KEYS: u32 = 32u;   // keys (and values) staged per step
const TILE_THREADS: u32 = 64u;

// Staged keys then values: key t of the tile at tile[t * 16 …], value t at
// tile[(TILE_KEYS + t) * 16 …], 16 vec4 per head whatever HEAD_DIM (16 KiB).
var<workgroup> tile: array<vec4<f32>, 1024>;

fn staged_part(at: u32) -> mat4x4<f32> {
    return mat4x4<f32>(tile[at], tile[at + 1u], tile[at + 2u], tile[at + 3u]);
}

fn staged_head(slot: u32) -> Head {
    let at = slot * 16u;
    var h: Head;
    h.part0 = staged_part(at);
    if (HEAD_DIM > 16u) { h.part1 = staged_part(at + 4u); }
    if (HEAD_DIM > 32u) { h.part2 = staged_part(at + 8u); }
    if (HEAD_DIM > 48u) { h.part3 = staged_part(at + 12u); }
    return h;
}

@compute @workgroup_size(64)
fn attention_tiled(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>) {
    let n = params.tokens;
    let head = wid.y;
    let first = wid.z * n;
    let token = wid.x * TILE_THREADS + lid.x;
    var query = start_query(first, token, head);
    for (var j0 = 0u; j0 < n; j0 += TILE_KEYS) {
        // Thread t stages vec4 t, t+64, … of the tile's keys and values; keys past the
        // end stage the last one again (they are masked out below).
        for (var e = lid.x; e < 2u * TILE_KEYS * 16u; e += TILE_THREADS) {
            let slot = e / 16u;
            let quad = e % 16u;
            let is_value = slot >= TILE_KEYS;
            let key = first + min(j0 + slot % TILE_KEYS, n - 1u);
            if (quad < quads()) {
                tile[e] = load_vec(select(K, V, is_value), head_offset(key, head) + quad);
            }
        }
        workgroupBarrier();
        let count = min(TILE_KEYS, n - j0);
        for (var t = 0u; t < count; t += 2u) {
            let second = t + 1u < count;
            let t1 = min(t + 1u, count - 1u);
            query = attend(query, staged_head(t), staged_head(TILE_KEYS + t), staged_head(t1), staged_head(TILE_KEYS + t1), second);
        }
        workgroupBarrier();
    }
    finish_query(first, token, head, query);
}

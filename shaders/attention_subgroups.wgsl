// attention_subgroups.wgsl — attention.wgsl's fused attention with online softmax, for CPU
// rasterisers whose subgroups are SUBGROUP_LANES = 8 lanes (lavapipe at 256 bits).
// attention.wgsl is compiled in front of this file: the same Params, bindings, query
// state and online-softmax step; only the loading of keys and values differs. A module
// of its own because subgroup builtins do not validate on a device without subgroups.
//
// Why subgroups: in attention_registers every lane of a subgroup walks the same keys of
// the same head and loads each key and value itself, and on lavapipe each storage load
// is a scalar loop over the lanes. Here the 8 lanes of a subgroup serve 8 neighbouring
// blocks of QUERIES queries of one (sequence, head); for every 8 keys each lane loads
// one key and its value, and subgroupBroadcast (a register shuffle) hands them to all
// lanes: a key is loaded once per subgroup instead of once per lane.
//
// Bindings: those of attention.wgsl. Dispatch: one subgroup per (sequence, head, 8 query
// blocks), folded 1D over whole workgroups:
// ceil(batches·heads·ceil(ceil(tokens/16)/8)·8 / 64) workgroups of 64. The host picks
// this variant only where the device has subgroups of exactly 8 lanes.

const SUBGROUP_LANES: u32 = 8u;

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

// A lane's QUERIES = 16 queries (attention_registers' four groups).
struct Queries {
    g0: QueryGroup,
    g1: QueryGroup,
    g2: QueryGroup,
    g3: QueryGroup,
}

// Keys j0 + t and j0 + t + 1 (held by lanes t and t + 1, `t` a constant) for all 16
// queries; keys past the sequence are left out. `j0 + t < n` is the same on every lane,
// so the branch keeps the subgroup together.
fn attend_pair(qs: Queries, keys: Head, values: Head, t: u32, j0: u32, n: u32) -> Queries {
    if (j0 + t >= n) {
        return qs;
    }
    let second = j0 + t + 1u < n;
    let k0 = head_from(keys, t);
    let v0 = head_from(values, t);
    let k1 = head_from(keys, t + 1u);
    let v1 = head_from(values, t + 1u);
    return Queries(attend_group(qs.g0, k0, v0, k1, v1, second), attend_group(qs.g1, k0, v0, k1, v1, second),
                   attend_group(qs.g2, k0, v0, k1, v1, second), attend_group(qs.g3, k0, v0, k1, v1, second));
}

@compute @workgroup_size(WORKGROUP)
fn attention_subgroups(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>,
                       @builtin(num_workgroups) groups: vec3<u32>,
                       @builtin(subgroup_invocation_id) lane: u32) {
    let subgroup = thread_index(wid, lid, groups) / SUBGROUP_LANES;
    let n = params.tokens;
    let blocks = (n + QUERIES - 1u) / QUERIES;
    let subgroup_blocks = (blocks + SUBGROUP_LANES - 1u) / SUBGROUP_LANES;
    // Every lane of a subgroup has the same head and sequence. Subgroups past the end redo
    // the last (sequence, head) and store nothing; lanes past the last block redo its
    // last query (start_query clamps) and store nothing (finish_query checks).
    let head = (subgroup / subgroup_blocks) % params.heads;
    let sequence = min(subgroup / (subgroup_blocks * params.heads), params.batches - 1u);
    let stores = subgroup < params.batches * params.heads * subgroup_blocks;
    let first = sequence * n;
    let token = ((subgroup % subgroup_blocks) * SUBGROUP_LANES + lane) * QUERIES;
    var qs = Queries(start_group(first, token, head), start_group(first, token + 4u, head),
                     start_group(first, token + 8u, head), start_group(first, token + 12u, head));
    for (var j0 = 0u; j0 < n; j0 += SUBGROUP_LANES) {
        let key = head_offset(first + min(j0 + lane, n - 1u), head);
        let keys = load_head(K, key);
        let values = load_head(V, key);
        qs = attend_pair(qs, keys, values, 0u, j0, n);
        qs = attend_pair(qs, keys, values, 2u, j0, n);
        qs = attend_pair(qs, keys, values, 4u, j0, n);
        qs = attend_pair(qs, keys, values, 6u, j0, n);
    }
    if (stores) {
        finish_group(first, token, head, qs.g0);
        finish_group(first, token + 4u, head, qs.g1);
        finish_group(first, token + 8u, head, qs.g2);
        finish_group(first, token + 12u, head, qs.g3);
    }
}

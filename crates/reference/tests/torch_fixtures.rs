//! The CPU reference against an independent PyTorch implementation of MODEL.md
//! (`xtask/python/s2smvs_torch.py`; fixtures written by `xtask/python/make_fixtures.py`).
//!
//! `tests/fixtures/network_tiny.safetensors` holds tiny-config weights (§6 names, F32),
//! a 3-view 56 x 84 scene (`input.*`, cameras NOT rebased) and PyTorch's intermediates
//! and outputs (`output.*`). Every stage is compared twice:
//! - isolated: the Rust stage is fed PyTorch's input of that stage, so an error
//!   points at the stage itself;
//! - end to end: the Rust forward from the images, so accumulated error is bounded too.
//!
//! `tests/fixtures/network_tiny_da2_bf16.safetensors` holds the same weights rounded to
//! BF16 under DA2's `pretrained.` prefix (with `mask_token` and I64 `num_batches_tracked`)
//! and PyTorch's depth for those weights: it checks the loader's widening end to end.
//!
//! The fixture files carry `input.*` / `output.*` next to the weights, which a strict §6
//! loader refuses as extra tensors; the test therefore copies the weight tensors (bytes
//! and dtypes unchanged) into a temporary file and opens that with `Weights::open`.
//! The reader below is a minimal safetensors parser (8-byte header length, JSON header,
//! raw little-endian data): this crate has no dev-dependency on the `safetensors` crate.
//!
//! Tolerances. Both sides compute the geometry in f64; PyTorch's network is f32 with
//! f32 (blocked) accumulation, the reference f32 with f64 accumulation. A length-K f32 dot
//! product has a typical relative error ~sqrt(K)·6e-8 (K ≤ 1536 here: ~2e-6); ten or so
//! such layers, LayerNorms (which rescale by 1/std), softmax and GELU compound that to
//! ~1e-5 of the tensor's scale. The network stages are held to 1e-4 of the tensor's scale
//! (max |value|, at least 1); measured agreement is ~1e-6. Deliberate deviations in the
//! PyTorch side were all caught at the stage they were made in: RoPE base 10000 or its
//! halves swapped (trunk, 4e-2..8e-2), frame/global concat order (trunk, 0.7), ray-merge
//! concat order (merge, 0.6), cls position embedding dropped (encoder, 6e-2), tanh GELU
//! (encoder, 1.3e-4), align_corners=False in the DPT fusion (head, 0.2), pixel centres
//! without +0.5 (ray map, 7e-3), no L2 normalisation (matcher), u/v clamp 2.5 or z floor
//! 0.5 d_min (frustum box). Not observable here, by construction: the RoPE position
//! offset (+1; RoPE scores depend on position differences only, and the trunk has no
//! special tokens) and the head LayerNorm eps 1e-5 vs 1e-6 (token variances are O(1):
//! a ~5e-6 effect). Geometry stages compare f64 results stored as f32, so 1 f32 ulp (plus the
//! rounding of the f32 input cameras, identical on both sides) bounds them: 2e-6 relative.
//! Cost-volume cells whose value hangs on a discrete decision within rounding (a
//! projection within 1e-3 px of the image border, a point within 1e-3 cells of a box
//! face: the reference's `Sample::near_decision`) are excluded and counted; the cost
//! itself is f64 from the f32 features on both sides (1e-6 isolated; end to end the
//! features differ by the matcher's f32 rounding, 1e-5).

use glam::{DMat3, DVec3};
use s2smvs_geometry::{rebase_to_first_view, scene_scale, Camera, DepthRange, Intrinsics};
use s2smvs_network::{Config, Model, Tensor, Weights};
use s2smvs_reference::cost_volume::{global_cost_volume, view_volumes, GlobalVolume, Sample};
use s2smvs_reference::features::FeatureMaps;
use s2smvs_reference::network::{
    dpt_head, embed, encoder, forward_with_intermediates, matcher, matching_features, merge,
    normalise_images, outputs, trunk, PatchGrid,
};
use s2smvs_reference::ray_map::ray_map;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

const MAIN: &str = "network_tiny.safetensors";
const BF16: &str = "network_tiny_da2_bf16.safetensors";

/// `tests/fixtures/NAME`, or `$S2SMVS_FIXTURE_DIR/NAME` (to check freshly generated
/// fixtures before replacing the committed ones).
fn fixture_path(name: &str) -> PathBuf {
    match std::env::var_os("S2SMVS_FIXTURE_DIR") {
        Some(dir) => PathBuf::from(dir).join(name),
        None => Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures").join(name),
    }
}

// ------------------------------------------------------------------------------------
// Minimal JSON + safetensors reading/writing
// ------------------------------------------------------------------------------------

#[derive(Debug, Clone)]
enum Json {
    Obj(Vec<(String, Json)>),
    Arr(Vec<Json>),
    Str(String),
    Num(f64),
    Other,
}

impl Json {
    fn get(&self, key: &str) -> Option<&Json> {
        match self {
            Json::Obj(m) => m.iter().find(|(k, _)| k == key).map(|(_, v)| v),
            _ => None,
        }
    }
    fn str(&self) -> &str {
        match self {
            Json::Str(s) => s,
            other => panic!("expected a JSON string, found {other:?}"),
        }
    }
    fn usizes(&self) -> Vec<usize> {
        match self {
            Json::Arr(a) => a
                .iter()
                .map(|v| match v {
                    Json::Num(n) => *n as usize,
                    other => panic!("expected a number, found {other:?}"),
                })
                .collect(),
            other => panic!("expected an array, found {other:?}"),
        }
    }
}

struct Parser<'a> {
    s: &'a [u8],
    i: usize,
}

impl Parser<'_> {
    fn ws(&mut self) {
        while self.i < self.s.len() && self.s[self.i].is_ascii_whitespace() {
            self.i += 1;
        }
    }
    fn eat(&mut self, c: u8) {
        self.ws();
        assert_eq!(self.s[self.i], c, "JSON: expected '{}' at byte {}", c as char, self.i);
        self.i += 1;
    }
    fn string(&mut self) -> String {
        self.eat(b'"');
        let mut out = Vec::new();
        loop {
            let c = self.s[self.i];
            self.i += 1;
            match c {
                b'"' => break,
                b'\\' => {
                    let e = self.s[self.i];
                    self.i += 1;
                    match e {
                        b'n' => out.push(b'\n'),
                        b't' => out.push(b'\t'),
                        b'r' => out.push(b'\r'),
                        b'b' => out.push(8),
                        b'f' => out.push(12),
                        b'u' => {
                            let hex = std::str::from_utf8(&self.s[self.i..self.i + 4]).unwrap();
                            self.i += 4;
                            let ch = char::from_u32(u32::from_str_radix(hex, 16).unwrap()).unwrap();
                            out.extend(ch.to_string().bytes());
                        }
                        other => out.push(other),
                    }
                }
                other => out.push(other),
            }
        }
        String::from_utf8(out).unwrap()
    }
    fn value(&mut self) -> Json {
        self.ws();
        match self.s[self.i] {
            b'{' => {
                self.i += 1;
                let mut m = Vec::new();
                self.ws();
                if self.s[self.i] == b'}' {
                    self.i += 1;
                    return Json::Obj(m);
                }
                loop {
                    let k = self.string();
                    self.eat(b':');
                    m.push((k, self.value()));
                    self.ws();
                    let c = self.s[self.i];
                    self.i += 1;
                    if c == b'}' {
                        return Json::Obj(m);
                    }
                    assert_eq!(c, b',', "JSON: expected ',' or '}}'");
                }
            }
            b'[' => {
                self.i += 1;
                let mut a = Vec::new();
                self.ws();
                if self.s[self.i] == b']' {
                    self.i += 1;
                    return Json::Arr(a);
                }
                loop {
                    a.push(self.value());
                    self.ws();
                    let c = self.s[self.i];
                    self.i += 1;
                    if c == b']' {
                        return Json::Arr(a);
                    }
                    assert_eq!(c, b',', "JSON: expected ',' or ']'");
                }
            }
            b'"' => Json::Str(self.string()),
            b't' | b'f' | b'n' => {
                while self.i < self.s.len() && self.s[self.i].is_ascii_alphabetic() {
                    self.i += 1;
                }
                Json::Other
            }
            _ => {
                let start = self.i;
                while self.i < self.s.len() && b"+-0123456789.eE".contains(&self.s[self.i]) {
                    self.i += 1;
                }
                Json::Num(std::str::from_utf8(&self.s[start..self.i]).unwrap().parse().unwrap())
            }
        }
    }
}

fn json_escape(s: &str) -> String {
    let mut o = String::from("\"");
    for c in s.chars() {
        match c {
            '"' => o.push_str("\\\""),
            '\\' => o.push_str("\\\\"),
            '\n' => o.push_str("\\n"),
            c if (c as u32) < 0x20 => o.push_str(&format!("\\u{:04x}", c as u32)),
            c => o.push(c),
        }
    }
    o.push('"');
    o
}

struct RawTensor {
    dtype: String,
    shape: Vec<usize>,
    bytes: Vec<u8>,
}

struct SafetensorsFile {
    metadata: BTreeMap<String, String>,
    tensors: BTreeMap<String, RawTensor>,
}

impl SafetensorsFile {
    fn read(path: &Path) -> SafetensorsFile {
        let bytes = std::fs::read(path).unwrap_or_else(|e| {
            panic!("{}: {e} (regenerate with `python3 xtask/python/make_fixtures.py`)", path.display())
        });
        let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
        let header = Parser { s: &bytes[8..8 + n], i: 0 }.value();
        let data = &bytes[8 + n..];
        let Json::Obj(entries) = header else { panic!("safetensors header is not an object") };
        let mut metadata = BTreeMap::new();
        let mut tensors = BTreeMap::new();
        for (name, v) in entries {
            if name == "__metadata__" {
                if let Json::Obj(m) = v {
                    for (k, s) in m {
                        metadata.insert(k, s.str().to_string());
                    }
                }
                continue;
            }
            let off = v.get("data_offsets").unwrap().usizes();
            tensors.insert(
                name,
                RawTensor {
                    dtype: v.get("dtype").unwrap().str().to_string(),
                    shape: v.get("shape").unwrap().usizes(),
                    bytes: data[off[0]..off[1]].to_vec(),
                },
            );
        }
        SafetensorsFile { metadata, tensors }
    }

    /// An F32 tensor, widened to f64 where the caller wants it.
    fn f32(&self, name: &str) -> Tensor {
        let t = self.tensors.get(name).unwrap_or_else(|| panic!("fixture lacks `{name}`"));
        assert_eq!(t.dtype, "F32", "{name}");
        let data = t.bytes.chunks_exact(4).map(|b| f32::from_le_bytes(b.try_into().unwrap())).collect();
        Tensor::new(t.shape.clone(), data)
    }

    /// Writes the tensors `keep` selects (bytes and dtypes as they are) with this file's
    /// metadata: a weights-only file for `Weights::open`.
    fn write_subset(&self, path: &Path, keep: impl Fn(&str) -> bool) {
        let size = |d: &str| match d {
            "F64" | "I64" => 8,
            "F32" | "I32" => 4,
            "F16" | "BF16" | "I16" => 2,
            _ => 1,
        };
        let mut names: Vec<&String> = self.tensors.keys().filter(|k| keep(k)).collect();
        names.sort_by_key(|k| (std::cmp::Reverse(size(&self.tensors[*k].dtype)), (*k).clone()));
        let mut header = String::from("{\"__metadata__\":{");
        let meta: Vec<String> =
            self.metadata.iter().map(|(k, v)| format!("{}:{}", json_escape(k), json_escape(v))).collect();
        header.push_str(&meta.join(","));
        header.push('}');
        let mut off = 0;
        for k in &names {
            let t = &self.tensors[*k];
            let shape: Vec<String> = t.shape.iter().map(|s| s.to_string()).collect();
            header.push_str(&format!(
                ",{}:{{\"dtype\":\"{}\",\"shape\":[{}],\"data_offsets\":[{},{}]}}",
                json_escape(k),
                t.dtype,
                shape.join(","),
                off,
                off + t.bytes.len()
            ));
            off += t.bytes.len();
        }
        header.push('}');
        while header.len() % 8 != 0 {
            header.push(' ');
        }
        let mut out = (header.len() as u64).to_le_bytes().to_vec();
        out.extend(header.as_bytes());
        for k in &names {
            out.extend(&self.tensors[*k].bytes);
        }
        std::fs::write(path, out).unwrap();
    }
}

fn is_weight(name: &str) -> bool {
    !(name.starts_with("input.") || name.starts_with("output."))
}

fn open_model(file: &SafetensorsFile, tag: &str) -> Model {
    let path =
        std::env::temp_dir().join(format!("s2smvs-torch-fixture-{tag}-{}.safetensors", std::process::id()));
    file.write_subset(&path, is_weight);
    let weights = Weights::open(&path);
    let _ = std::fs::remove_file(&path);
    let weights = weights.unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(weights.config(), &Config::tiny(), "fixture config");
    Model::new(weights).unwrap_or_else(|e| panic!("{e}"))
}

// ------------------------------------------------------------------------------------
// Scene and comparison helpers
// ------------------------------------------------------------------------------------

struct Scene {
    images: Tensor,
    cameras: Vec<Camera>,
    range: DepthRange,
    height: usize,
    width: usize,
}

fn scene(f: &SafetensorsFile) -> Scene {
    let images = f.f32("input.images");
    let [views, _, height, width] = images.dims();
    let (k, r, t) = (f.f32("input.K"), f.f32("input.R"), f.f32("input.t"));
    let cams: Vec<Camera> = (0..views)
        .map(|v| {
            let m = |a: &Tensor, i: usize, j: usize| a.data[v * 9 + i * 3 + j] as f64;
            Camera {
                intrinsics: Intrinsics { fx: m(&k, 0, 0), fy: m(&k, 1, 1), cx: m(&k, 0, 2), cy: m(&k, 1, 2) },
                // row-major [3, 3] → glam's column-major
                rotation: DMat3::from_cols(
                    DVec3::new(m(&r, 0, 0), m(&r, 1, 0), m(&r, 2, 0)),
                    DVec3::new(m(&r, 0, 1), m(&r, 1, 1), m(&r, 2, 1)),
                    DVec3::new(m(&r, 0, 2), m(&r, 1, 2), m(&r, 2, 2)),
                ),
                translation: DVec3::new(
                    t.data[v * 3] as f64,
                    t.data[v * 3 + 1] as f64,
                    t.data[v * 3 + 2] as f64,
                ),
                width: width as u32,
                height: height as u32,
            }
        })
        .collect();
    let mut cameras = rebase_to_first_view(&cams);
    // §0: view 0 becomes R = I, t = 0. `rebase_to_first_view` computes R0·R0ᵀ, which for
    // F32-stored rotations is I only to ~2.5e-8, and `forward` refuses anything farther
    // than 1e-9 from I; set it exactly (the PyTorch side does the same).
    cameras[0].rotation = DMat3::IDENTITY;
    cameras[0].translation = DVec3::ZERO;
    let range = DepthRange::from_baselines(&cameras).unwrap();
    Scene { images, cameras, range, height, width }
}

/// Max |got − want| over `want`'s elements (optionally masked), and that error relative
/// to the tensor's scale max(max |want|, 1); panics when it exceeds `rel`.
fn compare(stage: &str, got: &[f32], want: &Tensor, rel: f64, mask: Option<&[bool]>) -> f64 {
    assert_eq!(got.len(), want.numel(), "{stage}: {} values, fixture has {:?}", got.len(), want.shape);
    let scale = want.data.iter().fold(1.0f64, |m, v| m.max(v.abs() as f64));
    let (mut worst, mut at, mut compared) = (0.0f64, 0usize, 0usize);
    for (i, (g, w)) in got.iter().zip(&want.data).enumerate() {
        if mask.is_some_and(|m| !m[i]) {
            continue;
        }
        compared += 1;
        let e = (*g as f64 - *w as f64).abs();
        assert!(e.is_finite(), "{stage}: non-finite value at {i}: got {g}, want {w}");
        if e > worst {
            worst = e;
            at = i;
        }
    }
    let relative = worst / scale;
    eprintln!(
        "{stage:<34} max abs err {worst:.3e}  (/scale {scale:.3} = {relative:.3e}, tol {rel:.0e}) over {compared} values"
    );
    assert!(
        relative <= rel,
        "{stage}: max error {worst:.3e} at flat index {at} (got {}, want {}; shape {:?}) is {relative:.3e} of the \
         tensor's scale {scale:.3}, above {rel:.0e}",
        got[at],
        want.data[at],
        want.shape
    );
    worst
}

/// Channel-first `[V, C, h, w]` features as the reference's pixel-major maps.
fn feature_maps(t: &Tensor) -> FeatureMaps {
    let [views, c, h, w] = t.dims();
    let mut data = Vec::with_capacity(t.numel());
    for v in 0..views {
        for p in 0..h * w {
            for ch in 0..c {
                data.push(t.data[(v * c + ch) * h * w + p]);
            }
        }
    }
    FeatureMaps { views, width: w as u32, height: h as u32, channels: c, data }
}

fn channel_first(m: &FeatureMaps) -> Vec<f32> {
    let (h, w, c) = (m.height as usize, m.width as usize, m.channels);
    let mut out = vec![0.0f32; m.data.len()];
    for v in 0..m.views {
        for p in 0..h * w {
            for ch in 0..c {
                out[(v * c + ch) * h * w + p] = m.data[(v * h * w + p) * c + ch];
            }
        }
    }
    out
}

fn values(samples: &[Sample]) -> (Vec<f32>, Vec<bool>) {
    (samples.iter().map(|s| s.value as f32).collect(), samples.iter().map(|s| !s.near_decision).collect())
}

fn excluded(mask: &[bool]) -> usize {
    mask.iter().filter(|m| !**m).count()
}

const NET: f64 = 1e-4; // network stages, relative to the tensor's scale (see the header)
const GEOM: f64 = 2e-6; // f64 geometry stored as f32
const COST_ISOLATED: f64 = 1e-6;
const COST_END_TO_END: f64 = 1e-5;

// ------------------------------------------------------------------------------------
// Tests
// ------------------------------------------------------------------------------------

#[test]
fn reference_matches_pytorch_stage_by_stage() {
    let f = SafetensorsFile::read(&fixture_path(MAIN));
    let model = open_model(&f, "f32");
    let cfg = model.config.clone();
    let sc = scene(&f);
    let (h, w, t) = (sc.height, sc.width, cfg.hypotheses);
    let grid = PatchGrid { height: h / cfg.patch, width: w / cfg.patch };
    let cams = &sc.cameras;

    // §1 depth range (and, through the ray origins, the scene scale).
    let range = sc.range;
    compare("depth_range", &[range.min as f32, range.max as f32], &f.f32("output.depth_range"), GEOM, None);

    // §2 ray map.
    let scale = scene_scale(cams).unwrap();
    let rays = ray_map(cams, scale);
    compare("ray_map", &rays, &f.f32("output.ray_map"), GEOM, None);

    // §3 matcher features (L2-normalised), isolated = from the images.
    let normalised = normalise_images(&sc.images);
    let raw_features = matcher(&model.matcher, &normalised);
    let maps = matching_features(&raw_features);
    compare("matcher_features", &channel_first(&maps), &f.f32("output.matcher_features"), NET, None);

    // §3 frustum box and grid, then the global volume from PyTorch's features (isolated)
    // and from the reference's own (end to end).
    let torch_maps = feature_maps(&f.f32("output.matcher_features"));
    let global = global_cost_volume(&torch_maps, cams, &range, t).unwrap();
    let g = &global.grid;
    let lo = g.frustum.lo;
    let hi = g.frustum.hi;
    compare("frustum_lo", &[lo.x as f32, lo.y as f32, lo.z as f32], &f.f32("output.frustum_lo"), GEOM, None);
    compare("frustum_hi", &[hi.x as f32, hi.y as f32, hi.z as f32], &f.f32("output.frustum_hi"), GEOM, None);
    let cells = f.f32("output.grid_cells");
    assert_eq!(g.cells.map(|c| c as f32).to_vec(), cells.data, "grid cells (G_u, G_v, G_z)");
    let (gv, gmask) = values(&global.values);
    eprintln!(
        "global volume: {} of {} cells near a visibility decision, excluded",
        excluded(&gmask),
        gmask.len()
    );
    compare("global_volume (isolated)", &gv, &f.f32("output.global_volume"), COST_ISOLATED, Some(&gmask));
    let global_e2e = global_cost_volume(&maps, cams, &range, t).unwrap();
    assert_eq!(global_e2e.grid, global.grid);
    let (ge, emask) = values(&global_e2e.values);
    compare("global_volume (end to end)", &ge, &f.f32("output.global_volume"), COST_END_TO_END, Some(&emask));

    // §3 per-view volumes: sampled from PyTorch's global volume (isolated) and from the
    // reference's own (end to end).
    let (hc, wc) = (2 * h / cfg.patch, 2 * w / cfg.patch);
    let torch_global = GlobalVolume {
        grid: global.grid,
        values: f
            .f32("output.global_volume")
            .data
            .iter()
            .map(|v| Sample { value: *v as f64, near_decision: false })
            .collect(),
    };
    let (vv, vmask) = values(&view_volumes(&torch_global, cams, &range, t, wc as u32, hc as u32));
    eprintln!("view volumes: {} of {} samples near a box face, excluded", excluded(&vmask), vmask.len());
    compare("view_volumes (isolated)", &vv, &f.f32("output.view_volumes"), COST_ISOLATED, Some(&vmask));

    // §5.1 encoder.
    let enc = encoder(&model.encoder, &normalised);
    compare("encoder_tokens", &enc.data, &f.f32("output.encoder_tokens"), NET, None);

    // §5.2-5.3 ray and cost merges from PyTorch's encoder tokens, ray map and volumes.
    let ray_in = Tensor::new([cams.len(), 6, h, w], f.f32("output.ray_map").data);
    let x = merge(&model.ray_merge, &f.f32("output.encoder_tokens"), &embed(&ray_in, &model.ray_embed));
    let merged = merge(&model.cost_merge, &x, &embed(&f.f32("output.view_volumes"), &model.cost_embed));
    compare("merged_tokens (isolated)", &merged.data, &f.f32("output.merged_tokens"), NET, None);

    // §5.4 trunk from PyTorch's merged tokens.
    let steps = trunk(&model.trunk, &f.f32("output.merged_tokens"), grid);
    assert_eq!(steps.len(), cfg.steps);
    for (k, s) in steps.iter().enumerate() {
        let name = format!("output.trunk_step{}", k + 1);
        compare(&format!("trunk_step{} (isolated)", k + 1), &s.data, &f.f32(&name), NET, None);
    }

    // §5.5 head from PyTorch's trunk steps.
    let torch_steps: Vec<Tensor> = (1..=cfg.steps).map(|k| f.f32(&format!("output.trunk_step{k}"))).collect();
    let head = dpt_head(&model.head, &torch_steps, grid, h, w);
    compare("head_raw (isolated)", &head.data, &f.f32("output.head_raw"), NET, None);

    // §5.6 outputs from PyTorch's head output.
    let out = outputs(&f.f32("output.head_raw"), cams, &range);
    compare("depth (isolated)", &out.depth, &f.f32("output.depth"), GEOM, None);
    compare("points (isolated)", &out.points, &f.f32("output.points"), GEOM, None);
    compare("points_head (isolated)", &out.points_head, &f.f32("output.points_head"), GEOM, None);
    compare("confidence (isolated)", &out.confidence, &f.f32("output.confidence"), GEOM, None);

    // End to end: the reference's own forward from the images.
    let (out, inter) = forward_with_intermediates(&model, &sc.images.data, cams, &range).unwrap();
    assert!((inter.scene_scale - scale).abs() <= 1e-12 * scale);
    compare(
        "encoder_tokens (end to end)",
        &inter.encoder_tokens.data,
        &f.f32("output.encoder_tokens"),
        NET,
        None,
    );
    let (_, vmask_e2e) = values(&view_volumes(&global_e2e, cams, &range, t, wc as u32, hc as u32));
    compare(
        "view_volumes (end to end)",
        &inter.cost_volumes.data,
        &f.f32("output.view_volumes"),
        COST_END_TO_END,
        Some(&vmask_e2e),
    );
    compare("merged_tokens (end to end)", &inter.cost_tokens.data, &f.f32("output.merged_tokens"), NET, None);
    for (k, s) in inter.trunk_steps.iter().enumerate() {
        let name = format!("output.trunk_step{}", k + 1);
        compare(&format!("trunk_step{} (end to end)", k + 1), &s.data, &f.f32(&name), NET, None);
    }
    compare("head_raw (end to end)", &inter.head_output.data, &f.f32("output.head_raw"), NET, None);
    // depth = exp(log d_min + log(d_max/d_min) σ(x)): d(log D)/dx ≤ log(d_max/d_min)/4 ≈ 1.3,
    // so a 1e-4-of-scale head error (scale ~7) moves depth by ≤ ~1e-3 relative, i.e.
    // ≤ 1e-3 of depth's scale; points likewise; confidence = 1 + e^u is compared relative.
    compare("depth (end to end)", &out.depth, &f.f32("output.depth"), 1e-3, None);
    compare("points (end to end)", &out.points, &f.f32("output.points"), 1e-3, None);
    compare("points_head (end to end)", &out.points_head, &f.f32("output.points_head"), NET, None);
    let conf = f.f32("output.confidence");
    let ratio: Vec<f32> = out.confidence.iter().zip(&conf.data).map(|(g, w)| g / w).collect();
    compare(
        "confidence/torch (end to end)",
        &ratio,
        &Tensor::new(conf.shape.clone(), vec![1.0; conf.numel()]),
        1e-3,
        None,
    );
}

fn bf16_round(x: f32) -> f32 {
    // Round to nearest even, as torch's `.to(torch.bfloat16)` (no NaNs in the fixture).
    let b = x.to_bits();
    let r = b.wrapping_add(0x7fff + ((b >> 16) & 1)) & 0xffff_0000;
    f32::from_bits(r)
}

#[test]
fn bf16_da2_weights_widen_to_the_rounded_f32_weights_and_give_pytorch_depth() {
    let main = SafetensorsFile::read(&fixture_path(MAIN));
    let bf = SafetensorsFile::read(&fixture_path(BF16));
    assert!(bf.tensors.keys().any(|k| k.starts_with("pretrained.")), "DA2 prefix expected");
    assert!(bf.tensors.contains_key("pretrained.mask_token"));
    assert!(bf.tensors.contains_key("matcher.bn1.num_batches_tracked"));
    assert!(bf
        .tensors
        .iter()
        .filter(|(k, _)| is_weight(k))
        .all(|(k, t)| t.dtype == "BF16" || k.ends_with("num_batches_tracked")));

    // The loader widens BF16 exactly: every weight equals the BF16 rounding of the F32 one.
    let path =
        std::env::temp_dir().join(format!("s2smvs-torch-fixture-bf16w-{}.safetensors", std::process::id()));
    bf.write_subset(&path, is_weight);
    let weights = Weights::open(&path);
    let _ = std::fs::remove_file(&path);
    let weights = weights.unwrap_or_else(|e| panic!("{e}"));
    let mut checked = 0;
    for name in weights.names() {
        let got = weights.get(name).unwrap();
        let want = main.f32(name);
        assert_eq!(got.shape, want.shape, "{name}");
        for (g, w) in got.data.iter().zip(&want.data) {
            assert_eq!(g.to_bits(), bf16_round(*w).to_bits(), "{name}: widened {g} vs bf16({w})");
        }
        checked += 1;
    }
    eprintln!("{checked} BF16 tensors widened bit-exactly");

    let model = open_model(&bf, "bf16");
    let sc = scene(&main);
    let out = forward_with_intermediates(&model, &sc.images.data, &sc.cameras, &sc.range).unwrap().0;
    // End to end, as the F32 model's depth (see above).
    compare("bf16 model depth (end to end)", &out.depth, &bf.f32("output.depth"), 1e-3, None);
}

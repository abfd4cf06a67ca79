//! The PyTorch fixtures in `tests/fixtures/` (written by `xtask/python/make_fixtures.py`
//! from an independent PyTorch implementation of MODEL.md).
//!
//! - `network_tiny.safetensors`: tiny-config weights, F32, §6 names, as torch's
//!   `state_dict()` writes them (BatchNorm `num_batches_tracked` included).
//! - `network_tiny_io.safetensors`: the 3-view 56 x 84 scene (`input.images`, `input.K`,
//!   `input.R`, `input.t`; cameras as rendered, not rebased) and PyTorch's intermediates
//!   and outputs (`output.*`).
//! - `network_tiny_da2_bf16.safetensors`: the same weights rounded to BF16 under DA2's
//!   `pretrained.` prefix (with `mask_token`); `..._io` holds PyTorch's depth for them.
//!
//! The weights files are opened with [`Weights::open`] as any user's file would be.

use glam::{DMat3, DVec3};
use s2smvs_geometry::{rebase_to_first_view, Camera, DepthRange, Intrinsics};
use s2smvs_network::{Config, HostTensor, Model, Weights};
use safetensors::{Dtype, SafeTensors};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

pub const F32_WEIGHTS: &str = "network_tiny.safetensors";
pub const F32_IO: &str = "network_tiny_io.safetensors";
pub const BF16_WEIGHTS: &str = "network_tiny_da2_bf16.safetensors";
pub const BF16_IO: &str = "network_tiny_da2_bf16_io.safetensors";

/// `tests/fixtures/NAME`, or `$S2SMVS_FIXTURE_DIR/NAME` (to check freshly generated
/// fixtures before replacing the committed ones).
pub fn fixture_path(name: &str) -> PathBuf {
    match std::env::var_os("S2SMVS_FIXTURE_DIR") {
        Some(dir) => PathBuf::from(dir).join(name),
        None => Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures").join(name),
    }
}

fn read_bytes(name: &str) -> Vec<u8> {
    let path = fixture_path(name);
    std::fs::read(&path).unwrap_or_else(|e| {
        panic!("{}: {e} (regenerate with `python3 xtask/python/make_fixtures.py`)", path.display())
    })
}

/// Every tensor of a fixture file as `(dtype, shape)`, by name: what the file holds, before
/// any loader interprets it.
pub fn tensor_dtypes(name: &str) -> BTreeMap<String, (Dtype, Vec<usize>)> {
    let bytes = read_bytes(name);
    let file = SafeTensors::deserialize(&bytes).unwrap_or_else(|e| panic!("{name}: {e}"));
    file.tensors().into_iter().map(|(n, v)| (n, (v.dtype(), v.shape().to_vec()))).collect()
}

/// The F32 tensors of an `_io` file.
pub struct TorchData {
    tensors: BTreeMap<String, HostTensor>,
}

impl TorchData {
    pub fn read(name: &str) -> TorchData {
        let bytes = read_bytes(name);
        let file = SafeTensors::deserialize(&bytes).unwrap_or_else(|e| panic!("{name}: {e}"));
        let tensors = file
            .tensors()
            .into_iter()
            .map(|(n, v)| {
                assert_eq!(v.dtype(), Dtype::F32, "{name}: `{n}`");
                let data =
                    v.data().chunks_exact(4).map(|b| f32::from_le_bytes(b.try_into().unwrap())).collect();
                (n, HostTensor::new(v.shape().to_vec(), data))
            })
            .collect();
        TorchData { tensors }
    }

    /// A tensor by name (`input.images`, `output.depth`, ...).
    pub fn tensor(&self, name: &str) -> &HostTensor {
        self.tensors.get(name).unwrap_or_else(|| panic!("fixture lacks `{name}`"))
    }
}

/// A fixture weights file through the strict §6 loader; the fixtures are tiny-config.
pub fn open_weights(name: &str) -> Weights {
    let weights = Weights::open(fixture_path(name)).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(weights.config(), &Config::tiny(), "{name}: config");
    weights
}

pub fn open_model(name: &str) -> Model {
    Model::new(open_weights(name)).unwrap_or_else(|e| panic!("{e}"))
}

/// The fixture's views, rebased on view 0 as every consumer of MODEL.md sees them.
pub struct TorchScene {
    /// `[V, 3, H, W]` in [0, 1].
    pub images: HostTensor,
    pub cameras: Vec<Camera>,
    /// §1, from the rebased cameras.
    pub range: DepthRange,
    pub height: usize,
    pub width: usize,
}

pub fn scene(data: &TorchData) -> TorchScene {
    let images = data.tensor("input.images").clone();
    let [views, _, height, width] = images.dims();
    let (k, r, t) = (data.tensor("input.K"), data.tensor("input.R"), data.tensor("input.t"));
    let cams: Vec<Camera> = (0..views)
        .map(|v| {
            let m = |a: &HostTensor, i: usize, j: usize| a.data[v * 9 + i * 3 + j] as f64;
            Camera {
                intrinsics: Intrinsics { fx: m(k, 0, 0), fy: m(k, 1, 1), cx: m(k, 0, 2), cy: m(k, 1, 2) },
                // row-major [3, 3] → glam's column-major
                rotation: DMat3::from_cols(
                    DVec3::new(m(r, 0, 0), m(r, 1, 0), m(r, 2, 0)),
                    DVec3::new(m(r, 0, 1), m(r, 1, 1), m(r, 2, 1)),
                    DVec3::new(m(r, 0, 2), m(r, 1, 2), m(r, 2, 2)),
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
    // F32-stored rotations is I only to ~2.5e-8, and the forward refuses anything farther
    // than 1e-9 from I; set it exactly (the PyTorch side does the same).
    cameras[0].rotation = DMat3::IDENTITY;
    cameras[0].translation = DVec3::ZERO;
    let range = DepthRange::from_baselines(&cameras).unwrap();
    TorchScene { images, cameras, range, height, width }
}

/// Max |got − want| over `want`'s elements (those `mask` keeps, if given), and that error
/// relative to the tensor's scale max(max |want|, 1); panics when it exceeds `rel`.
pub fn compare(stage: &str, got: &[f32], want: &HostTensor, rel: f64, mask: Option<&[bool]>) -> f64 {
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

/// `got / want` compared with 1: for Σ = 1 + e^u, whose scale spans orders of magnitude.
pub fn compare_ratio(stage: &str, got: &[f32], want: &HostTensor, rel: f64) -> f64 {
    let ratio: Vec<f32> = got.iter().zip(&want.data).map(|(g, w)| g / w).collect();
    compare(stage, &ratio, &HostTensor::new(want.shape.clone(), vec![1.0; want.numel()]), rel, None)
}

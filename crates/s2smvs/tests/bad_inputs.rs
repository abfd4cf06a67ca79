//! The bad-input table: one test per spoilt input (COLMAP binary and text models,
//! camera JSON files, images), each run through the real binary with `--overwrite`
//! into a complete earlier run, which must be refused with a message naming the file
//! and the field, image or camera at fault, and leave that run's files as they were.
//! Rows that truncate a file at every byte go through the library for speed and
//! through the binary at a few offsets. Three rows check that legal but unusual
//! input (image subfolders, colliding stems, near-unit quaternions) is read safely.

mod common;
// The input crate's own test helpers (the forged PNG header), shared rather than copied.
#[path = "../../input/tests/common/mod.rs"]
mod input_support;

use common::*;
use input_support::png_declaring;
use s2smvs_input::{load_image, parse_colmap, read_colmap, ColmapEncoding};
use std::collections::BTreeSet;
use std::fs;
use std::path::{Path, PathBuf};
use std::process::Command;

const TABLE: &str = "bad_inputs";

// ---------------------------------------------------------------------------------
// The scene's COLMAP model as records, written back as text or binary.

struct Cam {
    id: u32,
    model: &'static str,
    width: u64,
    height: u64,
    params: Vec<f64>,
}

struct Img {
    id: u32,
    q: [f64; 4],
    t: [f64; 3],
    camera_id: u32,
    name: String,
    points2d: Vec<(f64, f64, i64)>,
}

struct Pt {
    id: u64,
    xyz: [f64; 3],
    rgb: [u8; 3],
    error: f64,
    track: Vec<(u32, u32)>,
}

struct Model {
    cameras: Vec<Cam>,
    images: Vec<Img>,
    points: Vec<Pt>,
}

/// COLMAP's ids of the models the scene and these rows use (src/colmap/sensor/models.h).
fn model_id(name: &str) -> i32 {
    match name {
        "SIMPLE_PINHOLE" => 0,
        "PINHOLE" => 1,
        other => panic!("no id for {other}"),
    }
}

fn data_lines(text: &str) -> impl Iterator<Item = &str> {
    text.lines().filter(|l| !l.starts_with('#'))
}

fn numbers<T: std::str::FromStr>(fields: &[&str]) -> Vec<T>
where
    T::Err: std::fmt::Debug,
{
    fields.iter().map(|f| f.parse().unwrap()).collect()
}

impl Model {
    /// The valid text model the harness writes (no names with spaces, so splitting on
    /// whitespace is enough here).
    fn read_text(sparse: &Path) -> Model {
        let read = |f: &str| fs::read_to_string(sparse.join(f)).unwrap();
        let cameras = data_lines(&read("cameras.txt"))
            .filter(|l| !l.is_empty())
            .map(|l| {
                let f: Vec<&str> = l.split_whitespace().collect();
                let model = match f[1] {
                    "PINHOLE" => "PINHOLE",
                    "SIMPLE_PINHOLE" => "SIMPLE_PINHOLE",
                    other => panic!("unexpected model {other}"),
                };
                Cam {
                    id: f[0].parse().unwrap(),
                    model,
                    width: f[2].parse().unwrap(),
                    height: f[3].parse().unwrap(),
                    params: numbers(&f[4..]),
                }
            })
            .collect();
        let text = read("images.txt");
        let lines: Vec<&str> = data_lines(&text).collect();
        let images = lines
            .chunks(2)
            .filter(|pair| !pair[0].is_empty())
            .map(|pair| {
                let f: Vec<&str> = pair[0].split_whitespace().collect();
                let p: Vec<&str> = pair.get(1).map_or(vec![], |l| l.split_whitespace().collect());
                Img {
                    id: f[0].parse().unwrap(),
                    q: numbers(&f[1..5]).try_into().unwrap(),
                    t: numbers(&f[5..8]).try_into().unwrap(),
                    camera_id: f[8].parse().unwrap(),
                    name: f[9].to_string(),
                    points2d: p
                        .chunks(3)
                        .map(|c| (c[0].parse().unwrap(), c[1].parse().unwrap(), c[2].parse().unwrap()))
                        .collect(),
                }
            })
            .collect();
        let points = data_lines(&read("points3D.txt"))
            .filter(|l| !l.is_empty())
            .map(|l| {
                let f: Vec<&str> = l.split_whitespace().collect();
                Pt {
                    id: f[0].parse().unwrap(),
                    xyz: numbers(&f[1..4]).try_into().unwrap(),
                    rgb: numbers(&f[4..7]).try_into().unwrap(),
                    error: f[7].parse().unwrap(),
                    track: f[8..].chunks(2).map(|c| (c[0].parse().unwrap(), c[1].parse().unwrap())).collect(),
                }
            })
            .collect();
        Model { cameras, images, points }
    }

    /// The three files in COLMAP's binary layout (reconstruction_io_binary.cc).
    fn binary(&self) -> [Vec<u8>; 3] {
        let mut cameras = Vec::new();
        cameras.extend((self.cameras.len() as u64).to_le_bytes());
        for c in &self.cameras {
            cameras.extend(c.id.to_le_bytes());
            cameras.extend(model_id(c.model).to_le_bytes());
            cameras.extend(c.width.to_le_bytes());
            cameras.extend(c.height.to_le_bytes());
            c.params.iter().for_each(|p| cameras.extend(p.to_le_bytes()));
        }
        let mut images = Vec::new();
        images.extend((self.images.len() as u64).to_le_bytes());
        for i in &self.images {
            images.extend(i.id.to_le_bytes());
            i.q.iter().chain(&i.t).for_each(|v| images.extend(v.to_le_bytes()));
            images.extend(i.camera_id.to_le_bytes());
            images.extend(i.name.as_bytes());
            images.push(0);
            images.extend((i.points2d.len() as u64).to_le_bytes());
            for (x, y, id) in &i.points2d {
                images.extend(x.to_le_bytes());
                images.extend(y.to_le_bytes());
                images.extend(id.to_le_bytes());
            }
        }
        let mut points = Vec::new();
        points.extend((self.points.len() as u64).to_le_bytes());
        for p in &self.points {
            points.extend(p.id.to_le_bytes());
            p.xyz.iter().for_each(|v| points.extend(v.to_le_bytes()));
            points.extend(p.rgb);
            points.extend(p.error.to_le_bytes());
            points.extend((p.track.len() as u64).to_le_bytes());
            for (image, index) in &p.track {
                points.extend(image.to_le_bytes());
                points.extend(index.to_le_bytes());
            }
        }
        [cameras, images, points]
    }

    /// Replaces the scene's text model by this model in binary.
    fn write_binary(&self, sparse: &Path) {
        for f in ["cameras.txt", "images.txt", "points3D.txt"] {
            fs::remove_file(sparse.join(f)).unwrap();
        }
        for (file, bytes) in BINARY_FILES.iter().zip(self.binary()) {
            fs::write(sparse.join(file), bytes).unwrap();
        }
    }

    /// Writes this model over the scene's text model (reconstruction_io_text.cc).
    fn write_text(&self, sparse: &Path) {
        let mut cameras = String::from("# CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n");
        for c in &self.cameras {
            let params: Vec<String> = c.params.iter().map(|p| format!("{p:?}")).collect();
            cameras += &format!("{} {} {} {} {}\n", c.id, c.model, c.width, c.height, params.join(" "));
        }
        let mut images = String::from("# IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n");
        for i in &self.images {
            let [qw, qx, qy, qz] = i.q;
            let [tx, ty, tz] = i.t;
            images += &format!(
                "{} {qw:?} {qx:?} {qy:?} {qz:?} {tx:?} {ty:?} {tz:?} {} {}\n",
                i.id, i.camera_id, i.name
            );
            let p: Vec<String> = i.points2d.iter().map(|(x, y, id)| format!("{x:?} {y:?} {id}")).collect();
            images += &format!("{}\n", p.join(" "));
        }
        let mut points = String::from("# POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[]\n");
        for p in &self.points {
            let [x, y, z] = p.xyz;
            let [r, g, b] = p.rgb;
            let track: Vec<String> = p.track.iter().map(|(i, k)| format!("{i} {k}")).collect();
            points += &format!("{} {x:?} {y:?} {z:?} {r} {g} {b} {:?} {}\n", p.id, p.error, track.join(" "));
        }
        fs::write(sparse.join("cameras.txt"), cameras).unwrap();
        fs::write(sparse.join("images.txt"), images).unwrap();
        fs::write(sparse.join("points3D.txt"), points).unwrap();
    }
}

const BINARY_FILES: [&str; 3] = ["cameras.bin", "images.bin", "points3D.bin"];

// ---------------------------------------------------------------------------------
// Row helpers.

/// A scene copy and a previous run's copy for the row `label`.
fn setup(label: &str) -> (PathBuf, PathBuf) {
    (scene_copy(TABLE, label), previous_run_copy(TABLE, label))
}

/// Runs `reconstruct` on `scene` into `out` and asserts the refusal names `culprits`.
fn refused(scene: &Path, out: &Path, culprits: &[&str]) -> Refusal {
    assert_refused(&strs(&reconstruct_args(scene, out)), Some(out), culprits)
}

/// A row that spoils the scene's model (as records) and writes it in binary.
fn binary_row(label: &str, spoil: impl FnOnce(&mut Model), culprits: &[&str]) {
    let (scene, out) = setup(label);
    let sparse = scene.join("sparse");
    let mut model = Model::read_text(&sparse);
    spoil(&mut model);
    model.write_binary(&sparse);
    refused(&scene, &out, culprits);
}

/// A row that spoils the scene's binary model at the byte level.
fn binary_bytes_row(label: &str, spoil: impl FnOnce(&mut [Vec<u8>; 3]), culprits: &[&str]) {
    let (scene, out) = setup(label);
    let sparse = scene.join("sparse");
    let model = Model::read_text(&sparse);
    model.write_binary(&sparse);
    let mut files = model.binary();
    spoil(&mut files);
    for (file, bytes) in BINARY_FILES.iter().zip(&files) {
        fs::write(sparse.join(file), bytes).unwrap();
    }
    refused(&scene, &out, culprits);
}

/// A row that spoils the scene's model (as records) and writes it as text.
fn text_model_row(label: &str, spoil: impl FnOnce(&mut Model), culprits: &[&str]) {
    let (scene, out) = setup(label);
    let sparse = scene.join("sparse");
    let mut model = Model::read_text(&sparse);
    spoil(&mut model);
    model.write_text(&sparse);
    refused(&scene, &out, culprits);
}

/// A row that edits one text file of the scene's model: `edit` gets its data lines.
fn text_row(label: &str, file: &str, edit: impl FnOnce(&mut Vec<String>), culprits: &[&str]) {
    let (scene, out) = setup(label);
    let path = scene.join("sparse").join(file);
    let mut lines: Vec<String> = fs::read_to_string(&path).unwrap().lines().map(String::from).collect();
    edit(&mut lines);
    fs::write(&path, lines.join("\n") + "\n").unwrap();
    refused(&scene, &out, culprits);
}

/// The index of the first data line (not a comment) of a text model file.
fn first_data_line(lines: &[String]) -> usize {
    lines.iter().position(|l| !l.starts_with('#')).unwrap()
}

/// Replaces field `index` (whitespace-separated) of `line`.
fn set_field(line: &mut String, index: usize, value: &str) {
    let mut fields: Vec<&str> = line.split_whitespace().collect();
    fields[index] = value;
    *line = fields.join(" ");
}

/// Renames an image in the scene's text model (file and model).
fn rename_image(scene: &Path, from: &str, to: &str) {
    let images = scene.join("sparse/images.txt");
    let text = fs::read_to_string(&images).unwrap();
    assert!(text.contains(from));
    fs::write(&images, text.replace(from, to)).unwrap();
    let target = scene.join("images").join(to);
    fs::create_dir_all(target.parent().unwrap()).unwrap();
    fs::rename(scene.join("images").join(from), target).unwrap();
}

/// The names of the scene's images, in model order.
fn image_names(scene: &Path) -> Vec<String> {
    Model::read_text(&scene.join("sparse")).images.into_iter().map(|i| i.name).collect()
}

// ---------------------------------------------------------------------------------
// COLMAP binary: truncation at every byte.

/// Every prefix of one binary file is refused naming the file and what it stopped in
/// (library, in memory: the same parser as for files), and a few prefixes through
/// the binary.
fn truncated_everywhere(file_index: usize, label: &str) {
    let (scene, out) = setup(label);
    let sparse = scene.join("sparse");
    let model = Model::read_text(&sparse);
    model.write_binary(&sparse);
    let files = model.binary();
    let file = BINARY_FILES[file_index];
    let parse = |files: &[Vec<u8>; 3]| {
        parse_colmap(ColmapEncoding::Binary, &sparse, &files[0], &files[1], &files[2], &scene.join("images"))
    };
    assert!(parse(&files).is_ok());
    let full = files[file_index].len();
    for len in 0..full {
        let mut cut = files.clone();
        cut[file_index].truncate(len);
        let message = parse(&cut).expect_err("a truncated file must be refused").to_string();
        assert!(message.contains(&sparse.join(file).display().to_string()), "at {len}: {message}");
        assert!(
            ["the file ends inside", "but only", "no terminating NUL"].iter().any(|m| message.contains(m)),
            "at {len}: the message does not say the file is short: {message}"
        );
    }
    for len in [0, 5, 8 + 3, full / 2, full - 1] {
        fs::write(sparse.join(file), &files[file_index][..len]).unwrap();
        refused(&scene, &out, &[file]);
    }
}

#[test]
fn binary_cameras_bin_truncated_at_every_byte() {
    truncated_everywhere(0, "cameras-bin-truncated");
}

#[test]
fn binary_images_bin_truncated_at_every_byte() {
    truncated_everywhere(1, "images-bin-truncated");
}

#[test]
fn binary_points3d_bin_truncated_at_every_byte() {
    truncated_everywhere(2, "points3d-bin-truncated");
}

// ---------------------------------------------------------------------------------
// COLMAP binary: counts that would need absurd allocations. Each is refused against
// the bytes left in the file before anything is reserved (an attempt to reserve 2^60
// records would abort the process, which assert_refused reports as a signal).

const ABSURD: u64 = 1 << 60;

#[test]
fn binary_absurd_camera_count() {
    binary_bytes_row(
        "absurd-cameras",
        |f| f[0][..8].copy_from_slice(&ABSURD.to_le_bytes()),
        &["cameras.bin", "header", "declares 1152921504606846976 cameras"],
    );
}

#[test]
fn binary_absurd_image_count() {
    binary_bytes_row(
        "absurd-images",
        |f| f[1][..8].copy_from_slice(&ABSURD.to_le_bytes()),
        &["images.bin", "header", "declares 1152921504606846976 images"],
    );
}

#[test]
fn binary_absurd_points2d_count_in_an_image() {
    let model = Model::read_text(&scene(TABLE).join("sparse"));
    // The count follows the first image's fixed fields and NUL-terminated name.
    let at = 8 + 4 + 7 * 8 + 4 + model.images[0].name.len() + 1;
    binary_bytes_row(
        "absurd-points2d",
        |f| f[1][at..at + 8].copy_from_slice(&ABSURD.to_le_bytes()),
        &["images.bin", "record 0", "declares 1152921504606846976 2D points"],
    );
}

#[test]
fn binary_absurd_point_count() {
    binary_bytes_row(
        "absurd-points",
        |f| f[2][..8].copy_from_slice(&ABSURD.to_le_bytes()),
        &["points3D.bin", "header", "declares 1152921504606846976 points"],
    );
}

#[test]
fn binary_absurd_track_length() {
    // The first point's track length follows its id, position, colour and error.
    let at = 8 + 8 + 3 * 8 + 3 + 8;
    binary_bytes_row(
        "absurd-track",
        |f| f[2][at..at + 8].copy_from_slice(&u64::MAX.to_le_bytes()),
        &["points3D.bin", "record 0", "declares 18446744073709551615 track elements"],
    );
}

// ---------------------------------------------------------------------------------
// COLMAP binary: broken records.

#[test]
fn binary_name_without_its_terminating_nul() {
    let model = Model::read_text(&scene(TABLE).join("sparse"));
    let last = model.images.last().unwrap();
    let (id, name) = (last.id, last.name.clone());
    let tail = name.len() + 1 + 8 + 24 * last.points2d.len();
    binary_bytes_row(
        "name-without-nul",
        // The file ends in the last image's name: no NUL, no keypoint count.
        |f| {
            let len = f[1].len() - tail + name.len();
            f[1].truncate(len);
        },
        &["images.bin", &format!("image {id}: the NAME has no terminating NUL")],
    );
}

#[test]
fn binary_name_that_runs_past_the_name_limit() {
    binary_bytes_row(
        "name-too-long",
        |f| {
            let at = 8 + 4 + 7 * 8 + 4;
            let rest = f[1].split_off(at);
            f[1].extend(std::iter::repeat_n(b'a', 5000));
            f[1].extend(rest);
        },
        &["images.bin", "record 0", "NAME has no terminating NUL byte in its first 4096 bytes"],
    );
}

#[test]
fn binary_unknown_camera_model_id() {
    binary_bytes_row(
        "unknown-model-id",
        |f| f[0][12..16].copy_from_slice(&99i32.to_le_bytes()),
        &["cameras.bin", "record 0", "camera 1 has the unknown camera model id 99"],
    );
}

#[test]
fn binary_zero_focal_length() {
    binary_row("zero-focal", |m| m.cameras[0].params[0] = 0.0, &["cameras.bin", "camera 1", "focal length"]);
}

#[test]
fn binary_negative_focal_length() {
    binary_row(
        "negative-focal",
        |m| m.cameras[0].params[1] = -300.0,
        &["cameras.bin", "camera 1", "fy = -300"],
    );
}

#[test]
fn binary_non_finite_focal_length() {
    binary_row(
        "nan-focal",
        |m| m.cameras[0].params[0] = f64::NAN,
        &["cameras.bin", "camera 1: parameter value 1 is NaN"],
    );
}

#[test]
fn binary_non_finite_principal_point() {
    binary_row(
        "inf-principal-point",
        |m| m.cameras[0].params[3] = f64::INFINITY,
        &["cameras.bin", "camera 1: parameter value 4 is inf"],
    );
}

#[test]
fn binary_zero_width() {
    binary_row("zero-width", |m| m.cameras[0].width = 0, &["cameras.bin", "camera 1", "image size 0x84"]);
}

#[test]
fn binary_zero_height() {
    binary_row("zero-height", |m| m.cameras[0].height = 0, &["cameras.bin", "camera 1", "image size 112x0"]);
}

/// A quaternion of length 2 is refused rather than normalised: the tolerance is 1e-3
/// (see colmap_model.rs: COLMAP's own files are exact to ~1e-16, 4-decimal exports
/// to 2e-4; anything further is a wrong field, not rounding).
#[test]
fn binary_quaternion_far_from_unit_norm() {
    binary_row(
        "long-quaternion",
        |m| m.images[1].q = m.images[1].q.map(|v| 2.0 * v),
        &["images.bin", "record 1", "image 2 has a quaternion of length 2"],
    );
}

#[test]
fn binary_near_unit_quaternion_is_normalised() {
    let scene = scene_copy(TABLE, "near-unit-quaternion");
    let sparse = scene.join("sparse");
    let mut model = Model::read_text(&sparse);
    let exact = read_colmap(&sparse, &scene.join("images")).unwrap();
    model.images[1].q = model.images[1].q.map(|v| 1.0005 * v);
    model.write_binary(&sparse);
    let read = read_colmap(&sparse, &scene.join("images")).unwrap();
    let r = read.views[1].camera.rotation;
    let deviation = (r * r.transpose() - glam::DMat3::IDENTITY)
        .to_cols_array()
        .iter()
        .fold(0.0f64, |m, v| m.max(v.abs()));
    assert!(deviation < 1e-12, "not orthonormal: {deviation}");
    assert!((r - exact.views[1].camera.rotation).to_cols_array().iter().all(|v| v.abs() < 1e-12));
}

#[test]
fn binary_image_with_a_missing_camera() {
    binary_row(
        "missing-camera",
        |m| m.images[2].camera_id = 77,
        &["images.bin", "record 2", "image 3 uses camera 77"],
    );
}

#[test]
fn binary_duplicate_image_ids() {
    binary_row(
        "duplicate-image-ids",
        |m| m.images[2].id = 1,
        &["images.bin", "record 2", "image id 1 appears more than once"],
    );
}

#[test]
fn binary_duplicate_camera_ids() {
    binary_row(
        "duplicate-camera-ids",
        |m| {
            let c = &m.cameras[0];
            let copy =
                Cam { id: c.id, model: c.model, width: c.width, height: c.height, params: c.params.clone() };
            m.cameras.push(copy);
        },
        &["cameras.bin", "camera id 1 appears more than once"],
    );
}

#[test]
fn binary_track_naming_a_missing_image() {
    binary_row(
        "missing-track-image",
        |m| m.points[0].track.push((55, 0)),
        &["points3D.bin", "record 0", "names image 55"],
    );
}

#[test]
fn binary_trailing_bytes() {
    binary_bytes_row(
        "trailing-bytes",
        |f| f[0].extend([0; 3]),
        &["cameras.bin", "unexpected data after the last of"],
    );
}

// ---------------------------------------------------------------------------------
// COLMAP text: missing columns, garbage numbers, the semantic errors above.

#[test]
fn text_camera_line_missing_columns() {
    text_row(
        "camera-missing-columns",
        "cameras.txt",
        |l| {
            let i = first_data_line(l);
            l[i] = l[i].split_whitespace().take(3).collect::<Vec<_>>().join(" ");
        },
        &["cameras.txt", "line", "HEIGHT is missing"],
    );
}

#[test]
fn text_camera_line_missing_a_parameter() {
    text_row(
        "camera-missing-parameter",
        "cameras.txt",
        |l| {
            let i = first_data_line(l);
            l[i] = l[i].rsplit_once(' ').unwrap().0.to_string();
        },
        &["cameras.txt", "camera 1: the PINHOLE model takes 4 parameters, the line has 3"],
    );
}

#[test]
fn text_image_line_missing_columns() {
    text_row(
        "image-missing-columns",
        "images.txt",
        |l| {
            let i = first_data_line(l);
            l[i] = l[i].split_whitespace().take(6).collect::<Vec<_>>().join(" ");
        },
        &["images.txt", "line", "translation value 2 is missing"],
    );
}

#[test]
fn text_image_line_missing_its_name() {
    text_row(
        "image-missing-name",
        "images.txt",
        |l| {
            let i = first_data_line(l);
            l[i] = l[i].split_whitespace().take(9).collect::<Vec<_>>().join(" ");
        },
        &["images.txt", "image 1: NAME is missing"],
    );
}

#[test]
fn text_point_line_missing_columns() {
    text_row(
        "point-missing-columns",
        "points3D.txt",
        |l| {
            let i = first_data_line(l);
            l[i] = l[i].split_whitespace().take(5).collect::<Vec<_>>().join(" ");
        },
        &["points3D.txt", "line", "colour value 2 is missing"],
    );
}

#[test]
fn text_point_track_cut_in_half() {
    text_row(
        "point-odd-track",
        "points3D.txt",
        |l| {
            let i = first_data_line(l);
            l[i] += " 1";
        },
        &["points3D.txt", "TRACK has", "not a multiple of 2"],
    );
}

#[test]
fn text_garbage_camera_parameter() {
    text_row(
        "garbage-parameter",
        "cameras.txt",
        |l| {
            let i = first_data_line(l);
            set_field(&mut l[i], 5, "5x0");
        },
        &["cameras.txt", "parameter 2 \"5x0\" is not a number"],
    );
}

#[test]
fn text_garbage_quaternion() {
    text_row(
        "garbage-quaternion",
        "images.txt",
        |l| {
            let i = first_data_line(l);
            set_field(&mut l[i], 2, "0.1.2");
        },
        &["images.txt", "quaternion value 2 \"0.1.2\" is not a number"],
    );
}

#[test]
fn text_garbage_camera_id() {
    text_row(
        "garbage-camera-id",
        "images.txt",
        |l| {
            let i = first_data_line(l);
            set_field(&mut l[i], 8, "-1");
        },
        &["images.txt", "CAMERA_ID \"-1\" is not an integer"],
    );
}

#[test]
fn text_garbage_colour() {
    text_row(
        "garbage-colour",
        "points3D.txt",
        |l| {
            let i = first_data_line(l);
            set_field(&mut l[i], 4, "256");
        },
        &["points3D.txt", "colour value 1 \"256\" is not an integer in 0..=255"],
    );
}

#[test]
fn text_unknown_camera_model() {
    text_row(
        "unknown-model",
        "cameras.txt",
        |l| {
            let i = first_data_line(l);
            set_field(&mut l[i], 1, "PINHOLEX");
        },
        &["cameras.txt", "camera 1 has the unknown camera model \"PINHOLEX\""],
    );
}

#[test]
fn text_non_positive_focal_length() {
    text_model_row(
        "text-zero-focal",
        |m| m.cameras[0].params[0] = -1.0,
        &["cameras.txt", "camera 1", "fx = -1"],
    );
}

#[test]
fn text_non_finite_principal_point() {
    text_model_row(
        "text-nan-principal-point",
        |m| m.cameras[0].params[2] = f64::NAN,
        &["cameras.txt", "camera 1: parameter value 3 is NaN"],
    );
}

#[test]
fn text_zero_width() {
    text_model_row(
        "text-zero-width",
        |m| m.cameras[0].width = 0,
        &["cameras.txt", "camera 1", "image size 0x84"],
    );
}

#[test]
fn text_quaternion_far_from_unit_norm() {
    text_model_row(
        "text-zero-quaternion",
        |m| m.images[0].q = [0.0; 4],
        &["images.txt", "image 1 has a quaternion of length 0"],
    );
}

#[test]
fn text_image_with_a_missing_camera() {
    text_model_row(
        "text-missing-camera",
        |m| m.images[1].camera_id = 9,
        &["images.txt", "image 2 uses camera 9"],
    );
}

#[test]
fn text_duplicate_image_ids() {
    text_model_row(
        "text-duplicate-image-ids",
        |m| m.images[1].id = 3,
        &["images.txt", "image id 3 appears more than once"],
    );
}

#[test]
fn text_duplicate_camera_ids() {
    text_row(
        "text-duplicate-camera-ids",
        "cameras.txt",
        |l| {
            let i = first_data_line(l);
            let copy = l[i].clone();
            l.push(copy);
        },
        &["cameras.txt", "camera id 1 appears more than once"],
    );
}

#[test]
fn text_not_utf8() {
    let (scene, out) = setup("text-not-utf8");
    let path = scene.join("sparse/points3D.txt");
    let mut bytes = fs::read(&path).unwrap();
    bytes.extend(b"1 0 0 0 \xff\xfe 0 0 0\n");
    fs::write(&path, bytes).unwrap();
    refused(&scene, &out, &["points3D.txt", "not valid UTF-8"]);
}

// ---------------------------------------------------------------------------------
// Camera JSON.

/// The scene's cameras as a camera JSON file next to its images; returns the
/// `reconstruct --cameras` arguments and the file.
fn camera_json(
    scene: &Path,
    out: &Path,
    edit: impl FnOnce(&mut serde_json::Value),
) -> (Vec<String>, PathBuf) {
    let read = read_colmap(&scene.join("sparse"), &scene.join("images")).unwrap();
    let images: Vec<serde_json::Value> = read
        .views
        .iter()
        .map(|v| {
            let c = &v.camera;
            let k = &c.intrinsics;
            let row = |r: usize| c.rotation.row(r).to_array().to_vec();
            serde_json::json!({
                "path": format!("images/{}", v.name),
                "K": [[k.fx, 0.0, k.cx], [0.0, k.fy, k.cy], [0.0, 0.0, 1.0]],
                "R": [row(0), row(1), row(2)],
                "t": c.translation.to_array(),
                "width": c.width,
                "height": c.height,
            })
        })
        .collect();
    let mut json = serde_json::json!({ "images": images });
    edit(&mut json);
    let path = scene.join("cameras.json");
    fs::write(&path, serde_json::to_vec_pretty(&json).unwrap()).unwrap();
    let args = ["reconstruct", "--cameras", s(&path), "--out", s(out), "--overwrite"];
    (args.map(String::from).to_vec(), path)
}

fn json_row(label: &str, edit: impl FnOnce(&mut serde_json::Value), culprits: &[&str]) {
    let (scene, out) = setup(label);
    let (args, _) = camera_json(&scene, &out, edit);
    let mut all = vec!["cameras.json"];
    all.extend(culprits);
    assert_refused(&strs(&args), Some(&out), &all);
}

#[test]
fn json_malformed() {
    let (scene, out) = setup("json-malformed");
    let (args, path) = camera_json(&scene, &out, |_| {});
    let text = fs::read_to_string(&path).unwrap();
    fs::write(&path, &text[..text.len() / 2]).unwrap();
    assert_refused(&strs(&args), Some(&out), &["cameras.json", "line", "column", "not valid JSON"]);
}

#[test]
fn json_missing_field() {
    json_row(
        "json-missing-k",
        |j| {
            j["images"][1].as_object_mut().unwrap().remove("K");
        },
        &["images[1].K: is missing"],
    );
}

#[test]
fn json_missing_images() {
    json_row("json-missing-images", |j| *j = serde_json::json!({ "points": [] }), &["images: is missing"]);
}

#[test]
fn json_wrong_type() {
    json_row("json-wrong-type", |j| j["images"][0]["t"] = "0 0 1".into(), &["images[0].t: must be an array"]);
}

#[test]
fn json_wrong_type_in_a_matrix() {
    json_row(
        "json-string-in-k",
        |j| j["images"][2]["K"][0][2] = "56".into(),
        &["images[2].K[0][2]: must be a finite number"],
    );
}

#[test]
fn json_non_finite_number() {
    // JSON has no NaN or infinity; a number too large for f64 is the nearest thing.
    let (scene, out) = setup("json-non-finite");
    let (args, path) = camera_json(&scene, &out, |j| j["images"][0]["t"][0] = 123456.0.into());
    let text = fs::read_to_string(&path).unwrap();
    fs::write(&path, text.replacen("123456.0", "1e999", 1)).unwrap();
    assert_refused(&strs(&args), Some(&out), &["cameras.json", "line", "number out of range"]);
}

#[test]
fn json_rotation_not_orthonormal() {
    json_row(
        "json-rotation-scaled",
        |j| j["images"][1]["R"][0] = serde_json::json!([1.01, 0.0, 0.0]),
        &["images[1].R: is not a rotation matrix"],
    );
}

#[test]
fn json_rotation_is_a_reflection() {
    json_row(
        "json-rotation-reflection",
        |j| j["images"][0]["R"] = serde_json::json!([[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]),
        &["images[0].R: is not a rotation matrix", "det R = -1"],
    );
}

#[test]
fn json_intrinsics_not_a_camera_matrix() {
    json_row(
        "json-bad-k",
        |j| j["images"][0]["K"][2] = serde_json::json!([0.0, 0.0, 2.0]),
        &["images[0].K: must have the form"],
    );
}

#[test]
fn json_control_character_in_a_path() {
    json_row(
        "json-control-path",
        |j| j["images"][0]["path"] = "images/view\n000.png".into(),
        &["images[0].path: must not contain control characters"],
    );
}

#[test]
fn json_zero_width() {
    json_row(
        "json-zero-width",
        |j| j["images"][0]["width"] = 0.into(),
        &["images[0].width: must be an integer in 1..="],
    );
}

// ---------------------------------------------------------------------------------
// Images.

#[test]
fn image_missing_file() {
    let (scene, out) = setup("image-missing");
    let name = &image_names(&scene)[1];
    fs::remove_file(scene.join("images").join(name)).unwrap();
    refused(&scene, &out, &[name]);
}

#[test]
fn image_garbage_file() {
    let (scene, out) = setup("image-garbage");
    let name = &image_names(&scene)[0];
    fs::write(scene.join("images").join(name), b"GIF? no, just text that is not an image").unwrap();
    refused(&scene, &out, &[name, "not a PNG or JPEG file"]);
}

#[test]
fn image_truncated_png() {
    let (scene, out) = setup("image-truncated-png");
    let name = &image_names(&scene)[2];
    let path = scene.join("images").join(name);
    let bytes = fs::read(&path).unwrap();
    fs::write(&path, &bytes[..bytes.len() / 2]).unwrap();
    refused(&scene, &out, &[name]);
}

/// A valid 112x84 grey baseline JPEG (every block flat at mid-grey), built by hand:
/// the test has no JPEG encoder. One-symbol Huffman tables make each 8x8 block the
/// two bits "0" (DC difference 0) and "0" (end of block).
fn grey_jpeg(width: u16, height: u16) -> Vec<u8> {
    let segment = |marker: u8, body: &[u8]| {
        let mut s = vec![0xFF, marker];
        s.extend(((body.len() + 2) as u16).to_be_bytes());
        s.extend(body);
        s
    };
    let mut jpeg = vec![0xFF, 0xD8];
    jpeg.extend(segment(0xDB, &[&[0u8][..], &[1; 64]].concat()));
    let [h0, h1] = height.to_be_bytes();
    let [w0, w1] = width.to_be_bytes();
    jpeg.extend(segment(0xC0, &[8, h0, h1, w0, w1, 1, 1, 0x11, 0]));
    let one_symbol = |class: u8| [&[class, 1][..], &[0; 15], &[0]].concat();
    jpeg.extend(segment(0xC4, &one_symbol(0x00)));
    jpeg.extend(segment(0xC4, &one_symbol(0x10)));
    jpeg.extend(segment(0xDA, &[1, 1, 0x00, 0, 63, 0]));
    let blocks = usize::from(width.div_ceil(8)) * usize::from(height.div_ceil(8));
    let bits = 2 * blocks;
    jpeg.extend(std::iter::repeat_n(0u8, bits / 8));
    if bits % 8 != 0 {
        jpeg.push(0xFF >> (bits % 8)); // padded with 1 bits, as the standard asks
    }
    jpeg.extend([0xFF, 0xD9]);
    jpeg
}

#[test]
fn image_truncated_jpeg() {
    let (scene, out) = setup("image-truncated-jpeg");
    let name = image_names(&scene)[0].clone();
    let path = scene.join("images").join(&name);
    let jpeg = grey_jpeg(112, 84);
    fs::write(&path, &jpeg).unwrap();
    // The whole file decodes, so the refusal below is the truncation's.
    let image = load_image(&path).unwrap();
    assert_eq!((image.width, image.height), (112, 84));
    fs::write(&path, &jpeg[..jpeg.len() - 12]).unwrap();
    refused(&scene, &out, &[&name, "truncated"]);
}

#[test]
fn image_size_differs_from_its_camera() {
    let (scene, out) = setup("image-wrong-size");
    let name = &image_names(&scene)[1];
    s2smvs_outputs::depth_to_turbo_png(&scene.join("images").join(name), 56, 42, &[1.0; 56 * 42]).unwrap();
    refused(&scene, &out, &[name, "the image is 56x42", "its camera is 112x84"]);
}

#[test]
fn image_decompression_bomb() {
    let (scene, out) = setup("image-bomb");
    let name = &image_names(&scene)[0];
    // A 57-byte PNG whose header declares 60000 x 60000 RGB pixels (10.8 GB) and whose
    // one IDAT chunk is empty: refused from the header, before any decoding.
    let png = png_declaring(60000, 60000, true);
    fs::write(scene.join("images").join(name), &png).unwrap();
    refused(&scene, &out, &[name, "60000x60000", "refused before decoding"]);
}

fn bad_name_row(label: &str, name: &str, culprits: &[&str]) {
    binary_row(
        label,
        |m| m.images[1].name = name.into(),
        &[&["images.bin", "image 2"][..], culprits].concat(),
    );
}

#[test]
fn image_name_absolute() {
    let valid = scene(TABLE);
    let existing = valid.join("images").join(&image_names(valid)[1]);
    bad_name_row("absolute-name", s(&existing), &["is an absolute path"]);
}

#[test]
fn image_name_with_dotdot() {
    bad_name_row("dotdot-name", "../images/view_001.png", &["contains a '..' component"]);
}

#[test]
fn image_name_with_dotdot_inside() {
    bad_name_row("dotdot-inside-name", "sub/../../x.png", &["contains a '..' component"]);
}

#[test]
fn image_name_with_nul() {
    // A binary model ends a name at its first NUL, so a NUL inside a name can only
    // come from a text model.
    text_model_row(
        "nul-name",
        |m| m.images[1].name = "view\0_001.png".into(),
        &["images.txt", "image 2", "NUL"],
    );
}

#[test]
fn image_name_with_a_control_character() {
    bad_name_row("control-name", "view_001\u{1b}[2J.png", &["contains a control character"]);
}

#[test]
fn image_name_with_a_tab_in_text() {
    text_model_row(
        "tab-name",
        |m| m.images[1].name = "view\t001.png".into(),
        &["images.txt", "image 2", "control character"],
    );
}

// ---------------------------------------------------------------------------------
// Legal input that must be handled safely (these rows succeed).

fn run_ok(scene: &Path, out: &Path) {
    let run = Command::new(env!("CARGO_BIN_EXE_s2smvs")).args(reconstruct_args(scene, out)).output().unwrap();
    assert!(run.status.success(), "{}", String::from_utf8_lossy(&run.stderr));
}

/// Every file under `dir`, relative.
fn files_under(dir: &Path) -> BTreeSet<PathBuf> {
    snapshot(dir).into_iter().filter(|(_, bytes)| bytes.is_some()).map(|(p, _)| p).collect()
}

#[test]
fn image_names_in_subfolders_work_and_stay_inside_out() {
    let root = fresh_dir(TABLE, "subfolder");
    let scene = root.join("scene");
    copy_dir(common::scene(TABLE), &scene);
    let names = image_names(&scene);
    for (i, name) in names.iter().enumerate() {
        rename_image(&scene, name, &format!("cam{}/{name}", i % 2));
    }
    let out = root.join("out");
    let before = snapshot(&root);
    run_ok(&scene, &out);
    let after = snapshot(&root);
    let outside: Vec<_> =
        after.keys().filter(|p| !p.starts_with("out") && before.get(*p) != after.get(*p)).collect();
    assert!(outside.is_empty(), "written outside --out: {outside:?}");
    let written = files_under(&out);
    for (i, name) in names.iter().enumerate() {
        let stem = name.trim_end_matches(".png");
        assert!(written.contains(Path::new(&format!("depth/{stem}.npy"))), "{stem}: {written:?}");
        assert!(written.contains(Path::new(&format!("colmap/images/cam{}/{name}", i % 2))), "{written:?}");
    }
}

/// Two images whose stems collide (`a.png`, `a.jpg`) are not refused: the stems are
/// disambiguated (`a`, `a_2`) and each view gets its own outputs.
#[test]
fn colliding_stems_get_distinct_outputs() {
    let scene = scene_copy(TABLE, "colliding-stems");
    let out = fresh_dir(TABLE, "colliding-stems-out");
    let names = image_names(&scene);
    // The content, not the extension, decides the format, so a PNG named a.jpg loads.
    rename_image(&scene, &names[0], "a.png");
    rename_image(&scene, &names[1], "a.jpg");
    run_ok(&scene, &out);
    let depth: BTreeSet<PathBuf> = files_under(&out)
        .into_iter()
        .filter(|p| p.starts_with("depth") && p.extension().is_some_and(|e| e == "npy"))
        .collect();
    let third = names[2].trim_end_matches(".png");
    let expect: BTreeSet<PathBuf> =
        ["a", "a_2", third].iter().map(|s| PathBuf::from(format!("depth/{s}.npy"))).collect();
    assert_eq!(depth, expect);
    // Different views, different maps: neither overwrote the other.
    assert_ne!(fs::read(out.join("depth/a.npy")).unwrap(), fs::read(out.join("depth/a_2.npy")).unwrap());
    assert!(out.join("colmap/images/a.png").is_file() && out.join("colmap/images/a.jpg").is_file());
}

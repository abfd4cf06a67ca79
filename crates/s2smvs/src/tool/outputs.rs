//! One view's files, at the input image's own resolution and in the input's units:
//! `depth/S.npy` and `confidence/S.npy` (`float32 [H, W]`, 0 where invalid),
//! `depth_vis/S.png` (turbo-coloured inverse depth) and, unless `--no-colmap`,
//! `colmap/stereo/{depth,normal}_maps/NAME.geometric.bin`. `S` is the view's stem (only
//! `[A-Za-z0-9._-]`, unique), `NAME` its COLMAP workspace name (see `colmap_workspace`);
//! every path goes through `OutputDir::path`, so nothing lands outside the folder.

use super::ToolError;
use s2smvs_geometry::Camera;
use s2smvs_outputs::colmap_dense::{write_depth_map, write_normal_map};
use s2smvs_outputs::{depth_to_turbo_png, normals_from_depth, npy, OutputDir};

pub fn points_head_path(stem: &str) -> String {
    format!("points_head/{stem}.npy")
}

/// The network's own point map of a view, `float32 [H, W, 3]`.
pub fn write_points_head(
    out: &OutputDir,
    stem: &str,
    width: u32,
    height: u32,
    points: &[f32],
) -> Result<(), ToolError> {
    npy::write_f32(&out.path(&points_head_path(stem))?, &[height as usize, width as usize, 3], points)?;
    Ok(())
}

pub fn depth_path(stem: &str) -> String {
    format!("depth/{stem}.npy")
}

pub fn confidence_path(stem: &str) -> String {
    format!("confidence/{stem}.npy")
}

pub fn depth_vis_path(stem: &str) -> String {
    format!("depth_vis/{stem}.png")
}

pub fn colmap_depth_path(name: &str) -> String {
    format!("colmap/stereo/depth_maps/{name}.geometric.bin")
}

pub fn colmap_normal_path(name: &str) -> String {
    format!("colmap/stereo/normal_maps/{name}.geometric.bin")
}

/// Maps of one view at its camera's size.
pub struct ViewMaps<'a> {
    pub camera: &'a Camera,
    pub depth: &'a [f32],
    pub confidence: &'a [f32],
}

pub fn write_view(
    out: &OutputDir,
    stem: &str,
    colmap_name: Option<&str>,
    maps: &ViewMaps,
) -> Result<(), ToolError> {
    let (w, h) = (maps.camera.width as usize, maps.camera.height as usize);
    npy::write_f32(&out.path(&depth_path(stem))?, &[h, w], maps.depth)?;
    npy::write_f32(&out.path(&confidence_path(stem))?, &[h, w], maps.confidence)?;
    depth_to_turbo_png(&out.path(&depth_vis_path(stem))?, w as u32, h as u32, maps.depth)?;
    if let Some(name) = colmap_name {
        write_depth_map(&out.path(&colmap_depth_path(name))?, w, h, maps.depth)?;
        let normals = normals_from_depth(maps.camera, maps.depth);
        write_normal_map(&out.path(&colmap_normal_path(name))?, w, h, &normals)?;
    }
    Ok(())
}

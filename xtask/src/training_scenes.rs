//! `cargo xtask training-scenes`: many generated scenes of the tune split, for training.
//!
//! Scene `i` has seed `S + i` and family `Family::GENERATED[(S + i) % 12]`, so every
//! family comes in turn and a scene is known by its seed alone. Each is written as
//! `DIR/s<seed>_<family>/` by `s2smvs_scene::write_scene` (COLMAP text model with
//! COLMAP-like sparse points, PNG images, ground-truth depth `gt/*.npy`, `scene.json`),
//! and `DIR/scenes.json` lists them. Seeds that reach the held-out split are refused
//! before anything is written.

use crate::{flag, size};
use s2smvs_scene::split::tune_seeds;
use s2smvs_scene::{render, write_scene, Family, SceneSpec};
use std::fmt::Write as _;
use std::path::Path;
use std::time::Instant;

/// The family of the generated scene with seed `seed`.
pub fn family_of(seed: u64) -> Family {
    Family::GENERATED[(seed % Family::GENERATED.len() as u64) as usize]
}

pub fn run(args: &[String]) -> Result<(), String> {
    let count: u64 = parse(args, "--count")?.ok_or("--count N is required")?;
    let views: usize = parse(args, "--views")?.unwrap_or(8);
    let (height, width) = flag(args, "--size")?.map(size).transpose()?.unwrap_or((476, 644));
    let first: u64 = parse(args, "--seed")?.unwrap_or(0);
    let out = Path::new(flag(args, "--out")?.ok_or("--out DIR is required")?);
    if views < 2 || width == 0 || height == 0 {
        return Err(format!(
            "--views {views} --size {height}x{width}: need at least 2 views and a non-empty size"
        ));
    }
    let seeds = tune_seeds(first, count).map_err(|e| format!("--seed {first} --count {count}: {e}"))?;
    std::fs::create_dir_all(out).map_err(|e| format!("{}: {e}", out.display()))?;
    let start = Instant::now();
    let mut index = String::from("[\n");
    for (i, seed) in seeds.clone().enumerate() {
        let family = family_of(seed);
        let name = format!("s{seed}_{}", family.name());
        let scene = render(&SceneSpec { family, views, width, height, seed });
        write_scene(&scene, &out.join(&name)).map_err(|e| format!("{}: {e}", out.join(&name).display()))?;
        let comma = if i + 1 < count as usize { "," } else { "" };
        let _ = writeln!(
            index,
            "  {{\"dir\": \"{name}\", \"family\": \"{}\", \"seed\": {seed}, \"sparse_points\": {}}}{comma}",
            family.name(),
            scene.points.len()
        );
        println!(
            "{name}: {} sparse points ({:.0} s so far)",
            scene.points.len(),
            start.elapsed().as_secs_f64()
        );
    }
    index.push_str("]\n");
    std::fs::write(out.join("scenes.json"), index).map_err(|e| format!("{}: {e}", out.display()))?;
    println!("wrote {count} scenes ({views} views, {height}x{width}, seeds {seeds:?}) to {}", out.display());
    Ok(())
}

fn parse<T: std::str::FromStr>(args: &[String], name: &str) -> Result<Option<T>, String>
where
    T::Err: std::fmt::Display,
{
    flag(args, name)?.map(|v| v.parse::<T>().map_err(|e| format!("{name} {v}: {e}"))).transpose()
}

//! Output file stems and image-name checks.
//!
//! Every output of a view is named after its image, so stems must be unique, must not
//! be able to leave the output folder, and must stay unique on case-insensitive file
//! systems.

use std::collections::{HashMap, HashSet};
use std::path::{Component, Path};

/// What stands in for a name with nothing usable in it.
const EMPTY_STEM: &str = "image";

/// The name's folders and file, split on either separator (models written on Windows
/// use `\`); empty, `.` and `..` parts say nothing about the file and are dropped.
fn parts(name: &str) -> Vec<&str> {
    name.split(['/', '\\']).filter(|p| !p.is_empty() && *p != "." && *p != "..").collect()
}

/// A file name without its extension (`a.tar.gz` → `a.tar`, `.hidden` stays).
fn without_extension(file: &str) -> &str {
    match file.rfind('.') {
        Some(dot) if dot > 0 => &file[..dot],
        _ => file,
    }
}

/// Keeps `[A-Za-z0-9._-]`, replaces anything else (each character) by `_`; a run of
/// dots and a leading dot become `_` too, so the stem is neither `..` nor hidden.
fn sanitise(raw: &str) -> String {
    let mut out = String::with_capacity(raw.len());
    let mut chars = raw.chars().peekable();
    while let Some(c) = chars.next() {
        if c == '.' {
            let mut run = 1;
            while chars.next_if_eq(&'.').is_some() {
                run += 1;
            }
            out.push(if run > 1 || out.is_empty() { '_' } else { '.' });
        } else if c.is_ascii_alphanumeric() || c == '_' || c == '-' {
            out.push(c);
        } else {
            out.push('_');
        }
    }
    if out.is_empty() {
        out.push_str(EMPTY_STEM);
    }
    out
}

/// The stem of the file alone: `a/IMG_1025.jpg` → `IMG_1025`.
fn file_stem(name: &str) -> String {
    sanitise(parts(name).last().map_or("", |file| without_extension(file)))
}

/// The stem of the whole relative path: `a/IMG_1025.jpg` → `a__IMG_1025`.
fn path_stem(name: &str) -> String {
    let mut parts = parts(name);
    if let Some(file) = parts.last_mut() {
        *file = without_extension(file);
    }
    sanitise(&parts.join("__"))
}

/// One stem per name, in order: the file stem where it is unique, the path stem for
/// names whose file stems collide, and a `_2`, `_3`, ... suffix on later names that
/// still collide. Uniqueness is case-insensitive.
pub(crate) fn unique_stems(names: &[&str]) -> Vec<String> {
    let key = |stem: &str| stem.to_ascii_lowercase();
    let counts = |stems: &[String]| {
        let mut counts = HashMap::<String, usize>::new();
        for stem in stems {
            *counts.entry(key(stem)).or_default() += 1;
        }
        counts
    };

    let file_stems: Vec<String> = names.iter().map(|n| file_stem(n)).collect();
    let file_counts = counts(&file_stems);
    let candidates: Vec<String> = names
        .iter()
        .zip(file_stems)
        .map(|(name, stem)| if file_counts[&key(&stem)] > 1 { path_stem(name) } else { stem })
        .collect();

    // Stems that are already unique are reserved first, so that a suffixed stem never
    // takes the natural stem of another view.
    let candidate_counts = counts(&candidates);
    let mut taken: HashSet<String> =
        candidates.iter().filter(|c| candidate_counts[&key(c)] == 1).map(|c| key(c)).collect();
    candidates
        .into_iter()
        .map(|candidate| {
            if candidate_counts[&key(&candidate)] == 1 {
                return candidate;
            }
            let mut stem = candidate.clone();
            let mut n = 1;
            while !taken.insert(key(&stem)) {
                n += 1;
                stem = format!("{candidate}_{n}");
            }
            stem
        })
        .collect()
}

/// The name as a path relative to the image folder, or why it cannot be one.
pub(crate) fn checked_relative_path(name: &str) -> Result<&Path, &'static str> {
    let path = Path::new(name);
    if name.is_empty() {
        Err("is empty")
    } else if name.contains('\0') {
        Err("contains a NUL character")
    } else if name.contains(char::is_control) {
        // A newline or escape sequence in a file name garbles every message and log
        // that prints it, and COLMAP's text format cannot even write one back.
        Err("contains a control character")
    } else if name.starts_with(['/', '\\'])
        || path.is_absolute()
        || path.components().any(|c| matches!(c, Component::Prefix(_)))
    {
        Err("is an absolute path; image names must be relative to the image folder")
    } else if name.split(['/', '\\']).any(|part| part == "..") {
        Err("contains a '..' component; image names must stay inside the image folder")
    } else {
        Ok(path)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn stems(names: &[&str]) -> Vec<String> {
        unique_stems(names)
    }

    #[test]
    fn a_unique_file_name_gives_its_stem() {
        assert_eq!(stems(&["IMG_1025.jpg", "sub/IMG_1027.JPG"]), ["IMG_1025", "IMG_1027"]);
    }

    #[test]
    fn colliding_file_names_use_their_relative_paths() {
        assert_eq!(
            stems(&["left/IMG_1.jpg", "right/IMG_1.jpg", "IMG_2.jpg"]),
            ["left__IMG_1", "right__IMG_1", "IMG_2"]
        );
        assert_eq!(stems(&["a\\b\\x.png", "c/x.png"]), ["a__b__x", "c__x"]);
    }

    #[test]
    fn stems_are_sanitised() {
        assert_eq!(stems(&["my photo (1).jpg"]), ["my_photo__1_"]);
        assert_eq!(stems(&["a..b.jpg"]), ["a_b"]);
        assert_eq!(stems(&[".hidden"]), ["_hidden"]);
        assert_eq!(stems(&["dir/.jpg"]), ["_jpg"]);
        assert_eq!(stems(&["été.png"]), ["_t_"]);
        assert_eq!(stems(&["/"]), ["image"]);
        for stem in stems(&["../../etc/passwd", "a/../b", "..", "x\0y.png", "C:\\x\\..\\y.png"]) {
            assert!(!stem.is_empty());
            assert!(!stem.contains(['/', '\\', '\0']) && !stem.contains(".."), "{stem}");
            assert!(stem.chars().all(|c| c.is_ascii_alphanumeric() || "._-".contains(c)), "{stem}");
        }
    }

    #[test]
    fn stems_stay_unique_whatever_the_names() {
        // Same path, different extension; differing only in case; a name that looks
        // like another's suffixed stem.
        let got = stems(&["x.jpg", "x.png", "x_2.jpg", "IMG.jpg", "img.JPG", "a b.jpg", "a_b.jpg"]);
        assert_eq!(got, ["x", "x_3", "x_2", "IMG", "img_2", "a_b", "a_b_2"]);
        let keys: HashSet<String> = got.iter().map(|s| s.to_ascii_lowercase()).collect();
        assert_eq!(keys.len(), got.len());
    }

    #[test]
    fn names_that_leave_the_image_folder_are_refused() {
        assert!(checked_relative_path("sub/IMG.jpg").is_ok());
        assert!(checked_relative_path("./IMG.jpg").is_ok());
        assert!(checked_relative_path("a..b.jpg").is_ok());
        for bad in [
            "",
            "/etc/passwd",
            "\\share\\x.jpg",
            "../x.jpg",
            "a/../../x.jpg",
            "a\\..\\x",
            "x\0.jpg",
            "a\tb.jpg",
            "a\x1b[2J.jpg",
        ] {
            assert!(checked_relative_path(bad).is_err(), "{bad:?}");
        }
    }
}

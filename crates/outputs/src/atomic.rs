//! The output folder and crash-safe file writes.
//!
//! Every file this crate produces is written to `<name>.tmp-<pid>` next to its final
//! place, flushed and synced, then renamed over the target: a reader (or a rerun after a
//! crash) sees either the old file, the complete new one, or nothing, never a truncated
//! file. The pid in the temp name keeps two processes writing the same folder apart; one
//! process must not write the same path from two threads at once.

use crate::OutputError;
use std::fs::{self, File};
use std::io::{self, BufWriter, Write};
use std::path::{Component, Path, PathBuf};

/// The folder a run writes into. Creating it refuses to mix a new run's files with an
/// earlier run's unless asked to.
#[derive(Debug, Clone)]
pub struct OutputDir {
    root: PathBuf,
}

impl OutputDir {
    /// Creates `root` (and its parents) or accepts it if it exists and is empty. A non-empty
    /// folder is refused unless `overwrite`, in which case files of the same name are
    /// replaced and other files are left alone: deleting a user's folder is never this
    /// crate's call.
    pub fn create(root: &Path, overwrite: bool) -> Result<OutputDir, OutputError> {
        match fs::read_dir(root) {
            Ok(mut entries) => {
                if !overwrite && entries.next().is_some() {
                    return Err(OutputError::refused(
                        root,
                        "the output folder is not empty; pass --overwrite to write into it anyway",
                    ));
                }
            }
            Err(e) if e.kind() == io::ErrorKind::NotFound => {
                fs::create_dir_all(root).map_err(|e| OutputError::io(root, e))?
            }
            Err(e) => return Err(OutputError::io(root, e)),
        }
        Ok(OutputDir { root: root.to_path_buf() })
    }

    pub fn root(&self) -> &Path {
        &self.root
    }

    /// `root/relative`, with its parent folders created. `relative` is '/'-separated plain
    /// names only, so a file name taken from input data can never escape the folder:
    /// absolute paths, `.`/`..`, empty components, NUL, backslashes and drive prefixes are
    /// refused.
    pub fn path(&self, relative: &str) -> Result<PathBuf, OutputError> {
        let refuse = |reason: &str| Err(OutputError::refused(self.root.join(relative), reason));
        if relative.starts_with('/') {
            return refuse("output paths must be relative to the output folder, not absolute");
        }
        if relative.contains('\0') || relative.contains('\\') {
            return refuse("output paths must not contain NUL or backslashes");
        }
        let mut path = self.root.clone();
        for part in relative.split('/') {
            let mut components = Path::new(part).components();
            match (components.next(), components.next()) {
                (Some(Component::Normal(name)), None) => path.push(name),
                _ => {
                    return refuse(&format!(
                        "output path component {part:?} is not a plain name (empty, '.', '..' or a prefix)"
                    ))
                }
            }
        }
        if let Some(parent) = path.parent() {
            fs::create_dir_all(parent).map_err(|e| OutputError::io(parent, e))?;
        }
        Ok(path)
    }
}

/// Writes `bytes` to `path` atomically (see the module doc).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), OutputError> {
    write_atomic_with(path, |w| w.write_all(bytes))
}

/// Streams a file to `path` atomically: `write` fills a buffered temp file, which is
/// renamed over `path` only if `write` and the sync succeed. On any error the temp file is
/// removed and `path` is untouched.
pub fn write_atomic_with<F>(path: &Path, write: F) -> Result<(), OutputError>
where
    F: FnOnce(&mut BufWriter<File>) -> io::Result<()>,
{
    let Some(name) = path.file_name() else {
        return Err(OutputError::refused(path, "the path has no file name"));
    };
    let mut temp_name = name.to_os_string();
    temp_name.push(format!(".tmp-{}", std::process::id()));
    let temp = path.with_file_name(temp_name);
    let file = File::create(&temp).map_err(|e| OutputError::io(&temp, e))?;
    let result = (|| {
        let mut writer = BufWriter::new(file);
        write(&mut writer)?;
        let file = writer.into_inner().map_err(io::IntoInnerError::into_error)?;
        file.sync_all()?;
        drop(file);
        fs::rename(&temp, path)
    })();
    result.map_err(|e| {
        let _ = fs::remove_file(&temp);
        OutputError::io(path, e)
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_util::TempDir;

    #[test]
    fn path_refuses_escapes_and_odd_components() {
        let tmp = TempDir::new("atomic-path");
        let out = OutputDir::create(&tmp.join("out"), false).unwrap();
        for bad in ["../x", "/abs", "a//b", "a/./b", "a/../b", "", "a/", "a\\b", "a\0b"] {
            match out.path(bad) {
                Err(OutputError::Refused { .. }) => {}
                other => panic!("{bad:?} should be refused, got {other:?}"),
            }
        }
        let ok = out.path("depth/view_000.npy").unwrap();
        assert_eq!(ok, tmp.join("out").join("depth").join("view_000.npy"));
        assert!(tmp.join("out/depth").is_dir());
    }

    #[test]
    fn non_empty_folder_needs_overwrite() {
        let tmp = TempDir::new("atomic-overwrite");
        let root = tmp.join("out");
        let out = OutputDir::create(&root, false).unwrap();
        write_atomic(&out.path("a.txt").unwrap(), b"first").unwrap();
        let err = OutputDir::create(&root, false).unwrap_err().to_string();
        assert!(err.contains("--overwrite") && err.contains(&*root.to_string_lossy()), "{err}");
        let again = OutputDir::create(&root, true).unwrap();
        write_atomic(&again.path("a.txt").unwrap(), b"second").unwrap();
        assert_eq!(fs::read(root.join("a.txt")).unwrap(), b"second");
    }

    #[test]
    fn failing_stream_leaves_no_file_behind() {
        let tmp = TempDir::new("atomic-fail");
        let target = tmp.join("cloud.ply");
        let err = write_atomic_with(&target, |w| {
            w.write_all(&[7u8; 100_000])?;
            Err(io::Error::other("disk on fire"))
        })
        .unwrap_err();
        assert!(err.to_string().contains("cloud.ply"), "{err}");
        assert_eq!(fs::read_dir(tmp.path()).unwrap().count(), 0);
    }

    #[test]
    fn failing_stream_keeps_the_previous_file() {
        let tmp = TempDir::new("atomic-keep");
        let target = tmp.join("x.bin");
        write_atomic(&target, b"old").unwrap();
        assert!(write_atomic_with(&target, |_| Err(io::Error::other("no"))).is_err());
        assert_eq!(fs::read(&target).unwrap(), b"old");
        assert_eq!(fs::read_dir(tmp.path()).unwrap().count(), 1);
    }
}

//! The output folder and crash-safe file writes.
//!
//! Every file this crate produces is written to `<name>.tmp-<pid>` next to its final
//! place, flushed and synced, then renamed over the target: a reader (or a rerun after a
//! crash) sees either the old file, the complete new one, or nothing, never a truncated
//! file. The pid in the temp name keeps two processes writing the same folder apart; one
//! process must not write the same path from two threads at once. A process killed
//! mid-write leaves its temp file behind; the name never ends in a result's extension, so
//! nothing globbing `*.npy` or `*.png` mistakes it for a result, and reopening the folder
//! with `overwrite` removes it (see [`OutputDir::create`]).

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
    /// crate's call. The one exception is what an interrupted writer leaves: with
    /// `overwrite`, temp files of ours (`NAME.tmp-PID`) whose process is gone are removed.
    pub fn create(root: &Path, overwrite: bool) -> Result<OutputDir, OutputError> {
        if root.exists() && !root.is_dir() {
            return Err(OutputError::refused(root, "the output path exists and is not a folder"));
        }
        match fs::read_dir(root) {
            Ok(mut entries) => {
                if entries.next().is_some() {
                    if !overwrite {
                        return Err(OutputError::refused(
                            root,
                            "the output folder is not empty; pass --overwrite to write into it anyway",
                        ));
                    }
                    remove_stale_temp_files(root)?;
                }
            }
            Err(e) if e.kind() == io::ErrorKind::NotFound => {
                fs::create_dir_all(root).map_err(|e| OutputError::io(root, e))?
            }
            Err(e) if e.kind() == io::ErrorKind::NotADirectory => {
                return Err(OutputError::refused(root, "a folder on the output path is a file"))
            }
            Err(e) => return Err(OutputError::io(root, e)),
        }
        Ok(OutputDir { root: root.to_path_buf() })
    }

    /// Removes `root/relative` if it is there. A run removes its completion marker with
    /// this before it writes anything else, so that a run killed half way through never
    /// leaves an earlier run's marker beside its own new files.
    pub fn remove(&self, relative: &str) -> Result<(), OutputError> {
        let path = self.path(relative)?;
        match fs::remove_file(&path) {
            Err(e) if e.kind() != io::ErrorKind::NotFound => Err(OutputError::io(&path, e)),
            _ => Ok(()),
        }
    }

    /// An existing output folder, as it is: for a process that writes its share of a run
    /// into a folder another process created (see `s2smvs reconstruct --plan`).
    pub fn open(root: &Path) -> Result<OutputDir, OutputError> {
        if !root.is_dir() {
            return Err(OutputError::refused(root, "the output folder does not exist or is not a folder"));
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

/// The temp file name [`write_atomic_with`] uses for `name` in process `pid`.
fn temp_name(name: &std::ffi::OsStr, pid: u32) -> std::ffi::OsString {
    let mut temp = name.to_os_string();
    temp.push(format!(".tmp-{pid}"));
    temp
}

/// A temp path of this process beside `path` for a writer's own use (`NAME.TAG.tmp-PID`):
/// the stale-file cleanup of [`OutputDir::create`] recognises it like the others.
pub(crate) fn temp_path(path: &Path, tag: &str) -> Result<PathBuf, OutputError> {
    let Some(name) = path.file_name() else {
        return Err(OutputError::refused(path, "the path has no file name"));
    };
    let mut tagged = name.to_os_string();
    tagged.push(format!(".{tag}"));
    Ok(path.with_file_name(temp_name(&tagged, std::process::id())))
}

/// The writer's pid if `name` is one of our temp file names (`NAME.tmp-PID`).
fn temp_file_pid(name: &str) -> Option<u32> {
    let (target, pid) = name.rsplit_once(".tmp-")?;
    // Digits only: `parse` alone would also take "+12".
    if target.is_empty() || !pid.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    pid.parse().ok()
}

/// Whether process `pid` may still be running. Linux says through `/proc`; elsewhere
/// there is no portable way without a new dependency, so every writer counts as alive
/// and its temp files are kept: a live writer's file must never be pulled from under it.
fn may_be_running(pid: u32) -> bool {
    !cfg!(target_os = "linux") || Path::new("/proc").join(pid.to_string()).exists()
}

/// Removes, under `dir` (not following links), the temp files of writers that are gone.
fn remove_stale_temp_files(dir: &Path) -> Result<(), OutputError> {
    for entry in fs::read_dir(dir).map_err(|e| OutputError::io(dir, e))? {
        let entry = entry.map_err(|e| OutputError::io(dir, e))?;
        let path = entry.path();
        let kind = entry.file_type().map_err(|e| OutputError::io(&path, e))?;
        if kind.is_dir() {
            remove_stale_temp_files(&path)?;
        } else if kind.is_file() {
            let stale =
                entry.file_name().to_str().and_then(temp_file_pid).is_some_and(|pid| !may_be_running(pid));
            if stale {
                fs::remove_file(&path).map_err(|e| OutputError::io(&path, e))?;
            }
        }
    }
    Ok(())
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
    let temp = path.with_file_name(temp_name(name, std::process::id()));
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
    fn overwrite_removes_only_temp_files_of_writers_that_are_gone() {
        let tmp = TempDir::new("atomic-stale");
        let root = tmp.join("out");
        let out = OutputDir::create(&root, false).unwrap();
        // No process has pid u32::MAX (Linux caps pids at 2^22); ours is alive.
        let gone = out.path(&format!("depth/a.npy.tmp-{}", u32::MAX)).unwrap();
        let alive = out.path(&format!("b.npy.tmp-{}", std::process::id())).unwrap();
        let users =
            ["notes.tmp-x", "c.tmp-", ".tmp-12", "d.tmp-+12", "report.json"].map(|n| out.path(n).unwrap());
        for file in users.iter().chain([&gone, &alive]) {
            fs::write(file, b"x").unwrap();
        }
        OutputDir::create(&root, true).unwrap();
        assert_eq!(gone.exists(), !cfg!(target_os = "linux"));
        assert!(alive.exists() && users.iter().all(|u| u.exists()));
        // Only with overwrite: a refused reopen touches nothing.
        fs::write(&gone, b"x").unwrap();
        assert!(OutputDir::create(&root, false).is_err() && gone.exists());
    }

    #[test]
    fn remove_takes_away_the_marker_and_accepts_its_absence() {
        let tmp = TempDir::new("atomic-remove");
        let out = OutputDir::create(&tmp.join("out"), false).unwrap();
        write_atomic(&out.path("report.json").unwrap(), b"{}").unwrap();
        out.remove("report.json").unwrap();
        assert!(!tmp.join("out/report.json").exists());
        out.remove("report.json").unwrap();
        assert!(out.remove("../x").is_err());
    }

    #[test]
    fn a_file_or_a_file_parent_is_no_output_folder() {
        let tmp = TempDir::new("atomic-file");
        let file = tmp.join("file");
        fs::write(&file, b"mine").unwrap();
        for (root, says) in [(file.clone(), "is not a folder"), (file.join("out"), "is a file")] {
            let err = OutputDir::create(&root, true).unwrap_err().to_string();
            assert!(err.contains(&*root.to_string_lossy()) && err.contains(says), "{err}");
        }
        assert_eq!(fs::read(&file).unwrap(), b"mine");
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

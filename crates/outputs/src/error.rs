use std::fmt;
use std::io;
use std::path::PathBuf;

/// Why writing or reading an output failed. Every variant about a file names it.
#[derive(Debug)]
pub enum OutputError {
    /// The operating system refused a read, write, rename or folder creation.
    Io { path: PathBuf, source: io::Error },
    /// A file that was read is not in the format expected of it.
    Format { path: PathBuf, reason: String },
    /// A write was refused before anything was written: an unsafe relative path, a
    /// non-empty output folder without `--overwrite`, data that does not match its shape.
    Refused { path: PathBuf, reason: String },
    /// In-memory inputs (fusion views, evaluation maps, parameters) are inconsistent.
    Input { reason: String },
}

impl OutputError {
    pub(crate) fn io(path: impl Into<PathBuf>, source: io::Error) -> Self {
        Self::Io { path: path.into(), source }
    }

    pub(crate) fn format(path: impl Into<PathBuf>, reason: impl Into<String>) -> Self {
        Self::Format { path: path.into(), reason: reason.into() }
    }

    pub(crate) fn refused(path: impl Into<PathBuf>, reason: impl Into<String>) -> Self {
        Self::Refused { path: path.into(), reason: reason.into() }
    }

    pub(crate) fn input(reason: impl Into<String>) -> Self {
        Self::Input { reason: reason.into() }
    }
}

impl fmt::Display for OutputError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Io { path, source } => write!(f, "{}: {source}", path.display()),
            Self::Format { path, reason } => write!(f, "{}: {reason}", path.display()),
            Self::Refused { path, reason } => write!(f, "refusing to write {}: {reason}", path.display()),
            Self::Input { reason } => f.write_str(reason),
        }
    }
}

impl std::error::Error for OutputError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            Self::Io { source, .. } => Some(source),
            _ => None,
        }
    }
}

use crate::EngineError;
use s2smvs_input::InputError;
use s2smvs_outputs::OutputError;
use s2smvs_scene::WriteError;
use std::fmt;

/// Why a command failed. Every variant displays as one line that names the flag, file,
/// field or chunk at fault.
#[derive(Debug)]
pub enum ToolError {
    /// The command line is wrong: an unknown flag, a missing or malformed value.
    Usage(String),
    /// The user's cameras, model or images.
    Input(InputError),
    /// Writing (or reading back) an output file.
    Output(OutputError),
    /// Writing the demo's synthetic scene.
    Scene(WriteError),
    /// The engine failed on one chunk of views; `context` says which.
    Engine { context: String, source: EngineError },
    /// Anything else the tool refuses; the message names what and why.
    Invalid(String),
}

impl ToolError {
    /// Exit status for the binary: 2 for a wrong command line (as getopt tools do), 1 else.
    pub fn exit_code(&self) -> i32 {
        match self {
            ToolError::Usage(_) => 2,
            _ => 1,
        }
    }
}

impl fmt::Display for ToolError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Usage(m) | Self::Invalid(m) => f.write_str(m),
            Self::Input(e) => e.fmt(f),
            Self::Output(e) => e.fmt(f),
            Self::Scene(e) => e.fmt(f),
            Self::Engine { context, source } => write!(f, "{context}: {source}"),
        }
    }
}

impl std::error::Error for ToolError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            Self::Input(e) => Some(e),
            Self::Output(e) => Some(e),
            Self::Scene(e) => Some(e),
            Self::Engine { source, .. } => Some(source),
            Self::Usage(_) | Self::Invalid(_) => None,
        }
    }
}

impl From<InputError> for ToolError {
    fn from(e: InputError) -> Self {
        ToolError::Input(e)
    }
}

impl From<OutputError> for ToolError {
    fn from(e: OutputError) -> Self {
        ToolError::Output(e)
    }
}

impl From<WriteError> for ToolError {
    fn from(e: WriteError) -> Self {
        ToolError::Scene(e)
    }
}

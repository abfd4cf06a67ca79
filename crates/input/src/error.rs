use std::fmt;
use std::path::PathBuf;

/// Where in a file an error was found, so that a user can open the file and look.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Location {
    /// The record count at the start of a binary file, or the file as a whole.
    Header,
    /// A 1-based line of a text file.
    Line(usize),
    /// The 0-based record of a binary file and the byte offset where it starts.
    Record { index: u64, byte: u64 },
}

impl fmt::Display for Location {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Location::Header => write!(f, "header"),
            Location::Line(line) => write!(f, "line {line}"),
            Location::Record { index, byte } => write!(f, "record {index} (byte {byte})"),
        }
    }
}

/// Everything that can go wrong reading the user's input; each variant names the file
/// and the line, record or field at fault.
#[derive(Debug)]
pub enum InputError {
    /// A file could not be opened or read.
    Io { path: PathBuf, source: std::io::Error },
    /// The folder holds neither a complete binary nor a complete text COLMAP model.
    NoModel { dir: PathBuf },
    /// A record that breaks the file format: a bad or missing number, a truncated file,
    /// a count the file cannot hold, a non-finite value, trailing bytes.
    Malformed { path: PathBuf, at: Location, reason: String },
    /// A second record with an id already seen; `what` is "camera", "image" or "point".
    DuplicateId { path: PathBuf, at: Location, what: &'static str, id: u64 },
    /// An image whose camera id is not in the cameras file.
    UnknownCamera { path: PathBuf, at: Location, image_id: u32, camera_id: u32 },
    /// A point whose track names an image that is not in the images file.
    UnknownImage { path: PathBuf, at: Location, point_id: u64, image_id: u32 },
    /// A camera model with lens distortion (or without a pinhole projection).
    UnsupportedCamera { path: PathBuf, at: Location, camera_id: u32, model: &'static str },
    /// An image name that could escape the image folder or cannot name a file.
    BadImageName { path: PathBuf, at: Location, image_id: u32, name: String, reason: &'static str },
    /// A camera JSON file whose `field` (a JSON path such as `images[3].K`) is wrong.
    Json { path: PathBuf, field: String, reason: String },
    /// An image file that could not be decoded (or exceeds the decode limits).
    Image { path: PathBuf, source: image::ImageError },
    /// An image file refused before decoding: no known format, a header outside the
    /// decode limits, a truncated JPEG.
    BadImage { path: PathBuf, reason: String },
    /// A decoded image whose pixel layout has no RGB reading here (e.g. floating point).
    UnsupportedPixels { path: PathBuf, color: String },
    /// An image whose size (from its header) is not the size its camera was calibrated at.
    SizeMismatch { path: PathBuf, image: (u32, u32), camera: (u32, u32) },
}

impl fmt::Display for InputError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Io { path, source } => write!(f, "{}: {source}", path.display()),
            Self::NoModel { dir } => write!(
                f,
                "{}: no COLMAP model (expected cameras.bin, images.bin and points3D.bin, or the same \
                 names with .txt); if the model is in a numbered subfolder such as {}, pass that folder",
                dir.display(),
                dir.join("0").display()
            ),
            Self::Malformed { path, at, reason } => write!(f, "{}, {at}: {reason}", path.display()),
            Self::DuplicateId { path, at, what, id } => {
                write!(f, "{}, {at}: {what} id {id} appears more than once", path.display())
            }
            Self::UnknownCamera { path, at, image_id, camera_id } => write!(
                f,
                "{}, {at}: image {image_id} uses camera {camera_id}, which the cameras file lacks",
                path.display()
            ),
            Self::UnknownImage { path, at, point_id, image_id } => write!(
                f,
                "{}, {at}: the track of point {point_id} names image {image_id}, which the images file lacks",
                path.display()
            ),
            Self::UnsupportedCamera { path, at, camera_id, model } => write!(
                f,
                "{}, {at}: camera {camera_id} uses the {model} model, which has lens distortion; only \
                 SIMPLE_PINHOLE and PINHOLE cameras are supported: run COLMAP's image_undistorter first \
                 and pass its sparse model and images",
                path.display()
            ),
            Self::BadImageName { path, at, image_id, name, reason } => {
                write!(f, "{}, {at}: image {image_id} has the name {name:?}, which {reason}", path.display())
            }
            Self::Json { path, field, reason } => write!(f, "{}: {field}: {reason}", path.display()),
            Self::Image { path, source } => {
                write!(f, "{}: cannot decode the image: {source}", path.display())
            }
            Self::BadImage { path, reason } => write!(f, "{}: {reason}", path.display()),
            Self::UnsupportedPixels { path, color } => {
                write!(
                    f,
                    "{}: pixels of type {color} are not supported (use 8- or 16-bit images)",
                    path.display()
                )
            }
            Self::SizeMismatch { path, image, camera } => {
                write!(
                    f,
                    "{}: the image is {}x{} but its camera is {}x{} (width x height)",
                    path.display(),
                    image.0,
                    image.1,
                    camera.0,
                    camera.1
                )?;
                if (image.1, image.0) == *camera {
                    write!(f, "; the image looks rotated (EXIF orientation is not applied)")?;
                }
                Ok(())
            }
        }
    }
}

impl std::error::Error for InputError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            Self::Io { source, .. } => Some(source),
            Self::Image { source, .. } => Some(source),
            _ => None,
        }
    }
}

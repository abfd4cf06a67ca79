//! COLMAP's binary model (`cameras.bin`, `images.bin`, `points3D.bin`), laid out as
//! `src/colmap/scene/reconstruction_io_binary.cc` writes it: little-endian, ids as
//! u32 (camera, image) and u64 (point).
//!
//! Files are streamed, not read whole: `images.bin` carries every keypoint and can be
//! far larger than the rest of the model. Each declared count is checked against the
//! bytes left in the file before anything is reserved for it, so no allocation is
//! larger than the file. The same parsers read in-memory bytes ([`crate::parse_colmap`]).

use crate::colmap_model::{CameraModel, RawCamera, RawImage, RawPoint};
use crate::error::{InputError, Location};
use std::fs::File;
use std::io::{BufReader, ErrorKind, Read};
use std::path::{Path, PathBuf};

/// Bytes of the smallest record of each file: the fixed fields plus the least a
/// variable part can take (2 camera parameters, a 1-byte name, empty lists).
const MIN_CAMERA_BYTES: u64 = 4 + 4 + 8 + 8 + 2 * 8;
const MIN_IMAGE_BYTES: u64 = 4 + 7 * 8 + 4 + 1 + 8;
const MIN_POINT_BYTES: u64 = 8 + 3 * 8 + 3 + 8 + 8;
/// One keypoint in `images.bin` (x, y, point3D id) and one track element.
const POINT2D_BYTES: u64 = 8 + 8 + 8;
const TRACK_ELEMENT_BYTES: u64 = 4 + 4;
/// Names are paths; anything longer is a file that lost its NUL terminators.
const MAX_NAME_BYTES: usize = 4096;

/// A binary model file being parsed: `len` is its size, known up front, which bounds
/// every count it declares.
pub(crate) struct Reader<R> {
    inner: R,
    path: PathBuf,
    len: u64,
    pos: u64,
    /// The record being read, for error messages.
    at: Location,
}

impl<R: Read> Reader<R> {
    pub fn new(inner: R, len: u64, path: &Path) -> Reader<R> {
        Reader { inner, path: path.to_path_buf(), len, pos: 0, at: Location::Header }
    }

    fn malformed(&self, reason: String) -> InputError {
        InputError::Malformed { path: self.path.clone(), at: self.at, reason }
    }

    fn remaining(&self) -> u64 {
        self.len - self.pos.min(self.len)
    }

    fn start_record(&mut self, index: u64) {
        self.at = Location::Record { index, byte: self.pos };
    }

    fn ends_inside(&self, what: &str) -> InputError {
        self.malformed(format!(
            "the file ends inside {what} (the file has {} bytes); it may be cut short",
            self.len
        ))
    }

    fn fill(&mut self, buf: &mut [u8], what: &str) -> Result<(), InputError> {
        match self.inner.read_exact(buf) {
            Ok(()) => {
                self.pos += buf.len() as u64;
                Ok(())
            }
            Err(e) if e.kind() == ErrorKind::UnexpectedEof => Err(self.ends_inside(what)),
            Err(source) => Err(InputError::Io { path: self.path.clone(), source }),
        }
    }

    fn array<const N: usize>(&mut self, what: &str) -> Result<[u8; N], InputError> {
        let mut buf = [0; N];
        self.fill(&mut buf, what)?;
        Ok(buf)
    }

    fn u8(&mut self, what: &str) -> Result<u8, InputError> {
        Ok(self.array::<1>(what)?[0])
    }

    fn u32(&mut self, what: &str) -> Result<u32, InputError> {
        self.array(what).map(u32::from_le_bytes)
    }

    fn i32(&mut self, what: &str) -> Result<i32, InputError> {
        self.array(what).map(i32::from_le_bytes)
    }

    fn u64(&mut self, what: &str) -> Result<u64, InputError> {
        self.array(what).map(u64::from_le_bytes)
    }

    fn f64(&mut self, what: &str) -> Result<f64, InputError> {
        self.array(what).map(f64::from_le_bytes)
    }

    fn f64s<const N: usize>(&mut self, what: &str) -> Result<[f64; N], InputError> {
        let mut values = [0.0; N];
        for v in &mut values {
            *v = self.f64(what)?;
        }
        Ok(values)
    }

    /// A u64 count of things of at least `each` bytes, refused when the rest of the
    /// file could not hold that many.
    fn count(&mut self, what: &str, each: u64) -> Result<usize, InputError> {
        let count = self.u64(&format!("the number of {what}"))?;
        let fits = count.checked_mul(each).is_some_and(|bytes| bytes <= self.remaining());
        match usize::try_from(count) {
            Ok(count) if fits => Ok(count),
            _ => Err(self.malformed(format!(
                "declares {count} {what}, but only {} bytes follow (each takes at least {each})",
                self.remaining()
            ))),
        }
    }

    fn skip(&mut self, bytes: u64, what: &str) -> Result<(), InputError> {
        let skipped = std::io::copy(&mut (&mut self.inner).take(bytes), &mut std::io::sink())
            .map_err(|source| InputError::Io { path: self.path.clone(), source })?;
        self.pos += skipped;
        if skipped < bytes {
            return Err(self.ends_inside(what));
        }
        Ok(())
    }

    fn name(&mut self, image_id: u32) -> Result<String, InputError> {
        let mut bytes = Vec::new();
        loop {
            if self.remaining() == 0 {
                return Err(self.malformed(format!(
                    "image {image_id}: the NAME has no terminating NUL byte before the end of the file \
                     (the file has {} bytes)",
                    self.len
                )));
            }
            match self.u8("NAME")? {
                0 => break,
                _ if bytes.len() == MAX_NAME_BYTES => {
                    return Err(self.malformed(format!(
                        "image {image_id}: the NAME has no terminating NUL byte in its first \
                         {MAX_NAME_BYTES} bytes"
                    )))
                }
                b => bytes.push(b),
            }
        }
        String::from_utf8(bytes)
            .map_err(|_| self.malformed(format!("image {image_id}: the NAME is not valid UTF-8")))
    }

    /// COLMAP writes nothing after the last record; more bytes mean another format.
    fn finish(mut self, records: usize) -> Result<(), InputError> {
        let left = self.remaining();
        self.at = Location::Header;
        if left > 0 {
            return Err(
                self.malformed(format!("unexpected data after the last of {records} records ({left} bytes)"))
            );
        }
        Ok(())
    }
}

pub(crate) fn parse_cameras<R: Read>(mut r: Reader<R>) -> Result<Vec<RawCamera>, InputError> {
    let count = r.count("cameras", MIN_CAMERA_BYTES)?;
    let mut cameras = Vec::with_capacity(count);
    for index in 0..count as u64 {
        r.start_record(index);
        let id = r.u32("CAMERA_ID")?;
        let model_id = r.i32("MODEL_ID")?;
        let model = CameraModel::from_id(model_id)
            .ok_or_else(|| r.malformed(format!("camera {id} has the unknown camera model id {model_id}")))?;
        let width = r.u64("WIDTH")?;
        let height = r.u64("HEIGHT")?;
        let params = (0..model.num_params).map(|_| r.f64("PARAMS")).collect::<Result<_, _>>()?;
        cameras.push(RawCamera { at: r.at, id, model, width, height, params });
    }
    r.finish(count)?;
    Ok(cameras)
}

pub(crate) fn parse_images<R: Read>(mut r: Reader<R>) -> Result<Vec<RawImage>, InputError> {
    let count = r.count("images", MIN_IMAGE_BYTES)?;
    let mut images = Vec::with_capacity(count);
    for index in 0..count as u64 {
        r.start_record(index);
        let id = r.u32("IMAGE_ID")?;
        let qvec = r.f64s("the quaternion")?;
        let tvec = r.f64s("the translation")?;
        let camera_id = r.u32("CAMERA_ID")?;
        let name = r.name(id)?;
        // The keypoints are not needed: points3D.bin's tracks say which images see what.
        let points2d = r.count("2D points", POINT2D_BYTES)?;
        r.skip(points2d as u64 * POINT2D_BYTES, "POINTS2D")?;
        images.push(RawImage { at: r.at, id, qvec, tvec, camera_id, name });
    }
    r.finish(count)?;
    Ok(images)
}

pub(crate) fn parse_points<R: Read>(mut r: Reader<R>) -> Result<Vec<RawPoint>, InputError> {
    let count = r.count("points", MIN_POINT_BYTES)?;
    let mut points = Vec::with_capacity(count);
    for index in 0..count as u64 {
        r.start_record(index);
        let id = r.u64("POINT3D_ID")?;
        let xyz = r.f64s("the position")?;
        let rgb = [r.u8("the colour")?, r.u8("the colour")?, r.u8("the colour")?];
        let error = r.f64("ERROR")?;
        let track_length = r.count("track elements", TRACK_ELEMENT_BYTES)?;
        let mut track = Vec::with_capacity(track_length);
        for _ in 0..track_length {
            track.push(r.u32("TRACK")?);
            r.u32("TRACK")?; // point2D_idx: which keypoint, not needed
        }
        points.push(RawPoint { at: r.at, id, xyz, rgb, error, track });
    }
    r.finish(count)?;
    Ok(points)
}

/// A model file on disk, streamed.
pub(crate) fn open(path: &Path) -> Result<Reader<BufReader<File>>, InputError> {
    let io = |source| InputError::Io { path: path.to_path_buf(), source };
    let file = File::open(path).map_err(io)?;
    let len = file.metadata().map_err(io)?.len();
    Ok(Reader::new(BufReader::new(file), len, path))
}

/// A model file held in memory.
pub(crate) fn from_bytes<'a>(bytes: &'a [u8], path: &Path) -> Reader<&'a [u8]> {
    Reader::new(bytes, bytes.len() as u64, path)
}

//! COLMAP's binary model (`cameras.bin`, `images.bin`, `points3D.bin`), laid out as
//! `src/colmap/scene/reconstruction_io_binary.cc` writes it: little-endian, ids as
//! u32 (camera, image) and u64 (point).
//!
//! Files are streamed, not read whole: `images.bin` carries every keypoint and can be
//! far larger than the rest of the model. Each declared count is checked against the
//! bytes left in the file before anything is reserved for it.

use crate::colmap_model::{CameraModel, Encoding, RawCamera, RawImage, RawPoint};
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

struct Reader {
    inner: BufReader<File>,
    path: PathBuf,
    len: u64,
    pos: u64,
    /// The record being read, for error messages.
    at: Location,
}

impl Reader {
    fn open(path: &Path) -> Result<Reader, InputError> {
        let io = |source| InputError::Io { path: path.to_path_buf(), source };
        let file = File::open(path).map_err(io)?;
        let len = file.metadata().map_err(io)?.len();
        Ok(Reader {
            inner: BufReader::new(file),
            path: path.to_path_buf(),
            len,
            pos: 0,
            at: Location::Header,
        })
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

    fn fill(&mut self, buf: &mut [u8]) -> Result<(), InputError> {
        match self.inner.read_exact(buf) {
            Ok(()) => {
                self.pos += buf.len() as u64;
                Ok(())
            }
            Err(e) if e.kind() == ErrorKind::UnexpectedEof => {
                Err(self.malformed(format!("the file ends inside this record (it has {} bytes)", self.len)))
            }
            Err(source) => Err(InputError::Io { path: self.path.clone(), source }),
        }
    }

    fn array<const N: usize>(&mut self) -> Result<[u8; N], InputError> {
        let mut buf = [0; N];
        self.fill(&mut buf)?;
        Ok(buf)
    }

    fn u8(&mut self) -> Result<u8, InputError> {
        Ok(self.array::<1>()?[0])
    }

    fn u32(&mut self) -> Result<u32, InputError> {
        self.array().map(u32::from_le_bytes)
    }

    fn i32(&mut self) -> Result<i32, InputError> {
        self.array().map(i32::from_le_bytes)
    }

    fn u64(&mut self) -> Result<u64, InputError> {
        self.array().map(u64::from_le_bytes)
    }

    fn f64(&mut self) -> Result<f64, InputError> {
        self.array().map(f64::from_le_bytes)
    }

    fn f64s<const N: usize>(&mut self) -> Result<[f64; N], InputError> {
        let mut values = [0.0; N];
        for v in &mut values {
            *v = self.f64()?;
        }
        Ok(values)
    }

    /// A u64 count of things of at least `each` bytes, refused when the rest of the
    /// file could not hold that many.
    fn count(&mut self, what: &str, each: u64) -> Result<usize, InputError> {
        let count = self.u64()?;
        let fits = count.checked_mul(each).is_some_and(|bytes| bytes <= self.remaining());
        match usize::try_from(count) {
            Ok(count) if fits => Ok(count),
            _ => Err(self.malformed(format!(
                "declares {count} {what}, but only {} bytes follow (each takes at least {each})",
                self.remaining()
            ))),
        }
    }

    fn skip(&mut self, bytes: u64) -> Result<(), InputError> {
        let skipped = std::io::copy(&mut (&mut self.inner).take(bytes), &mut std::io::sink())
            .map_err(|source| InputError::Io { path: self.path.clone(), source })?;
        self.pos += skipped;
        if skipped < bytes {
            return Err(
                self.malformed(format!("the file ends inside this record (it has {} bytes)", self.len))
            );
        }
        Ok(())
    }

    fn name(&mut self) -> Result<String, InputError> {
        let mut bytes = Vec::new();
        loop {
            match self.u8()? {
                0 => break,
                _ if bytes.len() == MAX_NAME_BYTES => {
                    return Err(self.malformed(format!("image name is longer than {MAX_NAME_BYTES} bytes")))
                }
                b => bytes.push(b),
            }
        }
        String::from_utf8(bytes).map_err(|_| self.malformed("image name is not valid UTF-8".into()))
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

fn read_cameras(path: &Path) -> Result<Vec<RawCamera>, InputError> {
    let mut r = Reader::open(path)?;
    let count = r.count("cameras", MIN_CAMERA_BYTES)?;
    let mut cameras = Vec::with_capacity(count);
    for index in 0..count as u64 {
        r.start_record(index);
        let id = r.u32()?;
        let model_id = r.i32()?;
        let model = CameraModel::from_id(model_id)
            .ok_or_else(|| r.malformed(format!("camera {id} has the unknown camera model id {model_id}")))?;
        let width = r.u64()?;
        let height = r.u64()?;
        let params = (0..model.num_params).map(|_| r.f64()).collect::<Result<_, _>>()?;
        cameras.push(RawCamera { at: r.at, id, model, width, height, params });
    }
    r.finish(count)?;
    Ok(cameras)
}

fn read_images(path: &Path) -> Result<Vec<RawImage>, InputError> {
    let mut r = Reader::open(path)?;
    let count = r.count("images", MIN_IMAGE_BYTES)?;
    let mut images = Vec::with_capacity(count);
    for index in 0..count as u64 {
        r.start_record(index);
        let id = r.u32()?;
        let qvec = r.f64s()?;
        let tvec = r.f64s()?;
        let camera_id = r.u32()?;
        let name = r.name()?;
        // The keypoints are not needed: points3D.bin's tracks say which images see what.
        let points2d = r.count("2D points", POINT2D_BYTES)?;
        r.skip(points2d as u64 * POINT2D_BYTES)?;
        images.push(RawImage { at: r.at, id, qvec, tvec, camera_id, name });
    }
    r.finish(count)?;
    Ok(images)
}

fn read_points(path: &Path) -> Result<Vec<RawPoint>, InputError> {
    let mut r = Reader::open(path)?;
    let count = r.count("points", MIN_POINT_BYTES)?;
    let mut points = Vec::with_capacity(count);
    for index in 0..count as u64 {
        r.start_record(index);
        let id = r.u64()?;
        let xyz = r.f64s()?;
        let rgb = [r.u8()?, r.u8()?, r.u8()?];
        let error = r.f64()?;
        let track_length = r.count("track elements", TRACK_ELEMENT_BYTES)?;
        let mut track = Vec::with_capacity(track_length);
        for _ in 0..track_length {
            track.push(r.u32()?);
            r.u32()?; // point2D_idx: which keypoint, not needed
        }
        points.push(RawPoint { at: r.at, id, xyz, rgb, error, track });
    }
    r.finish(count)?;
    Ok(points)
}

pub(crate) const BINARY: Encoding =
    Encoding { ext: "bin", cameras: read_cameras, images: read_images, points: read_points };

//! Binary PLY point clouds: position, colour, normal and confidence per vertex.
//!
//! The layout is fixed (x, y, z, red, green, blue, nx, ny, nz, confidence) so MeshLab,
//! CloudCompare and Open3D read colours and normals by their conventional names, and
//! `confidence` rides along as an extra scalar field.

use crate::atomic::temp_path;
use crate::{write_atomic_with, OutputError};
use std::fs::File;
use std::io::{self, BufWriter, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlyPoint {
    pub position: [f32; 3],
    pub color: [u8; 3],
    pub normal: [f32; 3],
    pub confidence: f32,
}

/// The vertex properties, in file order.
const HEADER_PROPERTIES: &str = "property float x\nproperty float y\nproperty float z\n\
property uchar red\nproperty uchar green\nproperty uchar blue\n\
property float nx\nproperty float ny\nproperty float nz\nproperty float confidence\n";
/// Bytes per vertex: 7 floats and 3 bytes, packed.
const RECORD: usize = 7 * 4 + 3;
const FORMAT_LINE: &str = "format binary_little_endian 1.0";
const END: &str = "end_header\n";

fn header(count: usize) -> String {
    format!("ply\n{FORMAT_LINE}\nelement vertex {count}\n{HEADER_PROPERTIES}{END}")
}

fn record(p: &PlyPoint) -> [u8; RECORD] {
    let mut record = [0u8; RECORD];
    let floats = p.position.iter().chain(&p.normal).chain([&p.confidence]);
    let offsets = [0, 4, 8, 15, 19, 23, 27];
    for (&offset, v) in offsets.iter().zip(floats) {
        record[offset..offset + 4].copy_from_slice(&v.to_le_bytes());
    }
    record[12..15].copy_from_slice(&p.color);
    record
}

pub fn write_ply(path: &Path, points: &[PlyPoint]) -> Result<(), OutputError> {
    write_atomic_with(path, |w| {
        w.write_all(header(points.len()).as_bytes())?;
        points.iter().try_for_each(|p| w.write_all(&record(p)))
    })
}

/// A cloud written as it grows, for clouds that need not fit in memory. The header
/// declares the vertex count, which is known only at the end, so the records go to a temp
/// file beside the target (`NAME.body.tmp-PID`, a temp name of [`crate::atomic`]) and
/// [`PlyStream::finish`] writes header and records to `path` atomically, as
/// [`write_ply`] would have, then removes the temp file. Dropped unfinished, it removes
/// the temp file and leaves `path` as it was.
pub struct PlyStream {
    path: PathBuf,
    body_path: PathBuf,
    body: Option<BufWriter<File>>,
    count: usize,
}

impl PlyStream {
    pub fn create(path: &Path) -> Result<PlyStream, OutputError> {
        let body_path = temp_path(path, "body")?;
        let file = File::options()
            .read(true)
            .write(true)
            .create(true)
            .truncate(true)
            .open(&body_path)
            .map_err(|e| OutputError::io(&body_path, e))?;
        Ok(PlyStream { path: path.to_path_buf(), body_path, body: Some(BufWriter::new(file)), count: 0 })
    }

    pub fn write(&mut self, points: &[PlyPoint]) -> Result<(), OutputError> {
        let body = self.body.as_mut().expect("only finish takes the body");
        points
            .iter()
            .try_for_each(|p| body.write_all(&record(p)))
            .map_err(|e| OutputError::io(&self.body_path, e))?;
        self.count += points.len();
        Ok(())
    }

    /// Writes the cloud to its path; returns the number of points.
    pub fn finish(mut self) -> Result<usize, OutputError> {
        let body = self.body.take().expect("finish runs once");
        let mut file = body.into_inner().map_err(|e| OutputError::io(&self.body_path, e.into_error()))?;
        file.seek(SeekFrom::Start(0)).map_err(|e| OutputError::io(&self.body_path, e))?;
        let count = self.count;
        write_atomic_with(&self.path, |w| {
            w.write_all(header(count).as_bytes())?;
            io::copy(&mut file, w).map(drop)
        })?;
        Ok(count)
    }
}

impl Drop for PlyStream {
    fn drop(&mut self) {
        self.body.take();
        let _ = std::fs::remove_file(&self.body_path);
    }
}

/// Reads a cloud written by [`write_ply`]: exactly its format and properties (`comment`
/// and `obj_info` lines are allowed, as tools add them), anything else is refused.
pub fn read_ply(path: &Path) -> Result<Vec<PlyPoint>, OutputError> {
    let bytes = std::fs::read(path).map_err(|e| OutputError::io(path, e))?;
    let bad = |reason: String| OutputError::format(path, reason);
    let end = find(&bytes, END.as_bytes()).ok_or_else(|| bad("no PLY end_header line".into()))?;
    let text = std::str::from_utf8(&bytes[..end]).map_err(|_| bad("the PLY header is not text".into()))?;
    let mut lines = text.lines().filter(|l| !l.starts_with("comment") && !l.starts_with("obj_info"));
    if lines.next() != Some("ply") {
        return Err(bad("not a PLY file (no 'ply' magic line)".into()));
    }
    match lines.next() {
        Some(FORMAT_LINE) => {}
        other => return Err(bad(format!("expected '{FORMAT_LINE}', got {other:?}"))),
    }
    let count = lines
        .next()
        .and_then(|l| l.strip_prefix("element vertex "))
        .and_then(|n| n.trim().parse::<usize>().ok())
        .ok_or_else(|| bad("expected 'element vertex <count>' as the only element".into()))?;
    let properties: Vec<&str> = lines.collect();
    let expected: Vec<&str> = HEADER_PROPERTIES.lines().collect();
    if properties != expected {
        return Err(bad(format!("unsupported vertex properties {properties:?}; expected {expected:?}")));
    }
    let data = &bytes[end + END.len()..];
    if count.checked_mul(RECORD) != Some(data.len()) {
        return Err(bad(format!(
            "header declares {count} vertices ({RECORD} bytes each) but {} data bytes follow",
            data.len()
        )));
    }
    Ok(data.chunks_exact(RECORD).map(parse_record).collect())
}

fn parse_record(r: &[u8]) -> PlyPoint {
    let f = |o: usize| f32::from_le_bytes([r[o], r[o + 1], r[o + 2], r[o + 3]]);
    PlyPoint {
        position: [f(0), f(4), f(8)],
        color: [r[12], r[13], r[14]],
        normal: [f(15), f(19), f(23)],
        confidence: f(27),
    }
}

fn find(haystack: &[u8], needle: &[u8]) -> Option<usize> {
    haystack.windows(needle.len()).position(|w| w == needle)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_util::TempDir;

    fn points() -> Vec<PlyPoint> {
        (0..5)
            .map(|i| {
                let t = i as f32;
                PlyPoint {
                    position: [t, -t * 0.5, 1e-3 * t + 7.0],
                    color: [i as u8 * 50, 255 - i as u8, 3],
                    normal: [0.0, (t * 0.3).sin(), -(t * 0.3).cos()],
                    confidence: 1.0 + t * 0.125,
                }
            })
            .collect()
    }

    #[test]
    fn header_is_exactly_the_documented_layout() {
        let tmp = TempDir::new("ply-header");
        let path = tmp.join("cloud.ply");
        write_ply(&path, &points()).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        let expected = "ply\nformat binary_little_endian 1.0\nelement vertex 5\n\
            property float x\nproperty float y\nproperty float z\n\
            property uchar red\nproperty uchar green\nproperty uchar blue\n\
            property float nx\nproperty float ny\nproperty float nz\n\
            property float confidence\nend_header\n";
        assert_eq!(&bytes[..expected.len()], expected.as_bytes());
        assert_eq!(bytes.len(), expected.len() + 5 * 31);
        // The first vertex's x and its colour sit where a PLY reader expects them.
        assert_eq!(&bytes[expected.len()..expected.len() + 4], &0f32.to_le_bytes());
        assert_eq!(&bytes[expected.len() + 12..expected.len() + 15], &[0, 255, 3]);
    }

    #[test]
    fn round_trips() {
        let tmp = TempDir::new("ply-round");
        let path = tmp.join("cloud.ply");
        write_ply(&path, &points()).unwrap();
        assert_eq!(read_ply(&path).unwrap(), points());
        write_ply(&path, &[]).unwrap();
        assert!(read_ply(&path).unwrap().is_empty());
    }

    #[test]
    fn refuses_other_layouts_and_truncation() {
        let tmp = TempDir::new("ply-bad");
        let path = tmp.join("cloud.ply");
        write_ply(&path, &points()).unwrap();
        let good = std::fs::read(&path).unwrap();
        let cases: [(Vec<u8>, &str); 3] = [
            (good[..good.len() - 1].to_vec(), "data bytes"),
            (
                String::from_utf8_lossy(&good).replace("binary_little_endian", "ascii").into_bytes(),
                "expected",
            ),
            (
                String::from_utf8_lossy(&good).replace("float confidence", "float quality").into_bytes(),
                "properties",
            ),
        ];
        for (bytes, reason) in cases {
            std::fs::write(&path, bytes).unwrap();
            let err = read_ply(&path).unwrap_err().to_string();
            assert!(err.contains("cloud.ply") && err.contains(reason), "{err}");
        }
    }

    #[test]
    fn a_stream_writes_what_write_ply_writes_and_cleans_up() {
        let tmp = TempDir::new("ply-stream");
        let (whole, streamed) = (tmp.join("whole.ply"), tmp.join("streamed.ply"));
        write_ply(&whole, &points()).unwrap();
        let mut stream = PlyStream::create(&streamed).unwrap();
        stream.write(&points()[..2]).unwrap();
        stream.write(&[]).unwrap();
        stream.write(&points()[2..]).unwrap();
        assert!(!streamed.exists(), "the cloud appears only when it is complete");
        assert_eq!(stream.finish().unwrap(), 5);
        assert_eq!(std::fs::read(&streamed).unwrap(), std::fs::read(&whole).unwrap());
        // An abandoned stream leaves the earlier cloud and no temp file.
        let mut abandoned = PlyStream::create(&streamed).unwrap();
        abandoned.write(&points()).unwrap();
        drop(abandoned);
        assert_eq!(std::fs::read(&streamed).unwrap(), std::fs::read(&whole).unwrap());
        assert_eq!(std::fs::read_dir(tmp.path()).unwrap().count(), 2);
    }
}

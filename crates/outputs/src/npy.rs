//! NumPy `.npy` arrays of `f32`, the exchange format with Python tooling.
//!
//! Format (numpy.lib.format, "NEP 1"): magic `\x93NUMPY`, major and minor version bytes,
//! header length (u16 LE in v1.0, u32 LE in v2.0/v3.0), an ASCII (v3: UTF-8) Python dict
//! literal with `descr`, `fortran_order` and `shape`, padded with spaces and a final `\n`
//! so the data starts at a multiple of 64 bytes, then the raw data. We write v1.0 `<f4` in
//! C order, byte for byte what `np.save` writes; we read what `np.save` can produce for
//! float arrays we can use.

use crate::{write_atomic_with, OutputError};
use std::io::Write;
use std::path::Path;

const MAGIC: &[u8; 6] = b"\x93NUMPY";
/// NumPy pads so the data is aligned to 64 bytes (`numpy.lib.format.ARRAY_ALIGN`).
const ALIGN: usize = 64;

/// Writes `data` (C order) as a `<f4` array of `shape`. Refused, without touching the
/// file, when `data.len()` is not the product of `shape`.
pub fn write_f32(path: &Path, shape: &[usize], data: &[f32]) -> Result<(), OutputError> {
    let elements = shape.iter().try_fold(1usize, |n, &d| n.checked_mul(d));
    if elements != Some(data.len()) {
        return Err(OutputError::refused(
            path,
            format!("shape {shape:?} does not hold the {} values given", data.len()),
        ));
    }
    let header = header_bytes(shape);
    write_atomic_with(path, |w| {
        w.write_all(&header)?;
        data.iter().try_for_each(|v| w.write_all(&v.to_le_bytes()))
    })
}

fn header_bytes(shape: &[usize]) -> Vec<u8> {
    // Python's tuple repr: a one-element tuple keeps its trailing comma.
    let dims: Vec<String> = shape.iter().map(usize::to_string).collect();
    let shape_repr = match dims.len() {
        1 => format!("({},)", dims[0]),
        _ => format!("({})", dims.join(", ")),
    };
    let mut dict = format!("{{'descr': '<f4', 'fortran_order': False, 'shape': {shape_repr}, }}");
    // v1.0 stores the padded header length (at most dict + newline + 63 spaces) as u16;
    // longer headers (absurdly many dimensions) need v2.0's u32.
    let v1 = dict.len() + ALIGN <= u16::MAX as usize;
    let prefix = MAGIC.len() + 2 + if v1 { 2 } else { 4 };
    let padding = (ALIGN - (prefix + dict.len() + 1) % ALIGN) % ALIGN;
    dict.extend(std::iter::repeat_n(' ', padding));
    dict.push('\n');
    let mut out = Vec::with_capacity(prefix + dict.len());
    out.extend_from_slice(MAGIC);
    if v1 {
        out.extend_from_slice(&[1, 0]);
        out.extend_from_slice(&(dict.len() as u16).to_le_bytes());
    } else {
        out.extend_from_slice(&[2, 0]);
        out.extend_from_slice(&(dict.len() as u32).to_le_bytes());
    }
    out.extend_from_slice(dict.as_bytes());
    out
}

/// Reads a C-order `<f4` or `<f8` array (the latter narrowed to `f32`) and returns its
/// shape and data. Errors name the file and what is wrong with it.
pub fn read_f32(path: &Path) -> Result<(Vec<usize>, Vec<f32>), OutputError> {
    // Reading the whole file bounds every later allocation by the file's real size, not by
    // a size some header claims.
    let bytes = std::fs::read(path).map_err(|e| OutputError::io(path, e))?;
    let bad = |reason: String| OutputError::format(path, reason);
    if bytes.len() < MAGIC.len() + 2 || &bytes[..MAGIC.len()] != MAGIC {
        return Err(bad("not a NumPy .npy file (bad magic)".into()));
    }
    let (major, minor) = (bytes[6], bytes[7]);
    let length_bytes = match major {
        1 => 2,
        2 | 3 => 4,
        _ => return Err(bad(format!("unsupported .npy version {major}.{minor}"))),
    };
    let Some(length_field) = bytes.get(8..8 + length_bytes) else {
        return Err(bad("truncated .npy header".into()));
    };
    let header_len = length_field.iter().rev().fold(0usize, |n, &b| (n << 8) | b as usize);
    let header_start = 8 + length_bytes;
    let Some(header) = bytes.get(header_start..header_start.saturating_add(header_len)) else {
        return Err(bad(format!("truncated .npy header: it claims {header_len} bytes")));
    };
    let header = std::str::from_utf8(header).map_err(|_| bad("the .npy header is not text".into()))?;
    let fields = parse_header(header).map_err(|reason| bad(format!("bad .npy header: {reason}")))?;
    if fields.fortran_order {
        return Err(bad("fortran_order arrays are not supported; save a C-order array".into()));
    }
    let item = match fields.descr.as_str() {
        "<f4" => 4,
        "<f8" => 8,
        other => return Err(bad(format!("dtype {other:?} is not supported (expected '<f4' or '<f8')"))),
    };
    let data = &bytes[header_start + header_len..];
    let expected = fields.shape.iter().try_fold(item, |n: usize, &d| n.checked_mul(d));
    match expected {
        Some(n) if n == data.len() => {}
        Some(n) if n > data.len() => {
            return Err(bad(format!(
                "truncated: shape {:?} needs {n} data bytes, the file has {}",
                fields.shape,
                data.len()
            )))
        }
        _ => {
            return Err(bad(format!(
                "shape {:?} does not match the {} data bytes in the file",
                fields.shape,
                data.len()
            )))
        }
    }
    let values = if item == 4 {
        data.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect()
    } else {
        data.chunks_exact(8)
            .map(|c| f64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]) as f32)
            .collect()
    };
    Ok((fields.shape, values))
}

struct HeaderFields {
    descr: String,
    fortran_order: bool,
    shape: Vec<usize>,
}

/// Parses the header dict: a Python literal with string keys whose values are a string,
/// a bool or a tuple of integers. A tiny recursive-descent parser rather than string
/// matching, so key order, quoting and spacing may vary as NumPy versions vary them.
fn parse_header(text: &str) -> Result<HeaderFields, String> {
    let mut p = Parser { s: text.as_bytes(), i: 0 };
    let (mut descr, mut fortran_order, mut shape) = (None, None, None);
    p.expect(b'{')?;
    loop {
        if p.eat(b'}') {
            break;
        }
        let key = p.string()?;
        p.expect(b':')?;
        match key.as_str() {
            "descr" => descr = Some(p.string()?),
            "fortran_order" => fortran_order = Some(p.boolean()?),
            "shape" => shape = Some(p.int_tuple()?),
            other => return Err(format!("unexpected key {other:?}")),
        }
        if !p.eat(b',') {
            p.expect(b'}')?;
            break;
        }
    }
    p.skip_space();
    if p.i != p.s.len() {
        return Err("text after the closing brace".into());
    }
    Ok(HeaderFields {
        descr: descr.ok_or("missing 'descr'")?,
        fortran_order: fortran_order.ok_or("missing 'fortran_order'")?,
        shape: shape.ok_or("missing 'shape'")?,
    })
}

struct Parser<'a> {
    s: &'a [u8],
    i: usize,
}

impl Parser<'_> {
    fn skip_space(&mut self) {
        while self.s.get(self.i).is_some_and(u8::is_ascii_whitespace) {
            self.i += 1;
        }
    }

    fn eat(&mut self, c: u8) -> bool {
        self.skip_space();
        let hit = self.s.get(self.i) == Some(&c);
        self.i += hit as usize;
        hit
    }

    fn expect(&mut self, c: u8) -> Result<(), String> {
        if self.eat(c) {
            Ok(())
        } else {
            Err(format!("expected '{}' at byte {}", c as char, self.i))
        }
    }

    fn string(&mut self) -> Result<String, String> {
        self.skip_space();
        let quote = match self.s.get(self.i) {
            Some(&q @ (b'\'' | b'"')) => q,
            _ => return Err(format!("expected a quoted string at byte {}", self.i)),
        };
        let start = self.i + 1;
        let len = self.s[start..].iter().position(|&c| c == quote).ok_or("unterminated string")?;
        self.i = start + len + 1;
        Ok(String::from_utf8_lossy(&self.s[start..start + len]).into_owned())
    }

    fn word(&mut self) -> &[u8] {
        self.skip_space();
        let start = self.i;
        while self.s.get(self.i).is_some_and(|c| c.is_ascii_alphanumeric() || *c == b'_') {
            self.i += 1;
        }
        &self.s[start..self.i]
    }

    fn boolean(&mut self) -> Result<bool, String> {
        match self.word() {
            b"True" => Ok(true),
            b"False" => Ok(false),
            w => Err(format!("expected True or False, got {:?}", String::from_utf8_lossy(w))),
        }
    }

    fn int_tuple(&mut self) -> Result<Vec<usize>, String> {
        self.expect(b'(')?;
        let mut dims = Vec::new();
        loop {
            if self.eat(b')') {
                return Ok(dims);
            }
            let w = self.word();
            let text = std::str::from_utf8(w).unwrap_or("");
            // Python 2 era files may write longs as `3L`.
            let digits = text.strip_suffix('L').unwrap_or(text);
            let dim = digits.parse::<usize>().map_err(|_| format!("bad dimension {text:?} in shape"))?;
            dims.push(dim);
            if !self.eat(b',') {
                self.expect(b')')?;
                return Ok(dims);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_util::TempDir;

    const NUMPY_2X3: &str = "{'descr': '<f4', 'fortran_order': False, 'shape': (2, 3), }";

    /// A v1.0 file as `np.save` lays it out: `dict` padded with spaces and a newline to a
    /// multiple of 64 bytes, then `values` as little-endian f32.
    fn npy_v1(dict: &str, values: impl IntoIterator<Item = f32>) -> Vec<u8> {
        let mut header = dict.to_string();
        while !(10 + header.len() + 1).is_multiple_of(64) {
            header.push(' ');
        }
        header.push('\n');
        let mut bytes = b"\x93NUMPY\x01\x00".to_vec();
        bytes.extend_from_slice(&(header.len() as u16).to_le_bytes());
        bytes.extend_from_slice(header.as_bytes());
        values.into_iter().for_each(|v| bytes.extend_from_slice(&v.to_le_bytes()));
        bytes
    }

    /// The bytes `np.save` writes for `np.arange(6, dtype=np.float32).reshape(2, 3)`.
    fn numpy_2x3() -> Vec<u8> {
        npy_v1(NUMPY_2X3, (0..6).map(|v| v as f32))
    }

    #[test]
    fn writes_exactly_what_numpy_writes_and_reads_it_back() {
        let tmp = TempDir::new("npy-numpy");
        let ours = tmp.join("ours.npy");
        let data: Vec<f32> = (0..6).map(|v| v as f32).collect();
        write_f32(&ours, &[2, 3], &data).unwrap();
        let expected = numpy_2x3();
        assert_eq!(expected.len(), 128 + 24);
        assert_eq!(std::fs::read(&ours).unwrap(), expected);
        let theirs = tmp.join("theirs.npy");
        std::fs::write(&theirs, &expected).unwrap();
        assert_eq!(read_f32(&theirs).unwrap(), (vec![2, 3], data));
    }

    #[test]
    fn round_trips_any_rank() {
        let tmp = TempDir::new("npy-rank");
        let path = tmp.join("a.npy");
        for shape in [vec![], vec![5], vec![2, 0, 3], vec![2, 3, 4, 5]] {
            let n: usize = shape.iter().product();
            let data: Vec<f32> = (0..n).map(|i| i as f32 * 0.25 - 3.0).collect();
            write_f32(&path, &shape, &data).unwrap();
            let header_len = u16::from_le_bytes(std::fs::read(&path).unwrap()[8..10].try_into().unwrap());
            assert_eq!((10 + header_len as usize) % 64, 0);
            assert_eq!(read_f32(&path).unwrap(), (shape, data));
        }
    }

    #[test]
    fn reads_f8_and_newer_header_versions() {
        let tmp = TempDir::new("npy-f8");
        let path = tmp.join("d.npy");
        let header = "{\"shape\": (3,), \"fortran_order\": False, \"descr\": \"<f8\"}\n";
        let mut bytes = b"\x93NUMPY\x03\x00".to_vec();
        bytes.extend_from_slice(&(header.len() as u32).to_le_bytes());
        bytes.extend_from_slice(header.as_bytes());
        for v in [1.5f64, -2.0, 1e300] {
            bytes.extend_from_slice(&v.to_le_bytes());
        }
        std::fs::write(&path, bytes).unwrap();
        assert_eq!(read_f32(&path).unwrap(), (vec![3], vec![1.5, -2.0, f32::INFINITY]));
    }

    fn read_error(bytes: &[u8]) -> String {
        let tmp = TempDir::new("npy-bad");
        let path = tmp.join("bad.npy");
        std::fs::write(&path, bytes).unwrap();
        let err = read_f32(&path).unwrap_err().to_string();
        assert!(err.contains("bad.npy"), "error does not name the file: {err}");
        err
    }

    fn with_header(dict: &str) -> Vec<u8> {
        npy_v1(dict, (0..6).map(|v| v as f32))
    }

    #[test]
    fn refuses_malformed_files_with_a_reason() {
        let good = numpy_2x3();
        assert!(read_error(b"PK\x03\x04 not numpy").contains("magic"));
        assert!(read_error(&good[..100]).contains("truncated"));
        assert!(read_error(&good[..good.len() - 1]).contains("truncated"));
        assert!(read_error(&[&good[..], &[0u8; 4]].concat()).contains("does not match"));
        let fortran = with_header("{'descr': '<f4', 'fortran_order': True, 'shape': (2, 3), }");
        assert!(read_error(&fortran).contains("fortran_order"));
        let big_endian = with_header("{'descr': '>f4', 'fortran_order': False, 'shape': (2, 3), }");
        assert!(read_error(&big_endian).contains("dtype"));
        let wrong_shape = with_header("{'descr': '<f4', 'fortran_order': False, 'shape': (2, 4), }");
        assert!(read_error(&wrong_shape).contains("truncated"));
        let huge =
            with_header("{'descr': '<f4', 'fortran_order': False, 'shape': (99999999999, 99999999999), }");
        assert!(read_error(&huge).contains("does not match"));
        let garbage = with_header("{'descr': '<f4', 'fortran_order': False, 'shape': (2, x), }");
        assert!(read_error(&garbage).contains("header"));
        let mut lying = good.clone();
        lying[8..10].copy_from_slice(&u16::MAX.to_le_bytes());
        assert!(read_error(&lying).contains("truncated"));
    }

    #[test]
    fn refuses_to_write_data_that_does_not_fill_the_shape() {
        let tmp = TempDir::new("npy-write");
        let path = tmp.join("x.npy");
        assert!(matches!(write_f32(&path, &[2, 3], &[0.0; 5]), Err(OutputError::Refused { .. })));
        assert!(!path.exists());
    }
}

//! Image decoding to planar RGB in [0, 1], and resizing.

use crate::error::InputError;
use crate::InputView;
use image::{DynamicImage, ImageFormat, ImageReader, Limits};
use std::io::{BufRead, Cursor, Seek};
use std::path::Path;

/// Decode limits, checked against the header before any pixel is decoded, so that a
/// small file declaring a huge image (a decompression bomb) costs nothing. 120
/// megapixels takes the largest camera sensors sold (~100 MP) and bounds the planar
/// f32 copy to 1.4 GB; no side may exceed 16384, the most a GPU texture can hold.
const MAX_SIDE: u32 = 16384;
const MAX_PIXELS: u64 = 120_000_000;
/// What the decoder itself may reserve (16-bit RGBA at 120 MP is 0.96 GB). Also the
/// largest file read: a compressed image is never larger than its pixels.
const MAX_DECODE_BYTES: u64 = 1 << 30;

/// An RGB image, planar `[3, H, W]` (all of R, then G, then B; rows top to bottom),
/// values in [0, 1]: the layout MODEL.md §0 gives images.
#[derive(Debug, Clone, PartialEq)]
pub struct RgbImage {
    pub width: u32,
    pub height: u32,
    pub data: Vec<f32>,
}

impl RgbImage {
    /// One channel (0 R, 1 G, 2 B) as a row-major `H x W` slice.
    pub fn channel(&self, c: usize) -> &[f32] {
        let n = self.width as usize * self.height as usize;
        &self.data[c * n..(c + 1) * n]
    }
}

/// A reader for `inner`; with `limit_size`, the decoder refuses more than the limits
/// on its own too (the header check below gives the clearer message first).
fn reader<R: BufRead + Seek>(inner: R, path: &Path, limit_size: bool) -> Result<ImageReader<R>, InputError> {
    // The content, not the extension, decides the format: exports often mislabel files.
    let mut reader = ImageReader::new(inner)
        .with_guessed_format()
        .map_err(|source| InputError::Io { path: path.to_path_buf(), source })?;
    let mut limits = Limits::default();
    if limit_size {
        limits.max_image_width = Some(MAX_SIDE);
        limits.max_image_height = Some(MAX_SIDE);
    }
    limits.max_alloc = Some(MAX_DECODE_BYTES);
    reader.limits(limits);
    Ok(reader)
}

/// Width and height from a header, refused when outside the decode limits.
fn header_size<R: BufRead + Seek>(inner: R, path: &Path) -> Result<(u32, u32), InputError> {
    let bad = |reason: String| InputError::BadImage { path: path.to_path_buf(), reason };
    let reader = reader(inner, path, false)?;
    if reader.format().is_none() {
        return Err(bad("not a PNG or JPEG file (its first bytes match no image format)".into()));
    }
    // The size is checked here rather than left to the decoder's limits so that the
    // message can say what the header declared.
    let (width, height) =
        reader.into_dimensions().map_err(|source| InputError::Image { path: path.to_path_buf(), source })?;
    if width == 0 || height == 0 {
        return Err(bad(format!("the header declares an empty {width}x{height} image")));
    }
    if width > MAX_SIDE || height > MAX_SIDE || u64::from(width) * u64::from(height) > MAX_PIXELS {
        return Err(bad(format!(
            "the header declares {width}x{height} pixels (width x height), more than the limit of \
             {MAX_SIDE} per side and {MAX_PIXELS} in all; refused before decoding"
        )));
    }
    Ok((width, height))
}

/// Width and height from the header of an image file held in memory, without decoding
/// the pixels; refused, naming `path`, when the bytes are no PNG or JPEG or the size is
/// outside the decode limits. [`load_image`] runs the same check first.
pub fn image_header_size(path: &Path, bytes: &[u8]) -> Result<(u32, u32), InputError> {
    header_size(Cursor::new(bytes), path)
}

/// [`image_header_size`] of a file, reading only its header.
pub(crate) fn image_size(path: &Path) -> Result<(u32, u32), InputError> {
    let file =
        std::fs::File::open(path).map_err(|source| InputError::Io { path: path.to_path_buf(), source })?;
    header_size(std::io::BufReader::new(file), path)
}

/// The whole file, refused unread when it is larger than any image within the limits.
fn read_image_file(path: &Path) -> Result<Vec<u8>, InputError> {
    let io = |source| InputError::Io { path: path.to_path_buf(), source };
    let len = std::fs::metadata(path).map_err(io)?.len();
    if len > MAX_DECODE_BYTES {
        return Err(InputError::BadImage {
            path: path.to_path_buf(),
            reason: format!("the file has {len} bytes, more than the {MAX_DECODE_BYTES} an image within the decode limits can take"),
        });
    }
    std::fs::read(path).map_err(io)
}

/// Whether a JPEG's end-of-image marker follows its last scan. The JPEG decoder fills
/// a truncated scan with grey and reports success, so a cut file would otherwise give
/// a silently wrong image. Entropy-coded data escapes every 0xFF byte, so the last
/// `FF DA` (start of scan) and `FF D9` (end of image) in the file are markers; an EXIF
/// thumbnail's own markers come before the main image's scan.
fn jpeg_is_complete(bytes: &[u8]) -> bool {
    let last = |marker: u8| bytes.windows(2).rposition(|w| w == [0xFF, marker]);
    matches!((last(0xDA), last(0xD9)), (Some(scan), Some(end)) if end > scan)
}

/// Samples of `channels` per pixel to planar RGB: grey (1 or 2 channels) is
/// replicated, alpha (the 2nd or 4th channel) dropped.
fn planar<T: Copy>(samples: &[T], channels: usize, pixels: usize, to_unit: impl Fn(T) -> f32) -> Vec<f32> {
    let mut data = vec![0.0; 3 * pixels];
    let (r, rest) = data.split_at_mut(pixels);
    let (g, b) = rest.split_at_mut(pixels);
    for (i, px) in samples.chunks_exact(channels).enumerate() {
        let (red, green, blue) = if channels < 3 { (px[0], px[0], px[0]) } else { (px[0], px[1], px[2]) };
        r[i] = to_unit(red);
        g[i] = to_unit(green);
        b[i] = to_unit(blue);
    }
    data
}

/// Decodes an 8- or 16-bit grey, grey+alpha, RGB or RGBA image (PNG or JPEG) held in
/// memory to planar RGB in [0, 1] (`v / 255` or `v / 65535`; no colour management, no
/// EXIF rotation: the pixels as stored, which is what COLMAP calibrated). The header is
/// checked against the decode limits first ([`image_header_size`]) and a JPEG cut
/// short is refused; `path` only names the image in errors.
pub fn decode_image(path: &Path, bytes: &[u8]) -> Result<RgbImage, InputError> {
    image_header_size(path, bytes)?;
    let reader = reader(Cursor::new(bytes), path, true)?;
    if reader.format() == Some(ImageFormat::Jpeg) && !jpeg_is_complete(bytes) {
        return Err(InputError::BadImage {
            path: path.to_path_buf(),
            reason: "the JPEG data stops before its end-of-image marker; the file is truncated".into(),
        });
    }
    let decoded = reader.decode().map_err(|source| InputError::Image { path: path.to_path_buf(), source })?;
    let (width, height) = (decoded.width(), decoded.height());
    let pixels = width as usize * height as usize;
    let channels = usize::from(decoded.color().channel_count());
    let u8_unit = |v: u8| f32::from(v) / 255.0;
    let u16_unit = |v: u16| f32::from(v) / 65535.0;
    let data = match &decoded {
        DynamicImage::ImageLuma8(img) => planar(img.as_raw(), channels, pixels, u8_unit),
        DynamicImage::ImageLumaA8(img) => planar(img.as_raw(), channels, pixels, u8_unit),
        DynamicImage::ImageRgb8(img) => planar(img.as_raw(), channels, pixels, u8_unit),
        DynamicImage::ImageRgba8(img) => planar(img.as_raw(), channels, pixels, u8_unit),
        DynamicImage::ImageLuma16(img) => planar(img.as_raw(), channels, pixels, u16_unit),
        DynamicImage::ImageLumaA16(img) => planar(img.as_raw(), channels, pixels, u16_unit),
        DynamicImage::ImageRgb16(img) => planar(img.as_raw(), channels, pixels, u16_unit),
        DynamicImage::ImageRgba16(img) => planar(img.as_raw(), channels, pixels, u16_unit),
        other => {
            return Err(InputError::UnsupportedPixels {
                path: path.to_path_buf(),
                color: format!("{:?}", other.color()),
            })
        }
    };
    Ok(RgbImage { width, height, data })
}

/// [`decode_image`] of a file.
pub fn load_image(path: &Path) -> Result<RgbImage, InputError> {
    decode_image(path, &read_image_file(path)?)
}

/// [`load_image`] for a view, refusing an image whose size is not its camera's (the
/// intrinsics would not describe its pixels) from the header, before decoding.
pub fn load_view_image(view: &InputView) -> Result<RgbImage, InputError> {
    let path = &view.image_path;
    let bytes = read_image_file(path)?;
    let size = image_header_size(path, &bytes)?;
    let camera = (view.camera.width, view.camera.height);
    if size != camera {
        return Err(InputError::SizeMismatch { path: path.clone(), image: size, camera });
    }
    decode_image(path, &bytes)
}

/// Source taps of one output sample along one axis: the first index and its weights.
struct Taps {
    first: usize,
    weights: Vec<f32>,
}

/// Taps for resampling `src` samples to `dst` along one axis, in the continuous pixel
/// convention (sample i covers [i, i+1), centre i + 0.5).
fn axis_taps(src: usize, dst: usize) -> Vec<Taps> {
    let scale = src as f64 / dst as f64;
    (0..dst)
        .map(|i| {
            if dst == src {
                Taps { first: i, weights: vec![1.0] }
            } else if dst < src {
                // Area: the share of output cell [i, i+1)·scale that each source cell covers.
                let (lo, hi) = (i as f64 * scale, ((i + 1) as f64 * scale).min(src as f64));
                let first = lo.floor() as usize;
                let last = (hi.ceil() as usize).min(src);
                let weights = (first..last)
                    .map(|j| ((hi.min(j as f64 + 1.0) - lo.max(j as f64)) / scale) as f32)
                    .collect();
                Taps { first, weights }
            } else {
                // Bilinear between the two source centres around the output centre;
                // past the outer centres the edge sample is held.
                let x = ((i as f64 + 0.5) * scale - 0.5).clamp(0.0, (src - 1) as f64);
                let first = (x.floor() as usize).min(src - 1);
                let f = (x - first as f64) as f32;
                if first + 1 < src {
                    Taps { first, weights: vec![1.0 - f, f] }
                } else {
                    Taps { first, weights: vec![1.0] }
                }
            }
        })
        .collect()
}

/// Resamples `src` (`channels` planes of `rows x cols`, row-major) along its rows to
/// `taps.len()` columns.
fn resample_rows(src: &[f32], cols: usize, taps: &[Taps]) -> Vec<f32> {
    let mut out = Vec::with_capacity(src.len() / cols.max(1) * taps.len());
    for row in src.chunks_exact(cols) {
        out.extend(
            taps.iter().map(|t| t.weights.iter().zip(&row[t.first..]).map(|(w, v)| w * v).sum::<f32>()),
        );
    }
    out
}

/// Resamples along the columns: `planes` planes of `rows x cols` to `taps.len()` rows.
fn resample_cols(src: &[f32], planes: usize, rows: usize, cols: usize, taps: &[Taps]) -> Vec<f32> {
    let mut out = vec![0.0; planes * taps.len() * cols];
    for (plane, out_plane) in src.chunks_exact(rows * cols).zip(out.chunks_exact_mut(taps.len() * cols)) {
        for (t, out_row) in taps.iter().zip(out_plane.chunks_exact_mut(cols)) {
            for (k, w) in t.weights.iter().enumerate() {
                let row = &plane[(t.first + k) * cols..(t.first + k + 1) * cols];
                out_row.iter_mut().zip(row).for_each(|(o, v)| *o += w * v);
            }
        }
    }
    out
}

/// Resizes to `width x height`, each axis on its own: shrinking averages the source
/// area each output pixel covers (so no aliasing and the mean is kept), enlarging
/// interpolates bilinearly between pixel centres (edges held), and an unchanged size
/// is an exact copy. Pixel centres map as `x' + 0.5 = s (x + 0.5)`, matching
/// [`s2smvs_geometry::Camera::resized`].
///
/// Panics if the image is empty but the target is not (there is nothing to sample).
pub fn resize_image(image: &RgbImage, width: u32, height: u32) -> RgbImage {
    if (image.width, image.height) == (width, height) {
        return image.clone();
    }
    let (w, h) = (image.width as usize, image.height as usize);
    let (new_w, new_h) = (width as usize, height as usize);
    assert!(new_w * new_h == 0 || w * h > 0, "cannot resize an empty {w}x{h} image to {new_w}x{new_h}");
    let data = if new_w * new_h == 0 {
        Vec::new()
    } else {
        let horizontal = resample_rows(&image.data, w, &axis_taps(w, new_w));
        resample_cols(&horizontal, 3, h, new_w, &axis_taps(h, new_h))
    };
    RgbImage { width, height, data }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn image(width: u32, height: u32, f: impl Fn(usize, u32, u32) -> f32) -> RgbImage {
        let mut data = Vec::new();
        for c in 0..3 {
            for y in 0..height {
                for x in 0..width {
                    data.push(f(c, x, y));
                }
            }
        }
        RgbImage { width, height, data }
    }

    fn close(a: &[f32], b: &[f32]) -> bool {
        a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-5)
    }

    #[test]
    fn the_same_size_is_an_exact_copy() {
        let img = image(5, 3, |c, x, y| (c * 100 + x as usize * 7 + y as usize) as f32 / 300.0);
        assert_eq!(resize_image(&img, 5, 3), img);
    }

    #[test]
    fn halving_averages_each_two_by_two_block() {
        let img = image(4, 2, |c, x, y| (c * 8 + y as usize * 4 + x as usize) as f32);
        let small = resize_image(&img, 2, 1);
        let expect: Vec<f32> = (0..3).flat_map(|c| [c as f32 * 8.0 + 2.5, c as f32 * 8.0 + 4.5]).collect();
        assert!(close(&small.data, &expect), "{:?}", small.data);
    }

    #[test]
    fn a_non_integer_shrink_keeps_the_mean_and_constant_images() {
        let img = image(10, 7, |c, x, y| ((x * 3 + y * 5) % 11) as f32 / 10.0 + c as f32);
        let small = resize_image(&img, 3, 4);
        assert_eq!(small.data.len(), 3 * 3 * 4);
        for c in 0..3 {
            let mean = |i: &RgbImage| i.channel(c).iter().sum::<f32>() / i.channel(c).len() as f32;
            assert!((mean(&img) - mean(&small)).abs() < 1e-4, "channel {c}");
        }
        let flat = image(10, 7, |_, _, _| 0.25);
        assert!(resize_image(&flat, 3, 4).data.iter().all(|v| (v - 0.25).abs() < 1e-6));
    }

    #[test]
    fn doubling_interpolates_between_pixel_centres() {
        let img = image(2, 1, |_, x, _| x as f32);
        let big = resize_image(&img, 4, 1);
        // Output centres 0.5, 1.5, 2.5, 3.5 sit at source positions 0.25 .. 1.75,
        // i.e. 0, 0.25, 0.75, 1 between the two source centres (edges held).
        assert!(close(big.channel(0), &[0.0, 0.25, 0.75, 1.0]), "{:?}", big.channel(0));
        let flat = image(3, 2, |_, _, _| 0.5);
        assert!(resize_image(&flat, 7, 5).data.iter().all(|v| (v - 0.5).abs() < 1e-6));
    }

    #[test]
    fn axes_resize_independently() {
        let img = image(4, 2, |_, x, y| (x + 10 * y) as f32);
        let out = resize_image(&img, 2, 4);
        // Columns averaged in pairs (0.5, 2.5), rows interpolated between 0 and 10.
        assert!(close(out.channel(1), &[0.5, 2.5, 3.0, 5.0, 8.0, 10.0, 10.5, 12.5]), "{:?}", out.channel(1));
    }
}

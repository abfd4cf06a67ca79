//! How a COLMAP fuzz input holds the three files of one model: a 4-byte header of two
//! u16 little-endian lengths (`cameras`, `images`; cut to what is there), then the files,
//! `points3D` taking the rest. Shared by the `colmap_text` and `colmap_binary` targets and
//! by the replay of their regressions (`crates/input/tests/fuzz_regressions.rs`), so a
//! kept input means the same model in both.

pub fn split(data: &[u8]) -> [&[u8]; 3] {
    let Some((head, rest)) = data.split_first_chunk::<4>() else { return [data, &[], &[]] };
    let cameras_len = usize::from(u16::from_le_bytes([head[0], head[1]])).min(rest.len());
    let (cameras, rest) = rest.split_at(cameras_len);
    let images_len = usize::from(u16::from_le_bytes([head[2], head[3]])).min(rest.len());
    let (images, points) = rest.split_at(images_len);
    [cameras, images, points]
}

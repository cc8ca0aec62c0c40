//! Export of one camera's full-resolution T as a scipy `.npz` sparse matrix
//! (what `scipy.sparse.save_npz` writes and `load_npz` reads: an uncompressed
//! zip of `indices.npy`, `indptr.npy`, `format.npy`, `shape.npy`, `data.npy`).
//!
//! The hierarchical levels are combined at projector-pixel resolution: every
//! stored value is spread evenly over its block's projector pixels (the box
//! reconstruction) and the levels are summed. Rows are camera pixel and
//! channel, `3 * (y * width + x) + c`; columns are projector pixels
//! `v * p + u`. Export only: an npz cannot be appended to, and a crash loses
//! its central directory.

use crate::geometry::{BlockGrid, ProjectorSize};
use crate::store::{bytes_of, npy};
use crate::transport::CameraTransport;
use std::io::Write;
use std::path::Path;

/// Which rows the export holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Channels {
    /// All three, rows `3 * pixel + c`.
    Rgb,
    /// One channel (0, 1, 2), rows = camera pixels.
    One(usize),
}

/// Projector pixel rectangle `(x0, x1, y0, y1)` of block `b` of `grid`.
fn block_rect(grid: BlockGrid, p: ProjectorSize, b: u32) -> (u32, u32, u32, u32) {
    let r = grid.rect(b, p);
    (r.x0, r.x1, r.y0, r.y1)
}

/// Entries of the full-resolution matrix (before duplicates are summed).
pub fn full_resolution_nnz(cam: &CameraTransport, p: ProjectorSize, ch: Channels) -> u64 {
    let per = if ch == Channels::Rgb { 3 } else { 1 };
    cam.levels
        .iter()
        .map(|l| {
            (0..l.blocks.len())
                .map(|i| {
                    let (x0, x1, y0, y1) = block_rect(l.grid(), p, l.blocks[i]);
                    let area = (x1 - x0) as u64 * (y1 - y0) as u64;
                    (l.indptr[i + 1] - l.indptr[i]) * area * per
                })
                .sum::<u64>()
        })
        .sum()
}

/// Writes the camera's full-resolution T as a CSC `.npz`. Fails (naming the
/// figure) if it would hold more than `max_nnz` entries.
pub fn write_npz(
    path: &Path,
    cam: &CameraTransport,
    p: ProjectorSize,
    ch: Channels,
    max_nnz: u64,
) -> Result<u64, String> {
    let nnz = full_resolution_nnz(cam, p, ch);
    if nnz > max_nnz {
        return Err(format!(
            "the full-resolution T of this camera has {nnz} entries (coarse levels spread over many projector pixels), over the limit of {max_nnz}; raise --max-nnz if the disk and memory allow"
        ));
    }
    let cols = p.pixels();
    let per = if ch == Channels::Rgb { 3 } else { 1 };
    let rows = cam.pixels() * per;
    // Column lists: (row, value) for every projector pixel.
    let mut col: Vec<Vec<(u32, f32)>> = vec![Vec::new(); cols];
    for l in &cam.levels {
        for i in 0..l.blocks.len() {
            let (x0, x1, y0, y1) = block_rect(l.grid(), p, l.blocks[i]);
            let area = ((x1 - x0) * (y1 - y0)) as f32;
            if area == 0.0 {
                continue;
            }
            let (pix, vals) = l.column(i);
            let mut entries = Vec::with_capacity(pix.len() * per);
            for (&k, v) in pix.iter().zip(vals) {
                match ch {
                    Channels::Rgb => {
                        for c in 0..3 {
                            entries.push((3 * k + c as u32, v[c] / area));
                        }
                    }
                    Channels::One(c) => entries.push((k, v[c] / area)),
                }
            }
            for y in y0..y1 {
                for x in x0..x1 {
                    col[(y * p.width + x) as usize].extend_from_slice(&entries);
                }
            }
        }
    }
    let mut indptr: Vec<i64> = Vec::with_capacity(cols + 1);
    let mut indices: Vec<i32> = Vec::new();
    let mut data: Vec<f32> = Vec::new();
    indptr.push(0);
    for c in &mut col {
        c.sort_unstable_by_key(|e| e.0);
        let mut last: Option<u32> = None;
        for &(r, v) in c.iter() {
            if last == Some(r) {
                *data.last_mut().unwrap() += v;
            } else {
                indices.push(r as i32);
                data.push(v);
                last = Some(r);
            }
        }
        c.clear();
        c.shrink_to_fit();
        indptr.push(indices.len() as i64);
    }
    if rows > i32::MAX as usize {
        return Err(format!("{rows} rows do not fit scipy's int32 indices"));
    }
    let files: Vec<(&str, Vec<u8>)> = vec![
        (
            "indices.npy",
            npy(
                "<i4",
                &[indices.len()],
                bytes_of(&indices, |v| v.to_le_bytes()),
            ),
        ),
        (
            "indptr.npy",
            npy(
                "<i8",
                &[indptr.len()],
                bytes_of(&indptr, |v| v.to_le_bytes()),
            ),
        ),
        ("format.npy", npy("|S3", &[], b"csc".to_vec())),
        (
            "shape.npy",
            npy(
                "<i8",
                &[2],
                bytes_of(&[rows as i64, cols as i64], |v| v.to_le_bytes()),
            ),
        ),
        (
            "data.npy",
            npy("<f4", &[data.len()], bytes_of(&data, |v| v.to_le_bytes())),
        ),
    ];
    write_zip(path, &files).map_err(|e| format!("{}: {e}", path.display()))?;
    Ok(data.len() as u64)
}

fn crc32(data: &[u8]) -> u32 {
    static TABLE: std::sync::OnceLock<[u32; 256]> = std::sync::OnceLock::new();
    let t = TABLE.get_or_init(|| {
        let mut t = [0u32; 256];
        for (i, e) in t.iter_mut().enumerate() {
            let mut c = i as u32;
            for _ in 0..8 {
                c = if c & 1 != 0 {
                    0xEDB8_8320 ^ (c >> 1)
                } else {
                    c >> 1
                };
            }
            *e = c;
        }
        t
    });
    let mut c = !0u32;
    for &b in data {
        c = t[((c ^ b as u32) & 0xFF) as usize] ^ (c >> 8);
    }
    !c
}

/// An uncompressed (stored) zip, written to a temporary name and renamed.
fn write_zip(path: &Path, files: &[(&str, Vec<u8>)]) -> std::io::Result<()> {
    let total: usize = files.iter().map(|f| f.1.len() + 100).sum();
    if total as u64 >= u32::MAX as u64 {
        return Err(std::io::Error::other(
            "the export is over 4 GB, which a plain zip cannot hold",
        ));
    }
    let mut out: Vec<u8> = Vec::with_capacity(total);
    let mut central: Vec<u8> = Vec::new();
    let le16 = |v: &mut Vec<u8>, x: u16| v.extend_from_slice(&x.to_le_bytes());
    let le32 = |v: &mut Vec<u8>, x: u32| v.extend_from_slice(&x.to_le_bytes());
    for (name, data) in files {
        let offset = out.len() as u32;
        let crc = crc32(data);
        let size = data.len() as u32;
        le32(&mut out, 0x0403_4b50);
        for x in [20u16, 0, 0, 0, 0x21] {
            le16(&mut out, x); // version, flags, method (stored), time, date (1980-01-01)
        }
        le32(&mut out, crc);
        le32(&mut out, size);
        le32(&mut out, size);
        le16(&mut out, name.len() as u16);
        le16(&mut out, 0);
        out.extend_from_slice(name.as_bytes());
        out.extend_from_slice(data);
        le32(&mut central, 0x0201_4b50);
        for x in [20u16, 20, 0, 0, 0, 0x21] {
            le16(&mut central, x);
        }
        le32(&mut central, crc);
        le32(&mut central, size);
        le32(&mut central, size);
        le16(&mut central, name.len() as u16);
        for x in [0u16, 0, 0, 0] {
            le16(&mut central, x); // extra, comment, disk, internal attributes
        }
        le32(&mut central, 0);
        le32(&mut central, offset);
        central.extend_from_slice(name.as_bytes());
    }
    let cd_offset = out.len() as u32;
    let cd_size = central.len() as u32;
    out.extend_from_slice(&central);
    le32(&mut out, 0x0605_4b50);
    for x in [0u16, 0, files.len() as u16, files.len() as u16] {
        le16(&mut out, x);
    }
    le32(&mut out, cd_size);
    le32(&mut out, cd_offset);
    le16(&mut out, 0);
    let tmp = path.with_extension("npz.tmp");
    let mut f = std::fs::File::create(&tmp)?;
    f.write_all(&out)?;
    f.sync_all()?;
    std::fs::rename(&tmp, path)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc32_matches_the_standard_check_value() {
        assert_eq!(crc32(b"123456789"), 0xCBF4_3926);
    }
}

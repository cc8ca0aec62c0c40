//! Helpers shared by the fuzz targets and the seed writer (`examples/make_seeds.rs`):
//! how a fuzz input is cut into the pieces a target feeds to `common`.

use common::column::DecodeLimits;

/// Bytes of a `column` input before the blob: the decode limits.
pub const COLUMN_LIMITS_LEN: usize = 5;

/// The limits a `column` input starts with: blocks (u16 LE), pixels (u16 LE),
/// max entries (one byte, times 32). `0xffff` stands for `u32::MAX` (the
/// decoder's edge); everything else stays small so a run is fast.
pub fn column_limits(prefix: &[u8; COLUMN_LIMITS_LEN]) -> DecodeLimits {
    let wide = |v: u16| {
        if v == u16::MAX {
            u32::MAX
        } else {
            u32::from(v)
        }
    };
    DecodeLimits {
        blocks: wide(u16::from_le_bytes([prefix[0], prefix[1]])),
        pixels: wide(u16::from_le_bytes([prefix[2], prefix[3]])),
        max_entries: usize::from(prefix[4]) * 32,
    }
}

/// The inverse of [`column_limits`] for the seeds (max entries rounded up to 32).
pub fn column_prefix(blocks: u16, pixels: u16, max_entries: usize) -> [u8; COLUMN_LIMITS_LEN] {
    let b = blocks.to_le_bytes();
    let p = pixels.to_le_bytes();
    let m = max_entries.div_ceil(32).min(255) as u8;
    [b[0], b[1], p[0], p[1], m]
}

/// Separates the files of a `store` input: the manifest comes first, then
/// every further file is `SEP`, its path relative to the store, `\n`, its bytes.
pub const STORE_SEP: &[u8] = b"\n%%file ";

/// At most this many files besides the manifest, and path length.
pub const STORE_MAX_FILES: usize = 24;
const STORE_MAX_PATH: usize = 96;

/// Cuts a `store` input into the manifest and the other files. Paths that
/// could leave the store directory (absolute, `..`, odd characters) are dropped,
/// so a fuzz input only ever writes inside the scratch directory.
pub fn split_store(data: &[u8]) -> (&[u8], Vec<(String, &[u8])>) {
    let mut parts = split(data, STORE_SEP);
    let manifest = parts.remove(0);
    let mut files = Vec::new();
    for part in parts.into_iter().take(STORE_MAX_FILES) {
        let nl = part.iter().position(|&b| b == b'\n').unwrap_or(part.len());
        let (name, body) = (&part[..nl], part.get(nl + 1..).unwrap_or(&[]));
        let Ok(name) = std::str::from_utf8(name) else {
            continue;
        };
        let ok = !name.is_empty()
            && name.len() <= STORE_MAX_PATH
            && name
                .bytes()
                .all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b"._-/".contains(&b))
            && name
                .split('/')
                .all(|c| !c.is_empty() && c != "." && c != "..")
            && name != common::store::MANIFEST
            && !files.iter().any(|(n, _): &(String, &[u8])| n == name);
        if ok {
            files.push((name.to_string(), body));
        }
    }
    (manifest, files)
}

/// The inverse of [`split_store`], for the seeds.
pub fn join_store(manifest: &[u8], files: &[(String, Vec<u8>)]) -> Vec<u8> {
    let mut out = manifest.to_vec();
    for (name, body) in files {
        out.extend_from_slice(STORE_SEP);
        out.extend_from_slice(name.as_bytes());
        out.push(b'\n');
        out.extend_from_slice(body);
    }
    out
}

fn split<'a>(data: &'a [u8], sep: &[u8]) -> Vec<&'a [u8]> {
    let mut out = Vec::new();
    let mut start = 0;
    let mut i = 0;
    while i + sep.len() <= data.len() {
        if &data[i..i + sep.len()] == sep {
            out.push(&data[start..i]);
            i += sep.len();
            start = i;
        } else {
            i += 1;
        }
    }
    out.push(&data[start..]);
    out
}

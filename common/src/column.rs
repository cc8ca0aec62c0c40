//! The wire encoding of sparse transport (T) columns: how a node agent packs the
//! [`TransportEntry`] values of one camera at one hierarchy level into an opaque
//! byte blob for the coordinator, and how the coordinator unpacks it. The format
//! is specified byte by byte in `docs/column-encoding.md` (enough to write a
//! decoder in another language from it alone).
//!
//! [`decode`] reads bytes that come from the network. It must never panic and
//! never allocate beyond what the caller's [`DecodeLimits`] allow, whatever the
//! input: every count and length is checked against the limits (and against what
//! the zstd frames can possibly hold) before anything is allocated, zstd
//! decompresses into a buffer of exactly the declared size and no further, and
//! every varint, id and value is checked before it is used. [`encode`] trusts its
//! caller (duplicates and non-finite values are caller bugs, caught by
//! `debug_assert!`).

use crate::acquisition::TransportEntry;
use half::f16;
use half::slice::{HalfBitsSliceExt, HalfFloatSliceExt};
use serde::{Deserialize, Serialize};
use std::cell::RefCell;

/// The first four bytes of every blob.
pub const MAGIC: [u8; 4] = *b"DPTC";
/// The format version this module writes and reads.
pub const VERSION: u8 = 2;
/// Bytes of the uncompressed header before the zstd frames.
pub const HEADER_LEN: usize = 19;
/// f16 values are scaled by `2^e` so that the largest magnitude is at most this.
const F16_TARGET: f64 = 32768.0;
/// The longest LEB128 encoding of a `u32`.
const MAX_VARINT_LEN: u64 = 5;
/// zstd's largest block, and so the most one compressed block can regenerate.
const ZSTD_BLOCK_MAX: u64 = 128 * 1024;
const ZSTD_MAGIC: [u8; 4] = [0x28, 0xb5, 0x2f, 0xfd];
/// The least bytes of a zstd frame: magic, descriptor, a window descriptor or
/// a one-byte content size, one block header.
const MIN_FRAME_LEN: usize = 9;

/// How the RGB values are stored.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum ValueFormat {
    /// IEEE half floats after scaling by a power of two chosen per blob, so
    /// that the largest magnitude maps into (16384, 32768]. Relative error at
    /// most 2^-11 for magnitudes down to about 2^-29 of the blob's largest;
    /// below that (f16 subnormals) precision falls off gradually.
    #[default]
    F16,
    /// IEEE single floats, exact.
    F32,
}

impl ValueFormat {
    fn code(self) -> u8 {
        match self {
            ValueFormat::F16 => 0,
            ValueFormat::F32 => 1,
        }
    }

    fn from_code(code: u8) -> Option<Self> {
        match code {
            0 => Some(ValueFormat::F16),
            1 => Some(ValueFormat::F32),
            _ => None,
        }
    }

    /// Bytes of one stored value (one channel of one entry).
    fn value_bytes(self) -> usize {
        match self {
            ValueFormat::F16 => 2,
            ValueFormat::F32 => 4,
        }
    }
}

/// How [`encode`] writes a blob.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EncodeOptions {
    pub values: ValueFormat,
    /// zstd compression level: 1 (the default) is fast, 3 was about 5 % smaller
    /// on the demo rig's capture; out-of-range levels are clamped by zstd.
    pub zstd_level: i32,
    /// F16 only: every value is rounded to the nearest multiple of the largest
    /// power of two that is at most `quantum` (absolute, in the values' units)
    /// and not finer than the value's own f16 precision, so the error is at
    /// most `quantum / 2` besides f16's own. The mantissa bits below it are
    /// zero and compress. Agents set it to a fraction of their camera's noise
    /// (`capture.quantise_sigmas`): bits below the noise are noise. 0 (the
    /// default) keeps every f16 bit. The format is unchanged: decoders never
    /// need to know.
    pub quantum: f32,
    /// F16 only: at most this many of the 10 mantissa bits are kept (values
    /// rounded to a relative precision of `2^-(bits + 1)`); 10 keeps them all.
    pub mantissa_bits: u8,
}

impl Default for EncodeOptions {
    fn default() -> Self {
        EncodeOptions {
            values: ValueFormat::F16,
            zstd_level: 1,
            quantum: 0.0,
            mantissa_bits: 10,
        }
    }
}

/// What [`decode`] accepts: block ids must be `< blocks`, pixel ids `< pixels`,
/// and a blob may hold at most `max_entries` entries. The decoder allocates at
/// most about `27 * max_entries` bytes for the payload plus the output vector.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct DecodeLimits {
    pub blocks: u32,
    pub pixels: u32,
    pub max_entries: usize,
}

/// Why a blob was rejected. Each message says exactly what is wrong.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum CodecError {
    #[error("truncated header: a column blob starts with a {expected}-byte header, {present} bytes present")]
    TruncatedHeader { expected: usize, present: usize },
    #[error("bad magic {found:02x?}: a column blob starts with the bytes \"DPTC\" (44 50 54 43)")]
    BadMagic { found: [u8; 4] },
    #[error("unsupported format version {found}: this decoder reads version {supported}")]
    UnsupportedVersion { found: u8, supported: u8 },
    #[error("unknown value format {found}: 0 is f16, 1 is f32")]
    UnknownValueFormat { found: u8 },
    #[error("scale exponent {found} in an f32 blob: it must be 0 (only f16 values are scaled)")]
    ScaleInF32Blob { found: i8 },
    #[error("entry count {count} over the limit of {limit} entries per blob")]
    CountOverLimit { count: u32, limit: usize },
    #[error("column count {columns} exceeds the entry count {entries}: every column holds at least one entry")]
    TooManyColumns { columns: u32, entries: u32 },
    #[error("decompressed size over limit: the header declares a {declared}-byte payload, but {entries} entries in {columns} columns take at most {limit} bytes")]
    DecompressedSizeOverLimit {
        declared: u32,
        limit: u64,
        entries: u32,
        columns: u32,
    },
    #[error("decompressed size too small: the header declares a {declared}-byte payload, but {entries} entries in {columns} columns take at least {minimum} bytes")]
    DecompressedSizeTooSmall {
        declared: u32,
        minimum: u64,
        entries: u32,
        columns: u32,
    },
    #[error("truncated payload: the zstd frames need at least {expected} bytes of the blob, {present} present")]
    TruncatedFrame { expected: usize, present: usize },
    #[error("corrupt zstd frame at blob offset {offset}: {reason}")]
    BadFrame { offset: usize, reason: &'static str },
    #[error(
        "{extra} trailing bytes after the last zstd frame, which ends at blob offset {frame_end}"
    )]
    TrailingBytes { extra: usize, frame_end: usize },
    #[error("payload length mismatch: the header declares {declared} bytes, the zstd frames hold {frame} (a frame is missing or altered, or the header is)")]
    PayloadLengthMismatch { declared: u32, frame: u64 },
    #[error("payload length mismatch: the header declares {declared} bytes, the zstd frames can hold at most {bound}")]
    FrameTooSmall { declared: u32, bound: u64 },
    #[error("zstd decompression failed: {0}")]
    Decompress(String),
    #[error("truncated payload: {what} needs {expected} bytes of the decompressed payload, {present} present")]
    TruncatedPayload {
        what: &'static str,
        expected: usize,
        present: usize,
    },
    #[error("varint at payload offset {offset} overflows u32 (more than 5 bytes or a value of 2^32 or more)")]
    VarintOverflow { offset: usize },
    #[error("block id {block} out of range: block ids must be < {limit}")]
    BlockOutOfRange { block: u64, limit: u32 },
    #[error("pixel id {pixel} in block {block} out of range: pixel ids must be < {limit}")]
    PixelOutOfRange { block: u32, pixel: u64, limit: u32 },
    #[error("block ids not strictly increasing: block {block} appears in two columns (block delta 0 after the first column)")]
    DuplicateBlock { block: u32 },
    #[error("pixel ids not strictly increasing: pixel {pixel} appears twice in the column of block {block} (pixel delta 0 after the first entry)")]
    DuplicatePixel { block: u32, pixel: u32 },
    #[error("empty column: block {block} has entry count 0")]
    EmptyColumn { block: u32 },
    #[error("count mismatch: the column of block {block} takes the entries past the header's {declared}")]
    ColumnsOverfill { block: u32, declared: u32 },
    #[error("count mismatch: the columns hold {found} entries, the header declares {declared}")]
    ColumnsUnderfill { found: u64, declared: u32 },
    #[error("non-finite value (NaN or infinite, after undoing the scale 2^{scale}) at block {block}, pixel {pixel}, channel {channel}")]
    NonFinite {
        block: u32,
        pixel: u32,
        channel: usize,
        scale: i8,
    },
    #[error("{extra} trailing bytes in the decompressed payload after the values")]
    TrailingPayload { extra: usize },
}

/// Packs `entries` (any order) into a blob: columns sorted by block, pixels
/// ascending within a column.
///
/// Two entries with the same `(block, pixel)` are a caller bug: debug builds
/// panic, release builds keep the first one given. Non-finite values are a caller
/// bug too: debug builds panic, release builds write them and [`decode`] rejects
/// the blob. Panics if a count or the payload does not fit in a `u32` (over
/// about 250 million entries).
pub fn encode(entries: &[TransportEntry], opts: &EncodeOptions) -> Vec<u8> {
    debug_assert!(
        entries.iter().all(|e| e.rgb.iter().all(|v| v.is_finite())),
        "column::encode: non-finite value in the entries"
    );
    // Agents give entries sorted: then they are used as they are.
    let key = |e: &TransportEntry| u64::from(e.block) << 32 | u64::from(e.pixel);
    let sorted;
    let order: &[TransportEntry] = if entries.windows(2).all(|w| key(&w[0]) < key(&w[1])) {
        entries
    } else {
        let mut v = entries.to_vec();
        // Unstable (about half the time of a stable sort for the ~5,000
        // pixel-major entries of an orchestration-bench camera's last level);
        // with no two entries of one (block, pixel) the order is the same.
        // Duplicates are sorted again stably, so that of two the first given
        // comes first and stays.
        v.sort_unstable_by_key(key);
        if v.windows(2).any(|w| key(&w[0]) == key(&w[1])) {
            v.copy_from_slice(entries);
            v.sort_by_key(key);
        }
        let before = v.len();
        v.dedup_by_key(|e| key(e));
        debug_assert_eq!(
            before,
            v.len(),
            "column::encode: duplicate (block, pixel) entries"
        );
        sorted = v;
        &sorted
    };
    let n = order.len();
    let level = opts.zstd_level;
    // Three zstd frames: the index section, then each half of the value
    // section (f16: the low-byte plane, the high-byte plane). The index is
    // built and compressed beside the values, the halves side by side: zstd
    // was two thirds of encoding on one core. The index's side is the longer
    // (on the bench's T: 2.0 ms to build, 3.3 to compress, against 2.6 for
    // the values), so the values' thread compresses the high half itself and
    // leaves the low half to be taken by the index's thread when it is done
    // (the halves were compressed after both sides before: a pass over the
    // bench's levels took 9.9-10.3 ms, now 8.9-9.5). The frames are the same
    // whether or not threads build them.
    let two = n >= PARALLEL_ENTRIES;
    let ((index_len, columns, index_frame), (values_len, scale, first, second)) = both(
        two,
        || {
            let (index, columns) = index_section(order);
            (index.len(), columns, compress(&index, level, Part::Plain))
        },
        || {
            let (values, scale) = value_section(order, opts);
            let (low, high) = values.split_at(values.len() / 2);
            let (second, first) = both(
                two,
                || compress(high, level, Part::HighBytes),
                || compress(low, level, Part::Plain),
            );
            (values.len(), scale, first, second)
        },
    );
    let payload_len = index_len + values_len;
    // An empty blob is its header alone.
    let frames = if n == 0 {
        vec![]
    } else {
        vec![index_frame, first, second]
    };
    let mut out = Vec::with_capacity(HEADER_LEN + frames.iter().map(Vec::len).sum::<usize>());
    out.extend_from_slice(&MAGIC);
    out.push(VERSION);
    out.push(opts.values.code());
    out.push(scale as u8);
    out.extend_from_slice(&count_u32(n).to_le_bytes());
    out.extend_from_slice(&columns.to_le_bytes());
    out.extend_from_slice(&count_u32(payload_len).to_le_bytes());
    for f in &frames {
        out.extend_from_slice(f);
    }
    out
}

/// `(a(), b())`, on two threads when `two`.
fn both<A: Send, B: Send>(
    two: bool,
    a: impl FnOnce() -> A + Send,
    b: impl FnOnce() -> B + Send,
) -> (A, B) {
    if two {
        rayon::join(a, b)
    } else {
        (a(), b())
    }
}

/// How a part of the payload is compressed.
#[derive(Clone, Copy, PartialEq)]
enum Part {
    /// The index section and the low half of the values: zstd's `level` as it is.
    Plain,
    /// The high half of the values (f16: the sign, exponent and top mantissa
    /// bits), which repeat in short runs: at level 1 zstd found matches of 5-6
    /// bytes all over it, and coding that many sequences took as long as the
    /// rest of the blob. A minimum match of 7 and a 1024-entry hash table
    /// keep the long runs: on the bench's captured T this plane came out 5%
    /// larger (about 2% of the blob) in half the time.
    HighBytes,
}

/// `payload` as one zstd frame at `level`, with a compression context per
/// thread and part, kept (a blob takes three frames; a context's tables are
/// allocated and zeroed when it is made).
fn compress(payload: &[u8], level: i32, part: Part) -> Vec<u8> {
    type Contexts = Vec<(i32, Part, zstd::bulk::Compressor<'static>)>;
    thread_local! {
        static CONTEXTS: RefCell<Contexts> = const { RefCell::new(Vec::new()) };
    }
    CONTEXTS.with(|c| {
        let mut c = c.borrow_mut();
        let at = match c.iter().position(|(l, p, _)| *l == level && *p == part) {
            Some(at) => at,
            None => {
                let mut z = zstd::bulk::Compressor::new(level).expect("zstd makes a context");
                if part == Part::HighBytes {
                    use zstd::zstd_safe::CParameter;
                    z.set_parameter(CParameter::MinMatch(7))
                        .and_then(|_| z.set_parameter(CParameter::HashLog(10)))
                        .expect("zstd takes a minimum match and a hash size");
                }
                c.push((level, part, z));
                c.len() - 1
            }
        };
        c[at]
            .2
            .compress(payload)
            .expect("zstd compresses an in-memory buffer")
    })
}

/// Entries from which [`encode`] builds its two sections on two threads.
const PARALLEL_ENTRIES: usize = 1 << 15;

/// The index section of sorted `entries` (per column the block delta, the
/// entry count, the pixel deltas) and the number of columns.
fn index_section(entries: &[TransportEntry]) -> (Vec<u8>, u32) {
    // About two bytes an entry. The varints go in by index, not by push, into
    // room made ahead for each column's longest encoding (a push checks the
    // capacity every byte: 2.0 ms against 2.5-2.9 for the bench's 316k
    // entries, on the critical path of encoding).
    let n = entries.len();
    let mut out = vec![0u8; n * 2 + 16];
    let mut at = 0;
    let mut columns: u32 = 0;
    let mut prev_block = 0u32;
    let mut i = 0;
    while i < n {
        let block = entries[i].block;
        let len = entries[i..]
            .iter()
            .position(|e| e.block != block)
            .unwrap_or(n - i);
        let room = at + MAX_VARINT * (2 + len);
        if room > out.len() {
            out.resize(room.max(2 * out.len()), 0);
        }
        at = put_varint_at(&mut out, at, block - prev_block);
        at = put_varint_at(&mut out, at, count_u32(len));
        let mut prev_pixel = 0u32;
        for e in &entries[i..i + len] {
            at = put_varint_at(&mut out, at, e.pixel - prev_pixel);
            prev_pixel = e.pixel;
        }
        prev_block = block;
        columns += 1;
        i += len;
    }
    out.truncate(at);
    (out, columns)
}

/// The value section of `entries`: R, G, B of every entry in order,
/// byte-shuffled into planes; and the f16 scale exponent (0 for f32).
fn value_section(entries: &[TransportEntry], opts: &EncodeOptions) -> (Vec<u8>, i8) {
    let n = entries.len();
    match opts.values {
        ValueFormat::F16 => {
            let e = scale_exponent(f64::from(max_magnitude(entries)));
            // A power of two, exact in f32 for every i8 exponent, and so is
            // every product that f16 does not flush to zero: one rounding.
            let factor = 2f64.powi(i32::from(e)) as f32;
            // The power of two of the step, in the scaled values' units.
            let step = if opts.quantum > 0.0 && opts.quantum.is_finite() {
                (f64::from(opts.quantum) * f64::from(factor)).log2().floor() as i32
            } else {
                i32::MIN
            };
            let rounding = Rounding::new(step, opts.mantissa_bits.min(10));
            // Low bytes, then high bytes.
            let mut out = vec![0u8; 6 * n];
            let (low, high) = out.split_at_mut(3 * n);
            f16_planes(entries, factor, rounding.as_ref(), low, high);
            (out, e)
        }
        ValueFormat::F32 => {
            let bits: Vec<u32> = entries
                .iter()
                .flat_map(|e| e.rgb)
                .map(f32::to_bits)
                .collect();
            let mut out = Vec::with_capacity(12 * n);
            for plane in 0..4 {
                out.extend(bits.iter().map(|b| (b >> (8 * plane)) as u8));
            }
            (out, 0)
        }
    }
}

/// The values of `entries` times `factor`, rounded, as f16 split into
/// their low and high bytes; compiled for AVX2 as well, used where the CPU
/// has it (the scaling and rounding take 8 values at a time).
fn f16_planes(
    entries: &[TransportEntry],
    factor: f32,
    rounding: Option<&Rounding>,
    low: &mut [u8],
    high: &mut [u8],
) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        #[target_feature(enable = "avx2")]
        unsafe fn avx2(
            entries: &[TransportEntry],
            factor: f32,
            rounding: Option<&Rounding>,
            low: &mut [u8],
            high: &mut [u8],
        ) {
            f16_planes_any(entries, factor, rounding, low, high)
        }
        // SAFETY: the CPU has AVX2, checked just above.
        return unsafe { avx2(entries, factor, rounding, low, high) };
    }
    f16_planes_any(entries, factor, rounding, low, high)
}

#[inline(always)]
fn f16_planes_any(
    entries: &[TransportEntry],
    factor: f32,
    rounding: Option<&Rounding>,
    low: &mut [u8],
    high: &mut [u8],
) {
    // A run of entries at a time, in cache.
    const RUN: usize = 512;
    let mut scaled = [0.0f32; 3 * RUN];
    let mut bits = [0u16; 3 * RUN];
    for ((run, low), high) in entries
        .chunks(RUN)
        .zip(low.chunks_mut(3 * RUN))
        .zip(high.chunks_mut(3 * RUN))
    {
        let m = 3 * run.len();
        for (s, e) in scaled.chunks_exact_mut(3).zip(run) {
            s[0] = e.rgb[0] * factor;
            s[1] = e.rgb[1] * factor;
            s[2] = e.rgb[2] * factor;
        }
        if let Some(r) = rounding {
            r.apply(&mut scaled[..m]);
        }
        // Eight at a time with F16C where the CPU has it.
        bits[..m]
            .reinterpret_cast_mut::<f16>()
            .convert_from_f32_slice(&scaled[..m]);
        for ((&b, l), h) in bits[..m].iter().zip(low).zip(high) {
            *l = b as u8;
            *h = (b >> 8) as u8;
        }
    }
}

/// The largest finite magnitude of any value (0 if there is none).
fn max_magnitude(entries: &[TransportEntry]) -> f32 {
    // Per channel, the largest magnitude's bits: for finite magnitudes the
    // integer order is the numeric one, and three chains run side by side.
    let mut max_bits = [0u32; 3];
    for e in entries {
        for (m, v) in max_bits.iter_mut().zip(e.rgb) {
            let b = v.to_bits() & 0x7fff_ffff;
            // Infinities and NaN (at and above 0x7f80_0000) never win.
            *m = (*m).max(if b < 0x7f80_0000 { b } else { 0 });
        }
    }
    f32::from_bits(max_bits.into_iter().max().unwrap_or(0))
}

/// Scaled values rounded, before their conversion to f16, to the nearest
/// multiple (ties to even) of `2^step` or of their own `2^(exponent - keep)`
/// (`keep` mantissa bits), whichever is coarser. Both grids are powers of two
/// no finer than f16's own at the value's magnitude (f16 normals), so the
/// conversion after it is exact there: one rounding. The per-value grid comes
/// from the value's exponent bits with integer arithmetic and the rounding is
/// an add and a subtract of `1.5 * 2^23` grids, so the loop vectorises. (The
/// f16 bits were rounded after the conversion until 2026-12: twice as slow.)
struct Rounding {
    /// f32 bits of `2^step` (at least the smallest normal, at most `2^30`:
    /// coarser than any scaled value, which is at most 32768).
    step_bits: i32,
    /// `keep << 23`: subtracted from a value's exponent bits, its grid's.
    keep_bits: i32,
}

impl Rounding {
    /// `None` when nothing is dropped (no quantum, all 10 mantissa bits):
    /// the f16 conversion alone rounds.
    fn new(step: i32, keep: u8) -> Option<Rounding> {
        if step == i32::MIN && keep >= 10 {
            return None;
        }
        Some(Rounding {
            step_bits: (step.clamp(-126, 30) + 127) << 23,
            keep_bits: i32::from(keep.min(10)) << 23,
        })
    }

    #[inline(always)]
    fn apply(&self, values: &mut [f32]) {
        for v in values {
            let exp_bits = (v.to_bits() & 0x7f80_0000) as i32;
            let grid = (exp_bits - self.keep_bits).max(self.step_bits);
            // 1.5 * 2^23 grids: adding it leaves no bits below the grid
            // (|v| < 2^(keep + 1) grids, far below 2^22 of them).
            let magic = f32::from_bits((grid + (23 << 23)) as u32 | 0x0040_0000);
            let r = (*v + magic) - magic;
            // A value that rounds to zero keeps its sign (-0.0 stays -0.0).
            *v = f32::from_bits(r.to_bits() | (v.to_bits() & 0x8000_0000));
        }
    }
}

/// Unpacks a blob, checking everything against `limits`. The entries come back
/// sorted by `(block, pixel)`. Never panics; allocates at most the declared
/// payload (itself bounded by `limits.max_entries`) and the output.
pub fn decode(bytes: &[u8], limits: &DecodeLimits) -> Result<Vec<TransportEntry>, CodecError> {
    let header = Header::parse(bytes, limits)?;
    let frames = &bytes[HEADER_LEN..];
    if frames.is_empty() {
        // An empty payload has no frame; any other needs one at least.
        if header.payload_len == 0 {
            return parse_payload(&[], &header, limits);
        }
        return Err(CodecError::TruncatedFrame {
            expected: HEADER_LEN + MIN_FRAME_LEN,
            present: HEADER_LEN,
        });
    }
    // What follows the header or a frame is a frame (or, cut short, the
    // start of one's magic); anything else is trailing bytes.
    let frame_starts = |rest: &[u8]| {
        rest.starts_with(&ZSTD_MAGIC) || (rest.len() < 4 && ZSTD_MAGIC.starts_with(rest))
    };
    if header.payload_len == 0 && !frame_starts(frames) {
        return Err(CodecError::TrailingBytes {
            extra: frames.len(),
            frame_end: HEADER_LEN,
        });
    }
    // Walk every frame (they run to the end of the blob) before decompressing
    // any: their content sizes, where recorded, must add up to the declared
    // length, and their blocks must be able to hold it.
    let (mut content_size, mut max_content, mut pos) = (Some(0u64), 0u64, 0usize);
    loop {
        let info = walk_frame(&frames[pos..], HEADER_LEN + pos)?;
        // Frame headers declare up to 2^64 - 1 bytes each: the sums saturate
        // (a saturated sum is a mismatch with any u32 length below).
        content_size = content_size
            .zip(info.content_size)
            .map(|(a, b)| a.saturating_add(b));
        max_content = max_content.saturating_add(info.max_content);
        pos += info.len;
        let rest = &frames[pos..];
        if rest.is_empty() {
            break;
        }
        if !frame_starts(rest) {
            return Err(CodecError::TrailingBytes {
                extra: rest.len(),
                frame_end: HEADER_LEN + pos,
            });
        }
    }
    if let Some(size) = content_size {
        if size != u64::from(header.payload_len) {
            return Err(CodecError::PayloadLengthMismatch {
                declared: header.payload_len,
                frame: size,
            });
        }
    }
    if u64::from(header.payload_len) > max_content {
        return Err(CodecError::FrameTooSmall {
            declared: header.payload_len,
            bound: max_content,
        });
    }

    // The declared length is within the limits and within what the frames can
    // regenerate: allocate exactly that, and let zstd write no further (it
    // decompresses concatenated frames one after the other).
    let mut payload: Vec<u8> = Vec::new();
    payload
        .try_reserve_exact(header.payload_len as usize)
        .map_err(|e| CodecError::Decompress(format!("cannot allocate the payload: {e}")))?;
    let written = zstd::bulk::Decompressor::new()
        .and_then(|mut d| d.decompress_to_buffer(frames, &mut payload))
        .map_err(|e| CodecError::Decompress(e.to_string()))?;
    if written != header.payload_len as usize || payload.len() != written {
        return Err(CodecError::PayloadLengthMismatch {
            declared: header.payload_len,
            frame: written as u64,
        });
    }
    parse_payload(&payload, &header, limits)
}

/// The header fields, checked against each other and the limits.
struct Header {
    values: ValueFormat,
    scale: i8,
    entries: u32,
    columns: u32,
    payload_len: u32,
}

impl Header {
    fn parse(bytes: &[u8], limits: &DecodeLimits) -> Result<Header, CodecError> {
        if bytes.len() < HEADER_LEN {
            return Err(CodecError::TruncatedHeader {
                expected: HEADER_LEN,
                present: bytes.len(),
            });
        }
        let found = [bytes[0], bytes[1], bytes[2], bytes[3]];
        if found != MAGIC {
            return Err(CodecError::BadMagic { found });
        }
        if bytes[4] != VERSION {
            return Err(CodecError::UnsupportedVersion {
                found: bytes[4],
                supported: VERSION,
            });
        }
        let values = ValueFormat::from_code(bytes[5])
            .ok_or(CodecError::UnknownValueFormat { found: bytes[5] })?;
        let scale = bytes[6] as i8;
        if values == ValueFormat::F32 && scale != 0 {
            return Err(CodecError::ScaleInF32Blob { found: scale });
        }
        let u32_at = |at: usize| {
            u32::from_le_bytes([bytes[at], bytes[at + 1], bytes[at + 2], bytes[at + 3]])
        };
        let entries = u32_at(7);
        let columns = u32_at(11);
        let payload_len = u32_at(15);
        if u64::from(entries) > limits.max_entries as u64 {
            return Err(CodecError::CountOverLimit {
                count: entries,
                limit: limits.max_entries,
            });
        }
        if columns > entries {
            return Err(CodecError::TooManyColumns { columns, entries });
        }
        // Per column two varints, per entry one varint and three values.
        let per_entry_values = 3 * values.value_bytes() as u64;
        let max_len = u64::from(columns) * 2 * MAX_VARINT_LEN
            + u64::from(entries) * (MAX_VARINT_LEN + per_entry_values);
        let min_len = u64::from(columns) * 2 + u64::from(entries) * (1 + per_entry_values);
        if u64::from(payload_len) > max_len {
            return Err(CodecError::DecompressedSizeOverLimit {
                declared: payload_len,
                limit: max_len,
                entries,
                columns,
            });
        }
        if u64::from(payload_len) < min_len {
            return Err(CodecError::DecompressedSizeTooSmall {
                declared: payload_len,
                minimum: min_len,
                entries,
                columns,
            });
        }
        Ok(Header {
            values,
            scale,
            entries,
            columns,
            payload_len,
        })
    }
}

/// Where a zstd frame ends, and what it can decompress to.
struct FrameInfo {
    /// Bytes of the frame, header to checksum.
    len: usize,
    /// The content size the frame header records, if it does.
    content_size: Option<u64>,
    /// An upper bound on the decompressed size from the block headers.
    max_content: u64,
}

/// Walks one zstd frame's header and block headers (RFC 8878, section 3.1.1)
/// without decompressing, so that truncation and trailing bytes are found
/// exactly and the declared size is checked against what the blocks can hold.
/// `base` is the frame's offset in the blob, for the messages.
fn walk_frame(frame: &[u8], base: usize) -> Result<FrameInfo, CodecError> {
    let need = |end: usize| -> Result<(), CodecError> {
        if frame.len() < end {
            Err(CodecError::TruncatedFrame {
                expected: base + end,
                present: base + frame.len(),
            })
        } else {
            Ok(())
        }
    };
    let bad = |at: usize, reason: &'static str| CodecError::BadFrame {
        offset: base + at,
        reason,
    };
    need(4)?;
    if frame[..4] != ZSTD_MAGIC {
        return Err(bad(0, "no zstd frame magic (28 b5 2f fd)"));
    }
    need(5)?;
    let fhd = frame[4];
    if fhd & 0x08 != 0 {
        return Err(bad(4, "reserved bit of the frame header descriptor set"));
    }
    let single_segment = fhd & 0x20 != 0;
    let checksum = fhd & 0x04 != 0;
    let did_len = [0usize, 1, 2, 4][usize::from(fhd & 0x03)];
    let fcs_len = match fhd >> 6 {
        0 if single_segment => 1,
        0 => 0,
        1 => 2,
        2 => 4,
        _ => 8,
    };
    let mut pos = 5 + usize::from(!single_segment) + did_len;
    need(pos + fcs_len)?;
    let content_size = if fcs_len == 0 {
        None
    } else {
        let mut raw = [0u8; 8];
        raw[..fcs_len].copy_from_slice(&frame[pos..pos + fcs_len]);
        let v = u64::from_le_bytes(raw);
        Some(if fcs_len == 2 { v + 256 } else { v })
    };
    pos += fcs_len;
    let mut max_content = 0u64;
    loop {
        need(pos + 3)?;
        let h = u32::from_le_bytes([frame[pos], frame[pos + 1], frame[pos + 2], 0]);
        let last = h & 1 != 0;
        let size = u64::from(h >> 3);
        let stored = match (h >> 1) & 3 {
            0 => {
                max_content += size;
                size
            }
            1 => {
                max_content += size;
                1
            }
            2 => {
                max_content += ZSTD_BLOCK_MAX;
                size
            }
            _ => return Err(bad(pos, "reserved block type")),
        };
        if size > ZSTD_BLOCK_MAX {
            return Err(bad(pos, "block larger than 128 KiB"));
        }
        pos += 3;
        need(pos + stored as usize)?;
        pos += stored as usize;
        if last {
            break;
        }
    }
    if checksum {
        need(pos + 4)?;
        pos += 4;
    }
    Ok(FrameInfo {
        len: pos,
        content_size,
        max_content,
    })
}

/// Reads the decompressed payload into entries.
fn parse_payload(
    payload: &[u8],
    header: &Header,
    limits: &DecodeLimits,
) -> Result<Vec<TransportEntry>, CodecError> {
    let mut r = Reader {
        buf: payload,
        pos: 0,
    };
    // At most `max_entries` (checked in the header) and at most a seventh of the
    // payload, which is there: each entry takes at least 7 bytes of it.
    let mut out: Vec<TransportEntry> = Vec::new();
    out.try_reserve_exact(header.entries as usize)
        .map_err(|e| CodecError::Decompress(format!("cannot allocate the entries: {e}")))?;
    let mut block = 0u64;
    let mut total = 0u64;
    for column in 0..header.columns {
        let delta = r.varint("a column's block delta")?;
        let b = block + u64::from(delta);
        if b >= u64::from(limits.blocks) {
            return Err(CodecError::BlockOutOfRange {
                block: b,
                limit: limits.blocks,
            });
        }
        let b32 = b as u32;
        if column > 0 && delta == 0 {
            return Err(CodecError::DuplicateBlock { block: b32 });
        }
        block = b;
        let count = r.varint("a column's entry count")?;
        if count == 0 {
            return Err(CodecError::EmptyColumn { block: b32 });
        }
        total += u64::from(count);
        if total > u64::from(header.entries) {
            return Err(CodecError::ColumnsOverfill {
                block: b32,
                declared: header.entries,
            });
        }
        let mut pixel = 0u64;
        for k in 0..count {
            let d = r.varint("a pixel delta")?;
            let p = pixel + u64::from(d);
            if p >= u64::from(limits.pixels) {
                return Err(CodecError::PixelOutOfRange {
                    block: b32,
                    pixel: p,
                    limit: limits.pixels,
                });
            }
            if k > 0 && d == 0 {
                return Err(CodecError::DuplicatePixel {
                    block: b32,
                    pixel: p as u32,
                });
            }
            pixel = p;
            out.push(TransportEntry {
                block: b32,
                pixel: p as u32,
                rgb: [0.0; 3],
            });
        }
    }
    if total != u64::from(header.entries) {
        return Err(CodecError::ColumnsUnderfill {
            found: total,
            declared: header.entries,
        });
    }

    let n3 = 3 * out.len();
    let vb = header.values.value_bytes();
    let rest = &payload[r.pos..];
    if rest.len() < n3 * vb {
        return Err(CodecError::TruncatedPayload {
            what: "the values",
            expected: r.pos + n3 * vb,
            present: payload.len(),
        });
    }
    if rest.len() > n3 * vb {
        return Err(CodecError::TrailingPayload {
            extra: rest.len() - n3 * vb,
        });
    }
    let inverse = 2f64.powi(-i32::from(header.scale));
    for i in 0..n3 {
        let value = match header.values {
            ValueFormat::F16 => {
                let h = f16::from_bits(u16::from_le_bytes([rest[i], rest[n3 + i]]));
                if h.is_finite() {
                    (h.to_f64() * inverse) as f32
                } else {
                    f32::NAN
                }
            }
            ValueFormat::F32 => f32::from_bits(u32::from_le_bytes([
                rest[i],
                rest[n3 + i],
                rest[2 * n3 + i],
                rest[3 * n3 + i],
            ])),
        };
        let entry = &mut out[i / 3];
        if !value.is_finite() {
            return Err(CodecError::NonFinite {
                block: entry.block,
                pixel: entry.pixel,
                channel: i % 3,
                scale: header.scale,
            });
        }
        entry.rgb[i % 3] = value;
    }
    Ok(out)
}

/// A cursor over the decompressed payload.
struct Reader<'a> {
    buf: &'a [u8],
    pos: usize,
}

impl Reader<'_> {
    /// An unsigned LEB128 varint of at most 5 bytes and a value below 2^32.
    fn varint(&mut self, what: &'static str) -> Result<u32, CodecError> {
        let start = self.pos;
        let mut value = 0u64;
        for i in 0..MAX_VARINT_LEN as usize {
            let Some(&byte) = self.buf.get(self.pos) else {
                return Err(CodecError::TruncatedPayload {
                    what,
                    expected: self.pos + 1,
                    present: self.buf.len(),
                });
            };
            self.pos += 1;
            value |= u64::from(byte & 0x7f) << (7 * i);
            if byte & 0x80 == 0 {
                return u32::try_from(value)
                    .map_err(|_| CodecError::VarintOverflow { offset: start });
            }
        }
        Err(CodecError::VarintOverflow { offset: start })
    }
}

/// The most bytes a u32 takes as a varint.
const MAX_VARINT: usize = 5;

/// Writes `v` as a varint at `buf[at..]`; returns where it ends.
#[inline(always)]
fn put_varint_at(buf: &mut [u8], mut at: usize, mut v: u32) -> usize {
    while v >= 0x80 {
        buf[at] = (v as u8) | 0x80;
        v >>= 7;
        at += 1;
    }
    buf[at] = v as u8;
    at + 1
}

fn count_u32(n: usize) -> u32 {
    u32::try_from(n).expect("column::encode: a count or the payload exceeds u32")
}

/// The largest `e` (within `i8`) with `max_abs * 2^e <= 32768`; 0 when there is
/// no non-zero finite value.
fn scale_exponent(max_abs: f64) -> i8 {
    if !max_abs.is_finite() || max_abs <= 0.0 {
        return 0;
    }
    let mut e = ((F16_TARGET / max_abs).log2().floor() as i32).clamp(-128, 127);
    // log2 may be off by one ulp at exact powers of two: settle it exactly.
    while e > -128 && max_abs * 2f64.powi(e) > F16_TARGET {
        e -= 1;
    }
    while e < 127 && max_abs * 2f64.powi(e + 1) <= F16_TARGET {
        e += 1;
    }
    e as i8
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::acquisition::Rgb;

    /// The value of `rgb` as [`encode`] with f16 and scale `e` would store it.
    fn f16_round_trip(rgb: Rgb, e: i8) -> Rgb {
        let f = 2f64.powi(i32::from(e));
        rgb.map(|v| (f16::from_f64(f64::from(v) * f).to_f64() / f) as f32)
    }

    const F16: EncodeOptions = EncodeOptions {
        values: ValueFormat::F16,
        zstd_level: 1,
        quantum: 0.0,
        mantissa_bits: 10,
    };
    const F32: EncodeOptions = EncodeOptions {
        values: ValueFormat::F32,
        zstd_level: 1,
        quantum: 0.0,
        mantissa_bits: 10,
    };

    fn limits(blocks: u32, pixels: u32) -> DecodeLimits {
        DecodeLimits {
            blocks,
            pixels,
            max_entries: 1 << 20,
        }
    }

    fn entry(block: u32, pixel: u32, rgb: Rgb) -> TransportEntry {
        TransportEntry { block, pixel, rgb }
    }

    /// A seeded xorshift, so the tests need no RNG crate.
    struct Rng(u64);
    impl Rng {
        fn next(&mut self) -> u64 {
            self.0 ^= self.0 << 13;
            self.0 ^= self.0 >> 7;
            self.0 ^= self.0 << 17;
            self.0
        }
        fn unit(&mut self) -> f32 {
            (self.next() >> 40) as f32 / (1u64 << 24) as f32
        }
    }

    fn sorted(mut v: Vec<TransportEntry>) -> Vec<TransportEntry> {
        v.sort_by_key(|e| (e.block, e.pixel));
        v
    }

    /// A coarse level as a 640 x 480 camera sees it (like levels 1 and 2 of the
    /// simulated demo rig, hundreds of entries per column): each lit block
    /// lands on a patch of camera rows, so its pixels come in runs of
    /// consecutive ids, with smooth shading, a per-block albedo and 1 % noise.
    fn realistic(target: usize) -> Vec<TransportEntry> {
        realistic_noise(target, 0.01)
    }

    fn realistic_noise(target: usize, noise: f32) -> Vec<TransportEntry> {
        let mut rng = Rng(0x5eed_1234_abcd_ef01);
        let mut out = Vec::new();
        let (width, height) = (640u32, 480u32);
        let mut block = 0u32;
        while out.len() < target {
            block += 1 + (rng.next() % 3) as u32;
            let w = 16 + (rng.next() % 16) as u32;
            let h = 10 + (rng.next() % 10) as u32;
            let x0 = (rng.next() % u64::from(width - w)) as u32;
            let y0 = (rng.next() % u64::from(height - h)) as u32;
            let albedo = [0.2 + rng.unit(), 0.2 + rng.unit(), 0.2 + rng.unit()];
            let peak = 0.002 + 0.05 * rng.unit();
            let tilt = rng.unit() - 0.5;
            for y in y0..y0 + h {
                for x in x0..x0 + w {
                    let u = (x - x0) as f32 / w as f32 - 0.5;
                    let v = (y - y0) as f32 / h as f32 - 0.5;
                    let shade = peak
                        * (1.0 + tilt * u)
                        * (std::f32::consts::PI * u).cos().max(0.05)
                        * (std::f32::consts::PI * v).cos().max(0.05);
                    let rgb = albedo.map(|a| a * shade * (1.0 + noise * (rng.unit() - 0.5) * 2.0));
                    out.push(entry(block, y * width + x, rgb));
                }
            }
        }
        out
    }

    #[test]
    fn f32_round_trip_is_exact() {
        let mut rng = Rng(7);
        let entries: Vec<_> = (0..2000)
            .map(|i| {
                let rgb = [
                    rng.unit() * 1e3,
                    -rng.unit() * 1e-7,
                    f32::MIN_POSITIVE / 3.0,
                ];
                entry(i / 40 * 3, (i % 40) * 7 + (i / 40), rgb)
            })
            .collect();
        let blob = encode(&entries, &F32);
        let back = decode(&blob, &limits(1000, 1000)).unwrap();
        assert_eq!(back.len(), entries.len());
        for (a, b) in back.iter().zip(sorted(entries.clone()).iter()) {
            assert_eq!((a.block, a.pixel), (b.block, b.pixel));
            for c in 0..3 {
                assert_eq!(a.rgb[c].to_bits(), b.rgb[c].to_bits());
            }
        }
    }

    #[test]
    fn f16_round_trip_high_dynamic_range() {
        // 1e-6 .. 1e3 in one blob, log-spaced, with zeros among them.
        let n = 3000;
        let entries: Vec<_> = (0..n)
            .map(|i| {
                let v = |k: usize| {
                    let t = ((i * 3 + k) % n) as f64 / (n - 1) as f64;
                    10f64.powf(-6.0 + 9.0 * t) as f32
                };
                let rgb = if i % 17 == 0 {
                    [0.0, v(1), 0.0]
                } else {
                    [v(0), v(1), v(2)]
                };
                entry(i as u32 / 100, i as u32 % 100, rgb)
            })
            .collect();
        let max = entries.iter().flat_map(|e| e.rgb).fold(0.0f32, f32::max);
        let min = entries
            .iter()
            .flat_map(|e| e.rgb)
            .filter(|&v| v > 0.0)
            .fold(f32::MAX, f32::min);
        assert!(max >= 999.0 && min <= 1.01e-6, "range {min} .. {max}");
        let blob = encode(&entries, &F16);
        let back = decode(&blob, &limits(30, 100)).unwrap();
        assert_eq!(back.len(), n);
        let mut worst = 0.0f64;
        for (a, b) in back.iter().zip(entries.iter()) {
            assert_eq!((a.block, a.pixel), (b.block, b.pixel));
            for c in 0..3 {
                if b.rgb[c] == 0.0 {
                    assert_eq!(a.rgb[c], 0.0);
                    continue;
                }
                let rel = ((f64::from(a.rgb[c]) - f64::from(b.rgb[c])) / f64::from(b.rgb[c])).abs();
                worst = worst.max(rel);
                assert!(rel <= 1e-3, "{} -> {} (relative {rel})", b.rgb[c], a.rgb[c]);
            }
        }
        println!("f16 worst relative error over 1e-6..1e3: {worst:.2e}");
        // Negative values keep their sign.
        let neg = [entry(0, 0, [-2.5, 1.0, -1e-3])];
        let back = decode(&encode(&neg, &F16), &limits(1, 1)).unwrap();
        assert_eq!(back[0].rgb, f16_round_trip(neg[0].rgb, scale_exponent(2.5)));
        assert!(back[0].rgb[0] < 0.0 && back[0].rgb[2] < 0.0);
    }

    #[test]
    fn scale_exponent_maps_the_largest_to_at_most_32768() {
        for &m in &[
            1e-30f64, 1e-6, 0.3, 1.0, 2.0, 1000.0, 32768.0, 32769.0, 1e30,
        ] {
            let e = scale_exponent(m);
            let scaled = m * 2f64.powi(i32::from(e));
            assert!(
                scaled <= 32768.0 && scaled > 16384.0,
                "{m}: e = {e}, {scaled}"
            );
        }
        assert_eq!(scale_exponent(1.0), 15);
        assert_eq!(scale_exponent(1000.0), 5);
        assert_eq!(scale_exponent(0.0), 0);
        // Beyond i8 the exponent saturates.
        assert_eq!(scale_exponent(1e-44), 127);
    }

    #[test]
    fn empty_round_trip() {
        for opts in [F16, F32] {
            let blob = encode(&[], &opts);
            assert_eq!(&blob[..4], b"DPTC");
            assert_eq!(&blob[7..19], &[0u8; 12]);
            assert_eq!(decode(&blob, &limits(0, 0)).unwrap(), vec![]);
        }
    }

    #[test]
    fn unsorted_input_comes_back_sorted() {
        let mut rng = Rng(99);
        let mut entries: Vec<_> = (0..500u32)
            .map(|i| entry(i % 23 * 5, i / 23 * 3 + i % 2, [i as f32, 1.0, 2.0]))
            .collect();
        for i in (1..entries.len()).rev() {
            entries.swap(i, rng.next() as usize % (i + 1));
        }
        let back = decode(&encode(&entries, &F32), &limits(200, 200)).unwrap();
        assert!(back
            .windows(2)
            .all(|w| (w[0].block, w[0].pixel) < (w[1].block, w[1].pixel)));
        assert_eq!(back, sorted(entries));
    }

    #[cfg(not(debug_assertions))]
    #[test]
    fn release_encode_keeps_the_first_of_duplicates() {
        let entries = [
            entry(1, 5, [1.0, 1.0, 1.0]),
            entry(0, 2, [3.0, 3.0, 3.0]),
            entry(1, 5, [2.0, 2.0, 2.0]),
        ];
        let back = decode(&encode(&entries, &F32), &limits(2, 6)).unwrap();
        assert_eq!(back, vec![entries[1], entries[0]]);
    }

    /// Over [`PARALLEL_ENTRIES`] the sections are built on two threads: the
    /// blob is the same for the entries in any order, and decodes to every
    /// value as f16 at the blob's scale stores it, negative ones too.
    #[test]
    fn a_blob_built_on_two_threads_round_trips() {
        let mut entries = realistic(3 * PARALLEL_ENTRIES);
        assert!(entries.len() > PARALLEL_ENTRIES);
        for e in entries.iter_mut().step_by(7) {
            e.rgb[1] = -e.rgb[1];
        }
        let blob = encode(&entries, &F16);
        let mut shuffled = entries.clone();
        let mut rng = Rng(17);
        for i in (1..shuffled.len()).rev() {
            shuffled.swap(i, (rng.next() % (i as u64 + 1)) as usize);
        }
        assert_eq!(encode(&shuffled, &F16), blob);
        let back = decode(&blob, &limits(u32::MAX, u32::MAX)).unwrap();
        let e = scale_exponent(
            entries
                .iter()
                .flat_map(|e| e.rgb)
                .fold(0.0f64, |m, v| m.max(f64::from(v).abs())),
        );
        assert_eq!(back.len(), entries.len());
        for (a, b) in back.iter().zip(&entries) {
            assert_eq!((a.block, a.pixel), (b.block, b.pixel));
            assert_eq!(a.rgb, f16_round_trip(b.rgb, e));
        }
    }

    #[test]
    fn realistic_blob_is_small() {
        let entries = realistic(20_000);
        assert!(entries.len() >= 20_000);
        let mut report = Vec::new();
        for (name, values, level) in [
            ("f16 level 1", ValueFormat::F16, 1),
            ("f16 level 3", ValueFormat::F16, 3),
            ("f32 level 1", ValueFormat::F32, 1),
        ] {
            let opts = EncodeOptions {
                values,
                zstd_level: level,
                quantum: 0.0,
                mantissa_bits: 10,
            };
            let blob = encode(&entries, &opts);
            let per = blob.len() as f64 / entries.len() as f64;
            report.push((name, per));
            println!(
                "{name}: {} entries, {} bytes, {per:.3} bytes/entry",
                entries.len(),
                blob.len()
            );
            let back = decode(&blob, &limits(64 * 48, 640 * 480)).unwrap();
            assert_eq!(back.len(), entries.len());
        }
        assert!(
            report[0].1 < 4.5,
            "f16 level 1: {:.3} bytes/entry",
            report[0].1
        );
    }

    fn small_blob(opts: &EncodeOptions) -> (Vec<TransportEntry>, Vec<u8>) {
        let entries = sorted(realistic(300));
        (entries.clone(), encode(&entries, opts))
    }

    #[test]
    fn every_truncation_is_an_error() {
        let blobs = [
            small_blob(&F16),
            small_blob(&F32),
            (vec![], encode(&[], &F16)),
            (vec![], encode(&[], &F32)),
        ];
        for (entries, blob) in blobs {
            let lim = limits(64 * 48, 640 * 480);
            assert_eq!(decode(&blob, &lim).unwrap().len(), entries.len());
            for len in 0..blob.len() {
                let err = decode(&blob[..len], &lim).unwrap_err();
                if len < HEADER_LEN {
                    assert_eq!(
                        err,
                        CodecError::TruncatedHeader {
                            expected: HEADER_LEN,
                            present: len
                        }
                    );
                } else {
                    // Inside a frame, or (cut where a frame ends) short of
                    // the declared payload.
                    assert!(
                        matches!(err, CodecError::TruncatedFrame { present, .. } if present == len)
                            || matches!(err, CodecError::PayloadLengthMismatch { declared, frame }
                                if frame < u64::from(declared)),
                        "prefix {len}: {err}"
                    );
                }
            }
            // And one byte too many.
            let mut long = blob.clone();
            long.push(0);
            assert_eq!(
                decode(&long, &lim).unwrap_err(),
                CodecError::TrailingBytes {
                    extra: 1,
                    frame_end: blob.len()
                }
            );
        }
    }

    fn with(blob: &[u8], at: usize, bytes: &[u8]) -> Vec<u8> {
        let mut b = blob.to_vec();
        b[at..at + bytes.len()].copy_from_slice(bytes);
        b
    }

    fn u32_at(blob: &[u8], at: usize) -> u32 {
        u32::from_le_bytes(blob[at..at + 4].try_into().unwrap())
    }

    #[test]
    fn header_fields_give_specific_errors() {
        let (_, blob) = small_blob(&F16);
        let (_, blob32) = small_blob(&F32);
        let lim = limits(64 * 48, 640 * 480);
        let entries = u32_at(&blob, 7);
        let columns = u32_at(&blob, 11);
        let len = u32_at(&blob, 15);
        let err = |b: Vec<u8>| decode(&b, &lim).unwrap_err();

        assert_eq!(
            err(with(&blob, 0, b"DPTX")),
            CodecError::BadMagic { found: *b"DPTX" }
        );
        assert_eq!(
            err(with(&blob, 4, &[1])),
            CodecError::UnsupportedVersion {
                found: 1,
                supported: 2
            }
        );
        assert_eq!(
            err(with(&blob, 5, &[7])),
            CodecError::UnknownValueFormat { found: 7 }
        );
        assert_eq!(
            err(with(&blob32, 6, &[3])),
            CodecError::ScaleInF32Blob { found: 3 }
        );
        // A different scale is not detectable, but changes every value by 2^k.
        let scale = blob[6] as i8;
        let shifted = decode(&with(&blob, 6, &[(scale - 1) as u8]), &lim).unwrap();
        let good = decode(&blob, &lim).unwrap();
        assert_eq!(shifted[0].rgb[0], good[0].rgb[0] * 2.0);
        // Entry count.
        let small = DecodeLimits {
            max_entries: entries as usize - 1,
            ..lim
        };
        assert_eq!(
            decode(&blob, &small).unwrap_err(),
            CodecError::CountOverLimit {
                count: entries,
                limit: entries as usize - 1
            }
        );
        assert!(matches!(
            err(with(&blob, 7, &(entries + 1).to_le_bytes())),
            CodecError::ColumnsUnderfill { found, declared } if found == u64::from(entries) && declared == entries + 1
        ));
        assert!(matches!(
            err(with(&blob, 7, &(entries - 1).to_le_bytes())),
            CodecError::ColumnsOverfill { declared, .. } if declared == entries - 1
        ));
        assert_eq!(
            err(with(&blob, 11, &(entries + 1).to_le_bytes())),
            CodecError::TooManyColumns {
                columns: entries + 1,
                entries
            }
        );
        // One column fewer: the columns no longer hold every entry.
        assert!(matches!(
            err(with(&blob, 11, &(columns - 1).to_le_bytes())),
            CodecError::ColumnsUnderfill { found, declared } if found < u64::from(entries) && declared == entries
        ));
        // Declared length.
        assert_eq!(
            err(with(&blob, 15, &(len + 1).to_le_bytes())),
            CodecError::PayloadLengthMismatch {
                declared: len + 1,
                frame: u64::from(len)
            }
        );
        assert!(matches!(
            err(with(&blob, 15, &1u32.to_le_bytes())),
            CodecError::DecompressedSizeTooSmall { declared: 1, .. }
        ));
        // Messages say what is wrong.
        let msg = err(with(&blob, 15, &(len + 1).to_le_bytes())).to_string();
        assert!(
            msg.contains(&format!("{}", len + 1)) && msg.contains(&format!("{len}")),
            "{msg}"
        );
        assert_eq!(
            err(blob[..10].to_vec()).to_string(),
            "truncated header: a column blob starts with a 19-byte header, 10 bytes present"
        );
    }

    #[test]
    fn huge_declared_length_is_rejected_before_allocating() {
        let (_, blob) = small_blob(&F16);
        let lim = limits(64 * 48, 640 * 480);
        // Within the limits, the declared length must fit the counts.
        let e = decode(&with(&blob, 15, &u32::MAX.to_le_bytes()), &lim).unwrap_err();
        assert!(
            matches!(
                e,
                CodecError::DecompressedSizeOverLimit {
                    declared: u32::MAX,
                    ..
                }
            ),
            "{e}"
        );
        // Even with no limit at all, a tiny frame cannot claim gigabytes: the
        // header counts and length agree with each other, the frame's recorded
        // size (or its block headers) give it away.
        let unlimited = DecodeLimits {
            blocks: u32::MAX,
            pixels: u32::MAX,
            max_entries: usize::MAX,
        };
        let mut hostile = with(&blob, 7, &400_000_000u32.to_le_bytes());
        hostile = with(&hostile, 11, &1u32.to_le_bytes());
        hostile = with(&hostile, 15, &4_000_000_000u32.to_le_bytes());
        assert!(matches!(
            decode(&hostile, &unlimited).unwrap_err(),
            CodecError::PayloadLengthMismatch {
                declared: 4_000_000_000,
                ..
            }
        ));
        // The same with a frame that does not record its size.
        let payload = zstd::bulk::decompress(&blob[HEADER_LEN..], 1 << 20).unwrap();
        let mut c = zstd::bulk::Compressor::new(1).unwrap();
        c.set_parameter(zstd::zstd_safe::CParameter::ContentSizeFlag(false))
            .unwrap();
        let frame = c.compress(&payload).unwrap();
        let mut sizeless = blob[..HEADER_LEN].to_vec();
        sizeless.extend_from_slice(&frame);
        // Such a frame is valid ...
        assert_eq!(
            decode(&sizeless, &lim).unwrap(),
            decode(&blob, &lim).unwrap()
        );
        sizeless = with(&sizeless, 7, &400_000_000u32.to_le_bytes());
        sizeless = with(&sizeless, 11, &1u32.to_le_bytes());
        sizeless = with(&sizeless, 15, &4_000_000_000u32.to_le_bytes());
        // ... but its blocks cannot regenerate 4 GB.
        assert!(matches!(
            decode(&sizeless, &unlimited).unwrap_err(),
            CodecError::FrameTooSmall {
                declared: 4_000_000_000,
                ..
            }
        ));
    }

    /// Other encoders may write frames without a content size, or with a
    /// checksum: both decode, and a checksummed frame's truncations are errors.
    #[test]
    fn frames_from_other_encoders_decode() {
        let (_, blob) = small_blob(&F16);
        let lim = limits(64 * 48, 640 * 480);
        let want = decode(&blob, &lim).unwrap();
        let payload = zstd::bulk::decompress(&blob[HEADER_LEN..], 1 << 20).unwrap();
        for (size, checksum) in [(false, false), (true, true), (false, true)] {
            let mut c = zstd::bulk::Compressor::new(5).unwrap();
            c.set_parameter(zstd::zstd_safe::CParameter::ContentSizeFlag(size))
                .unwrap();
            c.set_parameter(zstd::zstd_safe::CParameter::ChecksumFlag(checksum))
                .unwrap();
            let mut b = blob[..HEADER_LEN].to_vec();
            b.extend_from_slice(&c.compress(&payload).unwrap());
            assert_ne!(b, blob);
            assert!(decode(&b, &lim).unwrap() == want);
            for len in HEADER_LEN..b.len() {
                assert!(matches!(
                    decode(&b[..len], &lim),
                    Err(CodecError::TruncatedFrame { .. })
                ));
            }
        }
    }

    #[test]
    fn ids_over_the_limits_are_rejected() {
        let entries = [
            entry(3, 10, [1.0, 2.0, 3.0]),
            entry(3, 11, [1.0, 2.0, 3.0]),
            entry(9, 4, [1.0, 2.0, 3.0]),
        ];
        let blob = encode(&entries, &F16);
        assert_eq!(decode(&blob, &limits(10, 12)).unwrap().len(), 3);
        assert_eq!(
            decode(&blob, &limits(9, 12)).unwrap_err(),
            CodecError::BlockOutOfRange { block: 9, limit: 9 }
        );
        assert_eq!(
            decode(&blob, &limits(10, 11)).unwrap_err(),
            CodecError::PixelOutOfRange {
                block: 3,
                pixel: 11,
                limit: 11
            }
        );
        let msg = decode(&blob, &limits(9, 12)).unwrap_err().to_string();
        assert_eq!(msg, "block id 9 out of range: block ids must be < 9");
    }

    /// Builds a blob around a hand-written payload.
    fn raw_blob(
        values: ValueFormat,
        scale: i8,
        entries: u32,
        columns: u32,
        payload: &[u8],
    ) -> Vec<u8> {
        let mut b = MAGIC.to_vec();
        b.extend_from_slice(&[VERSION, values.code(), scale as u8]);
        b.extend_from_slice(&entries.to_le_bytes());
        b.extend_from_slice(&columns.to_le_bytes());
        b.extend_from_slice(&(payload.len() as u32).to_le_bytes());
        b.extend_from_slice(&zstd::bulk::compress(payload, 1).unwrap());
        b
    }

    #[test]
    fn hostile_payloads_are_rejected() {
        let lim = limits(100, 100);
        let f32_one = |n: usize| -> Vec<u8> {
            // n f32 values of 1.0, byte-shuffled.
            let mut v = Vec::new();
            for plane in 0..4 {
                v.extend(std::iter::repeat_n(
                    (1.0f32.to_bits() >> (8 * plane)) as u8,
                    n,
                ));
            }
            v
        };
        let mut p = vec![5, 2, 3, 0];
        p.extend(f32_one(6));
        assert_eq!(
            decode(&raw_blob(ValueFormat::F32, 0, 2, 1, &p), &lim).unwrap_err(),
            CodecError::DuplicatePixel { block: 5, pixel: 3 }
        );
        let mut p = vec![5, 1, 3, 0, 1, 4];
        p.extend(f32_one(6));
        assert_eq!(
            decode(&raw_blob(ValueFormat::F32, 0, 2, 2, &p), &lim).unwrap_err(),
            CodecError::DuplicateBlock { block: 5 }
        );
        let mut p = vec![5, 0, 1, 2, 4, 5];
        p.extend(f32_one(6));
        assert_eq!(
            decode(&raw_blob(ValueFormat::F32, 0, 2, 2, &p), &lim).unwrap_err(),
            CodecError::EmptyColumn { block: 5 }
        );
        // A 6-byte varint, and a 5-byte one of 2^32.
        let mut p = vec![0x80, 0x80, 0x80, 0x80, 0x80, 0x00, 1];
        p.extend(f32_one(3));
        assert_eq!(
            decode(&raw_blob(ValueFormat::F32, 0, 1, 1, &p), &lim).unwrap_err(),
            CodecError::VarintOverflow { offset: 0 }
        );
        let mut p = vec![0, 1, 0x80, 0x80, 0x80, 0x80, 0x10];
        p.extend(f32_one(3));
        assert_eq!(
            decode(&raw_blob(ValueFormat::F32, 0, 1, 1, &p), &lim).unwrap_err(),
            CodecError::VarintOverflow { offset: 2 }
        );
        // Deltas that overflow u32 when added up are out of range, not wrapped.
        let unlimited = DecodeLimits {
            blocks: u32::MAX,
            pixels: u32::MAX,
            max_entries: 10,
        };
        let mut p = vec![
            0, 2, 0xfe, 0xff, 0xff, 0xff, 0x0f, 0xff, 0xff, 0xff, 0xff, 0x0f,
        ];
        p.extend(f32_one(6));
        assert_eq!(
            decode(&raw_blob(ValueFormat::F32, 0, 2, 1, &p), &unlimited).unwrap_err(),
            CodecError::PixelOutOfRange {
                block: 0,
                pixel: u64::from(u32::MAX - 1) + u64::from(u32::MAX),
                limit: u32::MAX
            }
        );
        // Non-finite values, f32 and f16.
        let mut p = vec![7, 1, 9];
        for plane in 0..4 {
            for v in [1.0f32, f32::INFINITY, 1.0] {
                p.push((v.to_bits() >> (8 * plane)) as u8);
            }
        }
        assert_eq!(
            decode(&raw_blob(ValueFormat::F32, 0, 1, 1, &p), &lim).unwrap_err(),
            CodecError::NonFinite {
                block: 7,
                pixel: 9,
                channel: 1,
                scale: 0
            }
        );
        let nan = f16::NAN.to_bits();
        let p = vec![7, 1, 9, 0, 0, nan as u8, 0, 0, (nan >> 8) as u8];
        assert_eq!(
            decode(&raw_blob(ValueFormat::F16, 0, 1, 1, &p), &lim).unwrap_err(),
            CodecError::NonFinite {
                block: 7,
                pixel: 9,
                channel: 2,
                scale: 0
            }
        );
        // f16 65504 unscaled by 2^128 overflows f32.
        let max = f16::MAX.to_bits();
        let p = vec![7, 1, 9, max as u8, 0, 0, (max >> 8) as u8, 0, 0];
        assert!(matches!(
            decode(&raw_blob(ValueFormat::F16, -128, 1, 1, &p), &lim).unwrap_err(),
            CodecError::NonFinite {
                channel: 0,
                scale: -128,
                ..
            }
        ));
        // Values missing, and values over.
        let mut p = vec![7, 1, 9, 0, 0];
        p.extend(f32_one(3));
        assert!(matches!(
            decode(&raw_blob(ValueFormat::F32, 0, 1, 1, &p), &lim).unwrap_err(),
            CodecError::TrailingPayload { extra: 2 }
        ));
        let p = [7, 1, 9, 0, 0, 0, 0, 0];
        assert_eq!(
            decode(&raw_blob(ValueFormat::F16, 0, 1, 1, &p), &lim).unwrap_err(),
            CodecError::DecompressedSizeTooSmall {
                declared: 8,
                minimum: 9,
                entries: 1,
                columns: 1
            }
        );
        // Garbage where the frame should be (after an empty payload's header
        // it would be trailing bytes).
        let mut b = raw_blob(ValueFormat::F16, 0, 1, 1, &[7, 1, 9, 0, 0, 0, 0, 0, 0]);
        b[HEADER_LEN] ^= 0xff;
        assert!(matches!(
            decode(&b, &lim).unwrap_err(),
            CodecError::BadFrame {
                offset: HEADER_LEN,
                ..
            }
        ));
    }

    #[test]
    fn random_corruption_never_panics() {
        let mut rng = Rng(0xdead_beef);
        let lim = limits(64 * 48, 640 * 480);
        for opts in [F16, F32] {
            let (entries, blob) = small_blob(&opts);
            let mut errors = 0;
            for round in 0..20_000 {
                let mut b = blob.clone();
                let flips = 1 + rng.next() as usize % 4;
                for _ in 0..flips {
                    let at = if round % 2 == 0 {
                        rng.next() as usize % HEADER_LEN
                    } else {
                        rng.next() as usize % b.len()
                    };
                    b[at] ^= 1 << (rng.next() % 8);
                }
                match decode(&b, &lim) {
                    Ok(back) => {
                        // What decodes is valid: sorted, in range, finite.
                        assert!(back.len() <= lim.max_entries);
                        assert!(back
                            .windows(2)
                            .all(|w| (w[0].block, w[0].pixel) < (w[1].block, w[1].pixel)));
                        assert!(back.iter().all(|e| e.block < lim.blocks
                            && e.pixel < lim.pixels
                            && e.rgb.iter().all(|v| v.is_finite())));
                    }
                    Err(_) => errors += 1,
                }
            }
            println!("{errors} of 20000 random corruptions rejected");
            assert!(errors > 5_000, "{errors} of 20000 corruptions rejected");
            assert_eq!(decode(&blob, &lim).unwrap().len(), entries.len());
            // Random bytes after a valid header.
            for _ in 0..2000 {
                let mut b = blob[..HEADER_LEN].to_vec();
                let n = rng.next() as usize % 64;
                b.extend((0..n).map(|_| rng.next() as u8));
                assert!(decode(&b, &lim).is_err());
            }
        }
    }

    /// The payload may be split into frames anywhere: one frame, the
    /// encoder's three, or many cut at odd places all decode to the same
    /// entries; a frame too many or too few is a length mismatch.
    /// Found by `.ci/fuzz column`: frames whose headers declare content
    /// sizes that add up past 2^64 (the sum overflowed: a panic where
    /// overflow is checked, as in the fuzz build, which replays this input
    /// from its corpus; a wrapped sum in release builds). The sums saturate;
    /// this blob then ends in bytes that are not a frame.
    #[test]
    fn frame_sizes_adding_past_u64_are_an_error() {
        let input = include_bytes!("../tests/fuzz-regressions/column-frame-sizes-overflow.bin");
        // The fuzz input starts with 5 bytes of limits (`fuzz/src/lib.rs`).
        let blob = &input[5..];
        let limits = DecodeLimits {
            blocks: u32::MAX,
            pixels: u32::MAX,
            max_entries: usize::MAX,
        };
        match decode(blob, &limits) {
            Err(CodecError::TrailingBytes {
                extra: 82,
                frame_end: 132,
            }) => {}
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn any_split_of_the_payload_into_frames_decodes_the_same() {
        let (entries, blob) = small_blob(&F16);
        let lim = limits(64 * 48, 640 * 480);
        let want = decode(&blob, &lim).unwrap();
        assert_eq!(want.len(), entries.len());
        let payload = zstd::bulk::decompress(&blob[HEADER_LEN..], 1 << 20).unwrap();
        let framed = |cuts: &[usize]| {
            let mut b = blob[..HEADER_LEN].to_vec();
            let mut at = 0;
            for &c in cuts.iter().chain([&payload.len()]) {
                b.extend_from_slice(&zstd::bulk::compress(&payload[at..c], 1).unwrap());
                at = c;
            }
            b
        };
        let n = payload.len();
        for cuts in [
            vec![],
            vec![n / 2],
            vec![1, 2, 3, n / 3, n - 1],
            vec![0, 0, n],
        ] {
            assert_eq!(
                decode(&framed(&cuts), &lim).unwrap(),
                want,
                "cut at {cuts:?}"
            );
        }
        let mut extra = framed(&[]);
        extra.extend_from_slice(&zstd::bulk::compress(&payload[..1], 1).unwrap());
        assert_eq!(
            decode(&extra, &lim).unwrap_err(),
            CodecError::PayloadLengthMismatch {
                declared: n as u32,
                frame: n as u64 + 1
            }
        );
    }

    /// The worked example of `docs/column-encoding.md`.
    #[test]
    fn documented_example() {
        let entries = [
            entry(7, 4, [0.0, 0.0, 4.0]),
            entry(3, 11, [2.0, 1.0, 0.5]),
            entry(3, 10, [1.0, 0.5, 0.25]),
        ];
        let blob = encode(&entries, &F16);
        let hex = |b: &[u8]| {
            b.iter()
                .map(|x| format!("{x:02x}"))
                .collect::<Vec<_>>()
                .join(" ")
        };
        let payload = zstd::bulk::decompress(&blob[HEADER_LEN..], 1024).unwrap();
        println!("header  {}", hex(&blob[..HEADER_LEN]));
        println!("payload {}", hex(&payload));
        assert_eq!(
            hex(&blob[..HEADER_LEN]),
            "44 50 54 43 02 00 0d 03 00 00 00 02 00 00 00 19 00 00 00"
        );
        assert_eq!(
            hex(&payload),
            "03 02 0a 01 04 01 04 \
             00 00 00 00 00 00 00 00 00 \
             70 6c 68 74 70 6c 00 00 78"
        );
        assert_eq!(
            decode(&blob, &limits(8, 12)).unwrap(),
            sorted(entries.to_vec())
        );
    }

    /// Rounding to a quantum and to fewer mantissa bits: every value within
    /// `quantum / 2` plus its relative precision (`2^-(bits + 1)`, f16's own
    /// `2^-11` at 10 bits) of the exact one, the blob smaller, the same entries.
    #[test]
    fn values_rounded_to_a_quantum_stay_within_half_of_it_and_compress() {
        let mut rng = crate::sim::Rng::new(5);
        let entries: Vec<TransportEntry> = (0..20_000u32)
            .map(|i| {
                // Noise-like values over four decades, a few negative.
                let v = |r: &mut crate::sim::Rng| (10f32.powf(4.0 * r.uniform() - 3.0)) - 0.0005;
                TransportEntry {
                    block: i / 8,
                    pixel: (i * 7919) % 50_000,
                    rgb: [v(&mut rng), v(&mut rng), v(&mut rng)],
                }
            })
            .collect();
        let limits = DecodeLimits {
            blocks: u32::MAX,
            pixels: u32::MAX,
            max_entries: entries.len(),
        };
        let exact = encode(&entries, &F16);
        let mut sorted = entries.clone();
        sorted.sort_by_key(|e| (e.block, e.pixel));
        for (quantum, mantissa_bits) in [(1e-3f32, 10u8), (0.03, 10), (0.0, 7), (1e-3, 8)] {
            let opts = EncodeOptions {
                quantum,
                mantissa_bits,
                ..F16
            };
            // f16's own rounding, then the dropped bits'.
            let dropped = if mantissa_bits < 10 {
                2f32.powi(-(i32::from(mantissa_bits) + 1))
            } else {
                0.0
            };
            let rel = 2f32.powi(-11) + dropped;
            let blob = encode(&entries, &opts);
            assert!(
                blob.len() < exact.len(),
                "{} >= {}",
                blob.len(),
                exact.len()
            );
            let back = decode(&blob, &limits).unwrap();
            assert_eq!(back.len(), sorted.len());
            let mut worst = 0.0f32;
            for (a, b) in back.iter().zip(&sorted) {
                assert_eq!((a.block, a.pixel), (b.block, b.pixel));
                for c in 0..3 {
                    let allowed = quantum / 2.0 + b.rgb[c].abs() * rel;
                    worst = worst.max((a.rgb[c] - b.rgb[c]).abs() / allowed);
                }
            }
            assert!(worst <= 1.0 + 1e-5, "{opts:?}: error {worst} of the bound");
            // The rounding was applied: some error comes near the bound.
            assert!(worst > 0.4, "{opts:?} was not applied ({worst})");
        }
    }
}

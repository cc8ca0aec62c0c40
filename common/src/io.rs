//! File formats of the dual-photography rig: float RGB images (PNG for viewing,
//! OpenEXR and `.npy` for linear data) and dense transport matrices stored as
//! `.npy` arrays.
//!
//! Images are [`RgbImage`]s: row-major, row 0 at the top, linear radiometric
//! values. PNG output goes through an explicit tone-mapping pipeline
//! ([`PngOptions`]); EXR and `.npy` output stores the linear floats unchanged.
//!
//! A dense transport matrix is a float32 `.npy` array of shape `(rows, cols, 3)`
//! (row = camera pixel, col = projector pixel, last axis = RGB). It can be far
//! larger than memory, so [`stream_dense_transport`] reads it in chunks of whole
//! rows and hands each row's non-zero entries to a callback.
//!
//! This module must never panic on a bad input file (truncated, wrong magic,
//! wrong dtype or shape, garbage header, NaN values, ...) nor allocate memory
//! based on an unchecked header: every failure is an [`IoError`] whose message
//! names the file path and says what is wrong with it.

use std::fs::File;
use std::io::{BufReader, BufWriter, Read, Write};
use std::path::{Path, PathBuf};

/// Errors of this module. Every variant carries the path of the file concerned,
/// and the `Display` text always starts with that path.
#[derive(Debug, thiserror::Error)]
pub enum IoError {
    /// The operating system failed to open, read or write the file.
    #[error("{}: I/O error: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// The file's contents are malformed or unsupported.
    #[error("{}: {message}", path.display())]
    Format { path: PathBuf, message: String },
    /// The PNG codec reported an error.
    #[error("{}: PNG error: {message}", path.display())]
    Png { path: PathBuf, message: String },
    /// The OpenEXR codec reported an error.
    #[error("{}: OpenEXR error: {message}", path.display())]
    Exr { path: PathBuf, message: String },
    /// The caller passed inconsistent data or options for this file.
    #[error("{}: invalid argument: {message}", path.display())]
    InvalidArgument { path: PathBuf, message: String },
}

impl IoError {
    /// The path of the file the error is about.
    pub fn path(&self) -> &Path {
        match self {
            IoError::Io { path, .. }
            | IoError::Format { path, .. }
            | IoError::Png { path, .. }
            | IoError::Exr { path, .. }
            | IoError::InvalidArgument { path, .. } => path,
        }
    }

    fn io(path: &Path, source: std::io::Error) -> Self {
        IoError::Io {
            path: path.to_path_buf(),
            source,
        }
    }

    fn format(path: &Path, message: impl Into<String>) -> Self {
        IoError::Format {
            path: path.to_path_buf(),
            message: message.into(),
        }
    }

    fn invalid(path: &Path, message: impl Into<String>) -> Self {
        IoError::InvalidArgument {
            path: path.to_path_buf(),
            message: message.into(),
        }
    }
}

/// Attaches a path to `std::io::Error`s (the `#[from]` of this module: the path
/// must always be part of the message, so a plain `From` impl is not offered).
trait IoResultExt<T> {
    fn at(self, path: &Path) -> Result<T, IoError>;
}

impl<T> IoResultExt<T> for Result<T, std::io::Error> {
    fn at(self, path: &Path) -> Result<T, IoError> {
        self.map_err(|e| IoError::io(path, e))
    }
}

// ---------------------------------------------------------------------------
// Images
// ---------------------------------------------------------------------------

/// An RGB float image, row-major (row 0 at the top), linear radiometric values.
#[derive(Clone, Debug, PartialEq)]
pub struct RgbImage {
    pub width: u32,
    pub height: u32,
    pub data: Vec<[f32; 3]>,
}

impl RgbImage {
    /// An all-black image.
    pub fn new(width: u32, height: u32) -> Self {
        RgbImage {
            width,
            height,
            data: vec![[0.0; 3]; width as usize * height as usize],
        }
    }

    /// The pixel at column `x`, row `y`. Panics if out of bounds (a programming
    /// error, not a file error).
    pub fn get(&self, x: u32, y: u32) -> [f32; 3] {
        assert!(
            x < self.width && y < self.height,
            "pixel ({x}, {y}) outside {}x{} image",
            self.width,
            self.height
        );
        self.data[y as usize * self.width as usize + x as usize]
    }
}

/// Checks that `img.data` holds exactly `width * height` pixels.
fn check_image(path: &Path, img: &RgbImage) -> Result<usize, IoError> {
    let n = (img.width as usize)
        .checked_mul(img.height as usize)
        .ok_or_else(|| IoError::invalid(path, "image dimensions overflow"))?;
    if img.data.len() != n {
        return Err(IoError::invalid(
            path,
            format!(
                "image is {}x{} but holds {} pixels instead of {n}",
                img.width,
                img.height,
                img.data.len()
            ),
        ));
    }
    Ok(n)
}

/// Tone mapping for PNG output.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ToneMap {
    /// Clamp to [0, 1], no transfer curve.
    Linear,
    /// Clamp to [0, 1], then the sRGB transfer curve.
    Srgb,
    /// `x / (1 + x)`, then the sRGB transfer curve.
    Reinhard,
}

/// How [`write_png`] turns linear values into PNG samples.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PngOptions {
    /// Multiply values by 2^exposure_stops before tone mapping.
    pub exposure_stops: f32,
    /// If true, first scale so that the given percentile (0..1, e.g. 0.99) of the luminance maps to 1.0.
    pub auto_percentile: Option<f32>,
    pub tone_map: ToneMap,
    pub sixteen_bit: bool,
}

impl Default for PngOptions {
    fn default() -> Self {
        PngOptions {
            exposure_stops: 0.0,
            auto_percentile: Some(0.99),
            tone_map: ToneMap::Srgb,
            sixteen_bit: false,
        }
    }
}

fn luminance(p: [f32; 3]) -> f32 {
    0.2126 * p[0] + 0.7152 * p[1] + 0.0722 * p[2]
}

fn srgb_encode(x: f32) -> f32 {
    if x <= 0.003_130_8 {
        12.92 * x
    } else {
        1.055 * x.powf(1.0 / 2.4) - 0.055
    }
}

pub fn srgb_decode(c: f32) -> f32 {
    if c <= 0.040_45 {
        c / 12.92
    } else {
        ((c + 0.055) / 1.055).powf(2.4)
    }
}

/// The overall multiplier (auto exposure times manual exposure) for `img`.
fn png_scale(path: &Path, img: &RgbImage, opts: &PngOptions) -> Result<f32, IoError> {
    if !opts.exposure_stops.is_finite() {
        return Err(IoError::invalid(
            path,
            format!("exposure_stops must be finite, got {}", opts.exposure_stops),
        ));
    }
    let mut scale = 1.0f32;
    if let Some(p) = opts.auto_percentile {
        if !(0.0..=1.0).contains(&p) {
            return Err(IoError::invalid(
                path,
                format!("auto_percentile must be within [0, 1], got {p}"),
            ));
        }
        let mut lums: Vec<f32> = img
            .data
            .iter()
            .map(|&px| luminance(px))
            .filter(|l| l.is_finite())
            .collect();
        if !lums.is_empty() {
            let k = (p * (lums.len() - 1) as f32).round() as usize;
            let k = k.min(lums.len() - 1);
            let (_, &mut at, _) = lums.select_nth_unstable_by(k, f32::total_cmp);
            if at > 0.0 {
                scale = 1.0 / at;
            }
        }
    }
    Ok(scale * opts.exposure_stops.exp2())
}

/// Maps one scaled linear channel value to [0, 1].
fn tone_map_value(v: f32, tone_map: ToneMap) -> f32 {
    // Negative values and NaN become 0.
    let v = if v > 0.0 { v } else { 0.0 };
    match tone_map {
        ToneMap::Linear => v.min(1.0),
        ToneMap::Srgb => srgb_encode(v.min(1.0)),
        ToneMap::Reinhard => {
            let r = if v.is_infinite() { 1.0 } else { v / (1.0 + v) };
            srgb_encode(r)
        }
    }
    .clamp(0.0, 1.0)
}

/// Writes `img` as an RGB PNG (8 or 16 bit) after exposure and tone mapping.
pub fn write_png(path: &Path, img: &RgbImage, opts: &PngOptions) -> Result<(), IoError> {
    use image::ImageEncoder;

    let n = check_image(path, img)?;
    if n == 0 {
        return Err(IoError::invalid(
            path,
            format!(
                "cannot write an empty {}x{} image as PNG",
                img.width, img.height
            ),
        ));
    }
    let scale = png_scale(path, img, opts)?;
    let samples = img
        .data
        .iter()
        .flat_map(|px| px.iter().map(|&c| tone_map_value(c * scale, opts.tone_map)));

    let (bytes, color) = if opts.sixteen_bit {
        let bytes: Vec<u8> = samples
            .flat_map(|t| ((t * 65535.0).round() as u16).to_ne_bytes())
            .collect();
        (bytes, image::ExtendedColorType::Rgb16)
    } else {
        let bytes: Vec<u8> = samples.map(|t| (t * 255.0).round() as u8).collect();
        (bytes, image::ExtendedColorType::Rgb8)
    };

    let file = File::create(path).at(path)?;
    let mut writer = BufWriter::new(file);
    image::codecs::png::PngEncoder::new(&mut writer)
        .write_image(&bytes, img.width, img.height, color)
        .map_err(|e| IoError::Png {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
    writer.flush().at(path)?;
    Ok(())
}

/// Linear float RGB OpenEXR, ZIP compressed (not the default RLE).
pub fn write_exr(path: &Path, img: &RgbImage) -> Result<(), IoError> {
    use exr::prelude::*;

    check_image(path, img)?;
    if img.width == 0 || img.height == 0 {
        return Err(IoError::invalid(
            path,
            format!(
                "cannot write an empty {}x{} image as OpenEXR",
                img.width, img.height
            ),
        ));
    }
    let width = img.width as usize;
    let data = &img.data;
    let channels = SpecificChannels::rgb(|Vec2(x, y): Vec2<usize>| {
        let p = data[y * width + x];
        (p[0], p[1], p[2])
    });
    let encoding = Encoding {
        compression: Compression::ZIP16,
        blocks: Blocks::ScanLines,
        line_order: LineOrder::Increasing,
    };
    let layer = Layer::new(
        (width, img.height as usize),
        LayerAttributes::default(),
        encoding,
        channels,
    );
    Image::from_layer(layer)
        .write()
        .to_file(path)
        .map_err(|e| match e {
            exr::error::Error::Io(source) => IoError::io(path, source),
            other => IoError::Exr {
                path: path.to_path_buf(),
                message: other.to_string(),
            },
        })
}

/// Reads a PNG (8 or 16 bit, gray/RGB/RGBA) as linear values in [0,1]: sRGB-decoded if `srgb` is true, else raw/maxval.
pub fn read_png(path: &Path, srgb: bool) -> Result<RgbImage, IoError> {
    use image::DynamicImage;

    let file = File::open(path).at(path)?;
    let decoded =
        image::load(BufReader::new(file), image::ImageFormat::Png).map_err(|e| match e {
            image::ImageError::IoError(source) => IoError::io(path, source),
            other => IoError::Png {
                path: path.to_path_buf(),
                message: other.to_string(),
            },
        })?;
    let (width, height) = (decoded.width(), decoded.height());
    let convert = |v: f32| if srgb { srgb_decode(v) } else { v };

    let data: Vec<[f32; 3]> = match decoded {
        DynamicImage::ImageLuma16(_)
        | DynamicImage::ImageLumaA16(_)
        | DynamicImage::ImageRgb16(_)
        | DynamicImage::ImageRgba16(_) => {
            // 16-bit: a lookup table would be 64k entries; compute directly.
            decoded
                .to_rgb16()
                .pixels()
                .map(|p| p.0.map(|c| convert(c as f32 / 65535.0)))
                .collect()
        }
        DynamicImage::ImageLuma8(_)
        | DynamicImage::ImageLumaA8(_)
        | DynamicImage::ImageRgb8(_)
        | DynamicImage::ImageRgba8(_) => {
            let lut: Vec<f32> = (0..256).map(|c| convert(c as f32 / 255.0)).collect();
            decoded
                .to_rgb8()
                .pixels()
                .map(|p| p.0.map(|c| lut[c as usize]))
                .collect()
        }
        other => {
            return Err(IoError::format(
                path,
                format!("unsupported PNG pixel format {:?}", other.color()),
            ))
        }
    };
    if data.len() != width as usize * height as usize {
        return Err(IoError::format(
            path,
            "decoded PNG pixel count does not match its dimensions",
        ));
    }
    Ok(RgbImage {
        width,
        height,
        data,
    })
}

// ---------------------------------------------------------------------------
// .npy
// ---------------------------------------------------------------------------

const NPY_MAGIC: &[u8; 6] = b"\x93NUMPY";
/// Headers longer than this are rejected as garbage (numpy itself refuses
/// anything above 10 000 bytes by default).
const NPY_MAX_HEADER_LEN: usize = 1 << 20;

/// Parsed .npy header.
#[derive(Clone, Debug, PartialEq)]
pub struct NpyHeader {
    pub descr: String,
    pub fortran_order: bool,
    pub shape: Vec<usize>,
    pub data_offset: u64,
}

fn shape_str(shape: &[usize]) -> String {
    match shape {
        [one] => format!("({one},)"),
        _ => {
            let parts: Vec<String> = shape.iter().map(|d| d.to_string()).collect();
            format!("({})", parts.join(", "))
        }
    }
}

/// Writes a `<f4` C-order array to `w` (header, then data).
fn write_npy_to(w: &mut impl Write, shape: &[usize], data: &[f32]) -> std::io::Result<()> {
    let mut dict = format!(
        "{{'descr': '<f4', 'fortran_order': False, 'shape': {}, }}",
        shape_str(shape)
    );
    // Pad (with the terminating newline) so the data starts 64-byte aligned.
    let mut preamble = 10;
    if preamble + dict.len() + 1 > 10 + u16::MAX as usize {
        preamble = 12;
    }
    let total = preamble + dict.len() + 1;
    dict.extend(std::iter::repeat_n(' ', (64 - total % 64) % 64));
    dict.push('\n');

    w.write_all(NPY_MAGIC)?;
    if preamble == 10 {
        w.write_all(&[1, 0])?;
        w.write_all(&(dict.len() as u16).to_le_bytes())?;
    } else {
        w.write_all(&[2, 0])?;
        w.write_all(&(dict.len() as u32).to_le_bytes())?;
    }
    w.write_all(dict.as_bytes())?;

    let mut buf = Vec::with_capacity(data.len().min(1 << 16) * 4);
    for chunk in data.chunks(1 << 16) {
        buf.clear();
        buf.extend(chunk.iter().flat_map(|v| v.to_le_bytes()));
        w.write_all(&buf)?;
    }
    Ok(())
}

/// Generic: write an f32 array with the given shape (C order), len must equal product of shape.
pub fn write_npy_f32(path: &Path, shape: &[usize], data: &[f32]) -> Result<(), IoError> {
    let count = shape
        .iter()
        .try_fold(1usize, |acc, &d| acc.checked_mul(d))
        .ok_or_else(|| IoError::invalid(path, format!("shape {} overflows", shape_str(shape))))?;
    if count != data.len() {
        return Err(IoError::invalid(
            path,
            format!(
                "shape {} needs {count} values but {} were given",
                shape_str(shape),
                data.len()
            ),
        ));
    }
    let file = File::create(path).at(path)?;
    let mut w = BufWriter::new(file);
    write_npy_to(&mut w, shape, data).at(path)?;
    w.flush().at(path)
}

/// Writes float32 little-endian .npy (format version 1.0), C order, shape (height, width, 3).
pub fn write_npy_image(path: &Path, img: &RgbImage) -> Result<(), IoError> {
    check_image(path, img)?;
    let flat: &[f32] = img.data.as_flattened();
    write_npy_f32(path, &[img.height as usize, img.width as usize, 3], flat)
}

/// A tiny parser for the Python dict literal of a .npy header.
struct DictParser<'a> {
    chars: std::iter::Peekable<std::str::Chars<'a>>,
}

enum PyValue {
    Str(String),
    Bool(bool),
    Tuple(Vec<usize>),
}

impl DictParser<'_> {
    fn skip_ws(&mut self) {
        while self.chars.peek().is_some_and(|c| c.is_whitespace()) {
            self.chars.next();
        }
    }

    fn expect(&mut self, want: char) -> Result<(), String> {
        self.skip_ws();
        match self.chars.next() {
            Some(c) if c == want => Ok(()),
            Some(c) => Err(format!("expected '{want}', found '{c}'")),
            None => Err(format!("expected '{want}', found end of header")),
        }
    }

    fn string(&mut self) -> Result<String, String> {
        self.skip_ws();
        let quote = match self.chars.next() {
            Some(q @ ('\'' | '"')) => q,
            Some(c) => return Err(format!("expected a string, found '{c}'")),
            None => return Err("expected a string, found end of header".into()),
        };
        let mut s = String::new();
        loop {
            match self.chars.next() {
                Some(c) if c == quote => return Ok(s),
                Some('\\') => match self.chars.next() {
                    Some(c) => s.push(c),
                    None => return Err("unterminated string".into()),
                },
                Some(c) => s.push(c),
                None => return Err("unterminated string".into()),
            }
        }
    }

    fn word(&mut self) -> String {
        let mut w = String::new();
        while let Some(&c) = self.chars.peek() {
            if c.is_ascii_alphanumeric() || c == '_' {
                w.push(c);
                self.chars.next();
            } else {
                break;
            }
        }
        w
    }

    fn tuple(&mut self) -> Result<Vec<usize>, String> {
        self.expect('(')?;
        let mut dims = Vec::new();
        loop {
            self.skip_ws();
            if self.chars.peek() == Some(&')') {
                self.chars.next();
                return Ok(dims);
            }
            let w = self.word();
            // Python 2 era numpy wrote longs as `3L`.
            let digits = w.strip_suffix('L').unwrap_or(&w);
            if digits.is_empty() || !digits.bytes().all(|b| b.is_ascii_digit()) {
                return Err(format!("invalid dimension '{w}' in shape"));
            }
            let d: usize = digits
                .parse()
                .map_err(|_| format!("dimension {digits} in shape is too large"))?;
            dims.push(d);
            self.skip_ws();
            match self.chars.next() {
                Some(',') => {}
                Some(')') => return Ok(dims),
                Some(c) => return Err(format!("expected ',' or ')' in shape, found '{c}'")),
                None => return Err("unterminated shape tuple".into()),
            }
        }
    }

    fn value(&mut self) -> Result<PyValue, String> {
        self.skip_ws();
        match self.chars.peek() {
            Some('\'' | '"') => self.string().map(PyValue::Str),
            Some('(') => self.tuple().map(PyValue::Tuple),
            Some('[') => Err("structured dtypes are not supported".into()),
            Some(_) => match self.word().as_str() {
                "True" => Ok(PyValue::Bool(true)),
                "False" => Ok(PyValue::Bool(false)),
                w => Err(format!("unexpected value '{w}'")),
            },
            None => Err("expected a value, found end of header".into()),
        }
    }
}

/// Parses the header dict text into (descr, fortran_order, shape).
fn parse_npy_dict(text: &str) -> Result<(String, bool, Vec<usize>), String> {
    let mut p = DictParser {
        chars: text.chars().peekable(),
    };
    let (mut descr, mut fortran, mut shape) = (None, None, None);
    p.expect('{')?;
    loop {
        p.skip_ws();
        if p.chars.peek() == Some(&'}') {
            p.chars.next();
            break;
        }
        let key = p.string()?;
        p.expect(':')?;
        let value = p.value()?;
        match (key.as_str(), value) {
            ("descr", PyValue::Str(s)) => descr = Some(s),
            ("fortran_order", PyValue::Bool(b)) => fortran = Some(b),
            ("shape", PyValue::Tuple(t)) => shape = Some(t),
            ("descr" | "fortran_order" | "shape", _) => {
                return Err(format!("key '{key}' has a value of the wrong type"))
            }
            _ => return Err(format!("unexpected key '{key}'")),
        }
        p.skip_ws();
        match p.chars.next() {
            Some(',') => {}
            Some('}') => break,
            Some(c) => return Err(format!("expected ',' or '}}', found '{c}'")),
            None => return Err("unterminated header dict".into()),
        }
    }
    p.skip_ws();
    if let Some(c) = p.chars.next() {
        return Err(format!("unexpected '{c}' after the header dict"));
    }
    Ok((
        descr.ok_or("header has no 'descr'")?,
        fortran.ok_or("header has no 'fortran_order'")?,
        shape.ok_or("header has no 'shape'")?,
    ))
}

/// Reads and parses the header from `r`, leaving `r` at the start of the data.
pub(crate) fn read_npy_header_from(path: &Path, r: &mut impl Read) -> Result<NpyHeader, IoError> {
    let eof_as = |e: std::io::Error, what: &str| {
        if e.kind() == std::io::ErrorKind::UnexpectedEof {
            IoError::format(path, format!("not a valid .npy file: truncated {what}"))
        } else {
            IoError::io(path, e)
        }
    };
    let mut pre = [0u8; 8];
    r.read_exact(&mut pre).map_err(|e| eof_as(e, "preamble"))?;
    if &pre[..6] != NPY_MAGIC {
        return Err(IoError::format(
            path,
            "not a .npy file (missing \\x93NUMPY magic)",
        ));
    }
    let (major, minor) = (pre[6], pre[7]);
    let (header_len, preamble_len) = match major {
        1 => {
            let mut b = [0u8; 2];
            r.read_exact(&mut b).map_err(|e| eof_as(e, "preamble"))?;
            (u16::from_le_bytes(b) as usize, 10u64)
        }
        2 | 3 => {
            let mut b = [0u8; 4];
            r.read_exact(&mut b).map_err(|e| eof_as(e, "preamble"))?;
            (u32::from_le_bytes(b) as usize, 12u64)
        }
        _ => {
            return Err(IoError::format(
                path,
                format!("unsupported .npy format version {major}.{minor}"),
            ))
        }
    };
    if header_len > NPY_MAX_HEADER_LEN {
        return Err(IoError::format(
            path,
            format!("implausible .npy header length {header_len} bytes"),
        ));
    }
    let mut raw = vec![0u8; header_len];
    r.read_exact(&mut raw).map_err(|e| eof_as(e, "header"))?;
    let text: String = if major == 3 {
        String::from_utf8(raw)
            .map_err(|_| IoError::format(path, ".npy header is not valid UTF-8"))?
    } else {
        // Versions 1 and 2 use latin-1.
        raw.iter().map(|&b| b as char).collect()
    };
    let (descr, fortran_order, shape) = parse_npy_dict(&text)
        .map_err(|m| IoError::format(path, format!("malformed .npy header: {m}")))?;
    Ok(NpyHeader {
        descr,
        fortran_order,
        shape,
        data_offset: preamble_len + header_len as u64,
    })
}

/// Parses the header of a .npy file (versions 1.0, 2.0, 3.0). Errors name the file.
pub fn read_npy_header(path: &Path) -> Result<NpyHeader, IoError> {
    let file = File::open(path).at(path)?;
    read_npy_header_from(path, &mut BufReader::new(file))
}

/// Number of elements of `shape`, and their byte size for `item_size`, checked
/// against the bytes actually present after the header.
fn check_data_len(
    path: &Path,
    header: &NpyHeader,
    item_size: usize,
    file_len: u64,
) -> Result<usize, IoError> {
    let overflow = || {
        IoError::format(
            path,
            format!("shape {} is too large", shape_str(&header.shape)),
        )
    };
    let count = header
        .shape
        .iter()
        .try_fold(1usize, |acc, &d| acc.checked_mul(d))
        .ok_or_else(overflow)?;
    let bytes = count.checked_mul(item_size).ok_or_else(overflow)? as u64;
    let available = file_len.saturating_sub(header.data_offset);
    if available < bytes {
        return Err(IoError::format(
            path,
            format!(
                "file is truncated: shape {} of '{}' needs {bytes} data bytes but only {available} are present",
                shape_str(&header.shape),
                header.descr
            ),
        ));
    }
    Ok(count)
}

/// Reads a whole .npy of dtype '<f4' (also accept '<f8' converting to f32), C order. Returns (shape, data).
pub fn read_npy_f32(path: &Path) -> Result<(Vec<usize>, Vec<f32>), IoError> {
    let file = File::open(path).at(path)?;
    let file_len = file.metadata().at(path)?.len();
    let mut r = BufReader::new(file);
    let header = read_npy_header_from(path, &mut r)?;
    let item_size = match header.descr.as_str() {
        "<f4" => 4,
        "<f8" => 8,
        d => {
            return Err(IoError::format(
                path,
                format!("unsupported dtype '{d}' (expected '<f4' or '<f8')"),
            ))
        }
    };
    if header.fortran_order {
        return Err(IoError::format(
            path,
            "Fortran-order arrays are not supported (expected C order)",
        ));
    }
    let count = check_data_len(path, &header, item_size, file_len)?;

    let mut data = Vec::with_capacity(count);
    let mut buf = vec![0u8; count.min(1 << 16) * item_size];
    let mut remaining = count;
    while remaining > 0 {
        let n = remaining.min(1 << 16);
        let bytes = &mut buf[..n * item_size];
        r.read_exact(bytes).map_err(|e| {
            if e.kind() == std::io::ErrorKind::UnexpectedEof {
                IoError::format(path, "file is truncated: data ends early")
            } else {
                IoError::io(path, e)
            }
        })?;
        if item_size == 4 {
            data.extend(
                bytes
                    .chunks_exact(4)
                    .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])),
            );
        } else {
            data.extend(bytes.chunks_exact(8).map(|b| {
                f64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]) as f32
            }));
        }
        remaining -= n;
    }
    Ok((header.shape, data))
}

// ---------------------------------------------------------------------------
// Dense transport matrices
// ---------------------------------------------------------------------------

/// Target size of one read of [`stream_dense_transport`] (at least one row is
/// always read at once).
const TRANSPORT_CHUNK_BYTES: usize = 8 << 20;

/// Streams a dense transport matrix file: float32 .npy of shape (rows, cols, 3) in C order
/// (row = camera pixel, col = projector pixel, 3 = RGB), WITHOUT loading it whole
/// (read it in chunks of whole rows with a BufReader). `expect_rows`/`expect_cols` are checked
/// against the shape (error names the file, the expected and the found shape).
/// For every row calls `on_row(row_index, &[(col, [r,g,b])])` with only the entries where any
/// channel's absolute value exceeds `zero_threshold` (use 0.0 to keep all non-zeros).
/// Also errors (naming the file) on: wrong dtype, fortran order, wrong ndim, last dim != 3,
/// file shorter than the header says (truncated), NaN/inf values (name row and col).
///
/// The header and the file length are validated before the first call of
/// `on_row`; a NaN/inf value stops the stream with an error at its row, after
/// the rows before it have been delivered.
#[allow(clippy::type_complexity)] // the signature is part of the crate's API
pub fn stream_dense_transport(
    path: &Path,
    expect_rows: usize,
    expect_cols: usize,
    zero_threshold: f32,
    on_row: &mut dyn FnMut(usize, &[(u32, [f32; 3])]),
) -> Result<(), IoError> {
    if zero_threshold.is_nan() {
        return Err(IoError::invalid(path, "zero_threshold is NaN"));
    }
    if expect_cols > u32::MAX as usize + 1 {
        return Err(IoError::invalid(
            path,
            format!("{expect_cols} columns do not fit u32 column indices"),
        ));
    }
    let file = File::open(path).at(path)?;
    let file_len = file.metadata().at(path)?.len();
    let mut r = BufReader::with_capacity(1 << 20, file);
    let header = read_npy_header_from(path, &mut r)?;

    if header.descr != "<f4" {
        return Err(IoError::format(
            path,
            format!(
                "transport matrix must have dtype '<f4' (little-endian float32), found '{}'",
                header.descr
            ),
        ));
    }
    if header.fortran_order {
        return Err(IoError::format(
            path,
            "transport matrix is in Fortran order (expected C order)",
        ));
    }
    let expected = [expect_rows, expect_cols, 3];
    if header.shape.len() != 3 {
        return Err(IoError::format(
            path,
            format!(
                "transport matrix must be 3-dimensional: expected shape {}, found {} ({} dimensions)",
                shape_str(&expected),
                shape_str(&header.shape),
                header.shape.len()
            ),
        ));
    }
    if header.shape[2] != 3 {
        return Err(IoError::format(
            path,
            format!(
                "transport matrix last dimension must be 3 (RGB): expected shape {}, found {}",
                shape_str(&expected),
                shape_str(&header.shape)
            ),
        ));
    }
    if header.shape[..] != expected[..] {
        return Err(IoError::format(
            path,
            format!(
                "transport matrix has the wrong shape: expected {}, found {}",
                shape_str(&expected),
                shape_str(&header.shape)
            ),
        ));
    }
    check_data_len(path, &header, 4, file_len)?;

    if expect_cols == 0 {
        // Nothing to read, but every row is still reported (with no entries).
        for row in 0..expect_rows {
            on_row(row, &[]);
        }
        return Ok(());
    }
    // Cannot overflow: check_data_len verified rows * cols * 3 * 4.
    let row_bytes = expect_cols * 12;
    let chunk_rows = (TRANSPORT_CHUNK_BYTES / row_bytes).clamp(1, expect_rows.max(1));
    let mut buf = vec![0u8; chunk_rows * row_bytes];
    let mut entries: Vec<(u32, [f32; 3])> = Vec::new();
    let mut row = 0usize;
    while row < expect_rows {
        let n_rows = chunk_rows.min(expect_rows - row);
        let bytes = &mut buf[..n_rows * row_bytes];
        r.read_exact(bytes).map_err(|e| {
            if e.kind() == std::io::ErrorKind::UnexpectedEof {
                IoError::format(
                    path,
                    format!(
                        "file is truncated: data ends within rows {row}..{}",
                        row + n_rows
                    ),
                )
            } else {
                IoError::io(path, e)
            }
        })?;
        for row_slice in bytes.chunks_exact(row_bytes) {
            entries.clear();
            for (col, px) in row_slice.chunks_exact(12).enumerate() {
                let v = [
                    f32::from_le_bytes([px[0], px[1], px[2], px[3]]),
                    f32::from_le_bytes([px[4], px[5], px[6], px[7]]),
                    f32::from_le_bytes([px[8], px[9], px[10], px[11]]),
                ];
                if let Some(ch) = v.iter().position(|c| !c.is_finite()) {
                    return Err(IoError::format(
                        path,
                        format!(
                            "non-finite value {} at row {row}, col {col}, channel {ch}",
                            v[ch]
                        ),
                    ));
                }
                if v.iter().any(|c| c.abs() > zero_threshold) {
                    entries.push((col as u32, v));
                }
            }
            on_row(row, &entries);
            row += 1;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A unique scratch directory, removed on drop.
    struct TempDir(PathBuf);

    impl TempDir {
        fn new(name: &str) -> Self {
            let nanos = std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map(|d| d.as_nanos())
                .unwrap_or(0);
            let dir = std::env::temp_dir().join(format!(
                "common_io_test_{name}_{}_{nanos}",
                std::process::id()
            ));
            std::fs::create_dir_all(&dir).unwrap();
            TempDir(dir)
        }
        fn file(&self, name: &str) -> PathBuf {
            self.0.join(name)
        }
    }

    impl Drop for TempDir {
        fn drop(&mut self) {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }

    fn test_image(w: u32, h: u32) -> RgbImage {
        let mut img = RgbImage::new(w, h);
        for y in 0..h {
            for x in 0..w {
                let i = (y * w + x) as f32;
                img.data[(y * w + x) as usize] = [
                    i / (w * h) as f32,
                    ((x * 7 + y * 13) % 17) as f32 / 16.0,
                    (i * 0.37).sin().abs(),
                ];
            }
        }
        img
    }

    /// Writes a raw .npy with the given version and header dict text.
    fn write_raw_npy(path: &Path, major: u8, dict: &str, data: &[u8]) {
        let mut out = Vec::new();
        out.extend_from_slice(NPY_MAGIC);
        out.extend_from_slice(&[major, 0]);
        if major == 1 {
            out.extend_from_slice(&(dict.len() as u16).to_le_bytes());
        } else {
            out.extend_from_slice(&(dict.len() as u32).to_le_bytes());
        }
        out.extend_from_slice(dict.as_bytes());
        out.extend_from_slice(data);
        std::fs::write(path, out).unwrap();
    }

    type Row = (usize, Vec<(u32, [f32; 3])>);

    fn collect_rows(path: &Path, rows: usize, cols: usize, thr: f32) -> Result<Vec<Row>, IoError> {
        let mut got = Vec::new();
        stream_dense_transport(path, rows, cols, thr, &mut |r, e| got.push((r, e.to_vec())))?;
        Ok(got)
    }

    #[test]
    fn npy_image_round_trip_exact() {
        let dir = TempDir::new("npy_rt");
        let path = dir.file("img.npy");
        let mut img = test_image(5, 3);
        img.data[4] = [-1.5e-30, f32::MAX, 1.0e-42]; // odd values survive too
        write_npy_image(&path, &img).unwrap();

        let header = read_npy_header(&path).unwrap();
        assert_eq!(header.descr, "<f4");
        assert!(!header.fortran_order);
        assert_eq!(header.shape, vec![3, 5, 3]);
        assert_eq!(header.data_offset % 64, 0);
        let bytes = std::fs::read(&path).unwrap();
        assert_eq!(&bytes[6..8], &[1, 0], "format version 1.0");
        assert_eq!(bytes.len() as u64, header.data_offset + 5 * 3 * 3 * 4);

        let (shape, data) = read_npy_f32(&path).unwrap();
        assert_eq!(shape, vec![3, 5, 3]);
        let back: Vec<[f32; 3]> = data.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect();
        let back = RgbImage {
            width: shape[1] as u32,
            height: shape[0] as u32,
            data: back,
        };
        assert_eq!(back, img);
        assert_eq!(back.get(4, 0), img.data[4]);
    }

    #[test]
    fn npy_header_versions_and_f8() {
        let dir = TempDir::new("npy_versions");
        let data: Vec<u8> = [1.5f64, -2.25, 3.0, 4.0]
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        for major in [1u8, 2, 3] {
            let path = dir.file(&format!("v{major}.npy"));
            write_raw_npy(
                &path,
                major,
                "{\"shape\": (2L, 2), 'fortran_order': False, 'descr': '<f8'}   \n",
                &data,
            );
            let h = read_npy_header(&path).unwrap();
            assert_eq!(h.shape, vec![2, 2]);
            assert_eq!(h.descr, "<f8");
            let (shape, vals) = read_npy_f32(&path).unwrap();
            assert_eq!(shape, vec![2, 2]);
            assert_eq!(vals, vec![1.5, -2.25, 3.0, 4.0]);
        }
        // 1-d and 0-d shapes written by us parse back.
        let p1 = dir.file("one.npy");
        write_npy_f32(&p1, &[3], &[1.0, 2.0, 3.0]).unwrap();
        assert_eq!(read_npy_f32(&p1).unwrap(), (vec![3], vec![1.0, 2.0, 3.0]));
        let p0 = dir.file("zero.npy");
        write_npy_f32(&p0, &[], &[7.0]).unwrap();
        assert_eq!(read_npy_f32(&p0).unwrap(), (vec![], vec![7.0]));
        // Length mismatch is refused, naming the file.
        let err = write_npy_f32(&dir.file("bad.npy"), &[2, 2], &[1.0]).unwrap_err();
        assert!(err.to_string().contains("bad.npy"), "{err}");
    }

    #[test]
    fn garbage_npy_files_give_errors_not_panics() {
        let dir = TempDir::new("npy_garbage");
        let cases: Vec<(&str, Vec<u8>)> = vec![
            ("empty.npy", vec![]),
            ("magic.npy", b"PK\x03\x04garbage garbage".to_vec()),
            ("version.npy", b"\x93NUMPY\x09\x00\x10\x00".to_vec()),
            (
                "hdrtrunc.npy",
                b"\x93NUMPY\x01\x00\xff\x00{'descr'".to_vec(),
            ),
            ("hugehdr.npy", b"\x93NUMPY\x02\x00\xff\xff\xff\xff".to_vec()),
        ];
        for (name, bytes) in cases {
            let path = dir.file(name);
            std::fs::write(&path, bytes).unwrap();
            let err = read_npy_header(&path).unwrap_err();
            assert!(err.to_string().contains(name), "{err}");
            assert_eq!(err.path(), path.as_path());
        }
        let dicts = [
            "{'descr': '<f4', 'fortran_order': False}",
            "{'descr': '<f4', 'fortran_order': False, 'shape': (2, -1), }",
            "{'descr': '<f4', 'fortran_order': maybe, 'shape': (2,), }",
            "{'descr': [('a', '<f4')], 'fortran_order': False, 'shape': (2,), }",
            "{'descr': '<f4', 'fortran_order': False, 'shape': (99999999999999999999999,), }",
            "{'descr': '<f4', 'fortran_order': False, 'shape': (2,), } x",
            "{'descr': '<f4, 'fortran_order': False, 'shape': (2,), }",
        ];
        for (i, dict) in dicts.iter().enumerate() {
            let name = format!("dict{i}.npy");
            let path = dir.file(&name);
            write_raw_npy(&path, 1, dict, &[0u8; 8]);
            let err = read_npy_f32(&path).unwrap_err();
            assert!(err.to_string().contains(&name), "{err}");
        }
        // Shape whose byte size overflows: rejected before any allocation.
        let path = dir.file("overflow.npy");
        write_raw_npy(
            &path,
            1,
            "{'descr': '<f4', 'fortran_order': False, 'shape': (4294967296, 4294967296, 3), }",
            &[],
        );
        assert!(read_npy_f32(&path)
            .unwrap_err()
            .to_string()
            .contains("overflow.npy"));
        // Wrong dtype and Fortran order.
        let path = dir.file("int.npy");
        write_raw_npy(
            &path,
            1,
            "{'descr': '<i4', 'fortran_order': False, 'shape': (1,), }",
            &[0; 4],
        );
        let err = read_npy_f32(&path).unwrap_err().to_string();
        assert!(err.contains("int.npy") && err.contains("<i4"), "{err}");
        let path = dir.file("fortran.npy");
        write_raw_npy(
            &path,
            1,
            "{'descr': '<f4', 'fortran_order': True, 'shape': (1,), }",
            &[0; 4],
        );
        assert!(read_npy_f32(&path)
            .unwrap_err()
            .to_string()
            .contains("fortran.npy"));
        // Missing file.
        let err = read_npy_f32(&dir.file("missing.npy")).unwrap_err();
        assert!(matches!(err, IoError::Io { .. }));
        assert!(err.to_string().contains("missing.npy"), "{err}");
    }

    #[test]
    fn transport_streams_nonzero_entries_per_row() {
        let dir = TempDir::new("transport");
        let path = dir.file("t.npy");
        // 2 camera pixels x 2 projector pixels x RGB.
        #[rustfmt::skip]
        let data = [
            // row 0: col 0 zero, col 1 non-zero
            0.0, 0.0, 0.0,    0.5, 0.0, -0.25,
            // row 1: col 0 tiny (below 0.01), col 1 non-zero
            0.0, 0.001, 0.0,  1.0, 2.0, 3.0,
        ];
        write_npy_f32(&path, &[2, 2, 3], &data).unwrap();

        let got = collect_rows(&path, 2, 2, 0.0).unwrap();
        assert_eq!(
            got,
            vec![
                (0, vec![(1, [0.5, 0.0, -0.25])]),
                (1, vec![(0, [0.0, 0.001, 0.0]), (1, [1.0, 2.0, 3.0])]),
            ]
        );
        let got = collect_rows(&path, 2, 2, 0.01).unwrap();
        assert_eq!(
            got,
            vec![
                (0, vec![(1, [0.5, 0.0, -0.25])]),
                (1, vec![(1, [1.0, 2.0, 3.0])])
            ]
        );
    }

    #[test]
    fn transport_empty_dimensions() {
        let dir = TempDir::new("transport_empty");
        let path = dir.file("nocols.npy");
        write_npy_f32(&path, &[3, 0, 3], &[]).unwrap();
        let got = collect_rows(&path, 3, 0, 0.0).unwrap();
        assert_eq!(got, vec![(0, vec![]), (1, vec![]), (2, vec![])]);
        let path = dir.file("norows.npy");
        write_npy_f32(&path, &[0, 4, 3], &[]).unwrap();
        assert_eq!(collect_rows(&path, 0, 4, 0.0).unwrap(), vec![]);
    }

    #[test]
    fn transport_streams_many_rows_across_chunks() {
        let dir = TempDir::new("transport_big");
        let path = dir.file("big.npy");
        // Rows of 300k columns (3.6 MB) so that a chunk holds 2 rows and the
        // last chunk is partial.
        let (rows, cols) = (5usize, 300_000usize);
        let mut data = vec![0.0f32; rows * cols * 3];
        for r in 0..rows {
            let c = (r * 7919) % cols;
            data[(r * cols + c) * 3 + r % 3] = r as f32 + 1.0;
        }
        write_npy_f32(&path, &[rows, cols, 3], &data).unwrap();
        let got = collect_rows(&path, rows, cols, 0.0).unwrap();
        assert_eq!(got.len(), rows);
        for (r, (idx, entries)) in got.iter().enumerate() {
            assert_eq!(*idx, r);
            let mut v = [0.0; 3];
            v[r % 3] = r as f32 + 1.0;
            assert_eq!(entries, &vec![(((r * 7919) % cols) as u32, v)]);
        }
    }

    #[test]
    fn truncated_npy_error_names_file() {
        let dir = TempDir::new("truncated");
        let path = dir.file("cut_transport.npy");
        write_npy_f32(&path, &[2, 2, 3], &[1.0; 12]).unwrap();
        let len = std::fs::metadata(&path).unwrap().len();
        let f = std::fs::OpenOptions::new().write(true).open(&path).unwrap();
        f.set_len(len - 5).unwrap();
        drop(f);

        let mut calls = 0;
        let err = stream_dense_transport(&path, 2, 2, 0.0, &mut |_, _| calls += 1).unwrap_err();
        let msg = err.to_string();
        assert!(msg.contains("cut_transport.npy"), "{msg}");
        assert!(msg.contains("truncated"), "{msg}");
        assert_eq!(calls, 0, "no rows delivered from a truncated file");

        let err = read_npy_f32(&path).unwrap_err().to_string();
        assert!(
            err.contains("cut_transport.npy") && err.contains("truncated"),
            "{err}"
        );
    }

    #[test]
    fn transport_wrong_shape_and_contents() {
        let dir = TempDir::new("transport_bad");
        let path = dir.file("shape.npy");
        write_npy_f32(&path, &[2, 2, 3], &[0.0; 12]).unwrap();
        let err = collect_rows(&path, 3, 2, 0.0).unwrap_err().to_string();
        assert!(err.contains("shape.npy"), "{err}");
        assert!(err.contains("expected (3, 2, 3)"), "{err}");
        assert!(err.contains("found (2, 2, 3)"), "{err}");

        let path = dir.file("ndim.npy");
        write_npy_f32(&path, &[2, 6], &[0.0; 12]).unwrap();
        let err = collect_rows(&path, 2, 2, 0.0).unwrap_err().to_string();
        assert!(
            err.contains("ndim.npy") && err.contains("(2, 2, 3)"),
            "{err}"
        );

        let path = dir.file("four.npy");
        write_npy_f32(&path, &[1, 3, 4], &[0.0; 12]).unwrap();
        let err = collect_rows(&path, 1, 3, 0.0).unwrap_err().to_string();
        assert!(
            err.contains("four.npy") && err.contains("last dimension"),
            "{err}"
        );

        let path = dir.file("f8.npy");
        write_raw_npy(
            &path,
            1,
            "{'descr': '<f8', 'fortran_order': False, 'shape': (1, 1, 3), }",
            &[0u8; 24],
        );
        let err = collect_rows(&path, 1, 1, 0.0).unwrap_err().to_string();
        assert!(err.contains("f8.npy") && err.contains("dtype"), "{err}");

        let path = dir.file("fortran.npy");
        write_raw_npy(
            &path,
            1,
            "{'descr': '<f4', 'fortran_order': True, 'shape': (1, 1, 3), }",
            &[0u8; 12],
        );
        let err = collect_rows(&path, 1, 1, 0.0).unwrap_err().to_string();
        assert!(
            err.contains("fortran.npy") && err.contains("Fortran"),
            "{err}"
        );

        let path = dir.file("nan.npy");
        let mut data = [0.0f32; 12];
        data[3 * 3 + 1] = f32::NAN; // row 1, col 1, green
        write_npy_f32(&path, &[2, 2, 3], &data).unwrap();
        let mut rows_seen = Vec::new();
        let err = stream_dense_transport(&path, 2, 2, 0.0, &mut |r, _| rows_seen.push(r))
            .unwrap_err()
            .to_string();
        assert!(err.contains("nan.npy"), "{err}");
        assert!(err.contains("row 1, col 1"), "{err}");
        assert_eq!(rows_seen, vec![0]);

        let path = dir.file("inf.npy");
        let mut data = [0.0f32; 12];
        data[0] = f32::NEG_INFINITY;
        write_npy_f32(&path, &[2, 2, 3], &data).unwrap();
        let err = collect_rows(&path, 2, 2, 0.0).unwrap_err().to_string();
        assert!(
            err.contains("inf.npy") && err.contains("row 0, col 0"),
            "{err}"
        );
    }

    #[test]
    fn png_16bit_linear_round_trip() {
        let dir = TempDir::new("png16");
        let path = dir.file("lin16.png");
        let img = test_image(7, 4);
        let opts = PngOptions {
            exposure_stops: 0.0,
            auto_percentile: None,
            tone_map: ToneMap::Linear,
            sixteen_bit: true,
        };
        write_png(&path, &img, &opts).unwrap();
        let back = read_png(&path, false).unwrap();
        assert_eq!((back.width, back.height), (7, 4));
        for (a, b) in img.data.iter().zip(&back.data) {
            for c in 0..3 {
                assert!((a[c] - b[c]).abs() <= 1.0 / 65535.0, "{a:?} vs {b:?}");
            }
        }
    }

    #[test]
    fn png_8bit_tone_maps() {
        let dir = TempDir::new("png8");
        let mut img = RgbImage::new(4, 1);
        img.data = vec![[0.0; 3], [-1.0, 0.25, f32::NAN], [0.5; 3], [4.0; 3]];

        // Srgb with exposure: 0.25 * 2 = 0.5 -> sRGB 0.7354 -> 188.
        let path = dir.file("srgb.png");
        let opts = PngOptions {
            exposure_stops: 1.0,
            auto_percentile: None,
            ..PngOptions::default()
        };
        write_png(&path, &img, &opts).unwrap();
        let back = read_png(&path, false).unwrap();
        assert_eq!(back.get(1, 0)[0], 0.0);
        assert_eq!(back.get(1, 0)[1], 188.0 / 255.0);
        assert_eq!(back.get(1, 0)[2], 0.0);
        assert_eq!(back.get(2, 0), [1.0; 3]);
        // sRGB decoding on read recovers the linear value.
        let lin = read_png(&path, true).unwrap();
        assert!((lin.get(1, 0)[1] - 0.5).abs() < 0.005);

        // Auto percentile 1.0: the brightest pixel (4.0) maps to 1.0.
        let path = dir.file("auto.png");
        let opts = PngOptions {
            auto_percentile: Some(1.0),
            tone_map: ToneMap::Linear,
            ..PngOptions::default()
        };
        write_png(&path, &img, &opts).unwrap();
        let back = read_png(&path, false).unwrap();
        assert_eq!(back.get(3, 0), [1.0; 3]);
        assert_eq!(back.get(2, 0), [32.0 / 255.0; 3]); // 0.5/4 * 255 = 31.875

        // Reinhard: 4/(1+4) = 0.8 -> sRGB 0.9063 -> 231.
        let path = dir.file("reinhard.png");
        let opts = PngOptions {
            auto_percentile: None,
            tone_map: ToneMap::Reinhard,
            ..PngOptions::default()
        };
        write_png(&path, &img, &opts).unwrap();
        assert_eq!(
            read_png(&path, false).unwrap().get(3, 0),
            [231.0 / 255.0; 3]
        );

        // Default options on an all-black image do not divide by zero.
        write_png(
            &dir.file("black.png"),
            &RgbImage::new(2, 2),
            &PngOptions::default(),
        )
        .unwrap();

        // Bad inputs give errors naming the file.
        let err = write_png(&dir.file("empty.png"), &RgbImage::new(0, 3), &opts).unwrap_err();
        assert!(err.to_string().contains("empty.png"), "{err}");
        let bad = RgbImage {
            width: 3,
            height: 3,
            data: vec![],
        };
        let err = write_png(&dir.file("short.png"), &bad, &opts).unwrap_err();
        assert!(err.to_string().contains("short.png"), "{err}");
        let garbage = dir.file("garbage.png");
        std::fs::write(&garbage, b"\x89PNG\r\n\x1a\nnot really").unwrap();
        let err = read_png(&garbage, true).unwrap_err();
        assert!(err.to_string().contains("garbage.png"), "{err}");
    }

    #[test]
    fn tone_map_serde_names() {
        let json = serde_json::to_string(&ToneMap::Reinhard).unwrap();
        assert_eq!(json, "\"reinhard\"");
        let t: ToneMap = serde_json::from_str("\"srgb\"").unwrap();
        assert_eq!(t, ToneMap::Srgb);
    }

    #[test]
    fn exr_round_trip_with_exr_crate() {
        let dir = TempDir::new("exr");
        let path = dir.file("img.exr");
        let mut img = test_image(9, 5);
        img.data[3] = [-2.5, 1.0e6, 3.0e-5];
        write_exr(&path, &img).unwrap();

        let read = exr::prelude::read_first_rgba_layer_from_file(
            &path,
            |res, _| RgbImage::new(res.width() as u32, res.height() as u32),
            |out: &mut RgbImage, pos, (r, g, b, _a): (f32, f32, f32, f32)| {
                let w = out.width as usize;
                out.data[pos.y() * w + pos.x()] = [r, g, b];
            },
        )
        .unwrap();
        assert_eq!(
            read.layer_data.encoding.compression,
            exr::prelude::Compression::ZIP16
        );
        assert_eq!(read.layer_data.channel_data.pixels, img);

        let err = write_exr(&dir.file("empty.exr"), &RgbImage::new(0, 0)).unwrap_err();
        assert!(err.to_string().contains("empty.exr"), "{err}");
    }
}

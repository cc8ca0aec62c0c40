//! Camera pixel formats (GenICam PFNC names) to the pipeline's RGB digital
//! numbers, and back (for the simulated GigE Vision camera).
//!
//! The pipeline works in the rig sensor's digital numbers (`sensor.bits`).
//! A format of another depth is scaled by a power of two: an 8-bit format on a
//! rig with `sensor.bits = 12` is shifted up by 4, Mono16 down by 4. A mono
//! camera gives R = G = B (its T holds the same value in the three channels).
//! Bayer formats are demosaiced bilinearly: each missing colour is the mean of
//! its nearest neighbours of that colour.

/// How a frame's bytes hold its pixels.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Layout {
    /// One grey sample per pixel in `bytes` (little-endian, LSB aligned).
    Mono { bytes: u8, bits: u8 },
    /// Interleaved 8-bit colour, in R, G, B (or B, G, R) order.
    Rgb8 { bgr: bool },
    /// A 2x2 colour filter array: `cfa[y % 2][x % 2]` is the channel.
    Bayer {
        cfa: [[u8; 2]; 2],
        bytes: u8,
        bits: u8,
    },
}

/// The formats this driver reads.
pub const FORMATS: &[&str] = &[
    "Mono8",
    "Mono10",
    "Mono12",
    "Mono16",
    "RGB8",
    "RGB8Packed",
    "BGR8",
    "BGR8Packed",
    "BayerRG8",
    "BayerGR8",
    "BayerGB8",
    "BayerBG8",
    "BayerRG16",
    "BayerGR16",
    "BayerGB16",
    "BayerBG16",
];

/// GenICam PFNC codes of the formats (what a buffer's pixel format says).
pub const PFNC: &[(&str, u32)] = &[
    ("Mono8", 0x0108_0001),
    ("Mono10", 0x0110_0003),
    ("Mono12", 0x0110_0005),
    ("Mono16", 0x0110_0007),
    ("BayerGR8", 0x0108_0008),
    ("BayerRG8", 0x0108_0009),
    ("BayerGB8", 0x0108_000a),
    ("BayerBG8", 0x0108_000b),
    ("BayerGR16", 0x0110_002e),
    ("BayerRG16", 0x0110_002f),
    ("BayerGB16", 0x0110_0030),
    ("BayerBG16", 0x0110_0031),
    ("RGB8", 0x0218_0014),
    ("BGR8", 0x0218_0015),
];

/// The format name of a PFNC code.
pub fn pfnc_name(code: u32) -> Option<&'static str> {
    PFNC.iter().find(|(_, c)| *c == code).map(|(n, _)| *n)
}

impl Layout {
    pub fn parse(name: &str) -> Result<Layout, String> {
        let cfa = |p: &str| -> [[u8; 2]; 2] {
            let c = |ch: u8| match ch {
                b'R' => 0,
                b'G' => 1,
                _ => 2,
            };
            let b = p.as_bytes();
            [[c(b[0]), c(b[1])], [c(b[2]), c(b[3])]]
        };
        Ok(match name {
            "Mono8" => Layout::Mono { bytes: 1, bits: 8 },
            "Mono10" => Layout::Mono { bytes: 2, bits: 10 },
            "Mono12" => Layout::Mono { bytes: 2, bits: 12 },
            "Mono16" => Layout::Mono { bytes: 2, bits: 16 },
            "RGB8" | "RGB8Packed" => Layout::Rgb8 { bgr: false },
            "BGR8" | "BGR8Packed" => Layout::Rgb8 { bgr: true },
            _ if name.starts_with("Bayer") && name.len() >= 8 => {
                // BayerRG8: the first row starts R G, the second G B.
                let p = &name[5..7];
                let full = match p {
                    "RG" => "RGGB",
                    "GR" => "GRBG",
                    "GB" => "GBRG",
                    "BG" => "BGGR",
                    _ => return Err(unknown(name)),
                };
                let (bytes, bits) = match &name[7..] {
                    "8" => (1, 8),
                    "10" => (2, 10),
                    "12" => (2, 12),
                    "16" => (2, 16),
                    _ => return Err(unknown(name)),
                };
                Layout::Bayer {
                    cfa: cfa(full),
                    bytes,
                    bits,
                }
            }
            _ => return Err(unknown(name)),
        })
    }

    pub fn bytes_per_pixel(&self) -> usize {
        match *self {
            Layout::Mono { bytes, .. } | Layout::Bayer { bytes, .. } => bytes as usize,
            Layout::Rgb8 { .. } => 3,
        }
    }

    pub fn bits(&self) -> u8 {
        match *self {
            Layout::Mono { bits, .. } | Layout::Bayer { bits, .. } => bits,
            Layout::Rgb8 { .. } => 8,
        }
    }

    /// Frame bytes to RGB in `to_bits` digital numbers. The buffer must hold
    /// the whole frame (a truncated frame is an error, never a picture).
    pub fn decode(
        &self,
        width: usize,
        height: usize,
        data: &[u8],
        to_bits: u8,
    ) -> Result<Vec<[u16; 3]>, String> {
        let want = width * height * self.bytes_per_pixel();
        if data.len() < want {
            return Err(format!(
                "frame of {} bytes, a {width}x{height} {self:?} frame is {want}",
                data.len()
            ));
        }
        let scale = Scale::new(self.bits(), to_bits);
        let sample = |i: usize, bytes: u8| -> u16 {
            if bytes == 1 {
                data[i] as u16
            } else {
                u16::from_le_bytes([data[2 * i], data[2 * i + 1]])
            }
        };
        let n = width * height;
        Ok(match *self {
            Layout::Mono { bytes, .. } => (0..n)
                .map(|i| {
                    let v = scale.apply(sample(i, bytes));
                    [v, v, v]
                })
                .collect(),
            Layout::Rgb8 { bgr } => data[..want]
                .chunks_exact(3)
                .map(|p| {
                    let [r, g, b] = if bgr {
                        [p[2], p[1], p[0]]
                    } else {
                        [p[0], p[1], p[2]]
                    };
                    [
                        scale.apply(r as u16),
                        scale.apply(g as u16),
                        scale.apply(b as u16),
                    ]
                })
                .collect(),
            Layout::Bayer { cfa, bytes, .. } => {
                let raw: Vec<u16> = (0..n).map(|i| scale.apply(sample(i, bytes))).collect();
                demosaic(&raw, width, height, cfa)
            }
        })
    }

    /// RGB in `from_bits` digital numbers to frame bytes (what a camera of
    /// this format sends): the inverse of [`Layout::decode`] up to the depth
    /// scaling, mono as the mean of the channels, Bayer as each pixel's
    /// filter colour.
    pub fn encode(&self, width: usize, pixels: &[[u16; 3]], from_bits: u8, out: &mut [u8]) {
        let scale = Scale::new(from_bits, self.bits());
        let bpp = self.bytes_per_pixel();
        for (i, p) in pixels.iter().enumerate() {
            let at = &mut out[i * bpp..(i + 1) * bpp];
            let put = |at: &mut [u8], v: u16| {
                if at.len() == 1 {
                    at[0] = v.min(255) as u8;
                } else {
                    at.copy_from_slice(&v.to_le_bytes());
                }
            };
            match *self {
                Layout::Mono { .. } => {
                    let mean = (p[0] as u32 + p[1] as u32 + p[2] as u32) / 3;
                    put(at, scale.apply(mean as u16));
                }
                Layout::Rgb8 { bgr } => {
                    let c = if bgr { [p[2], p[1], p[0]] } else { *p };
                    for k in 0..3 {
                        at[k] = scale.apply(c[k]).min(255) as u8;
                    }
                }
                Layout::Bayer { cfa, .. } => {
                    let (x, y) = (i % width, i / width);
                    put(at, scale.apply(p[cfa[y % 2][x % 2] as usize]));
                }
            }
        }
    }
}

fn unknown(name: &str) -> String {
    format!(
        "pixel format '{name}' is not supported (known: {})",
        FORMATS.join(", ")
    )
}

/// A power-of-two change of depth.
#[derive(Clone, Copy)]
struct Scale {
    up: u32,
    down: u32,
}

impl Scale {
    fn new(from: u8, to: u8) -> Scale {
        Scale {
            up: to.saturating_sub(from) as u32,
            down: from.saturating_sub(to) as u32,
        }
    }
    fn apply(self, v: u16) -> u16 {
        ((v as u32) << self.up >> self.down).min(u16::MAX as u32) as u16
    }
}

/// Bilinear demosaicing: each channel a pixel lacks is the mean of the
/// pixels of that channel in its 3x3 neighbourhood.
fn demosaic(raw: &[u16], w: usize, h: usize, cfa: [[u8; 2]; 2]) -> Vec<[u16; 3]> {
    let mut out = vec![[0u16; 3]; w * h];
    for y in 0..h {
        for x in 0..w {
            let own = cfa[y % 2][x % 2] as usize;
            let mut sum = [0u32; 3];
            let mut count = [0u32; 3];
            for dy in -1i32..=1 {
                for dx in -1i32..=1 {
                    let (xx, yy) = (x as i32 + dx, y as i32 + dy);
                    if xx < 0 || yy < 0 || xx >= w as i32 || yy >= h as i32 {
                        continue;
                    }
                    let (xx, yy) = (xx as usize, yy as usize);
                    let c = cfa[yy % 2][xx % 2] as usize;
                    sum[c] += raw[yy * w + xx] as u32;
                    count[c] += 1;
                }
            }
            for c in 0..3 {
                out[y * w + x][c] = if c == own {
                    raw[y * w + x]
                } else {
                    (sum[c] + count[c] / 2).checked_div(count[c]).unwrap_or(0) as u16
                };
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_listed_format_parses_and_unknown_ones_are_named() {
        for f in FORMATS {
            Layout::parse(f).unwrap();
        }
        let e = Layout::parse("YUV422").unwrap_err();
        assert!(e.contains("'YUV422'") && e.contains("Mono16"), "{e}");
    }

    #[test]
    fn rgb8_and_mono16_round_trip_at_their_depth() {
        let px = vec![[4095u16, 16, 2048], [0, 4080, 64]];
        let rgb = Layout::parse("RGB8").unwrap();
        let mut bytes = vec![0; 6];
        rgb.encode(2, &px, 12, &mut bytes);
        assert_eq!(bytes, [255, 1, 128, 0, 255, 4]);
        // Back at 12 bits: the 8-bit value shifted up by 4.
        assert_eq!(
            rgb.decode(2, 1, &bytes, 12).unwrap(),
            vec![[4080, 16, 2048], [0, 4080, 64]]
        );
        let bgr = Layout::parse("BGR8").unwrap();
        assert_eq!(bgr.decode(1, 1, &[1, 2, 3], 8).unwrap(), vec![[3, 2, 1]]);
        let mono = Layout::parse("Mono16").unwrap();
        let mut bytes = vec![0; 4];
        mono.encode(2, &[[300, 300, 300], [3000, 3003, 3006]], 12, &mut bytes);
        // 12-bit 300 is 16-bit 4800, little-endian.
        assert_eq!(&bytes[..2], &4800u16.to_le_bytes());
        assert_eq!(
            mono.decode(2, 1, &bytes, 12).unwrap(),
            vec![[300; 3], [3003; 3]]
        );
    }

    #[test]
    fn a_short_buffer_is_an_error() {
        let e = Layout::parse("Mono12")
            .unwrap()
            .decode(4, 4, &[0; 31], 12)
            .unwrap_err();
        assert!(e.contains("31 bytes") && e.contains("32"), "{e}");
    }

    #[test]
    fn bayer_of_a_flat_colour_demosaics_to_that_colour() {
        let (w, h) = (6, 4);
        let colour = [1000u16, 2000, 3000];
        for name in ["BayerRG8", "BayerGR8", "BayerGB8", "BayerBG8", "BayerRG16"] {
            let l = Layout::parse(name).unwrap();
            let mut bytes = vec![0; w * h * l.bytes_per_pixel()];
            l.encode(w, &vec![colour; w * h], 12, &mut bytes);
            let back = l.decode(w, h, &bytes, 12).unwrap();
            for (i, p) in back.iter().enumerate() {
                for c in 0..3 {
                    // 8-bit formats lose the low 4 bits.
                    let tol = if l.bits() == 8 { 16 } else { 0 };
                    assert!(
                        (p[c] as i32 - colour[c] as i32).abs() <= tol,
                        "{name} pixel {i} channel {c}: {} vs {}",
                        p[c],
                        colour[c]
                    );
                }
            }
        }
        // The filter colours land where the pattern says: BayerRG's (0,0) is red.
        let l = Layout::parse("BayerRG16").unwrap();
        let mut bytes = vec![0; 4 * 2];
        l.encode(
            2,
            &[[1, 2, 3], [4, 5, 6], [7, 8, 9], [10, 11, 12]],
            16,
            &mut bytes,
        );
        let raw: Vec<u16> = bytes
            .chunks(2)
            .map(|b| u16::from_le_bytes([b[0], b[1]]))
            .collect();
        assert_eq!(raw, [1, 5, 8, 12]);
    }
}

//! Projector patterns as the schedule names them: compact descriptions (block ids
//! at a level, a label bit, a scan position), never rasters, plus the one function
//! that turns a description into the raster the projector shows.
//!
//! Patterns are binary: a projector pixel is either lit (1) or dark (0). The
//! projector's own black level is the projector's business (and the simulated
//! scene's), not the pattern's.

use crate::geometry::{BlockGrid, ProjectorSize};
use crate::hamming::HammingCode;
use serde::{Deserialize, Serialize};

/// The offset block grids of the fixed block scan: the block size and the shift
/// of the grid's origin (0 or half a block on each axis).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct OffsetGrid {
    pub block: u32,
    pub shift_x: u32,
    pub shift_y: u32,
}

impl OffsetGrid {
    /// The grid's block columns and rows (partial blocks at the edges included).
    pub fn dims(&self, p: ProjectorSize) -> (u32, u32) {
        (
            (p.width + self.shift_x).div_ceil(self.block),
            (p.height + self.shift_y).div_ceil(self.block),
        )
    }

    /// Whether this grid can label projector `p`'s blocks: blocks of at least
    /// one pixel, shifted by less than a block, every coordinate of the grid
    /// within `u32` and few enough labels for the Hamming code (26 bits).
    pub fn check(&self, p: ProjectorSize) -> Result<(), String> {
        let side = u64::from(p.width.max(p.height));
        let ok = self.block > 0
            && self.shift_x < self.block
            && self.shift_y < self.block
            && side + 2 * u64::from(self.block) <= u64::from(u32::MAX)
            && self.label_count(p) <= 1 << 26;
        if ok {
            Ok(())
        } else {
            Err(format!(
                "offset grid of {} pixel blocks shifted by ({}, {}) on a {}x{} projector",
                self.block, self.shift_x, self.shift_y, p.width, p.height
            ))
        }
    }

    pub fn label_count(&self, p: ProjectorSize) -> u64 {
        let (c, r) = self.dims(p);
        c as u64 * r as u64
    }

    /// The Hamming code that labels this grid's blocks.
    pub fn code(&self, p: ProjectorSize) -> HammingCode {
        HammingCode::for_labels(self.label_count(p))
    }

    /// Label of the block holding projector pixel (x, y), and the pixel's position in it.
    pub fn locate(&self, x: u32, y: u32, p: ProjectorSize) -> (u32, u32, u32) {
        let (cols, _) = self.dims(p);
        let (gx, gy) = (x + self.shift_x, y + self.shift_y);
        let label = (gy / self.block) * cols + gx / self.block;
        (label, gx % self.block, gy % self.block)
    }

    /// Projector pixel at position (u, v) of block `label`, if it is on the projector.
    pub fn pixel(&self, label: u32, u: u32, v: u32, p: ProjectorSize) -> Option<(u32, u32)> {
        let (cols, rows) = self.dims(p);
        let (bx, by) = (label % cols, label / cols);
        if by >= rows {
            return None;
        }
        let gx = bx * self.block + u;
        let gy = by * self.block + v;
        let x = gx.checked_sub(self.shift_x)?;
        let y = gy.checked_sub(self.shift_y)?;
        (x < p.width && y < p.height).then_some((x, y))
    }
}

/// What the projector shows in one frame.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Pattern {
    /// Every pixel dark: the black-level frame.
    Dark,
    /// Every pixel lit: the floodlit frame (the root block of the quad-tree).
    Flood,
    /// The listed blocks of a grid are lit, the rest dark.
    Blocks { grid: BlockGrid, ids: Vec<u32> },
    /// Fixed block scan, labelling: every block whose code word has bit `bit` set is lit.
    LabelBit { grid: OffsetGrid, bit: u32 },
    /// Fixed block scan, scanning: pixel (u, v) of every block is lit.
    ScanPosition { grid: OffsetGrid, u: u32, v: u32 },
}

impl Pattern {
    /// Whether the pattern can be shown on projector `p`: the blocks it lights
    /// exist (a pattern from the network or a user is checked before it is
    /// rasterised).
    pub fn check(&self, p: ProjectorSize) -> Result<(), String> {
        match self {
            Pattern::Blocks { grid, ids } => {
                grid.check(p)?;
                let n = grid.id_count(p);
                match ids.iter().find(|&&b| b as u64 >= n) {
                    Some(b) => Err(format!("block {b} of a grid of {n} blocks")),
                    None => Ok(()),
                }
            }
            Pattern::LabelBit { grid, bit } => {
                grid.check(p)?;
                if *bit >= 32 {
                    return Err(format!("label bit {bit} of 32-bit code words"));
                }
                Ok(())
            }
            Pattern::ScanPosition { grid, u, v } => {
                grid.check(p)?;
                if *u >= grid.block || *v >= grid.block {
                    return Err(format!(
                        "scan position ({u}, {v}) outside a block of {} pixels",
                        grid.block
                    ));
                }
                Ok(())
            }
            Pattern::Dark | Pattern::Flood => Ok(()),
        }
    }

    /// Writes the pattern into `out` (row-major, `p.pixels()` long): 1 lit, 0 dark.
    pub fn rasterize(&self, p: ProjectorSize, out: &mut [u8]) {
        assert_eq!(out.len(), p.pixels());
        let w = p.width as usize;
        match self {
            Pattern::Dark => out.fill(0),
            Pattern::Flood => out.fill(1),
            Pattern::Blocks { grid, ids } => {
                out.fill(0);
                for &id in ids {
                    let r = grid.rect(id, p);
                    for y in r.y0..r.y1 {
                        out[y as usize * w + r.x0 as usize..y as usize * w + r.x1 as usize].fill(1);
                    }
                }
            }
            Pattern::LabelBit { grid, bit } => {
                let code = grid.code(p);
                let mut cache: (u32, u8) = (u32::MAX, 0);
                for y in 0..p.height {
                    for x in 0..p.width {
                        let (label, _, _) = grid.locate(x, y, p);
                        if cache.0 != label {
                            cache = (label, ((code.encode(label) >> bit) & 1) as u8);
                        }
                        out[y as usize * w + x as usize] = cache.1;
                    }
                }
            }
            Pattern::ScanPosition { grid, u, v } => {
                out.fill(0);
                let (cols, rows) = grid.dims(p);
                for label in 0..cols * rows {
                    if let Some((x, y)) = grid.pixel(label, *u, *v, p) {
                        out[y as usize * w + x as usize] = 1;
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn offset_grid_locates_and_places_pixels_consistently() {
        let p = ProjectorSize::new(37, 21);
        for (sx, sy) in [(0, 0), (4, 0), (0, 4), (4, 4)] {
            let g = OffsetGrid {
                block: 8,
                shift_x: sx,
                shift_y: sy,
            };
            for y in 0..p.height {
                for x in 0..p.width {
                    let (label, u, v) = g.locate(x, y, p);
                    assert_eq!(g.pixel(label, u, v, p), Some((x, y)));
                }
            }
        }
    }

    /// Found by `fuzz/fuzz_targets/wire.rs`: a level plan from the network whose
    /// label-bit frames have offset grids of 0-pixel blocks (and shifts of a
    /// block or more) passed `check`, and rasterising them divided by zero.
    #[test]
    fn fuzz_regression_offset_grid_of_empty_blocks() {
        let bytes: &[u8] = &[
            0x24, 0x00, 0x00, 0x00, 0x03, 0x00, 0x01, 0x01, 0x06, 0x03, 0x08, 0x00, 0x00, 0x00,
            0x03, 0x24, 0x00, 0x00, 0x00, 0x03, 0x00, 0x01, 0x01, 0x06, 0x03, 0x08, 0x00, 0x00,
            0x00, 0x03, 0x08, 0x00, 0x00, 0x01, 0x03, 0x08, 0x00, 0x00, 0x05, 0x00,
        ];
        let msg: crate::wire::CoordinatorMessage =
            crate::wire::decode_framed("control message", bytes, crate::wire::MAX_CONTROL_MESSAGE)
                .unwrap();
        let crate::wire::CoordinatorMessage::Level(plan) = msg else {
            panic!("not a level plan: {msg:?}");
        };
        let p = ProjectorSize::new(37, 21);
        let mut refused = 0;
        for f in &plan.frames {
            match f.check(p) {
                Ok(()) => f.rasterize(p, &mut vec![0; p.pixels()]),
                Err(e) => {
                    assert!(e.contains("offset grid of"), "{e}");
                    refused += 1;
                }
            }
        }
        assert!(refused > 0, "{plan:?}");
    }

    #[test]
    fn degenerate_grids_are_refused() {
        let p = ProjectorSize::new(37, 21);
        let g = |block, shift_x, shift_y| OffsetGrid {
            block,
            shift_x,
            shift_y,
        };
        let bad = [
            Pattern::Blocks {
                grid: BlockGrid::Square { size: 0 },
                ids: vec![0],
            },
            Pattern::Blocks {
                grid: BlockGrid::Quad { level: 200 },
                ids: vec![],
            },
            Pattern::LabelBit {
                grid: g(0, 0, 0),
                bit: 0,
            },
            Pattern::LabelBit {
                grid: g(8, 8, 0),
                bit: 0,
            },
            Pattern::LabelBit {
                grid: g(u32::MAX, 1, 1),
                bit: 0,
            },
            Pattern::ScanPosition {
                grid: g(8, 4, 4),
                u: 8,
                v: 0,
            },
        ];
        for b in &bad {
            assert!(b.check(p).is_err(), "{b:?}");
        }
        let good = Pattern::ScanPosition {
            grid: g(8, 4, 4),
            u: 7,
            v: 7,
        };
        good.check(p).unwrap();
    }

    #[test]
    fn scan_positions_light_every_pixel_exactly_once_per_grid() {
        let p = ProjectorSize::new(20, 13);
        let g = OffsetGrid {
            block: 4,
            shift_x: 2,
            shift_y: 2,
        };
        let mut count = vec![0u32; p.pixels()];
        let mut r = vec![0u8; p.pixels()];
        for v in 0..4 {
            for u in 0..4 {
                Pattern::ScanPosition { grid: g, u, v }.rasterize(p, &mut r);
                for (c, &x) in count.iter_mut().zip(&r) {
                    *c += x as u32;
                }
            }
        }
        assert!(count.iter().all(|&c| c == 1));
    }
}

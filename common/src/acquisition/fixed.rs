//! Fixed block scan (Section 3.1): the projector is cut into `s x s` blocks; each
//! block's label is spelt out in Hamming-coded bits (one frame per bit, blocks
//! whose bit is set fully lit), then the `s^2` pixels of every block are scanned in
//! parallel. The whole scan is repeated on grids shifted by half a block
//! horizontally, vertically and diagonally; each camera pixel keeps the grid in
//! which its label read most clearly (it sits well inside one block there), so
//! light near block edges is not mislabelled.
//!
//! Assumes direct, local transport, as the paper says: diffuse inter-reflection
//! breaks the labels.

use super::{
    peak, LevelEntries, LevelOutput, LevelPlan, LevelSummary, NoiseFloor, PixelTracker, Planner,
    Rgb, TransportEntry,
};
use crate::geometry::{BlockGrid, ProjectorSize};
use crate::pattern::{OffsetGrid, Pattern};
use rayon::prelude::*;

/// The four grids: unshifted, half a block right, down, and diagonally.
pub fn offset_grids(block: u32) -> [OffsetGrid; 4] {
    let h = block / 2;
    [(0, 0), (h, 0), (0, h), (h, h)].map(|(shift_x, shift_y)| OffsetGrid {
        block,
        shift_x,
        shift_y,
    })
}

pub struct FixedBlockPlanner {
    projector: ProjectorSize,
    grids: [OffsetGrid; 4],
    next: usize,
}

impl FixedBlockPlanner {
    pub fn new(projector: ProjectorSize, block: u32) -> Self {
        FixedBlockPlanner {
            projector,
            grids: offset_grids(block),
            next: 0,
        }
    }
}

impl Planner for FixedBlockPlanner {
    fn next_level(&mut self, _summaries: &[LevelSummary]) -> Option<LevelPlan> {
        let grid = *self.grids.get(self.next)?;
        let index = self.next as u32;
        self.next += 1;
        let code = grid.code(self.projector);
        let mut frames: Vec<Pattern> = (0..code.code_bits())
            .map(|bit| Pattern::LabelBit { grid, bit })
            .collect();
        for v in 0..grid.block {
            for u in 0..grid.block {
                frames.push(Pattern::ScanPosition { grid, u, v });
            }
        }
        Some(LevelPlan {
            index,
            grid: BlockGrid::Square { size: 1 },
            frames,
            last: self.next == 4,
        })
    }
}

#[derive(serde::Serialize, serde::Deserialize)]
pub struct FixedBlockTracker {
    projector: ProjectorSize,
    pixels: usize,
    noise_floor: NoiseFloor,
    flood: Vec<f32>,
    grid: Option<OffsetGrid>,
    last: bool,
    bits: Vec<u32>,
    margin: Vec<f32>,
    scan: Vec<(u32, u16, Rgb)>,
    best_margin: Vec<f32>,
    best: Vec<Vec<(u32, Rgb)>>,
}

impl FixedBlockTracker {
    pub fn new(projector: ProjectorSize, pixels: usize, noise_floor: NoiseFloor) -> Self {
        FixedBlockTracker {
            projector,
            pixels,
            noise_floor,
            flood: Vec::new(),
            grid: None,
            last: false,
            bits: vec![0; pixels],
            margin: vec![f32::INFINITY; pixels],
            scan: Vec::new(),
            best_margin: vec![f32::NEG_INFINITY; pixels],
            best: vec![Vec::new(); pixels],
        }
    }
}

fn luminance(v: Rgb) -> f32 {
    v[0] + v[1] + v[2]
}

impl PixelTracker for FixedBlockTracker {
    fn save_state(&self) -> Vec<u8> {
        super::save(self)
    }
    fn load_state(&mut self, state: &[u8]) -> Result<(), String> {
        *self = super::load(state)?;
        Ok(())
    }

    fn calibrate(&mut self, flood: &[Rgb]) -> LevelOutput {
        assert_eq!(flood.len(), self.pixels);
        self.flood = flood.iter().map(|&v| luminance(v)).collect();
        LevelOutput {
            entries: None,
            summary: LevelSummary::default(),
        }
    }

    fn begin_level(&mut self, plan: &LevelPlan) {
        let grid = match plan.frames.first() {
            Some(Pattern::LabelBit { grid, .. }) => *grid,
            other => panic!("fixed-block level starts with {other:?}"),
        };
        self.grid = Some(grid);
        self.last = plan.last;
        self.bits.fill(0);
        self.margin.fill(f32::INFINITY);
        self.scan.clear();
    }

    fn observe(&mut self, frame: usize, image: Vec<Rgb>) {
        let grid = self.grid.expect("observe before begin_level");
        let code_bits = grid.code(self.projector).code_bits() as usize;
        if frame < code_bits {
            let flood = &self.flood;
            self.bits
                .par_iter_mut()
                .zip(self.margin.par_iter_mut())
                .enumerate()
                .for_each(|(k, (bits, margin))| {
                    if flood[k] <= 0.0 {
                        return;
                    }
                    let r = luminance(image[k]) / flood[k];
                    if r > 0.5 {
                        *bits |= 1 << frame;
                    }
                    *margin = margin.min((r - 0.5).abs());
                });
        } else {
            let pos = (frame - code_bits) as u16;
            let floor = &self.noise_floor;
            let found: Vec<(u32, u16, Rgb)> = image
                .par_iter()
                .enumerate()
                .filter(|&(k, v)| peak(*v) >= floor.at(k))
                .map(|(k, &v)| (k as u32, pos, v))
                .collect();
            self.scan.extend_from_slice(&found);
        }
    }

    fn end_level(&mut self) -> LevelOutput {
        let grid = self.grid.expect("end_level before begin_level");
        let p = self.projector;
        let code = grid.code(p);
        let labels = grid.label_count(p);
        self.scan.sort_by_key(|e| e.0);
        let mut i = 0;
        while i < self.scan.len() {
            let k = self.scan[i].0 as usize;
            let mut j = i;
            while j < self.scan.len() && self.scan[j].0 as usize == k {
                j += 1;
            }
            let (label, _) = code.decode(self.bits[k]);
            if (label as u64) < labels
                && self.flood[k] > self.noise_floor.at(k)
                && self.margin[k] > self.best_margin[k]
            {
                self.best_margin[k] = self.margin[k];
                self.best[k] = self.scan[i..j]
                    .iter()
                    .filter_map(|&(_, pos, v)| {
                        let (u, w) = (pos as u32 % grid.block, pos as u32 / grid.block);
                        grid.pixel(label, u, w, p)
                            .map(|(x, y)| (y * p.width + x, v))
                    })
                    .collect();
            }
            i = j;
        }
        self.scan.clear();
        let entries = if self.last {
            let mut entries = Vec::new();
            for (k, list) in self.best.iter_mut().enumerate() {
                for &(block, rgb) in list.iter() {
                    entries.push(TransportEntry {
                        block,
                        pixel: k as u32,
                        rgb,
                    });
                }
                *list = Vec::new();
            }
            Some(LevelEntries {
                grid: BlockGrid::Square { size: 1 },
                entries,
            })
        } else {
            None
        };
        LevelOutput {
            entries,
            summary: LevelSummary::default(),
        }
    }
}

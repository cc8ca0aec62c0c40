//! Brute-force scan (Section 2): one `s x s` square lit per frame, in raster order.
//! The reference every other scheme is measured against, and the only one that
//! works with a single-pixel camera (the paper's photo-resistor, Figure 4).

use super::{
    peak, LevelEntries, LevelOutput, LevelPlan, LevelSummary, NoiseFloor, PixelTracker, Planner,
    Rgb, TransportEntry,
};
use crate::geometry::{BlockGrid, ProjectorSize};
use crate::pattern::Pattern;
use rayon::prelude::*;

pub struct BruteForcePlanner {
    grid: BlockGrid,
    projector: ProjectorSize,
    done: bool,
}

impl BruteForcePlanner {
    pub fn new(projector: ProjectorSize, square: u32) -> Self {
        BruteForcePlanner {
            grid: BlockGrid::Square { size: square },
            projector,
            done: false,
        }
    }
}

impl Planner for BruteForcePlanner {
    fn next_level(&mut self, _summaries: &[LevelSummary]) -> Option<LevelPlan> {
        if std::mem::replace(&mut self.done, true) {
            return None;
        }
        let n = self.grid.id_count(self.projector) as u32;
        let frames = (0..n)
            .map(|id| Pattern::Blocks {
                grid: self.grid,
                ids: vec![id],
            })
            .collect();
        Some(LevelPlan {
            index: 0,
            grid: self.grid,
            frames,
            last: true,
        })
    }
}

#[derive(serde::Serialize, serde::Deserialize)]
pub struct BruteForceTracker {
    pixels: usize,
    noise_floor: NoiseFloor,
    grid: Option<BlockGrid>,
    frame_block: Vec<u32>,
    entries: Vec<TransportEntry>,
}

impl BruteForceTracker {
    pub fn new(pixels: usize, noise_floor: NoiseFloor) -> Self {
        BruteForceTracker {
            pixels,
            noise_floor,
            grid: None,
            frame_block: Vec::new(),
            entries: Vec::new(),
        }
    }
}

impl PixelTracker for BruteForceTracker {
    fn save_state(&self) -> Vec<u8> {
        super::save(self)
    }
    fn load_state(&mut self, state: &[u8]) -> Result<(), String> {
        *self = super::load(state)?;
        Ok(())
    }

    fn calibrate(&mut self, flood: &[Rgb]) -> LevelOutput {
        assert_eq!(flood.len(), self.pixels);
        LevelOutput {
            entries: None,
            summary: LevelSummary::default(),
        }
    }

    fn begin_level(&mut self, plan: &LevelPlan) {
        self.grid = Some(plan.grid);
        self.frame_block = plan
            .frames
            .iter()
            .map(|f| match f {
                Pattern::Blocks { ids, .. } if ids.len() == 1 => ids[0],
                other => panic!("brute-force frame lights {other:?}"),
            })
            .collect();
    }

    fn observe(&mut self, frame: usize, image: Vec<Rgb>) {
        let block = self.frame_block[frame];
        let floor = &self.noise_floor;
        let found: Vec<TransportEntry> = image
            .par_iter()
            .enumerate()
            .filter(|&(k, v)| peak(*v) >= floor.at(k))
            .map(|(k, &rgb)| TransportEntry {
                block,
                pixel: k as u32,
                rgb,
            })
            .collect();
        self.entries.extend_from_slice(&found);
    }

    fn end_level(&mut self) -> LevelOutput {
        let grid = self.grid.expect("end_level before begin_level");
        LevelOutput {
            entries: Some(LevelEntries {
                grid,
                entries: std::mem::take(&mut self.entries),
            }),
            summary: LevelSummary::default(),
        }
    }
}

//! The measured transport: per camera (or sub-view) and per level, a sparse
//! matrix `camera pixel x projector block` of RGB values in compressed sparse
//! column form (a column is one projector block: the camera image it lights).
//!
//! A stored value is the energy measured when the whole block was lit; the
//! per-projector-pixel transport is recovered by the reconstruction in
//! [`crate::relight`] (value over block area, interpolated to full resolution).
//! Never dense over pixels x blocks.

use crate::acquisition::{LevelEntries, Rgb};
use crate::geometry::{BlockGrid, ProjectorSize};
use serde::{Deserialize, Serialize};

/// One level of one camera's T, CSC over projector blocks.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct LevelMatrix {
    pub grid: Option<BlockGrid>,
    /// Block ids of the non-empty columns, increasing.
    pub blocks: Vec<u32>,
    /// `indptr[i]..indptr[i + 1]` are column `blocks[i]`'s entries.
    pub indptr: Vec<u64>,
    /// Camera pixel of each entry, increasing within a column.
    pub pixels: Vec<u32>,
    pub values: Vec<Rgb>,
}

impl LevelMatrix {
    pub fn from_entries(level: LevelEntries) -> LevelMatrix {
        let mut e = level.entries;
        e.sort_unstable_by_key(|x| ((x.block as u64) << 32) | x.pixel as u64);
        let mut m = LevelMatrix {
            grid: Some(level.grid),
            indptr: vec![0],
            ..Default::default()
        };
        for x in e {
            if m.blocks.last() != Some(&x.block) {
                if !m.blocks.is_empty() {
                    m.indptr.push(m.pixels.len() as u64);
                }
                m.blocks.push(x.block);
            } else if m.pixels.last() == Some(&x.pixel) {
                // The same (block, pixel) twice: the energies add.
                let v = m.values.last_mut().unwrap();
                for c in 0..3 {
                    v[c] += x.rgb[c];
                }
                continue;
            }
            m.pixels.push(x.pixel);
            m.values.push(x.rgb);
        }
        if !m.blocks.is_empty() {
            m.indptr.push(m.pixels.len() as u64);
        }
        m
    }

    pub fn grid(&self) -> BlockGrid {
        self.grid.expect("level matrix without a grid")
    }

    pub fn nnz(&self) -> usize {
        self.pixels.len()
    }

    pub fn column(&self, i: usize) -> (&[u32], &[Rgb]) {
        let (a, b) = (self.indptr[i] as usize, self.indptr[i + 1] as usize);
        (&self.pixels[a..b], &self.values[a..b])
    }

    /// Sum of all values per channel.
    pub fn energy(&self) -> [f64; 3] {
        let mut s = [0.0f64; 3];
        for v in &self.values {
            for c in 0..3 {
                s[c] += v[c] as f64;
            }
        }
        s
    }
}

/// One camera's measured T: its levels, coarse to fine.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct CameraTransport {
    pub width: u32,
    pub height: u32,
    pub levels: Vec<LevelMatrix>,
}

impl CameraTransport {
    pub fn new(width: u32, height: u32) -> Self {
        CameraTransport {
            width,
            height,
            levels: Vec::new(),
        }
    }

    pub fn pixels(&self) -> usize {
        self.width as usize * self.height as usize
    }

    pub fn push(&mut self, level: LevelEntries) {
        if !level.entries.is_empty() {
            self.levels.push(LevelMatrix::from_entries(level));
        }
    }

    pub fn nnz(&self) -> usize {
        self.levels.iter().map(|l| l.nnz()).sum()
    }

    pub fn energy(&self) -> [f64; 3] {
        let mut s = [0.0; 3];
        for l in &self.levels {
            let e = l.energy();
            for c in 0..3 {
                s[c] += e[c];
            }
        }
        s
    }

    /// Energy renormalisation (Section 3.4): scales each camera pixel's entries,
    /// per channel, so that they add up to the floodlit measurement, distributing
    /// the floodlit energy in proportion to each entry's share.
    pub fn renormalise(&mut self, flood: &[Rgb]) {
        let mut sums = vec![[0.0f64; 3]; self.pixels()];
        for l in &self.levels {
            for (k, v) in l.pixels.iter().zip(&l.values) {
                for c in 0..3 {
                    sums[*k as usize][c] += v[c] as f64;
                }
            }
        }
        let scale: Vec<[f32; 3]> = sums
            .iter()
            .zip(flood)
            .map(|(s, f)| {
                [0, 1, 2].map(|c| {
                    if s[c] > 0.0 && f[c] > 0.0 {
                        (f[c] as f64 / s[c]) as f32
                    } else {
                        1.0
                    }
                })
            })
            .collect();
        for l in &mut self.levels {
            for (k, v) in l.pixels.iter().zip(l.values.iter_mut()) {
                for c in 0..3 {
                    v[c] *= scale[*k as usize][c];
                }
            }
        }
    }
}

/// A whole capture's T: the projector and every camera.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Transport {
    pub projector: ProjectorSize,
    pub cameras: Vec<CameraTransport>,
}

impl Transport {
    pub fn nnz(&self) -> usize {
        self.cameras.iter().map(|c| c.nnz()).sum()
    }
}

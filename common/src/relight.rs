//! Relighting maths on the hierarchical representation: the dual image
//! `p'' = sum_c T_c^T c''_c` and primal relighting `c'_c = T_c p'`.
//!
//! Reconstruction (Section 3.3): level `L`'s block vector is divided by block
//! area (energy per projector pixel) and resized to projector resolution by `f`,
//! bicubic interpolation (Keys, a = -1/2) between block centres by default; the
//! levels are summed. Primal relighting applies the adjoint of the same `f` to the
//! pattern, so primal and dual use one and the same full-resolution T. Square
//! grids (brute force, fixed blocks) use box reconstruction: every pixel of a
//! square shares its value, as in the paper's Figure 4. Parallel over columns.

use crate::acquisition::Rgb;
use crate::geometry::{BlockGrid, ProjectorSize};
use crate::transport::{CameraTransport, LevelMatrix, Transport};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// How coarse levels are resized to projector resolution.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Reconstruction {
    #[default]
    Bicubic,
    Box,
}

/// One axis of a level's reconstruction: the non-empty block columns (or rows),
/// and for each projector pixel along the axis, its taps into them.
#[derive(Clone, Debug)]
struct Axis {
    /// Compact index of grid index `i`, or `u32::MAX` for an empty one.
    compact: Vec<u32>,
    /// Width in pixels of each compact block.
    width: Vec<u32>,
    /// Per pixel: up to four (compact block, weight) taps.
    taps: Vec<[(u32, f32); 4]>,
}

fn keys(t: f32) -> f32 {
    let t = t.abs();
    if t < 1.0 {
        1.5 * t * t * t - 2.5 * t * t + 1.0
    } else if t < 2.0 {
        -0.5 * t * t * t + 2.5 * t * t - 4.0 * t + 2.0
    } else {
        0.0
    }
}

impl Axis {
    fn new(grid: BlockGrid, n: u32, recon: Reconstruction) -> Axis {
        let (cols, _) = grid.dims(ProjectorSize::new(n, n));
        let mut compact = vec![u32::MAX; cols as usize];
        let mut spans = Vec::new();
        for i in 0..cols {
            let (a, b) = grid.span(i, n);
            if b > a {
                compact[i as usize] = spans.len() as u32;
                spans.push((a, b));
            }
        }
        let m = spans.len();
        let centre = |c: usize| (spans[c].0 + spans[c].1) as f32 / 2.0;
        let boxed = matches!(grid, BlockGrid::Square { .. }) || recon == Reconstruction::Box;
        let mut taps = Vec::with_capacity(n as usize);
        let mut c = 0usize;
        for x in 0..n {
            while spans[c].1 <= x {
                c += 1;
            }
            if boxed || m == 1 {
                taps.push([(c as u32, 1.0), (0, 0.0), (0, 0.0), (0, 0.0)]);
                continue;
            }
            // Position of the pixel centre in block-index space.
            let xc = x as f32 + 0.5;
            let t = if xc >= centre(c) {
                if c + 1 < m {
                    c as f32 + (xc - centre(c)) / (centre(c + 1) - centre(c))
                } else {
                    c as f32 + (xc - centre(c)) / (spans[c].1 - spans[c].0) as f32
                }
            } else if c > 0 {
                c as f32 - (centre(c) - xc) / (centre(c) - centre(c - 1))
            } else {
                c as f32 - (centre(c) - xc) / (spans[c].1 - spans[c].0) as f32
            };
            let base = t.floor() as i64;
            let mut tap = [(0u32, 0.0f32); 4];
            for (i, slot) in tap.iter_mut().enumerate() {
                let node = base - 1 + i as i64;
                let w = keys(t - node as f32);
                *slot = (node.clamp(0, m as i64 - 1) as u32, w);
            }
            taps.push(tap);
        }
        Axis {
            compact,
            width: spans.iter().map(|s| s.1 - s.0).collect(),
            taps,
        }
    }

    fn len(&self) -> usize {
        self.width.len()
    }
}

/// The reconstruction operator `f` of one level.
#[derive(Clone, Debug)]
pub struct LevelBasis {
    x: Axis,
    y: Axis,
    cols: u32,
}

impl LevelBasis {
    pub fn new(grid: BlockGrid, p: ProjectorSize, recon: Reconstruction) -> Self {
        let (cols, _) = grid.dims(p);
        LevelBasis {
            x: Axis::new(grid, p.width, recon),
            y: Axis::new(grid, p.height, recon),
            cols,
        }
    }

    /// Compact (x, y) of a block id.
    fn cell(&self, id: u32) -> (usize, usize) {
        let (bx, by) = (id % self.cols, id / self.cols);
        (
            self.x.compact[bx as usize] as usize,
            self.y.compact[by as usize] as usize,
        )
    }

    fn area(&self, cx: usize, cy: usize) -> f32 {
        (self.x.width[cx] * self.y.width[cy]) as f32
    }

    /// Adds `f(block energies / area)` to `out` (projector raster).
    fn upsample_add(&self, grid_vals: &[Rgb], p: ProjectorSize, out: &mut [Rgb]) {
        let (nx, ny) = (self.x.len(), self.y.len());
        let density: Vec<Rgb> = (0..nx * ny)
            .map(|i| {
                let a = self.area(i % nx, i / nx);
                grid_vals[i].map(|v| v / a)
            })
            .collect();
        // Along x: rows of blocks to rows of pixels.
        let w = p.width as usize;
        let mut tmp = vec![[0.0f32; 3]; ny * w];
        tmp.par_chunks_mut(w).enumerate().for_each(|(cy, row)| {
            for (x, o) in row.iter_mut().enumerate() {
                let mut s = [0.0f32; 3];
                for &(c, wt) in &self.x.taps[x] {
                    if wt != 0.0 {
                        let d = density[cy * nx + c as usize];
                        for ch in 0..3 {
                            s[ch] += wt * d[ch];
                        }
                    }
                }
                *o = s;
            }
        });
        out.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
            for &(c, wt) in &self.y.taps[y] {
                if wt == 0.0 {
                    continue;
                }
                let src = &tmp[c as usize * w..(c as usize + 1) * w];
                for (o, s) in row.iter_mut().zip(src) {
                    for ch in 0..3 {
                        o[ch] += wt * s[ch];
                    }
                }
            }
        });
    }

    /// The adjoint: `f^T pattern / area`, per compact block.
    fn downsample(&self, pattern: &[Rgb], p: ProjectorSize) -> Vec<Rgb> {
        let (nx, ny) = (self.x.len(), self.y.len());
        let w = p.width as usize;
        // Along y first: pixel rows to block rows.
        let tmp: Vec<Vec<Rgb>> = (0..ny)
            .into_par_iter()
            .map(|cy| {
                let mut acc = vec![[0.0f32; 3]; w];
                for (y, taps) in self.y.taps.iter().enumerate() {
                    for &(c, wt) in taps {
                        if c as usize == cy && wt != 0.0 {
                            for (a, s) in acc.iter_mut().zip(&pattern[y * w..(y + 1) * w]) {
                                for ch in 0..3 {
                                    a[ch] += wt * s[ch];
                                }
                            }
                        }
                    }
                }
                acc
            })
            .collect();
        let mut out = vec![[0.0f32; 3]; nx * ny];
        out.par_chunks_mut(nx).enumerate().for_each(|(cy, row)| {
            for (x, taps) in self.x.taps.iter().enumerate() {
                for &(c, wt) in taps {
                    if wt != 0.0 {
                        for ch in 0..3 {
                            row[c as usize][ch] += wt * tmp[cy][x][ch];
                        }
                    }
                }
            }
            for (cx, v) in row.iter_mut().enumerate() {
                let a = self.area(cx, cy);
                *v = v.map(|x| x / a);
            }
        });
        out
    }
}

/// Adds camera `cam`'s dual image under light `light` (one value per camera pixel) to `out`.
pub fn add_dual(
    cam: &CameraTransport,
    light: &[Rgb],
    p: ProjectorSize,
    recon: Reconstruction,
    out: &mut [Rgb],
) {
    GridSums::of(&[(cam, light)], p, recon).upsample_add(p, out);
}

/// Block sums `T^T light` per level grid, summed over cameras before the one
/// reconstruction per grid (it is linear, and it costs more than reading T).
struct GridSums {
    grids: Vec<(BlockGrid, LevelBasis, Vec<Rgb>)>,
}

/// Entries a task of [`GridSums::of`] reads, about (a level's blocks are cut
/// into runs of this many; tasks are whole runs).
const RUN_ENTRIES: usize = 1 << 15;

impl GridSums {
    /// Every camera's levels under its light, in one parallel pass over all
    /// of them: runs of blocks, a level's cut where it is large, are summed
    /// straight into per-task sums of every grid, which are then added up
    /// (a pass per level with a sequential scatter cost more than reading T
    /// on small levels: 16 cameras of 7 levels are 112 of them).
    fn of(cams: &[(&CameraTransport, &[Rgb])], p: ProjectorSize, recon: Reconstruction) -> Self {
        let mut grids: Vec<(BlockGrid, LevelBasis, Vec<Rgb>)> = Vec::new();
        // A task: (camera, level, blocks, grid), in the order of the cameras' levels.
        let mut runs: Vec<(usize, usize, std::ops::Range<usize>, usize)> = Vec::new();
        for (c, (cam, light)) in cams.iter().enumerate() {
            assert_eq!(light.len(), cam.pixels());
            for (l, level) in cam.levels.iter().enumerate() {
                let g = level.grid();
                let gi = match grids.iter().position(|(grid, _, _)| *grid == g) {
                    Some(i) => i,
                    None => {
                        let basis = LevelBasis::new(g, p, recon);
                        let n = basis.x.len() * basis.y.len();
                        grids.push((g, basis, vec![[0.0f32; 3]; n]));
                        grids.len() - 1
                    }
                };
                let mut start = 0;
                while start < level.blocks.len() {
                    let target = level.indptr[start] as usize + RUN_ENTRIES;
                    let end = level.indptr[start + 1..]
                        .partition_point(|&e| (e as usize) < target)
                        .max(1)
                        + start;
                    let end = end.min(level.blocks.len());
                    runs.push((c, l, start..end, gi));
                    start = end;
                }
            }
        }
        // Per grid, each block id's compact cell ([`LevelBasis::cell`] once
        // per id, not per block and camera; `u32::MAX`: an empty row or column).
        let cells: Vec<Vec<u32>> = grids
            .iter()
            .map(|(g, basis, _)| {
                let nx = basis.x.len();
                (0..g.id_count(p) as u32)
                    .map(|id| match basis.cell(id) {
                        (cx, cy) if cx < nx && cy < basis.y.len() => (cy * nx + cx) as u32,
                        _ => u32::MAX,
                    })
                    .collect()
            })
            .collect();
        let sizes: Vec<usize> = grids.iter().map(|(_, _, v)| v.len()).collect();
        let sums = runs
            .par_iter()
            .fold(
                || vec![Vec::new(); sizes.len()],
                |mut acc: Vec<Vec<Rgb>>, (c, l, blocks, gi)| {
                    let (cam, light) = cams[*c];
                    let level = &cam.levels[*l];
                    let out = &mut acc[*gi];
                    if out.is_empty() {
                        out.resize(sizes[*gi], [0.0; 3]);
                    }
                    let cell = &cells[*gi];
                    for i in blocks.clone() {
                        let (pix, v) = level.column(i);
                        let mut s = [0.0f32; 3];
                        for (&k, v) in pix.iter().zip(v) {
                            let l = light[k as usize];
                            for ch in 0..3 {
                                s[ch] += v[ch] * l[ch];
                            }
                        }
                        let o = &mut out[cell[level.blocks[i] as usize] as usize];
                        for ch in 0..3 {
                            o[ch] += s[ch];
                        }
                    }
                    acc
                },
            )
            .reduce(
                || vec![Vec::new(); sizes.len()],
                |mut a, b| {
                    for (x, y) in a.iter_mut().zip(b) {
                        if x.is_empty() {
                            *x = y;
                        } else {
                            for (u, w) in x.iter_mut().zip(&y) {
                                for ch in 0..3 {
                                    u[ch] += w[ch];
                                }
                            }
                        }
                    }
                    a
                },
            );
        for ((_, _, vals), s) in grids.iter_mut().zip(sums) {
            if !s.is_empty() {
                *vals = s;
            }
        }
        GridSums { grids }
    }

    fn upsample_add(&self, p: ProjectorSize, out: &mut [Rgb]) {
        for (_, basis, vals) in &self.grids {
            basis.upsample_add(vals, p, out);
        }
    }
}

/// The dual image `sum_c T_c^T light_c`; `lights[c] = None` leaves camera `c` dark.
pub fn dual_image(t: &Transport, lights: &[Option<&[Rgb]>], recon: Reconstruction) -> Vec<Rgb> {
    let cams: Vec<(&CameraTransport, &[Rgb])> = t
        .cameras
        .iter()
        .zip(lights)
        .filter_map(|(cam, light)| light.map(|l| (cam, l)))
        .collect();
    let mut out = vec![[0.0f32; 3]; t.projector.pixels()];
    GridSums::of(&cams, t.projector, recon).upsample_add(t.projector, &mut out);
    out
}

/// The dual image with every camera a uniform white light (`c'' = 1`).
pub fn dual_of_ones(t: &Transport, recon: Reconstruction) -> Vec<Rgb> {
    let ones: Vec<Vec<Rgb>> = t
        .cameras
        .iter()
        .map(|c| vec![[1.0; 3]; c.pixels()])
        .collect();
    let lights: Vec<Option<&[Rgb]>> = ones.iter().map(|v| Some(&v[..])).collect();
    dual_image(t, &lights, recon)
}

/// Primal relighting `T p` of one camera for an RGB projector pattern.
pub fn primal(
    cam: &CameraTransport,
    pattern: &[Rgb],
    p: ProjectorSize,
    recon: Reconstruction,
) -> Vec<Rgb> {
    assert_eq!(pattern.len(), p.pixels());
    let mut out = vec![[0.0f32; 3]; cam.pixels()];
    for level in &cam.levels {
        add_primal_level(level, pattern, p, recon, &mut out);
    }
    out
}

fn add_primal_level(
    level: &LevelMatrix,
    pattern: &[Rgb],
    p: ProjectorSize,
    recon: Reconstruction,
    out: &mut [Rgb],
) {
    let basis = LevelBasis::new(level.grid(), p, recon);
    let q = basis.downsample(pattern, p);
    let n = out.len();
    let chunk = (level.blocks.len() / (rayon::current_num_threads() * 4)).max(256);
    let add = (0..level.blocks.len())
        .into_par_iter()
        .step_by(chunk)
        .fold(
            || vec![[0.0f32; 3]; n],
            |mut acc, start| {
                for i in start..(start + chunk).min(level.blocks.len()) {
                    let (cx, cy) = basis.cell(level.blocks[i]);
                    let qv = q[cy * basis.x.len() + cx];
                    let (pix, vals) = level.column(i);
                    for (&k, v) in pix.iter().zip(vals) {
                        let o = &mut acc[k as usize];
                        for ch in 0..3 {
                            o[ch] += v[ch] * qv[ch];
                        }
                    }
                }
                acc
            },
        )
        .reduce(
            || vec![[0.0f32; 3]; n],
            |mut a, b| {
                for (x, y) in a.iter_mut().zip(&b) {
                    for ch in 0..3 {
                        x[ch] += y[ch];
                    }
                }
                a
            },
        );
    for (o, a) in out.iter_mut().zip(&add) {
        for ch in 0..3 {
            o[ch] += a[ch];
        }
    }
}

/// `||a - b|| / ||b||` over all values and channels.
pub fn rel_rmse(a: &[Rgb], b: &[Rgb]) -> f64 {
    let (mut num, mut den) = (0.0f64, 0.0f64);
    for (x, y) in a.iter().zip(b) {
        for c in 0..3 {
            num += ((x[c] - y[c]) as f64).powi(2);
            den += (y[c] as f64).powi(2);
        }
    }
    if den == 0.0 {
        if num == 0.0 {
            0.0
        } else {
            f64::INFINITY
        }
    } else {
        (num / den).sqrt()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::acquisition::{LevelEntries, TransportEntry};

    /// Primal and dual use the same matrix: `c . (T p) == (T^T c) . p`.
    #[test]
    fn primal_and_dual_are_adjoint_for_every_grid() {
        let p = ProjectorSize::new(13, 9);
        let mut cam = CameraTransport::new(3, 2);
        let grids = [
            BlockGrid::Quad { level: 0 },
            BlockGrid::Quad { level: 2 },
            BlockGrid::Quad { level: 4 },
            BlockGrid::Square { size: 3 },
        ];
        for (g, grid) in grids.iter().enumerate() {
            let n = grid.id_count(p) as u32;
            let entries = (0..n)
                .filter(|&id| !grid.rect(id, p).is_empty())
                .map(|id| TransportEntry {
                    block: id,
                    pixel: (id + g as u32) % 6,
                    rgb: [1.0 + id as f32, 0.5, 0.25 * g as f32],
                })
                .collect();
            cam.push(LevelEntries {
                grid: *grid,
                entries,
            });
        }
        let pattern: Vec<Rgb> = (0..p.pixels())
            .map(|i| [(i % 7) as f32, (i % 3) as f32, 1.0])
            .collect();
        let light: Vec<Rgb> = (0..6)
            .map(|i| [i as f32 + 1.0, 2.0, (i % 2) as f32])
            .collect();
        for recon in [Reconstruction::Bicubic, Reconstruction::Box] {
            let c = primal(&cam, &pattern, p, recon);
            let mut d = vec![[0.0; 3]; p.pixels()];
            add_dual(&cam, &light, p, recon, &mut d);
            for ch in 0..3 {
                let lhs: f64 = c
                    .iter()
                    .zip(&light)
                    .map(|(a, b)| (a[ch] * b[ch]) as f64)
                    .sum();
                let rhs: f64 = d
                    .iter()
                    .zip(&pattern)
                    .map(|(a, b)| (a[ch] * b[ch]) as f64)
                    .sum();
                assert!(
                    (lhs - rhs).abs() < 1e-3 * lhs.abs().max(1.0),
                    "{recon:?}: {lhs} vs {rhs}"
                );
            }
        }
    }

    /// The one pass over every camera's levels (runs of blocks, summed into
    /// per-task grids) equals the dual image summed entry by entry, one
    /// camera and level at a time: grids shared between cameras and not, a
    /// level long enough to be cut into runs, a camera left dark.
    #[test]
    fn a_dual_image_is_every_cameras_levels_summed_entry_by_entry() {
        let p = ProjectorSize::new(40, 30);
        let mut seed = 0x9e37_79b9_7f4a_7c15u64;
        let mut next = move || {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            seed
        };
        let grid_sets: [&[BlockGrid]; 4] = [
            &[BlockGrid::Quad { level: 1 }, BlockGrid::Quad { level: 5 }],
            &[BlockGrid::Quad { level: 3 }, BlockGrid::Square { size: 4 }],
            &[BlockGrid::Quad { level: 5 }, BlockGrid::Quad { level: 6 }],
            &[BlockGrid::Square { size: 4 }],
        ];
        let (w, h) = (30u32, 20u32);
        let mut t = Transport {
            projector: p,
            cameras: Vec::new(),
        };
        for grids in grid_sets {
            let mut cam = CameraTransport::new(w, h);
            for grid in grids {
                // Level 6 of 40x30 has 1200 blocks, 4 in 5 of them with 200
                // entries each here: several runs.
                let per_block = if *grid == (BlockGrid::Quad { level: 6 }) {
                    200
                } else {
                    3
                };
                let mut entries = Vec::new();
                for id in 0..grid.id_count(p) as u32 {
                    if grid.rect(id, p).is_empty() || next() % 5 == 0 {
                        continue;
                    }
                    for k in 0..per_block {
                        entries.push(TransportEntry {
                            block: id,
                            pixel: ((next() as u32) % (w * h / per_block)) * per_block + k,
                            rgb: [0, 1, 2].map(|_| (next() % 1000) as f32 / 1000.0),
                        });
                    }
                }
                cam.push(LevelEntries {
                    grid: *grid,
                    entries,
                });
            }
            t.cameras.push(cam);
        }
        assert!(t.cameras[2].levels[1].pixels.len() > 2 * RUN_ENTRIES);
        let lights: Vec<Vec<Rgb>> = (0..t.cameras.len())
            .map(|_| {
                (0..w * h)
                    .map(|_| [0, 1, 2].map(|_| (next() % 100) as f32 / 10.0))
                    .collect()
            })
            .collect();
        let on: Vec<Option<&[Rgb]>> = lights
            .iter()
            .enumerate()
            .map(|(c, l)| (c != 1).then_some(&l[..]))
            .collect();
        for recon in [Reconstruction::Bicubic, Reconstruction::Box] {
            let got = dual_image(&t, &on, recon);
            let mut want = vec![[0.0f32; 3]; p.pixels()];
            for (cam, light) in t.cameras.iter().zip(&on) {
                let Some(light) = light else { continue };
                for level in &cam.levels {
                    let basis = LevelBasis::new(level.grid(), p, recon);
                    let mut sums = vec![[0.0f32; 3]; basis.x.len() * basis.y.len()];
                    for (i, &id) in level.blocks.iter().enumerate() {
                        let (cx, cy) = basis.cell(id);
                        let (pix, vals) = level.column(i);
                        for (&k, v) in pix.iter().zip(vals) {
                            for ch in 0..3 {
                                sums[cy * basis.x.len() + cx][ch] += v[ch] * light[k as usize][ch];
                            }
                        }
                    }
                    basis.upsample_add(&sums, p, &mut want);
                }
            }
            let err = rel_rmse(&got, &want);
            assert!(err < 1e-5, "{recon:?}: {err}");
            assert!(want.iter().any(|v| v[0] > 1.0));
        }
    }

    /// A block's energy spreads over its area: a uniform pattern sees the whole energy.
    #[test]
    fn reconstruction_preserves_a_uniform_field() {
        let p = ProjectorSize::new(32, 24);
        for level in 0..=5u8 {
            let grid = BlockGrid::Quad { level };
            let entries: Vec<TransportEntry> = (0..grid.id_count(p) as u32)
                .filter_map(|id| {
                    let a = grid.rect(id, p).area();
                    (a > 0).then_some(TransportEntry {
                        block: id,
                        pixel: 0,
                        rgb: [a as f32; 3],
                    })
                })
                .collect();
            let mut cam = CameraTransport::new(1, 1);
            cam.push(LevelEntries { grid, entries });
            let mut d = vec![[0.0; 3]; p.pixels()];
            add_dual(&cam, &[[1.0; 3]], p, Reconstruction::Bicubic, &mut d);
            assert!(d.iter().all(|v| (v[0] - 1.0).abs() < 1e-4), "level {level}");
        }
    }
}

//! Projector block geometry: the quad-tree of projector blocks and the square grids
//! of the brute-force scan.
//!
//! A block is named by its level and an id; this module turns names into pixel
//! rectangles and back. It must never allocate per pixel of the projector: the
//! planner and tracker call it in their inner loops.
//!
//! The quad-tree works for any projector size, powers of two or not. At level `L`
//! the projector is cut into a `2^L x 2^L` grid whose column `bx` spans
//! `[floor(bx * w / 2^L), floor((bx + 1) * w / 2^L))`; the children of `bx` at
//! `L + 1` are `2 bx` and `2 bx + 1`, which split that span exactly (the floors
//! nest). Where `2^L > w` some columns are empty; they are never lit nor stored.
//! The finest level is `ceil(log2(max(w, h)))`, where every block is one pixel.

use serde::{Deserialize, Serialize};

/// A projector size in pixels.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct ProjectorSize {
    pub width: u32,
    pub height: u32,
}

impl ProjectorSize {
    pub fn new(width: u32, height: u32) -> Self {
        assert!(width > 0 && height > 0, "projector size must be positive");
        ProjectorSize { width, height }
    }

    pub fn pixels(&self) -> usize {
        self.width as usize * self.height as usize
    }

    /// The finest quad-tree level, at which every block is a single projector pixel.
    pub fn finest_level(&self) -> u8 {
        let m = self.width.max(self.height);
        (32 - (m - 1).leading_zeros()) as u8
    }
}

/// A half-open pixel rectangle `[x0, x1) x [y0, y1)` on the projector.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Rect {
    pub x0: u32,
    pub y0: u32,
    pub x1: u32,
    pub y1: u32,
}

impl Rect {
    pub fn width(&self) -> u32 {
        self.x1 - self.x0
    }
    pub fn height(&self) -> u32 {
        self.y1 - self.y0
    }
    pub fn area(&self) -> u64 {
        self.width() as u64 * self.height() as u64
    }
    pub fn is_empty(&self) -> bool {
        self.x1 <= self.x0 || self.y1 <= self.y0
    }
    pub fn contains(&self, x: u32, y: u32) -> bool {
        x >= self.x0 && x < self.x1 && y >= self.y0 && y < self.y1
    }
}

/// How a level cuts the projector into blocks.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BlockGrid {
    /// Quad-tree level `level`: a `2^level x 2^level` grid (ids `by * 2^level + bx`).
    Quad { level: u8 },
    /// Squares of `size x size` pixels in raster order (ids `sy * cols + sx`), the
    /// last row and column clipped to the projector. `size = 1` is pixel resolution.
    Square { size: u32 },
}

impl BlockGrid {
    /// Number of block columns and rows of this grid (including empty quad blocks).
    pub fn dims(&self, p: ProjectorSize) -> (u32, u32) {
        match *self {
            BlockGrid::Quad { level } => (1 << level, 1 << level),
            BlockGrid::Square { size } => (p.width.div_ceil(size), p.height.div_ceil(size)),
        }
    }

    /// Whether this grid can cut projector `p` into blocks: quad levels up to
    /// the projector's finest, squares of at least one pixel. A grid from the
    /// network or from a file is checked before [`Self::dims`] and the rest
    /// are used with it (they divide by the size and shift by the level).
    pub fn check(&self, p: ProjectorSize) -> Result<(), String> {
        if p.width == 0 || p.height == 0 {
            return Err(format!("a grid of a {}x{} projector", p.width, p.height));
        }
        // Level 32 would need a wider block count than u32 (a projector side over 2^31).
        let finest = p.finest_level().min(31);
        match *self {
            BlockGrid::Quad { level } if level > finest => Err(format!(
                "quad level {level}; the projector's finest is {finest}"
            )),
            BlockGrid::Square { size: 0 } => Err("squares of size 0".into()),
            _ => Ok(()),
        }
    }

    /// Number of block ids this grid names (an upper bound on its non-empty blocks).
    pub fn id_count(&self, p: ProjectorSize) -> u64 {
        let (c, r) = self.dims(p);
        c as u64 * r as u64
    }

    /// Pixel span `[a, b)` of block column/row `i` along an axis of `n` pixels.
    pub fn span(&self, i: u32, n: u32) -> (u32, u32) {
        match *self {
            BlockGrid::Quad { level } => {
                let a = ((i as u64 * n as u64) >> level) as u32;
                let b = (((i as u64 + 1) * n as u64) >> level) as u32;
                (a, b)
            }
            BlockGrid::Square { size } => {
                let a = (i * size).min(n);
                (a, ((i + 1) * size).min(n))
            }
        }
    }

    /// The block column/row holding pixel `x` along an axis of `n` pixels.
    pub fn index_of(&self, x: u32, n: u32) -> u32 {
        match *self {
            BlockGrid::Quad { level } => {
                // Largest i with floor(i n / 2^L) <= x, i.e. i n < (x + 1) 2^L.
                let num = ((x as u64 + 1) << level) - 1;
                (num / n as u64) as u32
            }
            BlockGrid::Square { size } => x / size,
        }
    }

    pub fn rect(&self, id: u32, p: ProjectorSize) -> Rect {
        let (cols, _) = self.dims(p);
        let (bx, by) = (id % cols, id / cols);
        let (x0, x1) = self.span(bx, p.width);
        let (y0, y1) = self.span(by, p.height);
        Rect { x0, y0, x1, y1 }
    }

    pub fn block_of_pixel(&self, x: u32, y: u32, p: ProjectorSize) -> u32 {
        let (cols, _) = self.dims(p);
        self.index_of(y, p.height) * cols + self.index_of(x, p.width)
    }
}

/// Quad-tree helpers on ids at a given level.
pub mod quad {
    use super::*;

    /// The non-empty children of block `id` at `level`, as ids at `level + 1`.
    pub fn children(level: u8, id: u32, p: ProjectorSize, out: &mut Vec<u32>) {
        let cols = 1u32 << level;
        let (bx, by) = (id % cols, id / cols);
        let child = BlockGrid::Quad { level: level + 1 };
        let ccols = cols << 1;
        for dy in 0..2 {
            for dx in 0..2 {
                let cid = (2 * by + dy) * ccols + 2 * bx + dx;
                if !child.rect(cid, p).is_empty() {
                    out.push(cid);
                }
            }
        }
    }

    /// The parent (at `level - 1`) of block `id` at `level`.
    pub fn parent(level: u8, id: u32) -> u32 {
        let cols = 1u32 << level;
        let (bx, by) = (id % cols, id / cols);
        (by / 2) * (cols / 2) + bx / 2
    }

    /// The ancestor at `at_level` of block `id` at `level` (`at_level <= level`).
    pub fn ancestor(level: u8, id: u32, at_level: u8) -> u32 {
        let cols = 1u32 << level;
        let (bx, by) = (id % cols, id / cols);
        let s = level - at_level;
        (by >> s) * (1u32 << at_level) + (bx >> s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn finest_level_reaches_single_pixels() {
        for &(w, h) in &[(1, 1), (8, 8), (32, 24), (1024, 768), (3, 5), (1, 7)] {
            let p = ProjectorSize::new(w, h);
            let g = BlockGrid::Quad {
                level: p.finest_level(),
            };
            let mut seen = 0u64;
            for id in 0..g.id_count(p) as u32 {
                let r = g.rect(id, p);
                assert!(r.area() <= 1, "{w}x{h}: block {id} has area {}", r.area());
                seen += r.area();
            }
            assert_eq!(seen, p.pixels() as u64);
        }
    }

    #[test]
    fn children_tile_their_parent_and_pixels_map_back() {
        for &(w, h) in &[(8, 8), (32, 24), (13, 7), (1024, 768)] {
            let p = ProjectorSize::new(w, h);
            for level in 0..p.finest_level().min(6) {
                let g = BlockGrid::Quad { level };
                for id in 0..g.id_count(p) as u32 {
                    let r = g.rect(id, p);
                    if r.is_empty() {
                        continue;
                    }
                    let mut kids = Vec::new();
                    quad::children(level, id, p, &mut kids);
                    let area: u64 = kids
                        .iter()
                        .map(|&c| BlockGrid::Quad { level: level + 1 }.rect(c, p).area())
                        .sum();
                    assert_eq!(area, r.area());
                    for &c in &kids {
                        assert_eq!(quad::parent(level + 1, c), id);
                    }
                    assert_eq!(g.block_of_pixel(r.x0, r.y0, p), id);
                    assert_eq!(g.block_of_pixel(r.x1 - 1, r.y1 - 1, p), id);
                }
            }
        }
    }

    #[test]
    fn square_grid_clips_at_the_edges() {
        let p = ProjectorSize::new(10, 7);
        let g = BlockGrid::Square { size: 3 };
        assert_eq!(g.dims(p), (4, 3));
        assert_eq!(
            g.rect(3, p),
            Rect {
                x0: 9,
                y0: 0,
                x1: 10,
                y1: 3
            }
        );
        assert_eq!(
            g.rect(11, p),
            Rect {
                x0: 9,
                y0: 6,
                x1: 10,
                y1: 7
            }
        );
        assert_eq!(g.block_of_pixel(9, 6, p), 11);
    }
}

//! The acquisition schemes of the paper as deterministic state machines.
//!
//! Each scheme is a [`Planner`] (one per capture, coordinator side: which blocks
//! each frame lights) and a [`PixelTracker`] per camera or sub-view (agent side:
//! turns each frame's HDR measurement into T entries and a level summary). They
//! talk only through [`LevelPlan`] and [`LevelSummary`] values, so the same code
//! runs in one process or across the network. Nothing here does I/O, spawns
//! threads of its own (rayon's pool aside), or reads a clock.
//!
//! A capture goes: dark frame, floodlit frame ([`PixelTracker::calibrate`]), then
//! levels until [`Planner::next_level`] returns `None`:
//!
//! ```text
//!   summaries = [tracker.calibrate(flood).summary for each camera]
//!   while let Some(plan) = planner.next_level(&summaries) {
//!       for tracker: tracker.begin_level(&plan)
//!       for (i, frame) in plan.frames: show frame; tracker.observe(i, hdr_image)
//!       summaries = [tracker.end_level().summary ...]   // entries go to the store
//!   }
//! ```

mod adaptive;
mod brute;
mod fixed;

pub use adaptive::{AdaptivePlanner, AdaptiveTracker, StoreRule};
pub use brute::{BruteForcePlanner, BruteForceTracker};
pub use fixed::{FixedBlockPlanner, FixedBlockTracker};

use crate::colouring::Colouring;
use crate::geometry::{BlockGrid, ProjectorSize};
use crate::pattern::Pattern;
use serde::{Deserialize, Serialize};

/// A radiometric RGB value (dark subtracted, exposure and gain divided out).
pub type Rgb = [f32; 3];

/// The noise floor a tracker holds a camera's measurements to (radiometric
/// units, a measurement's peak channel): below it a value is noise.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum NoiseFloor {
    /// One floor for every pixel.
    Uniform(f32),
    /// A floor per pixel ([`crate::hdr::DarkReference::pixel_floors`]): the
    /// projector's black reaches pixels unequally, and its shot noise with it.
    PerPixel(Vec<f32>),
}

impl NoiseFloor {
    /// Pixel `k`'s floor.
    #[inline]
    pub fn at(&self, k: usize) -> f32 {
        match self {
            NoiseFloor::Uniform(f) => *f,
            NoiseFloor::PerPixel(f) => f[k],
        }
    }
}

impl From<f32> for NoiseFloor {
    fn from(f: f32) -> Self {
        NoiseFloor::Uniform(f)
    }
}

/// The brightest channel, which the thresholds compare against.
#[inline]
pub fn peak(v: Rgb) -> f32 {
    v[0].max(v[1]).max(v[2])
}

/// One level of a capture: the grid its blocks live on and the frames that light them.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LevelPlan {
    /// Position of this level in the capture, 0 for the first after calibration.
    pub index: u32,
    /// The grid of the blocks this level measures.
    pub grid: BlockGrid,
    pub frames: Vec<Pattern>,
    /// No level follows: trackers store everything they measure.
    pub last: bool,
}

/// What one camera's tracker tells the planner after a level.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct LevelSummary {
    /// The grid of `subdivided` (the level just measured), if any.
    pub grid: Option<BlockGrid>,
    /// Blocks some pixel wants subdivided, sorted and unique.
    pub subdivided: Vec<u32>,
    /// Distinct sets (two or more blocks each, sorted) that one pixel wants
    /// subdivided together: their children all conflict with each other.
    pub conflict_sets: Vec<Vec<u32>>,
    /// Per block of `subdivided` (same order), the brightest value (peak
    /// channel, radiometric) a pixel of this camera measured from it. Light is
    /// additive, so no child block is brighter at any pixel than its parent:
    /// the bracket planner ([`crate::brackets`]) takes these as bounds on the
    /// next level's frames. Empty when the tracker does not know them.
    #[serde(default)]
    pub brightest: Vec<f32>,
    /// Set after the calibration by the camera's pipeline: for every
    /// calibrated exposure (microseconds, shortest first), the brightest value
    /// the camera measures at it without saturating anywhere.
    #[serde(default)]
    pub ceilings: Vec<(u32, f32)>,
}

/// One measured T entry: camera pixel `pixel` receives `rgb` when projector block
/// `block` (of the level's grid) is lit.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct TransportEntry {
    pub block: u32,
    pub pixel: u32,
    pub rgb: Rgb,
}

/// The entries a tracker stores at one grid.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LevelEntries {
    pub grid: BlockGrid,
    pub entries: Vec<TransportEntry>,
}

/// What a tracker returns after calibration and after each level.
#[derive(Clone, Debug, PartialEq)]
pub struct LevelOutput {
    pub entries: Option<LevelEntries>,
    pub summary: LevelSummary,
}

/// Coordinator side: decides which blocks each frame lights.
pub trait Planner: Send {
    /// The next level given every camera's summary of the previous one (of the
    /// calibration, the first time); `None` when the capture is complete.
    fn next_level(&mut self, summaries: &[LevelSummary]) -> Option<LevelPlan>;
}

/// Agent side, one per camera (or sub-view): turns measurements into T entries.
pub trait PixelTracker: Send {
    /// The floodlit measurement, dark frame subtracted.
    fn calibrate(&mut self, flood: &[Rgb]) -> LevelOutput;
    fn begin_level(&mut self, plan: &LevelPlan);
    /// The HDR measurement of frame `frame` of the current level (the
    /// tracker may keep the image rather than copy what it needs).
    fn observe(&mut self, frame: usize, image: Vec<Rgb>);
    /// Decides ahead of the level's end (during it, while the cameras
    /// expose) up to `max_pixels` of the pixels whose frames have all been
    /// observed; returns whether more are ready. [`Self::end_level`] then
    /// decides only the rest, to the same output. (A tracker that decides at
    /// the end only does nothing here.)
    fn decide_ready(&mut self, _max_pixels: usize) -> bool {
        false
    }
    fn end_level(&mut self) -> LevelOutput;
    /// A buffer of one image (one value per pixel) that the tracker no
    /// longer needs, for the next merge to write into.
    fn spare_image(&mut self) -> Option<Vec<Rgb>> {
        None
    }
    /// How noisy a merged measurement is: a tracker that measures the same
    /// light at several levels combines them with it (the default ignores it).
    fn set_measurement_noise(&mut self, _noise: crate::hdr::MeasurementNoise) {}
    /// The tracker's whole state (between levels), to resume a capture: an
    /// opaque postcard blob that [`PixelTracker::load_state`] of the same
    /// scheme and software version reads back.
    fn save_state(&self) -> Vec<u8>;
    fn load_state(&mut self, state: &[u8]) -> Result<(), String>;
}

fn save<T: Serialize>(t: &T) -> Vec<u8> {
    postcard::to_allocvec(t).expect("tracker state serialises")
}

fn load<T: serde::de::DeserializeOwned>(state: &[u8]) -> Result<T, String> {
    postcard::from_bytes(state).map_err(|e| format!("tracker state: {e}"))
}

/// The acquisition scheme and its parameters, as the rig config names them.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "kebab-case", deny_unknown_fields)]
pub enum Scheme {
    /// Light one `square x square` block at a time (Section 2).
    BruteForce {
        #[serde(default = "one")]
        square: u32,
    },
    /// Fixed block scan with Hamming-coded labels and half-block offsets (Section 3.1).
    FixedBlocks {
        #[serde(default = "eight")]
        block: u32,
    },
    /// Adaptive multiplexed illumination, energy stored at the pixel level only (Section 3.2).
    Adaptive {
        #[serde(default)]
        colouring: Colouring,
    },
    /// Adaptive with hierarchical assembly of T (Section 3.3, Appendix B).
    Hierarchical {
        #[serde(default)]
        colouring: Colouring,
        /// A (block, pixel) measurement below `subdivide_above` times the noise
        /// floor is stored at its level instead of being subdivided.
        #[serde(default = "default_subdivide_above")]
        subdivide_above: f32,
        /// Besides being above `subdivide_above`, a (block, pixel) measurement is
        /// subdivided only if it holds at least `min_share` of the pixel's floodlit
        /// value, or its energy per projector pixel is at least `concentration`
        /// times its parent block's. Light spread thinly and smoothly
        /// (inter-reflection) is stored where it is; concentrated light (direct,
        /// mirror and caustic paths) is resolved. `min_share = 0` (with
        /// `concentration = 0`) is the paper's rule.
        #[serde(default = "default_min_share")]
        min_share: f32,
        #[serde(default = "default_concentration")]
        concentration: f32,
    },
}

fn one() -> u32 {
    1
}
fn eight() -> u32 {
    8
}
fn default_subdivide_above() -> f32 {
    12.0
}
fn default_concentration() -> f32 {
    2.0
}
fn default_min_share() -> f32 {
    0.01
}

impl Scheme {
    pub fn name(&self) -> &'static str {
        match self {
            Scheme::BruteForce { .. } => "brute-force",
            Scheme::FixedBlocks { .. } => "fixed-blocks",
            Scheme::Adaptive { .. } => "adaptive",
            Scheme::Hierarchical { .. } => "hierarchical",
        }
    }

    /// Parses a scheme name with default parameters.
    pub fn from_name(name: &str) -> Option<Scheme> {
        Some(match name {
            "brute-force" => Scheme::BruteForce { square: 1 },
            "fixed-blocks" => Scheme::FixedBlocks { block: 8 },
            "adaptive" => Scheme::Adaptive {
                colouring: Colouring::Dsatur,
            },
            "hierarchical" => Scheme::Hierarchical {
                colouring: Colouring::Dsatur,
                subdivide_above: default_subdivide_above(),
                min_share: default_min_share(),
                concentration: default_concentration(),
            },
            _ => return None,
        })
    }

    pub const NAMES: [&'static str; 4] =
        ["brute-force", "fixed-blocks", "adaptive", "hierarchical"];

    /// Checks the parameters against the projector.
    pub fn validate(&self, p: ProjectorSize) -> Result<(), String> {
        match *self {
            Scheme::BruteForce { square } if square == 0 || square > p.width.max(p.height) => {
                Err(format!(
                    "brute-force square {square} does not fit a {}x{} projector",
                    p.width, p.height
                ))
            }
            Scheme::FixedBlocks { block } if !(2..=64).contains(&block) || block % 2 != 0 => Err(
                format!("fixed-blocks block size {block} must be even, 2..=64"),
            ),
            Scheme::Hierarchical {
                subdivide_above, ..
            } if subdivide_above.is_nan() || subdivide_above < 1.0 => Err(format!(
                "hierarchical subdivide_above {subdivide_above} must be >= 1"
            )),
            Scheme::Hierarchical { concentration, .. } if !(0.0..=4.0).contains(&concentration) => {
                Err(format!(
                    "hierarchical concentration {concentration} must be in [0, 4]"
                ))
            }
            Scheme::Hierarchical { min_share, .. } if !(0.0..=1.0).contains(&min_share) => Err(
                format!("hierarchical min_share {min_share} must be in [0, 1]"),
            ),
            _ => Ok(()),
        }
    }

    pub fn planner(&self, p: ProjectorSize) -> Box<dyn Planner> {
        self.planner_within(p, crate::colouring::TABU_WORK_BUDGET)
    }

    /// `planner` with the colouring's tabu search given `search` work a level.
    pub fn planner_within(&self, p: ProjectorSize, search: u64) -> Box<dyn Planner> {
        match *self {
            Scheme::BruteForce { square } => Box::new(BruteForcePlanner::new(p, square)),
            Scheme::FixedBlocks { block } => Box::new(FixedBlockPlanner::new(p, block)),
            Scheme::Adaptive { colouring } | Scheme::Hierarchical { colouring, .. } => {
                Box::new(AdaptivePlanner::new(p, colouring).with_search_budget(search))
            }
        }
    }

    /// A tracker for a camera of `pixels` pixels whose HDR noise floor (in
    /// radiometric units) is `noise_floor`.
    pub fn tracker(
        &self,
        p: ProjectorSize,
        pixels: usize,
        noise_floor: impl Into<NoiseFloor>,
    ) -> Box<dyn PixelTracker> {
        let noise_floor = noise_floor.into();
        if let NoiseFloor::PerPixel(f) = &noise_floor {
            assert_eq!(f.len(), pixels, "a noise floor per pixel of another camera");
        }
        match *self {
            Scheme::BruteForce { .. } => Box::new(BruteForceTracker::new(pixels, noise_floor)),
            Scheme::FixedBlocks { .. } => Box::new(FixedBlockTracker::new(p, pixels, noise_floor)),
            Scheme::Adaptive { .. } => Box::new(AdaptiveTracker::new(p, pixels, noise_floor, None)),
            Scheme::Hierarchical {
                subdivide_above,
                min_share,
                concentration,
                ..
            } => Box::new(AdaptiveTracker::new(
                p,
                pixels,
                noise_floor,
                Some(StoreRule {
                    below_floors: subdivide_above,
                    min_share,
                    concentration,
                }),
            )),
        }
    }
}

/// Pixel chunk size of the trackers' parallel loops.
pub(crate) const CHUNK: usize = 4096;

#[cfg(test)]
mod tests;

//! HDR brackets planned per frame from the parent level's measurements.
//!
//! The paper takes every frame with one fixed bracket: exposures long enough
//! for the faintest inter-reflection and short enough for the brightest mirror
//! path. Most frames of a fine level light small blocks whose light is dim, and
//! their short exposures record nothing but the dark level. Light is additive
//! and never negative, so no child block is brighter at any camera pixel than
//! its parent: each tracker reports the brightest value it measured from every
//! block it subdivides ([`LevelSummary::brightest`]), and each camera's
//! pipeline the brightest value it can measure at every calibrated exposure
//! without saturating ([`LevelSummary::ceilings`]). For each camera a frame
//! needs only the exposures from the longest one at which `margin` times its
//! brightest lit parent does not saturate, up to the longest of the bracket;
//! the cameras expose during one display window, so the frame takes the
//! longest such run over cameras. The long end is always taken: it is what
//! resolves light near the noise floor.
//!
//! A prediction can be wrong (the scene moved, noise in a parent measured
//! near a ceiling, light from blocks a pixel stored at a coarser level). A
//! camera whose frame saturates at the frame's shortest exposure while a
//! shorter one is calibrated ([`crate::pipeline::CameraPipeline::needs_shorter`])
//! does not use the frame; it is taken again with every calibrated exposure.

use crate::acquisition::{LevelPlan, LevelSummary};
use crate::geometry::{quad, BlockGrid, ProjectorSize};
use crate::pattern::Pattern;
use rayon::prelude::*;

/// Plans the exposures of every level frame from the cameras' summaries.
#[derive(Clone, Debug, PartialEq)]
pub struct BracketPlanner {
    /// The calibrated exposures, shortest first.
    ladder: Vec<u32>,
    /// Per camera, its ceiling at each exposure of `ladder`.
    ceilings: Vec<Vec<f32>>,
    margin: f32,
}

impl BracketPlanner {
    /// A planner from the calibration's summaries (one per camera, in rig order).
    pub fn from_calibration(summaries: &[LevelSummary], margin: f32) -> Result<Self, String> {
        if !(margin.is_finite() && margin > 0.0) {
            return Err(format!("bracket margin {margin} must be a positive number"));
        }
        let first = summaries
            .first()
            .ok_or("planning brackets for a capture without cameras")?;
        let ladder: Vec<u32> = first.ceilings.iter().map(|c| c.0).collect();
        if ladder.is_empty() {
            return Err("camera 0 reported no calibrated exposures".into());
        }
        let mut ceilings = Vec::with_capacity(summaries.len());
        for (i, s) in summaries.iter().enumerate() {
            let e: Vec<u32> = s.ceilings.iter().map(|c| c.0).collect();
            if e != ladder {
                return Err(format!(
                    "camera {i} was calibrated at exposures {e:?}, camera 0 at {ladder:?}"
                ));
            }
            ceilings.push(s.ceilings.iter().map(|c| c.1).collect());
        }
        Ok(BracketPlanner {
            ladder,
            ceilings,
            margin,
        })
    }

    /// Every calibrated exposure, shortest first: what a frame takes when its
    /// brightness is unknown, and what a saturated frame is taken again with.
    pub fn ladder(&self) -> &[u32] {
        &self.ladder
    }

    /// The exposures of every frame of `plan`; `parents` are the summaries the
    /// plan was made from (one per camera, in the order of the calibration's).
    pub fn plan(
        &self,
        plan: &LevelPlan,
        parents: &[LevelSummary],
        p: ProjectorSize,
    ) -> Vec<Vec<u32>> {
        let whole = || vec![0usize; plan.frames.len()];
        let BlockGrid::Quad { level } = plan.grid else {
            return vec![self.ladder.clone(); plan.frames.len()];
        };
        if level == 0 || parents.len() != self.ceilings.len() {
            return vec![self.ladder.clone(); plan.frames.len()];
        }
        // Per camera, the index into the ladder each frame can start at.
        let camera_starts = |(s, ceilings): (&LevelSummary, &Vec<f32>)| {
            let known = s.grid == Some(BlockGrid::Quad { level: level - 1 })
                && s.brightest.len() == s.subdivided.len();
            if !known {
                return whole();
            }
            let bright = Brightest::new(s, BlockGrid::Quad { level: level - 1 }.id_count(p));
            plan.frames
                .iter()
                .map(|f| match f {
                    Pattern::Blocks { grid, ids } if *grid == plan.grid => {
                        let bound = ids
                            .iter()
                            .map(|&id| bright.of(quad::parent(level, id)))
                            .fold(0.0f32, f32::max);
                        self.start_for(ceilings, bound)
                    }
                    _ => 0,
                })
                .collect()
        };
        // In parallel only when there is enough to split: a parallel call from
        // the coordinator's runtime hands its work to rayon's threads and waits
        // for them (5-12 ms between levels with 16 agents on 2 cores, for work
        // of 0.2 ms: 120 frames, 16 cameras).
        let lit: usize = plan
            .frames
            .iter()
            .map(|f| match f {
                Pattern::Blocks { ids, .. } => ids.len(),
                _ => 0,
            })
            .sum();
        let starts: Vec<Vec<usize>> = if lit * parents.len() < 1 << 20 {
            parents
                .iter()
                .zip(&self.ceilings)
                .map(camera_starts)
                .collect()
        } else {
            parents
                .par_iter()
                .zip(&self.ceilings)
                .map(camera_starts)
                .collect()
        };
        (0..plan.frames.len())
            .map(|f| {
                let start = starts.iter().map(|s| s[f]).min().unwrap_or(0);
                self.ladder[start..].to_vec()
            })
            .collect()
    }

    /// The longest exposure at which `margin * bound` does not saturate (the
    /// shortest of the ladder if none).
    fn start_for(&self, ceilings: &[f32], bound: f32) -> usize {
        let need = self.margin * bound;
        ceilings.iter().rposition(|&c| need <= c).unwrap_or(0)
    }
}

/// A camera's brightest value per subdivided block: a table over the grid's
/// ids when that is not much larger than the blocks, else a search.
struct Brightest<'a> {
    summary: &'a LevelSummary,
    table: Vec<f32>,
}

impl<'a> Brightest<'a> {
    fn new(summary: &'a LevelSummary, ids: u64) -> Self {
        let n = summary.subdivided.len() as u64;
        let table = if ids <= 16 * n + 4096 {
            let mut t = vec![0.0f32; ids as usize];
            for (&b, &v) in summary.subdivided.iter().zip(&summary.brightest) {
                if let Some(x) = t.get_mut(b as usize) {
                    *x = v;
                }
            }
            t
        } else {
            Vec::new()
        };
        Brightest { summary, table }
    }

    fn of(&self, id: u32) -> f32 {
        if !self.table.is_empty() {
            return self.table.get(id as usize).copied().unwrap_or(0.0);
        }
        // Not subdivided by this camera: none of its pixels saw it above the floor.
        self.summary
            .subdivided
            .binary_search(&id)
            .map(|i| self.summary.brightest[i])
            .unwrap_or(0.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn calibrated(ceilings: &[f32]) -> LevelSummary {
        LevelSummary {
            grid: Some(BlockGrid::Quad { level: 0 }),
            subdivided: vec![0],
            brightest: vec![100.0],
            ceilings: [1000, 4000, 16000, 64000]
                .into_iter()
                .zip(ceilings.iter().copied())
                .collect(),
            ..Default::default()
        }
    }

    /// Hand-computed: ceilings 40, 10, 2.5, 0.625 per exposure; margin 2.
    #[test]
    fn a_frame_starts_at_the_longest_exposure_its_brightest_parent_fits() {
        let p = ProjectorSize::new(8, 8);
        let cal = vec![
            calibrated(&[40.0, 10.0, 2.5, 0.625]),
            calibrated(&[80.0, 20.0, 5.0, 1.25]),
        ];
        let b = BracketPlanner::from_calibration(&cal, 2.0).unwrap();
        assert_eq!(b.ladder(), &[1000, 4000, 16000, 64000]);
        // Level 2 (4x4 blocks of 2x2 pixels) subdivides level 1's blocks.
        let parents = vec![
            LevelSummary {
                grid: Some(BlockGrid::Quad { level: 1 }),
                subdivided: vec![0, 1, 3],
                brightest: vec![0.2, 3.0, 30.0],
                ..Default::default()
            },
            LevelSummary {
                grid: Some(BlockGrid::Quad { level: 1 }),
                subdivided: vec![2],
                brightest: vec![9.0],
                ..Default::default()
            },
        ];
        let grid = BlockGrid::Quad { level: 2 };
        let frame = |ids: Vec<u32>| Pattern::Blocks { grid, ids };
        let plan = LevelPlan {
            index: 1,
            grid,
            // Children of parent 0 are 0,1,4,5; of 1: 2,3,6,7; of 2: 8,9,12,13; of 3: 10,11,14,15.
            frames: vec![
                frame(vec![0]),      // cam 0: 0.4 <= 0.625 -> 64 ms; cam 1 sees nothing
                frame(vec![2, 5]),   // cam 0: max(3, 0.2) = 3 -> 6 <= 10 -> 4 ms
                frame(vec![8]),      // cam 1: 18 <= 20 -> 4 ms; cam 0 nothing
                frame(vec![10, 12]), // cam 0: 60 > 40 -> shortest; cam 1: 18 -> 4 ms
            ],
            last: false,
        };
        let e = b.plan(&plan, &parents, p);
        assert_eq!(
            e,
            vec![
                vec![64000],
                vec![4000, 16000, 64000],
                vec![4000, 16000, 64000],
                vec![1000, 4000, 16000, 64000],
            ]
        );
        // A camera that did not report brightness needs the whole ladder.
        let mut unknown = parents.clone();
        unknown[1].brightest.clear();
        assert!(b
            .plan(&plan, &unknown, p)
            .iter()
            .all(|f| f == &[1000, 4000, 16000, 64000]));
    }

    #[test]
    fn cameras_calibrated_at_different_exposures_are_refused() {
        let mut cal = vec![calibrated(&[4.0; 4]), calibrated(&[4.0; 4])];
        cal[1].ceilings.pop();
        let e = BracketPlanner::from_calibration(&cal, 2.0).unwrap_err();
        assert!(e.contains("camera 1 was calibrated at exposures"), "{e}");
        let e = BracketPlanner::from_calibration(&cal[..1], 0.0).unwrap_err();
        assert!(e.contains("margin 0"), "{e}");
    }
}

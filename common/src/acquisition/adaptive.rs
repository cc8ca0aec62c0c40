//! Adaptive multiplexed illumination (Section 3.2) and hierarchical assembly
//! (Section 3.3, Appendix B): quad-tree subdivision from the floodlit frame,
//! candidate blocks per camera pixel, frames from a colouring of the conflict graph.
//!
//! The tracker improves on Appendix B in one place: a pixel that stored a coarse
//! block's energy still receives light from that block's descendants whenever
//! other pixels have them lit, and the paper's pseudocode adds that stray light to
//! whatever the pixel measures next. The tracker subtracts it (`leak correction`):
//! the stored coarse energy times the fraction of the stored block that the frame
//! lights. This keeps the energy of dense inter-reflection from being counted twice.

use super::{
    peak, LevelEntries, LevelOutput, LevelPlan, LevelSummary, NoiseFloor, PixelTracker, Planner,
    Rgb, TransportEntry, CHUNK,
};
use crate::colouring::{split_dense, Colouring, ConflictGraph, CLIQUE_WORK_BUDGET};
use crate::geometry::{quad, BlockGrid, ProjectorSize};
use crate::hdr::MeasurementNoise;
use crate::pattern::Pattern;
use rayon::prelude::*;
use std::cmp::Reverse;
use std::collections::{BinaryHeap, HashSet};

/// Plans quad-tree levels from the cameras' summaries.
pub struct AdaptivePlanner {
    projector: ProjectorSize,
    colouring: Colouring,
    /// The tabu search's work per level (see `ConflictGraph::colour_within`).
    search: u64,
    next_index: u32,
}

impl AdaptivePlanner {
    pub fn new(projector: ProjectorSize, colouring: Colouring) -> Self {
        AdaptivePlanner {
            projector,
            colouring,
            search: crate::colouring::TABU_WORK_BUDGET,
            next_index: 0,
        }
    }

    /// The tabu search's work per level after DSATUR (0: none).
    pub fn with_search_budget(mut self, work: u64) -> Self {
        self.search = work;
        self
    }

    /// Colours the children of the subdivided blocks into frames.
    pub fn plan_children(&mut self, parent_level: u8, summaries: &[LevelSummary]) -> Vec<Vec<u32>> {
        let p = self.projector;
        let mut parents: Vec<u32> = summaries
            .iter()
            .flat_map(|s| s.subdivided.iter().copied())
            .collect();
        parents.sort_unstable();
        parents.dedup();
        let mut kids = Vec::new();
        let mut children = Vec::with_capacity(parents.len() * 4);
        for &b in &parents {
            kids.clear();
            quad::children(parent_level, b, p, &mut kids);
            children.extend_from_slice(&kids);
        }
        children.sort_unstable();
        // Child id -> vertex: a table over the child grid's ids when it is not
        // much larger than the children (the usual case), else a search.
        let ids = BlockGrid::Quad {
            level: parent_level + 1,
        }
        .id_count(p);
        let table: Vec<u32> = if ids <= 16 * children.len() as u64 + 4096 {
            let mut t = vec![u32::MAX; ids as usize];
            for (i, &c) in children.iter().enumerate() {
                t[c as usize] = i as u32;
            }
            t
        } else {
            Vec::new()
        };
        let index_of = |id: u32| match table.get(id as usize) {
            Some(&i) if i != u32::MAX => i,
            _ => children
                .binary_search(&id)
                .expect("child of a subdivided block") as u32,
        };
        // Cliques: the children of each parent, and the children of each conflict set.
        // (Each parent's children are a group that every clique holds whole,
        // in this order: the colouring's walk passes them in one step.)
        let mut cliques: Vec<Vec<u32>> = Vec::new();
        let (mut sibling_offsets, mut siblings) = (vec![0u32], Vec::with_capacity(children.len()));
        for &b in &parents {
            kids.clear();
            quad::children(parent_level, b, p, &mut kids);
            let from = siblings.len();
            siblings.extend(kids.iter().map(|&c| index_of(c)));
            cliques.push(siblings[from..].to_vec());
            sibling_offsets.push(siblings.len() as u32);
        }
        // The largest conflict set and its camera, for the log: where a level's
        // colours come from.
        let mut widest: Option<(usize, &[u32])> = None;
        for (camera, set) in first_listed(summaries) {
            if widest.is_none_or(|(_, w)| set.len() > w.len()) {
                widest = Some((camera, set));
            }
            let mut c = Vec::with_capacity(set.len() * 4);
            for &b in set {
                kids.clear();
                quad::children(parent_level, b, p, &mut kids);
                c.extend(kids.iter().map(|&k| index_of(k)));
            }
            cliques.push(c);
        }
        let work: u64 = cliques.iter().map(|c| (c.len() as u64).pow(2)).sum();
        let members: u64 = cliques.iter().map(|c| c.len() as u64).sum();
        let largest = cliques.iter().map(Vec::len).max().unwrap_or(0);
        let count = cliques.len();
        let (cliques, dense) = split_dense(cliques, children.len(), CLIQUE_WORK_BUDGET);
        // The widest set's bounds only for the debug log (a string per level).
        let widest = widest.filter(|_| tracing::enabled!(tracing::Level::DEBUG));
        let (widest_camera, widest_parents, widest_box) = match widest {
            Some((camera, set)) => {
                let grid = BlockGrid::Quad {
                    level: parent_level,
                };
                let r = set
                    .iter()
                    .map(|&b| grid.rect(b, p))
                    .fold((u32::MAX, u32::MAX, 0, 0), |(x0, y0, x1, y1), r| {
                        (x0.min(r.x0), y0.min(r.y0), x1.max(r.x1), y1.max(r.y1))
                    });
                (
                    camera,
                    set.len(),
                    format!("x {}..{}, y {}..{}", r.0, r.2, r.1, r.3),
                )
            }
            None => (0, 0, String::new()),
        };
        tracing::debug!(
            level = parent_level + 1,
            children = children.len(),
            cliques = count,
            members,
            largest,
            work,
            dense = dense.len(),
            widest_camera,
            widest_parents,
            widest_box,
            "conflict cliques (work: sum of squared sizes; the widest conflict set's camera, parent blocks and their bounds in projector pixels)"
        );
        let mut graph = ConflictGraph::from_cliques(children.len(), cliques.iter().map(|c| &c[..]));
        // Grouped where the cliques overlap enough that the walk's saving
        // (most of `work`) outweighs building the groups (about `members`).
        if work >= GROUPED_WALK_OVERLAP * members {
            graph = graph.with_groups(
                sibling_offsets
                    .windows(2)
                    .map(|w| &siblings[w[0] as usize..w[1] as usize]),
            );
        }
        let (colour, count) = graph.colour_within(&dense, self.colouring, self.search);
        tracing::debug!(
            level = parent_level + 1,
            frames = count,
            bound = graph.largest_clique().max(dense.len() as u32),
            "level coloured (frames against the largest clique, a lower bound)"
        );
        let mut frames = vec![Vec::new(); count as usize];
        for (i, &c) in colour.iter().enumerate() {
            frames[c as usize].push(children[i]);
        }
        frames
    }
}

/// The cliques' overlap (sum of squared sizes over sum of sizes) from which
/// a level's colouring walks its cliques by parent block
/// ([`ConflictGraph::with_groups`]). On the orchestration bench's 16-camera
/// level of 3066 blocks (an overlap of 60) that takes its planning from
/// 17.4-19.8 to 11.6-14.4 ms (medians of 15, three alternating runs, the
/// same frames); on the planner bench's level of 1M blocks (an overlap of
/// 13.6) the groups' 19 MB bought no clear time (0.47-0.64 s against
/// 0.58-0.61), so below this a level keeps the member walk.
const GROUPED_WALK_OVERLAP: u64 = 24;

/// Every camera's conflict sets that no camera before it listed, with the
/// camera, in the cameras' order and each camera's own. Agents send their
/// sets sorted and without repeats ([`AdaptiveTracker`]'s summaries): then
/// the cameras' lists are merged (a heap of one cursor per camera, the
/// lowest camera first among equal sets), reading each list in order. A
/// hash set of every set seen was a fifth of the planner bench's 1 s (979k
/// sets of 4 cameras: a hash and a cache miss in a 30 MB table each). Lists
/// that are not sorted (another agent's) go through a hash set, with the
/// same result.
fn first_listed(summaries: &[LevelSummary]) -> Vec<(usize, &[u32])> {
    let sorted = summaries
        .iter()
        .all(|s| s.conflict_sets.windows(2).all(|w| w[0] < w[1]));
    if !sorted {
        let mut seen: HashSet<&[u32]> = HashSet::new();
        return summaries
            .iter()
            .enumerate()
            .flat_map(|(c, s)| s.conflict_sets.iter().map(move |set| (c, &set[..])))
            .filter(|(_, set)| seen.insert(set))
            .collect();
    }
    let mut keep: Vec<Vec<bool>> = summaries
        .iter()
        .map(|s| vec![false; s.conflict_sets.len()])
        .collect();
    let mut heap: BinaryHeap<Reverse<(&[u32], usize, usize)>> = summaries
        .iter()
        .enumerate()
        .filter_map(|(c, s)| s.conflict_sets.first().map(|set| Reverse((&set[..], c, 0))))
        .collect();
    let mut last: Option<&[u32]> = None;
    while let Some(Reverse((set, c, i))) = heap.pop() {
        if last != Some(set) {
            keep[c][i] = true;
            last = Some(set);
        }
        if let Some(next) = summaries[c].conflict_sets.get(i + 1) {
            heap.push(Reverse((&next[..], c, i + 1)));
        }
    }
    summaries
        .iter()
        .zip(&keep)
        .enumerate()
        .flat_map(|(c, (s, keep))| {
            s.conflict_sets
                .iter()
                .zip(keep)
                .filter(|(_, &k)| k)
                .map(move |(set, _)| (c, &set[..]))
        })
        .collect()
}

impl Planner for AdaptivePlanner {
    fn next_level(&mut self, summaries: &[LevelSummary]) -> Option<LevelPlan> {
        let parent_level = match summaries.iter().find_map(|s| s.grid) {
            Some(BlockGrid::Quad { level }) => level,
            _ => return None,
        };
        let finest = self.projector.finest_level();
        if parent_level >= finest || summaries.iter().all(|s| s.subdivided.is_empty()) {
            return None;
        }
        let level = parent_level + 1;
        let grid = BlockGrid::Quad { level };
        let frames = self
            .plan_children(parent_level, summaries)
            .into_iter()
            .map(|ids| Pattern::Blocks { grid, ids })
            .collect();
        let index = self.next_index;
        self.next_index += 1;
        Some(LevelPlan {
            index,
            grid,
            frames,
            last: level == finest,
        })
    }
}

/// When the hierarchical tracker stores a measurement at its level instead of
/// subdividing the block.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct StoreRule {
    /// Store measurements below this many times the pixel's noise floor.
    pub below_floors: f32,
    /// Store measurements below this share of the pixel's floodlit value...
    pub min_share: f32,
    /// ...unless their energy per projector pixel is at least this multiple of
    /// their parent block's (0: off).
    pub concentration: f32,
}

impl StoreRule {
    /// The paper's rule: a threshold alone (in noise floors).
    pub fn threshold(below_floors: f32) -> Self {
        StoreRule {
            below_floors,
            min_share: 0.0,
            concentration: 0.0,
        }
    }
}

/// Per camera pixel candidate blocks, the paper's `B_k`, and the measurements.
#[derive(serde::Serialize, serde::Deserialize)]
pub struct AdaptiveTracker {
    projector: ProjectorSize,
    pixels: usize,
    noise_floor: NoiseFloor,
    /// `Some(rule)`: hierarchical; `None`: plain adaptive.
    store_below: Option<StoreRule>,
    /// Peak floodlit value per pixel.
    flood_peak: Vec<f32>,
    /// Per candidate: its parent's measured peak per projector pixel.
    parent_density: Vec<f32>,
    level: u8,
    cand_offsets: Vec<u32>,
    cand: Vec<u32>,
    /// Per block id of the level's grid, the frame that lights it (`u32::MAX`:
    /// none). (A `u16` until 2026-12-16: the paper's greedy colouring gives
    /// 103,762 frames at the pixel level of a 1024x768 projector.)
    frame_of_block: Vec<u32>,
    /// The level's frame-by-frame bookkeeping, rebuilt by `begin_level` (so
    /// not part of the saved state, which is taken between levels): per frame,
    /// the pixels of the candidates it lights in candidate order, frame `f`'s
    /// at `lit_offsets[f]..lit_offsets[f + 1]`...
    #[serde(skip)]
    lit_offsets: Vec<u32>,
    #[serde(skip)]
    lit_pixels: Vec<u32>,
    /// ...per candidate, its position among its frame's (`u32::MAX`: unlit)...
    #[serde(skip)]
    slot_of: Vec<u32>,
    /// ...per frame, the light to subtract from its measurements (position
    /// among its lit pixels, leak; see the module comment)...
    #[serde(skip)]
    leaks: Vec<Vec<(u32, Rgb)>>,
    /// ...and what each frame measured. An observation keeps the frame's
    /// values as they come instead of writing them to a per-candidate array:
    /// one candidate of a pixel per frame, so that array would be written a
    /// cache line per lit pixel, frame after frame. `decide` reads them back.
    #[serde(skip)]
    values: Vec<FrameValues>,
    /// Buffers done with: images observed, values read back. Merges and
    /// gathers take them instead of fresh memory.
    #[serde(skip)]
    spare: Vec<Vec<Rgb>>,
    frames: Vec<Pattern>,
    last: bool,
    /// Coarse entries stored per pixel (level, block, value), for leak correction.
    stored_offsets: Vec<u32>,
    stored: Vec<(u8, u32, Rgb)>,
    /// Subtract light from stored blocks' descendants (see the module comment).
    pub leak_correction: bool,
    /// Per pixel, the blocks it subdivided at the last level, sorted, with
    /// their estimates and variances: a block's children sum to it, so its
    /// measurement is one more of their light (see `decide`).
    prior_offsets: Vec<u32>,
    priors: Vec<(u32, Rgb, Rgb)>,
    /// The variance of a measurement (`Some`: combine each level with the
    /// one before it; set by the pipeline, not part of the saved state).
    #[serde(skip)]
    noise: Option<MeasurementNoise>,
    /// During a level, decisions as its frames come in: per pixel, how many
    /// of its candidates' frames are still to be observed (empty between
    /// levels)...
    #[serde(skip)]
    pending: Vec<u32>,
    /// ...the frames observed since the last [`PixelTracker::decide_ready`],
    /// and the pixels all of whose frames are in, not yet decided...
    #[serde(skip)]
    observed: Vec<u32>,
    #[serde(skip)]
    ready: Vec<u32>,
    /// ...and the pixels decided so far: their outputs, and per pixel its
    /// place in them (`u32::MAX`: not decided yet).
    #[serde(skip)]
    early: Decided,
    #[serde(skip)]
    early_at: Vec<u32>,
}

/// [`AdaptiveTracker`]'s saved fields, in its order (the same encoding),
/// with the candidates and their parents' densities left empty where they
/// follow from the priors: a third of the state sent at the orchestration
/// bench's large level ends (4872 of each in a camera's 88.8 KB).
#[derive(serde::Serialize)]
struct SavedState<'a> {
    projector: &'a ProjectorSize,
    pixels: usize,
    noise_floor: &'a NoiseFloor,
    store_below: &'a Option<StoreRule>,
    flood_peak: &'a [f32],
    parent_density: &'a [f32],
    level: u8,
    cand_offsets: &'a [u32],
    cand: &'a [u32],
    frame_of_block: &'a [u32],
    frames: &'a [Pattern],
    last: bool,
    stored_offsets: &'a [u32],
    stored: &'a [(u8, u32, Rgb)],
    leak_correction: bool,
    prior_offsets: &'a [u32],
    priors: &'a [(u32, Rgb, Rgb)],
}

impl AdaptiveTracker {
    pub fn new(
        projector: ProjectorSize,
        pixels: usize,
        noise_floor: NoiseFloor,
        store_below: Option<StoreRule>,
    ) -> Self {
        AdaptiveTracker {
            projector,
            pixels,
            noise_floor,
            store_below,
            flood_peak: Vec::new(),
            parent_density: Vec::new(),
            level: 0,
            cand_offsets: vec![0; pixels + 1],
            cand: Vec::new(),
            frame_of_block: Vec::new(),
            lit_offsets: Vec::new(),
            lit_pixels: Vec::new(),
            slot_of: Vec::new(),
            leaks: Vec::new(),
            values: Vec::new(),
            spare: Vec::new(),
            frames: Vec::new(),
            last: false,
            stored_offsets: vec![0; pixels + 1],
            stored: Vec::new(),
            leak_correction: store_below.is_some(),
            prior_offsets: Vec::new(),
            priors: Vec::new(),
            noise: None,
            pending: Vec::new(),
            observed: Vec::new(),
            ready: Vec::new(),
            early: Decided::default(),
            early_at: Vec::new(),
        }
    }

    /// Whether the candidates and their parents' densities follow from the
    /// priors: between levels, when every subdivided block kept its prior
    /// (the levels are combined), each pixel's candidates are its priors'
    /// children and a candidate's parent density its prior's peak over the
    /// prior's area, as [`Self::decide_pixel`] made them.
    fn candidates_follow_from_priors(&self) -> bool {
        self.prior_offsets.len() == self.pixels + 1
            && self.cand_offsets.len() == self.pixels + 1
            && !self.cand.is_empty()
            && self
                .candidates_of_priors()
                .is_some_and(|(cand, density)| cand == self.cand && density == self.parent_density)
    }

    /// Each pixel's candidates as [`Self::decide_pixel`] makes them from the
    /// blocks it subdivided (here its priors, in the order they were
    /// decided), with their parents' densities; `None` where the counts
    /// differ from `cand_offsets` (or the offsets, the level or a block do
    /// not fit: a restored state is checked, not trusted).
    fn candidates_of_priors(&self) -> Option<(Vec<u32>, Vec<f32>)> {
        let p = self.projector;
        let level = self.level;
        if level >= p.finest_level() {
            return None;
        }
        let grid = BlockGrid::Quad { level };
        let ids = grid.id_count(p);
        let total = *self.cand_offsets.last()? as usize;
        let (mut cand, mut density) = (Vec::with_capacity(total), Vec::with_capacity(total));
        let mut kids: Vec<(u32, f32)> = Vec::new();
        let mut children = Vec::new();
        for k in 0..self.pixels {
            let (from, to) = (self.prior_offsets[k], self.prior_offsets[k + 1]);
            let priors = self.priors.get(from as usize..to as usize)?;
            kids.clear();
            for &(b, m, _) in priors {
                if u64::from(b) >= ids {
                    return None;
                }
                let d = peak(m) / grid.rect(b, p).area() as f32;
                children.clear();
                quad::children(level, b, p, &mut children);
                kids.extend(children.iter().map(|&c| (c, d)));
            }
            kids.sort_unstable_by_key(|x| x.0);
            let want = self.cand_offsets[k + 1].checked_sub(self.cand_offsets[k])?;
            if kids.len() != want as usize {
                return None;
            }
            cand.extend(kids.iter().map(|x| x.0));
            density.extend(kids.iter().map(|x| x.1));
        }
        Some((cand, density))
    }

    /// Rebuilds a restored state's candidates from its priors (a state saved
    /// without them, [`Self::candidates_follow_from_priors`]).
    fn candidates_from_priors(&mut self) -> Result<(), String> {
        if self.prior_offsets.len() != self.pixels + 1
            || self.cand_offsets.len() != self.pixels + 1
            || !self.cand.is_empty()
        {
            return Err(format!(
                "tracker state: {} candidates saved for {} listed, which its priors cannot rebuild",
                self.cand.len(),
                self.cand_offsets.last().unwrap_or(&0)
            ));
        }
        let (cand, density) = self.candidates_of_priors().ok_or_else(|| {
            "tracker state: its priors' children do not match its candidate counts".to_string()
        })?;
        self.cand = cand;
        self.parent_density = density;
        Ok(())
    }

    /// Builds the level's frame-by-frame bookkeeping from `frame_of_block`:
    /// a counting sort of the candidates by the frame that lights them, and
    /// the frames' leaks.
    fn index_frames(&mut self) {
        let frames = self.frames.len();
        // Between levels (a restored checkpoint) the candidates are the next
        // level's and no frame lights them yet.
        let frame_of = |c: usize| {
            let f = *self.frame_of_block.get(self.cand[c] as usize)? as usize;
            (f < frames).then_some(f)
        };
        let mut offsets = vec![0u32; frames + 1];
        for c in 0..self.cand.len() {
            if let Some(f) = frame_of(c) {
                offsets[f + 1] += 1;
            }
        }
        for f in 0..frames {
            offsets[f + 1] += offsets[f];
        }
        let mut next = offsets.clone();
        let mut pixels = vec![0u32; offsets[frames] as usize];
        let mut slot_of = vec![u32::MAX; self.cand.len()];
        for k in 0..self.pixels {
            for c in self.cand_offsets[k]..self.cand_offsets[k + 1] {
                if let Some(f) = frame_of(c as usize) {
                    pixels[next[f] as usize] = k as u32;
                    slot_of[c as usize] = next[f] - offsets[f];
                    next[f] += 1;
                }
            }
        }
        self.lit_offsets = offsets;
        self.lit_pixels = pixels;
        self.slot_of = slot_of;
        self.leaks = self.leaks();
        self.values = (0..frames).map(|_| FrameValues::Missing).collect();
    }

    /// Per frame of the level, what its lit blocks send to the pixels it
    /// measures through coarse blocks those pixels stored: (position among
    /// the frame's lit pixels, light to subtract). The quad tree nests, so
    /// the share of a stored block that a frame lights is the area of its lit
    /// descendants over its own.
    ///
    /// The distinct stored blocks get dense indices, and every stored entry
    /// its block's, once a level; a frame then writes its lit share of each
    /// stored block it reaches into a table by that index, and a pixel's
    /// entries read the table: a load an entry, where each had searched the
    /// frame's lit blocks and taken the block's area. For the last level of
    /// the orchestration bench's 16x12 camera (53,592 entries read) that was
    /// 0.45-0.6 ms on one thread against 2.5 ms, which every agent spent at
    /// once when the level began (measured with a table per rayon split;
    /// the runs below were checked for equal bits, not timed again).
    fn leaks(&self) -> Vec<Vec<(u32, Rgb)>> {
        let frames = self.frames.len();
        if !self.leak_correction || self.stored.is_empty() {
            return vec![Vec::new(); frames];
        }
        let p = self.projector;
        // The distinct stored blocks, sorted, a block's dense index its place
        // here; per level that has some, a table from block id to it.
        let mut keys: Vec<(u8, u32)> = self.stored.iter().map(|&(l, id, _)| (l, id)).collect();
        keys.par_sort_unstable();
        keys.dedup();
        // (A block outside its grid, which only a damaged checkpoint could
        // hold, gets the index past the last, which no frame reaches.)
        let mut tables: Vec<(u8, Vec<u32>)> = Vec::new();
        for (d, &(l, id)) in keys.iter().enumerate() {
            if tables.last().is_none_or(|(at, _)| *at != l) {
                let ids = BlockGrid::Quad { level: l }.id_count(p) as usize;
                tables.push((l, vec![u32::MAX; ids]));
            }
            if let Some(slot) = tables.last_mut().expect("pushed").1.get_mut(id as usize) {
                *slot = d as u32;
            }
        }
        let none = keys.len() as u32;
        let dense = |l: u8, id: u32| {
            let table = &tables
                .iter()
                .find(|(at, _)| *at == l)
                .expect("a stored level")
                .1;
            table.get(id as usize).copied().unwrap_or(none)
        };
        let area: Vec<f32> = keys
            .par_iter()
            .with_min_len(CHUNK)
            .map(|&(l, id)| BlockGrid::Quad { level: l }.rect(id, p).area() as f32)
            .collect();
        let entry_dense: Vec<u32> = self
            .stored
            .par_iter()
            .with_min_len(CHUNK)
            .map(|&(l, id, _)| dense(l, id))
            .collect();
        // The frames in a few runs, one per task, each with its tables: the
        // lit area and share per stored block (0: unlit), and the blocks
        // written, to clear them for the next frame. (A table per rayon split
        // bounds their number only by rayon's splitting, 12 bytes per
        // distinct stored block each, on levels of up to 100k frames.)
        let run = frames.div_ceil(4 * rayon::current_num_threads()).max(1);
        let (tables, area, entry_dense) = (&tables, &area, &entry_dense);
        (0..frames.div_ceil(run))
            .into_par_iter()
            .flat_map_iter(|r| {
                let n = keys.len() + 1;
                let (mut lit_area, mut share) = (vec![0u64; n], vec![0f32; n]);
                let mut touched = Vec::<u32>::new();
                (r * run..((r + 1) * run).min(frames)).map(move |f| {
                    let (lit_area, share, touched) = (&mut lit_area, &mut share, &mut touched);
                    let Pattern::Blocks {
                        grid: grid @ BlockGrid::Quad { level },
                        ids,
                    } = &self.frames[f]
                    else {
                        return Vec::new();
                    };
                    for &b in ids {
                        let area = grid.rect(b, p).area();
                        for (l, table) in tables.iter().filter(|(l, _)| l <= level) {
                            let d = table[quad::ancestor(*level, b, *l) as usize];
                            if d != u32::MAX {
                                let d = d as usize;
                                if lit_area[d] == 0 {
                                    touched.push(d as u32);
                                }
                                lit_area[d] += area;
                            }
                        }
                    }
                    if touched.is_empty() {
                        return Vec::new();
                    }
                    // The share, lit area over area, of the blocks this frame reaches.
                    for &d in touched.iter() {
                        let d = d as usize;
                        share[d] = lit_area[d] as f32 / area[d];
                    }
                    let (from, to) = (
                        self.lit_offsets[f] as usize,
                        self.lit_offsets[f + 1] as usize,
                    );
                    let mut out = Vec::new();
                    for (pos, &k) in self.lit_pixels[from..to].iter().enumerate() {
                        let k = k as usize;
                        let (a, b) = (
                            self.stored_offsets[k] as usize,
                            self.stored_offsets[k + 1] as usize,
                        );
                        let mut leak = [0.0f32; 3];
                        let mut any = false;
                        for (&(_, _, v), &d) in self.stored[a..b].iter().zip(&entry_dense[a..b]) {
                            // 0: a block this frame does not reach (a lit one's is > 0).
                            let share = share[d as usize];
                            if share != 0.0 {
                                for ch in 0..3 {
                                    leak[ch] += v[ch] * share;
                                }
                                any = true;
                            }
                        }
                        if any {
                            out.push((pos as u32, leak));
                        }
                    }
                    for &d in touched.iter() {
                        lit_area[d as usize] = 0;
                        share[d as usize] = 0.0;
                    }
                    touched.clear();
                    out
                })
            })
            .collect()
    }

    /// The candidate blocks of camera pixel `k` at the current level.
    pub fn candidates(&self, k: usize) -> &[u32] {
        &self.cand[self.cand_offsets[k] as usize..self.cand_offsets[k + 1] as usize]
    }

    fn chunk_bounds(&self) -> Vec<usize> {
        (0..self.pixels.div_ceil(CHUNK))
            .map(|c| c * CHUNK)
            .chain([self.pixels])
            .collect()
    }

    /// Decides pixel `k`'s candidates into `part` (see [`Self::decide`]).
    fn decide_pixel<M>(
        &self,
        k: usize,
        last: bool,
        measured: &M,
        s: &mut Scratch,
        part: &mut Decided,
    ) where
        M: Fn(usize, usize, u32) -> Rgb,
    {
        let p = self.projector;
        let level = self.level;
        let grid = BlockGrid::Quad { level };
        let noise = self.noise.as_ref();
        s.split.clear();
        s.split_density.clear();
        let mut stored_here = 0;
        let (a, b) = (
            self.cand_offsets[k] as usize,
            self.cand_offsets[k + 1] as usize,
        );
        let floor = self.noise_floor.at(k);
        s.ms.clear();
        s.ms.extend((a..b).map(|c| measured(c, k, self.cand[c])));
        if let Some(noise) = noise {
            let priors: &[(u32, Rgb, Rgb)] = if self.prior_offsets.len() == self.pixels + 1 {
                &self.priors[self.prior_offsets[k] as usize..self.prior_offsets[k + 1] as usize]
            } else {
                &[]
            };
            s.vars.clear();
            s.vars.extend(s.ms.iter().map(|&m| noise.variances(k, m)));
            if !priors.is_empty() {
                combine(
                    level,
                    &self.cand[a..b],
                    priors,
                    &mut s.ms,
                    &mut s.vars,
                    &mut s.groups,
                    &mut s.sums,
                );
            }
        }
        let mut split_here = 0u32;
        for c in a..b {
            let m = s.ms[c - a];
            let v = peak(m);
            if v < floor {
                continue;
            }
            if !last {
                part.seen.push((self.cand[c], v));
            }
            let store = last
                || self.store_below.is_some_and(|rule| {
                    v < rule.below_floors * floor
                        || (v < rule.min_share * self.flood_peak[k] && {
                            let area = grid.rect(self.cand[c], p).area() as f32;
                            v < rule.concentration * area * self.parent_density[c]
                        })
                });
            if store {
                part.entries.push(TransportEntry {
                    block: self.cand[c],
                    pixel: k as u32,
                    rgb: m,
                });
                stored_here += 1;
            } else {
                s.split.push(self.cand[c]);
                s.split_density
                    .push(v / grid.rect(self.cand[c], p).area() as f32);
                if noise.is_some() {
                    part.priors.push((self.cand[c], m, s.vars[c - a]));
                    split_here += 1;
                }
            }
        }
        part.prior_counts.push(split_here);
        part.stored_counts.push(stored_here);
        let start = part.cand.len();
        s.kids.clear();
        for (&b, &d) in s.split.iter().zip(&s.split_density) {
            quad::children(level, b, p, &mut part.cand);
            s.kids
                .extend(part.cand.drain(start..).map(|child| (child, d)));
        }
        s.kids.sort_unstable_by_key(|x| x.0);
        for &(child, d) in &s.kids {
            part.cand.push(child);
            part.parent_density.push(d);
        }
        part.children.push((part.cand.len() - start) as u32);
        if s.split.len() >= 2 {
            s.split.sort_unstable();
            if !part.sets.contains(&s.split) {
                part.sets.insert(s.split.clone());
            }
        }
        part.subdivided.extend_from_slice(&s.split);
    }

    /// Decides every candidate of every pixel: cull, store, or subdivide;
    /// `measured(c, k, block)` is what candidate `c` (of pixel `k`, lighting
    /// `block`) measured. Pixels decided already during the level
    /// ([`PixelTracker::decide_ready`]) are taken as they were decided.
    fn decide<M>(&mut self, last: bool, measured: M) -> LevelOutput
    where
        M: Fn(usize, usize, u32) -> Rgb + Sync,
    {
        let level = self.level;
        let grid = BlockGrid::Quad { level };
        let noise = self.noise.as_ref();
        let bounds = self.chunk_bounds();
        let mut early = std::mem::take(&mut self.early);
        let early_at = std::mem::take(&mut self.early_at);
        tracing::debug!(
            level,
            early = early.children.len(),
            pixels = self.pixels,
            "pixels decided during the level (the rest now)"
        );
        let decided_early = |k: usize| early_at.get(k).is_some_and(|&i| i != u32::MAX);
        let parts: Vec<Decided> = bounds
            .par_windows(2)
            .map(|w| {
                let mut part = Decided::with_pixels(w[1] - w[0]);
                let mut scratch = Scratch::default();
                for k in w[0]..w[1] {
                    if !decided_early(k) {
                        self.decide_pixel(k, last, &measured, &mut scratch, &mut part);
                    }
                }
                part.subdivided.sort_unstable();
                part.subdivided.dedup();
                part
            })
            .collect();
        // Where each early pixel's outputs begin in `early` (it holds them in
        // the order they were decided).
        let mut early_starts = Vec::with_capacity(early.children.len());
        let (mut c, mut e, mut q) = (0u32, 0u32, 0u32);
        for i in 0..early.children.len() {
            early_starts.push((c, e, q));
            c += early.children[i];
            e += early.stored_counts[i];
            q += early.prior_counts[i];
        }

        // Stitch the pixels together, in order: each chunk's part in runs of
        // the pixels it decided, between the ones `early` holds.
        let total = |f: fn(&Decided) -> usize| parts.iter().map(f).sum::<usize>() + f(&early);
        let with_priors = noise.is_some() && !last;
        let mut out = Stitched {
            offsets: Vec::with_capacity(self.pixels + 1),
            cand: Vec::with_capacity(total(|d| d.cand.len())),
            parent_density: Vec::with_capacity(total(|d| d.cand.len())),
            entries: Vec::with_capacity(total(|d| d.entries.len())),
            stored_counts: Vec::with_capacity(self.pixels),
            prior_offsets: Vec::new(),
            priors: Vec::new(),
            with_priors,
        };
        out.offsets.push(0);
        if with_priors {
            out.prior_offsets.reserve(self.pixels + 1);
            out.prior_offsets.push(0);
            out.priors.reserve(total(|d| d.priors.len()));
        }
        let mut seen = Vec::with_capacity(total(|d| d.seen.len()));
        seen.append(&mut early.seen);
        let mut sets: HashSet<Vec<u32>> = std::mem::take(&mut early.sets);
        let mut subdivided = std::mem::take(&mut early.subdivided);
        for (w, part) in bounds.windows(2).zip(parts) {
            // The part's records not stitched yet, and where their outputs begin.
            let (mut run, mut at) = (0..0, (0, 0, 0));
            for k in w[0]..w[1] {
                if decided_early(k) {
                    at = out.append(&part, run.clone(), at);
                    run = run.end..run.end;
                    let j = early_at[k] as usize;
                    let (c, e, q) = early_starts[j];
                    out.append(&early, j..j + 1, (c as usize, e as usize, q as usize));
                } else {
                    run.end += 1;
                }
            }
            out.append(&part, run, at);
            sets.extend(part.sets);
            subdivided.extend_from_slice(&part.subdivided);
            seen.extend_from_slice(&part.seen);
        }
        let Stitched {
            offsets,
            cand,
            parent_density,
            entries,
            stored_counts,
            prior_offsets,
            priors,
            ..
        } = out;
        subdivided.sort_unstable();
        subdivided.dedup();
        let brightest = brightest_of(&subdivided, seen);
        let mut conflict_sets: Vec<Vec<u32>> = sets.into_iter().collect();
        conflict_sets.sort_unstable();

        if self.leak_correction && !last {
            self.append_stored(&entries, &stored_counts, level);
        }
        self.cand_offsets = offsets;
        self.cand = cand;
        self.parent_density = parent_density;
        self.prior_offsets = prior_offsets;
        self.priors = priors;
        LevelOutput {
            entries: Some(LevelEntries { grid, entries }),
            summary: LevelSummary {
                grid: Some(grid),
                subdivided,
                conflict_sets,
                brightest,
                ceilings: Vec::new(),
            },
        }
    }

    fn append_stored(&mut self, entries: &[TransportEntry], counts: &[u32], level: u8) {
        if entries.is_empty() {
            return;
        }
        let mut offsets = Vec::with_capacity(self.pixels + 1);
        let mut stored = Vec::with_capacity(self.stored.len() + entries.len());
        offsets.push(0u32);
        let mut e = 0usize;
        for k in 0..self.pixels {
            let (a, b) = (
                self.stored_offsets[k] as usize,
                self.stored_offsets[k + 1] as usize,
            );
            stored.extend_from_slice(&self.stored[a..b]);
            for entry in &entries[e..e + counts[k] as usize] {
                stored.push((level, entry.block, entry.rgb));
            }
            e += counts[k] as usize;
            offsets.push(stored.len() as u32);
        }
        self.stored_offsets = offsets;
        self.stored = stored;
    }
}

/// Combines one pixel's measurements of a level with its measurements of
/// their parents. Light is additive, so a parent's children sum to it at
/// every pixel, and the parent's measurement (already combined with its own
/// parent's) is one more measurement of that sum: each child moves by its
/// share of the variance, `m_i += var_i / (var_P + sum_j var_j) * (P - sum_j
/// m_j)`, and its variance shrinks by the same factor (the best linear
/// unbiased estimate under the sum's constraint). A child measured alone
/// keeps its noise where its siblings hold little of the parent's light;
/// one that holds most of it gets about half the variance. `cand` are the
/// pixel's candidates (children at `level`, sorted), `priors` its
/// subdivided parents (sorted by block, with estimate and variance).
fn combine(
    level: u8,
    cand: &[u32],
    priors: &[(u32, Rgb, Rgb)],
    ms: &mut [Rgb],
    vars: &mut [Rgb],
    groups: &mut Vec<Option<usize>>,
    sums: &mut Vec<(Rgb, Rgb)>,
) {
    groups.clear();
    sums.clear();
    sums.resize(priors.len(), ([0.0; 3], [0.0; 3]));
    for (i, &c) in cand.iter().enumerate() {
        let parent = quad::parent(level, c);
        let g = priors.binary_search_by_key(&parent, |x| x.0).ok();
        if let Some(g) = g {
            for ch in 0..3 {
                sums[g].0[ch] += ms[i][ch];
                sums[g].1[ch] += vars[i][ch];
            }
        }
        groups.push(g);
    }
    for (i, g) in groups.iter().enumerate() {
        let Some(g) = *g else { continue };
        let (_, est, var) = priors[g];
        for ch in 0..3 {
            let denom = var[ch] + sums[g].1[ch];
            if denom > 0.0 && denom.is_finite() {
                let gain = vars[i][ch] / denom;
                ms[i][ch] += gain * (est[ch] - sums[g].0[ch]);
                vars[i][ch] *= 1.0 - gain;
            }
        }
    }
}

/// Up to this many measurements, [`brightest_of`] looks each block up
/// instead of sorting them (the same maxima either way).
const BRIGHTEST_BY_SEARCH: usize = 1 << 16;

/// The brightest value measured from each block of `subdivided` (sorted),
/// over every pixel that measured it above the floor, whether it subdivided
/// the block or stored it there.
fn brightest_of(subdivided: &[u32], mut seen: Vec<(u32, f32)>) -> Vec<f32> {
    let mut out = vec![0.0f32; subdivided.len()];
    if seen.len() <= BRIGHTEST_BY_SEARCH {
        // Few: each looked up (a camera of the orchestration bench, 5-12k at
        // its last levels, each agent at the same moment; sorting them took
        // a parallel sort's tasks).
        for &(b, v) in &seen {
            if let Ok(i) = subdivided.binary_search(&b) {
                out[i] = out[i].max(v);
            }
        }
        return out;
    }
    seen.par_sort_unstable_by_key(|x| x.0);
    let mut j = 0;
    for (b, o) in subdivided.iter().zip(out.iter_mut()) {
        while j < seen.len() && seen[j].0 < *b {
            j += 1;
        }
        while j < seen.len() && seen[j].0 == *b {
            *o = o.max(seen[j].1);
            j += 1;
        }
    }
    out
}

/// What decisions produced, per pixel decided in the order decided: its
/// children (the next level's candidates, with their parent's density), its
/// stored entries and (with a noise model) its subdivided blocks'
/// estimates; and, in no order, the conflict sets, the subdivided blocks and
/// every measurement above the floor.
#[derive(Default)]
struct Decided {
    children: Vec<u32>,
    cand: Vec<u32>,
    parent_density: Vec<f32>,
    entries: Vec<TransportEntry>,
    stored_counts: Vec<u32>,
    sets: HashSet<Vec<u32>>,
    subdivided: Vec<u32>,
    /// (block, value) of every measurement above the floor, for `brightest`.
    seen: Vec<(u32, f32)>,
    prior_counts: Vec<u32>,
    priors: Vec<(u32, Rgb, Rgb)>,
}

impl Decided {
    fn with_pixels(n: usize) -> Self {
        Decided {
            children: Vec::with_capacity(n),
            stored_counts: Vec::with_capacity(n),
            prior_counts: Vec::with_capacity(n),
            ..Default::default()
        }
    }
}

/// A level's per-pixel outputs, in pixel order, as `decide` stitches them.
struct Stitched {
    offsets: Vec<u32>,
    cand: Vec<u32>,
    parent_density: Vec<f32>,
    entries: Vec<TransportEntry>,
    stored_counts: Vec<u32>,
    prior_offsets: Vec<u32>,
    priors: Vec<(u32, Rgb, Rgb)>,
    with_priors: bool,
}

impl Stitched {
    /// Appends the pixels of records `r` of `d`, whose outputs (children,
    /// entries, estimates) begin at `at` in it; returns where the next
    /// record's begin.
    fn append(
        &mut self,
        d: &Decided,
        r: std::ops::Range<usize>,
        at: (usize, usize, usize),
    ) -> (usize, usize, usize) {
        let (c0, e0, q0) = at;
        let (mut c, mut e, mut q) = at;
        for i in r.clone() {
            c += d.children[i] as usize;
            e += d.stored_counts[i] as usize;
            q += d.prior_counts[i] as usize;
            self.offsets
                .push(c as u32 - c0 as u32 + self.cand.len() as u32);
            if self.with_priors {
                self.prior_offsets
                    .push(q as u32 - q0 as u32 + self.priors.len() as u32);
            }
        }
        self.cand.extend_from_slice(&d.cand[c0..c]);
        self.parent_density
            .extend_from_slice(&d.parent_density[c0..c]);
        self.entries.extend_from_slice(&d.entries[e0..e]);
        self.stored_counts.extend_from_slice(&d.stored_counts[r]);
        if self.with_priors {
            self.priors.extend_from_slice(&d.priors[q0..q]);
        }
        (c, e, q)
    }
}

/// A pixel's decision's working memory, kept from pixel to pixel.
#[derive(Default)]
struct Scratch {
    split: Vec<u32>,
    split_density: Vec<f32>,
    ms: Vec<Rgb>,
    vars: Vec<Rgb>,
    groups: Vec<Option<usize>>,
    sums: Vec<(Rgb, Rgb)>,
    kids: Vec<(u32, f32)>,
}

/// What candidate `c` of pixel `k`, lighting `block`, measured in the frame
/// that lit it (`[0; 3]`: unlit, or its frame never observed).
fn measured_in<'a>(
    values: &'a [FrameValues],
    slot_of: &'a [u32],
    frame_of_block: &'a [u32],
) -> impl Fn(usize, usize, u32) -> Rgb + Sync + 'a {
    move |c, k, block| {
        let f = frame_of_block
            .get(block as usize)
            .copied()
            .unwrap_or(u32::MAX);
        match values.get(f as usize) {
            Some(FrameValues::Image(v)) => v[k],
            Some(FrameValues::Lit(v)) => v[slot_of[c] as usize],
            _ => [0.0; 3],
        }
    }
}

/// What one frame measured: its whole image when it lights most pixels
/// (kept as the merge made it, no copy), else the values of the pixels it
/// lights, in its slot order.
enum FrameValues {
    Missing,
    Image(Vec<Rgb>),
    Lit(Vec<Rgb>),
}

impl PixelTracker for AdaptiveTracker {
    fn save_state(&self) -> Vec<u8> {
        let derived = self.candidates_follow_from_priors();
        super::save(&SavedState {
            projector: &self.projector,
            pixels: self.pixels,
            noise_floor: &self.noise_floor,
            store_below: &self.store_below,
            flood_peak: &self.flood_peak,
            parent_density: if derived { &[] } else { &self.parent_density },
            level: self.level,
            cand_offsets: &self.cand_offsets,
            cand: if derived { &[] } else { &self.cand },
            frame_of_block: &self.frame_of_block,
            frames: &self.frames,
            last: self.last,
            stored_offsets: &self.stored_offsets,
            stored: &self.stored,
            leak_correction: self.leak_correction,
            prior_offsets: &self.prior_offsets,
            priors: &self.priors,
        })
    }
    fn load_state(&mut self, state: &[u8]) -> Result<(), String> {
        *self = super::load(state)?;
        let candidates = *self.cand_offsets.last().unwrap_or(&0) as usize;
        if self.cand.len() != candidates {
            self.candidates_from_priors()?;
        }
        self.index_frames();
        Ok(())
    }

    fn calibrate(&mut self, flood: &[Rgb]) -> LevelOutput {
        assert_eq!(flood.len(), self.pixels);
        self.level = 0;
        self.cand_offsets = (0..=self.pixels as u32).collect();
        self.cand = vec![0; self.pixels];
        self.flood_peak = flood.iter().map(|&v| peak(v)).collect();
        self.parent_density = vec![0.0; self.pixels];
        self.prior_offsets.clear();
        self.priors.clear();
        let last = self.projector.finest_level() == 0;
        self.decide(last, |_, k, _| flood[k])
    }

    fn begin_level(&mut self, plan: &LevelPlan) {
        let BlockGrid::Quad { level } = plan.grid else {
            panic!("adaptive tracker given a {:?} level", plan.grid);
        };
        self.level = level;
        self.last = plan.last;
        self.frames = plan.frames.clone();
        // What a level of these frames can use (the rest is memory held).
        self.spare.truncate(plan.frames.len() + 1);
        let ids = plan.grid.id_count(self.projector) as usize;
        self.frame_of_block.clear();
        self.frame_of_block.resize(ids, u32::MAX);
        assert!(
            plan.frames.len() < u32::MAX as usize,
            "level with {} frames",
            plan.frames.len()
        );
        for (f, frame) in plan.frames.iter().enumerate() {
            if let Pattern::Blocks { ids, .. } = frame {
                for &id in ids {
                    self.frame_of_block[id as usize] = f as u32;
                }
            }
        }
        self.index_frames();
        // Each pixel's candidates lit by a frame of the level; a pixel with
        // none is ready at once.
        self.pending = vec![0; self.pixels];
        for &k in &self.lit_pixels {
            self.pending[k as usize] += 1;
        }
        self.observed.clear();
        self.ready = (0..self.pixels as u32)
            .filter(|&k| {
                self.pending[k as usize] == 0
                    && self.cand_offsets[k as usize] < self.cand_offsets[k as usize + 1]
            })
            .collect();
        self.early = Decided::default();
        self.early_at = vec![u32::MAX; self.pixels];
    }

    fn observe(&mut self, frame: usize, mut image: Vec<Rgb>) {
        assert_eq!(image.len(), self.pixels);
        let Some(&[from, to]) = self.lit_offsets.get(frame..frame + 2) else {
            return; // not a frame of this level: it lights no candidate
        };
        if !self.pending.is_empty() && matches!(self.values[frame], FrameValues::Missing) {
            self.observed.push(frame as u32);
        }
        let lit = &self.lit_pixels[from as usize..to as usize];
        let leaks = &self.leaks[frame];
        // Keeping the image costs at most twice the lit values' memory.
        self.values[frame] = if 2 * lit.len() >= self.pixels {
            for &(pos, leak) in leaks {
                let m = &mut image[lit[pos as usize] as usize];
                for ch in 0..3 {
                    m[ch] -= leak[ch];
                }
            }
            FrameValues::Image(image)
        } else {
            // A spare buffer of about the size (at most twice: a level of
            // many sparse frames keeps all of them), else fresh memory.
            let fits = |b: &Vec<Rgb>| (lit.len()..=2 * lit.len()).contains(&b.capacity());
            let mut values = match self.spare.iter().rposition(fits) {
                Some(i) => self.spare.swap_remove(i),
                None => Vec::with_capacity(lit.len()),
            };
            values.clear();
            values.par_extend(
                lit.par_iter()
                    .with_min_len(CHUNK)
                    .map(|&k| image[k as usize]),
            );
            // Kept for the next merge, unless nothing takes them back.
            if self.spare.len() <= self.frames.len() {
                self.spare.push(image);
            }
            for &(pos, leak) in leaks {
                let m = &mut values[pos as usize];
                for ch in 0..3 {
                    m[ch] -= leak[ch];
                }
            }
            FrameValues::Lit(values)
        };
    }

    fn set_measurement_noise(&mut self, noise: MeasurementNoise) {
        self.noise = Some(noise);
    }

    fn spare_image(&mut self) -> Option<Vec<Rgb>> {
        let i = self.spare.iter().rposition(|b| b.len() == self.pixels)?;
        Some(self.spare.swap_remove(i))
    }

    fn decide_ready(&mut self, max_pixels: usize) -> bool {
        if self.pending.is_empty() {
            return false;
        }
        for f in std::mem::take(&mut self.observed) {
            let (from, to) = (
                self.lit_offsets[f as usize] as usize,
                self.lit_offsets[f as usize + 1] as usize,
            );
            for &k in &self.lit_pixels[from..to] {
                let n = &mut self.pending[k as usize];
                *n -= 1;
                if *n == 0 {
                    self.ready.push(k);
                }
            }
        }
        let take = self.ready.len().min(max_pixels.max(1));
        let batch: Vec<u32> = self.ready.drain(self.ready.len() - take..).collect();
        let mut early = std::mem::take(&mut self.early);
        let mut early_at = std::mem::take(&mut self.early_at);
        let measured = measured_in(&self.values, &self.slot_of, &self.frame_of_block);
        let mut scratch = Scratch::default();
        for &k in &batch {
            early_at[k as usize] = early.children.len() as u32;
            self.decide_pixel(k as usize, self.last, &measured, &mut scratch, &mut early);
        }
        self.early = early;
        self.early_at = early_at;
        !self.ready.is_empty()
    }

    fn end_level(&mut self) -> LevelOutput {
        let values = std::mem::take(&mut self.values);
        let slot_of = std::mem::take(&mut self.slot_of);
        let frame_of_block = std::mem::take(&mut self.frame_of_block);
        let out = self.decide(self.last, measured_in(&values, &slot_of, &frame_of_block));
        self.pending.clear();
        self.observed.clear();
        self.ready.clear();
        self.frame_of_block = frame_of_block;
        for v in values {
            if let FrameValues::Image(b) | FrameValues::Lit(b) = v {
                self.spare.push(b);
            }
        }
        // Until the next level begins, no frame lights a candidate.
        self.lit_offsets.clear();
        self.lit_pixels.clear();
        self.leaks.clear();
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::Rng;

    /// Each subdivided block's brightest measurement, looked up (few
    /// measurements) or sorted (many), against every measurement compared.
    #[test]
    fn brightest_of_looks_up_few_and_sorts_many_alike() {
        let mut rng = Rng::new(5);
        let subdivided: Vec<u32> = (0..400u32).filter(|b| b % 3 != 1).collect();
        let seen: Vec<(u32, f32)> = (0..3000)
            .map(|_| {
                (
                    (rng.next_u64() % 420) as u32,
                    (rng.next_u64() % 1000) as f32 * 0.5,
                )
            })
            .collect();
        let want: Vec<f32> = subdivided
            .iter()
            .map(|&b| {
                seen.iter()
                    .filter(|s| s.0 == b)
                    .map(|s| s.1)
                    .fold(0.0, f32::max)
            })
            .collect();
        assert!(want.iter().filter(|&&v| v > 0.0).count() > 200);
        assert_eq!(brightest_of(&subdivided, seen.clone()), want);
        // Repeated past the lookup's limit (the same maxima), sorted instead.
        let many: Vec<(u32, f32)> = seen
            .iter()
            .cycle()
            .take(BRIGHTEST_BY_SEARCH + 7)
            .copied()
            .collect();
        assert_eq!(brightest_of(&subdivided, many), want);
    }

    /// The cameras' merged lists keep the same sets, with the same cameras,
    /// in the same order as a hash set of every set seen: sets shared by
    /// cameras (kept by the first), sets of other lengths and prefixes of
    /// each other, cameras with no sets; and unsorted lists take the hash set.
    #[test]
    fn conflict_sets_first_listed_by_merging_as_by_a_hash_set() {
        let mut rng = Rng::new(11);
        for round in 0..40 {
            let cameras = 1 + (rng.next_u64() % 6) as usize;
            let mut summaries: Vec<LevelSummary> = (0..cameras)
                .map(|_| {
                    let n = if rng.next_u64().is_multiple_of(5) {
                        0
                    } else {
                        rng.next_u64() % 60
                    };
                    let mut sets: Vec<Vec<u32>> = (0..n)
                        .map(|_| {
                            let len = 1 + (rng.next_u64() % 4) as usize;
                            let mut set: Vec<u32> =
                                (0..len).map(|_| (rng.next_u64() % 12) as u32).collect();
                            set.sort_unstable();
                            set.dedup();
                            set
                        })
                        .collect();
                    sets.sort_unstable();
                    sets.dedup();
                    LevelSummary {
                        conflict_sets: sets,
                        ..Default::default()
                    }
                })
                .collect();
            if round % 4 == 3 {
                // Not sorted: the hash set's path.
                for s in &mut summaries {
                    s.conflict_sets.reverse();
                }
            }
            let mut seen = HashSet::new();
            let want: Vec<(usize, &[u32])> = summaries
                .iter()
                .enumerate()
                .flat_map(|(c, s)| s.conflict_sets.iter().map(move |set| (c, &set[..])))
                .filter(|(_, set)| seen.insert(*set))
                .collect();
            let got = first_listed(&summaries);
            assert_eq!(got, want, "round {round}");
            let listed: usize = summaries.iter().map(|s| s.conflict_sets.len()).sum();
            if round == 0 {
                assert!(want.len() < listed, "some sets are shared");
            }
        }
    }

    /// Lit pixels of a pattern in a rectangle, counted on its raster: the
    /// reference the nested-quad leaks are checked against.
    fn lit_in(raster: &[u8], p: ProjectorSize, r: crate::geometry::Rect) -> u32 {
        (r.y0..r.y1)
            .flat_map(|y| (r.x0..r.x1).map(move |x| (y * p.width + x) as usize))
            .map(|j| raster[j] as u32)
            .sum()
    }

    /// Light transport rows of `pixels` camera pixels: a faint glow from every
    /// projector pixel and three bright ones each.
    fn glowing_rows(p: ProjectorSize, pixels: usize, seed: u64) -> Vec<Vec<f32>> {
        let mut rng = Rng::new(seed);
        (0..pixels)
            .map(|_| {
                let glow = 0.002 * rng.uniform();
                let mut row = vec![glow; p.pixels()];
                for _ in 0..3 {
                    let j = (rng.next_u64() % p.pixels() as u64) as usize;
                    row[j] += rng.uniform();
                }
                row
            })
            .collect()
    }

    /// What the camera pixels of `rows` see of a projector raster (in three
    /// channels of different weights).
    fn render(rows: &[Vec<f32>], raster: &[u8]) -> Vec<Rgb> {
        rows.iter()
            .map(|r| {
                let v: f32 = r.iter().zip(raster).map(|(t, &on)| t * on as f32).sum();
                [v, 0.5 * v, 0.25 * v]
            })
            .collect()
    }

    /// Glowing light on a 13x7 projector seen by 40 pixels, and a linear
    /// sensor's measurement noise from flat darks: the scene of the tests
    /// whose levels are combined.
    fn glowing_with_noise() -> (ProjectorSize, usize, Vec<Vec<f32>>, MeasurementNoise) {
        use crate::hdr::{DarkReference, MergeParams};
        let p = ProjectorSize::new(13, 7);
        let pixels = 40;
        let response = crate::sim::SensorModel::default().response();
        let darks = crate::benchdata::flat_darks(&[1000, 4000, 16000], pixels, 2);
        let noise = DarkReference::from_frames(&darks, &response).measurement_noise(
            1.0,
            &response,
            &MergeParams { headroom_dn: 16.0 },
        );
        (p, pixels, glowing_rows(p, pixels, 9), noise)
    }

    /// Pixels decided during a level, in batches of any size between frames
    /// observed in any order, give the level the output (entries, summary)
    /// and the state (the next level's candidates and estimates) that
    /// deciding every pixel at its end gives: over a whole capture of glowing
    /// light, levels combined with a noise model.
    #[test]
    fn deciding_pixels_as_their_frames_come_in_changes_nothing() {
        let (p, pixels, rows, noise) = glowing_with_noise();
        let render = |raster: &[u8]| render(&rows, raster);
        // `batch`: pixels decided after each frame (`None`: none).
        let run = |batch: Option<usize>| {
            let rule = StoreRule::threshold(8.0);
            let mut tracker = AdaptiveTracker::new(p, pixels, 0.01.into(), Some(rule));
            tracker.set_measurement_noise(noise.clone());
            let mut planner = AdaptivePlanner::new(p, Colouring::Dsatur);
            let mut raster = vec![1u8; p.pixels()];
            let mut summary = tracker.calibrate(&render(&raster)).summary;
            let mut rng = Rng::new(3);
            let (mut levels, mut early) = (Vec::new(), Vec::new());
            while let Some(plan) = planner.next_level(std::slice::from_ref(&summary)) {
                tracker.begin_level(&plan);
                let mut order: Vec<usize> = (0..plan.frames.len()).collect();
                for i in (1..order.len()).rev() {
                    order.swap(i, (rng.next_u64() % (i as u64 + 1)) as usize);
                }
                for f in order {
                    plan.frames[f].rasterize(p, &mut raster);
                    tracker.observe(f, render(&raster));
                    if let Some(b) = batch {
                        tracker.decide_ready(b);
                    }
                }
                early.push(tracker.early.children.len());
                let out = tracker.end_level();
                summary = out.summary.clone();
                levels.push((out, tracker.save_state()));
            }
            (levels, early)
        };
        let (at_end, none) = run(None);
        assert!(at_end.len() >= 3, "{} levels", at_end.len());
        assert!(none.iter().all(|&n| n == 0));
        assert!(at_end
            .iter()
            .any(|(o, _)| o.entries.as_ref().is_some_and(|e| !e.entries.is_empty())));
        for batch in [1, 3, usize::MAX] {
            let (levels, early) = run(Some(batch));
            // Some pixels of some level decided early; in small batches not
            // every one (the rest at the end), with no bound every one.
            assert!(early.iter().any(|&n| n > 0), "batch {batch}: {early:?}");
            assert_eq!(
                early.iter().all(|&n| n == pixels),
                batch == usize::MAX,
                "batch {batch}: {early:?}"
            );
            assert!(levels == at_end, "batch {batch}");
        }
    }

    #[test]
    fn a_saved_state_leaves_out_the_candidates_its_priors_give_and_restores_them() {
        let (p, pixels, rows, noise) = glowing_with_noise();
        let render = |raster: &[u8]| render(&rows, raster);
        for combined in [true, false] {
            let rule = StoreRule::threshold(8.0);
            let mut tracker = AdaptiveTracker::new(p, pixels, 0.01.into(), Some(rule));
            if combined {
                tracker.set_measurement_noise(noise.clone());
            }
            let mut planner = AdaptivePlanner::new(p, Colouring::Dsatur);
            let mut raster = vec![1u8; p.pixels()];
            let mut summary = tracker.calibrate(&render(&raster)).summary;
            // The state between levels (the calibration first): without the
            // candidates where its priors give them (the levels combined),
            // else the whole state in the derived encoding (the mirror's
            // fields in its order); restored the same either way.
            let mut lean = 0;
            let mut check = |tracker: &AdaptiveTracker, what: &str| {
                let state = tracker.save_state();
                let full = super::super::save(tracker);
                if combined && !tracker.cand.is_empty() {
                    // At least the densities' 4 bytes a candidate fewer.
                    assert!(state.len() + 4 * tracker.cand.len() <= full.len(), "{what}");
                    lean += 1;
                } else {
                    assert_eq!(state, full, "{what}");
                }
                let mut restored = AdaptiveTracker::new(p, pixels, 0.01.into(), Some(rule));
                restored.load_state(&state).unwrap();
                assert_eq!(restored.cand_offsets, tracker.cand_offsets, "{what}");
                assert_eq!(restored.cand, tracker.cand, "{what}");
                assert_eq!(restored.parent_density, tracker.parent_density, "{what}");
                assert_eq!(restored.priors, tracker.priors, "{what}");
                assert_eq!(restored.save_state(), state, "{what}");
            };
            check(&tracker, "the calibration");
            while let Some(plan) = planner.next_level(std::slice::from_ref(&summary)) {
                tracker.begin_level(&plan);
                for (f, frame) in plan.frames.iter().enumerate() {
                    frame.rasterize(p, &mut raster);
                    tracker.observe(f, render(&raster));
                }
                summary = tracker.end_level().summary;
                if !plan.last {
                    check(&tracker, &format!("level {}", plan.index));
                }
            }
            assert_eq!(
                lean > 0,
                combined,
                "combined {combined}: {lean} lean states"
            );
        }
        // A state whose candidates are gone and whose priors cannot give
        // them back is refused, naming why.
        let mut t = AdaptiveTracker::new(p, pixels, 0.01.into(), None);
        t.calibrate(&vec![[1.0; 3]; pixels]);
        t.cand.clear();
        let state = super::super::save(&t);
        let err = AdaptiveTracker::new(p, pixels, 0.01.into(), None)
            .load_state(&state)
            .unwrap_err();
        assert!(err.contains("tracker state"), "{err}");
    }

    /// A hand-computed combination: parent 10 (variance 1), children measured
    /// 3 and 5 (variance 1 each): the 2 missing go to each child by a third,
    /// and each variance drops by a third. A child of a parent the pixel did
    /// not subdivide keeps its measurement.
    #[test]
    fn combining_moves_children_by_their_share_of_the_variance() {
        // Level 2 is a 4x4 grid: blocks 0 and 1 are children of block 0 of
        // level 1, block 2 of block 1.
        let priors = [(0u32, [10.0f32; 3], [1.0f32; 3])];
        let mut ms = vec![[3.0f32, 3.0, 3.0], [5.0, 5.0, 5.0], [7.0, 7.0, 7.0]];
        let mut vars = vec![[1.0f32; 3], [1.0; 3], [1.0; 3]];
        let (mut groups, mut sums) = (Vec::new(), Vec::new());
        combine(
            2,
            &[0, 1, 2],
            &priors,
            &mut ms,
            &mut vars,
            &mut groups,
            &mut sums,
        );
        for ch in 0..3 {
            assert!((ms[0][ch] - 11.0 / 3.0).abs() < 1e-6, "{ms:?}");
            assert!((ms[1][ch] - 17.0 / 3.0).abs() < 1e-6, "{ms:?}");
            assert!((vars[0][ch] - 2.0 / 3.0).abs() < 1e-6, "{vars:?}");
        }
        assert_eq!((ms[2], vars[2]), ([7.0; 3], [1.0; 3]));
    }

    /// The combination is unbiased and has the variance it reports, lower
    /// than a child's own: children of true light 6, 3, 1 and 0 and their
    /// parent measured with shot and read noise, 40,000 draws.
    #[test]
    fn combined_children_are_unbiased_with_the_variance_they_report() {
        use crate::sim::rng::Normals;
        let truth = [6.0f32, 3.0, 1.0, 0.0];
        let var = |t: f32| 0.05 * t + 0.01;
        let parent: f32 = truth.iter().sum();
        let mut normals = Normals::new(Rng::new(7));
        let n = 40_000;
        let (mut sum, mut sq, mut reported) = ([0.0f64; 4], [0.0f64; 4], [0.0f64; 4]);
        let (mut groups, mut sums) = (Vec::new(), Vec::new());
        for _ in 0..n {
            let p = parent + var(parent).sqrt() * normals.draw();
            let priors = [(0u32, [p; 3], [var(parent); 3])];
            let mut ms: Vec<Rgb> = truth
                .iter()
                .map(|&t| [t + var(t).sqrt() * normals.draw(); 3])
                .collect();
            let mut vars: Vec<Rgb> = truth.iter().map(|&t| [var(t); 3]).collect();
            combine(
                1,
                &[0, 1, 2, 3],
                &priors,
                &mut ms,
                &mut vars,
                &mut groups,
                &mut sums,
            );
            for i in 0..4 {
                let e = (ms[i][0] - truth[i]) as f64;
                sum[i] += e;
                sq[i] += e * e;
                reported[i] += vars[i][0] as f64;
            }
        }
        for i in 0..4 {
            let (mean, measured) = (sum[i] / n as f64, sq[i] / n as f64);
            let expected = reported[i] / n as f64;
            let se = (measured / n as f64).sqrt();
            assert!(mean.abs() < 4.0 * se, "child {i}: bias {mean} (se {se})");
            assert!(
                (measured / expected - 1.0).abs() < 0.05,
                "child {i}: variance {measured}, reported {expected}"
            );
            assert!(expected < var(truth[i]) as f64, "child {i}");
        }
        // The brightest child holds half the parent's variance: it drops by
        // 0.31 / (0.51 + 0.54) of its own.
        let gain = var(6.0) / (var(parent) + truth.iter().map(|&t| var(t)).sum::<f32>());
        assert!((reported[0] / n as f64 / var(6.0) as f64 - (1.0 - gain) as f64).abs() < 1e-4);
    }

    /// A level of more frames than a `u16` counts (the paper's greedy colouring
    /// at the pixel level of a 1024x768 projector makes 103,762) is tracked as
    /// the same level without the extra frames: every real frame is padded
    /// behind 70,000 empty ones, at every level of a capture.
    #[test]
    fn a_level_of_more_than_65535_frames_is_tracked_like_a_short_one() {
        let p = ProjectorSize::new(13, 7);
        let pixels = 12;
        let rows = glowing_rows(p, pixels, 5);
        let render = |raster: &[u8]| render(&rows, raster);
        let run = |pad: usize| {
            let rule = StoreRule::threshold(8.0);
            let mut tracker = AdaptiveTracker::new(p, pixels, 0.01.into(), Some(rule));
            let mut planner = AdaptivePlanner::new(p, Colouring::Dsatur);
            let mut raster = vec![1u8; p.pixels()];
            let mut summary = tracker.calibrate(&render(&raster)).summary;
            let mut outputs = Vec::new();
            while let Some(mut plan) = planner.next_level(std::slice::from_ref(&summary)) {
                let empty = Pattern::Blocks {
                    grid: plan.grid,
                    ids: Vec::new(),
                };
                plan.frames.splice(0..0, std::iter::repeat_n(empty, pad));
                tracker.begin_level(&plan);
                for (f, pattern) in plan.frames.iter().enumerate().skip(pad) {
                    pattern.rasterize(p, &mut raster);
                    tracker.observe(f, render(&raster));
                }
                let out = tracker.end_level();
                summary = out.summary.clone();
                outputs.push(out);
            }
            outputs
        };
        let short = run(0);
        assert!(short.len() >= 3, "{} levels", short.len());
        assert!(short
            .iter()
            .any(|o| o.entries.as_ref().is_some_and(|e| !e.entries.is_empty())));
        assert_eq!(run(70_000), short);
    }

    /// Every frame's leak, for every pixel it measures, is what its raster
    /// lights of the blocks that pixel stored, times their values; on a
    /// projector whose sides are not powers of two (uneven blocks), over a
    /// whole capture of random light with faint glow (blocks stored at every
    /// level).
    #[test]
    fn leaks_are_the_lit_share_of_the_stored_blocks_on_the_raster() {
        // Small, and large enough that a frame's pixels have stored blocks
        // that other frames reach and it does not.
        for (w, h, pixels, seed) in [(13, 7, 40, 3), (40, 29, 120, 5), (64, 48, 200, 9)] {
            leaks_match_the_raster(ProjectorSize::new(w, h), pixels, seed);
        }
    }

    fn leaks_match_the_raster(p: ProjectorSize, pixels: usize, seed: u64) {
        let rows = glowing_rows(p, pixels, seed);
        let render = |raster: &[u8]| render(&rows, raster);
        let floor = 0.01;
        let rule = StoreRule::threshold(8.0);
        let mut tracker = AdaptiveTracker::new(p, pixels, floor.into(), Some(rule));
        let mut planner = AdaptivePlanner::new(p, Colouring::Dsatur);
        let mut raster = vec![1u8; p.pixels()];
        let mut summary = tracker.calibrate(&render(&raster)).summary;
        let (mut checked, mut leaking) = (0, 0);
        while let Some(plan) = planner.next_level(std::slice::from_ref(&summary)) {
            tracker.begin_level(&plan);
            for (f, pattern) in plan.frames.iter().enumerate() {
                pattern.rasterize(p, &mut raster);
                let (from, to) = (tracker.lit_offsets[f], tracker.lit_offsets[f + 1]);
                let got: std::collections::HashMap<u32, Rgb> =
                    tracker.leaks[f].iter().copied().collect();
                for (pos, &k) in tracker.lit_pixels[from as usize..to as usize]
                    .iter()
                    .enumerate()
                {
                    let k = k as usize;
                    let (a, b) = (
                        tracker.stored_offsets[k] as usize,
                        tracker.stored_offsets[k + 1] as usize,
                    );
                    let mut want = [0.0f32; 3];
                    for &(l, id, v) in &tracker.stored[a..b] {
                        let r = BlockGrid::Quad { level: l }.rect(id, p);
                        let share = lit_in(&raster, p, r) as f32 / r.area() as f32;
                        for ch in 0..3 {
                            want[ch] += v[ch] * share;
                        }
                    }
                    let have = got.get(&(pos as u32)).copied().unwrap_or([0.0; 3]);
                    for ch in 0..3 {
                        assert!(
                            (have[ch] - want[ch]).abs() <= 1e-6 * (1.0 + want[ch].abs()),
                            "level {} frame {f} pixel {k}: leak {have:?}, raster says {want:?}",
                            plan.index
                        );
                    }
                    checked += 1;
                    leaking += (want[0] > 0.0) as usize;
                }
                tracker.observe(f, render(&raster));
            }
            summary = tracker.end_level().summary;
        }
        assert!(
            leaking > 20 && checked > 2 * leaking,
            "{leaking} of {checked} measurements leak: the capture does not exercise the check"
        );
    }
}

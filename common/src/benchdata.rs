//! The inputs of the kernel benchmarks, built in one place for both of their
//! users: `coordinator bench` (one table of figures against references taken in
//! the same run, `docs/performance.md`) and the criterion benches in
//! `common/benches/kernels.rs` (`cargo bench -p common`), which time the same
//! kernels on the same inputs with criterion's statistics.
//!
//! Every builder is deterministic (fixed seeds), so two runs time the same work.

use crate::acquisition::{LevelPlan, LevelSummary, PixelTracker, Rgb, Scheme, TransportEntry};
use crate::capture::capture_in_process;
use crate::column::EncodeOptions;
use crate::config::RigConfig;
use crate::geometry::{BlockGrid, ProjectorSize};
use crate::hdr::{
    merge, merge_into, DarkReference, MeasurementNoise, MergeParams, RawFrame, SensorResponse,
};
use crate::sim::{SceneKind, SensorModel, SimCamera, SimScene};
use crate::transport::Transport;
use rayon::prelude::*;
use std::sync::Arc;

/// The planner's input: one level of `4 * 512 * 512` (1M) candidate blocks
/// under a 1024 x 1024 projector, with the conflict sets of four 640 x 480
/// cameras, each of whose pixels sees a 2 x 2 neighbourhood of parent blocks
/// (offset per camera, so the cameras' sets differ).
pub struct PlannerInput {
    pub projector: ProjectorSize,
    /// The quad level of the parents whose children are coloured.
    pub parent_level: u8,
    /// One summary per camera.
    pub summaries: Vec<LevelSummary>,
}

impl PlannerInput {
    /// Candidate blocks of the level (four children per parent).
    pub fn candidate_blocks(&self) -> usize {
        self.summaries[0].subdivided.len() * 4
    }

    /// Conflict sets over all cameras.
    pub fn conflict_sets(&self) -> usize {
        self.summaries.iter().map(|s| s.conflict_sets.len()).sum()
    }
}

pub fn planner_input() -> PlannerInput {
    let parent_level = 9u8; // 512 x 512 parents, 1M children
    let n = 1u32 << parent_level;
    let all: Vec<u32> = (0..n * n).collect();
    let summaries = (0..4u32)
        .map(|cam| {
            let mut sets: Vec<Vec<u32>> = (0..640u32 * 480)
                .map(|k| {
                    let (x, y) = (k % 640, k / 640);
                    let bx = ((x * (n - 1)) / 639 + cam) % (n - 1);
                    let by = ((y * (n - 1)) / 479 + cam / 2) % (n - 1);
                    vec![
                        by * n + bx,
                        by * n + bx + 1,
                        (by + 1) * n + bx,
                        (by + 1) * n + bx + 1,
                    ]
                })
                .collect();
            sets.sort_unstable();
            sets.dedup();
            LevelSummary {
                grid: Some(BlockGrid::Quad {
                    level: parent_level,
                }),
                subdivided: all.clone(),
                conflict_sets: sets,
                ..Default::default()
            }
        })
        .collect();
    PlannerInput {
        projector: ProjectorSize::new(1024, 1024),
        parent_level,
        summaries,
    }
}

/// One frame's work on an agent: a bracket of four exposures (1, 4, 16, 64
/// ms) of noise-like raw values, its dark reference, and two hierarchical
/// trackers at quad level 3 of a 1024 x 768 projector, ready for their
/// frames. Each lit pixel has 64 candidates, one per frame. In `every_pixel`
/// each frame lights every pixel (the tracker keeps the frame's image); in
/// `some_pixels` it lights 7 pixels of every 16, the most that the tracker
/// still gathers value by value (its worst case per frame).
pub struct AgentInput {
    pub raw: Vec<RawFrame>,
    pub dark: DarkReference,
    pub response: SensorResponse,
    pub params: MergeParams,
    pub every_pixel: AtLevel,
    pub some_pixels: AtLevel,
}

/// A tracker and the level it has begun.
pub struct AtLevel {
    pub tracker: Box<dyn PixelTracker>,
    pub plan: LevelPlan,
}

impl AtLevel {
    /// Observes `image` as the level's next frame (cycling).
    pub fn observe(&mut self, frame: usize, image: Vec<Rgb>) {
        let frames = self.plan.frames.len();
        self.tracker.observe(frame % frames, image);
    }
}

impl AgentInput {
    /// The HDR merge of the bracket, into fresh memory.
    pub fn merge(&self) -> Vec<Rgb> {
        merge(&self.raw, &self.dark, &self.response, &self.params)
    }

    /// The HDR merge of the bracket into `out` (a buffer used before).
    pub fn merge_into(&self, out: &mut [Rgb]) {
        merge_into(&self.raw, &self.dark, &self.response, &self.params, out)
    }

    /// The reference: one pass over the bracket's bytes, on all cores (a sum
    /// of every sample).
    pub fn memory_pass(&self) -> u64 {
        self.raw
            .iter()
            .map(|f| {
                f.data
                    .par_iter()
                    .map(|v| v[0] as u64 + v[1] as u64 + v[2] as u64)
                    .sum::<u64>()
            })
            .sum()
    }

    /// Bytes of the bracket's raw frames: what one memory pass reads.
    pub fn bracket_bytes(&self) -> usize {
        self.raw.iter().map(|f| f.data.len() * 6).sum()
    }
}

/// `repeats` dark brackets of `exposures_us` from a sensor of `pixels`
/// pixels that each read 64 DN in every channel (its bias, no noise).
pub fn flat_darks(exposures_us: &[u32], pixels: usize, repeats: usize) -> Vec<Vec<RawFrame>> {
    (0..repeats)
        .map(|_| {
            exposures_us
                .iter()
                .map(|&e| RawFrame {
                    exposure_us: e,
                    gain: 1.0,
                    data: vec![[64, 64, 64]; pixels],
                })
                .collect()
        })
        .collect()
}

pub fn agent_input(w: u32, h: u32) -> AgentInput {
    let pixels = (w * h) as usize;
    let exposures = [1000u32, 4000, 16000, 64000];
    let sensor = SensorModel::default();
    let response = sensor.response();
    let mut rng = crate::sim::Rng::new(7);
    let raw: Vec<RawFrame> = exposures
        .iter()
        .map(|&e| RawFrame {
            exposure_us: e,
            gain: 1.0,
            data: (0..pixels)
                .map(|_| {
                    let v = (64.0 + rng.uniform() * 3000.0) as u16;
                    [v, v / 2 + 64, v / 3 + 64]
                })
                .collect(),
        })
        .collect();
    let dark = DarkReference::from_frames(&flat_darks(&exposures, pixels, 2), &response);
    let params = MergeParams { headroom_dn: 16.0 };
    let flood = merge(&raw, &dark, &response, &params);
    // As the pipeline sets it up: levels combined (`capture.combine_levels`).
    let noise = dark.measurement_noise(1.0, &response, &params);
    let every_pixel = at_level_3(&flood, &noise);
    let mut some = flood;
    for (k, v) in some.iter_mut().enumerate() {
        if k % 16 >= 7 {
            *v = [0.0; 3];
        }
    }
    let some_pixels = at_level_3(&some, &noise);
    AgentInput {
        raw,
        dark,
        response,
        params,
        every_pixel,
        some_pixels,
    }
}

/// A hierarchical tracker calibrated on `flood` and taken to quad level 3,
/// every frame of the levels before showing `flood` again, its levels
/// combined with `noise` as a capture's are.
fn at_level_3(flood: &[Rgb], noise: &MeasurementNoise) -> AtLevel {
    let p = ProjectorSize::new(1024, 768);
    let scheme = Scheme::from_name("hierarchical").expect("a built-in scheme");
    let mut tracker = scheme.tracker(p, flood.len(), 1e-4);
    tracker.set_measurement_noise(noise.clone());
    let out = tracker.calibrate(flood);
    let mut planner = scheme.planner(p);
    let mut plan = planner.next_level(&[out.summary]).expect("a first level");
    for _ in 0..2 {
        tracker.begin_level(&plan);
        for f in 0..plan.frames.len() {
            tracker.observe(f, flood.to_vec());
        }
        let s = tracker.end_level().summary;
        match planner.next_level(&[s]) {
            Some(next) => plan = next,
            None => break,
        }
    }
    tracker.begin_level(&plan);
    AtLevel { tracker, plan }
}

/// The codec's input: the T of a captured plane (one 160 x 120 camera, the
/// demo projector), one entry list per level, and the options an agent
/// encodes them with (values rounded to `capture.quantise_sigmas` of the
/// noise and to `capture.value_bits` mantissa bits).
pub struct CodecInput {
    pub levels: Vec<Vec<TransportEntry>>,
    pub opts: EncodeOptions,
}

impl CodecInput {
    pub fn entries(&self) -> usize {
        self.levels.iter().map(|l| l.len()).sum()
    }
}

pub fn codec_input() -> CodecInput {
    let mut cfg = RigConfig::demo();
    cfg.scene.kind = SceneKind::Plane;
    cfg.set_cameras(1, 160, 120);
    let scene = Arc::new(SimScene::build(cfg.scene_params()).expect("the demo scene builds"));
    let mut cams = vec![SimCamera::for_rig(scene, 0, 0, cfg.sensor.clone(), 1)];
    let c = capture_in_process(&mut cams, &cfg.capture, &mut |_| {});
    let levels = c.transport.cameras[0]
        .levels
        .iter()
        .map(|l| {
            let mut v = Vec::new();
            for i in 0..l.blocks.len() {
                let (pix, vals) = l.column(i);
                for (&pixel, &rgb) in pix.iter().zip(vals) {
                    v.push(TransportEntry {
                        block: l.blocks[i],
                        pixel,
                        rgb,
                    });
                }
            }
            v
        })
        .collect();
    let quantum = c.stats.noise_floor[0] * cfg.capture.quantise_sigmas / cfg.capture.noise_sigmas;
    CodecInput {
        levels,
        opts: EncodeOptions {
            quantum,
            mantissa_bits: cfg.capture.value_bits,
            ..Default::default()
        },
    }
}

/// The relighting input: the T captured by `cameras` cameras of 80 x 60 (a
/// mirror array's sub-views) of the demo scene under a 128 x 96 projector.
pub fn relight_input(cameras: usize) -> Transport {
    let mut cfg = RigConfig::demo();
    cfg.projector.width = 128;
    cfg.projector.height = 96;
    cfg.set_cameras(cameras, 80, 60);
    let scene = Arc::new(SimScene::build(cfg.scene_params()).expect("the demo scene builds"));
    let mut cams: Vec<SimCamera> = (0..cameras)
        .map(|i| SimCamera::for_rig(scene.clone(), i, i, cfg.sensor.clone(), 1))
        .collect();
    capture_in_process(&mut cams, &cfg.capture, &mut |_| {}).transport
}

/// Bytes a dual image reads from `t`: every entry's pixel id and RGB, the
/// column pointers and block ids.
pub fn transport_bytes(t: &Transport) -> u64 {
    t.cameras
        .iter()
        .flat_map(|c| &c.levels)
        .map(|l| (l.pixels.len() * 16 + l.indptr.len() * 8 + l.blocks.len() * 4) as u64)
        .sum()
}

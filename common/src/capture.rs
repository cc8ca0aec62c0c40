//! A whole capture in one process, with no network: the planner, one tracker per
//! camera and the simulated cameras, driven frame by frame. This is the
//! reference the networked runtime must reproduce, and what the capture-core tests
//! and the in-process demo run. Also the evaluation of a measured T against the
//! simulated scene's ground truth.

use crate::acquisition::{LevelPlan, LevelSummary, Rgb, Scheme};
use crate::brackets::BracketPlanner;
use crate::geometry::BlockGrid;
use crate::hdr::{Bracket, RawFrame};
use crate::pattern::Pattern;
use crate::pipeline::CameraPipeline;
use crate::relight::{self, Reconstruction};
use crate::sim::{Light, Region, Rng, SimCamera, SimScene};
use crate::transport::{CameraTransport, Transport};
use serde::{Deserialize, Serialize};
use std::time::Instant;

/// How a capture measures.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CaptureSettings {
    pub scheme: Scheme,
    pub bracket: Bracket,
    /// Noise floor, in standard deviations of the dark frame's temporal noise.
    #[serde(default = "default_noise_sigmas")]
    pub noise_sigmas: f32,
    /// Dark brackets averaged into the dark reference (two or more give the noise).
    #[serde(default = "default_dark_repeats")]
    pub dark_repeats: u32,
    /// Energy renormalisation against the floodlit frame (Section 3.4).
    #[serde(default)]
    pub renormalise: bool,
    /// Samples within this many DN of saturation get zero HDR weight.
    #[serde(default = "default_headroom")]
    pub headroom_dn: f32,
    /// The cameras' response: `linear`, or `recover` it from the floodlit bracket
    /// (Debevec-Malik) for a sensor that is not linear.
    #[serde(default)]
    pub response: ResponseMode,
    /// Plan each level frame's exposures from the parent level's measurements
    /// (see [`crate::brackets`]); off, every level frame takes the whole
    /// calibrated bracket (the configured one, extended downwards as far as
    /// the floodlit frame needed).
    #[serde(default = "yes")]
    pub plan_brackets: bool,
    /// A frame's exposures must hold this multiple of its brightest parent's
    /// value without saturating.
    #[serde(default = "default_bracket_margin")]
    pub bracket_margin: f32,
    /// Agents round the T values they send to multiples of at most this many
    /// standard deviations of their camera's dark noise (at the longest
    /// exposure: the least noise any value has); 0 keeps every f16 bit.
    #[serde(default = "default_quantise_sigmas")]
    pub quantise_sigmas: f32,
    /// Agents keep this many of the f16 mantissa bits of the T values they
    /// send (7..=10): 7 rounds to 0.39% at most (0.23% RMS), below the shot
    /// noise of a full pixel on a sensor of up to 65,000 electrons (0.39%),
    /// and well below that of the 12,000-electron simulated one (0.91%).
    #[serde(default = "default_value_bits")]
    pub value_bits: u8,
    /// Combine each level's measurements with the level before it (a block's
    /// children sum to it at every pixel, so its measurement is one more of
    /// their light), weighing them by their variance; off, each level's
    /// values are what its frames measured, as in the paper.
    #[serde(default = "yes")]
    pub combine_levels: bool,
}

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ResponseMode {
    #[default]
    Linear,
    Recover,
}

fn default_noise_sigmas() -> f32 {
    5.0
}
fn default_dark_repeats() -> u32 {
    2
}
fn default_headroom() -> f32 {
    16.0
}
fn yes() -> bool {
    true
}
fn default_bracket_margin() -> f32 {
    2.0
}
fn default_quantise_sigmas() -> f32 {
    0.5
}
fn default_value_bits() -> u8 {
    7
}

impl CaptureSettings {
    /// The scheme's planner, its colouring's tabu search given as much work
    /// a level as one pattern of the configured bracket exposes for, at the
    /// rate `colouring::TABU_WORK_PER_US` (at most `TABU_WORK_BUDGET`): 3.1M
    /// for 12.5 ms patterns, 21M for the demo's 85 ms bracket. Under load the
    /// work can take longer than the exposure it stands for: on the
    /// orchestration bench at 16 agents, its level of 1024 blocks, where the
    /// search fails, is planned in 22-24 ms with its 3.1M (40-45 ms before
    /// the search's lists of shared cliques; docs/performance.md,
    /// Orchestration, session 15 of 2026-12-20).
    pub fn planner(
        &self,
        p: crate::geometry::ProjectorSize,
    ) -> Box<dyn crate::acquisition::Planner> {
        use crate::colouring::{TABU_WORK_BUDGET, TABU_WORK_PER_US};
        let exposed: u64 = self.bracket.exposures_us.iter().map(|&e| e as u64).sum();
        self.scheme
            .planner_within(p, (exposed * TABU_WORK_PER_US).min(TABU_WORK_BUDGET))
    }

    pub fn new(scheme: Scheme, bracket: Bracket) -> Self {
        CaptureSettings {
            scheme,
            bracket,
            noise_sigmas: default_noise_sigmas(),
            dark_repeats: default_dark_repeats(),
            renormalise: false,
            headroom_dn: default_headroom(),
            response: ResponseMode::Linear,
            plan_brackets: true,
            bracket_margin: default_bracket_margin(),
            quantise_sigmas: default_quantise_sigmas(),
            value_bits: default_value_bits(),
            combine_levels: true,
        }
    }

    pub fn validate(&self) -> Result<(), String> {
        self.bracket.validate()?;
        if self.noise_sigmas.is_nan() || self.noise_sigmas <= 0.0 {
            return Err(format!(
                "noise_sigmas {} must be positive",
                self.noise_sigmas
            ));
        }
        if !(self.bracket_margin.is_finite() && self.bracket_margin > 0.0) {
            return Err(format!(
                "bracket_margin {} must be a positive number",
                self.bracket_margin
            ));
        }
        if !(self.quantise_sigmas.is_finite() && (0.0..=4.0).contains(&self.quantise_sigmas)) {
            return Err(format!(
                "quantise_sigmas {} must be between 0 and 4",
                self.quantise_sigmas
            ));
        }
        if !(7..=10).contains(&self.value_bits) {
            return Err(format!(
                "value_bits {} must be between 7 and 10",
                self.value_bits
            ));
        }
        if self.dark_repeats == 0 {
            return Err("dark_repeats must be at least 1".into());
        }
        Ok(())
    }
}

/// Figures of one level.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LevelStats {
    pub index: u32,
    pub grid: BlockGrid,
    pub frames: usize,
    pub blocks_lit: usize,
    pub nnz: usize,
    pub wall_s: f64,
}

impl LevelStats {
    /// The figures of a level shown as `plan`.
    pub fn of(plan: &LevelPlan, nnz: usize, wall_s: f64) -> LevelStats {
        LevelStats {
            index: plan.index,
            grid: plan.grid,
            frames: plan.frames.len(),
            blocks_lit: plan
                .frames
                .iter()
                .map(|f| match f {
                    Pattern::Blocks { ids, .. } => ids.len(),
                    _ => 0,
                })
                .sum(),
            nnz,
            wall_s,
        }
    }
}

/// Figures of a whole capture.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct CaptureStats {
    /// Distinct projector patterns shown, dark and floodlit included.
    pub patterns: u64,
    /// Camera exposures taken per camera.
    pub frames: u64,
    pub levels: Vec<LevelStats>,
    pub dark_noise_dn: Vec<f32>,
    pub noise_floor: Vec<f32>,
    pub wall_s: f64,
    /// Showings taken again with every calibrated exposure because a camera
    /// saturated at the planned bracket's shortest: in process one per frame,
    /// over the network one per agent whose cameras saturated.
    #[serde(default)]
    pub bracket_retakes: u64,
}

/// What a running capture reports to its observer.
pub enum CaptureEvent<'a> {
    /// A level is planned and about to be shown.
    LevelPlanned { plan: &'a LevelPlan },
    /// Camera `camera`'s HDR measurement of frame `frame`, before its tracker sees
    /// it (tests may alter it to inject faults).
    Measured {
        plan: &'a LevelPlan,
        frame: usize,
        camera: usize,
        image: &'a mut Vec<Rgb>,
    },
    /// Frame `frame` (1-based) of `frames` of level `level` is done.
    Progress {
        level: u32,
        frame: usize,
        frames: usize,
        nnz: usize,
    },
    /// A level is done; `summaries` are what the planner plans the next one from.
    LevelDone {
        plan: &'a LevelPlan,
        summaries: &'a [LevelSummary],
        stats: &'a LevelStats,
    },
}

/// The result of a capture: T, the floodlit images, and the figures.
pub struct Capture {
    pub transport: Transport,
    pub flood: Vec<Vec<Rgb>>,
    /// Per camera, each pixel's noise floor (radiometric units).
    pub floors: Vec<Vec<f32>>,
    pub stats: CaptureStats,
}

/// The floodlit brackets shown after one whose shortest exposure,
/// `shortest` microseconds, saturated: two shorter exposures, each a quarter
/// of the one before (down to 1 us), shown back to back. Shown one at a
/// time, each step over the network waited for every agent's report and
/// then a schedule's lead (6-8 ms at 16 agents); a second step that turns
/// out not to be needed costs one short window, and stays out of the
/// floodlit ladder ([`extend_ladder`]). The networked and the in-process
/// captures take the same steps.
pub fn shorter_floods(shortest: u32) -> Vec<Vec<u32>> {
    let a = (shortest / 4).max(1);
    let b = (a / 4).max(1);
    if b < a {
        vec![vec![a], vec![b]]
    } else {
        vec![vec![a]]
    }
}

/// The calibration's next floodlit brackets, or `None` once the ladder is
/// complete: `shown` (the configured bracket first, then those of
/// [`shorter_floods`]) goes into the ladder ([`extend_ladder`]), and the
/// ladder is complete once some step did not saturate or its shortest
/// exposure is 1 us. The coordinator and the in-process capture both take
/// their steps from here.
pub fn next_floods(
    ladder: &mut Vec<u32>,
    shown: &[Vec<u32>],
    saturated: &[bool],
) -> Option<Vec<Vec<u32>>> {
    extend_ladder(ladder, shown, saturated);
    let shortest = *ladder.first()?;
    (saturated.iter().all(|&s| s) && shortest > 1).then(|| shorter_floods(shortest))
}

/// Adds the floodlit brackets `shown`, with whether each saturated some
/// camera, to the ladder: each down to the first that did not saturate. A
/// step after that one was not needed, and the pipelines drop its frame
/// ([`crate::pipeline::CameraPipeline::calibrate`]).
pub fn extend_ladder(ladder: &mut Vec<u32>, shown: &[Vec<u32>], saturated: &[bool]) {
    for (step, &sat) in shown.iter().zip(saturated) {
        ladder.splice(0..0, step.iter().copied());
        if !sat {
            break;
        }
    }
}

/// Runs a whole capture on simulated cameras that share one projector.
pub fn capture_in_process(
    cameras: &mut [SimCamera],
    settings: &CaptureSettings,
    observer: &mut dyn FnMut(CaptureEvent),
) -> Capture {
    let start = Instant::now();
    let scene = cameras[0].scene.clone();
    let p = scene.projector();
    let bracket = &settings.bracket;
    let mut stats = CaptureStats::default();
    let mut raster = vec![0u8; p.pixels()];

    // Shows one pattern and exposes every camera at `exposures`; returns the
    // brackets and the light the pattern emits. `new_pattern` is false for repeats of the pattern already on screen.
    // Frames are numbered in the order they are shown, as the coordinator does
    // (a frame taken again keeps its number); a simulated camera's noise is a
    // function of the frame number.
    let frame_id = std::cell::Cell::new(0u64);
    let mut shoot = |pattern: &Pattern,
                     new_pattern: bool,
                     exposures: &[u32],
                     cams: &mut [SimCamera],
                     stats: &mut CaptureStats| {
        pattern.rasterize(p, &mut raster);
        let light = scene.light(&raster);
        stats.patterns += new_pattern as u64;
        stats.frames += exposures.len() as u64;
        frame_id.set(frame_id.get() + 1);
        let shots = cams
            .iter_mut()
            .map(|c| {
                let radiance = c.render_light(&light);
                c.expose_bracket(&radiance, exposures, bracket.gain, frame_id.get() - 1)
            })
            .collect::<Vec<Vec<RawFrame>>>();
        (shots, light)
    };
    // Takes the frame just shown (its light `light`) again, on `cams` only.
    let retake = |light: &Light,
                  exposures: &[u32],
                  cams: &[&SimCamera],
                  frame_id: u64,
                  stats: &mut CaptureStats| {
        stats.frames += exposures.len() as u64;
        stats.bracket_retakes += 1;
        cams.iter()
            .map(|c| {
                let radiance = c.render_light(light);
                c.expose_bracket(&radiance, exposures, bracket.gain, frame_id)
            })
            .collect::<Vec<Vec<RawFrame>>>()
    };

    // Calibration. The floodlit frame is the brightest the capture shows (every
    // block lies inside it), so its bracket is extended downwards until no camera
    // saturates at the shortest exposure; the dark reference then covers every
    // exposure used.
    let mut pipelines: Vec<CameraPipeline> = cameras
        .iter()
        .map(|c| {
            CameraPipeline::new(
                settings,
                p,
                (c.width() * c.height()) as usize,
                c.sensor.response(),
            )
        })
        .collect();
    // The floodlit ladder: the bracket, extended downwards while a step
    // saturates some camera (as the coordinator extends it).
    let mut flood_exposures = Vec::new();
    let mut brackets = vec![bracket.exposures_us.clone()];
    let mut first = true;
    loop {
        let mut saturated = Vec::new();
        for exposures in &brackets {
            let (shots, _) = shoot(&Pattern::Flood, first, exposures, cameras, &mut stats);
            let mut any = false;
            for (pl, s) in pipelines.iter_mut().zip(shots) {
                any |= pl.add_flood(s);
            }
            saturated.push(any);
        }
        first = false;
        match next_floods(&mut flood_exposures, &brackets, &saturated) {
            Some(next) => brackets = next,
            None => break,
        }
    }
    for r in 0..settings.dark_repeats {
        let (shots, _) = shoot(
            &Pattern::Dark,
            r == 0,
            &flood_exposures,
            cameras,
            &mut stats,
        );
        for (pl, s) in pipelines.iter_mut().zip(shots) {
            pl.add_dark(s);
        }
    }
    let mut transport = Transport {
        projector: p,
        cameras: cameras
            .iter()
            .map(|c| CameraTransport::new(c.width(), c.height()))
            .collect(),
    };
    let mut summaries: Vec<LevelSummary> = Vec::new();
    let mut flood = Vec::new();
    let mut floors = Vec::new();
    for (i, pl) in pipelines.iter_mut().enumerate() {
        let cal = pl
            .calibrate()
            .expect("simulated calibration frames are consistent");
        stats.dark_noise_dn.push(cal.dark_noise_dn);
        stats.noise_floor.push(cal.noise_floor);
        floors.push(cal.pixel_floors);
        if let Some(e) = cal.output.entries {
            transport.cameras[i].push(e);
        }
        summaries.push(cal.output.summary);
        flood.push(cal.flood);
    }
    let mut planner = settings.planner(p);
    let brackets = BracketPlanner::from_calibration(&summaries, settings.bracket_margin)
        .expect("simulated cameras are calibrated alike");

    while let Some(plan) = planner.next_level(&summaries) {
        let level_start = Instant::now();
        observer(CaptureEvent::LevelPlanned { plan: &plan });
        for pl in pipelines.iter_mut() {
            pl.begin_level(&plan).expect("calibrated");
        }
        // Planned per frame, or the whole calibrated bracket for every frame.
        let exposures = match settings.plan_brackets {
            true => brackets.plan(&plan, &summaries, p),
            false => vec![brackets.ladder().to_vec(); plan.frames.len()],
        };
        for (f, pattern) in plan.frames.iter().enumerate() {
            let (mut shots, light) = shoot(pattern, true, &exposures[f], cameras, &mut stats);
            // Cameras whose frame saturated where a shorter exposure exists take
            // it again with every calibrated exposure, under the same number.
            let again: Vec<usize> = (0..cameras.len())
                .filter(|&i| pipelines[i].needs_shorter(&shots[i]))
                .collect();
            if !again.is_empty() {
                let cams: Vec<&SimCamera> = again.iter().map(|&i| &cameras[i]).collect();
                let retaken = retake(
                    &light,
                    brackets.ladder(),
                    &cams,
                    frame_id.get() - 1,
                    &mut stats,
                );
                for (&i, s) in again.iter().zip(retaken) {
                    shots[i] = s;
                }
            }
            for (i, s) in shots.iter().enumerate() {
                let mut image = pipelines[i].merge(s).expect("calibrated");
                observer(CaptureEvent::Measured {
                    plan: &plan,
                    frame: f,
                    camera: i,
                    image: &mut image,
                });
                pipelines[i].observe(f, image).expect("calibrated");
            }
            observer(CaptureEvent::Progress {
                level: plan.index,
                frame: f + 1,
                frames: plan.frames.len(),
                nnz: transport.nnz(),
            });
        }
        summaries.clear();
        let mut nnz = 0;
        for (i, pl) in pipelines.iter_mut().enumerate() {
            let out = pl.end_level().expect("calibrated");
            if let Some(e) = out.entries {
                nnz += e.entries.len();
                transport.cameras[i].push(e);
            }
            summaries.push(out.summary);
        }
        let level_stats = LevelStats::of(&plan, nnz, level_start.elapsed().as_secs_f64());
        observer(CaptureEvent::LevelDone {
            plan: &plan,
            summaries: &summaries,
            stats: &level_stats,
        });
        stats.levels.push(level_stats);
    }
    if settings.renormalise {
        for (cam, f) in transport.cameras.iter_mut().zip(&flood) {
            cam.renormalise(f);
        }
    }
    stats.wall_s = start.elapsed().as_secs_f64();
    Capture {
        transport,
        flood,
        floors,
        stats,
    }
}

/// Errors of a measured T against the ground truth.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Evaluation {
    /// Dual image under `c'' = 1` against `T_true^T 1`.
    pub dual_rel_rmse: f64,
    /// Mean over seeded random patterns of `||T p - T_true p|| / ||T_true p||`.
    pub relight_rel_rmse: f64,
    /// Sum of T over sum of T_true.
    pub energy_ratio: f64,
    /// `relight_rel_rmse` per camera.
    pub relight_rel_rmse_per_camera: Vec<f64>,
    /// `relight_rel_rmse` over the camera pixels of each region (all cameras).
    pub relight_rel_rmse_per_region: Vec<(Region, f64)>,
}

/// Compares a measured T with the scene's ground truth.
pub fn evaluate(
    scene: &SimScene,
    t: &Transport,
    recon: Reconstruction,
    patterns: usize,
    seed: u64,
) -> Evaluation {
    let p = scene.projector();
    let truth_dual = scene.dual_of_ones();
    let dual = relight::dual_of_ones(t, recon);
    let dual_rel_rmse = relight::rel_rmse(&dual, &truth_dual);
    let true_energy: f64 = truth_dual.iter().map(|v| (v[0] + v[1] + v[2]) as f64).sum();
    let energy: f64 = t
        .cameras
        .iter()
        .map(|c| c.energy().iter().sum::<f64>())
        .sum();

    let regions = [
        Region::Floor,
        Region::Card,
        Region::Shadow,
        Region::Mirror,
        Region::Caustic,
    ];
    let ncam = t.cameras.len();
    let mut per_camera = vec![0.0; ncam];
    let mut region_err = vec![(0.0f64, 0.0f64); regions.len()];
    let mut total = 0.0;
    for i in 0..patterns {
        let mut rng = Rng::derive(seed, 77, i as u64);
        let pattern: Vec<Rgb> = (0..p.pixels())
            .map(|_| [rng.uniform(), rng.uniform(), rng.uniform()])
            .collect();
        let (mut all_m, mut all_t) = (Vec::new(), Vec::new());
        for (c, (cam, truth)) in t.cameras.iter().zip(&scene.cameras).enumerate() {
            let m = relight::primal(cam, &pattern, p, recon);
            let tr = truth.apply(p, &pattern);
            per_camera[c] += relight::rel_rmse(&m, &tr) / patterns as f64;
            for (r, region) in regions.iter().enumerate() {
                for k in 0..m.len() {
                    if truth.regions[k] == *region {
                        for ch in 0..3 {
                            region_err[r].0 += ((m[k][ch] - tr[k][ch]) as f64).powi(2);
                            region_err[r].1 += (tr[k][ch] as f64).powi(2);
                        }
                    }
                }
            }
            all_m.extend(m);
            all_t.extend(tr);
        }
        total += relight::rel_rmse(&all_m, &all_t) / patterns as f64;
    }
    Evaluation {
        dual_rel_rmse,
        relight_rel_rmse: total,
        energy_ratio: if true_energy > 0.0 {
            energy / true_energy
        } else {
            f64::NAN
        },
        relight_rel_rmse_per_camera: per_camera,
        relight_rel_rmse_per_region: regions
            .iter()
            .zip(&region_err)
            .filter(|(_, e)| e.1 > 0.0)
            .map(|(r, e)| (*r, (e.0 / e.1).sqrt()))
            .collect(),
    }
}

#[cfg(test)]
mod tests {
    use super::{extend_ladder, next_floods, shorter_floods};

    /// Two steps a quarter apart, the second dropped where it would not be
    /// shorter (1 us is the shortest).
    #[test]
    fn floodlit_steps_come_two_at_a_time_a_quarter_apart_down_to_1_us() {
        assert_eq!(shorter_floods(2500), vec![vec![625], vec![156]]);
        assert_eq!(shorter_floods(39), vec![vec![9], vec![2]]);
        assert_eq!(shorter_floods(8), vec![vec![2], vec![1]]);
        assert_eq!(shorter_floods(5), vec![vec![1]]);
        assert_eq!(shorter_floods(2), vec![vec![1]]);
    }

    /// The ladder takes the steps down to the first that did not saturate.
    #[test]
    fn the_ladder_stops_at_the_first_step_that_does_not_saturate() {
        let steps = shorter_floods(2500);
        for (saturated, ladder) in [
            ([true, true], vec![156, 625, 2500, 10000]),
            ([true, false], vec![156, 625, 2500, 10000]),
            ([false, false], vec![625, 2500, 10000]),
        ] {
            let mut l = vec![2500, 10000];
            extend_ladder(&mut l, &steps, &saturated);
            assert_eq!(l, ladder, "{saturated:?}");
        }
        // The configured bracket starts the ladder, saturated or not.
        for sat in [true, false] {
            let mut l = Vec::new();
            extend_ladder(&mut l, &[vec![2500, 10000]], &[sat]);
            assert_eq!(l, vec![2500, 10000]);
        }
        // The steps go on while every one saturated, down to 1 us.
        let mut l = Vec::new();
        let next = next_floods(&mut l, &[vec![2500, 10000]], &[true]);
        assert_eq!(next, Some(vec![vec![625], vec![156]]));
        let next = next_floods(&mut l, &next.unwrap(), &[true, false]);
        assert_eq!((next, &l[..]), (None, &[156, 625, 2500, 10000][..]));
        let mut l = vec![4, 16];
        assert_eq!(next_floods(&mut l, &[vec![1]], &[true]), None);
        assert_eq!(l, vec![1, 4, 16]);
    }
}

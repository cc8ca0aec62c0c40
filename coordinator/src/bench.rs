//! `coordinator bench`: the performance figures of the rig, each measured
//! against a reference in the same run (these machines are noisy), printed as a
//! table and written to `bench.json`. The latest results and the machine they
//! ran on are in `docs/performance.md`.

use crate::demo;
use anyhow::{Context, Result};
use common::acquisition::{Scheme, TransportEntry};
use common::benchdata;
use common::capture::{capture_in_process, evaluate, CaptureEvent, CaptureSettings};
use common::colouring::Colouring;
use common::column::{self, DecodeLimits, EncodeOptions};
use common::config::{RigConfig, SimTrigger};
use common::relight::{self, Reconstruction};
use common::sim::{SceneKind, SimCamera, SimScene};
use rayon::prelude::*;
use serde::Serialize;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

#[derive(clap::Args, Debug)]
pub struct BenchArgs {
    /// Where to write bench.json (and the networked captures' scratch files).
    #[arg(long, default_value = "out/bench")]
    pub out: PathBuf,
    /// Projector of the frame-count captures, WxH (the 1024x768: 14-63 s a capture on the plane here).
    #[arg(long, value_parser = demo::parse_size, default_value = "128x96")]
    pub projector: (u32, u32),
    /// Cameras of the frame-count captures, WxH.
    #[arg(long, value_parser = demo::parse_size, default_value = "80x60")]
    pub camera: (u32, u32),
    /// Scenes of the frame-count captures.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "plane,mirror-caustic,diffuse-box",
        value_parser = clap::builder::PossibleValuesParser::new(SCENES)
    )]
    pub scenes: Vec<String>,
    /// Camera counts of the frame-count captures.
    #[arg(long, value_delimiter = ',', default_value = "1,4")]
    pub frame_cameras: Vec<usize>,
    /// Noise seeds per frame-count row: rows give the mean over them (sensor
    /// noise moves the dual error in its 4th digit, and the paper's pattern
    /// count by up to 3x).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..))]
    pub seeds: u64,
    /// Only the frame-count rows whose scheme name contains one of these
    /// (e.g. `--schemes paper,2x` for the paper's row and the best; at the
    /// issue's 1024x768 the other rows take hours).
    #[arg(long, value_delimiter = ',')]
    pub schemes: Vec<String>,
    /// Agent counts of the orchestration figure.
    #[arg(long, value_delimiter = ',', default_value = "1,4,8,16")]
    pub agents: Vec<usize>,
    /// `timing.pipeline_depth` of the orchestration captures (default: the
    /// configuration's default).
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..))]
    pub pipeline_depth: Option<u32>,
    /// `timing.schedule_lead_us` of the orchestration captures (default: the
    /// configuration's, 5000): how far ahead a showing with nothing in flight
    /// (a level's first frame, a calibration step) is scheduled.
    #[arg(long)]
    pub schedule_lead_us: Option<u64>,
    /// Projector of the orchestration captures, WxH (64x48: 6 levels, about
    /// 250 frames, 3.4 s of camera time; a larger one has more frames per
    /// level transition).
    #[arg(long, value_parser = demo::parse_size, default_value = "64x48")]
    pub orchestration_projector: (u32, u32),
    /// Captures per agent count of the orchestration figure: the row is the
    /// run of median ratio, with every run's ratio beside it (on a shared VM
    /// consecutive runs of one build differ by up to 20%).
    #[arg(long, default_value_t = 3, value_parser = clap::value_parser!(u32).range(1..))]
    pub orchestration_runs: u32,
    /// Agent counts of the orchestration figure taken again with scheduled
    /// triggers (`timing.simulated_trigger = "scheduled"`: each camera starts
    /// at its window's start on its own clock, as with a hardware trigger),
    /// which parts this host's wake-up latency from the orchestration's own
    /// overhead. 0: none.
    #[arg(long, value_delimiter = ',', default_value = "16")]
    pub scheduled_agents: Vec<usize>,
    /// The best frame-count row's store rule: a measurement below this many
    /// times its noise floor does not subdivide its block (12: the paper's
    /// threshold; with the levels combined it is the closest to the paper's
    /// error at the fewest frames on the plane).
    #[arg(long, default_value_t = 12.0)]
    pub best_store_rule: f32,
    /// The best frame-count row's noise floor, in sigmas.
    #[arg(long, default_value_t = 4.0)]
    pub best_sigmas: f32,
    /// `capture.bracket_margin` of the frame-count captures' planned brackets
    /// (default: the configuration's). A larger margin keeps shorter
    /// exposures, and the photons they hold.
    #[arg(long)]
    pub bracket_margin: Option<f32>,
    /// Keep each level's values as its frames measured them in every frame
    /// row (`capture.combine_levels = false`; the paper's row always does).
    #[arg(long)]
    pub levels_apart: bool,
    /// Only these sections: frames, planner, agent, codec, orchestration, relight.
    #[arg(
        long,
        value_delimiter = ',',
        value_parser = clap::builder::PossibleValuesParser::new(SECTIONS)
    )]
    pub only: Vec<String>,
}

/// The bench's sections, in the order it runs them (`--only`).
const SECTIONS: [&str; 6] = [
    "planner",
    "agent",
    "codec",
    "relight",
    "frames",
    "orchestration",
];

/// The built-in scenes the frame-count captures can take (`--scenes`).
const SCENES: [&str; 3] = ["plane", "mirror-caustic", "diffuse-box"];

#[derive(Serialize, Default)]
struct Bench {
    machine: String,
    /// The frame-count row that stands for the project against the paper's.
    best_scheme: String,
    /// The frame-count captures' projector and cameras, `PxQ with WxH cameras`.
    frame_sizes: String,
    frames: Vec<FramesRow>,
    planner: Option<PlannerRow>,
    agent: Vec<AgentRow>,
    codec: Option<CodecRow>,
    orchestration: Vec<OrchestrationRow>,
    relight: Option<RelightRow>,
    /// Every figure against its target, as the closing table prints it.
    targets: Vec<TargetRow>,
}

/// One figure of the list against its target.
#[derive(Serialize, Debug, Clone, PartialEq)]
struct TargetRow {
    figure: String,
    measured: String,
    /// What the figure was measured against in the same run.
    reference: String,
    target: String,
    /// `met`, `missed`, a qualified verdict, or empty where the figure has
    /// no target (the orchestration below 16 agents).
    verdict: String,
}

#[derive(Serialize)]
struct FramesRow {
    scene: String,
    cameras: usize,
    scheme: String,
    /// Noise seeds the row is the mean over (1, 2, ...).
    seeds: u64,
    /// Means over the seeds.
    patterns: f64,
    frames_per_camera: f64,
    bracket_retakes: f64,
    dual_rel_rmse: f64,
    /// The smallest and largest over the seeds.
    frames_range: (u64, u64),
    dual_range: (f64, f64),
    /// Per seed (1, 2, ...): the dual error.
    duals: Vec<f64>,
    seconds: f64,
}

#[derive(Serialize)]
struct PlannerRow {
    candidate_blocks: usize,
    conflict_sets: usize,
    frames: usize,
    seconds: f64,
    peak_rss_mb: f64,
}

#[derive(Serialize)]
struct AgentRow {
    camera: String,
    /// A frame's merge as the agent runs it after a capture's first frames
    /// (into a buffer the tracker handed back), and the slower kind of
    /// frame's observation: every pixel lit (the image kept) or 7 of 16
    /// (values gathered).
    merge_ms: f64,
    track_ms: f64,
    /// The merge into fresh memory: a capture's first frames only, until
    /// the tracker has buffers to hand back (5 of 248 merges in the plane
    /// capture at 128 x 96; `RUST_LOG=common::pipeline=debug` counts them).
    merge_fresh_ms: f64,
    track_every_pixel_ms: f64,
    merge_recycled_ms: f64,
    track_some_pixels_ms: f64,
    /// The end of a level (7 of 16 pixels lit, 64 candidates each).
    level_end_ms: Option<f64>,
    level_frames: Option<usize>,
    total_ms: f64,
    memory_pass_ms: f64,
    over_memory_pass: f64,
}

#[derive(Serialize)]
struct CodecRow {
    entries: usize,
    /// Values rounded as agents send them (`quantise_sigmas` of the noise).
    quantum: f32,
    bytes_per_entry: f64,
    /// Every f16 bit kept.
    bytes_per_entry_exact: f64,
    encode_mb_per_s_exact: f64,
    encode_mb_per_s: f64,
    decode_mb_per_s: f64,
    memcpy_mb_per_s: f64,
}

#[derive(Serialize)]
struct OrchestrationRow {
    agents: usize,
    /// The simulated cameras' trigger: `software` or `scheduled`.
    trigger: SimTrigger,
    wall_s: f64,
    camera_bound_s: f64,
    ratio: f64,
    /// Every run's ratio, in the order run (`ratio` is their median's run).
    ratios: Vec<f64>,
    retakes: usize,
    overhead: demo::Overhead,
}

#[derive(Serialize)]
struct RelightRow {
    cameras: usize,
    nnz: usize,
    ms_per_image: f64,
    bytes_read: u64,
    gb_per_s: f64,
    memory_gb_per_s: f64,
    fraction_of_bandwidth: f64,
}

fn wanted(a: &BenchArgs, s: &str) -> bool {
    a.only.is_empty() || a.only.iter().any(|x| x == s)
}

/// Peak resident memory since the last reset, MB (Linux).
fn peak_rss_mb() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmHWM:"))
                .and_then(|l| l.split_whitespace().nth(1)?.parse::<f64>().ok())
        })
        .map_or(0.0, |kb| kb / 1024.0)
}

fn reset_peak_rss() {
    let _ = std::fs::write("/proc/self/clear_refs", "5");
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

pub fn run(a: BenchArgs) -> Result<()> {
    for (flag, v) in [
        ("--best-store-rule", a.best_store_rule),
        ("--best-sigmas", a.best_sigmas),
        ("--bracket-margin", a.bracket_margin.unwrap_or(1.0)),
    ] {
        anyhow::ensure!(
            v.is_finite() && v > 0.0,
            "{flag} {v} must be a positive number"
        );
    }
    if wanted(&a, "frames") && !a.schemes.is_empty() {
        let names: Vec<String> = frame_schemes(&a).into_iter().map(|s| s.name).collect();
        for s in &a.schemes {
            anyhow::ensure!(
                names.iter().any(|n| n.contains(s.as_str())),
                "--schemes {s:?} is in no frame-count row's name; the rows: {}",
                names.join("; ")
            );
        }
    }
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let mut b = Bench {
        machine: format!(
            "{} cores, {}",
            std::thread::available_parallelism().map_or(1, |n| n.get()),
            std::fs::read_to_string("/proc/cpuinfo")
                .ok()
                .and_then(
                    |s| s.lines().find(|l| l.starts_with("model name")).map(|l| l
                        .split(':')
                        .nth(1)
                        .unwrap_or("")
                        .trim()
                        .to_string())
                )
                .unwrap_or_default()
        ),
        best_scheme: best_name(&a),
        frame_sizes: format!(
            "{}x{} with {}x{} cameras",
            a.projector.0, a.projector.1, a.camera.0, a.camera.1
        ),
        ..Default::default()
    };
    eprintln!("bench on {}", b.machine);
    if wanted(&a, "planner") {
        b.planner = Some(planner());
    }
    if wanted(&a, "agent") {
        for (w, h) in [(640, 480), (2048, 2048)] {
            b.agent.push(agent(w, h));
        }
    }
    if wanted(&a, "codec") {
        b.codec = Some(codec());
    }
    if wanted(&a, "relight") {
        b.relight = Some(relight_bench());
    }
    if wanted(&a, "frames") {
        frames(&a, &mut b);
    }
    if wanted(&a, "orchestration") {
        for &n in &a.agents {
            b.orchestration
                .push(orchestration(&a, n, SimTrigger::Software)?);
        }
        for &n in a.scheduled_agents.iter().filter(|&&n| n > 0) {
            b.orchestration
                .push(orchestration(&a, n, SimTrigger::Scheduled)?);
        }
    }
    print_table(&b);
    b.targets = targets(&b);
    let table = targets_markdown(&b);
    println!("\n{table}");
    let path = a.out.join("bench.json");
    std::fs::write(&path, serde_json::to_string_pretty(&b)?)
        .with_context(|| format!("writing {}", path.display()))?;
    let md = a.out.join("bench.md");
    std::fs::write(&md, &table).with_context(|| format!("writing {}", md.display()))?;
    eprintln!("wrote {} and {}", path.display(), md.display());
    Ok(())
}

/// The paper's algorithm: greedy colouring, every frame at the whole
/// calibrated bracket (the configured one, extended until the floodlit frame
/// does not saturate: a fixed bracket must hold the brightest frame).
const PAPER: &str = "paper: adaptive, greedy, fixed bracket";
/// The project's best against the paper: the paper's store rule (12 times
/// the noise floor), the floor at 4 sigmas (the paper's plain adaptive would
/// let noise through there, and subdivide it), DSATUR, planned brackets, the
/// levels combined (by default: `--best-store-rule`, `--best-sigmas`).
fn best_name(a: &BenchArgs) -> String {
    format!(
        "hierarchical, paper's store rule at {}x a {}-sigma floor, dsatur, planned brackets",
        a.best_store_rule, a.best_sigmas
    )
}

/// A frame-count row's capture: its name, scheme, whether its brackets are
/// planned, and its noise floor in sigmas where not the configured one.
struct FrameScheme {
    name: String,
    scheme: Scheme,
    plan_brackets: bool,
    noise_sigmas: Option<f32>,
}

/// The frame-count rows, the paper's first.
fn frame_schemes(a: &BenchArgs) -> Vec<FrameScheme> {
    let adaptive = Scheme::from_name("adaptive").unwrap();
    let paper_rule = |subdivide_above| Scheme::Hierarchical {
        colouring: Colouring::Dsatur,
        subdivide_above,
        min_share: 0.0,
        concentration: 0.0,
    };
    let row = |name: &str, scheme, plan_brackets, noise_sigmas| FrameScheme {
        name: name.to_string(),
        scheme,
        plan_brackets,
        noise_sigmas,
    };
    vec![
        row(
            PAPER,
            Scheme::Adaptive {
                colouring: Colouring::Greedy,
            },
            false,
            None,
        ),
        row(
            "adaptive, dsatur, fixed bracket",
            adaptive.clone(),
            false,
            None,
        ),
        row("adaptive, dsatur, planned brackets", adaptive, true, None),
        row(
            "hierarchical, dsatur, planned brackets",
            Scheme::from_name("hierarchical").unwrap(),
            true,
            None,
        ),
        row(
            "hierarchical, paper's store rule, dsatur, planned brackets",
            paper_rule(12.0),
            true,
            None,
        ),
        row(
            &best_name(a),
            paper_rule(a.best_store_rule),
            true,
            Some(a.best_sigmas),
        ),
        row(
            "fixed-blocks",
            Scheme::from_name("fixed-blocks").unwrap(),
            false,
            None,
        ),
    ]
}

/// Frames per scheme: the paper's adaptive algorithm as written (greedy
/// colouring, one fixed bracket) against the project's schemes (DSATUR,
/// brackets planned per frame from the parent level).
fn frames(a: &BenchArgs, b: &mut Bench) {
    let schemes = frame_schemes(a);
    for kind in [
        SceneKind::Plane,
        SceneKind::MirrorCaustic,
        SceneKind::DiffuseBox,
    ] {
        if !a.scenes.iter().any(|s| s == kind.name()) {
            continue;
        }
        for &cameras in &a.frame_cameras {
            let mut cfg = RigConfig::demo();
            cfg.scene.kind = kind.clone();
            cfg.projector.width = a.projector.0;
            cfg.projector.height = a.projector.1;
            cfg.set_cameras(cameras, a.camera.0, a.camera.1);
            let scene = Arc::new(SimScene::build(cfg.scene_params()).expect("built-in scene"));
            for FrameScheme {
                name,
                scheme,
                plan_brackets,
                noise_sigmas,
            } in &schemes
            {
                if !a.schemes.is_empty() && !a.schemes.iter().any(|s| name.contains(s.as_str())) {
                    continue;
                }
                let t = Instant::now();
                let settings = CaptureSettings {
                    scheme: scheme.clone(),
                    plan_brackets: *plan_brackets,
                    noise_sigmas: noise_sigmas.unwrap_or(cfg.capture.noise_sigmas),
                    bracket_margin: a.bracket_margin.unwrap_or(cfg.capture.bracket_margin),
                    // The paper's algorithm as written: each level as measured.
                    combine_levels: *name != PAPER && !a.levels_apart,
                    ..cfg.capture.clone()
                };
                let runs: Vec<(common::capture::CaptureStats, f64)> = (1..=a.seeds)
                    .map(|seed| {
                        let mut cams: Vec<SimCamera> = (0..cameras)
                            .map(|i| {
                                SimCamera::for_rig(scene.clone(), i, i, cfg.sensor.clone(), seed)
                            })
                            .collect();
                        // A long capture (the paper's row at the size runs
                        // for an hour, most of it in its last level) reports each
                        // level as it ends and a long level every minute, so a run
                        // cut short still shows how far it got.
                        let started = Instant::now();
                        let mut patterns = 0;
                        let mut reported = Instant::now();
                        let c = capture_in_process(&mut cams, &settings, &mut |e| {
                            if let CaptureEvent::Progress { level, frame, frames, .. } = e {
                                if reported.elapsed().as_secs() >= 60 {
                                    reported = Instant::now();
                                    eprintln!(
                                        "    {} x{cameras} {name} seed {seed}: level {level}, frame {frame} of {frames}, {:.0} s",
                                        kind.name(),
                                        started.elapsed().as_secs_f64()
                                    );
                                }
                            }
                            if let CaptureEvent::LevelDone { stats, .. } = e {
                                reported = Instant::now();
                                patterns += stats.frames;
                                if started.elapsed().as_secs() >= 30 {
                                    eprintln!(
                                        "    {} x{cameras} {name} seed {seed}: level {} ({:?}) done, {} patterns so far, {:.0} s",
                                        kind.name(),
                                        stats.index,
                                        stats.grid,
                                        patterns,
                                        started.elapsed().as_secs_f64()
                                    );
                                }
                            }
                        });
                        let e = evaluate(&scene, &c.transport, Reconstruction::Bicubic, 2, 1);
                        (c.stats, e.dual_rel_rmse)
                    })
                    .collect();
                let n = runs.len() as f64;
                let mean = |f: &dyn Fn(&(common::capture::CaptureStats, f64)) -> f64| {
                    runs.iter().map(f).sum::<f64>() / n
                };
                let frames = runs.iter().map(|r| r.0.frames);
                let duals = runs.iter().map(|r| r.1);
                let row = FramesRow {
                    scene: kind.name().into(),
                    cameras,
                    scheme: name.to_string(),
                    seeds: a.seeds,
                    patterns: mean(&|r| r.0.patterns as f64),
                    frames_per_camera: mean(&|r| r.0.frames as f64),
                    bracket_retakes: mean(&|r| r.0.bracket_retakes as f64),
                    dual_rel_rmse: mean(&|r| r.1),
                    frames_range: (frames.clone().min().unwrap(), frames.max().unwrap()),
                    dual_range: (
                        duals.clone().fold(f64::MAX, f64::min),
                        duals.clone().fold(0.0, f64::max),
                    ),
                    duals: duals.collect(),
                    seconds: t.elapsed().as_secs_f64() / n,
                };
                eprintln!(
                    "  frames: {} x{} {}: {:.0} patterns, {:.0} frames ({}-{}), dual {:.5} ({:.5}-{:.5}), {:.1} s a capture",
                    row.scene,
                    cameras,
                    row.scheme,
                    row.patterns,
                    row.frames_per_camera,
                    row.frames_range.0,
                    row.frames_range.1,
                    row.dual_rel_rmse,
                    row.dual_range.0,
                    row.dual_range.1,
                    row.seconds
                );
                b.frames.push(row);
            }
        }
    }
}

/// Colouring one level of 1M candidate blocks with the candidate sets of four
/// 640x480 cameras.
fn planner() -> PlannerRow {
    let input = benchdata::planner_input();
    let sets = input.conflict_sets();
    reset_peak_rss();
    let base = peak_rss_mb();
    let t = Instant::now();
    let mut planner = common::acquisition::AdaptivePlanner::new(input.projector, Colouring::Dsatur);
    let frames = planner.plan_children(input.parent_level, &input.summaries);
    let seconds = t.elapsed().as_secs_f64();
    let peak = peak_rss_mb() - base;
    eprintln!(
        "  planner: {} blocks, {sets} conflict sets -> {} frames in {seconds:.2} s, +{peak:.0} MB",
        input.candidate_blocks(),
        frames.len()
    );
    PlannerRow {
        candidate_blocks: input.candidate_blocks(),
        conflict_sets: sets,
        frames: frames.len(),
        seconds,
        peak_rss_mb: peak,
    }
}

/// One frame on an agent: the HDR merge of a 4-exposure bracket and the
/// hierarchical tracker (frames lighting every pixel, and 7 of 16), against
/// one pass over the bracket's bytes; at 640 x 480 also the end of the
/// level, where the tracker reads back what its frames measured.
fn agent(w: u32, h: u32) -> AgentRow {
    let mut input = benchdata::agent_input(w, h);
    let (mut fresh, mut recycled, mut every, mut some, mut mem) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for i in 0..5 {
        // Into fresh memory, as a capture's first frames merge (before the
        // tracker has buffers to hand back); the tracker keeps the image.
        let t = Instant::now();
        let img = input.merge();
        fresh.push(t.elapsed().as_secs_f64() * 1e3);
        let t = Instant::now();
        input.every_pixel.observe(i, img);
        every.push(t.elapsed().as_secs_f64() * 1e3);
        // Into a buffer the tracker handed back (it gathers from each image
        // and returns it), as the agent's pipeline merges.
        let mut buffer = input
            .some_pixels
            .tracker
            .spare_image()
            .unwrap_or_else(|| vec![[0.0; 3]; (w * h) as usize]);
        let t = Instant::now();
        input.merge_into(&mut buffer);
        recycled.push(t.elapsed().as_secs_f64() * 1e3);
        let t = Instant::now();
        input.some_pixels.observe(i, buffer);
        some.push(t.elapsed().as_secs_f64() * 1e3);
        // The reference: one pass over the bracket's bytes (all cores).
        let t = Instant::now();
        let s = input.memory_pass();
        std::hint::black_box(s);
        mem.push(t.elapsed().as_secs_f64() * 1e3);
    }
    let (fresh_ms, recycled_ms, memory_pass_ms) = (median(fresh), median(recycled), median(mem));
    let (every_ms, some_ms) = (median(every), median(some));
    // A frame after the capture's first few: merged into a buffer handed
    // back (the merge does not depend on what the frame lights), then the
    // slower of the two kinds of observation.
    let (merge_ms, track_ms) = (recycled_ms, every_ms.max(some_ms));
    let level_end = (w * h <= 640 * 480).then(|| {
        let img = input.merge();
        let at = &mut input.some_pixels;
        let frames = at.plan.frames.len();
        for f in 0..frames {
            at.tracker.observe(f, img.clone());
        }
        let t = Instant::now();
        let out = at.tracker.end_level();
        let ms = t.elapsed().as_secs_f64() * 1e3;
        std::hint::black_box(out);
        (ms, frames)
    });
    let total = merge_ms + track_ms;
    eprintln!(
        "  agent {w}x{h}: merge {recycled_ms:.2} ms (into a buffer handed back; {fresh_ms:.2} ms into fresh memory, a capture's first frames); track {every_ms:.2} ms (every pixel lit), {some_ms:.2} ms (7 of 16); memory pass {memory_pass_ms:.2} ms"
    );
    if let Some((ms, frames)) = level_end {
        eprintln!("  agent {w}x{h}: end of a {frames}-frame level {ms:.0} ms (7 of 16 pixels)");
    }
    AgentRow {
        camera: format!("{w}x{h}"),
        merge_ms,
        track_ms,
        merge_fresh_ms: fresh_ms,
        track_every_pixel_ms: every_ms,
        merge_recycled_ms: recycled_ms,
        track_some_pixels_ms: some_ms,
        level_end_ms: level_end.map(|x| x.0),
        level_frames: level_end.map(|x| x.1),
        total_ms: total,
        memory_pass_ms,
        over_memory_pass: total / memory_pass_ms,
    }
}

/// The column codec on a captured T (plane, one camera): bytes per entry and
/// throughput over the entries' 16 bytes (pixel, RGB f32), against memcpy.
fn codec() -> CodecRow {
    let benchdata::CodecInput { levels, opts } = benchdata::codec_input();
    let entries: usize = levels.iter().map(|l| l.len()).sum();
    let quantum = opts.quantum;
    let mut enc_exact = Vec::new();
    let mut exact = 0;
    for _ in 0..5 {
        let t = Instant::now();
        exact = levels
            .iter()
            .map(|l| column::encode(l, &EncodeOptions::default()).len())
            .sum::<usize>();
        enc_exact.push(t.elapsed().as_secs_f64());
    }
    let (mut enc, mut dec, mut cpy) = (Vec::new(), Vec::new(), Vec::new());
    let mut bytes = 0;
    for _ in 0..5 {
        let t = Instant::now();
        let blobs: Vec<Vec<u8>> = levels.iter().map(|l| column::encode(l, &opts)).collect();
        enc.push(t.elapsed().as_secs_f64());
        bytes = blobs.iter().map(|b| b.len()).sum::<usize>();
        let t = Instant::now();
        for b in &blobs {
            let d = column::decode(
                b,
                &DecodeLimits {
                    blocks: u32::MAX,
                    pixels: u32::MAX,
                    max_entries: entries,
                },
            )
            .unwrap();
            std::hint::black_box(d);
        }
        dec.push(t.elapsed().as_secs_f64());
        let t = Instant::now();
        let copies: Vec<Vec<TransportEntry>> = levels.to_vec();
        std::hint::black_box(copies);
        cpy.push(t.elapsed().as_secs_f64());
    }
    let mb = entries as f64 * 16.0 / 1e6;
    let row = CodecRow {
        entries,
        quantum,
        bytes_per_entry: bytes as f64 / entries as f64,
        bytes_per_entry_exact: exact as f64 / entries as f64,
        encode_mb_per_s_exact: mb / median(enc_exact),
        encode_mb_per_s: mb / median(enc),
        decode_mb_per_s: mb / median(dec),
        memcpy_mb_per_s: mb / median(cpy),
    };
    eprintln!(
        "  codec: {} entries, {:.2} B/entry rounded to {:.2e} ({:.2} with every f16 bit), encode {:.0} MB/s, decode {:.0} MB/s (memcpy {:.0} MB/s)",
        row.entries, row.bytes_per_entry, row.quantum, row.bytes_per_entry_exact, row.encode_mb_per_s, row.decode_mb_per_s, row.memcpy_mb_per_s
    );
    row
}

/// Wall time over camera-bound time for `n` agents whose simulated cameras
/// take real exposure time (tiny sensors, so that the camera, not the CPU of
/// this shared machine, is what the agents wait for), triggered as `trigger`.
fn orchestration(a: &BenchArgs, n: usize, trigger: SimTrigger) -> Result<OrchestrationRow> {
    let mut cfg = RigConfig::demo();
    cfg.scene.kind = SceneKind::Plane;
    (cfg.projector.width, cfg.projector.height) = a.orchestration_projector;
    cfg.set_cameras(n, 16, 12);
    cfg.capture.bracket.exposures_us = vec![2500, 10000];
    cfg.timing.simulate_exposure_time = true;
    cfg.timing.simulated_trigger = trigger;
    if let Some(d) = a.pipeline_depth {
        cfg.timing.pipeline_depth = d;
    }
    if let Some(l) = a.schedule_lead_us {
        cfg.timing.schedule_lead_us = l;
    }
    let mut runs = Vec::new();
    for run in 0..a.orchestration_runs {
        let out = a.out.join(match trigger {
            SimTrigger::Software => format!("orchestration-{n}-{run}"),
            SimTrigger::Scheduled => format!("orchestration-{n}-scheduled-{run}"),
        });
        std::fs::create_dir_all(&out)?;
        let net = demo::capture_networked_figures(&cfg, &out)?;
        let t = &net.overhead.trigger_late_us;
        eprintln!(
            "  orchestration, {}{}, run {}: wall {:.2} s / camera-bound {:.2} s = {:.3}, {} retakes; triggers late by {:.0} us (median), {:.0} (p99), {:.0} (worst)",
            agents(n),
            trigger_label(trigger),
            run + 1,
            net.session_wall_s,
            net.camera_bound_s,
            net.wall_over_camera_bound,
            net.retakes,
            t[0],
            t[1],
            t[2]
        );
        runs.push(net);
    }
    let ratios: Vec<f64> = runs.iter().map(|r| r.wall_over_camera_bound).collect();
    // The median run, as `median` takes it.
    runs.sort_by(|a, b| {
        a.wall_over_camera_bound
            .total_cmp(&b.wall_over_camera_bound)
    });
    let net = runs.swap_remove(runs.len() / 2);
    Ok(OrchestrationRow {
        agents: n,
        trigger,
        wall_s: net.session_wall_s,
        camera_bound_s: net.camera_bound_s,
        ratio: net.wall_over_camera_bound,
        ratios,
        retakes: net.retakes,
        overhead: net.overhead,
    })
}

/// "16 agents", or "1 agent".
fn agents(n: usize) -> String {
    if n == 1 {
        "1 agent".into()
    } else {
        format!("{n} agents")
    }
}

/// "the median of 3 runs", or "1 run".
fn of_runs(n: usize) -> String {
    if n == 1 {
        "1 run".into()
    } else {
        format!("the median of {n} runs")
    }
}

/// How a row's triggers are named after its agent count.
fn trigger_label(trigger: SimTrigger) -> &'static str {
    match trigger {
        SimTrigger::Software => "",
        SimTrigger::Scheduled => " (scheduled triggers)",
    }
}

/// A dual image from a 16-camera T (a 4x4 mirror array), against a read of
/// the same number of bytes.
fn relight_bench() -> RelightRow {
    let t = benchdata::relight_input(16);
    let nnz = t.nnz();
    let bytes_read = benchdata::transport_bytes(&t);
    let buf: Vec<f32> = vec![1.0; (bytes_read / 4) as usize];
    let (mut tr, mut tm) = (Vec::new(), Vec::new());
    for _ in 0..7 {
        let s = Instant::now();
        std::hint::black_box(relight::dual_of_ones(&t, Reconstruction::Bicubic));
        tr.push(s.elapsed().as_secs_f64());
        let s = Instant::now();
        std::hint::black_box(buf.par_iter().sum::<f32>());
        tm.push(s.elapsed().as_secs_f64());
    }
    let (tr, tm) = (median(tr), median(tm));
    let row = RelightRow {
        cameras: 16,
        nnz,
        ms_per_image: tr * 1e3,
        bytes_read,
        gb_per_s: bytes_read as f64 / tr / 1e9,
        memory_gb_per_s: bytes_read as f64 / tm / 1e9,
        fraction_of_bandwidth: tm / tr,
    };
    eprintln!(
        "  relight: 16 cameras, {nnz} entries: {:.1} ms per dual image, {:.2} GB/s of {:.2} GB/s ({:.0}%)",
        row.ms_per_image,
        row.gb_per_s,
        row.memory_gb_per_s,
        100.0 * row.fraction_of_bandwidth
    );
    row
}

/// A frame-count row against the paper's row of the same scene and cameras:
/// the share of frames fewer, and the verdict on the target (25% fewer at
/// equal or lower dual error; over several seeds, equal within the seed to
/// seed standard error of the error's difference counts as equal).
fn against_paper(r: &FramesRow, paper: &FramesRow) -> (f64, String) {
    let fewer = 1.0 - r.frames_per_camera / paper.frames_per_camera;
    // Seed by seed (the same noise for both), the error's difference and its
    // standard error over the seeds.
    let diffs: Vec<f64> = r
        .duals
        .iter()
        .zip(&paper.duals)
        .map(|(a, b)| a - b)
        .collect();
    let k = diffs.len() as f64;
    let mean_diff = diffs.iter().sum::<f64>() / k;
    let stderr = if diffs.len() > 1 {
        (diffs.iter().map(|d| (d - mean_diff).powi(2)).sum::<f64>() / (k - 1.0) / k).sqrt()
    } else {
        0.0
    };
    let verdict = if fewer < FRAMES_FEWER {
        MISSED.to_string()
    } else if r.dual_rel_rmse <= paper.dual_rel_rmse {
        MET.to_string()
    } else if mean_diff <= stderr {
        format!(
            "error equal within noise: {:+.3}% against a standard error of {:.3}% over the seeds",
            100.0 * mean_diff / paper.dual_rel_rmse,
            100.0 * stderr / paper.dual_rel_rmse
        )
    } else {
        MISSED.to_string()
    };
    (fewer, verdict)
}

const MET: &str = "met";
const MISSED: &str = "missed";

// The targets, which the closing table and the sections' lines state.
/// Frames: at least this share fewer than the paper's algorithm.
const FRAMES_FEWER: f64 = 0.25;
/// Planner: under this many seconds and MB.
const PLANNER_S: f64 = 1.0;
const PLANNER_MB: f64 = 1024.0;
/// Agent per frame: under the next exposure at 30 fps, within this many
/// memory passes.
const AGENT_MS: f64 = 1000.0 / 30.0;
const AGENT_MEMORY_PASSES: f64 = 3.0;
/// Codec: at most this many bytes an RGB entry, at least this fast to encode.
const CODEC_BYTES: f64 = 4.5;
const CODEC_ENCODE_MB_S: f64 = 500.0;
/// Orchestration: wall over camera-bound time at [`ORCHESTRATION_AGENTS`].
const ORCHESTRATION_RATIO: f64 = 1.05;
const ORCHESTRATION_AGENTS: usize = 16;
/// Relighting: this share of the read bandwidth at least.
const RELIGHT_SHARE: f64 = 0.5;

/// Every figure the bench measured against its target (the list),
/// in the order the issue gives them.
fn targets(b: &Bench) -> Vec<TargetRow> {
    let verdict = |ok: bool| String::from(if ok { MET } else { MISSED });
    let mut rows = Vec::new();
    // Frames: for each scene and camera count (one paper's row each), the
    // project's best row (`best_scheme`; the row of most frames fewer that
    // meets the target where that one is missing or misses) against the
    // paper's.
    for paper in b.frames.iter().filter(|r| r.scheme == PAPER) {
        let ours: Vec<(&FramesRow, f64, String)> = b
            .frames
            .iter()
            .filter(|r| r.scheme != PAPER && r.scene == paper.scene && r.cameras == paper.cameras)
            .map(|r| {
                let (fewer, v) = against_paper(r, paper);
                (r, fewer, v)
            })
            .collect();
        let best = ours
            .iter()
            .find(|(r, _, v)| r.scheme == b.best_scheme && v != MISSED)
            .or_else(|| {
                ours.iter()
                    .filter(|(_, _, v)| v != MISSED)
                    .max_by(|a, b| a.1.total_cmp(&b.1))
            })
            .or_else(|| ours.iter().find(|(r, _, _)| r.scheme == b.best_scheme))
            .or_else(|| ours.iter().max_by(|a, b| a.1.total_cmp(&b.1)));
        let Some((r, fewer, v)) = best else {
            continue;
        };
        rows.push(TargetRow {
            figure: format!(
                "frames: {} x{} at {} ({})",
                r.scene, r.cameras, b.frame_sizes, r.scheme
            ),
            measured: format!(
                "{:.0} frames a camera ({:.1}% fewer), dual error {:.5}",
                r.frames_per_camera,
                100.0 * fewer,
                r.dual_rel_rmse
            ),
            reference: format!(
                "the paper's algorithm: {:.0} frames, dual error {:.5}",
                paper.frames_per_camera, paper.dual_rel_rmse
            ),
            target: format!(
                "{:.0}% fewer frames at equal or lower dual error",
                100.0 * FRAMES_FEWER
            ),
            verdict: v.clone(),
        });
    }
    if let Some(p) = &b.planner {
        rows.push(TargetRow {
            figure: format!(
                "planner: a level of {} candidate blocks, {} conflict sets",
                p.candidate_blocks, p.conflict_sets
            ),
            measured: format!("{:.2} s, {:.0} MB", p.seconds, p.peak_rss_mb),
            reference: String::new(),
            target: format!("< {PLANNER_S} s, < {} GB", PLANNER_MB / 1024.0),
            verdict: verdict(p.seconds < PLANNER_S && p.peak_rss_mb < PLANNER_MB),
        });
    }
    for r in &b.agent {
        rows.push(TargetRow {
            figure: format!("agent per frame (HDR merge and tracker), {}", r.camera),
            measured: format!(
                "{:.1} ms ({:.1}x the memory pass)",
                r.total_ms, r.over_memory_pass
            ),
            reference: format!("one memory pass over the frame: {:.1} ms", r.memory_pass_ms),
            target: format!(
                "< {AGENT_MS:.1} ms (30 fps), within {AGENT_MEMORY_PASSES}x of the memory pass"
            ),
            verdict: verdict(r.total_ms < AGENT_MS && r.over_memory_pass <= AGENT_MEMORY_PASSES),
        });
    }
    if let Some(c) = &b.codec {
        rows.push(TargetRow {
            figure: format!("column codec, {} RGB entries", c.entries),
            measured: format!(
                "{:.2} B an entry, encode {:.0} MB/s, decode {:.0} MB/s",
                c.bytes_per_entry, c.encode_mb_per_s, c.decode_mb_per_s
            ),
            reference: format!("memcpy {:.0} MB/s", c.memcpy_mb_per_s),
            target: format!("<= {CODEC_BYTES} B an entry at >= {CODEC_ENCODE_MB_S} MB/s to encode"),
            verdict: verdict(
                c.bytes_per_entry <= CODEC_BYTES && c.encode_mb_per_s >= CODEC_ENCODE_MB_S,
            ),
        });
    }
    for o in &b.orchestration {
        let at_16 = o.agents == ORCHESTRATION_AGENTS;
        rows.push(TargetRow {
            figure: format!(
                "orchestration, {}{}",
                agents(o.agents),
                trigger_label(o.trigger)
            ),
            measured: format!(
                "wall {:.2} s, {:.3}x camera-bound ({})",
                o.wall_s,
                o.ratio,
                of_runs(o.ratios.len())
            ),
            reference: format!("camera-bound {:.2} s", o.camera_bound_s),
            target: if at_16 {
                format!("<= {ORCHESTRATION_RATIO}")
            } else {
                String::new()
            },
            verdict: if at_16 {
                verdict(o.ratio <= ORCHESTRATION_RATIO)
            } else {
                String::new()
            },
        });
    }
    if let Some(r) = &b.relight {
        rows.push(TargetRow {
            figure: format!("relighting: a dual image from {} cameras", r.cameras),
            measured: format!(
                "{:.1} ms, {:.2} GB/s ({:.0}% of the read bandwidth)",
                r.ms_per_image,
                r.gb_per_s,
                100.0 * r.fraction_of_bandwidth
            ),
            reference: format!("read bandwidth {:.2} GB/s", r.memory_gb_per_s),
            target: format!(">= {:.0}% of the read bandwidth", 100.0 * RELIGHT_SHARE),
            verdict: verdict(r.fraction_of_bandwidth >= RELIGHT_SHARE),
        });
    }
    rows
}

/// The targets as a Markdown table, headed by the machine (what
/// `docs/performance.md` keeps as its latest table; also `bench.md`).
fn targets_markdown(b: &Bench) -> String {
    let mut s = format!(
        "targets (machine: {})\n\n| figure | measured | reference (same run) | target | verdict |\n| --- | --- | --- | --- | --- |\n",
        b.machine
    );
    for t in &b.targets {
        let cell = |x: &str| {
            if x.is_empty() {
                "-".to_string()
            } else {
                x.replace('|', "/")
            }
        };
        s.push_str(&format!(
            "| {} | {} | {} | {} | {} |\n",
            cell(&t.figure),
            cell(&t.measured),
            cell(&t.reference),
            cell(&t.target),
            cell(&t.verdict)
        ));
    }
    s
}

fn print_table(b: &Bench) {
    println!("machine: {}", b.machine);
    if !b.frames.is_empty() {
        println!("\nframes (patterns, exposures per camera, dual error)");
        println!(
            "| scene | cameras | scheme | seeds | patterns | frames | bracket retakes | dual_rel_rmse | s a capture |"
        );
        println!("|---|---|---|---|---|---|---|---|---|");
        for r in &b.frames {
            // The mean, and over several seeds the range.
            let ranged = |mean: String, lo: String, hi: String| {
                if r.seeds > 1 {
                    format!("{mean} ({lo}-{hi})")
                } else {
                    mean
                }
            };
            let frames = ranged(
                format!("{:.0}", r.frames_per_camera),
                r.frames_range.0.to_string(),
                r.frames_range.1.to_string(),
            );
            let dual = ranged(
                format!("{:.5}", r.dual_rel_rmse),
                format!("{:.5}", r.dual_range.0),
                format!("{:.5}", r.dual_range.1),
            );
            println!(
                "| {} | {} | {} | {} | {:.0} | {frames} | {:.0} | {dual} | {:.1} |",
                r.scene, r.cameras, r.scheme, r.seeds, r.patterns, r.bracket_retakes, r.seconds
            );
        }
        // Against the paper's row of the same scene and cameras.
        let mut paper: Option<&FramesRow> = None;
        for r in &b.frames {
            if r.scheme == PAPER {
                paper = Some(r);
                continue;
            }
            let Some(pp) = paper.filter(|p| p.scene == r.scene && p.cameras == r.cameras) else {
                continue;
            };
            let (fewer, verdict) = against_paper(r, pp);
            println!(
                "  {} x{} {}: {:.0}% fewer frames than the paper's algorithm, dual {:.6} vs {:.6}{} (target: 25% fewer at equal or lower error: {})",
                r.scene,
                r.cameras,
                r.scheme,
                100.0 * fewer,
                r.dual_rel_rmse,
                pp.dual_rel_rmse,
                if r.seeds > 1 {
                    format!(", means over {} noise seeds", r.seeds)
                } else {
                    String::new()
                },
                verdict
            );
        }
    }
    if let Some(p) = &b.planner {
        println!(
            "\nplanner: {} candidate blocks, {} conflict sets: {} frames in {:.2} s, {:.0} MB (target < 1 s, < 1 GB)",
            p.candidate_blocks, p.conflict_sets, p.frames, p.seconds, p.peak_rss_mb
        );
    }
    for r in &b.agent {
        println!(
            "agent per frame {}: {:.1} ms (merge {:.1} + track {:.1}), {:.1}x one memory pass of {:.1} ms (targets < 33 ms, < 3x); a capture's first frames merge into fresh memory: {:.1} ms",
            r.camera, r.total_ms, r.merge_ms, r.track_ms, r.over_memory_pass, r.memory_pass_ms, r.merge_fresh_ms
        );
    }
    if let Some(c) = &b.codec {
        println!(
            "codec: {:.2} bytes per RGB entry ({:.2} with every f16 bit), encode {:.0} MB/s ({:.0} with every bit), decode {:.0} MB/s, memcpy {:.0} MB/s (targets <= {CODEC_BYTES} B, >= {CODEC_ENCODE_MB_S} MB/s)",
            c.bytes_per_entry, c.bytes_per_entry_exact, c.encode_mb_per_s, c.encode_mb_per_s_exact, c.decode_mb_per_s, c.memcpy_mb_per_s
        );
    }
    for o in &b.orchestration {
        let runs = o
            .ratios
            .iter()
            .map(|r| format!("{r:.3}"))
            .collect::<Vec<_>>()
            .join(", ");
        println!(
            "orchestration {}{}: wall {:.2} s / camera-bound {:.2} s = {:.3}, {} ({runs}) ({} retakes; target <= {ORCHESTRATION_RATIO} at {ORCHESTRATION_AGENTS})",
            agents(o.agents),
            trigger_label(o.trigger),
            o.wall_s,
            o.camera_bound_s,
            o.ratio,
            of_runs(o.ratios.len()),
            o.retakes
        );
        let h = &o.overhead;
        println!(
            "  beyond camera-bound: slack {:.3} s, shown again {:.3} s, between windows {:.3} s (between levels {:.3} s), before the first and after the last {:.3} s",
            h.slack_s, h.shown_again_s, h.between_windows_s, h.between_levels_s, h.before_and_after_s
        );
        let t = &h.trigger_late_us;
        let why = match o.trigger {
            SimTrigger::Software => {
                "this host's wake-up latency, which the slack and the windows shown again pay for"
            }
            SimTrigger::Scheduled => {
                "late only where a command reached its camera after its window's start"
            }
        };
        println!(
            "  triggers late by {:.0} us (median), {:.0} us (p99), {:.0} us (worst): {why}",
            t[0], t[1], t[2]
        );
    }
    if let Some(r) = &b.relight {
        println!(
            "relight: dual image from {} cameras ({} entries) in {:.1} ms, {:.2} GB/s = {:.0}% of the {:.2} GB/s read bandwidth (target >= 50%)",
            r.cameras, r.nnz, r.ms_per_image, r.gb_per_s, 100.0 * r.fraction_of_bandwidth, r.memory_gb_per_s
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frames_row(scene: &str, cameras: usize, scheme: &str, frames: f64, dual: f64) -> FramesRow {
        FramesRow {
            scene: scene.into(),
            cameras,
            scheme: scheme.into(),
            seeds: 1,
            patterns: frames / 6.0,
            frames_per_camera: frames,
            bracket_retakes: 0.0,
            dual_rel_rmse: dual,
            frames_range: (frames as u64, frames as u64),
            dual_range: (dual, dual),
            duals: vec![dual],
            seconds: 1.0,
        }
    }

    fn orchestration_row(agents: usize, ratio: f64) -> OrchestrationRow {
        OrchestrationRow {
            agents,
            trigger: SimTrigger::Software,
            wall_s: 3.0 * ratio,
            camera_bound_s: 3.0,
            ratio,
            ratios: vec![ratio],
            retakes: 0,
            overhead: demo::Overhead::default(),
        }
    }

    fn agent_row(camera: &str, total_ms: f64, memory_pass_ms: f64) -> AgentRow {
        AgentRow {
            camera: camera.into(),
            merge_ms: total_ms,
            track_ms: 0.0,
            merge_fresh_ms: total_ms,
            track_every_pixel_ms: 0.0,
            merge_recycled_ms: total_ms,
            track_some_pixels_ms: 0.0,
            level_end_ms: None,
            level_frames: None,
            total_ms,
            memory_pass_ms,
            over_memory_pass: total_ms / memory_pass_ms,
        }
    }

    /// A bench of hand-chosen figures, each just on one side of its target.
    fn bench() -> Bench {
        let best = "best";
        Bench {
            machine: "2 cores, test".into(),
            best_scheme: best.into(),
            frame_sizes: "128x96 with 80x60 cameras".into(),
            frames: vec![
                // 30% fewer at a lower error: met. The cheaper row has a
                // higher error, so it misses and is not the one shown.
                frames_row("plane", 1, PAPER, 1000.0, 0.0100),
                frames_row("plane", 1, best, 700.0, 0.0099),
                frames_row("plane", 1, "cheap", 500.0, 0.0200),
                // The best row misses (20% fewer); another row meets.
                frames_row("plane", 4, PAPER, 1000.0, 0.0100),
                frames_row("plane", 4, best, 800.0, 0.0090),
                frames_row("plane", 4, "other", 650.0, 0.0095),
                // No row meets: the best one is shown, missed.
                frames_row("box", 1, PAPER, 1000.0, 0.0100),
                frames_row("box", 1, best, 600.0, 0.0110),
            ],
            planner: Some(PlannerRow {
                candidate_blocks: 1 << 20,
                conflict_sets: 1000,
                frames: 16,
                seconds: 1.07,
                peak_rss_mb: 176.0,
            }),
            agent: vec![
                agent_row("640x480", 2.5, 1.0),
                agent_row("2048x2048", 30.0, 9.0),
            ],
            codec: Some(CodecRow {
                entries: 1000,
                quantum: 1e-6,
                bytes_per_entry: 4.23,
                bytes_per_entry_exact: 5.36,
                encode_mb_per_s_exact: 400.0,
                encode_mb_per_s: 500.0,
                decode_mb_per_s: 300.0,
                memcpy_mb_per_s: 5000.0,
            }),
            orchestration: vec![
                orchestration_row(1, 1.02),
                orchestration_row(4, 1.2),
                orchestration_row(16, 1.051),
            ],
            relight: Some(RelightRow {
                cameras: 16,
                nnz: 1000,
                ms_per_image: 5.0,
                bytes_read: 1 << 20,
                gb_per_s: 2.5,
                memory_gb_per_s: 5.0,
                fraction_of_bandwidth: 0.5,
            }),
            targets: Vec::new(),
        }
    }

    #[test]
    fn every_figure_is_judged_against_its_target() {
        let t = targets(&bench());
        let got: Vec<(&str, &str)> = t
            .iter()
            .map(|r| (r.figure.as_str(), r.verdict.as_str()))
            .collect();
        assert_eq!(
            got,
            [
                ("frames: plane x1 at 128x96 with 80x60 cameras (best)", MET),
                ("frames: plane x4 at 128x96 with 80x60 cameras (other)", MET),
                ("frames: box x1 at 128x96 with 80x60 cameras (best)", MISSED),
                (
                    "planner: a level of 1048576 candidate blocks, 1000 conflict sets",
                    MISSED
                ),
                ("agent per frame (HDR merge and tracker), 640x480", MET),
                // 30 ms is under 33.3 but 3.33x the memory pass.
                ("agent per frame (HDR merge and tracker), 2048x2048", MISSED),
                ("column codec, 1000 RGB entries", MET),
                // Below 16 agents the issue sets no target.
                ("orchestration, 1 agent", ""),
                ("orchestration, 4 agents", ""),
                ("orchestration, 16 agents", MISSED),
                ("relighting: a dual image from 16 cameras", MET),
            ]
        );
        assert_eq!(
            t[0].measured,
            "700 frames a camera (30.0% fewer), dual error 0.00990"
        );
        assert_eq!(
            t[1].reference,
            "the paper's algorithm: 1000 frames, dual error 0.01000"
        );
        assert_eq!(t[7].target, "");
        assert_eq!(t[8].target, "");
    }

    #[test]
    fn the_targets_table_is_markdown_with_a_row_a_figure() {
        let mut b = bench();
        b.targets = targets(&b);
        b.targets[0].measured = "a | b".into();
        let md = targets_markdown(&b);
        let lines: Vec<&str> = md.lines().collect();
        assert_eq!(lines[0], "targets (machine: 2 cores, test)");
        assert_eq!(lines.len(), 4 + b.targets.len());
        for l in &lines[2..] {
            // Five cells: a pipe in a cell's text would split it.
            assert_eq!(l.matches('|').count(), 6, "{l}");
        }
        assert!(lines[4].contains("a / b"), "{}", lines[4]);
        // The 4-agent row has no target: its empty cells show a dash.
        assert!(lines
            .iter()
            .any(|l| l.starts_with("| orchestration, 4 agents |") && l.ends_with("| - | - |")));
    }
}

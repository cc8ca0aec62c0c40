//! `coordinator demo`: captures a simulated rig and writes the dual image, the
//! floodlit primal image, a relit image and `report.json` with the errors
//! against the ground truth. Runs the capture in this process (the networked
//! runtime is the next step of the roadmap).

use anyhow::{bail, Context, Result};
use common::acquisition::{Rgb, Scheme};
use common::capture::{capture_in_process, evaluate, CaptureEvent, CaptureStats, Evaluation};
use common::config::RigConfig;
use common::io::{write_exr, write_npy_image, write_png, PngOptions, RgbImage};
use common::relight::{self, Reconstruction};
use common::sim::{SceneKind, SimCamera, SimScene};
use serde::Serialize;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

/// Options of `coordinator demo` that override the rig config.
#[derive(clap::Args, Debug, Clone)]
pub struct DemoArgs {
    /// Output directory (created if missing).
    #[arg(long, default_value = "out/demo")]
    pub out: PathBuf,
    /// Rig config; the embedded `configs/demo.toml` by default.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Scene: plane, mirror-caustic, diffuse-box, or file (with --transport).
    #[arg(long)]
    pub scene: Option<String>,
    /// Scheme: brute-force, fixed-blocks, adaptive, hierarchical, or `all` to compare them.
    #[arg(long)]
    pub scheme: Option<String>,
    /// Projector resolution, WxH.
    #[arg(long, value_parser = parse_size)]
    pub projector: Option<(u32, u32)>,
    /// Camera resolution, WxH (every camera).
    #[arg(long, value_parser = parse_size)]
    pub camera: Option<(u32, u32)>,
    /// Number of cameras.
    #[arg(long)]
    pub cameras: Option<usize>,
    /// Dense float32 .npy transport file, one per camera (implies --scene file).
    #[arg(long)]
    pub transport: Vec<PathBuf>,
    /// Scene seed.
    #[arg(long)]
    pub seed: Option<u64>,
    /// Energy renormalisation against the floodlit frame (Section 3.4).
    #[arg(long)]
    pub renormalise: bool,
    /// Exposure bracket in microseconds, e.g. 1000,4000,16000,64000.
    #[arg(long, value_delimiter = ',')]
    pub bracket: Vec<u32>,
}

pub fn parse_size(s: &str) -> Result<(u32, u32), String> {
    let (w, h) = s
        .split_once(['x', 'X'])
        .ok_or_else(|| format!("'{s}' is not WxH"))?;
    let w: u32 = w.trim().parse().map_err(|_| format!("'{s}': bad width"))?;
    let h: u32 = h.trim().parse().map_err(|_| format!("'{s}': bad height"))?;
    if w == 0 || h == 0 {
        return Err(format!("'{s}': sizes must be positive"));
    }
    Ok((w, h))
}

/// `report.json`.
#[derive(Serialize, Debug)]
pub struct Report {
    pub scene: String,
    pub algorithm: String,
    pub projector: [u32; 2],
    pub camera: [u32; 2],
    pub cameras: usize,
    pub levels: usize,
    pub patterns: u64,
    pub frames: u64,
    pub nnz: usize,
    pub brute_force_patterns: u64,
    pub dual_rel_rmse: f64,
    pub relight_rel_rmse: f64,
    pub energy_ratio: f64,
    pub wall_s: f64,
    pub capture_wall_s: f64,
    pub relight_rel_rmse_per_camera: Vec<f64>,
    pub relight_rel_rmse_per_region: std::collections::BTreeMap<String, f64>,
    pub noise_floor: Vec<f32>,
    pub per_level: Vec<common::capture::LevelStats>,
    pub version: &'static str,
    /// The other schemes' figures, with `--scheme all`.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub compare: Vec<Report>,
}

fn build_config(args: &DemoArgs) -> Result<RigConfig> {
    let mut cfg = match &args.config {
        Some(path) => RigConfig::load(path)?,
        None => RigConfig::demo(),
    };
    if let Some(s) = &args.scene {
        cfg.scene.kind = SceneKind::from_name(s).with_context(|| {
            format!("--scene '{s}': expected plane, mirror-caustic, diffuse-box or file")
        })?;
    }
    if !args.transport.is_empty() {
        cfg.scene.kind = SceneKind::File;
        cfg.scene.transport_files = args.transport.clone();
    }
    if let Some((w, h)) = args.projector {
        cfg.projector.width = w;
        cfg.projector.height = h;
    }
    let n = args
        .cameras
        .unwrap_or(if cfg.scene.kind == SceneKind::File {
            cfg.scene.transport_files.len()
        } else {
            cfg.cameras.len()
        });
    let (cw, ch) = args
        .camera
        .unwrap_or((cfg.cameras[0].width, cfg.cameras[0].height));
    if n != cfg.cameras.len() || args.camera.is_some() {
        cfg.set_cameras(n, cw, ch);
    }
    if let Some(seed) = args.seed {
        cfg.scene.seed = seed;
    }
    if args.renormalise {
        cfg.capture.renormalise = true;
    }
    if !args.bracket.is_empty() {
        cfg.capture.bracket.exposures_us = args.bracket.clone();
        if let Err(e) = cfg.capture.bracket.validate() {
            bail!("--bracket: {e}");
        }
    }
    if cfg.scene.kind == SceneKind::File && cfg.scene.transport_files.len() != cfg.cameras.len() {
        bail!(
            "--transport: {} files for {} cameras (one file per camera)",
            cfg.scene.transport_files.len(),
            cfg.cameras.len()
        );
    }
    if let Err(e) = cfg.capture.scheme.validate(cfg.projector_size()) {
        bail!("capture.scheme: {e}");
    }
    Ok(cfg)
}

fn to_image(w: u32, h: u32, data: Vec<Rgb>) -> RgbImage {
    RgbImage {
        width: w,
        height: h,
        data,
    }
}

/// Runs one capture and evaluates it; writes images when `out` is given.
fn run_one(cfg: &RigConfig, scene: &Arc<SimScene>, out: Option<&Path>) -> Result<Report> {
    let start = Instant::now();
    let mut cams: Vec<SimCamera> = (0..cfg.cameras.len())
        .map(|i| {
            SimCamera::new(
                scene.clone(),
                i,
                cfg.sensor.clone(),
                cfg.scene.seed.wrapping_add(1000 + i as u64),
            )
        })
        .collect();
    let scheme_name = cfg.capture.scheme.name();
    let mut last_draw = Instant::now();
    let mut stderr = std::io::stderr();
    let tty = std::io::IsTerminal::is_terminal(&stderr);
    let capture = capture_in_process(&mut cams, &cfg.capture, &mut |ev| match ev {
        CaptureEvent::Progress {
            level,
            frame,
            frames,
            nnz,
        } if tty && (last_draw.elapsed().as_millis() > 200 || frame == frames) => {
            last_draw = Instant::now();
            let _ = write!(
                stderr,
                "\r  {scheme_name} level {level}: frame {frame}/{frames}, {nnz} entries stored   "
            );
            let _ = stderr.flush();
        }
        CaptureEvent::LevelDone {
            stats, summaries, ..
        } => {
            // What drives the next level's frame count (RUST_LOG=debug).
            for (camera, s) in summaries.iter().enumerate() {
                tracing::debug!(
                    camera,
                    subdivided = s.subdivided.len(),
                    conflict_sets = s.conflict_sets.len(),
                    largest_set = s.conflict_sets.iter().map(|x| x.len()).max().unwrap_or(0),
                    "level summary"
                );
            }
            let _ = writeln!(
                stderr,
                "\r  {scheme_name} level {} ({:?}): {} frames, {} blocks lit, {} entries, {:.1} s",
                stats.index, stats.grid, stats.frames, stats.blocks_lit, stats.nnz, stats.wall_s
            );
        }
        _ => {}
    });
    let capture_wall_s = capture.stats.wall_s;
    let recon = Reconstruction::Bicubic;
    let eval = evaluate(scene, &capture.transport, recon, 8, cfg.scene.seed);
    let p = scene.projector();
    if let Some(out) = out {
        let opts = PngOptions::default();
        let dual = to_image(
            p.width,
            p.height,
            relight::dual_of_ones(&capture.transport, recon),
        );
        write_png(&out.join("dual.png"), &dual, &opts)?;
        write_exr(&out.join("dual.exr"), &dual)?;
        write_npy_image(&out.join("dual.npy"), &dual)?;
        let truth = to_image(p.width, p.height, scene.dual_of_ones());
        write_png(&out.join("dual_truth.png"), &truth, &opts)?;
        let c0 = &capture.transport.cameras[0];
        let primal = to_image(c0.width, c0.height, capture.flood[0].clone());
        write_png(&out.join("primal.png"), &primal, &opts)?;
        write_exr(&out.join("primal.exr"), &primal)?;
        // Relit: the primal view under a projector pattern of diagonal colour stripes.
        let stripes: Vec<Rgb> = (0..p.pixels())
            .map(|j| {
                let (x, y) = ((j % p.width as usize) as u32, (j / p.width as usize) as u32);
                match ((x + y) / (p.width / 16).max(1)) % 3 {
                    0 => [1.0, 0.2, 0.2],
                    1 => [0.2, 1.0, 0.2],
                    _ => [0.2, 0.2, 1.0],
                }
            })
            .collect();
        let relit = to_image(c0.width, c0.height, relight::primal(c0, &stripes, p, recon));
        write_png(&out.join("relit.png"), &relit, &opts)?;
    }
    Ok(make_report(
        cfg,
        &capture.stats,
        &eval,
        capture.transport.nnz(),
        capture_wall_s,
        start.elapsed().as_secs_f64(),
    ))
}

fn make_report(
    cfg: &RigConfig,
    stats: &CaptureStats,
    eval: &Evaluation,
    nnz: usize,
    capture_wall_s: f64,
    wall_s: f64,
) -> Report {
    let p = cfg.projector_size();
    Report {
        scene: cfg.scene.kind.name().to_string(),
        algorithm: cfg.capture.scheme.name().to_string(),
        projector: [p.width, p.height],
        camera: [cfg.cameras[0].width, cfg.cameras[0].height],
        cameras: cfg.cameras.len(),
        levels: stats.levels.len(),
        patterns: stats.patterns,
        frames: stats.frames,
        nnz,
        brute_force_patterns: p.pixels() as u64,
        dual_rel_rmse: eval.dual_rel_rmse,
        relight_rel_rmse: eval.relight_rel_rmse,
        energy_ratio: eval.energy_ratio,
        wall_s,
        capture_wall_s,
        relight_rel_rmse_per_camera: eval.relight_rel_rmse_per_camera.clone(),
        relight_rel_rmse_per_region: eval
            .relight_rel_rmse_per_region
            .iter()
            .map(|(r, e)| (r.name().to_string(), *e))
            .collect(),
        noise_floor: stats.noise_floor.clone(),
        per_level: stats.levels.clone(),
        version: common::VERSION,
        compare: Vec::new(),
    }
}

pub fn run(args: DemoArgs) -> Result<()> {
    let mut cfg = build_config(&args)?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating output directory {}", args.out.display()))?;
    let schemes: Vec<Scheme> = match args.scheme.as_deref() {
        None => vec![cfg.capture.scheme.clone()],
        Some("all") => Scheme::NAMES
            .iter()
            .map(|n| Scheme::from_name(n).unwrap())
            .collect(),
        Some(name) => vec![Scheme::from_name(name).with_context(|| {
            format!(
                "--scheme '{name}': expected one of {:?} or all",
                Scheme::NAMES
            )
        })?],
    };
    let p = cfg.projector_size();
    eprintln!(
        "demo: scene {} (seed {}), projector {}x{}, {} camera(s) of {}x{}, scheme(s) {:?}",
        cfg.scene.kind.name(),
        cfg.scene.seed,
        p.width,
        p.height,
        cfg.cameras.len(),
        cfg.cameras[0].width,
        cfg.cameras[0].height,
        schemes.iter().map(|s| s.name()).collect::<Vec<_>>()
    );
    let t = Instant::now();
    let scene = Arc::new(SimScene::build(cfg.scene_params()).map_err(anyhow::Error::msg)?);
    eprintln!("  scene built in {:.1} s", t.elapsed().as_secs_f64());
    let mut reports = Vec::new();
    for (i, scheme) in schemes.iter().enumerate() {
        cfg.capture.scheme = scheme.clone();
        let r = run_one(&cfg, &scene, (i == 0).then_some(args.out.as_path()))?;
        eprintln!(
            "  {}: {} patterns ({} brute force), {} frames/camera, nnz {}, dual_rel_rmse {:.4}, relight_rel_rmse {:.4}, energy_ratio {:.4}, {:.1} s",
            r.algorithm, r.patterns, r.brute_force_patterns, r.frames, r.nnz, r.dual_rel_rmse, r.relight_rel_rmse, r.energy_ratio, r.capture_wall_s
        );
        reports.push(r);
    }
    let mut report = reports.remove(0);
    report.compare = reports;
    let path = args.out.join("report.json");
    std::fs::write(&path, serde_json::to_string_pretty(&report)?)
        .with_context(|| format!("writing {}", path.display()))?;
    eprintln!(
        "wrote {}/{{dual,dual_truth,primal,relit}}.png, dual.exr, dual.npy, report.json",
        args.out.display()
    );
    Ok(())
}

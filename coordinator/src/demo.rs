//! `coordinator demo`: captures a simulated rig and writes the dual image, the
//! floodlit primal image, a relit image and `report.json` with the errors
//! against the ground truth. By default the capture runs as on a real rig: this
//! process is the coordinator, and one `node-agent` process per camera joins it
//! over QUIC on loopback with certificates from a throwaway rig CA; the T it
//! evaluates is read back from the store. `--in-process` runs the same state
//! machines without a network, for comparison.

use crate::session;
use anyhow::{bail, Context, Result};
use common::acquisition::{Rgb, Scheme};
use common::capture::{capture_in_process, evaluate, CaptureEvent, CaptureStats, Evaluation};
use common::config::{AgentConfig, RigConfig};
use common::io::{write_exr, write_npy_image, write_png, PngOptions, RgbImage};
use common::net::{RigPki, COORDINATOR_NAME};
use common::relight::{self, Reconstruction};
use common::sim::{SceneKind, SimCamera, SimScene};
use common::store::Store;
use common::transport::Transport;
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
    /// Capture in this process, without the network and node agents.
    #[arg(long)]
    pub in_process: bool,
    /// Simulated cameras take their exposure time for real (timing benchmarks).
    #[arg(long)]
    pub real_time: bool,
    /// Sensor readout time per exposure, microseconds (with --real-time).
    #[arg(long)]
    pub readout_us: Option<u64>,
}

/// Figures of a networked capture.
#[derive(Serialize, Debug, Clone)]
pub struct NetworkFigures {
    pub agents: usize,
    /// Wall time of the capture session, first frame to last acknowledgement.
    pub session_wall_s: f64,
    /// Camera time the capture needed: the sum, over every frame and every
    /// re-exposure of a frame that saturated at its planned bracket, of the
    /// bracket's exposures plus readout. Showings again after a missed window
    /// or for a rejoining agent are overhead, not camera time.
    pub camera_bound_s: f64,
    pub wall_over_camera_bound: f64,
    /// Where the wall time beyond the camera-bound time went.
    pub overhead: Overhead,
    pub frame_showings: usize,
    pub retakes: usize,
    pub column_blobs: u64,
    pub column_bytes: u64,
    pub column_entries: u64,
    pub bytes_per_entry: f64,
    /// Column bytes over the time spent decoding and storing them.
    pub ingest_mb_per_s: f64,
    pub store: String,
    pub timing: String,
}

/// Wall time beyond the camera-bound time, by cause (seconds).
#[derive(Serialize, Debug, Clone, Default)]
pub struct Overhead {
    /// Display windows' slack: spare time after the bracket.
    pub slack_s: f64,
    /// Brackets shown again after a missed window (or for a rejoining agent).
    pub shown_again_s: f64,
    /// Time between one window's end and the next one's start...
    pub between_windows_s: f64,
    /// ...of which between calibration and the levels, or two levels
    /// (results in, planning, the next schedule's lead).
    pub between_levels_s: f64,
    /// Before the first window and after the last (the last level's store).
    pub before_and_after_s: f64,
    /// How late the cameras' exposures started after their window's start
    /// (and the pattern's settling), over every exposure of every showing,
    /// microseconds: the median, the 99th percentile and the worst. This is
    /// the host's wake-up latency for the simulated triggers, which is what the
    /// slack and the windows shown again pay for.
    pub trigger_late_us: [f64; 3],
}

impl Overhead {
    /// From the showings of a capture: `busy_ns` is the part of a window
    /// the cameras take (the rest is slack).
    pub fn of(
        frames: &[crate::session::FrameTiming],
        busy_ns: impl Fn(&[u32]) -> u64,
        settle_ns: u64,
        wall_s: f64,
    ) -> Overhead {
        let mut o = Overhead::default();
        let mut late: Vec<u64> = frames
            .iter()
            .flat_map(|f| {
                f.exposures
                    .iter()
                    .map(move |e| e.start_ns.saturating_sub(f.display_start_ns + settle_ns))
            })
            .collect();
        late.sort_unstable();
        if let Some(&worst) = late.last() {
            let at = |q: f64| late[((late.len() - 1) as f64 * q).round() as usize] as f64 * 1e-3;
            o.trigger_late_us = [at(0.5), at(0.99), worst as f64 * 1e-3];
        }
        let mut shown: Vec<&crate::session::FrameTiming> = frames.iter().collect();
        shown.sort_by_key(|f| f.display_start_ns);
        let missed: std::collections::HashSet<u64> = frames
            .iter()
            .filter(|f| !f.missed_by.is_empty())
            .map(|f| f.frame_id)
            .collect();
        let mut span_ns = 0;
        for (i, f) in shown.iter().enumerate() {
            let busy = busy_ns(&f.exposures_us).min(f.window_ns);
            o.slack_s += (f.window_ns - busy) as f64 * 1e-9;
            if f.attempt > 0 && missed.contains(&f.frame_id) {
                o.shown_again_s += busy as f64 * 1e-9;
            }
            span_ns += f.window_ns;
            if let Some(prev) = i.checked_sub(1).map(|j| shown[j]) {
                let gap = f
                    .display_start_ns
                    .saturating_sub(prev.display_start_ns + prev.window_ns);
                o.between_windows_s += gap as f64 * 1e-9;
                if (prev.kind == "level") != (f.kind == "level") || prev.level != f.level {
                    o.between_levels_s += gap as f64 * 1e-9;
                }
                span_ns += gap;
            }
        }
        o.before_and_after_s = (wall_s - span_ns as f64 * 1e-9).max(0.0);
        o
    }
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
    /// `networked` (coordinator and node-agent processes) or `in-process`.
    pub runtime: String,
    /// Sum over frames of the bracket's exposure plus readout (networked).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub camera_bound_s: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub network: Option<NetworkFigures>,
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
    if cfg.scene.kind == SceneKind::File && cfg.scene.transport_files.len() != cfg.views().len() {
        bail!(
            "--transport: {} files for {} cameras (one file per camera)",
            cfg.scene.transport_files.len(),
            cfg.views().len()
        );
    }
    if let Err(e) = cfg.capture.scheme.validate(cfg.projector_size()) {
        bail!("capture.scheme: {e}");
    }
    if args.real_time {
        cfg.timing.simulate_exposure_time = true;
    }
    if let Some(r) = args.readout_us {
        cfg.timing.readout_us = r;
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

/// A capture's result, however it ran.
struct Captured {
    transport: Transport,
    flood0: Vec<Rgb>,
    stats: CaptureStats,
    network: Option<NetworkFigures>,
}

fn capture_here(cfg: &RigConfig, scene: &Arc<SimScene>) -> Captured {
    let mut cams: Vec<SimCamera> = (0..cfg.views().len())
        .map(|i| SimCamera::for_rig(scene.clone(), i, i, cfg.sensor.clone(), cfg.scene.seed))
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
        CaptureEvent::LevelDone { stats, .. } => {
            let _ = writeln!(
                stderr,
                "\r  {scheme_name} level {} ({:?}): {} frames, {} blocks lit, {} entries, {:.1} s",
                stats.index, stats.grid, stats.frames, stats.blocks_lit, stats.nnz, stats.wall_s
            );
        }
        _ => {}
    });
    Captured {
        flood0: capture.flood[0].clone(),
        transport: capture.transport,
        stats: capture.stats,
        network: None,
    }
}

/// The `node-agent` binary beside this one (or `$DP_NODE_AGENT`).
fn node_agent_binary() -> Result<PathBuf> {
    if let Some(p) = std::env::var_os("DP_NODE_AGENT") {
        return Ok(PathBuf::from(p));
    }
    let me = std::env::current_exe()?;
    let p = me.with_file_name("node-agent");
    if !p.is_file() {
        bail!(
            "{} not found: the demo starts node-agent processes; build them with `cargo build --release --workspace`",
            p.display()
        );
    }
    Ok(p)
}

/// A coordinator in this process and one node-agent process per agent of the
/// rig (one per camera by default) on loopback, with a throwaway rig CA.
fn capture_networked(cfg: &RigConfig, out: &Path) -> Result<Captured> {
    // Absolute: the agents' configs name their certificates, and an agent
    // config's relative paths are taken from the config's own directory.
    let rig_dir = std::path::absolute(out.join("rig"))
        .with_context(|| format!("the output directory {}", out.display()))?;
    let _ = std::fs::remove_dir_all(&rig_dir);
    std::fs::create_dir_all(&rig_dir).with_context(|| format!("creating {}", rig_dir.display()))?;
    let pki = RigPki::new(rig_dir.join("pki"));
    pki.init(&[])?;
    let mut cfg = cfg.clone();
    if cfg.agents.is_empty() {
        cfg.one_agent_per_camera();
    }
    cfg.network.pki = pki.dir.clone();
    cfg.network.listen = "127.0.0.1:0".into();
    let mut agent_configs = Vec::new();
    for a in &cfg.agents {
        let (cert, key) = pki.issue_agent(&a.name)?;
        agent_configs.push(AgentConfig {
            name: a.name.clone(),
            coordinator: String::new(),
            server_name: COORDINATOR_NAME.into(),
            ca: pki.ca_cert(),
            cert,
            key,
            cameras: cfg.sim_agent_cameras(&a.cameras),
            max_backoff_s: 1.0,
        });
    }
    let store_dir = out.join("store");
    let _ = std::fs::remove_dir_all(&store_dir);
    let agent_bin = node_agent_binary()?;
    let rt = tokio::runtime::Runtime::new()?;
    let outcome = rt.block_on(async {
        let (tx, rx) = tokio::sync::oneshot::channel();
        let (c2, sd) = (cfg.clone(), store_dir.clone());
        let session = tokio::spawn(async move {
            session::capture(c2, &sd, session::StoreMode::Create, Some(tx)).await
        });
        let Ok(addr) = rx.await else {
            return session.await?;
        };
        let mut children = Vec::new();
        for mut a in agent_configs {
            a.coordinator = addr.to_string();
            let path = rig_dir.join(format!("{}.toml", a.name));
            std::fs::write(&path, a.to_toml())?;
            let log_path = rig_dir.join(format!("{}.log", a.name));
            let log = std::fs::File::create(&log_path)?;
            let child = tokio::process::Command::new(&agent_bin)
                .arg("run")
                .arg("--config")
                .arg(&path)
                .arg("--once")
                .stdout(std::process::Stdio::null())
                .stderr(log)
                .kill_on_drop(true)
                .spawn()
                .with_context(|| format!("starting {}", agent_bin.display()))?;
            children.push((a.name, child, log_path));
        }
        let outcome = session.await??;
        for (name, mut child, log) in children {
            match tokio::time::timeout(std::time::Duration::from_secs(10), child.wait()).await {
                Ok(Ok(st)) if st.success() => {}
                other => bail!(
                    "node agent {name} did not finish cleanly ({other:?}); its log: {}",
                    log.display()
                ),
            }
        }
        Ok(outcome)
    })?;
    let store = Store::open(&store_dir)?;
    let transport = store.read_transport()?;
    let flood0 = store
        .read_flood(0)?
        .context("the store holds no floodlit image of camera 0")?;
    let timing_path = out.join("timing.json");
    std::fs::write(&timing_path, serde_json::to_string(&outcome.frames)?)
        .with_context(|| format!("writing {}", timing_path.display()))?;
    let ing = &outcome.ingest;
    let busy = (ing.decode_s + ing.store_s).max(1e-9);
    let network = NetworkFigures {
        agents: outcome.agents.len(),
        session_wall_s: outcome.stats.wall_s,
        camera_bound_s: outcome.camera_bound_s,
        wall_over_camera_bound: outcome.stats.wall_s / outcome.camera_bound_s.max(1e-9),
        overhead: Overhead::of(
            &outcome.frames,
            |e| cfg.timing.busy_ns(e, false),
            cfg.timing.settle_us * 1000,
            outcome.stats.wall_s,
        ),
        frame_showings: outcome.frames.len(),
        retakes: outcome.frames.iter().filter(|f| f.attempt > 0).count(),
        column_blobs: ing.blobs,
        column_bytes: ing.bytes,
        column_entries: ing.entries,
        bytes_per_entry: ing.bytes as f64 / ing.entries.max(1) as f64,
        ingest_mb_per_s: ing.bytes as f64 / busy / 1e6,
        store: store_dir.display().to_string(),
        timing: timing_path.display().to_string(),
    };
    Ok(Captured {
        transport,
        flood0,
        stats: outcome.stats,
        network: Some(network),
    })
}

/// A networked capture of `cfg` (into `out`), for its network figures alone.
pub fn capture_networked_figures(cfg: &RigConfig, out: &Path) -> Result<NetworkFigures> {
    Ok(capture_networked(cfg, out)?
        .network
        .expect("a networked capture has network figures"))
}

/// Runs one capture and evaluates it; writes images when `write` is set.
fn run_one(
    cfg: &RigConfig,
    scene: &Arc<SimScene>,
    out: &Path,
    write: bool,
    in_process: bool,
) -> Result<Report> {
    let start = Instant::now();
    let capture = if in_process {
        capture_here(cfg, scene)
    } else {
        capture_networked(cfg, out)?
    };
    let capture_wall_s = capture.stats.wall_s;
    let recon = Reconstruction::Bicubic;
    let eval = evaluate(scene, &capture.transport, recon, 8, cfg.scene.seed);
    let p = scene.projector();
    if write {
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
        let primal = to_image(c0.width, c0.height, capture.flood0.clone());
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
    let mut report = make_report(
        cfg,
        &capture.stats,
        &eval,
        capture.transport.nnz(),
        capture_wall_s,
        start.elapsed().as_secs_f64(),
    );
    report.runtime = if in_process {
        "in-process"
    } else {
        "networked"
    }
    .into();
    report.camera_bound_s = capture.network.as_ref().map(|n| n.camera_bound_s);
    report.network = capture.network;
    Ok(report)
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
        camera: [cfg.views()[0].width, cfg.views()[0].height],
        cameras: cfg.views().len(),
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
        runtime: String::new(),
        camera_bound_s: None,
        network: None,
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
        // Each compared scheme keeps its own store.
        let out = if i == 0 {
            args.out.clone()
        } else {
            args.out.join("compare").join(scheme.name())
        };
        std::fs::create_dir_all(&out)?;
        let r = run_one(&cfg, &scene, &out, i == 0, args.in_process)?;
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::session::{ExposureTiming, FrameTiming};

    fn showing(
        frame_id: u64,
        attempt: u32,
        level: u32,
        start_ms: u64,
        late_us: &[u64],
        missed_by: &[&str],
    ) -> FrameTiming {
        let display_start_ns = start_ms * 1_000_000;
        FrameTiming {
            frame_id,
            attempt,
            kind: "level".into(),
            level: Some(level),
            index: Some(0),
            display_start_ns,
            window_ns: 10_000_000,
            exposures_us: vec![4000, 4000],
            exposures: late_us
                .iter()
                .enumerate()
                .map(|(i, &l)| ExposureTiming {
                    agent: format!("agent-{i}"),
                    camera: i as u32,
                    start_ns: display_start_ns + l * 1000,
                    end_ns: display_start_ns + l * 1000 + 8_000_000,
                    device_timestamps_ns: Vec::new(),
                })
                .collect(),
            missed_by: missed_by.iter().map(|a| a.to_string()).collect(),
            presented_ns: None,
        }
    }

    /// Three showings by hand: frame 1 (missed by one agent), its retake 2 ms
    /// after it, frame 2 of the next level 8 ms after that; windows of 10 ms
    /// for brackets of 8 ms; 45 ms of wall time.
    #[test]
    fn overhead_splits_the_wall_time_beyond_the_cameras_by_cause() {
        let frames = vec![
            showing(1, 0, 0, 0, &[100, 300], &["agent-1"]),
            showing(2, 0, 1, 30, &[50], &[]),
            showing(1, 1, 0, 12, &[200], &[]),
        ];
        let busy = |e: &[u32]| e.iter().map(|&x| x as u64 * 1000).sum();
        let o = Overhead::of(&frames, busy, 0, 0.045);
        for (what, got, want) in [
            ("slack", o.slack_s, 0.006),
            ("shown again", o.shown_again_s, 0.008),
            ("between windows", o.between_windows_s, 0.010),
            ("between levels", o.between_levels_s, 0.008),
            ("before and after", o.before_and_after_s, 0.005),
        ] {
            assert!(
                (got - want).abs() < 1e-9,
                "{what}: {got} s, {want} s by hand"
            );
        }
        // Lateness 50, 100, 200, 300 us: the median is the sample at rank
        // round(3 / 2) = 2, the 99th percentile at round(2.97) = 3.
        assert_eq!(o.trigger_late_us, [200.0, 300.0, 300.0]);
        // Measured from the pattern's settling: 100 us of it leaves 0, 0, 100, 200.
        let o = Overhead::of(&frames, busy, 100_000, 0.045);
        assert_eq!(o.trigger_late_us, [100.0, 200.0, 200.0]);
    }
}

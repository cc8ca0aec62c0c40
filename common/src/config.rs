//! The rig config (TOML): projector, cameras, scene (for the simulated rig),
//! capture scheme and bracket. Parsed and checked before anything starts; every
//! error names the file, the key and the problem. Example: `configs/demo.toml`.

use crate::capture::CaptureSettings;
use crate::geometry::ProjectorSize;
use crate::sim::{CameraPose, SceneKind, SceneParams, SensorModel, SimCameraSpec};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// The embedded default rig: the simulated demo.
pub const DEMO_CONFIG: &str = include_str!("../../configs/demo.toml");

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RigConfig {
    pub projector: ProjectorConfig,
    #[serde(default)]
    pub scene: SceneConfig,
    pub capture: CaptureSettings,
    /// Sensor model of the simulated cameras.
    #[serde(default)]
    pub sensor: SensorModel,
    pub cameras: Vec<CameraConfig>,
    /// The node agents the coordinator waits for, and the cameras each drives.
    #[serde(default)]
    pub agents: Vec<AgentEntry>,
    #[serde(default)]
    pub network: NetworkConfig,
    #[serde(default)]
    pub timing: TimingConfig,
    /// How the projector shows patterns (not part of what a capture measured:
    /// a capture may resume with another display driver).
    #[serde(default)]
    pub display: DisplayConfig,
}

/// The projector driver.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct DisplayConfig {
    /// `virtual`: simulated cameras render the scheduled pattern themselves;
    /// `network`: projector hosts (`display.watchers`, e.g. the simulated GigE
    /// Vision camera host) receive the schedule and show it on their clock;
    /// `window`: a full-screen window on an X11 output of this machine.
    #[serde(default)]
    pub driver: DisplayDriver,
    /// For `network`: the projector hosts the capture waits for (certificate names).
    #[serde(default)]
    pub watchers: Vec<String>,
    /// For `window`.
    #[serde(default)]
    pub window: WindowConfig,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum DisplayDriver {
    #[default]
    Virtual,
    Network,
    Window,
}

/// A projector driven as an X11 window covering one output.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct WindowConfig {
    /// The X display (`$DISPLAY` when empty).
    pub x_display: String,
    /// Top-left corner of the projector's output in the X screen (see `xrandr`);
    /// the window is the projector's size, borderless, above everything.
    pub x: i32,
    pub y: i32,
    /// Linear intensity of a lit pixel and of a dark one, in [0, 1] (sent through `gamma`).
    pub white: f32,
    pub black: f32,
    /// The projector's gamma: a linear intensity `i` is sent as `255 i^(1/gamma)`.
    /// Binary patterns use only `white` and `black`.
    pub gamma: f32,
}

impl Default for WindowConfig {
    fn default() -> Self {
        WindowConfig {
            x_display: String::new(),
            x: 0,
            y: 0,
            white: 1.0,
            black: 0.0,
            gamma: 2.2,
        }
    }
}

impl WindowConfig {
    /// The 8-bit drive value of linear intensity `i` in [0, 1].
    pub fn drive(&self, i: f32) -> u8 {
        let i = i.clamp(0.0, 1.0);
        (255.0 * i.powf(1.0 / self.gamma)).round() as u8
    }
}

/// A node agent the rig expects.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AgentEntry {
    /// Its name, as in its certificate.
    pub name: String,
    /// Names of the rig cameras it drives.
    pub cameras: Vec<String>,
}

/// Where the coordinator listens and how long it waits.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NetworkConfig {
    /// UDP address of the coordinator's QUIC endpoint.
    #[serde(default = "default_listen")]
    pub listen: String,
    /// The rig's PKI directory (`coordinator rig init`), relative to the config file.
    #[serde(default = "default_pki")]
    pub pki: PathBuf,
    /// How long the coordinator waits for every listed agent to join.
    #[serde(default = "default_join_timeout")]
    pub join_timeout_s: f64,
    #[serde(default = "default_keep_alive")]
    pub keep_alive_ms: u64,
    /// A peer silent this long is gone.
    #[serde(default = "default_idle_timeout")]
    pub idle_timeout_ms: u64,
    /// How long the coordinator waits for a level's columns after its last frame.
    #[serde(default = "default_level_timeout")]
    pub level_timeout_s: f64,
    /// How long the capture waits, paused, for a lost agent to come back
    /// before it stops with an error naming it.
    #[serde(default = "default_rejoin_timeout")]
    pub rejoin_timeout_s: f64,
}

fn default_listen() -> String {
    "127.0.0.1:4433".into()
}
fn default_pki() -> PathBuf {
    PathBuf::from("pki")
}
fn default_join_timeout() -> f64 {
    30.0
}
fn default_keep_alive() -> u64 {
    500
}
fn default_idle_timeout() -> u64 {
    2000
}
fn default_level_timeout() -> f64 {
    120.0
}
fn default_rejoin_timeout() -> f64 {
    60.0
}

impl Default for NetworkConfig {
    fn default() -> Self {
        NetworkConfig {
            listen: default_listen(),
            pki: default_pki(),
            join_timeout_s: default_join_timeout(),
            keep_alive_ms: default_keep_alive(),
            idle_timeout_ms: default_idle_timeout(),
            level_timeout_s: default_level_timeout(),
            rejoin_timeout_s: default_rejoin_timeout(),
        }
    }
}

/// Projector frame timing.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TimingConfig {
    /// A frame's schedule is sent at least this long before its display starts.
    #[serde(default = "default_lead")]
    pub schedule_lead_us: u64,
    /// Time for a new pattern to settle on screen (DLP colour wheel, LCD response).
    #[serde(default)]
    pub settle_us: u64,
    /// Sensor readout after each exposure.
    #[serde(default)]
    pub readout_us: u64,
    /// Spare time after the bracket in the first display windows, for the
    /// cameras' trigger latency (left out: [`Self::initial_slack_us`]). The
    /// coordinator then chooses it from the overruns it measures (the slack
    /// that minimises the expected time per frame, retakes included), widens
    /// it at once past the overrun of a missed window (up to 50 ms), and
    /// never goes below `min_slack_us`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub slack_us: Option<u64>,
    /// The least slack the coordinator chooses (50 us by default: the choice
    /// already prices every overrun it has seen, and one more beyond them,
    /// against a retake; the floor keeps a margin where none was seen, as
    /// with triggers on the sensor's clock, where 200 us had been all of the
    /// slack and 2% of the bench's capture). Raise it for cameras whose
    /// latency has rare long tails.
    #[serde(default = "default_min_slack")]
    pub min_slack_us: u64,
    /// Frames scheduled ahead of the slowest agent: 2 lets agents process frame f
    /// while frame f+1 is exposed.
    #[serde(default = "default_depth")]
    pub pipeline_depth: u32,
    /// Simulated cameras take their exposure and readout time for real (timing
    /// tests and benchmarks); otherwise they expose instantly.
    #[serde(default)]
    pub simulate_exposure_time: bool,
    /// How simulated cameras are triggered (devices are always triggered in
    /// software): `software` or `scheduled`. See [`SimTrigger`]. Left out of
    /// the welcome's config when `software`, which agents that predate it
    /// take as theirs.
    #[serde(default, skip_serializing_if = "SimTrigger::is_software")]
    pub simulated_trigger: SimTrigger,
    /// Retakes of a frame missed by an agent before the capture stops.
    #[serde(default = "default_retakes")]
    pub max_retakes: u32,
}

/// How a simulated camera's exposure is started.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SimTrigger {
    /// The camera's thread sleeps until the display window and starts the
    /// bracket when it wakes, as a software trigger does: late by this host's
    /// wake-up latency, which the coordinator's slack and retakes pay for.
    #[default]
    Software,
    /// The camera is armed ahead and the sensor starts at the window's start
    /// on its own clock, as with a hardware trigger from the projector's sync
    /// or a GigE Vision scheduled action command on PTP time: late only when
    /// the command reached the camera after that time, or the bracket before
    /// it had not ended. The host's wake-up latency then delays only the
    /// frame's readout to the agent.
    Scheduled,
}

impl SimTrigger {
    fn is_software(&self) -> bool {
        *self == SimTrigger::Software
    }
}

fn default_lead() -> u64 {
    5000
}
fn default_slack() -> u64 {
    2000
}
fn default_min_slack() -> u64 {
    50
}
fn default_depth() -> u32 {
    2
}
fn default_retakes() -> u32 {
    5
}

impl Default for TimingConfig {
    fn default() -> Self {
        TimingConfig {
            schedule_lead_us: default_lead(),
            settle_us: 0,
            readout_us: 0,
            slack_us: None,
            min_slack_us: default_min_slack(),
            pipeline_depth: default_depth(),
            simulate_exposure_time: false,
            simulated_trigger: SimTrigger::Software,
            max_retakes: default_retakes(),
        }
    }
}

impl TimingConfig {
    /// The slack of the first display windows: `slack_us`, or by default
    /// 2000 us for cameras triggered in software (a thread that wakes for the
    /// window: late by the host's wake-up latency) and `min_slack_us` for
    /// simulated cameras triggered on their own clock (`simulated_trigger =
    /// "scheduled"`), which have no wake-up latency to cover: late only when
    /// a command reaches them after the window's start, which the schedule's
    /// lead is for. (At 2000 us, the first nine windows of the orchestration
    /// bench's capture, before the slack was first chosen, held 18 ms of
    /// slack; most were calibration steps followed by a pause, where the
    /// slack only moved time from the window into the pause.) A device
    /// camera is always triggered in software: with one in the rig, set
    /// `slack_us`.
    pub fn initial_slack_us(&self) -> u64 {
        self.slack_us.unwrap_or(match self.simulated_trigger {
            SimTrigger::Software => default_slack(),
            SimTrigger::Scheduled => self.min_slack_us,
        })
    }

    /// The part of a frame's display window before its slack (a window is
    /// this plus the coordinator's current slack): the pattern settling and,
    /// when cameras take real time, the bracket `exposures_us` and its
    /// readouts. `real_cameras`: some camera takes its exposure time for real
    /// (a device, not the simulated shutter), so the window holds the whole
    /// bracket whatever `simulate_exposure_time` says.
    pub fn busy_ns(&self, exposures_us: &[u32], real_cameras: bool) -> u64 {
        let exposure: u64 = exposures_us.iter().map(|&e| e as u64).sum();
        let readout = self.readout_us * exposures_us.len() as u64;
        let cameras = if self.simulate_exposure_time || real_cameras {
            exposure + readout
        } else {
            0
        };
        (self.settle_us + cameras) * 1000
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ProjectorConfig {
    pub width: u32,
    pub height: u32,
    /// Light a black pattern still emits, as a fraction of white (simulated projector).
    #[serde(default = "default_dark_level")]
    pub dark_level: f32,
    /// Point spread of a projector pixel, Gaussian sigma in projector pixels (simulated).
    #[serde(default = "default_psf")]
    pub psf_sigma_px: f32,
}

fn default_dark_level() -> f32 {
    0.002
}
fn default_psf() -> f32 {
    0.8
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SceneConfig {
    pub kind: SceneKind,
    #[serde(default = "default_seed")]
    pub seed: u64,
    /// For `kind = "file"`: one dense `.npy` transport file per camera, relative to the config file.
    #[serde(default)]
    pub transport_files: Vec<PathBuf>,
}

fn default_seed() -> u64 {
    1
}

impl Default for SceneConfig {
    fn default() -> Self {
        SceneConfig {
            kind: SceneKind::MirrorCaustic,
            seed: 1,
            transport_files: Vec::new(),
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraConfig {
    pub name: String,
    pub width: u32,
    pub height: u32,
    /// Where the camera stands (simulated rig); a ring around the scene by default.
    #[serde(default)]
    pub pose: Option<CameraPose>,
    /// A mirror array (or any split of one sensor): the frame is cut into
    /// `cols x rows` equal sub-views, each stored as a camera of its own named
    /// `NAME.rRcC`. The camera's width and height must divide evenly.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub subviews: Option<Subviews>,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Subviews {
    pub cols: u32,
    pub rows: u32,
}

/// What the store holds as one camera: a whole camera's frame, or a sub-view
/// (a rectangle of one camera's frame, e.g. one mirror of a mirror array).
#[derive(Clone, Debug, PartialEq)]
pub struct View {
    pub name: String,
    /// The physical camera (index into `cameras`).
    pub camera: usize,
    /// The rectangle of that camera's frame.
    pub x: u32,
    pub y: u32,
    pub width: u32,
    pub height: u32,
    pub pose: Option<CameraPose>,
}

impl View {
    pub fn pixels(&self) -> usize {
        self.width as usize * self.height as usize
    }
}

/// Deserialises a TOML document; a syntax or type error names the file and line.
pub fn parse_toml<T: serde::de::DeserializeOwned>(
    text: &str,
    name: &str,
) -> Result<T, ConfigError> {
    toml::from_str(text).map_err(|e| {
        let line = e
            .span()
            .map(|s| text[..s.start.min(text.len())].matches('\n').count() + 1);
        ConfigError {
            file: name.to_string(),
            key: line.map_or_else(|| "(document)".into(), |l| format!("line {l}")),
            problem: e.message().to_string(),
        }
    })
}

/// A config error: the file, the key and what is wrong.
#[derive(Debug, thiserror::Error)]
#[error("{file}: {key}: {problem}")]
pub struct ConfigError {
    pub file: String,
    pub key: String,
    pub problem: String,
}

impl RigConfig {
    /// Parses and checks a config; `file` names it in errors and anchors relative paths.
    pub fn parse(text: &str, file: &Path) -> Result<RigConfig, ConfigError> {
        let name = file.display().to_string();
        let mut cfg: RigConfig = parse_toml(text, &name)?;
        let base = file.parent().unwrap_or(Path::new("."));
        for f in cfg.scene.transport_files.iter_mut() {
            if f.is_relative() {
                *f = base.join(&*f);
            }
        }
        if cfg.network.pki.is_relative() {
            cfg.network.pki = base.join(&cfg.network.pki);
        }
        cfg.validate().map_err(|(key, problem)| ConfigError {
            file: name,
            key,
            problem,
        })?;
        Ok(cfg)
    }

    pub fn load(path: &Path) -> Result<RigConfig, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|e| ConfigError {
            file: path.display().to_string(),
            key: "(file)".into(),
            problem: e.to_string(),
        })?;
        Self::parse(&text, path)
    }

    pub fn demo() -> RigConfig {
        Self::parse(DEMO_CONFIG, Path::new("configs/demo.toml"))
            .expect("the embedded demo config is valid")
    }

    fn validate(&self) -> Result<(), (String, String)> {
        let e = |k: &str, p: String| Err((k.to_string(), p));
        let p = &self.projector;
        if p.width == 0 || p.height == 0 || p.width > 16384 || p.height > 16384 {
            return e(
                "projector",
                format!(
                    "size {}x{} must be 1..=16384 on each side",
                    p.width, p.height
                ),
            );
        }
        if !(0.0..0.5).contains(&p.dark_level) {
            return e(
                "projector.dark_level",
                format!("{} must be in [0, 0.5)", p.dark_level),
            );
        }
        if !(p.psf_sigma_px > 0.05 && p.psf_sigma_px <= 8.0) {
            return e(
                "projector.psf_sigma_px",
                format!("{} must be in (0.05, 8]", p.psf_sigma_px),
            );
        }
        if self.cameras.is_empty() {
            return e("cameras", "at least one camera is needed".into());
        }
        for (i, c) in self.cameras.iter().enumerate() {
            if c.width == 0 || c.height == 0 || c.width > 16384 || c.height > 16384 {
                return e(
                    &format!("cameras[{i}]"),
                    format!(
                        "size {}x{} must be 1..=16384 on each side",
                        c.width, c.height
                    ),
                );
            }
            if self.cameras[..i].iter().any(|o| o.name == c.name) {
                return e(
                    &format!("cameras[{i}].name"),
                    format!("'{}' is used twice", c.name),
                );
            }
        }
        if let Err(m) = self.capture.scheme.validate(self.projector_size()) {
            return e("capture.scheme", m);
        }
        if let Err(m) = self.capture.validate() {
            return e("capture", m);
        }
        if let Err(m) = self.sensor.validate() {
            return e("sensor", m);
        }
        for (i, a) in self.agents.iter().enumerate() {
            if let Err(m) = crate::net::check_agent_name(&a.name) {
                return e(&format!("agents[{i}].name"), m.to_string());
            }
            if self.agents[..i].iter().any(|o| o.name == a.name) {
                return e(
                    &format!("agents[{i}].name"),
                    format!("'{}' is listed twice", a.name),
                );
            }
            if a.cameras.is_empty() {
                return e(
                    &format!("agents[{i}].cameras"),
                    "an agent drives at least one camera".into(),
                );
            }
            for c in &a.cameras {
                if !self.cameras.iter().any(|k| &k.name == c) {
                    return e(
                        &format!("agents[{i}].cameras"),
                        format!("'{c}' is not a camera of this rig"),
                    );
                }
                if self.agents[..i].iter().any(|o| o.cameras.contains(c)) {
                    return e(
                        &format!("agents[{i}].cameras"),
                        format!("'{c}' is already driven by another agent"),
                    );
                }
            }
        }
        if let Err(m) = self.network.listen.parse::<std::net::SocketAddr>() {
            return e(
                "network.listen",
                format!("'{}': {m} (want IP:port)", self.network.listen),
            );
        }
        let n = &self.network;
        for (key, v) in [
            ("network.join_timeout_s", n.join_timeout_s),
            ("network.level_timeout_s", n.level_timeout_s),
            ("network.rejoin_timeout_s", n.rejoin_timeout_s),
        ] {
            if !(v > 0.0 && v.is_finite()) {
                return e(key, format!("{v}: must be a positive number of seconds"));
            }
        }
        if n.keep_alive_ms == 0 || n.idle_timeout_ms <= n.keep_alive_ms {
            return e(
                "network.idle_timeout_ms",
                format!(
                    "{} must exceed keep_alive_ms {} (and keep-alive must be positive)",
                    n.idle_timeout_ms, n.keep_alive_ms
                ),
            );
        }
        if self.timing.pipeline_depth == 0 {
            return e("timing.pipeline_depth", "must be at least 1".into());
        }
        let d = &self.display;
        for (i, w) in d.watchers.iter().enumerate() {
            if let Err(m) = crate::net::check_agent_name(w) {
                return e(&format!("display.watchers[{i}]"), m.to_string());
            }
            if self.agents.iter().any(|a| &a.name == w) || d.watchers[..i].contains(w) {
                return e(
                    &format!("display.watchers[{i}]"),
                    format!("'{w}' is already an agent or a watcher"),
                );
            }
        }
        match d.driver {
            DisplayDriver::Network if d.watchers.is_empty() => {
                return e(
                    "display.watchers",
                    "the network display driver needs at least one projector host".into(),
                )
            }
            DisplayDriver::Virtual | DisplayDriver::Window if !d.watchers.is_empty() => {
                return e(
                    "display.watchers",
                    "projector hosts are only for display.driver = \"network\"".into(),
                )
            }
            _ => {}
        }
        let w = &d.window;
        if !(w.gamma > 0.1 && w.gamma < 10.0) {
            return e(
                "display.window.gamma",
                format!("{} must be in (0.1, 10)", w.gamma),
            );
        }
        if !(0.0..=1.0).contains(&w.white) || !(0.0..=1.0).contains(&w.black) || w.black >= w.white
        {
            return e(
                "display.window",
                format!(
                    "black {} and white {} must be in [0, 1], black below white",
                    w.black, w.white
                ),
            );
        }
        for (i, c) in self.cameras.iter().enumerate() {
            if let Some(s) = c.subviews {
                if s.cols == 0
                    || s.rows == 0
                    || s.cols * s.rows > 4096
                    || c.width % s.cols != 0
                    || c.height % s.rows != 0
                {
                    return e(
                        &format!("cameras[{i}].subviews"),
                        format!(
                            "{}x{} sub-views must divide the {}x{} frame evenly (at most 4096)",
                            s.cols, s.rows, c.width, c.height
                        ),
                    );
                }
            }
        }
        let views = self.views().len();
        if self.scene.kind == SceneKind::File && self.scene.transport_files.len() != views {
            return e(
                "scene.transport_files",
                format!(
                    "{} files for {views} cameras (sub-views count one each): one per camera",
                    self.scene.transport_files.len(),
                ),
            );
        }
        Ok(())
    }

    pub fn projector_size(&self) -> ProjectorSize {
        ProjectorSize::new(self.projector.width, self.projector.height)
    }

    /// The simulated scene this config describes.
    /// The stored cameras: every camera, or its sub-views, in order. A view's
    /// index here is its camera index in the store and on the wire.
    pub fn views(&self) -> Vec<View> {
        let mut out = Vec::new();
        for (i, c) in self.cameras.iter().enumerate() {
            match c.subviews {
                None => out.push(View {
                    name: c.name.clone(),
                    camera: i,
                    x: 0,
                    y: 0,
                    width: c.width,
                    height: c.height,
                    pose: c.pose.clone(),
                }),
                Some(s) => {
                    let (w, h) = (c.width / s.cols, c.height / s.rows);
                    for r in 0..s.rows {
                        for k in 0..s.cols {
                            out.push(View {
                                name: format!("{}.r{r}c{k}", c.name),
                                camera: i,
                                x: k * w,
                                y: r * h,
                                width: w,
                                height: h,
                                pose: None,
                            });
                        }
                    }
                }
            }
        }
        out
    }

    /// The views (store camera indices) of physical camera `camera`.
    pub fn views_of(&self, camera: usize) -> Vec<u32> {
        self.views()
            .iter()
            .enumerate()
            .filter(|(_, v)| v.camera == camera)
            .map(|(i, _)| i as u32)
            .collect()
    }

    pub fn scene_params(&self) -> SceneParams {
        let views = self.views();
        let n = views.len();
        SceneParams {
            kind: self.scene.kind.clone(),
            seed: self.scene.seed,
            projector: self.projector_size(),
            cameras: views
                .iter()
                .enumerate()
                .map(|(i, v)| SimCameraSpec {
                    width: v.width,
                    height: v.height,
                    pose: v.pose.clone().unwrap_or_else(|| CameraPose::ring(n, i)),
                })
                .collect(),
            psf_sigma_px: self.projector.psf_sigma_px,
            projector_dark_level: self.projector.dark_level,
            transport_files: self.scene.transport_files.clone(),
        }
    }

    /// Replaces the cameras with `n` cameras of one size, named `cam0..`.
    /// Sub-views of the first camera are kept (a mirror array stays one).
    pub fn set_cameras(&mut self, n: usize, width: u32, height: u32) {
        let subviews = self.cameras.first().and_then(|c| c.subviews);
        self.cameras = (0..n)
            .map(|i| CameraConfig {
                name: format!("cam{i}"),
                width,
                height,
                pose: None,
                subviews,
            })
            .collect();
        self.agents.clear();
    }

    /// One agent per camera, named `agent-0..` (the demo's rig).
    pub fn one_agent_per_camera(&mut self) {
        self.agents = self
            .cameras
            .iter()
            .enumerate()
            .map(|(i, c)| AgentEntry {
                name: format!("agent-{i}"),
                cameras: vec![c.name.clone()],
            })
            .collect();
    }

    /// The cameras of an agent config that drives `names` of this rig with the
    /// simulated driver (what the demo and the tests give their agents).
    pub fn sim_agent_cameras(&self, names: &[String]) -> Vec<AgentCamera> {
        names
            .iter()
            .filter_map(|n| self.cameras.iter().find(|c| &c.name == n))
            .map(|c| AgentCamera::sim(&c.name, c.width, c.height))
            .collect()
    }

    /// The simulated world of rig cameras `cameras`: one scene holding all
    /// their views, and per camera each of its views (rig view index) as a
    /// simulated camera, seeded as every process seeds it
    /// ([`SimCamera::for_rig`]).
    pub fn simulated_views(
        &self,
        cameras: &[usize],
    ) -> Result<Vec<Vec<(u32, crate::sim::SimCamera)>>, String> {
        let views: Vec<Vec<u32>> = cameras.iter().map(|&c| self.views_of(c)).collect();
        let all: Vec<usize> = views.iter().flatten().map(|&v| v as usize).collect();
        if all.is_empty() {
            return Ok(Vec::new());
        }
        let scene = std::sync::Arc::new(
            crate::sim::SimScene::build(self.scene_params().subset(&all))
                .map_err(|e| format!("building the simulated scene: {e}"))?,
        );
        let mut local = 0;
        Ok(views
            .iter()
            .map(|vs| {
                vs.iter()
                    .map(|&v| {
                        local += 1;
                        let c = crate::sim::SimCamera::for_rig(
                            scene.clone(),
                            local - 1,
                            v as usize,
                            self.sensor.clone(),
                            self.scene.seed,
                        );
                        (v, c)
                    })
                    .collect()
            })
            .collect())
    }

    /// The rig camera index of a camera name.
    pub fn camera_index(&self, name: &str) -> Option<usize> {
        self.cameras.iter().position(|c| c.name == name)
    }

    /// The config as TOML (what the coordinator sends agents at join).
    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("a rig config serialises to TOML")
    }
}

/// A node agent's own config: who it is, where the coordinator is, its cameras.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AgentConfig {
    /// The agent's name, as in its certificate and the rig config.
    pub name: String,
    /// The coordinator's UDP address (IP:port).
    pub coordinator: String,
    /// The name in the coordinator's certificate.
    #[serde(default = "default_server_name")]
    pub server_name: String,
    /// The rig CA, the agent's certificate and key (relative to the config file).
    pub ca: PathBuf,
    pub cert: PathBuf,
    pub key: PathBuf,
    pub cameras: Vec<AgentCamera>,
    /// Longest wait between reconnection attempts.
    #[serde(default = "default_backoff")]
    pub max_backoff_s: f64,
}

fn default_server_name() -> String {
    crate::net::COORDINATOR_NAME.into()
}
fn default_backoff() -> f64 {
    5.0
}

/// A camera an agent drives.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AgentCamera {
    /// The rig camera it is.
    pub name: String,
    /// `sim`: renders the simulated scene of the rig config; `aravis`: a
    /// GenICam camera (GigE Vision, USB3 Vision) through libaravis.
    pub driver: String,
    /// The frame size (for `aravis`, the region of interest).
    pub width: u32,
    pub height: u32,
    /// `aravis`: the camera's serial number, IP address or Aravis device id
    /// (`node-agent list-cameras` shows them).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub device: Option<String>,
    /// `aravis`: GenICam pixel format (Mono8, Mono12, Mono16, RGB8, BayerRG8, ...).
    #[serde(default = "default_pixel_format")]
    pub pixel_format: String,
    /// `aravis`: region offset on the sensor.
    #[serde(default)]
    pub offset_x: u32,
    #[serde(default)]
    pub offset_y: u32,
    /// `aravis`, GigE Vision: stream packet size in bytes (set explicitly: the
    /// camera keeps the last client's); must fit the link MTU.
    #[serde(default = "default_packet_size")]
    pub packet_size: u32,
    /// `aravis`, GigE Vision: the stream socket's receive buffer in bytes.
    #[serde(default = "default_socket_buffer")]
    pub socket_buffer_bytes: u32,
    /// `aravis`: how long a frame may take after its trigger before it counts
    /// as lost, ms.
    #[serde(default = "default_frame_timeout")]
    pub frame_timeout_ms: u64,
}

impl AgentCamera {
    /// A simulated camera of this size.
    pub fn sim(name: &str, width: u32, height: u32) -> AgentCamera {
        AgentCamera {
            name: name.into(),
            driver: "sim".into(),
            width,
            height,
            device: None,
            pixel_format: default_pixel_format(),
            offset_x: 0,
            offset_y: 0,
            packet_size: default_packet_size(),
            socket_buffer_bytes: default_socket_buffer(),
            frame_timeout_ms: default_frame_timeout(),
        }
    }
}

fn default_pixel_format() -> String {
    "Mono12".into()
}
fn default_packet_size() -> u32 {
    1400
}
fn default_socket_buffer() -> u32 {
    4 << 20
}
fn default_frame_timeout() -> u64 {
    1000
}

impl AgentConfig {
    pub fn parse(text: &str, file: &Path) -> Result<AgentConfig, ConfigError> {
        let name = file.display().to_string();
        let mut cfg: AgentConfig = parse_toml(text, &name)?;
        cfg.check_link(file)?;
        let bad = |key: &str, problem: String| ConfigError {
            file: name.clone(),
            key: key.into(),
            problem,
        };
        if cfg.cameras.is_empty() {
            return Err(bad("cameras", "at least one camera is needed".into()));
        }
        for (i, c) in cfg.cameras.iter().enumerate() {
            if c.driver != "sim" && c.driver != "aravis" {
                return Err(bad(
                    &format!("cameras[{i}].driver"),
                    format!("'{}' is not a driver (known: sim, aravis)", c.driver),
                ));
            }
            if c.driver == "aravis" && c.device.as_deref().is_none_or(str::is_empty) {
                return Err(bad(
                    &format!("cameras[{i}].device"),
                    "an aravis camera needs its serial number, IP address or device id".into(),
                ));
            }
            if !(576..=16000).contains(&c.packet_size) {
                return Err(bad(
                    &format!("cameras[{i}].packet_size"),
                    format!(
                        "{} bytes is not a GigE Vision packet size (576..=16000)",
                        c.packet_size
                    ),
                ));
            }
            if c.frame_timeout_ms == 0 {
                return Err(bad(
                    &format!("cameras[{i}].frame_timeout_ms"),
                    "must be positive".into(),
                ));
            }
            if c.width == 0 || c.height == 0 {
                return Err(bad(
                    &format!("cameras[{i}]"),
                    format!("size {}x{} is empty", c.width, c.height),
                ));
            }
        }
        Ok(cfg)
    }

    /// The keys of the link to the coordinator, which every peer's config has
    /// (an agent's, a projector host's): resolves the certificate paths against
    /// the folder of `file` and checks the name, the address and the backoff.
    pub fn check_link(&mut self, file: &Path) -> Result<(), ConfigError> {
        let base = file.parent().unwrap_or(Path::new("."));
        for f in [&mut self.ca, &mut self.cert, &mut self.key] {
            if f.is_relative() {
                *f = base.join(&*f);
            }
        }
        let bad = |key: &str, problem: String| ConfigError {
            file: file.display().to_string(),
            key: key.into(),
            problem,
        };
        crate::net::check_agent_name(&self.name).map_err(|m| bad("name", m.to_string()))?;
        if let Err(m) = self.coordinator.parse::<std::net::SocketAddr>() {
            return Err(bad(
                "coordinator",
                format!("'{}': {m} (want IP:port)", self.coordinator),
            ));
        }
        if self.max_backoff_s.is_nan() || self.max_backoff_s <= 0.0 {
            return Err(bad("max_backoff_s", "must be positive".into()));
        }
        Ok(())
    }

    pub fn load(path: &Path) -> Result<AgentConfig, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|e| ConfigError {
            file: path.display().to_string(),
            key: "(file)".into(),
            problem: e.to_string(),
        })?;
        Self::parse(&text, path)
    }

    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("an agent config serialises to TOML")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_config_in_configs_parses() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs");
        let mut n = 0;
        for e in std::fs::read_dir(&dir).unwrap() {
            let path = e.unwrap().path();
            if path.extension().is_some_and(|x| x == "toml") {
                let name = path.file_name().unwrap().to_string_lossy();
                if name.starts_with("agent") {
                    AgentConfig::load(&path).unwrap();
                } else if name.starts_with("light") {
                    crate::lightfield::LightField::load(&path).unwrap();
                } else if name.starts_with("host") {
                    // Camera host configs: node-agent's (tested there).
                    continue;
                } else {
                    RigConfig::load(&path).unwrap();
                }
                n += 1;
            }
        }
        assert!(n >= 3);
        // A rig config survives the TOML round trip the coordinator sends agents.
        let c = RigConfig::load(&dir.join("rig-two-hosts.toml")).unwrap();
        assert_eq!(RigConfig::parse(&c.to_toml(), Path::new("x")).unwrap(), c);
    }

    #[test]
    fn agent_and_network_errors_name_the_key() {
        let text = std::fs::read_to_string(
            Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/agent-camhost-0.toml"),
        )
        .unwrap();
        let bad = text.replace("127.0.0.1:4433", "localhost");
        let e = AgentConfig::parse(&bad, Path::new("a.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.starts_with("a.toml: coordinator: 'localhost'"), "{e}");
        let bad = text.replace("driver = \"sim\"", "driver = \"v4l\"");
        let e = AgentConfig::parse(&bad, Path::new("a.toml"))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("cameras[0].driver: 'v4l' is not a driver"),
            "{e}"
        );
        let bad = DEMO_CONFIG.to_string() + "\n[[agents]]\nname = \"h0\"\ncameras = [\"cam9\"]\n";
        let e = RigConfig::parse(&bad, Path::new("r.toml"))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("r.toml: agents[0].cameras: 'cam9' is not a camera"),
            "{e}"
        );
        let bad = DEMO_CONFIG.to_string() + "\n[network]\nlisten = \"4433\"\n";
        let e = RigConfig::parse(&bad, Path::new("r.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("r.toml: network.listen"), "{e}");
    }

    #[test]
    fn the_simulated_trigger_round_trips_and_is_left_out_when_software() {
        let mut c = RigConfig::demo();
        assert_eq!(c.timing.simulated_trigger, SimTrigger::Software);
        // Agents that predate the key (deny_unknown_fields) still read the default.
        assert!(!c.to_toml().contains("simulated_trigger"));
        c.timing.simulated_trigger = SimTrigger::Scheduled;
        let text = c.to_toml();
        assert!(text.contains("simulated_trigger = \"scheduled\""), "{text}");
        assert_eq!(RigConfig::parse(&text, Path::new("x")).unwrap(), c);
        let bad = DEMO_CONFIG.to_string() + "\n[timing]\nsimulated_trigger = \"hardware\"\n";
        let e = RigConfig::parse(&bad, Path::new("r.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("r.toml") && e.contains("hardware"), "{e}");
    }

    #[test]
    fn the_first_windows_slack_follows_the_trigger_unless_set() {
        let mut c = RigConfig::demo();
        c.timing.min_slack_us = 80;
        assert_eq!(c.timing.slack_us, None);
        assert_eq!(c.timing.initial_slack_us(), 2000);
        c.timing.simulated_trigger = SimTrigger::Scheduled;
        assert_eq!(c.timing.initial_slack_us(), 80);
        let text = c.to_toml();
        assert!(!text.lines().any(|l| l.starts_with("slack_us")), "{text}");
        let set = text.replace("[timing]\n", "[timing]\nslack_us = 3000\n");
        let c = RigConfig::parse(&set, Path::new("x")).unwrap();
        assert_eq!(c.timing.slack_us, Some(3000));
        assert_eq!(c.timing.initial_slack_us(), 3000);
        assert!(c.to_toml().lines().any(|l| l == "slack_us = 3000"));
    }

    #[test]
    fn the_demo_config_parses() {
        let c = RigConfig::demo();
        assert!(c.cameras.len() >= 2);
    }

    #[test]
    fn errors_name_file_key_and_problem() {
        let bad = DEMO_CONFIG.replacen("width = 256", "width = 0", 1);
        let err = RigConfig::parse(&bad, Path::new("rig.toml"))
            .unwrap_err()
            .to_string();
        assert!(err.starts_with("rig.toml: projector: "), "{err}");
        let bad = DEMO_CONFIG.replace("[projector]", "[projector]\nbrightness = 3");
        let err = RigConfig::parse(&bad, Path::new("rig.toml"))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("rig.toml") && err.contains("brightness"),
            "{err}"
        );
        let bad = DEMO_CONFIG.replace("exposures_us = [", "exposures_us = [0, ");
        let err = RigConfig::parse(&bad, Path::new("rig.toml"))
            .unwrap_err()
            .to_string();
        assert!(err.contains("capture") && err.contains("0 us"), "{err}");
    }
}

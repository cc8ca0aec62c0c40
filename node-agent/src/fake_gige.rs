//! The simulated GigE Vision camera host: Aravis fake cameras
//! (ArvGvFakeCamera, real GVCP/GVSP over UDP), one per IP address, whose pixels
//! are the simulated scene under the pattern the virtual projector shows at
//! the moment the camera takes the frame.
//!
//! The virtual projector is this host's copy of the coordinator's schedule:
//! the host joins the capture as a projector host (`display.driver =
//! "network"`, its name in `display.watchers`), keeps a clock offset like an
//! agent, and receives every level plan and every frame showing. A showing's
//! pattern is on from its display start until the next showing starts, as a
//! projector holds its last frame: a camera triggered outside a frame's display
//! window sees the pattern before or after it, and the capture is wrong, as on
//! a real rig.
//!
//! The fill callback runs on each fake camera's own thread when it makes a
//! frame: it looks up the pattern on at that moment, renders the camera's view
//! (a mirror-array camera renders every sub-view into its rectangle), exposes
//! it through the rig's sensor model at the exposure and gain the client set
//! (`GainRaw` read as dB) and writes it in the client's pixel format and
//! region. It never panics across the C boundary.

use crate::agent::{ProjectorSink, Role};
use crate::camera::Clock;
use crate::pixels::{pfnc_name, Layout};
use anyhow::{bail, Context, Result};
use common::acquisition::{LevelPlan, Rgb};
use common::config::{AgentConfig, RigConfig};
use common::pattern::Pattern;
use common::sim::{compose_views, Rng, SimCamera, SimScene};
use common::wire::CoordinatorMessage;
use serde::Deserialize;
use std::collections::VecDeque;
use std::ffi::c_void;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, RwLock};
use tracing::{info, warn};

/// The host's config (`sim-gige-host --config host.toml`).
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HostConfig {
    /// Its certificate name, listed in the rig's `display.watchers`.
    pub name: String,
    pub coordinator: String,
    #[serde(default = "default_server_name")]
    pub server_name: String,
    pub ca: PathBuf,
    pub cert: PathBuf,
    pub key: PathBuf,
    #[serde(default = "default_backoff")]
    pub max_backoff_s: f64,
    /// How often a fake camera looks for a software trigger: the trigger
    /// latency is up to one period.
    #[serde(default = "default_trigger_hz")]
    pub trigger_frequency_hz: f64,
    pub cameras: Vec<FakeCameraConfig>,
}

#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FakeCameraConfig {
    /// The rig camera it is (its views, its size).
    pub name: String,
    /// The IP address its GVCP and GVSP sockets bind (one camera per address).
    pub address: String,
    pub serial: String,
    /// Sensor size: the rig camera's size.
    pub width: u32,
    pub height: u32,
    /// Fraction of GVSP packets the camera drops (tests of lost frames).
    #[serde(default)]
    pub lost_packet_ratio: f64,
}

fn default_server_name() -> String {
    common::net::COORDINATOR_NAME.into()
}
fn default_backoff() -> f64 {
    2.0
}
fn default_trigger_hz() -> f64 {
    1000.0
}

impl HostConfig {
    pub fn load(path: &Path) -> Result<HostConfig> {
        let name = path.display().to_string();
        let text = std::fs::read_to_string(path).with_context(|| format!("reading {name}"))?;
        let mut cfg: HostConfig = common::config::parse_toml(&text, &name)?;
        let mut link = cfg.link();
        link.check_link(path)?;
        (cfg.ca, cfg.cert, cfg.key) = (link.ca, link.cert, link.key);
        if cfg.cameras.is_empty() {
            bail!("{name}: cameras: at least one camera is needed");
        }
        for (i, c) in cfg.cameras.iter().enumerate() {
            if c.address.parse::<std::net::Ipv4Addr>().is_err() {
                bail!(
                    "{name}: cameras[{i}].address: '{}' is not an IPv4 address",
                    c.address
                );
            }
            if !(0.0..1.0).contains(&c.lost_packet_ratio) {
                bail!(
                    "{name}: cameras[{i}].lost_packet_ratio: {} must be in [0, 1)",
                    c.lost_packet_ratio
                );
            }
            if c.width == 0 || c.height == 0 {
                bail!(
                    "{name}: cameras[{i}]: size {}x{} is empty",
                    c.width,
                    c.height
                );
            }
        }
        if !(cfg.trigger_frequency_hz >= 1.0 && cfg.trigger_frequency_hz <= 10_000.0) {
            bail!(
                "{name}: trigger_frequency_hz: {} must be in [1, 10000]",
                cfg.trigger_frequency_hz
            );
        }
        Ok(cfg)
    }

    /// Its link to the coordinator, as an agent config without cameras.
    fn link(&self) -> AgentConfig {
        AgentConfig {
            name: self.name.clone(),
            coordinator: self.coordinator.clone(),
            server_name: self.server_name.clone(),
            ca: self.ca.clone(),
            cert: self.cert.clone(),
            key: self.key.clone(),
            cameras: Vec::new(),
            max_backoff_s: self.max_backoff_s,
        }
    }
}

/// One showing of the virtual projector.
struct Showing {
    start_ns: u64,
    frame_id: u64,
    attempt: u32,
    pattern: Arc<Pattern>,
}

/// The simulated world of one capture: the scene and each camera's views.
struct World {
    rig: RigConfig,
    scene: Arc<SimScene>,
    /// Per fake camera (host config order): its views and their rectangles.
    cameras: Vec<Vec<(SimCamera, common::sim::Rect)>>,
}

/// What the fake cameras' threads and the network share.
pub struct Host {
    cfg: HostConfig,
    clock: Clock,
    world: RwLock<Option<Arc<World>>>,
    plan: Mutex<Option<LevelPlan>>,
    /// Recent showings, in display order.
    showings: Mutex<VecDeque<Showing>>,
}

const KEEP_SHOWINGS: usize = 256;

impl Host {
    /// The pattern on at coordinator time `t_ns`, and the showing's id.
    fn on_at(&self, t_ns: u64) -> (Arc<Pattern>, (u64, u32)) {
        let s = self.showings.lock().unwrap();
        match s.iter().rev().find(|s| s.start_ns <= t_ns) {
            Some(s) => (s.pattern.clone(), (s.frame_id, s.attempt)),
            None => (Arc::new(Pattern::Dark), (u64::MAX, 0)),
        }
    }
}

impl ProjectorSink for Host {
    fn welcome(&self, rig: &RigConfig) -> Result<(), String> {
        let mut indices = Vec::new();
        for c in &self.cfg.cameras {
            let i = rig
                .camera_index(&c.name)
                .ok_or_else(|| format!("camera '{}' is not in the rig config", c.name))?;
            let rc = &rig.cameras[i];
            if (rc.width, rc.height) != (c.width, c.height) {
                return Err(format!(
                    "camera '{}' is {}x{} here, {}x{} in the rig config",
                    c.name, c.width, c.height, rc.width, rc.height
                ));
            }
            indices.push(i);
        }
        let rig_views = rig.views();
        let cameras: Vec<Vec<(SimCamera, common::sim::Rect)>> = rig
            .simulated_views(&indices)?
            .into_iter()
            .map(|vs| {
                vs.into_iter()
                    .map(|(v, s)| {
                        let r = &rig_views[v as usize];
                        (s, (r.x, r.y, r.width, r.height))
                    })
                    .collect()
            })
            .collect();
        let scene = cameras[0][0].0.scene.clone();
        *self.world.write().unwrap() = Some(Arc::new(World {
            rig: rig.clone(),
            scene,
            cameras,
        }));
        self.showings.lock().unwrap().clear();
        info!(
            "simulated scene ready for {} cameras",
            self.cfg.cameras.len()
        );
        Ok(())
    }

    fn message(&self, m: &CoordinatorMessage) {
        match m {
            CoordinatorMessage::Level(p) => *self.plan.lock().unwrap() = Some(p.clone()),
            CoordinatorMessage::Frame(f) => {
                let plan = self.plan.lock().unwrap();
                match f.pattern_in(plan.as_ref()) {
                    Ok(p) => {
                        let mut s = self.showings.lock().unwrap();
                        // Showings come in display order (each starts after
                        // the one before ends), retakes included.
                        s.push_back(Showing {
                            start_ns: f.display_start_ns,
                            frame_id: f.frame_id,
                            attempt: f.attempt,
                            pattern: Arc::new(p.clone()),
                        });
                        while s.len() > KEEP_SHOWINGS {
                            s.pop_front();
                        }
                    }
                    Err(e) => warn!(frame = f.frame_id, "cannot show: {e}"),
                }
            }
            CoordinatorMessage::Finish | CoordinatorMessage::Abort { .. } => {
                // Between captures the projector is dark.
                self.showings.lock().unwrap().clear();
            }
            _ => {}
        }
    }

    fn clock(&self) -> &Clock {
        &self.clock
    }
}

/// A showing (frame id, attempt) and the sensor's radiance under it.
type Render = ((u64, u32), Arc<Vec<Rgb>>);

/// One fake camera's state, owned by its fill callback.
struct Fill {
    host: Arc<Host>,
    camera: usize,
    /// The last render: (showing, radiance of the whole sensor).
    cache: Mutex<Option<Render>>,
    frames: std::sync::atomic::AtomicU64,
}

impl Fill {
    /// The sensor frame now, in the rig's digital numbers, or None before a capture.
    fn frame(&self, exposure_us: u32, gain_raw: u32) -> Option<(Arc<World>, Vec<[u16; 3]>)> {
        let world = self.host.world.read().unwrap().clone()?;
        let now = self.host.clock.now();
        let (pattern, id) = self.host.on_at(now);
        let radiance = {
            let mut cache = self.cache.lock().unwrap();
            match cache.as_ref() {
                Some((k, r)) if *k == id => r.clone(),
                _ => {
                    let p = world.rig.projector_size();
                    let mut raster = vec![0u8; p.pixels()];
                    // A pattern this projector cannot show (a hostile schedule)
                    // stays dark rather than panic in the camera callback.
                    if pattern.check(p).is_ok() {
                        pattern.rasterize(p, &mut raster);
                    }
                    let light = world.scene.light(&raster);
                    let views = &world.cameras[self.camera];
                    let refs: Vec<(&SimCamera, common::sim::Rect)> =
                        views.iter().map(|(s, r)| (s, *r)).collect();
                    let c = &self.host.cfg.cameras[self.camera];
                    let r = Arc::new(compose_views(&refs, c.width, c.height, &light));
                    *cache = Some((id, r.clone()));
                    r
                }
            }
        };
        let n = self
            .frames
            .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let gain = 10f32.powf(gain_raw as f32 / 20.0);
        let rng = Rng::derive(world.rig.scene.seed ^ 0x6a09_e667, self.camera as u64, n);
        let raw = world.cameras[self.camera][0]
            .0
            .sensor
            .expose(&radiance, exposure_us, gain, rng);
        tracing::debug!(
            camera = self.camera,
            frame = id.0,
            attempt = id.1,
            exposure_us,
            gain,
            mean_dn =
                raw.data.iter().map(|p| p[1] as f64).sum::<f64>() / raw.data.len().max(1) as f64,
            "frame made"
        );
        Some((world.clone(), raw.data))
    }
}

/// The fill callback (runs on the fake camera's thread).
unsafe extern "C" fn fill(
    buffer: *mut aravis_sys::ArvBuffer,
    user: *mut c_void,
    exposure_us: u32,
    gain: u32,
    pixel_format: aravis_sys::ArvPixelFormat,
) {
    let state = &*(user as *const Fill);
    let _ = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        let x = aravis_sys::arv_buffer_get_image_x(buffer).max(0) as usize;
        let y = aravis_sys::arv_buffer_get_image_y(buffer).max(0) as usize;
        let w = aravis_sys::arv_buffer_get_image_width(buffer).max(0) as usize;
        let h = aravis_sys::arv_buffer_get_image_height(buffer).max(0) as usize;
        let Some(layout) = pfnc_name(pixel_format).and_then(|n| Layout::parse(n).ok()) else {
            tracing::debug!(pixel_format, "fill: unknown pixel format");
            return;
        };
        // The fake camera allocates its buffers for the payload of its
        // current region and format; the size Aravis reports here is the
        // received size, still 0 while the frame is being made.
        let need = w * h * layout.bytes_per_pixel();
        let mut size = 0usize;
        let data = aravis_sys::arv_buffer_get_data(buffer, &mut size);
        if data.is_null() || (size != 0 && size < need) {
            return;
        }
        let out = std::slice::from_raw_parts_mut(data, need);
        let Some((world, frame)) = state.frame(exposure_us, gain) else {
            out.fill(0);
            return;
        };
        let c = &state.host.cfg.cameras[state.camera];
        let (sensor_w, sensor_h) = (c.width as usize, c.height as usize);
        if x + w > sensor_w || y + h > sensor_h {
            tracing::debug!(
                x,
                y,
                w,
                h,
                sensor_w,
                sensor_h,
                "fill: region outside the sensor"
            );
            out.fill(0);
            return;
        }
        let roi: Vec<[u16; 3]> = (y..y + h)
            .flat_map(|row| {
                frame[row * sensor_w + x..row * sensor_w + x + w]
                    .iter()
                    .copied()
            })
            .collect();
        layout.encode(w, &roi, world.rig.sensor.bits, out);
    }));
}

/// A running fake camera (kept alive for the host's life).
struct Running {
    _camera: aravis::GvFakeCamera,
    _fill: Arc<Fill>,
}

/// Starts the fake cameras and serves captures until killed.
pub async fn run(cfg: HostConfig) -> Result<()> {
    let host = Arc::new(Host {
        cfg: cfg.clone(),
        clock: Clock::default(),
        world: RwLock::new(None),
        plan: Mutex::new(None),
        showings: Mutex::new(VecDeque::new()),
    });
    let mut running = Vec::new();
    for (i, c) in cfg.cameras.iter().enumerate() {
        running.push(start_camera(&host, i, c, cfg.trigger_frequency_hz)?);
    }
    let link = cfg.link();
    let sink: Arc<dyn ProjectorSink> = host.clone();
    let r = crate::agent::run_as(link, false, Role::Projector(sink)).await;
    drop(running);
    r
}

fn start_camera(
    host: &Arc<Host>,
    i: usize,
    c: &FakeCameraConfig,
    trigger_hz: f64,
) -> Result<Running> {
    let gv = aravis::GvFakeCamera::new_full(Some(&c.address), Some(&c.serial), None);
    // The camera's thread starts in the background.
    let t = std::time::Instant::now();
    while !gv.is_running() {
        if t.elapsed() > std::time::Duration::from_secs(2) {
            bail!(
                "fake camera '{}' on {}: did not start within 2 s",
                c.name,
                c.address
            );
        }
        std::thread::sleep(std::time::Duration::from_millis(10));
    }
    let fc = gv
        .fake_camera()
        .with_context(|| format!("fake camera '{}': no camera object", c.name))?;
    // Sensor size, then the default region: the whole sensor.
    fc.write_register(0x11c, c.width);
    fc.write_register(0x118, c.height);
    fc.write_register(0x100, c.width);
    fc.write_register(0x104, c.height);
    fc.set_trigger_frequency(trigger_hz);
    gv.set_gvsp_lost_ratio(c.lost_packet_ratio);
    let fill_state = Arc::new(Fill {
        host: host.clone(),
        camera: i,
        cache: Mutex::new(None),
        frames: std::sync::atomic::AtomicU64::new(0),
    });
    // Safety: the callback's state outlives the camera (both in `Running`,
    // the camera dropped first).
    unsafe {
        use aravis::glib::translate::ToGlibPtr;
        aravis_sys::arv_fake_camera_set_fill_pattern(
            fc.to_glib_none().0,
            Some(fill),
            Arc::as_ptr(&fill_state) as *mut c_void,
        );
    }
    info!(camera = %c.name, address = %c.address, serial = %c.serial, "fake GigE Vision camera up");
    Ok(Running {
        _camera: gv,
        _fill: fill_state,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_shipped_host_config_parses_and_bad_values_are_named() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs");
        let cfg = HostConfig::load(&dir.join("host-sim-gige.toml")).unwrap();
        assert_eq!(cfg.cameras.len(), 2);
        let rig = RigConfig::load(&dir.join("rig-gige.toml")).unwrap();
        assert_eq!(rig.display.watchers, vec![cfg.name.clone()]);
        for c in &cfg.cameras {
            let i = rig.camera_index(&c.name).unwrap();
            assert_eq!(
                (rig.cameras[i].width, rig.cameras[i].height),
                (c.width, c.height)
            );
        }
        let tmp = std::env::temp_dir().join(format!("host-{}.toml", std::process::id()));
        let text = std::fs::read_to_string(dir.join("host-sim-gige.toml"))
            .unwrap()
            .replace("\"127.0.0.3\"", "\"camera-b\"");
        std::fs::write(&tmp, text).unwrap();
        let e = HostConfig::load(&tmp).unwrap_err().to_string();
        assert!(
            e.contains("cameras[1].address") && e.contains("'camera-b'"),
            "{e}"
        );
        let _ = std::fs::remove_file(tmp);
    }
}

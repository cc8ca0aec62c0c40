//! The GenICam camera driver, through libaravis (GigE Vision and USB3 Vision).
//!
//! One camera per OS thread (the [`CameraThread`](crate::camera::CameraThread)
//! it runs on): Aravis's camera and stream objects are not `Sync`. The camera
//! runs in software-trigger mode (`TriggerSelector=FrameStart`,
//! `TriggerMode=On`, `TriggerSource=Software`); for every exposure of a bracket
//! the driver sets the exposure (`ExposureTime`, or `ExposureTimeAbs` where a
//! camera predates SFNC: Aravis picks), triggers, and waits for the frame.
//! Every frame's buffer status and size are checked: a frame that is not
//! `Success` and whole makes the bracket lost (it is taken again, never used).
//! A camera that stops answering is closed, reported, and reopened with
//! exponential backoff (0.1 s to 5 s) while the coordinator retakes its frames.
//!
//! Gain: the schedule's linear gain `g` is set as `20 log10 g` in the camera's
//! gain feature (`Gain` in dB, or `GainRaw`, which the simulated camera reads
//! as dB); unity gain leaves a camera without a gain feature alone.

use crate::camera::{CameraDriver, Clock, ExposeCommand, Exposed, Pixels};
use crate::pixels::Layout;
use anyhow::{bail, Context};
use aravis::glib::object::Cast;
use aravis::prelude::*;
use aravis::{Aravis, Buffer, BufferStatus, Camera, GvStream, GvStreamSocketBuffer, Stream};
use common::config::AgentCamera;
use common::hdr::RawFrame;
use std::time::{Duration, Instant};
use tracing::{debug, info, warn};

const BUFFERS: usize = 4;
const MIN_BACKOFF: Duration = Duration::from_millis(100);
const MAX_BACKOFF: Duration = Duration::from_secs(5);

struct Open {
    camera: Camera,
    stream: Stream,
    payload: usize,
    exposure_us: Option<u32>,
    gain: Option<f32>,
}

/// A GenICam camera, opened on first use and reopened when lost.
pub struct AravisCamera {
    spec: AgentCamera,
    layout: Layout,
    sensor_bits: u8,
    open: Option<Open>,
    retry_at: Instant,
    backoff: Duration,
    /// The last availability reported (None before the first attempt).
    reported: Option<bool>,
    /// A reopening in progress on a thread of its own (talking to a camera
    /// that is not there blocks for seconds; frames go on being reported lost
    /// meanwhile instead of stalling the agent).
    reopening: Option<std::sync::mpsc::Receiver<Result<Open, String>>>,
}

impl AravisCamera {
    pub fn new(spec: &AgentCamera, sensor_bits: u8) -> Result<AravisCamera, String> {
        let layout = Layout::parse(&spec.pixel_format)?;
        Ok(AravisCamera {
            spec: spec.clone(),
            layout,
            sensor_bits,
            open: None,
            retry_at: Instant::now(),
            backoff: MIN_BACKOFF,
            reported: None,
            reopening: None,
        })
    }

    fn device(&self) -> &str {
        self.spec.device.as_deref().unwrap_or("")
    }

    /// Opens the camera if it is closed and its backoff has passed: the
    /// first time here (nothing else is going on yet), after a loss in the
    /// background.
    fn ensure_open(&mut self, status: &mut Vec<(bool, String)>) {
        if self.open.is_some() {
            return;
        }
        let result = match &self.reopening {
            Some(rx) => match rx.try_recv() {
                Ok(r) => {
                    self.reopening = None;
                    r
                }
                Err(std::sync::mpsc::TryRecvError::Empty) => return,
                Err(std::sync::mpsc::TryRecvError::Disconnected) => {
                    self.reopening = None;
                    Err(format!("camera '{}': reopening stopped", self.device()))
                }
            },
            None if Instant::now() < self.retry_at => return,
            None if self.reported.is_none() => open(&self.spec),
            None => {
                let (tx, rx) = std::sync::mpsc::channel();
                let spec = self.spec.clone();
                std::thread::spawn(move || {
                    let _ = tx.send(open(&spec));
                });
                self.reopening = Some(rx);
                return;
            }
        };
        match result {
            Ok(o) => {
                info!(camera = %self.spec.name, device = self.device(), payload = o.payload, "camera open");
                self.open = Some(o);
                self.backoff = MIN_BACKOFF;
                if self.reported != Some(true) {
                    status.push((true, format!("'{}' open", self.device())));
                    self.reported = Some(true);
                }
            }
            Err(e) => {
                warn!(camera = %self.spec.name, "{e}; retrying in {:?}", self.backoff);
                self.retry_at = Instant::now() + self.backoff;
                self.backoff = (self.backoff * 2).min(MAX_BACKOFF);
                if self.reported != Some(false) {
                    status.push((false, e));
                    self.reported = Some(false);
                }
            }
        }
    }

    /// The camera stopped answering: close it, say so, reopen later. Closing
    /// talks to the camera (and waits out its timeouts), so it happens on a
    /// thread of its own.
    fn lose(&mut self, why: &str, status: &mut Vec<(bool, String)>) {
        if let Some(o) = self.open.take() {
            std::thread::spawn(move || drop(o));
        }
        warn!(camera = %self.spec.name, "camera lost: {why}");
        self.retry_at = Instant::now() + self.backoff;
        if self.reported != Some(false) {
            status.push((false, why.to_string()));
            self.reported = Some(false);
        }
    }

    /// One exposure: set, trigger, wait, check. `Err` is a lost frame; the
    /// bool says whether the camera itself stopped answering.
    fn one(
        &mut self,
        exposure_us: u32,
        gain: f32,
        clock: &Clock,
    ) -> Result<(u64, u64, RawFrame), (bool, String)> {
        let o = self.open.as_mut().expect("open camera");
        if o.exposure_us != Some(exposure_us) {
            o.camera
                .set_exposure_time(exposure_us as f64)
                .map_err(|e| {
                    (
                        true,
                        format!("setting the exposure to {exposure_us} us: {e}"),
                    )
                })?;
            o.exposure_us = Some(exposure_us);
        }
        if o.gain != Some(gain) {
            let db = 20.0 * (gain.max(1e-3) as f64).log10();
            if let Err(e) = o.camera.set_gain(db) {
                if (gain - 1.0).abs() > 1e-6 {
                    return Err((false, format!("setting the gain to {db:.2} dB: {e}")));
                }
            }
            o.gain = Some(gain);
        }
        // Frames nobody asked for (a stray trigger, a late frame) go back.
        while let Some(b) = o.stream.try_pop_buffer() {
            o.stream.push_buffer(b);
        }
        let triggered = clock.now();
        let triggered_here = common::net::now_ns();
        o.camera
            .software_trigger()
            .map_err(|e| (true, format!("software trigger: {e}")))?;
        let timeout = Duration::from_millis(self.spec.frame_timeout_ms)
            + Duration::from_micros(exposure_us as u64);
        let deadline = Instant::now() + timeout;
        let buf = loop {
            let left = deadline.saturating_duration_since(Instant::now());
            let Some(buf) = o.stream.timeout_pop_buffer(left.as_micros() as u64) else {
                // No frame: is the camera still there?
                let alive = o.camera.integer("Width").is_ok();
                return Err((
                    !alive,
                    format!("no frame within {timeout:?} of the trigger"),
                ));
            };
            // A frame that began arriving before this trigger is a late one
            // of an earlier, abandoned exposure: never this exposure's.
            if is_stale(buf.system_timestamp(), triggered_here) {
                debug!(camera = %self.spec.name, "a late frame of an earlier trigger dropped");
                o.stream.push_buffer(buf);
                continue;
            }
            break buf;
        };
        let arrived = clock.now();
        let result = check_and_decode(&buf, o.payload, &self.spec, self.layout, self.sensor_bits);
        let device_ts = buf.timestamp();
        o.stream.push_buffer(buf);
        let data = result.map_err(|e| (false, e))?;
        debug!(
            camera = %self.spec.name,
            exposure_us,
            latency_us = arrived.saturating_sub(triggered) / 1000,
            "frame"
        );
        Ok((
            triggered,
            device_ts,
            RawFrame {
                exposure_us,
                gain,
                data,
            },
        ))
    }
}

/// Whether a frame whose reception began at `received_ns` (Aravis's system
/// timestamp, host wall clock) predates the trigger at `triggered_ns`. A
/// timestamp not on the wall clock (0, or a monotonic clock on some builds)
/// cannot tell, and the frame is taken.
fn is_stale(received_ns: u64, triggered_ns: u64) -> bool {
    const DAY_NS: u64 = 86_400 * 1_000_000_000;
    received_ns.abs_diff(triggered_ns) < DAY_NS && received_ns < triggered_ns
}

/// A frame is used only whole: status Success, the size asked for, every byte.
fn check_and_decode(
    buf: &Buffer,
    payload: usize,
    spec: &AgentCamera,
    layout: Layout,
    sensor_bits: u8,
) -> Result<Vec<[u16; 3]>, String> {
    let status = buf.status();
    if status != BufferStatus::Success {
        return Err(format!("frame {:?}", status));
    }
    let (w, h) = (buf.image_width(), buf.image_height());
    if (w as u32, h as u32) != (spec.width, spec.height) {
        return Err(format!(
            "a {w}x{h} frame, {}x{} configured",
            spec.width, spec.height
        ));
    }
    // A packet larger than the link's MTU arrives cut short with the status
    // still Success: the received size must be the whole payload.
    let (ptr, len) = buf.data();
    if ptr.is_null() || len < payload {
        return Err(format!("a frame of {len} bytes, the payload is {payload}"));
    }
    // Safety: the buffer owns `len` bytes at `ptr` until it is pushed back,
    // which happens after this returns.
    let bytes = unsafe { std::slice::from_raw_parts(ptr, len) };
    layout.decode(w as usize, h as usize, bytes, sensor_bits)
}

fn open(spec: &AgentCamera) -> Result<Open, String> {
    let device = spec.device.as_deref().unwrap_or("");
    let ctx = |what: &str, e: aravis::glib::Error| format!("camera '{device}': {what}: {e}");
    let camera = Camera::new(Some(device)).map_err(|e| ctx("opening", e))?;
    // A previous controller may have left it acquiring.
    let _ = camera.stop_acquisition();
    camera
        .set_pixel_format_from_string(&spec.pixel_format)
        .map_err(|e| ctx(&format!("PixelFormat {}", spec.pixel_format), e))?;
    camera
        .set_region(
            spec.offset_x as i32,
            spec.offset_y as i32,
            spec.width as i32,
            spec.height as i32,
        )
        .map_err(|e| ctx("Width/Height/OffsetX/OffsetY", e))?;
    let (x, y, w, h) = camera.region().map_err(|e| ctx("reading the region", e))?;
    if (x as u32, y as u32, w as u32, h as u32)
        != (spec.offset_x, spec.offset_y, spec.width, spec.height)
    {
        return Err(format!(
            "camera '{device}': region {w}x{h}+{x}+{y}, asked for {}x{}+{}+{}",
            spec.width, spec.height, spec.offset_x, spec.offset_y
        ));
    }
    camera
        .set_acquisition_mode(aravis::AcquisitionMode::Continuous)
        .map_err(|e| ctx("AcquisitionMode", e))?;
    // TriggerSelector is absent on some older cameras; the rest is required.
    let _ = camera.set_string("TriggerSelector", "FrameStart");
    camera
        .set_string("TriggerMode", "On")
        .map_err(|e| ctx("TriggerMode", e))?;
    camera
        .set_string("TriggerSource", "Software")
        .map_err(|e| ctx("TriggerSource", e))?;
    if camera.is_gv_device() {
        camera
            .gv_set_packet_size(spec.packet_size as i32)
            .map_err(|e| ctx("packet size", e))?;
    }
    let stream = camera
        .create_stream()
        .map_err(|e| ctx("creating the stream", e))?;
    if let Some(gv) = stream.downcast_ref::<GvStream>() {
        gv.set_socket_buffer(GvStreamSocketBuffer::Fixed);
        gv.set_socket_buffer_size(spec.socket_buffer_bytes as i32);
    }
    let payload = camera.payload().map_err(|e| ctx("payload size", e))? as usize;
    for _ in 0..BUFFERS {
        stream.push_buffer(Buffer::new_allocate(payload));
    }
    camera
        .start_acquisition()
        .map_err(|e| ctx("starting the acquisition", e))?;
    Ok(Open {
        camera,
        stream,
        payload,
        exposure_us: None,
        gain: None,
    })
}

impl CameraDriver for AravisCamera {
    fn expose(&mut self, cmd: &ExposeCommand, clock: &Clock) -> Result<Exposed, String> {
        let mut status = Vec::new();
        self.ensure_open(&mut status);
        if self.open.is_none() {
            let now = clock.now();
            let mut e = Exposed::new(now, now, Pixels::Raw(Vec::new()));
            e.lost = Some(format!("camera '{}' is not available", self.device()));
            e.status = status;
            return Ok(e);
        }
        clock.sleep_until(cmd.trigger_ns());
        // The exposures alone are the least the bracket takes.
        let span_ns = cmd.exposures_us.iter().map(|&t| t as u64 * 1000).sum();
        if let Some(mut e) = Exposed::not_exposed(cmd, clock.now(), span_ns) {
            e.status = status;
            return Ok(e);
        }
        let mut frames = Vec::new();
        let mut stamps = Vec::new();
        let mut start = None;
        let mut lost = None;
        for (k, &t) in cmd.exposures_us.iter().enumerate() {
            match self.one(t, cmd.gain, clock) {
                Ok((triggered, ts, f)) => {
                    start.get_or_insert(triggered);
                    stamps.push(ts);
                    frames.push(f);
                }
                Err((gone, why)) => {
                    let why = format!("exposure {k} ({t} us): {why}");
                    if gone {
                        self.lose(&why, &mut status);
                    }
                    lost = Some(why);
                    break;
                }
            }
        }
        let end = clock.now();
        let mut e = Exposed::new(start.unwrap_or(end), end, Pixels::Raw(frames));
        e.lost = lost;
        e.device_timestamps_ns = stamps;
        e.status = status;
        Ok(e)
    }
}

/// `node-agent list-cameras`.
pub fn list_cameras(address: Option<&str>) -> anyhow::Result<()> {
    let aravis = Aravis::initialize().context("initialising Aravis")?;
    let devices = aravis.get_device_list();
    if devices.is_empty() {
        println!("Aravis found no cameras (GigE Vision discovery, USB3 Vision).");
    }
    for d in &devices {
        println!(
            "{}\t{} {}\t{}\taddress {}",
            d.id.to_string_lossy(),
            d.vendor.to_string_lossy(),
            d.model.to_string_lossy(),
            d.protocol.to_string_lossy(),
            d.address.to_string_lossy()
        );
    }
    if let Some(a) = address {
        let c = Camera::new(Some(a)).with_context(|| format!("opening '{a}'"))?;
        let s = |r: Result<aravis::glib::GString, aravis::glib::Error>| {
            r.map(|g| g.to_string())
                .unwrap_or_else(|e| format!("({e})"))
        };
        println!(
            "{a}: {} {}, serial {}",
            s(c.vendor_name()),
            s(c.model_name()),
            s(c.device_serial_number())
        );
        if let Ok((w, h)) = c.sensor_size() {
            println!("  sensor {w}x{h}");
        }
        if let Ok(f) = c.dup_available_pixel_formats_as_strings() {
            let f: Vec<String> = f.iter().map(|g| g.to_string()).collect();
            println!("  pixel formats {}", f.join(", "));
        }
        if let Ok((lo, hi)) = c.exposure_time_bounds() {
            println!("  exposure {lo}..{hi} us");
        }
        if let Ok((lo, hi)) = c.gain_bounds() {
            println!("  gain {lo}..{hi}");
        }
        if let Ok(t) = c.dup_available_trigger_sources() {
            let t: Vec<String> = t.iter().map(|g| g.to_string()).collect();
            println!("  trigger sources {}", t.join(", "));
        }
    }
    Ok(())
}

/// `node-agent test-camera`: one bracket now, figures per frame.
pub fn test_camera(spec: &AgentCamera, exposures: &[u32], sensor_bits: u8) -> anyhow::Result<()> {
    if spec.driver != "aravis" {
        bail!(
            "camera '{}' has driver '{}'; test-camera drives aravis cameras",
            spec.name,
            spec.driver
        );
    }
    let mut cam = AravisCamera::new(spec, sensor_bits).map_err(anyhow::Error::msg)?;
    let clock = Clock::default();
    let cmd = ExposeCommand {
        exposures_us: exposures.to_vec(),
        display_start_ns: clock.now(),
        settle_us: 0,
        readout_us: 0,
        gain: 1.0,
        armed_ns: clock.now(),
        // One bracket now, with no window to fit.
        window_end_ns: u64::MAX,
    };
    let e = cam.expose(&cmd, &clock).map_err(anyhow::Error::msg)?;
    for (ok, s) in &e.status {
        println!("{}: {s}", if *ok { "available" } else { "unavailable" });
    }
    if let Some(l) = &e.lost {
        bail!("camera '{}': {l}", spec.name);
    }
    let Pixels::Raw(frames) = e.pixels else {
        bail!("no frames");
    };
    let max = ((1u32 << sensor_bits) - 1) as f64;
    for (f, ts) in frames.iter().zip(&e.device_timestamps_ns) {
        let n = f.data.len() as f64 * 3.0;
        let mean: f64 = f
            .data
            .iter()
            .flat_map(|p| p.iter())
            .map(|&v| v as f64)
            .sum::<f64>()
            / n;
        let sat = f
            .data
            .iter()
            .flat_map(|p| p.iter())
            .filter(|&&v| v as f64 >= max)
            .count();
        println!(
            "{} us: {}x{} mean {:.1} DN of {max}, {sat} saturated samples, camera timestamp {ts}",
            f.exposure_us, spec.width, spec.height, mean
        );
    }
    println!(
        "bracket took {:.1} ms",
        (e.end_ns - e.start_ns) as f64 * 1e-6
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A fake GigE Vision camera (Aravis's own fill pattern) on `address`,
    /// which the test puts on loopback.
    fn fake_camera(address: &str) -> aravis::GvFakeCamera {
        let out = std::process::Command::new("ip")
            .args(["addr", "add", &format!("{address}/32"), "dev", "lo"])
            .output()
            .expect("ip");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            out.status.success() || err.contains("already assigned") || err.contains("File exists"),
            "{err}"
        );
        let gv = aravis::GvFakeCamera::new_full(Some(address), Some("VANISHING"), None);
        let t = Instant::now();
        while !gv.is_running() {
            assert!(
                t.elapsed() < Duration::from_secs(2),
                "fake camera did not start"
            );
            std::thread::sleep(Duration::from_millis(10));
        }
        let fc = gv.fake_camera().unwrap();
        fc.write_register(0x11c, 32);
        fc.write_register(0x118, 24);
        fc.set_trigger_frequency(1000.0);
        gv
    }

    #[test]
    fn frames_received_before_their_trigger_are_stale() {
        let t = 1_800_000_000_000_000_000u64;
        assert!(is_stale(t - 1_000_000, t));
        assert!(!is_stale(t + 1_000_000, t));
        // Not a wall-clock stamp: no verdict, the frame is taken.
        assert!(!is_stale(0, t));
        assert!(!is_stale(5_000_000_000, t));
    }

    #[test]
    fn a_vanished_camera_is_reported_and_reopened_when_it_returns() {
        let address = "127.0.0.20";
        let mut spec = AgentCamera::sim("cam0", 32, 24);
        spec.driver = "aravis".into();
        spec.device = Some(address.into());
        spec.pixel_format = "Mono16".into();
        spec.frame_timeout_ms = 200;
        let mut cam = AravisCamera::new(&spec, 12).unwrap();
        let clock = Clock::default();
        let bracket = |clock: &Clock| ExposeCommand {
            exposures_us: vec![100, 400],
            display_start_ns: clock.now(),
            settle_us: 0,
            readout_us: 0,
            gain: 1.0,
            armed_ns: clock.now(),
            window_end_ns: u64::MAX,
        };
        let whole = |e: &Exposed| match &e.pixels {
            Pixels::Raw(f) => {
                e.lost.is_none()
                    && f.len() == 2
                    && f.iter().all(|f| f.data.len() == 32 * 24)
                    && e.device_timestamps_ns.len() == 2
            }
            Pixels::Simulated => false,
        };

        let gv = fake_camera(address);
        let e = cam.expose(&bracket(&clock), &clock).unwrap();
        assert!(whole(&e), "lost: {:?}", e.lost);
        assert!(matches!(e.status.as_slice(), [(true, _)]), "{:?}", e.status);

        // The camera goes away: the bracket is lost and the loss reported, once.
        drop(gv);
        let t = Instant::now();
        let e = cam.expose(&bracket(&clock), &clock).unwrap();
        let noticed = t.elapsed();
        assert!(e.lost.is_some());
        assert!(
            matches!(e.status.as_slice(), [(false, _)]),
            "{:?}",
            e.status
        );
        let e = cam.expose(&bracket(&clock), &clock).unwrap();
        assert!(e.lost.is_some() && e.status.is_empty(), "{:?}", e.status);

        // It comes back: reopened after the backoff, reported, frames whole again.
        let _gv = fake_camera(address);
        let t = Instant::now();
        let mut back = Vec::new();
        let e = loop {
            let e = cam.expose(&bracket(&clock), &clock).unwrap();
            back.extend(e.status.iter().filter(|s| s.0).cloned());
            if e.lost.is_none() || t.elapsed() > Duration::from_secs(20) {
                break e;
            }
            std::thread::sleep(Duration::from_millis(50));
        };
        assert!(whole(&e), "not reopened within 20 s: {:?}", e.lost);
        assert_eq!(back.len(), 1, "{back:?}");
        println!(
            "camera loss noticed in {noticed:?}, reopened {:?} after it came back",
            t.elapsed()
        );
    }
}
